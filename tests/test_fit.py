"""Pose fits recover known poses from independently drawn masks.

Ground truth: synthetic sessions whose masks are drawn by OpenCV polygon fill. The
realistic path is the one tested, through the labelling's own front end: full-finger masks →
``targets.prepare_frame`` (2D tips, refined distal masks, θ) → ``targets.frame_targets``
(targets, geometric starts) → ``fit.fit_sequence``. A second path hands ``frame_targets``
what a perfect front end would find (the true distal masks, the projected tip vertex), as a
check of the fitter alone.

Everything is fitted once per module (two compilations: runs of 8 frames and of 1); the
tests only read the results.
"""

from __future__ import annotations

import dataclasses

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

from autolabel import fit, synth
from autolabel.conventions import VIEWS
from autolabel.losses import FitProblem
from autolabel.meshes import MeshArrays, builtin
from autolabel.rig import load_rig
from autolabel.targets import frame_targets, prepare_frame

pytestmark = pytest.mark.slow  # labels or fits whole sessions

SETTINGS = fit.FitSettings(tracking=fit.TrackingSettings(restart_every=8))
COLD = dataclasses.replace(SETTINGS, tracking=fit.TrackingSettings(restart_every=1))
ONE_VIEW_FRAME = 4  # its top mask is wiped: a tip in the rear view only


def rotation_error_deg(R_est, R_true):
    rel = np.einsum("nji,njk->nik", np.asarray(R_est, np.float64), np.asarray(R_true, np.float64))
    return np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)))


def tip_error_mm(pose, truth, mesh):
    R, t = np.asarray(pose.rotation, np.float64), np.asarray(pose.translation, np.float64)
    return np.linalg.norm(np.einsum("nij,j->ni", R, np.asarray(mesh.tip, np.float64)) + t - truth.tip, axis=1)


def build_frames(truth, rig, mesh, arrays, source):
    """FrameTargets of a session, through the labelling's own front end or from the truth."""
    preps = []
    for i, stem in enumerate(truth.stems):
        if source == "detected":
            masks = {v: cv2.imread(str(truth.path / "masks" / v / f"{stem}.png"), cv2.IMREAD_GRAYSCALE) > 0
                     for v in VIEWS}
            preps.append(prepare_frame(stem, masks, rig, truth.hand, truth.digit, mesh))
        else:
            preps.append(synth.truth_prep(truth, i, rig, mesh))
    frames = frame_targets(preps, rig, truth.hand, truth.digit, arrays, SETTINGS)
    return frames, np.array([not p.reason for p in preps]), [p.reason for p in preps]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("fit")
    out = {}
    # Right index: 1 frame without a finger, then 7; one of them loses its top mask.
    ri = synth.make_session(root / "ri", "right", "index", "tap", 7, rgb=False, no_finger_frames=1)
    empty = np.zeros((256, 256), np.uint8)
    cv2.imwrite(str(ri.path / "masks" / "top" / f"{ri.stems[ONE_VIEW_FRAME]}.png"), empty)
    lt = synth.make_session(root / "lt", "left", "thumb", "tap", 8, rgb=False)
    for name, truth in (("right-index", ri), ("left-thumb", lt)):
        rig = load_rig(truth.path / "rig.json")
        mesh = builtin(truth.digit)
        arrays = MeshArrays.from_mesh(mesh)
        cams = rig.stacked(VIEWS)
        for source in ("detected", "truth"):
            frames, ok, reasons = build_frames(truth, rig, mesh, arrays, source)
            res = fit.fit_sequence(arrays, cams, frames, SETTINGS)
            out[(name, source)] = dict(truth=truth, mesh=mesh, arrays=arrays, cams=cams, frames=frames, ok=ok,
                                       reasons=reasons, out=jax.device_get(res))
    # Warm vs cold starts on the truth targets of the right index.
    r = out[("right-index", "truth")]
    out["cold"] = jax.device_get(fit.fit_sequence(r["arrays"], r["cams"], r["frames"], COLD))
    # Hopeless frames forced through the solver (valid=True): an empty view pair, and a
    # frame with a mask in one view only.
    d = out[("right-index", "detected")]
    pick = jnp.array([0, ONE_VIEW_FRAME])
    hopeless = jax.tree.map(lambda x: x[pick], d["frames"])
    hopeless = fit.FrameTargets(hopeless.views, hopeless.init, jnp.ones(2, bool), hopeless.init_loss)
    out["hopeless"] = jax.device_get(fit.fit_sequence(d["arrays"], d["cams"], hopeless, COLD))
    return out


