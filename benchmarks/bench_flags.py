"""Quality flags vs ground truth: how well do the thresholds separate good fits from bad ones?

Labels noisy synthetic sessions (all four hand/digit combinations, with the default and with
harsher noise) with
every threshold switched off, then replays :func:`autolabel.label.quality_reasons` over a
grid of thresholds. A fit is *bad* when its tip (the frame's own fit, ``tip_fit``: flags judge
fits before temporal smoothing) is more than 5 mm from the truth. Prints,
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

from autolabel import smooth, synth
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
    specs = [(h, d, synth.MaskNoise(), 0) for h, d in combos] + [(h, d, harsh, 1) for h, d in combos]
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
    trends = np.full(len(fitted), np.nan)
    session_rows, true_tips = {}, np.full((len(fitted), 3), np.nan)
    for name, tr in truths.items():
        rows = np.flatnonzero(d["session"] == name)
        rows = rows[np.argsort(d["index"][rows])]
        idx = {s: i for i, s in enumerate(tr.stems)}
        for r in rows:
            if fitted[r]:
                err[r] = np.linalg.norm(d["tip_fit"][r] - tr.tip[idx[d["frame"][r]]])
                true_tips[r] = tr.tip[idx[d["frame"][r]]]
        jumps[rows] = neighbour_jumps(d["tip_fit"][rows], fitted[rows])
        # One chunk per session here (label_sessions computes it within each chunk).
        trends[rows] = smooth.trend_residuals(d["tip_fit"][rows], fitted[rows], QualitySettings().trend_half_window)
        session_rows[name] = rows
    bad = fitted & (err > BAD_MM)
    good = fitted & (err <= BAD_MM)
    print(f"fitted {fitted.sum()} of {len(fitted)}: {bad.sum()} bad, {good.sum()} good; "
          f"tip error median {np.nanmedian(err):.2f} mm, p95 {np.nanpercentile(err, 95):.2f} mm")

    def rejected_by(q: QualitySettings) -> np.ndarray:
        return np.array([
            bool(quality_reasons(d["result"][i], True, (d["iou_rear"][i], d["iou_top"][i]),
                                 (d["tip_error_2d_rear"][i], d["tip_error_2d_top"][i]), jumps[i], q,
                                 trend_mm=trends[i]))
            if fitted[i] else True for i in range(len(fitted))
        ])

    def rates(q: QualitySettings):
        rejected = rejected_by(q)
        rb = rejected[bad].mean() if bad.any() else float("nan")
        rg = rejected[good].mean() if good.any() else float("nan")
        return rb, rg

    def label_errors(q: QualitySettings) -> np.ndarray:
        """Errors (mm) of the labels written with ``q``: accepted fits, smoothed as label_sessions does."""
        accepted = ~rejected_by(q)
        out = []
        for rows in session_rows.values():
            R = d["rotation"][rows].astype(np.float64)  # only the tips are compared
            _, tips_s, _ = smooth.smooth_poses(R, d["tip_fit"][rows].astype(np.float64), accepted[rows])
            out.append(np.linalg.norm(tips_s - true_tips[rows], axis=1)[accepted[rows]])
        return np.concatenate(out)

    # How well each figure alone separates bad fits from good (AUC: 1 = perfectly, 0.5 = not).
    figures = {
        "min IoU": -np.minimum(d["iou_rear"], d["iou_top"]),
        "max 2D tip error": np.maximum(d["tip_error_2d_rear"], d["tip_error_2d_top"]),
        "jump": jumps, "trend": np.nan_to_num(trends), "loss": d["loss"], "steps": d["steps"].astype(float),
    }
    for fname, x in figures.items():
        xb, xg = x[bad], x[good]
        auc = np.mean(xb[:, None] > xg[None, :]) + 0.5 * np.mean(xb[:, None] == xg[None, :]) if bad.any() else np.nan
        print(f"AUC of {fname}: {auc:.2f}")

    q0 = QualitySettings()
    rb, rg = rates(q0)
    print(f"defaults (min_iou {q0.min_iou}, max_tip_error_px {q0.max_tip_error_px}, max_jump_mm {q0.max_jump_mm}, "
          f"max_trend_mm {q0.max_trend_mm}): bad fits rejected {rb:.1%}, good fits rejected {rg:.1%}")
    le = label_errors(q0)
    print(f"labels written with the defaults (accepted fits, then smoothed): {len(le)}, error median "
          f"{np.median(le):.2f} mm, p95 {np.percentile(le, 95):.2f} mm, > {BAD_MM} mm: {np.sum(le > BAD_MM)}")
    print(f"{'min_iou':>8} {'tip_px':>7} {'jump_mm':>8} {'trend_mm':>9} {'bad_rej':>8} {'good_rej':>9}")
    best = None
    grid = itertools.product((0.6, 0.7, 0.8), (6.0, 8.0, 12.0), (8.0, 12.0), (3.0, 4.0, 5.0, 6.0, 8.0, np.inf))
    for mi, tp, jm, tm in grid:
        rb, rg = rates(QualitySettings(mi, tp, jm, tm))
        print(f"{mi:8.2f} {tp:7.1f} {jm:8.1f} {tm:9.1f} {rb:8.1%} {rg:9.1%}")
        if (np.isnan(rb) or rb >= 0.9) and (best is None or rg < best[-1]):
            best = (mi, tp, jm, tm, rb, rg)
    if best:
        print(f"best meeting ≥ 90 % bad rejected: min_iou {best[0]}, max_tip_error_px {best[1]}, "
              f"max_jump_mm {best[2]}, max_trend_mm {best[3]}: bad {best[4]:.1%}, good {best[5]:.1%}")


if __name__ == "__main__":
    main()
