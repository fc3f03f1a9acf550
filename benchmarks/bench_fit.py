"""Accuracy and speed of the pose fit on synthetic sessions (prints; asserts nothing).

Sessions: the paper's rig (:func:`autolabel.synth.paper_rig`), tap motion, both hands and
both digits, with clean masks and with :class:`autolabel.synth.MaskNoise` (a segmenter's
kind of errors). The figures that count use the realistic path: the session's full-finger
masks → :func:`autolabel.targets.prepare_frame` (2D tips, refined distal masks, θ) →
:func:`autolabel.targets.frame_targets` (targets, geometric starts) →
:func:`autolabel.fit.fit_sequence`. The ``truth-tips`` row builds the targets from the
session's ground truth instead (distal masks, projected tip vertex): it isolates the fitter
from the mask and tip stages.

Per session and variant: tip-vertex error (median, p95, max, mm), full rotation error
(geodesic, degrees), steps per frame, frames whose solve did not succeed, and frames/s of
the fit alone after compilation (one chunk is fitted first to compile; the whole session is
then timed). Variants, all against the default settings (``base``: Levenberg–Marquardt,
two stages with ``beta_final=0.3`` (warm frames: the second only), tolerances 3e-2, paper
weight map, matched target, runs of 16 frames):

* solvers: ``scaled-gn`` (Gauss–Newton, :class:`~autolabel.fit.CurvatureStep` step
  lengths), ``gn`` (plain Gauss–Newton), ``bfgs``, ``gd`` (the paper's gradient descent).
  Against the base (two runs, 2026-12-24, 30 frames, 4 combos): ``gn`` took the same steps
  to 0.1 a frame, every tip median within 0.01 mm; ``scaled-gn`` took 6.7 against 7.9 steps
  a frame (clean masks) and 10.3 against 13.0 (noisy), the pooled tip median 0.306 → 0.327
  mm (clean) and 2.051 → 2.058 mm (noisy), rotation medians 3.99 → 4.04° and 16.53 →
  16.68°, no failure; every row's tip median within 0.03 mm but noisy right index's, 2.241
  → 2.347 mm, more than a default may lose (0.05 mm), so it is not the default. Its fits/s:
  1.30× and 1.20× in one run, 1.01× and 1.20× in the other (this machine's speed swung 2×
  between rows that day). Stretching its step up to 4× or 8× (``max_step_scale``) gave no
  fewer steps (7.1–7.2 and 10.4–10.6);
* ``cold``: ``restart_every=1``, every frame from its geometric initialisation;
* ``rescore=all``: ``rescore_margin=0``, every frame's start hypotheses scored (by default
  a frame that follows a usable fit scores them only where its warm start is in doubt,
  :class:`~autolabel.fit.TrackingSettings`); the fit's time includes the scoring;
* ``one-stage``: ``beta_final=None``, the paper's tip term to the end;
* ``w=tip``: ``LossSettings(weight="tip")``; ``binary``: ``LossSettings(target="binary")``;
* ``no-care``: ``LossSettings(uncertain_beyond=None)``, the refined mask fitted everywhere
  (the paper), instead of leaving out the finger pixels far from the tip;
* ``no-prior``: no temporal prior on warm-started frames (the paper's independent fits);
* ``velocity``: warm starts turned on at the previous frames' rate (``TrackingSettings.predict``);
* ``window=48``, ``window=32``: a smaller silhouette window (samples a side; the sample
  pitch grows to keep the mask in view), a cheaper Jacobian at a coarser pitch;
* ``faces=48``, ``faces=32``, ``faces=24``: more or fewer faces per culling tile
  (:attr:`~autolabel.rasterizer.SilhouetteSettings.faces_per_tile`, default 40; 48 was the
  former default), a cheaper Jacobian with fewer as long as no unsaturated tile has more
  faces in reach;
* ``mesh=200``, ``mesh=160``, ``mesh=160/faces=32``, ``mesh=120/faces=24``: a coarser
  fitting mesh, the same analytic phalanx meshed with ~N faces (``target_faces`` of
  :func:`~autolabel.meshes.builtin`, 260 by default; the sessions are still drawn from the
  260-face one), with the default or fewer faces per tile. One run (2026-12-17, 30 frames, 4
  combos; pooled clean / noisy): the fit 1.16 / 1.06× as fast with 200 faces, 1.19 / 1.12×
  with 160, 1.33 / 1.38× with 160 and 32 a tile, 1.80 / 1.84× with 120 and 24 a tile; but
  the clean tip median 0.306 mm became 0.455, 0.570, 0.570 and 0.668 mm and the rotation
  median 3.99° became 6.1–11.0°: a coarser polygon is another shape, which the fit matches
  with a shifted pose. Not taken. ``faces=32`` in the same run: 1.28 / 1.29× the fit rate,
  every row's tip median within 0.003 mm of the base; but ``bench_rasterizer.py`` gave the
  two-view Jacobian only 1.07–1.12× cheaper (6.72 → 6.29 ms with ``lax.map``, max |ΔA| to the
  dense reference 2e-4 → 4e-3), and ``bench_label.py --baseline`` (``--short 64 --long 256
  --repeat 2``) 17.89 → 18.32 frames/s end to end (1.02×, within its scatter), the fit stage
  57 → 56.5 ms a frame. Not taken either;
* ``tiles=all``: every tile of the window evaluated (``contour_tiles`` = all, as before
  contour culling; by default only the 160 tiles nearest the contour are). One run (30
  frames, 4 combos): every error and step count identical; the default fitted 1.51×
  (clean) and 1.30× (noisy) as fast;
* ``norm=rms``: ``residual_norm="rms"``, the RMS of the residuals' change within the
  Cauchy tolerances (by default every residual's, optimistix's test);
* ``tol=0.06``: looser Cauchy tolerances (default 3e-2); ``steps=8``: at most 8 steps a
  stage (default 15). Both trade accuracy for steps: on one run (30 frames, 4 combos)
  1.25–1.34× and 1.13–1.28× the fit rate, tip medians within 0.05 mm of the base on every
  row but clean left-thumb p95 0.39 → 0.62 and 0.61 mm; not taken;
* ``sigma=1.5``, ``sigma=2``: a blurrier silhouette and matched target (σ in px², default
  1): the loss's basin widens with the edge, so each step goes further. Two runs
  (2026-12-24, 30 frames, 4 combos; pooled clean / noisy): σ = 2 took 0.91 / 0.80× the
  steps, 1.26–1.40 / 1.28–1.31× the fit rate, tip medians 0.306 → 0.321 and 2.051 → 1.985
  mm, p95 1.21 → 1.12 and 3.96 → 3.71 mm; but two rows lost more than 0.05 mm (clean right
  index 0.216 → 0.288, noisy right thumb 2.043 → 2.102). σ = 1.5: 0.93 / 0.90× the steps,
  1.09 / 1.12× the rate, every row within 0.035 mm, tip medians 0.319 and 2.010 mm. Through
  ``autolabel label`` with σ = 1.5 (raw sessions of ``bench_raw.py``, seed 0, and 96
  frames of two sessions with noisy given masks) the accepted labels' median went 0.65 →
  0.66 mm (learned), 0.62 → 0.65 (built-in) and 1.20 → 1.33 mm (given masks), with 474 →
  469 and 445 → 443 accepted. The rasterizer stays exact enough at σ = 2 (its fast path
  against the dense reference: max |ΔA| 3.7e-4, ‖ΔJ‖/‖J‖ 2.3e-4, ``bench_rasterizer.py
  --sigma 2``). Not taken;
* ``warm-both``: warm-started frames run both stages too (by default they skip the first,
  tip-guided one);
* ``smoothed``: the base fits smoothed in time (:mod:`autolabel.smooth`) over the frames
  with a usable fit, as ``autolabel label`` writes them (the strength is chosen per session
  from the fits' scatter); not timed again (its fps is the base fit's);
* ``truth-tips``: targets from the ground truth (extra): the exact distal masks and the
  projected tip vertex, so the same figures for clean and noisy sessions; it measures the
  fitter alone, not the masks → tips stage.

    python benchmarks/bench_fit.py [--frames 30] [--quick] [--variants base,gn,...]

With each tile's faces chosen by a bisected distance threshold instead of ``jax.lax.top_k``
(2026-12-25, ``--quick --variants base``, against dd0dd28 alternating twice, a pure-Python
loop of 10⁷ additions 1.0 s): every row's errors, steps and failures identical to the third
decimal (pooled tip medians 0.295 / 2.252 mm clean / noisy); the fit 9.50 and 8.73 → 10.13
and 13.06 frames/s on clean masks, 5.97 and 5.53 → 6.25 and 7.13 on noisy ones.

Runs unchanged on CPU and GPU (timings use ``block_until_ready``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from autolabel import fit, smooth, synth  # noqa: E402
from autolabel.meshes import MeshArrays, builtin  # noqa: E402
from autolabel.meshes._builtin import DEFAULT_FACES  # noqa: E402

import _common as C  # noqa: E402

TARGET_FPS = 30.0
MAXED = [fit.RESULT_NAMES.index(n) for n in fit.USABLE_RESULTS if "max_steps" in n]  # usable: the best iterate
COMBOS = (("right", "index"), ("left", "index"), ("right", "thumb"), ("left", "thumb"))
VARIANTS = ("base", "smoothed", "gn", "bfgs", "gd", "cold", "rescore=all", "one-stage", "w=tip", "binary", "no-care",
            "no-prior", "warm-both", "velocity", "window=48", "window=32", "faces=48", "faces=32",
            "faces=24", "mesh=200", "mesh=160", "mesh=160/faces=32", "mesh=120/faces=24", "tiles=all", "norm=rms",
            "tol=0.06", "steps=8", "sigma=1.5", "sigma=2", "scaled-gn", "truth-tips")


def variant(name: str, base: fit.FitSettings) -> tuple[fit.FitSettings, str, int]:
    """Return the settings of a variant, the source of its targets and its fitting mesh's faces."""
    r = dataclasses.replace
    if name.startswith("mesh="):  # "mesh=N" or "mesh=N/faces=K": the built-in shape meshed with ~N faces
        faces, *rest = name.removeprefix("mesh=").split("/")
        settings = variant(rest[0], base)[0] if rest else base
        return settings, "detected", int(faces)
    table = {
        "base": (base, "detected"),
        "smoothed": (base, "detected"),
        "gn": (r(base, solver=r(base.solver, method="gn")), "detected"),
        "bfgs": (r(base, solver=r(base.solver, method="bfgs")), "detected"),
        "scaled-gn": (r(base, solver=r(base.solver, method="scaled-gn")), "detected"),
        "gd": (r(base, solver=r(base.solver, method="gd")), "detected"),
        "cold": (r(base, tracking=r(base.tracking, restart_every=1)), "detected"),
        "rescore=all": (r(base, tracking=r(base.tracking, rescore_margin=0.0)), "detected"),
        "one-stage": (r(base, stages=r(base.stages, beta_final=None)), "detected"),
        "w=tip": (r(base, loss=r(base.loss, weight="tip")), "detected"),
        "binary": (r(base, loss=r(base.loss, target="binary")), "detected"),
        "no-care": (r(base, loss=r(base.loss, uncertain_beyond=None)), "detected"),
        "no-prior": (r(base, tracking=r(base.tracking, prior_per_rad2=0.0, prior_per_mm2=0.0)), "detected"),
        "warm-both": (r(base, stages=r(base.stages, warm_skips_first_stage=False)), "detected"),
        "velocity": (r(base, tracking=r(base.tracking, predict="velocity")), "detected"),
        "window=48": (r(base, silhouette=r(base.silhouette, window=48)), "detected"),
        "window=32": (r(base, silhouette=r(base.silhouette, window=32)), "detected"),
        "faces=48": (r(base, silhouette=r(base.silhouette, faces_per_tile=48)), "detected"),
        "faces=32": (r(base, silhouette=r(base.silhouette, faces_per_tile=32)), "detected"),
        "faces=24": (r(base, silhouette=r(base.silhouette, faces_per_tile=24)), "detected"),
        "truth-tips": (base, "truth"),
        "tiles=all": (r(base, silhouette=r(base.silhouette, contour_tiles=base.silhouette.tiles)), "detected"),
        "norm=rms": (r(base, solver=r(base.solver, residual_norm="rms")), "detected"),
        "tol=0.06": (r(base, solver=r(base.solver, rtol=0.06, atol=0.06)), "detected"),
        "steps=8": (r(base, solver=r(base.solver, max_steps=8)), "detected"),
        "sigma=1.5": (r(base, silhouette=r(base.silhouette, sigma=1.5)), "detected"),
        "sigma=2": (r(base, silhouette=r(base.silhouette, sigma=2.0)), "detected"),
    }
    return (*table[name], DEFAULT_FACES)