@pytest.mark.parametrize("name", ["right-index", "left-thumb"])
def test_recovers_poses_from_detected_tips(runs, name):
    r = runs[(name, "detected")]
    ok = r["ok"]
    assert ok.sum() >= 6
    e = tip_error_mm(r["out"].pose, r["truth"], r["mesh"])[ok]
    rot = rotation_error_deg(r["out"].pose.rotation, r["truth"].rotation)[ok]
    init_e = tip_error_mm(r["frames"].init, r["truth"], r["mesh"])[ok]
    assert np.median(e) <= 0.5, (e.round(2), rot.round(1))
    assert np.median(e) < np.median(init_e)  # the fit improves on the geometric start
    assert np.median(rot) <= 8.0, rot.round(1)


@pytest.mark.parametrize("name", ["right-index", "left-thumb"])
def test_recovers_poses_from_truth_targets(runs, name):
    """Sanity: with the exact distal masks and projected tips the fitter is near exact."""
    r = runs[(name, "truth")]
    ok = r["ok"]
    e = tip_error_mm(r["out"].pose, r["truth"], r["mesh"])[ok]
    rot = rotation_error_deg(r["out"].pose.rotation, r["truth"].rotation)[ok]
    assert np.median(e) <= 0.3 and e.max() <= 1.0, e.round(3)
    assert np.median(rot) <= 3.0, rot.round(2)


def test_warm_start_reaches_the_cold_answer_in_fewer_steps(runs):
    r = runs[("right-index", "truth")]
    warm, cold, ok = r["out"], runs["cold"], r["ok"]
    assert not np.asarray(cold.warm).any()  # chunk=1: every frame starts from its initialisation
    assert np.asarray(warm.warm)[ok].sum() >= 3  # most frames start from the previous solution
    assert np.asarray(warm.steps)[ok].sum() < np.asarray(cold.steps)[ok].sum()
    tw = tip_error_mm(warm.pose, r["truth"], r["mesh"])[ok]
    tc = tip_error_mm(cold.pose, r["truth"], r["mesh"])[ok]
    assert abs(np.median(tw) - np.median(tc)) <= 0.1
    rw, rc = np.asarray(warm.pose.rotation)[ok], np.asarray(cold.pose.rotation)[ok]
    assert np.median(rotation_error_deg(rw, rc)) <= 2.0


def test_nothing_is_nan(runs):
    for key, r in runs.items():
        if not isinstance(key, tuple):
            continue
        out, ok = r["out"], r["ok"]
        for leaf in jax.tree.leaves(out):
            assert np.all(np.isfinite(np.asarray(leaf, np.float64))), key  # valid or not
        assert np.all(np.asarray(out.steps)[ok] > 0), key
        assert np.all(np.asarray(out.result)[ok] >= 0), key


def test_hopeless_frames_are_recorded_failures(runs):
    r = runs[("right-index", "detected")]
    reasons, ok, out = r["reasons"], r["ok"], r["out"]
    assert reasons[0] == "no finger"
    assert reasons[ONE_VIEW_FRAME] == "finger in one view only (top empty)"
    assert not ok[0] and not ok[ONE_VIEW_FRAME] and ok.sum() == len(ok) - 2
    for i in (0, ONE_VIEW_FRAME):
        assert int(out.result[i]) == -1 and fit.result_name(int(out.result[i])) == "not_fitted"
        assert int(out.steps[i]) == 0 and not bool(out.usable[i])
    # Forced through the solver anyway: no exception, and a pose is usable only when its
    # outcome is a usable one and everything about it is finite.
    h = runs["hopeless"]
    usable_codes = [fit.RESULT_NAMES.index(n) for n in fit.USABLE_RESULTS]
    for i in range(2):
        finite = all(np.all(np.isfinite(np.asarray(x))) for x in (h.loss[i], h.pose.rotvec[i], h.pose.translation[i]))
        assert bool(h.usable[i]) == (int(h.result[i]) in usable_codes and finite)
    assert np.array_equal(np.asarray(out.usable), ok)  # every fitted frame of this session is usable


