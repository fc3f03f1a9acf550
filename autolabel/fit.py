"""Per-frame 6-DoF pose fits: optimistix solves of the paper's loss, warm-started in time.

Each frame's unknown is a tangent ``δ = (δω, δt)`` around a start pose, applied by
:meth:`autolabel.rasterizer.Pose.retract` about the mesh's tip vertex, so rotation and
translation stay decoupled and the 6 unknowns are well scaled (rad, mm). The loss (5) is
a sum of squares (:class:`~autolabel.losses.FitProblem`), so Gauss–Newton methods solve it
with forward-mode Jacobians (6 tangents against thousands of residuals): Levenberg–Marquardt
(default), Gauss–Newton with step lengths from the curvature the last step met
(:class:`CurvatureStep`; a silhouette loss is flatter than its Gauss–Newton model far from
the optimum), or plain Gauss–Newton; BFGS and plain gradient descent (the paper's)
minimise the scalar instead, for comparison.

A solve runs in two stages (:class:`StageSettings`): first with the tip term (β), which
pulls the mesh into the basin quickly; then with ``beta_final``, which removes most of the
tip term's bias where a foreshortened phalanx's contour tip and its tip vertex part. A
frame warm-started from its predecessor is already in the basin and runs the second stage
only.

:func:`fit_sequence` runs consecutive frames through ``lax.scan`` in runs of
``TrackingSettings.restart_every`` frames, each frame starting from the previous frame's
solution, or from its geometric initialisation when that scores a lower loss or the
previous frame failed; a frame's start hypotheses can be left to the scan, which scores
them only where the warm start is in doubt (:attr:`FrameTargets.starts`). ``lanes`` runs
go side by side under ``vmap``. Shapes are static (frames padded to whole runs), so a
session compiles once. Failure is a value: every frame records its solver outcome
(:data:`RESULT_NAMES`), its steps and whether its pose is usable; nothing raises inside the
batch.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx

from .errors import SettingsError
from .losses import FitProblem, LossSettings, TouchTarget, ViewTargets
from .meshes import MeshArrays
from .rasterizer import Camera, Pose, SilhouetteSettings, so3_log

__all__ = [
    "RESULT_NAMES", "CurvatureStep", "FitOutput", "FitSettings", "FrameTargets", "SolverSettings", "StageSettings",
    "TrackingSettings", "best_start", "fit_sequence", "result_name", "solve_frame", "stack",
]

SOLVERS = ("lm", "scaled-gn", "gn", "bfgs", "gd")

#: Solver outcomes by code (:attr:`FitOutput.result`); ``-1`` is "not fitted", and a code
#: past the end an outcome that this list does not name.
RESULT_NAMES = (
    "successful", "max_steps_reached", "nonlinear_max_steps_reached", "nonlinear_divergence", "singular",
    "breakdown", "stagnation",
)
#: Outcomes that leave a usable pose: success, or the best iterate at the step limit.
USABLE_RESULTS = ("successful", "max_steps_reached", "nonlinear_max_steps_reached")


@dataclass(frozen=True)
class SolverSettings:
    """The numerics of one solve.

    Attributes
    ----------
    method : ``"lm"`` (Levenberg–Marquardt), ``"scaled-gn"`` (Gauss–Newton steps lengthened
        or shortened by the curvature that the last step met, :class:`CurvatureStep`),
        ``"gn"`` (Gauss–Newton), ``"bfgs"`` or ``"gd"`` (gradient descent, as in the paper).
        ``"scaled-gn"`` took 0.84× (clean masks) and 0.79× (noisy) the steps of ``"lm"`` on
        ``bench_fit.py``'s sessions and fitted a noisy 192-frame session 1.15–1.26× as fast
        (``autolabel label``'s fit stage, 12.3 → 9.7 steps a frame); but one of its rows,
        noisy right index, lost 0.11 mm of median tip error (2.24 → 2.35 mm; the others
        within 0.03 mm), more than the 0.05 mm a default may lose, so it is not the default.
    max_steps : step limit of each stage; a stage that reaches it keeps its best iterate
        (``max_steps_reached``, usable). Levenberg–Marquardt (the default until 2026-12-24)
        refuses hardly any step here: traced on a noisy 16-frame session, every step was
        accepted and the damping fell 3.5× a step, yet the steps shrank only 0.7–0.8× a
        step, because along the Gauss–Newton step the loss kept falling to 3× its length
        (the Jacobian matched central differences to 0.1 %). Stopping after refused steps
        therefore never fired; doubling the step while the loss fell faster than modelled
        (up to 2×, 4×, 8×) took 0.87–1.71× the steps; :class:`CurvatureStep` fewer
        (``method``).
    rtol, atol : optimistix's Cauchy tolerances on the step (rad, mm) and on the change of
        the residuals. 3e-2 stops a stage once a step moves the pose by less than ~2° and
        0.03 mm: on synthetic sessions that gave the tip errors of 1e-3 in half the steps.
    residual_norm : how the Cauchy test measures the residuals' change between steps:
        ``"max"`` (optimistix's default), every one of them within the tolerances;
        ``"rms"``, their root mean square. The step is always measured by its largest
        component. In float32 a few soft contour pixels of thousands keep changing by more
        than 3 % after the tip has settled. On ``benchmarks/bench_fit.py``'s sessions
        ``"rms"`` took 25 % (clean masks) and 28 % (noisy) fewer steps, every row's median
        tip error within 0.05 mm (0.04 mm worse to 0.08 mm better), and labelling 32 raw
        sessions accepted no more labels more than 5 mm off (58 against 60); but the
        rotation, which silhouettes constrain least, is left less converged (clean left
        thumb 1.7° → 3.2° median; with exact targets, 3.6° on a right index), so it is
        not the default.
    learning_rate : gradient descent's step size.
    max_step_scale : ``"scaled-gn"``: the longest step, as a multiple of the Gauss–Newton step.
    """

    method: str = "lm"
    max_steps: int = 15
    rtol: float = 3e-2
    atol: float = 3e-2
    residual_norm: str = "max"
    learning_rate: float = 1e-5
    max_step_scale: float = 2.0

    def __post_init__(self):
        if self.method not in SOLVERS:
            raise SettingsError(f"solver method must be one of {SOLVERS}, got {self.method!r}")
        if self.residual_norm not in ("rms", "max"):
            raise SettingsError(f"residual_norm must be 'rms' or 'max', got {self.residual_norm!r}")
        if self.max_steps < 1:
            raise SettingsError(f"max_steps must be at least 1, got {self.max_steps}")
        if not self.max_step_scale >= 1.0:
            raise SettingsError(f"max_step_scale must be at least 1, got {self.max_step_scale}")


@dataclass(frozen=True)
class StageSettings:
    """The two-stage schedule of a solve.

    Attributes
    ----------
    beta_final : the tip weight of the second stage (``None``: a single stage, the paper's).
    beta_final_vertex : the second stage's tip weight in views whose tip is the projected
        vertex (:attr:`autolabel.tips.TipResult.on_vertex`): such a tip has no contour bias
        for ``beta_final`` to remove, so it keeps guiding the fit (``None``: ``beta_final``).
    warm_skips_first_stage : a warm-started frame goes straight to the second stage: its
        start is already in the basin that the first stage's tip term is there to find.
    """

    beta_final: float | None = 0.3
    beta_final_vertex: float | None = 1.0
    warm_skips_first_stage: bool = True


@dataclass(frozen=True)
class TrackingSettings:
    """How consecutive frames help each other.

    Attributes
    ----------
    restart_every : frames per warm-started run; the next run starts afresh from its first
        frame's geometric initialisation (a bad fit cannot carry over further).
    predict : the orientation a warm start begins from: ``"previous"``, the previous frame's;
        ``"velocity"``, that turned on at the rate it turned from the frame before.
    warm_margin : a frame starts from the previous frame's orientation (placed at its own
        triangulated tip) unless that start's loss exceeds this multiple of the geometric
        initialisation's: the initialisation always matches the 2D tips, so an equal-loss
        test would nearly always pick it and lose the temporal information.
    rescore_margin : where the start hypotheses are left to the fit to score
        (:attr:`FrameTargets.starts`), a frame that follows a usable fit scores them all
        (and may then refuse the warm start) only when its tracked start's loss exceeds
        this multiple of the first hypothesis's; otherwise it starts warm, the others
        unscored. Scoring 7 hypotheses costs about half of a warm frame's solve, and the
        best of them beats the tracked start by ``warm_margin`` at a few frames in a
        hundred. 0 scores every frame's, as scoring them ahead does.
    prior_per_rad2, prior_per_mm2 : a temporal prior on warm-started frames: the loss grows
        by ``prior_per_rad2 · |δω|² + prior_per_mm2 · |δt|²`` for a move ``δ`` from the
        previous frame's pose. Silhouettes of a short, round phalanx say little about its
        orientation, and noisy masks then tilt it frame by frame; real motion at 30 fps
        turns it by about a degree a frame. 0 disables it (the paper's independent fits).
    """

    restart_every: int = 16
    predict: str = "previous"
    warm_margin: float = 1.5
    rescore_margin: float = 1.0
    prior_per_rad2: float = 400.0
    prior_per_mm2: float = 0.05

    def __post_init__(self):
        if self.restart_every < 1:
            raise SettingsError(f"restart_every must be at least 1, got {self.restart_every}")
        if self.predict not in ("previous", "velocity"):
            raise SettingsError(f"predict must be 'previous' or 'velocity', got {self.predict!r}")


@dataclass(frozen=True)
class FitSettings:
    """How poses are solved: numerics, schedule, tracking, loss weights and rendering.

    ``silhouette.sigma`` is also the σ of the matched targets (:func:`~autolabel.losses.prepare_view`).
    """

    solver: SolverSettings = SolverSettings()
    stages: StageSettings = StageSettings()
    tracking: TrackingSettings = TrackingSettings()
    loss: LossSettings = LossSettings()
    silhouette: SilhouetteSettings = SilhouetteSettings()

    def stage_losses(self) -> tuple[LossSettings, ...]:
        """Return the loss weights of each stage, first to last."""
        if self.stages.beta_final is None:
            return (self.loss,)
        final = dataclasses.replace(self.loss, beta=self.stages.beta_final, beta_vertex=self.stages.beta_final_vertex)
        return self.loss, final


class FrameTargets(eqx.Module):
    """Everything one frame's fit needs; stack leading axes for frames.

    Attributes
    ----------
    views : :class:`~autolabel.losses.ViewTargets` with a leading view axis.
    init : the geometric initial pose (:func:`autolabel.init.geometric_init`): the best of
        ``starts``, or their first where they are left to the fit to score.
    valid : ``()`` bool, False for frames not to be fitted (padding, no finger).
    init_loss : ``()`` the first stage's loss at ``init``; NaN where ``starts`` are left to
        the fit, which scores them only where a frame needs them (:class:`TrackingSettings`).
    touch : the frame's touch, for the touch term of the loss, or None (no touch term).
    starts : ``(K,)`` the start hypotheses (:func:`autolabel.init.start_hypotheses`), or None.
    """

    views: ViewTargets
    init: Pose
    valid: jax.Array
    init_loss: jax.Array
    touch: TouchTarget | None = None
    starts: Pose | None = None


class FitOutput(eqx.Module):
    """Per-frame results (leading frame axis).

    Attributes
    ----------
    pose : the fitted pose (the start, for frames not fitted).
    loss : the final stage's loss (5) at ``pose``, prior excluded.
    steps : solver steps over all stages.
    result : the worst outcome over the stages, an index into :data:`RESULT_NAMES`
        (``-1``: not fitted).
    warm : whether the frame started from its predecessor's pose.
    usable : whether the pose can be used: fitted, a usable outcome, a finite loss.
    """

    pose: Pose
    loss: jax.Array
    steps: jax.Array
    result: jax.Array
    warm: jax.Array
    usable: jax.Array


def result_name(code: int) -> str:
    """Name a :attr:`FitOutput.result` code (``"successful"``, ``"not_fitted"``, ...)."""
    code = int(code)
    if code == -1:
        return "not_fitted"
    return RESULT_NAMES[code] if 0 <= code < len(RESULT_NAMES) else "other_failure"


def _result_code(result) -> jax.Array:
    """Our code of an optimistix ``RESULTS`` item, through its public comparisons."""
    code = jnp.asarray(len(RESULT_NAMES), jnp.int32)
    for k in reversed(range(len(RESULT_NAMES))):
        try:
            item = getattr(optx.RESULTS, RESULT_NAMES[k])
        except (AttributeError, KeyError):  # a name this optimistix version does not have
            continue
        code = jnp.where(result == item, k, code)
    return code


def _usable(code: jax.Array) -> jax.Array:
    return jnp.isin(code, jnp.asarray([RESULT_NAMES.index(n) for n in USABLE_RESULTS]))


def _cauchy_norm(residual_norm: str):
    """Return the norm that optimistix's Cauchy test applies to the step and to the residuals' change.

    The step is the 6-vector of unknowns (the largest component counts); anything larger is
    the residuals (``residual_norm``).
    """
    residuals = optx.rms_norm if residual_norm == "rms" else optx.max_norm

    def norm(x) -> jax.Array:
        size = sum(leaf.size for leaf in jax.tree.leaves(x))
        return optx.max_norm(x) if size <= 6 else residuals(x)

    return norm


class _ScaleState(eqx.Module):
    scale: jax.Array


class CurvatureStep(optx.AbstractSearch):
    """A step-length search for Gauss–Newton: the next step's length from the curvature the last one met.

    Far from the optimum a silhouette loss grows about linearly with the offset (the
    mismatched area) while its Gauss–Newton model, which sees only the blurred edge, is a
    steep parabola: the Newton step then falls short, and the loss keeps falling to several
    times its length. After each step, a parabola through the loss before it, its slope
    ``gᵀΔ`` and the loss after it gives the step's best multiple ``t* = −gᵀΔ / (2 b)``
    (``b`` the parabola's curvature term); the next step is the Newton step times the last
    scale times ``t*``, within ``[1/2, max_scale]``. A step that raised the loss is refused
    and retried shorter (×``t*`` within ``[0.1, 0.5]``). No extra evaluation: each step costs
    one residual-and-Jacobian evaluation, as a Levenberg–Marquardt step does.
    """

    max_scale: float = 2.0

    def init(self, y, f_info_struct) -> _ScaleState:
        """Start at the Newton step's own length."""
        return _ScaleState(jnp.array(1.0))

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state: _ScaleState):
        """Return ``(next scale, whether y_eval is accepted, result, state)`` (optimistix's search protocol)."""
        y_diff = jax.tree.map(lambda a, b: a - b, y_eval, y)
        slope = f_info.compute_grad_dot(y_diff)  # the loss's change to first order
        change = f_eval_info.as_min() - f_info.as_min()
        curvature = change - slope
        best = jnp.where(curvature > 0, -slope / (2 * jnp.maximum(curvature, 1e-30)), self.max_scale)
        accept = first_step | (change <= 0)
        scale = jnp.where(accept, jnp.clip(state.scale * best, 0.5, self.max_scale),
                          state.scale * jnp.clip(best, 0.1, 0.5))
        scale = jnp.where(first_step, 1.0, scale)
        return scale, accept, optx.RESULTS.successful, _ScaleState(scale)


def _silent(**_) -> None:
    pass


class _ScaledGaussNewton(optx.AbstractGaussNewton):
    """Gauss–Newton directions (Cholesky of ``JᵀJ``) with :class:`CurvatureStep` lengths."""

    rtol: float
    atol: float
    norm: Callable = eqx.field(static=True)
    descent: optx.NewtonDescent
    search: CurvatureStep
    verbose: Callable = eqx.field(static=True, default=_silent)


def _solver(settings: SolverSettings):
    cholesky = lx.Normal(lx.Cholesky())
    norm = _cauchy_norm(settings.residual_norm)
    if settings.method == "scaled-gn":
        return _ScaledGaussNewton(settings.rtol, settings.atol, norm, optx.NewtonDescent(linear_solver=cholesky),
                                  CurvatureStep(settings.max_step_scale))
    if settings.method == "lm":
        return optx.LevenbergMarquardt(settings.rtol, settings.atol, norm=norm, linear_solver=cholesky)
    if settings.method == "gn":
        return optx.GaussNewton(settings.rtol, settings.atol, norm=norm, linear_solver=cholesky)
    if settings.method == "bfgs":
        return optx.BFGS(settings.rtol, settings.atol, norm=norm)
    return optx.GradientDescent(settings.learning_rate, settings.rtol, settings.atol, norm=norm)


def _dense_jacobian(fn):
    """``fn(delta, args)`` whose linearisation holds its ``(R, 6)`` Jacobian as a matrix.

    optimistix linearises the residuals once per step and then applies the linear map
    several times (Levenberg–Marquardt: the damped normal equations, the trust region's
    predicted reduction). Left to ``jax.linearize``, each application re-runs the
    rasterizer's tangent contraction; computing the 6 columns once (``jacfwd``) and storing
    them makes every later application a small matmul (LM 1.4× faster per frame, same
    iterates; ``benchmarks/bench_fit.py``). Differentiates in ``delta`` only.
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


def best_start(problem: FitProblem, starts: Pose) -> tuple[Pose, jax.Array]:
    """Return the start of least loss among ``starts`` ``(K,)`` under ``problem``, and its loss (NaN never wins)."""
    scores = jax.vmap(problem.loss)(starts)
    best = jnp.argmin(jnp.where(jnp.isnan(scores), jnp.inf, scores))
    return jax.tree.map(lambda x: x[best], starts), scores[best]


def solve_frame(
    start: Pose, problem: FitProblem, settings: FitSettings, warm: jax.Array | bool = False
) -> tuple[Pose, jax.Array, jax.Array, jax.Array]:
    """Solve one frame from ``start`` through every stage.

    Parameters
    ----------
    start : the start pose.
    problem : the frame's problem; its loss weights are replaced by each stage's.
    settings : :class:`FitSettings`.
    warm : ``start`` is the previous frame's solution: the temporal prior is added, and with
        ``settings.stages.warm_skips_first_stage`` the first stage is skipped.

    Returns
    -------
    (pose, steps, result, loss) : the final pose, the total number of steps, the worst
        outcome code over the stages (:data:`RESULT_NAMES`) and the final stage's loss (5)
        at the pose, prior excluded (from the solver's last residuals for the least-squares
        methods, which hold them already).
    """
    method = settings.solver.method
    least_squares = method in ("scaled-gn", "lm", "gn")
    solver = _solver(settings.solver)
    tr = settings.tracking
    weights = jnp.asarray([tr.prior_per_rad2] * 3 + [tr.prior_per_mm2] * 3, jnp.float32)
    prior = jnp.where(warm, 1.0, 0.0) * jnp.sqrt(weights)
    tip = problem.mesh.tip

    def stage(state, stage_problem: FitProblem):
        # The prior is on the whole move from ``start`` (``offset``): the stages' deltas add up
        # (to first order).
        pose, offset, steps, result, _ = state

        def fn(delta, args):
            p0, off = args
            r = jnp.concatenate([stage_problem.residuals(p0.retract(delta, tip)), prior * (off + delta)])
            return r if least_squares else jnp.sum(r * r)

        y0 = jnp.zeros(6, jnp.float32)
        args, max_steps = (pose, offset), settings.solver.max_steps
        if least_squares:
            sol = optx.least_squares(  # pyright: ignore[reportArgumentType]
                _dense_jacobian(fn), solver, y0, args, options={"jac": "fwd"}, max_steps=max_steps, throw=False)
        else:
            sol = optx.minimise(fn, solver, y0, args, max_steps=max_steps, throw=False)  # pyright: ignore[reportArgumentType]
        # A stage that ran out of steps still improved the pose: keep its last iterate.
        pose = pose.retract(sol.value, tip)
        if least_squares:  # residuals at the last accepted iterate, prior last
            r = sol.state.f_info.residual[:-6]
            loss = jnp.sum(r * r) + jnp.sum(stage_problem.targets.constant)
        else:
            loss = stage_problem.loss(pose)
        return (pose, offset + sol.value, steps + sol.stats["num_steps"].astype(jnp.int32),
                jnp.maximum(result, _result_code(sol.result)), loss)

    state = (start, jnp.zeros(6, jnp.float32), jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32),
             jnp.zeros((), jnp.float32))
    losses = settings.stage_losses()
    for k, loss_settings in enumerate(losses):
        stage_problem = problem.with_settings(loss_settings, settings.silhouette)
        if k == 0 and len(losses) > 1 and settings.stages.warm_skips_first_stage:
            state = jax.lax.cond(warm, lambda st: st, lambda st, p=stage_problem: stage(st, p), state)
        else:
            state = stage(state, stage_problem)
    pose, _, steps, result, loss = state
    return pose, steps, result, loss


def _scan_run(mesh: MeshArrays, cameras: Camera, run: FrameTargets, settings: FitSettings) -> FitOutput:
    """Warm-started solves over one run of frames ``(C, ...)`` with ``lax.scan``."""
    first_loss, final_loss = settings.stage_losses()[0], settings.stage_losses()[-1]

    def step(carry, frame: FrameTargets):
        prev, prev_ok, before, before_ok = carry
        problem = FitProblem(mesh, cameras, frame.views, first_loss, settings.silhouette, frame.touch)
        # The previous frame's orientation (turned on at the rate it turned from the frame
        # before, with settings.tracking.predict == "velocity"), moved so that its tip sits
        # where this frame's views put it (the geometric initialisation's tip).
        R = prev.rotation
        if settings.tracking.predict == "velocity":
            turning = prev_ok & before_ok
            R = jnp.where(turning, R @ before.rotation.T @ R, R)
        tracked = Pose(so3_log(R), frame.init.apply(mesh.tip) - R @ mesh.tip)
        # Scored as the initialisation is, without the touch term.
        unscored = FitProblem(mesh, cameras, frame.views, first_loss, settings.silhouette)
        tracked_loss = unscored.loss(tracked)
        init, init_loss = frame.init, frame.init_loss
        left_unscored = jnp.asarray(False)
        starts = frame.starts
        if starts is not None:  # scored here, where the tracked start is in doubt
            probe = unscored.loss(jax.tree.map(lambda x: x[0], starts))
            doubt = ~prev_ok | ~(tracked_loss <= settings.tracking.rescore_margin * probe)
            score = frame.valid & jnp.isnan(init_loss) & doubt
            left_unscored = jnp.isnan(init_loss) & ~score
            init, init_loss = jax.lax.cond(score, lambda: best_start(unscored, starts), lambda: (init, init_loss))
        # An initialisation left unscored does not refuse the warm start; a NaN loss of the
        # tracked start, or of every scored hypothesis, does, as before.
        warm = prev_ok & (left_unscored | (tracked_loss <= settings.tracking.warm_margin * init_loss))
        start = jax.tree.map(lambda a, b: jnp.where(warm, a, b), tracked, init)

        def run_solve(_):
            return solve_frame(start, problem, settings, warm)

        def skip(_):
            loss = problem.with_settings(final_loss).loss(start)
            return start, jnp.zeros((), jnp.int32), jnp.full((), -1, jnp.int32), loss

        pose, steps, result, loss = jax.lax.cond(frame.valid, run_solve, skip, None)
        ok = frame.valid & _usable(result) & jnp.isfinite(loss)
        carry = (jax.tree.map(lambda a, b: jnp.where(ok, a, b), pose, prev), ok, prev, prev_ok)
        return carry, FitOutput(pose, loss, steps, result, warm, ok)

    first = jax.tree.map(lambda x: x[0], run.init)
    no = jnp.zeros((), bool)
    _, out = jax.lax.scan(step, (first, no, first, no), run)
    return out


@functools.partial(jax.jit, static_argnames=("settings",))
def _fit_runs(mesh: MeshArrays, cameras: Camera, runs: FrameTargets, settings: FitSettings) -> FitOutput:
    """``(L, C, ...)``: ``L`` lanes of ``C``-frame runs, vmapped over lanes.

    One lane is not vmapped: under ``vmap`` the ``lax.cond`` that skips invalid (padding,
    no-finger) frames becomes a select that solves them too (measured 6× slower), and the one
    that skips a warm frame's start hypotheses scores them all.
    """
    if runs.valid.shape[0] == 1:
        out = _scan_run(mesh, cameras, jax.tree.map(lambda x: x[0], runs), settings)
        return jax.tree.map(lambda x: x[None], out)
    return jax.vmap(lambda c: _scan_run(mesh, cameras, c, settings))(runs)


def fit_sequence(
    mesh: MeshArrays, cameras: Camera, frames: FrameTargets, settings: FitSettings = FitSettings(),
    lanes: int = 1, run_length: int | None = None,
) -> FitOutput:
    """Fit ``N`` consecutive frames (leading axis of ``frames``), warm-started run by run.

    Parameters
    ----------
    mesh : the phalanx.
    cameras : the views' cameras stacked ``(V,)``.
    frames : :class:`FrameTargets` with a leading frame axis ``(N, ...)``.
    settings : :class:`FitSettings`.
    lanes : runs solved side by side under ``vmap`` (pays off on a GPU); execution only.
    run_length : frames per run, at most ``settings.tracking.restart_every`` (the default).
        A caller whose sequences are never longer than ``n`` frames passes ``min(n,
        restart_every)`` to pad less; the fits are the same.

    Returns
    -------
    :class:`FitOutput` ``(N,)``. Frames are padded to whole runs and groups of ``lanes``, so
    every call with the same settings and run shape reuses one compilation.
    """
    if lanes < 1:
        raise SettingsError(f"lanes must be at least 1, got {lanes}")
    n = int(frames.valid.shape[0])
    C = min(run_length or settings.tracking.restart_every, settings.tracking.restart_every)
    per_call = C * lanes
    total = -(-n // per_call) * per_call
    padded = jax.tree.map(lambda x: _pad(x, total), frames)
    padded = eqx.tree_at(lambda f: f.valid, padded, _pad(frames.valid, total, fill=False))
    outs = []
    for start in range(0, total, per_call):
        group = jax.tree.map(lambda x, s=start: x[s : s + per_call].reshape((lanes, C) + x.shape[1:]), padded)
        out = _fit_runs(mesh, cameras, group, settings)
        outs.append(jax.tree.map(lambda x: x.reshape((per_call,) + x.shape[2:]), out))
    return jax.tree.map(lambda *xs: jnp.concatenate(xs)[:n], *outs)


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


def stack(items):
    """Stack a list of equal pytrees along a new leading axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *items)
