"""Touches and finger size against ground truth: the touch term, heights at contact, the finger scale.

Touches: synthetic sessions whose pad rests on the screen (a right index finger's presses,
clean and noisy masks; a left thumb's taps, noisy) are labelled with the touch term off
and at a few weights. At the frames with a touch down it prints the labels' touch error (in
the screen's plane), their contact point's height above the screen, and their 3D tip error,
then the tip error over all frames (the term must not cost the others).

Finger size: sessions of a right index finger 0.8×, 1.0× and 1.25× the built-in one (the
whole finger scaled, ``make_session(finger_scale=...)``), clean and noisy, labelled with the
built-in mesh, with the true mesh (the scale fixed at the truth) and with the scale
estimated (:mod:`autolabel.scale`). Prints the scale recovered and the labels' tip errors.
Two controls: the estimate from the same frames with masks drawn exactly (area ≥ ½ at 4×
supersampling, against OpenCV's fill, which takes in every pixel the outline touches), which
shows how much of the scale's error is the test bed's; and the observability of separate
length and width scales: the Gauss–Newton curvature of the frames' loss in (length, width)
with every pose free, at the truth.

    python benchmarks/bench_touch_scale.py [--frames 48] [--quick]

    python benchmarks/bench_touch_scale.py --data DIR --only size   # reuse DIR's sessions and datasets

Measured (48 frames a session, 2-core CPU). Touches, accepted labels at touch-down frames,
touch error median (mm) with the term off → weight 3 / 10 / 30 per mm²: clean press 0.28 →
0.18 / 0.14 / 0.08, noisy press 0.85 → 0.70 / 0.62 / 0.50, noisy thumb taps 0.98 → 1.22 /
0.85 / 0.45; heights at contact within ±0.2 mm (median) throughout; 3D tip error at those
frames 1.84 → 1.52 mm (noisy press, weight 10) and unchanged over all frames (1.66 mm).
Finger size, scale recovered for 0.8× / 1.0× / 1.25× fingers: clean masks +3.1 / +1.8 /
+1.5 %, noisy masks +6.2 / 0.0 / +4.0 %; with exact masks (the control) −0.9 / +0.1 /
−0.6 %, so most of the bias is the test bed's masks (OpenCV's fill adds the pixels the
outline touches). Tip error estimated / true mesh: 0.98, 1.04, 1.02 clean; 1.04, 1.00, 1.12
noisy (built-in mesh: 0.38, 0.20, 1.31 mm clean against 0.18, 0.20, 0.27 with the truth).
Length and width scales: width 4–5× the curvature of length, correlation +0.06 to +0.18, so
they are separately observable; one shared scale is estimated for now.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from autolabel import synth
from autolabel.conventions import VIEWS
from autolabel.datasets import load, metadata
from autolabel.label import LabelSettings, label_sessions
from autolabel.losses import FitProblem
from autolabel.meshes import MeshArrays, builtin
from autolabel.rasterizer import Camera, Pose
from autolabel.rig import load_rig
from autolabel.scale import FingerScaleSettings, ScaleFrame, scale_steps
from autolabel.session import MaskSource, open_session
from autolabel.targets import frame_targets, prepare_frame

SIZES = (0.8, 1.0, 1.25)


def with_touch_weight(settings: LabelSettings, weight: float) -> LabelSettings:
    loss = dataclasses.replace(settings.fit.loss, touch_per_mm2=weight)
    return dataclasses.replace(settings, fit=dataclasses.replace(settings.fit, loss=loss))


def label(paths, out: Path, settings: LabelSettings):
    """Label ``paths`` into ``out`` (a finished dataset there from an earlier run with ``--data`` is reused)."""
    t0 = time.perf_counter()
    report = label_sessions(paths, out, settings, progress=False, resume=out.exists())
    return load(out), report, time.perf_counter() - t0


def rows_of(d, name: str, truth):
    """Return the dataset's rows of session ``name``, in the truth's frame order."""
    sel = np.flatnonzero(d["session"] == name)
    order = {s: i for i, s in enumerate(truth.stems)}
    return sel[np.argsort([order[f] for f in d["frame"][sel]])]


def tip_errors(d, rows, truth) -> np.ndarray:
    return np.linalg.norm(d["tip"][rows].astype(np.float64) - truth.tip, axis=1)


def fmt(x, spec=".2f") -> str:
    return "-" if not np.isfinite(x) else format(x, spec)


# ----------------------------------------------------------------------------- touches


def touches(tmp: Path, n: int, weights) -> None:
    specs = [("press_clean", "right", "index", "press", None), ("press_noisy", "right", "index", "press",
                                                                synth.MaskNoise()),
             ("thumb_tap_noisy", "left", "thumb", "tap", synth.MaskNoise())]
    truths = {name: synth.make_session(tmp / name, h, d, m, n, noise=noise, seed=4)
              for name, h, d, m, noise in specs}
    print(f"\n## touches ({n} frames a session; accepted labels at the frames with a touch down)")
    print(f"{'session':16s} {'w/mm²':>6s} {'touch':>5s} {'acc':>4s} {'error med':>9s} {'p90':>5s} "
          f"{'height med':>10s} {'|h| p90':>7s} {'tip@touch':>9s} {'tip all':>7s} {'s':>5s}")
    for w in (0.0, *weights):
        d, _, seconds = label([t.path for t in truths.values()], tmp / f"touch_w{w:g}.parquet",
                              with_touch_weight(LabelSettings(), w))
        for name, truth in truths.items():
            assert truth.touching is not None
            rows = rows_of(d, name, truth)
            acc = d["accepted"][rows]
            at = truth.touching & acc
            err, height = d["touch_error_mm"][rows][at], d["touch_height_mm"][rows][at]
            tip = tip_errors(d, rows, truth)
            print(f"{name:16s} {w:6g} {int(truth.touching.sum()):5d} {int(at.sum()):4d} "
                  f"{fmt(np.median(err)):>9s} {fmt(np.percentile(err, 90)):>5s} {fmt(np.median(height), '+.2f'):>10s} "
                  f"{fmt(np.percentile(np.abs(height), 90)):>7s} {fmt(np.median(tip[at])):>9s} "
                  f"{fmt(np.median(tip[acc])):>7s} {seconds:5.0f}")


# ----------------------------------------------------------------------------- finger size


def exact_mask(camera: Camera, parts, R, t, ss: int = 4) -> np.ndarray:
    """Draw the pixels whose area the posed parts cover at least half (``ss``× supersampled fill)."""
    w, h = camera.image_size
    K = np.asarray(camera.K, np.float64).copy()
    K[:2] *= ss
    K[:2, 2] += (ss - 1) / 2.0  # pixel centres: view pixel 0 spans big pixels 0 … ss − 1
    big = Camera(K.astype(np.float32), camera.dist, camera.R, camera.t, (w * ss, h * ss))
    m = np.zeros((h * ss, w * ss), np.uint8)
    for verts, faces in parts:
        uv, _ = synth.project_cv(big, verts @ R.T + t)
        synth.fill_triangles(m, uv, faces, 255)
    return cv2.resize(m.astype(np.float32) / 255.0, (w, h), interpolation=cv2.INTER_AREA) >= 0.5


def control_frames(truth, rig, scale: float, exact: bool, every: int = 2):
    """Frames of a clean tap session for :func:`scale_steps`, with its own masks or exact ones, and the true poses."""
    mesh = builtin(truth.digit).scaled(scale)
    states = synth.trajectory(truth.hand, truth.digit, "tap", len(truth.stems), 0)
    source = MaskSource(open_session(truth.path))
    idx = np.arange(0, len(truth.stems), every)
    masks = source.masks([truth.stems[i] for i in idx])[0]
    frames = []
    for i in idx:
        if exact:
            R, t = synth.pose_from_state(mesh, states[i])
            parts = synth.finger_parts(mesh, truth.digit, states[i].flexion, scale)
            m = {v: exact_mask(rig[v], parts, R, t) for v in VIEWS}
        else:
            m = {v: masks[v][truth.stems[i]] for v in VIEWS}
        frames.append(ScaleFrame(truth.stems[i], m, dict(zip(VIEWS, truth.tip_2d[i], strict=True)),
                                 np.full(3, np.nan)))
    poses = Pose.from_matrix(jnp.asarray(truth.rotation[idx], jnp.float32),
                             jnp.asarray(truth.translation[idx], jnp.float32))
    return frames, poses


def length_width_observability(truth, rig, scale: float, every: int = 2) -> np.ndarray:
    """Gauss–Newton curvature ``(2, 2)`` of the frames' loss in (length, width) scale at the truth, poses eliminated.

    The targets are the front end's at the true size; the residuals those of the last stage.
    """
    settings = LabelSettings()
    frames, poses = control_frames(truth, rig, scale, exact=False, every=every)
    mesh = builtin(truth.digit).scaled(scale)
    preps = [prepare_frame(f.stem, f.masks, rig, truth.hand, truth.digit, mesh, settings.tips, hints=f.hints)
             for f in frames]
    arrays, cams = MeshArrays.from_mesh(mesh), rig.stacked(VIEWS)
    targets = frame_targets(preps, rig, truth.hand, truth.digit, arrays, settings.fit, settings.init)
    loss = settings.fit.stage_losses()[-1]

    def reduced(view, pose):
        def residuals(z):
            m = 1.0 + jnp.stack([z[6], z[7], z[7]])
            problem = FitProblem(MeshArrays(arrays.vertices * m, arrays.faces, arrays.tip * m), cams, view, loss,
                                 settings.fit.silhouette)
            return problem.residuals(pose.retract(z[:6], arrays.tip))

        J = jax.jacfwd(residuals)(jnp.zeros(8, jnp.float32))
        H = J.T @ J
        return H[6:, 6:] - H[:6, 6:].T @ jnp.linalg.solve(H[:6, :6], H[:6, 6:])

    S = jax.lax.map(lambda a: reduced(*a), (targets.views, poses))
    return (np.asarray(S, np.float64) * np.asarray(targets.valid, np.float64)[:, None, None]).sum(0)


def finger_size(tmp: Path, n: int, quick: bool) -> None:
    noises = {"clean": None} if quick else {"clean": None, "noisy": synth.MaskNoise()}
    truths = {(s, k): synth.make_session(tmp / f"finger_{s:g}_{k}", "right", "index", "tap", n, noise=noise,
                                         finger_scale=s)
              for s in SIZES for k, noise in noises.items()}
    names = {key: t.path.name for key, t in truths.items()}
    base = LabelSettings()
    builtin_d, _, t_builtin = label([t.path for t in truths.values()], tmp / "scale_builtin.parquet", base)
    true_d = {}
    for s in SIZES:
        paths = [truths[(s, k)].path for k in noises]
        settings = dataclasses.replace(base, finger_scale=FingerScaleSettings(scale=s))
        true_d[s], _, _ = label(paths, tmp / f"scale_true_{s:g}.parquet", settings)
    est_settings = dataclasses.replace(base, finger_scale=FingerScaleSettings(estimate=True))
    est_d, est_report, t_est = label([t.path for t in truths.values()], tmp / "scale_estimated.parquet", est_settings)
    print(f"\n## finger size ({n} frames a session; median 3D tip error of the accepted labels, mm)")
    print(f"labelling: {t_builtin:.0f} s with the built-in mesh, {t_est:.0f} s estimating the scale "
          f"(of which {est_report.stage_seconds.get('scale', 0.0):.0f} s the scale's steps), {len(truths)} sessions")
    print(f"{'finger':>6s} {'masks':>6s} {'scale':>6s} {'error':>6s} {'built-in':>8s} {'true':>6s} {'estimated':>9s} "
          f"{'est/true':>8s} {'accepted b/t/e':>14s}")
    for (s, k), truth in truths.items():
        name = names[(s, k)]
        sid = str(est_d["session_id"][np.flatnonzero(est_d["session"] == name)[0]])
        got = metadata(tmp / "scale_estimated.parquet", session=sid)["finger_scale"][sid]["scale"]
        med = []
        accepted = []
        for d in (builtin_d, true_d[s], est_d):
            rows = rows_of(d, name, truth)
            acc = d["accepted"][rows]
            med.append(float(np.median(tip_errors(d, rows, truth)[acc])))
            accepted.append(int(acc.sum()))
        print(f"{s:6g} {k:>6s} {got:6.3f} {100 * (got / s - 1):+5.1f}% {med[0]:8.2f} {med[1]:6.2f} {med[2]:9.2f} "
              f"{med[2] / med[1]:8.2f} {'/'.join(map(str, accepted)):>14s}")
    print("\n## controls on the clean sessions (every 2nd frame, the true poses as starts)")
    print(f"{'finger':>6s} {'own masks':>9s} {'exact masks':>11s}   (length, width) curvature, correlation, "
          "sd(length)/sd(width)")
    for s in SIZES:
        truth = truths[(s, "clean")]
        rig = load_rig(truth.path / "rig.json")
        got = []
        for exact in (False, True):
            frames, poses = control_frames(truth, rig, s, exact)
            got.append(scale_steps(frames, poses, rig, truth.hand, truth.digit, builtin("index"), est_settings).scale)
        S = length_width_observability(truth, rig, s)
        C = np.linalg.inv(S)
        sd = np.sqrt(np.diag(C))
        print(f"{s:6g} {got[0]:9.3f} {got[1]:11.3f}   diag {S[0, 0]:.0f} {S[1, 1]:.0f}, "
              f"corr {C[0, 1] / sd[0] / sd[1]:+.2f}, sd ratio {sd[0] / sd[1]:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--quick", action="store_true", help="24 frames, one touch weight, clean finger sizes only")
    ap.add_argument("--data", type=Path, help="a folder for the sessions and datasets (default: a temporary one); "
                                              "datasets already there are reused")
    ap.add_argument("--only", choices=("touches", "size"), help="one of the two parts")
    args = ap.parse_args()
    n = 24 if args.quick else args.frames
    tmp = args.data or Path(tempfile.mkdtemp(prefix="bench_touch_scale_"))
    print(f"device {jax.devices()[0]}; data in {tmp}")
    if args.only != "size":
        touches(tmp, n, (10.0,) if args.quick else (3.0, 10.0, 30.0))
    if args.only != "touches":
        finger_size(tmp, n, args.quick)


if __name__ == "__main__":
    main()
