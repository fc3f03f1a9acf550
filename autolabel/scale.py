"""The size of a session's finger: one scale of the phalanx mesh, shared by all its frames.

The built-in phalanx has one size, while real fingers vary by about ±20 % in width and length;
a mesh too small or too large biases every label of its user. The mesh at scale ``s`` is
``s`` times the built-in about the mesh frame's origin (the centre of the DIP-joint end).
:func:`estimate_scale` finds ``s`` for a session as a 7th unknown of its frames' fits: it fits
a sample of the session's runs at the start scale, keeps the accepted frames (at most
``FingerScaleSettings.frames``, spread over the session), and minimises the profile

    E(s) = Σ_i min_δi L_i(δ_i; s),

the frames' final-stage loss (:class:`~autolabel.losses.FitProblem`) with every pose solved
again at the scale (optimistix). The front end is run again at each scale too: the detected
2D tips and the θ cut depend on the phalanx's length, and targets cut for another size bias
the estimate toward it (a 1.25× finger came out 1.18× against targets cut for 1×). ``E`` is
first evaluated at a few scales (``scan``); the best and its neighbours bracket the minimum
and a parabola through them starts the steps, each ``Δs = −b / h`` within the bracket, with
``b`` the exact gradient (the poses at their optimum) and ``h`` the curvature with the poses
free to follow, first Gauss–Newton's through the Schur complement of each frame's normal
equations in ``(δ_i, s)``,

    h = Σ_i (H_ss − H_sp H_pp⁻¹ H_ps),   b = Σ_i (g_s − H_sp H_pp⁻¹ g_p),

then the secant of successive gradients (Gauss–Newton's overestimates it several times over,
the silhouettes' edges being soft). The scan is needed: ``E`` has shallow local minima
(a 0.8× finger's steps from 1× stopped at 1.0).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ._progress import StageTimes
from .conventions import VIEWS
from .errors import SettingsError
from .fit import FitSettings, FrameTargets, solve_frame
from .losses import FitProblem, LossSettings, TouchTarget, ViewTargets
from .meshes import Mesh, MeshArrays
from .rasterizer import Camera, Pose, SilhouetteSettings
from .rig import Rig
from .session import MaskSource, Session
from .targets import frame_targets, prepare_frame
from .track import SessionFits, judge_fits

__all__ = ["FingerScaleSettings", "ScaleEstimate", "ScaleFrame", "estimate_scale", "scale_steps"]


@dataclass(frozen=True)
class FingerScaleSettings:
    """The finger's size relative to the mesh.

    Attributes
    ----------
    scale : the mesh's scale when it is not estimated, and the estimate's start when it is
        (1.0: the mesh as it is).
    estimate : estimate each session's scale from its frames (:func:`estimate_scale`).
    frames : at most this many accepted frames enter the estimate.
    scan : the scales, as factors of ``scale``, at which the loss is first evaluated; real
        fingers are within ±20 % of the built-in one.
    iterations : at most this many steps from the scan's bracket.
    tolerance : the steps stop once one changes the scale by less than this (relative).
    bounds : the range the scale is kept in.
    """

    scale: float = 1.0
    estimate: bool = False
    frames: int = 24
    scan: tuple[float, ...] = (0.7, 0.85, 1.0, 1.2, 1.4)
    iterations: int = 4
    tolerance: float = 2e-3
    bounds: tuple[float, float] = (0.6, 1.6)

    def __post_init__(self):
        lo, hi = self.bounds
        if not 0 < lo <= self.scale <= hi:
            raise SettingsError(f"finger scale {self.scale} must lie within the bounds {self.bounds} (> 0)")
        if self.frames < 1 or self.iterations < 0 or not self.scan:
            raise SettingsError(f"frames must be at least 1, iterations at least 0 and scan not empty, got "
                                f"{self.frames}, {self.iterations}, {self.scan}")


@dataclass(frozen=True)
class ScaleEstimate:
    """What :func:`estimate_scale` found.

    Attributes
    ----------
    scale : the session's scale.
    frames : the accepted frames it rests on (0: none were accepted, and ``scale`` is the start).
    steps : steps taken after the scan.
    curvature : ``h``, the loss's curvature in the scale with the poses free (per unit of
        scale², summed over the frames) at the last step: how well the frames determine it.
    profile : ``(scale, E)`` at the scan's scales: the frames' loss with their poses solved
        again at each.
    history : the scale after each step, the parabola's first.
    """

    scale: float
    frames: int
    steps: int
    curvature: float
    profile: tuple[tuple[float, float], ...]
    history: tuple[float, ...]

    def to_json(self) -> dict:
        """Return the estimate as JSON types (the dataset's ``finger_scale`` metadata)."""
        return {"scale": self.scale, "estimated": True, "frames": self.frames, "steps": self.steps,
                "curvature": self.curvature, "profile": [list(p) for p in self.profile],
                "history": list(self.history)}


def _scaled(mesh: MeshArrays, s) -> MeshArrays:
    return MeshArrays(mesh.vertices * s, mesh.faces, mesh.tip * s)


def _final_only(fit: FitSettings) -> FitSettings:
    """Return settings whose warm solve is the last stage alone, without the temporal prior."""
    tracking = dataclasses.replace(fit.tracking, prior_per_rad2=0.0, prior_per_mm2=0.0)
    return dataclasses.replace(fit, tracking=tracking, stages=dataclasses.replace(fit.stages,
                                                                                  warm_skips_first_stage=True))


@functools.partial(jax.jit, static_argnames=("fit",))
def _resolve(mesh: MeshArrays, cameras: Camera, views: ViewTargets, touch: TouchTarget | None, poses: Pose, s,
             fit: FitSettings) -> tuple[Pose, jax.Array]:
    """Each frame's pose solved again at scale ``s`` from ``poses`` (the last stage), and its loss."""
    loss = fit.stage_losses()[-1]

    def one(args):
        view, t, pose = args
        problem = FitProblem(_scaled(mesh, s), cameras, view, loss, fit.silhouette, t)
        pose, _, _, _ = solve_frame(pose, problem, fit, True)
        r = problem.residuals(pose)
        return pose, jnp.sum(r * r)

    return jax.lax.map(one, (views, touch, poses))


@functools.partial(jax.jit, static_argnames=("loss", "silhouette"))
def _reduced(mesh: MeshArrays, cameras: Camera, views: ViewTargets, touch: TouchTarget | None, poses: Pose, s,
             loss: LossSettings, silhouette: SilhouetteSettings) -> tuple[jax.Array, jax.Array]:
    """Return each frame's scale normal equations ``(h (K,), b (K,))``, its pose eliminated."""

    def one(args):
        view, t, pose = args

        def residuals(z):
            problem = FitProblem(_scaled(mesh, s + z[6]), cameras, view, loss, silhouette, t)
            return problem.residuals(pose.retract(z[:6], mesh.tip * s))

        z = jnp.zeros(7, jnp.float32)
        J = jax.jacfwd(residuals)(z)
        r = residuals(z)
        H, g = J.T @ J, J.T @ r
        # A hair of damping keeps a pose direction the views do not see from a singular solve.
        Hpp = H[:6, :6] + 1e-6 * jnp.trace(H[:6, :6]) * jnp.eye(6)
        x = jnp.linalg.solve(Hpp, jnp.stack([H[:6, 6], g[:6]], -1))
        return H[6, 6] - H[:6, 6] @ x[:, 0], g[6] - H[:6, 6] @ x[:, 1]

    return jax.lax.map(one, (views, touch, poses))


@dataclass(frozen=True)
class ScaleFrame:
    """One frame of a scale estimate: what its front end is run on at each scale.

    Attributes
    ----------
    stem : the frame.
    masks : ``{view: (H, W) bool}`` its finger masks.
    hints : ``{view: (2,) px}`` its 2D tips at the start scale: the mask regions followed.
    touch_mm : ``(3,)`` its touch (NaN: none).
    """

    stem: str
    masks: Mapping[str, np.ndarray]
    hints: Mapping[str, np.ndarray]
    touch_mm: np.ndarray


def _targets(frames: Sequence[ScaleFrame], rig: Rig, hand: str, digit: str, mesh: Mesh, s: float,
             settings) -> FrameTargets:
    """Build the frames' targets at scale ``s``: the 2D tips and the θ cut depend on the phalanx's size."""
    scaled = mesh.scaled(s)
    preps = []
    for f in frames:
        preps.append(prepare_frame(f.stem, f.masks, rig, hand, digit, scaled, settings.tips, hints=f.hints))
        preps[-1].touch_mm = f.touch_mm
    # The start poses come from the fits at the start scale: the hypotheses are not scored.
    return frame_targets(preps, rig, hand, digit, MeshArrays.from_mesh(scaled), settings.fit, settings.init,
                         score=False)


@dataclass
class _Point:
    """The profile at one scale: the targets cut for it, which frames they hold, the solved poses, their losses."""

    targets: FrameTargets
    valid: np.ndarray
    poses: Pose
    loss: np.ndarray


def _parabola_vertex(x, y) -> float:
    """Return the abscissa of the vertex of the parabola through three points (the middle one lowest)."""
    (x0, x1, x2), (y0, y1, y2) = x, y
    num = (x1 - x0) ** 2 * (y1 - y2) - (x1 - x2) ** 2 * (y1 - y0)
    den = (x1 - x0) * (y1 - y2) - (x1 - x2) * (y1 - y0)
    return x1 - 0.5 * num / den if den != 0 else x1


def scale_steps(
    frames: Sequence[ScaleFrame], poses: Pose, rig: Rig, hand: str, digit: str, mesh: Mesh, settings,
) -> ScaleEstimate:
    """Minimise the profile ``E(s)`` over ``K`` frames: a scan, a parabola, then steps (module docstring).

    Parameters
    ----------
    frames : the frames (:class:`ScaleFrame`).
    poses : ``(K,)`` their poses at ``settings.finger_scale.scale``, the start.
    rig, hand, digit : the session's cameras and finger.
    mesh : the phalanx at scale 1.
    settings : :class:`~autolabel.label.LabelSettings`: the front end, how poses are solved
        (the last stage's weights define the loss), and ``finger_scale``.

    Returns
    -------
    :class:`ScaleEstimate`; ``frames`` counts those whose front end succeeds at every scale
    of the scan (the others are left out).
    """
    fs = settings.finger_scale
    arrays, cameras = MeshArrays.from_mesh(mesh), rig.stacked(VIEWS)
    fit = _final_only(settings.fit)
    loss = fit.stage_losses()[-1]

    def point(s: float, start: Pose, targets: FrameTargets | None = None) -> _Point:
        targets = targets or _targets(frames, rig, hand, digit, mesh, s, settings)
        got, E = _resolve(arrays, cameras, targets.views, targets.touch, start, jnp.float32(s), fit)
        return _Point(targets, np.asarray(targets.valid, bool), got, np.asarray(E, np.float64))

    lo, hi = fs.bounds
    grid = sorted({float(np.clip(fs.scale * f, lo, hi)) for f in fs.scan})
    scanned: dict[float, _Point] = {}
    for s in sorted(grid, key=lambda g: abs(g - fs.scale)):  # outward from the start, each from its neighbour
        near = min(scanned, key=lambda g: abs(g - s), default=None)
        scanned[s] = point(s, poses if near is None else scanned[near].poses)
    use = np.logical_and.reduce([p.valid for p in scanned.values()])
    profile = tuple((s, float(scanned[s].loss @ use)) for s in grid)
    if not use.any():
        return ScaleEstimate(fs.scale, 0, 0, 0.0, profile, ())
    k = int(np.argmin([E for _, E in profile]))
    left, right = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    s, poses = grid[k], scanned[grid[k]].poses
    if 0 < k < len(grid) - 1:
        s = float(np.clip(_parabola_vertex(grid[k - 1 : k + 2], [E for _, E in profile[k - 1 : k + 2]]), left, right))
    history, h, last = [s], 0.0, None
    for _ in range(fs.iterations):
        here = point(s, poses)
        valid = (here.valid & use).astype(np.float64)
        hs, bs = _reduced(arrays, cameras, here.targets.views, here.targets.touch, here.poses, jnp.float32(s), loss,
                          fit.silhouette)
        h, b = float(np.asarray(hs, np.float64) @ valid), float(np.asarray(bs, np.float64) @ valid)
        curvature = h
        if last is not None and (secant := (b - last[1]) / (s - last[0])) > 0:
            curvature = secant
        last = (s, b)
        step = -b / curvature if curvature > 0 else 0.0
        for _ in range(4):  # halve a step that makes the fits worse (same targets)
            trial = float(np.clip(s + step, left, right))
            moved = point(trial, here.poses, here.targets)
            if moved.loss @ valid <= here.loss @ valid:
                break
            step /= 2
        else:
            break
        change = abs(trial - s)
        s, poses = trial, moved.poses
        history.append(s)
        if change < fs.tolerance * s:
            break
    return ScaleEstimate(s, int(use.sum()), len(history) - 1, h, profile, tuple(history))


def estimate_scale(
    session: Session, source: MaskSource, mesh: Mesh, settings, lanes: int = 1, times: StageTimes | None = None,
) -> ScaleEstimate:
    """Estimate the scale of ``mesh`` that fits ``session``'s finger (module docstring).

    Runs of the session spread over it are fitted at the start scale and judged as the
    labelling judges them; up to ``settings.finger_scale.frames`` of their accepted frames,
    spread over them, enter :func:`scale_steps`.

    Parameters
    ----------
    session, source : the session and where its masks come from.
    mesh : the phalanx at scale 1.
    settings : :class:`~autolabel.label.LabelSettings` (``finger_scale``, and how frames are
        fitted and judged).
    lanes : runs solved side by side (execution only).
    times : where the stages' seconds are added (``scale`` for the steps).

    Returns
    -------
    :class:`ScaleEstimate`; with no accepted frame, the start scale and ``frames = 0``.
    """
    times = times or StageTimes()
    fs = settings.finger_scale
    R, n = settings.fit.tracking.restart_every, len(session.stems)
    runs = -(-n // R)
    chosen = np.unique(np.round(np.linspace(0, runs - 1, min(runs, -(-fs.frames // R) + 1))).astype(int))
    start = mesh.scaled(fs.scale)
    fits = SessionFits(session, source, start, settings, lanes, times)
    preps, rotations, tips = [], [], []
    for r in chosen:
        track = fits.frames(r * R, min(n, (r + 1) * R))
        ok = np.flatnonzero(judge_fits(session, track, settings)[0].accepted)
        preps += [track.preps[i] for i in ok]
        rotations.append(track.rotation[ok])
        tips.append(track.tip[ok])
    if not preps:
        return ScaleEstimate(fs.scale, 0, 0, 0.0, (), ())
    keep = np.unique(np.round(np.linspace(0, len(preps) - 1, min(len(preps), fs.frames))).astype(int))
    R_k, tip_k = np.concatenate(rotations)[keep], np.concatenate(tips)[keep]
    with times("masks"):
        masks = source.masks([preps[i].stem for i in keep])[0]
    frames = [ScaleFrame(p.stem, {v: masks[v][p.stem] for v in VIEWS}, dict(zip(VIEWS, p.tips, strict=True)),
                         p.touch_mm) for p in (preps[i] for i in keep)]
    poses = Pose.from_matrix(jnp.asarray(R_k, jnp.float32),
                             jnp.asarray(tip_k - R_k @ np.asarray(start.tip, np.float64), jnp.float32))
    with times("scale"):
        return scale_steps(frames, poses, session.rig, session.hand, session.digit, mesh, settings)