def test_result_name():
    assert fit.result_name(0) == "successful"
    assert fit.result_name(-1) == "not_fitted"
    assert fit.result_name(1) == "max_steps_reached"
    assert fit.result_name(len(fit.RESULT_NAMES)) == "other_failure"


def test_result_codes_follow_optimistix_outcomes():
    for k, name in enumerate(fit.RESULT_NAMES):
        assert int(fit._result_code(getattr(optx.RESULTS, name))) == k
        assert bool(fit._usable(jnp.asarray(k))) == (name in fit.USABLE_RESULTS)


def test_settings_reject_unknown_solver():
    from autolabel.errors import SettingsError

    with pytest.raises(SettingsError):
        fit.SolverSettings(method="adam")
    with pytest.raises(SettingsError):
        fit.SolverSettings(residual_norm="l1")
    assert len(fit.FitSettings(stages=fit.StageSettings(beta_final=None)).stage_losses()) == 1
    first, second = fit.FitSettings(stages=fit.StageSettings(beta_final=0.0)).stage_losses()
    assert second.beta == 0.0 and first.beta == fit.FitSettings().loss.beta


def test_cauchy_test_measures_the_step_by_its_largest_component_and_the_residuals_by_rms():
    step = jnp.array([0.0, 0.5, 0.0, 0.0, -2.0, 0.0])
    residuals = jnp.zeros(100).at[7].set(10.0)
    for name, expected in (("rms", 1.0), ("max", 10.0)):
        norm = fit._cauchy_norm(name)
        assert float(norm(step)) == 2.0
        assert float(norm(residuals)) == pytest.approx(expected)
        assert float(norm(jnp.asarray(-3.0))) == 3.0  # a minimiser's scalar loss


def test_dense_jacobian_wrapper_is_exact_and_leaves_solves_unchanged():
    # A small nonlinear least-squares problem in 6 unknowns (exp/sin residuals, 40 of them).
    A = jnp.asarray(np.random.default_rng(0).normal(size=(40, 6)), jnp.float32)

    def fn(y, args):
        return jnp.sin(A @ y) + 0.1 * jnp.exp(0.3 * (A @ y)) - args

    target = fn(jnp.asarray([0.3, -0.2, 0.1, 0.5, -0.4, 0.2], jnp.float32), 0.0)
    wrapped = fit._dense_jacobian(fn)
    y = jnp.asarray([0.1, 0.0, -0.1, 0.2, 0.1, 0.0], jnp.float32)
    v = jnp.arange(6, dtype=jnp.float32) / 6
    r0, t0 = jax.jvp(lambda q: fn(q, target), (y,), (v,))
    r1, t1 = jax.jvp(lambda q: wrapped(q, target), (y,), (v,))
    np.testing.assert_allclose(r1, r0, rtol=1e-6)
    np.testing.assert_allclose(t1, t0, rtol=1e-5, atol=1e-6)
    solver = optx.LevenbergMarquardt(1e-6, 1e-6)
    a = optx.least_squares(fn, solver, y, args=target, max_steps=50, throw=False)
    b = optx.least_squares(wrapped, solver, y, args=target, max_steps=50, throw=False)
    np.testing.assert_allclose(b.value, a.value, atol=1e-5)
    np.testing.assert_allclose(b.value, [0.3, -0.2, 0.1, 0.5, -0.4, 0.2], atol=1e-3)