def run_fit(mesh_arrays, cams, frames, settings, compiled: set, faces: int):
    """Compile on one call's worth of frames (once per settings), then time the whole session.

    Every session has the same shapes (window, mesh size, chunk), so one compilation serves
    them all; ``compile_s`` is that first call (compilation plus one chunk), 0 afterwards.
    """
    compile_s = 0.0
    if (settings, faces) not in compiled:
        k = min(int(frames.valid.shape[0]), settings.tracking.restart_every)
        head = jax.tree.map(lambda x: x[:k], frames)
        t0 = time.perf_counter()
        jax.block_until_ready(fit.fit_sequence(mesh_arrays, cams, head, settings).loss)
        compile_s = time.perf_counter() - t0
        compiled.add((settings, faces))
    t0 = time.perf_counter()
    out = fit.fit_sequence(mesh_arrays, cams, frames, settings)
    jax.block_until_ready(out.loss)
    return out, time.perf_counter() - t0, compile_s


def fmt_row(cells, widths):
    pairs = enumerate(zip(cells, widths, strict=True))
    return "  ".join(str(c).rjust(w) if i else str(c).ljust(w) for i, (c, w) in pairs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=None, help="frames per session (default 30; 12 with --quick)")
    ap.add_argument("--quick", action="store_true", help="fewer frames, right index + left thumb only")
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma list of {VARIANTS}")
    ap.add_argument("--combos", default=None, help="comma list of hand-digit, e.g. right-index,left-thumb")
    ap.add_argument("--noise", default="clean,noisy", help="clean, noisy or both")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--window", type=int, default=None, help="silhouette window (default: FitSettings')")
    args = ap.parse_args(argv)
    n_frames = args.frames or (12 if args.quick else 30)
    variants = [v for v in args.variants.split(",") if v]
    for v in variants:
        if v not in VARIANTS:
            ap.error(f"unknown variant {v!r}; choose from {VARIANTS}")
    combos = COMBOS if not args.quick else (("right", "index"), ("left", "thumb"))
    if args.combos:
        combos = tuple(tuple(c.split("-")) for c in args.combos.split(","))
    noises = [n for n in args.noise.split(",") if n]

    base = fit.FitSettings()
    if args.window:
        base = dataclasses.replace(base, silhouette=dataclasses.replace(base.silhouette, window=args.window))
    print(f"jax {jax.__version__}, devices: {jax.devices()}")
    print(f"base settings: {base}")
    print(f"sessions: tap motion, {n_frames} frames, {', '.join('-'.join(c) for c in combos)}; masks {noises}; "
          f"noise = {synth.MaskNoise()}")
    print(f"variants: {variants}\n")

    rows = []  # dicts
    compiled: set = set()
    tmp = tempfile.TemporaryDirectory(prefix="bench_fit_")
    for noise_name in noises:
        noise = synth.MaskNoise() if noise_name == "noisy" else None
        for hand, digit in combos:
            truth = synth.make_session(
                Path(tmp.name) / f"{noise_name}_{hand}_{digit}", hand, digit, "tap", n_frames,
                noise=noise, seed=args.seed, rgb=False,
            )
            rig = C.load_session_rig(truth)
            cams = rig.stacked(C.VIEWS)
            cache, fitted = {}, {}
            for name in variants:
                settings, source, faces = variant(name, base)
                mesh = builtin(digit, target_faces=faces)  # the session is drawn from the default mesh
                ma = MeshArrays.from_mesh(mesh)
                key = (settings.loss, settings.silhouette, source, faces)
                if key not in cache:
                    t0 = time.perf_counter()
                    frames, ok, tip_px_error = C.build_frames(truth, rig, mesh, ma, settings, source)
                    jax.block_until_ready(frames)
                    cache[key] = (frames, ok, tip_px_error, (time.perf_counter() - t0) / n_frames)
                frames, good, tip_px_error, prep_s = cache[key]
                if name == "smoothed" and key in fitted:
                    out, fit_s, compile_s = fitted[key]
                else:
                    out, fit_s, compile_s = run_fit(ma, cams, frames, settings, compiled, faces)
                    fitted.setdefault(key, (out, fit_s, 0.0))
                tip_e, rot_e = C.pose_errors(out.pose, truth, mesh)
                steps = np.asarray(out.steps)
                res = np.asarray(out.result)
                usable = np.asarray(out.usable)
                if name == "smoothed":
                    R = np.asarray(out.pose.rotation, np.float64)
                    tips = (np.einsum("nij,j->ni", R, np.asarray(mesh.tip, np.float64))
                            + np.asarray(out.pose.translation))
                    use = good & usable
                    h = smooth.choose_half_window(tips, use)
                    R_s, tips_s = smooth.smooth_rotations(R, use, h), smooth.smooth_track(tips, use, h)
                    tip_e = np.linalg.norm(tips_s - truth.tip, axis=1)
                    rot_e = C.rotation_error_deg(R_s, truth.rotation)
                row = dict(
                    masks=noise_name, combo=f"{hand}-{digit}", variant=name,
                    tip_med=np.median(tip_e[good]), tip_p95=np.percentile(tip_e[good], 95), tip_max=tip_e[good].max(),
                    rot_med=np.median(rot_e[good]), rot_p95=np.percentile(rot_e[good], 95),
                    steps=steps[good].mean(), fails=int(np.sum(~usable[good])),
                    maxed=float(np.mean(np.isin(res[good], MAXED))),
                    n=int(good.sum()),
                    no_tip=int(np.sum(~good)), warm=float(np.asarray(out.warm)[good].mean()),
                    fps=n_frames / fit_s, compile_s=compile_s, prep_ms=1e3 * prep_s,
                    tip2d=np.nanmedian(tip_px_error), nan=int(np.sum(~np.isfinite(np.asarray(out.loss)))),
                    tip_all=tip_e[good], rot_all=rot_e[good], steps_all=steps[good], fit_s=fit_s, frames=n_frames,
                )
                rows.append(row)
                print(fmt_row([
                    f"{noise_name}/{hand}-{digit}", name, f"tip {row['tip_med']:.3f}/{row['tip_p95']:.3f} mm",
                    f"rot {row['rot_med']:.2f} deg", f"{row['steps']:.1f} steps", f"fail {row['fails']}/{row['n']}",
                    f"warm {row['warm']:.2f}", f"{row['fps']:.2f} fps",
                    f"(compile + 1 chunk {compile_s:.1f} s)" if compile_s else "",
                ], [20, 10, 22, 14, 11, 10, 9, 10, 26]), flush=True)

    # ------------------------------------------------------------------ tables
    widths = [20, 10, 7, 7, 7, 7, 7, 6, 6, 6, 5, 6, 7, 7]
    head = ["session", "variant", "tip med", "p95", "max", "rot med", "p95", "steps", "fail", "maxed", "warm", "fps",
            "prep ms", "tip2d px"]
    print("\nper session: tip-vertex error (mm) and rotation error (deg) over frames with both tips; steps per "
          "frame (both stages); fail = frames with an unusable solver result; maxed = share that ended at "
          "max_steps (the best iterate is kept); warm = share started from the previous frame; fps = the fit "
          "alone, after compilation; prep = tips + targets per frame; tip2d = median 2D tip error (px)")
    print(fmt_row(head, widths))
    for r in rows:
        print(fmt_row([
            f"{r['masks']}/{r['combo']}", r["variant"], f"{r['tip_med']:.3f}", f"{r['tip_p95']:.3f}",
            f"{r['tip_max']:.3f}", f"{r['rot_med']:.2f}", f"{r['rot_p95']:.2f}", f"{r['steps']:.1f}",
            f"{r['fails']}/{r['n']}", f"{r['maxed']:.2f}", f"{r['warm']:.2f}", f"{r['fps']:.2f}",
            f"{r['prep_ms']:.0f}", f"{r['tip2d']:.2f}",
        ], widths))

    print("\nsummary, frames of all sessions pooled (speed = fps / base fps; steps/base = steps per frame / base's)")
    widths2 = [8, 10, 7, 7, 7, 7, 7, 7, 8, 7, 7, 10]
    print(fmt_row(["masks", "variant", "tip med", "p95", "max", "rot med", "p95", "steps", "fails", "fps", "speed",
                   "steps/base"], widths2))
    for noise_name in noises:
        base_rows = [r for r in rows if r["masks"] == noise_name and r["variant"] == "base"]
        for name in variants:
            rs = [r for r in rows if r["masks"] == noise_name and r["variant"] == name]
            if not rs:
                continue
            tip = np.concatenate([r["tip_all"] for r in rs])
            rot = np.concatenate([r["rot_all"] for r in rs])
            steps = np.concatenate([r["steps_all"] for r in rs]).mean()
            fps = sum(r["frames"] for r in rs) / sum(r["fit_s"] for r in rs)
            speed = steps_ratio = float("nan")
            if base_rows:
                speed = fps / (sum(r["frames"] for r in base_rows) / sum(r["fit_s"] for r in base_rows))
                steps_ratio = steps / np.concatenate([r["steps_all"] for r in base_rows]).mean()
            print(fmt_row([
                noise_name, name, f"{np.median(tip):.3f}", f"{np.percentile(tip, 95):.3f}", f"{tip.max():.3f}",
                f"{np.median(rot):.2f}", f"{np.percentile(rot, 95):.2f}", f"{steps:.1f}",
                f"{sum(r['fails'] for r in rs)}/{sum(r['n'] for r in rs)}", f"{fps:.2f}", f"{speed:.2f}",
                f"{steps_ratio:.2f}",
            ], widths2))
    base_all = [r for r in rows if r["variant"] == "base"]
    if base_all:
        fps = sum(r["frames"] for r in base_all) / sum(r["fit_s"] for r in base_all)
        print(f"\nbase frames/s {fps:.2f} on {jax.devices()[0].platform}: target {TARGET_FPS:.0f} "
              f"{'met' if fps >= TARGET_FPS else 'NOT met'}")
    if any(r["nan"] for r in rows):
        print("non-finite losses:", [(r["masks"], r["combo"], r["variant"], r["nan"]) for r in rows if r["nan"]])
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
