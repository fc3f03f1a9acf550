"""Quality flags vs ground truth: how well the thresholds separate good labels from bad ones.

Labels noisy synthetic sessions (all four hand/digit combinations, with the default and with
harsher mask noise) with every threshold switched off, then replays
:func:`autolabel.quality.judge_track` (fit checks → smoothing → label check) over a grid of
thresholds, on the same chunks and context as :func:`~autolabel.label.label_sessions`.

A frame is *bad* when its label, the tip its row carries (the smoothed track at that frame;
a fit that failed the fit checks is left out of the track), is more than 5 mm from the
truth. Prints, for the defaults and for each grid point, the share of bad labels rejected
(want ≥ 90 %) and of good ones rejected (want ≤ 5 %); then the same for each frame's own
fit (``tip_fit``), which is what the fit checks alone see; and the errors of the labels
written.

    python benchmarks/bench_flags.py [--frames 48] [--quick] [--data DIR]

Measured (2026-12-13, 2-core CPU, 8 × 48 frames; the four noisy sessions have gross
segmentation failures in 5 % of views, the four harsh ones poorer masks throughout): with
the defaults, 3 labels more than 5 mm off, all rejected, and 5.0 % of the good ones
rejected; 362 of 384 accepted, their error median 1.63 mm, p95 3.60 mm, max 4.80 mm.
Without the failures: 2 bad labels, both rejected, 2.1 % of good ones; 374 accepted, p95
3.59 mm. Each frame's own fit is another matter: of the fits more than 5 mm off only 19 %
are rejected, because the checks that would reject them (IoU, trend at a few mm) remove
good fits with them, and the smoothed labels are worse for it; such fits are smoothed
instead. Labelling 3.2 frames/s, compilation included. Again on 2026-12-16 (the same
sessions; the pipeline has changed since): 5 bad labels, all rejected, 5.6 % of good ones
rejected, 354 of 380 fitted accepted, median 1.59 mm, p95 3.49 mm, max 4.78 mm; the same with
``min_confirming`` 1 (the neighbour rule of before) as with its default 3. Since the rows
carry the front end's evidence (``autolabel.datasets.EVIDENCE_COLUMNS``) the replay judges
all of it, not the ray gap alone: on 2026-12-24, 5 bad labels, all rejected, 5.6 % of good
ones rejected, 354 of 380 fitted accepted, median 1.59 mm, p95 3.57 mm, max 4.78 mm.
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
from autolabel.fit import USABLE_RESULTS
from autolabel.label import LabelSettings, label_sessions
from autolabel.quality import FrontEvidence, QualitySettings, judge_track

BAD_MM = 5.0
OFF = QualitySettings(min_iou=0.0, max_tip_error_px=np.inf, max_jump_mm=np.inf, max_trend_ratio=np.inf,
                      min_trend_mm=np.inf, max_label_sigma_mm=np.inf, min_skin=0.0, max_ray_gap_mm=np.inf,
                      min_confirming=0)


def auc(x: np.ndarray, bad: np.ndarray, good: np.ndarray) -> float:
    """P(figure of a bad frame > figure of a good one): 1 separates perfectly, 0.5 not at all."""
    xb, xg = x[bad], x[good]
    if not len(xb) or not len(xg):
        return float("nan")
    return float(np.mean(xb[:, None] > xg[None, :]) + 0.5 * np.mean(xb[:, None] == xg[None, :]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--quick", action="store_true", help="two sessions of 16 frames")
    ap.add_argument("--data", type=Path, help="a folder for the sessions and their dataset; "
                    "one that holds them from an earlier run is replayed without labelling again")
    args = ap.parse_args()
    n = 16 if args.quick else args.frames
    combos = [("right", "index"), ("left", "thumb")] if args.quick else [
        ("right", "index"), ("left", "index"), ("right", "thumb"), ("left", "thumb")]
    # An ordinary segmenter that now and then fails grossly at the tip, and a poor one.
    noisy = synth.MaskNoise(failures=0.05)
    harsh = synth.MaskNoise(boundary_px=3.0, grow_px=3, blobs=3, holes=3)
    print(f"device {jax.devices()[0]}; {n} frames per session; bad = more than {BAD_MM} mm from the truth")
    tmp = args.data or Path(tempfile.mkdtemp(prefix="bench_flags_"))
    base = LabelSettings()
    specs = [(h, d, noisy, 0) for h, d in combos] + [(h, d, harsh, 1) for h, d in combos]
    names = [f"s{k}_{h}_{d}_{'harsh' if noise is harsh else 'noisy'}" for k, (h, d, noise, _) in enumerate(specs)]
    if (tmp / "all.parquet").exists():
        truths = {name: synth.load_truth(tmp / name) for name in names}
        print(f"replaying the dataset of {tmp}")
    else:
        truths = {name: synth.make_session(tmp / name, hand, digit, "tap", n, noise=noise, seed=seed, rgb=True)
                  for name, (hand, digit, noise, seed) in zip(names, specs, strict=True)}
        t0 = time.perf_counter()
        label_sessions([tmp / name for name in names], tmp / "all.parquet", dataclasses.replace(base, quality=OFF),
                       progress=False)
        seconds = time.perf_counter() - t0
        print(f"labelled {len(names)} sessions, {n * len(names)} frames, in {seconds:.0f} s "
              f"({n * len(names) / seconds:.1f} frames/s, compilation included)")
    d = load(tmp / "all.parquet")
    fitted = np.isfinite(d["loss"]) | (d["result"] == "not_fitted")  # refused frames are up for a fit too
    true_tip = np.full((len(fitted), 3), np.nan)
    tracks = []  # (rows of the track, which of them the chunk writes), as label_sessions judges them
    for name, tr in truths.items():
        rows = np.flatnonzero(d["session"] == name)
        rows = rows[np.argsort(d["index"][rows])]
        true_tip[rows] = tr.tip[[tr.stems.index(f) for f in d["frame"][rows]]]
        for start in range(0, len(rows), base.chunk):
            lo, hi = max(0, start - base.context), min(len(rows), start + base.chunk + base.context)
            own = np.zeros(hi - lo, bool)
            own[start - lo : start - lo + base.chunk] = True
            tracks.append((rows[lo:hi], own))
    failures = ["" if r in USABLE_RESULTS else r for r in d["result"]]
    ious = np.stack([d["iou_rear"], d["iou_top"]], axis=1)
    # What the front end measured (skin, tip caps, widths, the views' ray gap), as the rows carry it.
    evidence = FrontEvidence.from_columns(d)
    tip_err = np.stack([d["tip_error_2d_rear"], d["tip_error_2d_top"]], axis=1)

    def replay(q: QualitySettings):
        """Judge the tracks: ``(accepted (N,), labels (N, 3), label_sigma (N,))`` as label_sessions writes them."""
        accepted = np.zeros(len(fitted), bool)
        labels = np.full((len(fitted), 3), np.nan)
        sigma = np.full(len(fitted), np.nan)
        for rows, own in tracks:
            v = judge_track(d["tip_fit"][rows], fitted[rows], [failures[i] for i in rows], ious[rows], tip_err[rows],
                            q, base.smooth, evidence=evidence[rows])
            acc = v.accepted
            w = rows[own]
            accepted[w] = acc[own]
            labels[w] = v.tips[own]
            sigma[w] = v.label_sigma_mm[own]
        return accepted, labels, sigma

    fit_err = np.linalg.norm(d["tip_fit"] - true_tip, axis=1)
    bad_fit, good_fit = fitted & (fit_err > BAD_MM), fitted & (fit_err <= BAD_MM)
    print(f"fitted {fitted.sum()} of {len(fitted)}; their own fits: error median {np.nanmedian(fit_err):.2f} mm, "
          f"p95 {np.nanpercentile(fit_err, 95):.2f} mm, {bad_fit.sum()} more than {BAD_MM} mm off")

    def rates(q: QualitySettings):
        accepted, labels, sigma = replay(q)
        err = np.linalg.norm(labels - true_tip, axis=1)
        bad, good = fitted & (err > BAD_MM), fitted & (err <= BAD_MM)
        return dict(bad=bad.sum(), rb=np.mean(~accepted[bad]) if bad.any() else np.nan, rg=np.mean(~accepted[good]),
                    fb=np.mean(~accepted[bad_fit]) if bad_fit.any() else np.nan, fg=np.mean(~accepted[good_fit]),
                    err=err, accepted=accepted, sigma=sigma, badmask=bad, goodmask=good)

    def summary(q: QualitySettings, title: str):
        r = rates(q)
        print(f"{title}:")
        print(f"  labels: {r['bad']} bad; bad rejected {r['rb']:.1%}, good rejected {r['rg']:.1%}")
        print(f"  own fits: bad rejected {r['fb']:.1%}, good rejected {r['fg']:.1%}")
        acc = r["accepted"]
        e = r["err"][acc]
        print(f"  labels written as accepted: {acc.sum()} of {fitted.sum()} fitted, "
              f"error median {np.median(e):.2f} mm, "
              f"p95 {np.percentile(e, 95):.2f} mm, max {e.max():.2f} mm, > {BAD_MM} mm: {np.sum(e > BAD_MM)}")
        for name in truths:
            k = acc & (d["session"] == name)
            print(f"    {name:24s} accepted {k.sum():3d}/{np.sum(fitted & (d['session'] == name)):3d}  "
                  f"median {np.median(r['err'][k]):.2f} mm  p95 {np.percentile(r['err'][k], 95):.2f} mm")

    q0 = QualitySettings()
    summary(q0, f"defaults {q0}")
    # The neighbour rule as it was (one passing neighbour confirms a fit), for comparison.
    summary(dataclasses.replace(q0, min_confirming=1), "the defaults with min_confirming=1")
    # How well each figure alone separates bad labels (flags off: every fit smoothed) from good ones.
    r_off = rates(OFF)
    figures = {
        "min IoU": -np.min(ious, axis=1), "max 2D tip error": np.max(tip_err, axis=1),
        "loss": d["loss"], "label sigma": np.nan_to_num(r_off["sigma"], nan=0.0),
    }
    print("with every check off: " + ", ".join(
        f"AUC of {k} {auc(x, r_off['badmask'], r_off['goodmask']):.2f}" for k, x in figures.items())
        + f" ({r_off['bad']} bad labels)")

    print(f"{'min_iou':>8} {'tip_px':>7} {'jump_mm':>8} {'trend_x':>8} {'sigma_mm':>9} "
          f"{'bad':>4} {'bad_rej':>8} {'good_rej':>9} {'fit_bad_rej':>12} {'fit_good_rej':>13}")
    best = None
    grid = itertools.product((0.0, 0.3, 0.5), (8.0, 12.0, np.inf), (12.0, 30.0, np.inf), (3.0, 5.0, np.inf),
                             (3.0, 3.5, 4.0, np.inf))
    for mi, tp, jm, tx, sg in grid:
        q = dataclasses.replace(q0, min_iou=mi, max_tip_error_px=tp, max_jump_mm=jm, max_trend_ratio=tx,
                                max_label_sigma_mm=sg)
        r = rates(q)
        print(f"{mi:8.2f} {tp:7.1f} {jm:8.1f} {tx:8.1f} {sg:9.1f} {r['bad']:4d} {r['rb']:8.1%} {r['rg']:9.1%} "
              f"{r['fb']:12.1%} {r['fg']:13.1%}")
        if (np.isnan(r["rb"]) or r["rb"] >= 0.9) and (best is None or r["rg"] < best[1]["rg"]):
            best = (q, r)
    if best:
        q, r = best
        print(f"least good rejected with ≥ 90 % of bad labels rejected: {q}: bad {r['rb']:.1%}, good {r['rg']:.1%}")


if __name__ == "__main__":
    main()
