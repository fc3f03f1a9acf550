"""Raw footage as users have it: labels from frames only, against ground truth (prints only).

Sessions come from :func:`autolabel.synth.make_raw_session`: raw phone-camera frames holding
both mirror views (no ``views/``, no ``masks/``), in several scenes: ``flat`` (the easy
case), ``flat-noisy`` (the same with sensor noise σ 6, unlisted no-finger frames and the
finger leaving the view), ``desk`` (a wooden desk, the rest of the hand, a shadow) and
``cluttered`` (changing app content, other fingers, unlisted no-finger frames in the middle,
a long press, noise, JPEG, motion blur); both hands, thumb and index. Each is labelled with
``autolabel.label.label_sessions`` from its frames alone, with the segmenter(s) asked for.

Columns: the segmenter's mask IoU against the true full-finger masks (finger frames, both
views), the share of finger frames accepted, the accepted labels' tip error (median, p95),
accepted labels more than 5 mm off, no-finger frames accepted (both must be 0), and
seconds per frame of the whole labelling (preprocessing included).

    python benchmarks/bench_raw.py [--frames 36] [--scenes flat,desk] [--combos right-index]
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from autolabel import synth
from autolabel.conventions import VIEWS
from autolabel.datasets import load
from autolabel.label import LabelSettings, label_sessions
from autolabel.session import MaskSource, open_session

BAD_MM = 5.0
COMBOS = (("right", "index"), ("left", "index"), ("right", "thumb"), ("left", "thumb"))


def scenes() -> dict[str, synth.RawScene]:
    """Return the benchmark's scenes: the presets, and the issue's noisy flat case."""
    out = dict(synth.SCENES)
    out["flat-noisy"] = dataclasses.replace(
        synth.SCENES["flat"], noise_sigma=6.0, leading_empty=3, list_no_finger=False, leave_frames=10, jpeg_quality=85)
    return {k: out[k] for k in ("flat", "flat-noisy", "desk", "cluttered")}


def mask_iou(session_path: Path, truth) -> float:
    """Mean IoU of the session's segmenter masks with the true full-finger masks (finger frames)."""
    s = open_session(session_path)
    masks, _ = MaskSource(s).masks(s.stems)
    ious = []
    for i, stem in enumerate(s.stems):
        if truth.no_finger[i]:
            continue
        for j, v in enumerate(VIEWS):
            a, b = masks[v][stem], truth.full_mask[i, j]
            union = np.logical_or(a, b).sum()
            if union:
                ious.append(np.logical_and(a, b).sum() / union)
    return float(np.mean(ious)) if ious else float("nan")


def run(scene_name: str, scene: synth.RawScene, hand: str, digit: str, n: int, seed: int, tmp: Path) -> dict:
    name = f"{scene_name}_{hand}_{digit}"
    truth = synth.make_raw_session(tmp / name, hand, digit, "tap", n, scene, seed=seed)
    out = tmp / f"{name}.parquet"
    t0 = time.perf_counter()
    label_sessions([truth.path], out, LabelSettings(), progress=False)
    seconds = time.perf_counter() - t0
    d = load(out)
    idx = np.array([truth.stems.index(f) for f in d["frame"]])
    acc = d["accepted"].astype(bool)
    finger = ~truth.no_finger[idx]
    err = np.linalg.norm(d["tip"] - truth.tip[idx], axis=1)
    good = acc & finger
    return dict(
        session=name, iou=mask_iou(truth.path, truth), accepted=good.sum() / max(finger.sum(), 1),
        med=np.median(err[good]) if good.any() else np.nan, p95=np.percentile(err[good], 95) if good.any() else np.nan,
        bad=int(np.sum(good & (err > BAD_MM))), empty=int(np.sum(acc & ~finger)), n_empty=int((~finger).sum()),
        spf=seconds / len(idx),
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=48, help="frames a session (cluttered needs at least 48)")
    ap.add_argument("--scenes", default=",".join(scenes()))
    ap.add_argument("--combos", default=",".join(f"{h}-{d}" for h, d in COMBOS))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    combos = [tuple(c.split("-")) for c in args.combos.split(",")]
    chosen = {k: v for k, v in scenes().items() if k in args.scenes.split(",")}
    tmp = Path(tempfile.mkdtemp(prefix="bench_raw_"))
    print(f"jax {jax.__version__} on {jax.devices()[0]}; {args.frames} frames a session; bad = more than {BAD_MM} mm")
    head = f"{'session':28s} {'mask IoU':>8s} {'accepted':>9s} {'median':>7s} {'p95':>6s} {'>5 mm':>6s} " \
           f"{'empty acc.':>10s} {'s/frame':>8s}"
    print(head)
    rows = []
    for scene_name, scene in chosen.items():
        for hand, digit in combos:
            r = run(scene_name, scene, hand, digit, args.frames, args.seed, tmp)
            rows.append(r)
            print(f"{r['session']:28s} {r['iou']:8.3f} {r['accepted']:9.1%} {r['med']:7.2f} {r['p95']:6.2f} "
                  f"{r['bad']:6d} {r['empty']:>4d} of {r['n_empty']:<3d} {r['spf']:8.2f}", flush=True)
    bad, empty = sum(r["bad"] for r in rows), sum(r["empty"] for r in rows)
    print(f"\nall sessions: {bad} labels > {BAD_MM} mm accepted, {empty} no-finger frames accepted (targets: 0, 0)")
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
