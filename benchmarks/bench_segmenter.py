"""The learned segmenter: held-out IoU against the true masks, training time, inference speed.

Training pool: four synthetic sessions (both hands, both digits, three motions), their views
degraded like a phone's video (Gaussian sensor noise, then JPEG at quality 75). Test: two
other sessions (other seeds, hand/digit/motion pairs not in the pool), degraded the same
way, segmented whole and compared with their true masks (OpenCV polygon fill), on frames
with a finger; then the same test frames with *new* screen content drawn behind the finger
(circles, lines and text, unlike the rectangles the augmentation pastes), as when the phone
shows a changing app. For each number of training masks (spread evenly over the pool, no
hold-out): the training time, the mean and 10th-percentile IoU, and the IoU after keeping
the largest region (what the tip detector does), with the outline refined on the view
(the default, ``NetworkSegmenter.refine_px``) and as the network predicts it. The built-in background/skin segmenter,
fitted on each test session's no-finger frames, is the reference. Inference speed is per
view image, at the segmenter's batch size.

Run: ``python benchmarks/bench_segmenter.py [--masks 25,50,100,350] [--steps N] [--out DIR]``.

Measured (2026-12-16, 2-core CPU, 600 steps of 16, pool of 376 masks, the default U-Net
``(8, 16, 32, 64)``; mean / p10 IoU on the test sessions, then with new screen content):

=================  =======  ===========  =================  =====================
segmenter          train s  test         test, new screen   outline unrefined
=================  =======  ===========  =================  =====================
background/skin    –        0.964/0.951  0.510/0.000        –
U-Net, 25 masks    258      0.946/0.916  0.939/0.907        0.958/0.946, 0.946
U-Net, 50 masks    251      0.947/0.911  0.942/0.904        0.961/0.947, 0.954
U-Net, 100 masks   246      0.945/0.911  0.942/0.910        0.961/0.950, 0.952
U-Net, 350 masks   243      0.945/0.912  0.938/0.910        0.964/0.950, 0.953
=================  =======  ===========  =================  =====================

The network's IoU hardly depends on the number of masks past 25 here (one synthetic finger
model), nor on its depth: the ``(8, 16, 32)`` network's means were within 0.005 of these on
every row (0.941–0.946 test, 0.934–0.942 new screen), although on raw sessions the deeper
one accepts far fewer wrong labels (``benchmarks/bench_raw.py``). The refined outline scores
0.01–0.02 lower on these views (its inward bias, :func:`autolabel.segment.refine_boundary`),
while on raw sessions it brings the labels 2–4× closer. Inference: 182 view images/s as
predicted, 62–76 with the outline refined (GrabCut, ~13 ms a view), at batch sizes 1–32.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from autolabel import synth
from autolabel.conventions import VIEWS
from autolabel.io import list_images, read_rgb, write_png
from autolabel.segment import BackgroundSkinSegmenter, TrainSettings, load_samples, mask_iou, train_segmenter

POOL = [("right", "index", "tap", 0), ("left", "thumb", "drag", 1), ("right", "thumb", "hover", 2),
        ("left", "index", "tap", 3)]
TEST = [("right", "index", "drag", 10), ("left", "thumb", "tap", 11)]
N_EMPTY = 2


def degrade(session: Path, seed: int, sigma: float = 4.0, quality: int = 75) -> None:
    """Add sensor noise and JPEG compression to every view image of a session, in place."""
    rng = np.random.default_rng(seed)
    for v in VIEWS:
        for path in list_images(session / "views" / v).values():
            rgb = read_rgb(path)
            img = rgb.astype(np.float32) + rng.normal(0, sigma, rgb.shape)
            bgr = cv2.cvtColor(np.clip(img, 0, 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
            data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])[1]
            write_png(path, cv2.cvtColor(np.asarray(cv2.imdecode(data, cv2.IMREAD_COLOR)), cv2.COLOR_BGR2RGB))


def new_screen(image: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Draw app-like content (discs, lines, text) where ``mask`` is 0."""
    art = image.copy()
    h, w = mask.shape
    for _ in range(int(rng.integers(3, 8))):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        kind = rng.integers(3)
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        if kind == 0:
            cv2.circle(art, centre, int(rng.integers(5, 40)), colour, -1, cv2.LINE_AA)
        elif kind == 1:
            end = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            cv2.line(art, centre, end, colour, int(rng.integers(2, 8)), cv2.LINE_AA)
        else:
            cv2.putText(art, "Inbox 12:30", centre, cv2.FONT_HERSHEY_SIMPLEX, float(rng.uniform(0.4, 1.2)), colour,
                        2, cv2.LINE_AA)
    return np.where(mask[..., None], image, art)


def largest_region(mask: np.ndarray) -> np.ndarray:
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return mask
    return labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))


