"""Quality flags vs ground truth: how well do the thresholds separate good fits from bad ones?

Labels noisy synthetic sessions (all four hand/digit combinations, plus harsher noise) with
every threshold switched off, then replays :func:`autolabel.label.quality_reasons` over a
grid of thresholds. A fit is *bad* when its tip is more than 5 mm from the truth. Prints,
for the defaults and for each grid point, the share of bad fits rejected (want ≥ 90 %) and
of good fits rejected (want ≤ 5 %).

    python benchmarks/bench_flags.py [--frames 24] [--quick]
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from autolabel import synth
from autolabel.datasets import load
from autolabel.label import LabelSettings, QualitySettings, label_sessions, neighbour_jumps, quality_reasons

BAD_MM = 5.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--quick", action="store_true", help="two sessions of 12 frames")
    args = ap.parse_args()
    n = 12 if args.quick else args.frames
    combos = [("right", "index"), ("left", "thumb")] if args.quick else [
        ("right", "index"), ("left", "index"), ("right", "thumb"), ("left", "thumb")]
    harsh = synth.MaskNoise(boundary_px=3.0, grow_px=3, blobs=3, holes=3)
    print(f"device {jax.devices()[0]}; {n} frames per session; bad = tip error > {BAD_MM} mm")
    tmp = Path(tempfile.mkdtemp(prefix="bench_flags_"))
    sessions, truths = [], {}
    specs = [(h, d, synth.MaskNoise(), 0) for h, d in combos] + [(h, d, harsh, 1) for h, d in combos[:2]]
    for k, (hand, digit, noise, seed) in enumerate(specs):
        name = f"s{k}_{hand}_{digit}_{'harsh' if noise is harsh else 'noisy'}"
        truths[name] = synth.make_session(tmp / name, hand, digit, "tap", n, noise=noise, seed=seed, rgb=True)
        sessions.append(tmp / name)
    off = QualitySettings(min_iou=0.0, max_tip_error_px=np.inf, max_jump_mm=np.inf)
    settings = dataclasses.replace(LabelSettings(), quality=off)
    t0 = time.perf_counter()
    label_sessions(sessions, tmp / "all.parquet", settings, progress=False)
    print(f"labelled {len(sessions)} sessions in {time.perf_counter() - t0:.0f} s")
    d = load(tmp / "all.parquet")
    fitted = np.isfinite(d["loss"])
    err = np.full(len(fitted), np.nan)
    jumps = np.zeros(len(fitted))
    for name, tr in truths.items():
        rows = np.flatnonzero(d["session"] == name)
        rows = rows[np.argsort(d["index"][rows])]
        idx = {s: i for i, s in enumerate(tr.stems)}
        for r in rows:
            if fitted[r]:
                err[r] = np.linalg.norm(d["tip"][r] - tr.tip[idx[d["frame"][r]]])
        jumps[rows] = neighbour_jumps(d["tip"][rows], fitted[rows])
    bad = fitted & (err > BAD_MM)
    good = fitted & (err <= BAD_MM)
    print(f"fitted {fitted.sum()} of {len(fitted)}: {bad.sum()} bad, {good.sum()} good; "
          f"tip error median {np.nanmedian(err):.2f} mm, p95 {np.nanpercentile(err, 95):.2f} mm")

    def rates(q: QualitySettings):
        rejected = np.array([
            bool(quality_reasons(d["result"][i], True, (d["iou_rear"][i], d["iou_top"][i]),
                                 (d["tip_error_2d_rear"][i], d["tip_error_2d_top"][i]), jumps[i], q))
            if fitted[i] else True for i in range(len(fitted))
        ])
        rb = rejected[bad].mean() if bad.any() else float("nan")
        rg = rejected[good].mean() if good.any() else float("nan")
        return rb, rg

    rb, rg = rates(QualitySettings())
    q0 = QualitySettings()
    print(f"defaults (min_iou {q0.min_iou}, max_tip_error_px {q0.max_tip_error_px}, max_jump_mm {q0.max_jump_mm}): "
          f"bad rejected {rb:.1%}, good rejected {rg:.1%}")
    print(f"{'min_iou':>8} {'tip_px':>7} {'jump_mm':>8} {'bad_rej':>8} {'good_rej':>9}")
    best = None
    for mi, tp, jm in itertools.product((0.6, 0.7, 0.75, 0.8, 0.85), (4.0, 6.0, 8.0, 12.0), (8.0, 12.0, 20.0)):
        rb, rg = rates(QualitySettings(mi, tp, jm))
        print(f"{mi:8.2f} {tp:7.1f} {jm:8.1f} {rb:8.1%} {rg:9.1%}")
        if (np.isnan(rb) or rb >= 0.9) and (best is None or rg < best[-1]):
            best = (mi, tp, jm, rb, rg)
    if best:
        print(f"best meeting ≥ 90 % bad rejected: min_iou {best[0]}, max_tip_error_px {best[1]}, "
              f"max_jump_mm {best[2]}: bad {best[3]:.1%}, good {best[4]:.1%}")


if __name__ == "__main__":
    main()