@pytest.mark.parametrize("start", [-20.0, 30.0, -3.0, 12.0, 7.5])
def test_curvature_steps_cross_a_soft_edge_in_fewer_steps_than_gauss_newton(start):
    # One soft silhouette edge at y over a row of pixels, against a sharp target edge at 7.3:
    # the loss grows about linearly with the offset, as a silhouette's does. The pixels' soft
    # values are symmetric about the edge, so the least-squares optimum is the midpoint
    # between the pixels on either side of 7.3, 7.5 (closed form).
    x = jnp.arange(-40.0, 40.0)
    target = (x < 7.3).astype(jnp.float32)

    def fn(y, _):
        return jax.nn.sigmoid(y[0] - x) - target

    settings = fit.SolverSettings(method="scaled-gn", rtol=1e-3, atol=1e-3)
    ours = optx.least_squares(fn, fit._solver(settings), jnp.array([start]), None, max_steps=100, throw=False)
    gauss_newton = optx.least_squares(fn, optx.GaussNewton(1e-3, 1e-3), jnp.array([start]), None, max_steps=100,
                                      throw=False)
    assert ours.result == optx.RESULTS.successful
    assert float(ours.value[0]) == pytest.approx(7.5, abs=2e-3)
    if abs(start - 7.5) > 4:  # far out, where Gauss-Newton's steps fall short
        assert int(ours.stats["num_steps"]) < 0.75 * int(gauss_newton.stats["num_steps"])
    else:  # near (or at) the optimum it stops as soon as Gauss-Newton does
        assert int(ours.stats["num_steps"]) <= int(gauss_newton.stats["num_steps"]) + 1


def test_settings_reject_a_step_scale_below_one():
    from autolabel.errors import SettingsError

    with pytest.raises(SettingsError):
        fit.SolverSettings(max_step_scale=0.5)


def test_reported_loss_is_the_final_stage_loss_at_the_pose(runs):
    # The loss comes from the solver's last residuals; it must be the loss (5) at the pose.
    loss_settings = SETTINGS.stage_losses()[-1]
    for key in (("right-index", "detected"), ("left-thumb", "detected")):
        r = runs[key]
        for i in np.flatnonzero(r["ok"]):
            pose = jax.tree.map(lambda x, i=i: jnp.asarray(x[i]), r["out"].pose)
            views = jax.tree.map(lambda x, i=i: x[i], r["frames"].views)
            problem = FitProblem(r["arrays"], r["cams"], views, loss_settings, SETTINGS.silhouette)
            expected = float(problem.loss(pose))
            got = float(r["out"].loss[i])
            assert abs(got - expected) <= 1e-3 * expected + 1e-3, (key, i, got, expected)


def test_starts_left_to_the_fit_are_scored_where_the_warm_start_is_in_doubt(runs, tmp_path):
    # A left thumb's track that jumps to a right thumb's frames (same mesh, same rig): the
    # tracked start of the first right-thumb frame points the wrong way, so its hypotheses
    # are scored and it starts cold. Where the track is sound, the frames start warm with
    # the others unscored, and fit as when every frame's were scored ahead.
    lt = runs[("left-thumb", "truth")]
    truth, mesh, arrays, cams = lt["truth"], lt["mesh"], lt["arrays"], lt["cams"]
    rig = load_rig(truth.path / "rig.json")
    rt = synth.make_session(tmp_path / "rt", "right", "thumb", "tap", 4, rgb=False)
    preps = [synth.truth_prep(truth, i, rig, mesh) for i in range(4)]
    preps += [synth.truth_prep(rt, i, rig, mesh) for i in range(4)]
    spliced = frame_targets(preps, rig, "left", "thumb", arrays, SETTINGS, score=False)
    assert spliced.starts is not None and np.isnan(np.asarray(spliced.init_loss)).all()
    out = jax.device_get(fit.fit_sequence(arrays, cams, spliced, SETTINGS))
    assert np.array_equal(np.asarray(out.warm), [False, True, True, True, False, True, True, True])
    tips = np.concatenate([truth.tip[:4], rt.tip[:4]])
    R, t = np.asarray(out.pose.rotation, np.float64), np.asarray(out.pose.translation, np.float64)
    err = np.linalg.norm(R @ np.asarray(mesh.tip, np.float64) + t - tips, axis=1)
    assert err.max() <= 1.0, err.round(3)

    lazy = [synth.truth_prep(truth, i, rig, mesh) for i in range(len(truth.stems))]
    lazy = jax.device_get(fit.fit_sequence(arrays, cams, frame_targets(lazy, rig, "left", "thumb", arrays, SETTINGS,
                                                                       score=False), SETTINGS))
    ahead = lt["out"]
    assert np.array_equal(np.asarray(lazy.warm), np.asarray(ahead.warm))
    np.testing.assert_allclose(tip_error_mm(lazy.pose, truth, mesh), tip_error_mm(ahead.pose, truth, mesh), atol=1e-3)