def test_sets(root: Path) -> dict[str, list[tuple[str, np.ndarray, np.ndarray]]]:
    """``{name: [(view, images (N, H, W, 3), truth (N, H, W))]}``, one entry per test session and view."""
    rng = np.random.default_rng(99)
    plain, screen = [], []
    for hand, digit, motion, seed in TEST:
        path = root / f"test-{hand}-{digit}-{motion}-{seed}"
        synth.make_session(path, hand, digit, motion, 30, rgb=True, seed=seed, no_finger_frames=N_EMPTY)
        degrade(path, seed)
        samples = load_samples([path])
        for v in VIEWS:
            ss = [s for s in samples if s.view == v]
            images, truth = np.stack([s.image for s in ss]), np.stack([s.mask for s in ss])
            plain.append((v, images, truth))
            screen.append((v, np.stack([new_screen(i, m, rng) for i, m in zip(images, truth, strict=True)]), truth))
    return {"test": plain, "test+new screen": screen}


def score(segment, sets) -> dict[str, tuple[float, float, float]]:
    """``{set: (mean IoU, 10th percentile, mean IoU of the largest region)}`` over frames with a finger."""
    out = {}
    for name, groups in sets.items():
        raw, big = [], []
        for view, images, truth in groups:
            masks = segment(images, view)
            for m, t in zip(masks[N_EMPTY:], truth[N_EMPTY:], strict=True):
                raw.append(mask_iou(m, t))
                big.append(mask_iou(largest_region(m), t))
        out[name] = (float(np.mean(raw)), float(np.percentile(raw, 10)), float(np.mean(big)))
    return out


def background_segmenter(images: np.ndarray, view: str) -> np.ndarray:
    seg = BackgroundSkinSegmenter().fit(images, view, frames=list(range(N_EMPTY)))
    return seg(images, view)


def row(label: str, seconds: str, scores: dict) -> str:
    cells = "  ".join(f"{m:5.3f} {p10:5.3f} {b:5.3f}" for m, p10, b in scores.values())
    return f"{label:<22} {seconds:>9}  {cells}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--masks", default="25,50,100,350", help="numbers of training masks")
    p.add_argument("--steps", type=int, default=TrainSettings().steps)
    p.add_argument("--out", help="folder for the sessions (default: a temporary one)")
    args = p.parse_args()
    root = Path(args.out or tempfile.mkdtemp(prefix="bench-segmenter-"))
    pool = []
    for hand, digit, motion, seed in POOL:
        path = root / f"pool-{hand}-{digit}-{motion}-{seed}"
        if not path.exists():
            synth.make_session(path, hand, digit, motion, 45, rgb=True, seed=seed, no_finger_frames=N_EMPTY)
            degrade(path, seed)
        pool.append(path)
    sets = test_sets(root)
    n_pool = len(load_samples(pool))
    share = np.mean([t[N_EMPTY:].mean() for groups in sets.values() for _, _, t in groups])
    print(f"pool: {n_pool} masks in {len(POOL)} sessions; test: {len(TEST)} sessions x {len(VIEWS)} views, "
          f"finger covers {100 * share:.1f} % of a view (all-finger IoU ~{share:.3f}, no-finger IoU 0)")
    settings = dataclasses.replace(TrainSettings(), steps=args.steps, holdout=0.0)
    print(f"U-Net {settings.network}, {settings.steps} steps of {settings.batch}")
    print(f"{'':<22} {'':>9}  " + "  ".join(f"{name:^17}" for name in sets))
    print(f"{'segmenter':<22} {'train s':>9}  " + "  ".join(f"{'mean   p10  big':^17}" for _ in sets))
    print(row("background/skin", "-", score(background_segmenter, sets)), flush=True)
    model = None
    for k in (int(x) for x in args.masks.split(",")):
        samples = load_samples(pool, max_masks=k)
        model, report = train_segmenter(samples, settings, seed=0)
        print(row(f"U-Net, {len(samples)} masks", f"{report.seconds:.0f}", score(model, sets)), flush=True)
        print(row("  outline unrefined", "", score(dataclasses.replace(model, refine_px=0), sets)), flush=True)
    assert model is not None
    groups = sets["test"]
    n = sum(len(images) for _, images, _ in groups)
    for batch, refine in ((1, model.refine_px), (model.batch, model.refine_px), (32, model.refine_px),
                          (model.batch, 0)):
        seg = dataclasses.replace(model, batch=batch, refine_px=refine)
        for view in VIEWS:
            seg(groups[0][1][:batch], view)                  # compile
        t0 = time.perf_counter()
        for view, images, _ in groups:
            seg(images, view)
        fps = n / (time.perf_counter() - t0)
        print(f"inference, batch {batch:>2}, refine_px {refine}: {fps:6.1f} view images/s ({n} images of 256 x 256)")


if __name__ == "__main__":
    main()
