"""Per-frame 6-DoF pose fits: optimistix solves of the paper's loss, warm-started in time.

Each frame's unknown is a tangent ``δ = (δω, δt)`` around a start pose, applied by
:meth:`autolabel.rasterizer.Pose.retract` about the mesh's tip vertex, so rotation and
translation stay decoupled and the 6 unknowns are well scaled (rad, mm). The loss (5) is
a sum of squares, so Levenberg–Marquardt (default) or Gauss–Newton solve it with forward-
mode Jacobians (6 tangents against thousands of residuals); BFGS and plain gradient descent
(the paper's) minimise the scalar instead, for comparison.

A solve runs in two stages: first with the tip term (β), which pulls the mesh into the
basin quickly; then with ``beta_final`` (0.3 by default), which removes most of the tip
term's bias where a foreshortened phalanx's contour tip and its tip vertex part. A frame
warm-started from its predecessor is already in the basin and runs the second stage only.

Sequences: :func:`fit_sequence` runs chunks of consecutive frames through ``lax.scan``,
each frame starting from the previous frame's solution, or from its geometric
initialisation when that scores a lower loss or the previous frame failed; ``lanes`` chunks
run side by side under ``vmap``. Shapes are static (frames padded to whole chunks), so a
session compiles once. Failure is a value: every frame records optimistix's result code and
its number of steps; nothing raises inside the batch.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from .losses import LossSettings, ViewTargets, residuals, total_loss
from .meshes import MeshArrays
from .rasterizer import Camera, Pose, SilhouetteSettings, so3_exp

SOLVERS = ("lm", "gn", "bfgs", "gd")


@dataclass(frozen=True)
class FitSettings:
    """How poses are solved.

    Attributes:
        solver: ``"lm"`` (Levenberg–Marquardt), ``"gn"`` (Gauss–Newton), ``"bfgs"`` or
            ``"gd"`` (gradient descent, as in the paper).
        max_steps: step limit of each stage. In float32, Levenberg–Marquardt typically sits
            at its minimum after ~5 accepted steps and then only refuses steps, so that the
            Cauchy tolerances may never be met; the limit, not the tolerance, then ends the
            stage, with the best iterate (result ``max_steps_reached``, not a failure).
        rtol, atol: optimistix's Cauchy tolerances on the step (rad, mm) and on the change
            of the residuals (max norm). 3e-2 stops a stage once a step moves the pose by
            less than ~2° and 0.03 mm: on synthetic sessions that gave the tip errors of 1e-3
            (within 0.01 mm median) in half the steps (12 against 24 per frame); a flat
            roll direction otherwise keeps creeping by ~0.3° a step until ``max_steps``.
        loss: the loss weights of the first stage.
        beta_final: the tip weight of the second stage (``None``: a single stage).
        beta_final_vertex: the second stage's tip weight in views whose tip is the projected
            vertex (:attr:`autolabel.tips.TipResult.on_vertex`): such a tip has no contour
            bias for ``beta_final`` to remove, so it keeps guiding the fit (``None``:
            ``beta_final`` there too).
        silhouette: rasterizer settings (σ is also the matched targets' σ).
        chunk: frames per warm-started chunk.
        lanes: chunks solved side by side under ``vmap`` (where the ``lax.cond`` branches
            that skip padding and a warm frame's first stage become selects that run both).
        learning_rate: gradient descent's step size.
        warm_skips_first_stage: a warm-started frame goes straight to the second stage: its
            start is already in the basin that the first stage's tip term is there to find.
        warm_margin: a frame starts from the previous frame's orientation (placed at its own
            triangulated tip) unless that start's loss exceeds this multiple of the geometric
            initialisation's: the initialisation always matches the 2D tips, so an equal-loss
            test would nearly always pick it and lose the temporal information.
        prior_per_rad2, prior_per_mm2: a temporal prior on warm-started frames: the loss
            grows by ``prior_per_rad2 · |δω|² + prior_per_mm2 · |δt|²`` for a move ``δ`` from
            the previous frame's pose. Silhouettes of a short, round phalanx say little about
            its orientation, and noisy masks then tilt it frame by frame; real motion at 30 fps
            turns it by about a degree a frame. 0 disables it (the paper's independent fits).
        rolls: roll hypotheses (about the finger axis, from nail-up) of the geometric
            initialisation. A phalanx's silhouettes barely tell nail from pad, and a
            nail-down hypothesis often scores as well as the truth; fingers that work a
            touch screen face it with the pad, so the defaults keep the nail within ±60°
            of up.
    """

    solver: str = "lm"
    max_steps: int = 15
    rtol: float = 3e-2
    atol: float = 3e-2
    loss: LossSettings = LossSettings()
    beta_final: float | None = 0.3
    beta_final_vertex: float | None = 1.0
    warm_skips_first_stage: bool = True
    silhouette: SilhouetteSettings = SilhouetteSettings()
    chunk: int = 16
    lanes: int = 1
    learning_rate: float = 1e-5
    warm_margin: float = 1.5
    prior_per_rad2: float = 400.0
    prior_per_mm2: float = 0.05
    rolls: tuple[float, ...] = (-np.pi / 3, 0.0, np.pi / 3)

    def __post_init__(self):
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {self.solver!r}")

    def stages(self) -> tuple[tuple[LossSettings, SilhouetteSettings], ...]:
        first = (self.loss, self.silhouette)
        if self.beta_final is None:
            return (first,)
        final = dataclasses.replace(self.loss, beta=self.beta_final, beta_vertex=self.beta_final_vertex)
        return first, (final, self.silhouette)


class FrameTargets(eqx.Module):
    """Everything one frame's fit needs; stack leading axes for frames.

    Attributes:
        views: :class:`ViewTargets` with a leading view axis (rear, top).
        init: the geometric initial pose.
        valid: ``()`` bool, False for frames not to be fitted (padding, no finger).
        init_loss: ``()`` the first stage's loss at ``init``, as :func:`geometric_init` scored
            it (``return_loss=True``); ``None``: computed when needed.
    """

    views: ViewTargets
    init: Pose
    valid: jax.Array
    init_loss: jax.Array | None = None


class FitOutput(eqx.Module):
    """Per-frame results (leading frame axis): pose, loss, steps, result code, start used."""

    pose: Pose
    loss: jax.Array
    steps: jax.Array
    result: jax.Array
    warm: jax.Array


def _solver(settings: FitSettings):
    cholesky = lx.Normal(lx.Cholesky())
    if settings.solver == "lm":
        return optx.LevenbergMarquardt(settings.rtol, settings.atol, linear_solver=cholesky)
    if settings.solver == "gn":
        return optx.GaussNewton(settings.rtol, settings.atol, linear_solver=cholesky)
    if settings.solver == "bfgs":
        return optx.BFGS(settings.rtol, settings.atol)
    return optx.GradientDescent(settings.learning_rate, settings.rtol, settings.atol)


def _dense_jacobian(fn):
    """``fn(delta, args)`` whose linearisation holds its ``(R, 6)`` Jacobian as a matrix.

    optimistix linearises the residuals once per step and then applies the linear map
    several times (Levenberg–Marquardt: the damped normal equations, the trust region's
    predicted reduction). Left to ``jax.linearize``, each application re-runs the
    rasterizer's tangent contraction; computing the 6 columns once (``jacfwd``) and storing
    them makes every later application a small matmul. Measured: LM 1.4× faster per frame,
    same iterates. Differentiates in ``delta`` only (``args`` are treated as constants).
    """

    @jax.custom_jvp
    def wrapped(delta, args):
        return fn(delta, args)

    @wrapped.defjvp
    def _(primals, tangents):
        delta, args = primals
        jac, r = jax.jacfwd(lambda d: (lambda out: (out, out))(fn(d, args)), has_aux=True)(delta)
        return r, jac @ tangents[0]

    return wrapped


def _pivot_pose(start: Pose, delta, mesh: MeshArrays) -> Pose:
    return start.retract(delta, pivot=mesh.tip)


def solve_frame(
    start: Pose, mesh: MeshArrays, cameras: Camera, views: ViewTargets, settings: FitSettings,
    warm: jax.Array | bool = False,
) -> tuple[Pose, jax.Array, jax.Array, jax.Array]:
    """Solve one frame from ``start`` through every stage.

    With ``warm`` (``start`` is the previous frame's solution) the temporal prior of
    ``settings`` is added, and with ``settings.warm_skips_first_stage`` the first stage is
    skipped. Returns ``(pose, steps, result, loss)``: the final pose, the total number of
    steps, the worst optimistix result code over the stages (0 = successful) and the loss
    (5) of the final stage at the pose, prior excluded (from the solver's last residuals for
    the least-squares solvers, which hold them already).
    """
    solver = _solver(settings)
    prior = jnp.where(warm, 1.0, 0.0) * jnp.sqrt(jnp.asarray(
        [settings.prior_per_rad2] * 3 + [settings.prior_per_mm2] * 3, jnp.float32))

    def stage(state, loss_settings, sil):
        # The prior is on the whole move from ``start`` (``offset``): the stages' deltas add up
        # (to first order).
        pose, offset, steps, result, _ = state

        def fn(delta, args):
            p0, off = args
            r = residuals(_pivot_pose(p0, delta, mesh), mesh, cameras, views, sil, loss_settings)
            r = jnp.concatenate([r, prior * (off + delta)])
            return r if settings.solver in ("lm", "gn") else jnp.sum(r * r)

        y0 = jnp.zeros(6, jnp.float32)
        kwargs = dict(args=(pose, offset), max_steps=settings.max_steps, throw=False)
        if settings.solver in ("lm", "gn"):
            sol = optx.least_squares(_dense_jacobian(fn), solver, y0, options={"jac": "fwd"}, **kwargs)
        else:
            sol = optx.minimise(fn, solver, y0, **kwargs)
        # A stage that ran out of steps still improved the pose: keep its last iterate.
        pose = _pivot_pose(pose, sol.value, mesh)
        if settings.solver in ("lm", "gn"):  # residuals at the last accepted iterate, prior last
            r = sol.state.f_info.residual[:-6]
            loss = jnp.sum(r * r) + jnp.sum(views.constant)
        else:
            loss = total_loss(pose, mesh, cameras, views, sil, loss_settings)
        return (pose, offset + sol.value, steps + sol.stats["num_steps"].astype(jnp.int32),
                jnp.maximum(result, _result_code(sol.result)), loss)

    state = (start, jnp.zeros(6, jnp.float32), jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32),
             jnp.zeros((), jnp.float32))
    stages = settings.stages()
    for k, (loss_settings, sil) in enumerate(stages):
        if k == 0 and len(stages) > 1 and settings.warm_skips_first_stage:
            state = jax.lax.cond(warm, lambda st: st, lambda st: stage(st, loss_settings, sil), state)
        else:
            state = stage(state, loss_settings, sil)
    pose, _, steps, result, loss = state
    return pose, steps, result, loss


def _usable(code: jax.Array) -> jax.Array:
    """Whether a solve's result leaves a usable pose: success, or its best iterate at the step limit."""
    ok = code == 0
    for name in ("max_steps_reached", "nonlinear_max_steps_reached"):
        item = getattr(optx.RESULTS, name, None)
        if item is not None:
            ok = ok | (code == _result_code(item))
    return ok


def _result_code(result) -> jax.Array:
    # RESULTS is an equinox Enumeration; its `_value` is the integer code.
    return jnp.asarray(result._value, jnp.int32)


def result_name(code: int) -> str:
    """The optimistix result name of an integer code (``"successful"``, ``"max_steps_reached"``...).

    ``-1`` is this module's own: the frame was not fitted.
    """
    if int(code) == -1:
        return "not_fitted"
    for name, item in getattr(optx.RESULTS, "_name_to_item", {}).items():
        if int(item._value) == int(code):
            return name
    return f"code_{int(code)}"


def _frame_loss(pose, mesh, cameras, views, settings: FitSettings):
    """The paper's loss (5) with the configured α, β at the final stage's σ."""
    return total_loss(pose, mesh, cameras, views, settings.stages()[-1][1], settings.loss)


def _start_loss(pose, mesh, cameras, views, settings: FitSettings):
    """The first stage's loss (as :func:`geometric_init` scores its hypotheses)."""
    loss_settings, sil = settings.stages()[0]
    return total_loss(pose, mesh, cameras, views, sil, loss_settings)


def _scan_chunk(mesh, cameras, chunk: FrameTargets, settings: FitSettings) -> FitOutput:
    """Warm-started solves over one chunk ``(C, ...)`` with ``lax.scan``."""

    def step(carry, frame: FrameTargets):
        prev, prev_ok = carry
        # The previous frame's orientation, moved so that its tip sits where this frame's
        # views put it (the geometric initialisation's tip).
        tip_now = frame.init.apply(mesh.tip[None])[0]
        tracked = Pose(prev.rotvec, tip_now - prev.rotation @ mesh.tip)
        # Both starts scored with the first stage's settings, as geometric_init scores.
        l_prev = _start_loss(tracked, mesh, cameras, frame.views, settings)
        l_init = frame.init_loss if frame.init_loss is not None else _start_loss(
            frame.init, mesh, cameras, frame.views, settings)
        warm = prev_ok & (l_prev <= settings.warm_margin * l_init)
        start = jax.tree.map(lambda a, b: jnp.where(warm, a, b), tracked, frame.init)

        def run(_):
            return solve_frame(start, mesh, cameras, frame.views, settings, warm)

        def skip(_):
            loss = _frame_loss(start, mesh, cameras, frame.views, settings)
            return start, jnp.zeros((), jnp.int32), jnp.full((), -1, jnp.int32), loss

        pose, steps, result, loss = jax.lax.cond(frame.valid, run, skip, None)
        ok = frame.valid & _usable(result) & jnp.isfinite(loss)
        carry = (jax.tree.map(lambda a, b: jnp.where(ok, a, b), pose, prev), ok)
        return carry, FitOutput(pose, loss, steps, result, warm)

    first = jax.tree.map(lambda x: x[0], chunk.init)
    _, out = jax.lax.scan(step, (first, jnp.zeros((), bool)), chunk)
    return out


@functools.partial(jax.jit, static_argnames=("settings",))
def _fit_chunks(mesh, cameras, chunks: FrameTargets, settings: FitSettings) -> FitOutput:
    """``(L, C, ...)``: ``L`` lanes of ``C``-frame chunks, vmapped over lanes.

    One lane is not vmapped: under ``vmap`` the ``lax.cond`` that skips invalid (padding,
    no-finger) frames becomes a select that solves them too (measured 6× slower).
    """
    if chunks.valid.shape[0] == 1:
        out = _scan_chunk(mesh, cameras, jax.tree.map(lambda x: x[0], chunks), settings)
        return jax.tree.map(lambda x: x[None], out)
    return jax.vmap(lambda c: _scan_chunk(mesh, cameras, c, settings))(chunks)


def fit_sequence(
    mesh: MeshArrays, cameras: Camera, frames: FrameTargets, settings: FitSettings = FitSettings()
) -> FitOutput:
    """Fit ``N`` consecutive frames (leading axis of ``frames``), warm-started chunk by chunk.

    Frames are padded to whole chunks and groups of ``settings.lanes`` chunks, so every
    call with the same settings and chunk shape reuses one compilation.
    """
    n = int(frames.valid.shape[0])
    C, L = settings.chunk, settings.lanes
    per_call = C * L
    total = -(-n // per_call) * per_call
    padded = jax.tree.map(lambda x: _pad(x, total), frames)
    padded = eqx.tree_at(lambda f: f.valid, padded, _pad(frames.valid, total, fill=False))
    outs = []
    for start in range(0, total, per_call):
        group = jax.tree.map(lambda x: x[start : start + per_call].reshape((L, C) + x.shape[1:]), padded)
        out = _fit_chunks(mesh, cameras, group, settings)
        outs.append(jax.tree.map(lambda x: x.reshape((per_call,) + x.shape[2:]), out))
    out = jax.tree.map(lambda *xs: jnp.concatenate(xs)[:n], *outs)
    return out


def _pad(x, total, fill=None):
    x = jnp.asarray(x)
    n = x.shape[0]
    if n == total:
        return x
    if fill is None:  # repeat the last frame: finite, harmless values
        extra = jnp.repeat(x[-1:], total - n, axis=0)
    else:
        extra = jnp.full((total - n,) + x.shape[1:], fill, x.dtype)
    return jnp.concatenate([x, extra])


# ----------------------------------------------------------------------------- initialisation


def triangulate(cameras: list, tips_uv: np.ndarray) -> np.ndarray:
    """3D point (mm) from 2D points in two or more views (linear DLT on undistorted points)."""
    import cv2

    rows = []
    for cam, uv in zip(cameras, tips_uv):
        K = np.asarray(cam.K, np.float64)
        d = np.asarray(cam.dist, np.float64)
        xn = cv2.undistortPoints(np.asarray(uv, np.float64).reshape(1, 1, 2), K, d).reshape(2)
        P = np.hstack([np.asarray(cam.R, np.float64), np.asarray(cam.t, np.float64)[:, None]])
        rows += [xn[0] * P[2] - P[0], xn[1] * P[2] - P[1]]
    _, _, vt = np.linalg.svd(np.asarray(rows))
    X = vt[-1]
    return X[:3] / X[3]


def _ray(cam, uv) -> np.ndarray:
    import cv2

    K = np.asarray(cam.K, np.float64)
    xn = cv2.undistortPoints(np.asarray(uv, np.float64).reshape(1, 1, 2), K, np.asarray(cam.dist, np.float64)).reshape(2)
    return np.asarray(cam.R, np.float64).T @ np.array([xn[0], xn[1], 1.0])


def axis_from_views(cameras: list, tips_uv: np.ndarray, axes_uv: np.ndarray, tip3d: np.ndarray) -> np.ndarray | None:
    """The finger's 3D axis (unit, pointing to the tip) from each view's 2D axis.

    Each view's axis line back-projects to a plane through its camera centre; the planes
    meet in the axis direction. ``None`` when the planes are nearly parallel.
    """
    normals = []
    for cam, uv, a in zip(cameras, tips_uv, axes_uv):
        r1, r2 = _ray(cam, uv), _ray(cam, np.asarray(uv) - 10.0 * np.asarray(a))
        n = np.cross(r1, r2)
        normals.append(n / (np.linalg.norm(n) + 1e-12))
    d = np.cross(normals[0], normals[1])
    if np.linalg.norm(d) < 0.05:
        return None
    d /= np.linalg.norm(d)
    # Orient it so that each view sees the tip at the axis's forward end.
    votes = 0.0
    for cam, a in zip(cameras, axes_uv):
        R = np.asarray(cam.R, np.float64)
        t = np.asarray(cam.t, np.float64)
        K = np.asarray(cam.K, np.float64)

        def px(X):
            x = R @ X + t
            return (K @ (x / x[2]))[:2]

        votes += float(np.dot(px(tip3d) - px(tip3d - 10.0 * d), a))
    return d if votes >= 0 else -d


def init_hypotheses(mesh_tip: np.ndarray, tip3d: np.ndarray, axis: np.ndarray, rolls) -> list[tuple[np.ndarray, np.ndarray]]:
    """Candidate poses ``(R, t)``: the axis and its flip, each at several rolls.

    The mesh's +x goes along ``axis``, its +y (nail) starts toward the phone's +z, and the
    tip vertex sits on ``tip3d``.
    """
    out = []
    for d in (axis, -axis):
        up = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.95 else np.array([0.0, 1.0, 0.0])
        y = up - (up @ d) * d
        y /= np.linalg.norm(y)
        z = np.cross(d, y)
        for r in rolls:
            c, s = np.cos(r), np.sin(r)
            R = np.stack([d, c * y + s * z, -s * y + c * z], axis=1)
            out.append((R, tip3d - R @ mesh_tip))
    return out


@functools.partial(jax.jit, static_argnames=("settings",))
def _score_hypotheses(mesh, cameras, views: ViewTargets, rotvecs, translations, settings: FitSettings):
    """Loss of every hypothesis ``(N, K)`` for frames ``(N, ...)``, first-stage settings."""
    loss_settings, sil = settings.stages()[0]

    def one(views_f, rv, tr):
        return jax.vmap(lambda r, t: total_loss(Pose(r, t), mesh, cameras, views_f, sil, loss_settings))(rv, tr)

    return jax.vmap(one)(views, rotvecs, translations)


def geometric_init(
    mesh: MeshArrays,
    cameras_list: list,
    cameras: Camera,
    views: ViewTargets,
    tips_uv: np.ndarray,
    axes_uv: np.ndarray,
    ok: np.ndarray,
    default_axis: np.ndarray,
    settings: FitSettings = FitSettings(),
    return_loss: bool = False,
) -> Pose | tuple[Pose, jax.Array]:
    """Start poses ``(N,)`` from the two views' 2D tips and mask axes, best of the hypotheses.

    With ``return_loss`` also the first stage's loss of each start ``(N,)`` (for
    :attr:`FrameTargets.init_loss`).

    Args:
        mesh, cameras: mesh arrays and the stacked (rear, top) cameras.
        cameras_list: the same cameras as a list (NumPy side).
        views: stacked :class:`ViewTargets` ``(N, 2, ...)``.
        tips_uv: ``(N, 2, 2)`` 2D tips (rear, top); axes_uv: ``(N, 2, 2)`` unit mask axes
            pointing toward the tip.
        ok: ``(N,)`` frames with both tips found.
        default_axis: the axis used where the views' axes do not determine one.
    """
    from .rasterizer import so3_log

    n = len(ok)
    mesh_tip = np.asarray(mesh.tip, np.float64)
    rv, tr = [], []
    for i in range(n):
        if ok[i]:
            tip3d = triangulate(cameras_list, tips_uv[i])
            axis = axis_from_views(cameras_list, tips_uv[i], axes_uv[i], tip3d)
        else:
            tip3d, axis = np.array([0.0, -70.0, 15.0]), None
        hyps = init_hypotheses(mesh_tip, tip3d, default_axis if axis is None else axis, settings.rolls)
        rv.append([np.asarray(so3_log(jnp.asarray(R, jnp.float32))) for R, _ in hyps])
        tr.append([t for _, t in hyps])
    rv = jnp.asarray(np.array(rv), jnp.float32)
    tr = jnp.asarray(np.array(tr), jnp.float32)
    scores = _score_hypotheses(mesh, cameras, views, rv, tr, settings)
    best = jnp.argmin(jnp.where(jnp.isfinite(scores), scores, jnp.inf), axis=1)
    idx = jnp.arange(n)
    pose = Pose(rv[idx, best], tr[idx, best])
    return (pose, scores[idx, best]) if return_loss else pose


def stack(items):
    """Stack a list of equal pytrees along a new leading axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *items)
