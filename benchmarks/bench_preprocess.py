"""Preprocessing speed against the paper's capture rate (30 fps, 400 × 640 px frames).

Synthetic 400 × 640 (w × h) raw frames, two 256 × 256 views cut by perspective ROIs (one
mirrored), as in the paper's rig. Three figures, each printed with its ratio to 30 fps:

1. warp only: both views warped from frames already in memory (no decoding, no files);
2. PNG read + warp + PNG write: :func:`autolabel.preprocess.preprocess_session` on a
   session folder of PNG frames (atomic writes included);
3. with ``--video``: the same from an MP4 streamed through imageio/ffmpeg.

Run: ``python benchmarks/bench_preprocess.py [--frames 120] [--threads N] [--video]``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
import warnings
from pathlib import Path

import cv2
import numpy as np

from autolabel.preprocess import preprocess_session, view_homography, warp_view

FPS_REQUIRED = 30.0
FRAME = (400, 640)                       # (w, h): the paper's phone capture
VIEW = (256, 256)
ROIS = {"rear": [[30, 350], [375, 335], [390, 620], [15, 630]],
        "top": [[360, 20], [40, 10], [20, 300], [385, 310]]}       # mirrored: reversed order


def synthetic_frames(n: int, seed: int = 0) -> np.ndarray:
    """``(n, 640, 400, 3)`` uint8: smooth colour content plus sensor-like noise, per frame."""
    rng = np.random.default_rng(seed)
    w, h = FRAME
    base = cv2.resize(rng.uniform(30, 220, (10, 8, 3)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    frames = np.empty((n, h, w, 3), np.uint8)
    for i in range(n):
        shift = np.roll(base, 3 * i, axis=1)                         # something changes per frame
        frames[i] = np.clip(shift + rng.normal(0, 3, shift.shape), 0, 255)
    return frames


def write_session(root: Path, frames: np.ndarray) -> None:
    (root / "frames").mkdir(parents=True)
    for i, f in enumerate(frames):
        cv2.imwrite(str(root / "frames" / f"{i:06d}.png"), f[..., ::-1])
    views = {}
    for name, roi in ROIS.items():
        views[name] = {"image_size": list(VIEW), "K": [[300, 0, 127.5], [0, 300, 127.5], [0, 0, 1]],
                       "dist": [0, 0, 0, 0, 0], "R": np.eye(3).tolist(), "t": [0, 0, 100], "roi": roi}
    (root / "rig.json").write_text(json.dumps({"schema": "autolabel.rig/1", "views": views}))


def report(label: str, n: int, seconds: float) -> None:
    fps = n / seconds
    print(f"{label:<34s} {fps:8.1f} frames/s  ({1000 * seconds / n:6.2f} ms/frame)  "
          f"{fps / FPS_REQUIRED:5.2f}× the {FPS_REQUIRED:.0f} fps requirement")


def bench_warp(frames: np.ndarray, repeats: int = 3) -> float:
    Hs = {name: view_homography(np.asarray(roi, float), VIEW) for name, roi in ROIS.items()}
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for f in frames:
            for H in Hs.values():
                warp_view(f, H, VIEW)
        best = min(best, time.perf_counter() - t0)
    return best


def bench_session(root: Path, n: int) -> float:
    shutil.rmtree(root / "views", ignore_errors=True)
    t0 = time.perf_counter()
    rep = preprocess_session(root)
    seconds = time.perf_counter() - t0
    assert rep.ok and len(rep.written) == n, rep
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--threads", type=int, default=None, help="cv2.setNumThreads (default: OpenCV's)")
    parser.add_argument("--video", action="store_true", help="also time an MP4 streamed through ffmpeg")
    args = parser.parse_args()
    if args.threads is not None:
        cv2.setNumThreads(args.threads)
    print(f"{args.frames} synthetic {FRAME[0]}×{FRAME[1]} frames → 2 views of {VIEW[0]}×{VIEW[1]}; "
          f"OpenCV {cv2.__version__}, {cv2.getNumThreads()} threads")
    frames = synthetic_frames(args.frames)
    report("warp only (2 views, in memory)", len(frames), bench_warp(frames))
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "session"
        write_session(root, frames)
        report("PNG read + warp + PNG write", len(frames), bench_session(root, len(frames)))
        if args.video:
            import imageio.v3 as iio
            for p in (root / "frames").iterdir():
                p.unlink()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # ffmpeg writer subprocess vs JAX's fork warning
                iio.imwrite(root / "frames" / "clip.mp4", frames, plugin="FFMPEG", fps=30, quality=8)
            report("MP4 decode + warp + PNG write", len(frames), bench_session(root, len(frames)))


if __name__ == "__main__":
    main()
