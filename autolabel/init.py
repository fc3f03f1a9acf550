"""Geometric initialisation: a start pose per frame from the two views' 2D tips and axes.

The 2D tips of both views triangulate to the 3D tip (:func:`autolabel.geometry.triangulate`)
and their image directions to the phalanx's 3D axis (:func:`autolabel.geometry.phalanx_axis`);
where the views do not determine an axis, the hand and digit give a typical one
(:func:`default_axis`). A phalanx's silhouettes barely tell its axis from the axis flipped,
nor the nail side from the pad, so several hypotheses are built around that axis and its
flip (:func:`hypotheses`), and one along the digit's typical axis, nail up, as well
(:func:`start_hypotheses`). They are scored by the first fit stage's loss, every frame's
in one compiled call (:func:`geometric_init`), or left to the fit, which scores a frame's
only where its warm start is in doubt (:attr:`autolabel.fit.FrameTargets.starts`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from .conventions import VIEWS
from .fit import FitSettings, best_start
from .geometry import phalanx_axis, triangulate
from .losses import FitProblem, ViewTargets
from .meshes import MeshArrays
from .rasterizer import Camera, Pose
from .rig import Rig

__all__ = ["InitSettings", "best_starts", "default_axis", "geometric_init", "hypotheses", "start_hypotheses"]


@dataclass(frozen=True)
class InitSettings:
    """How start poses are chosen.

    Attributes
    ----------
    rolls : roll hypotheses (rad, about the finger axis, from nail-up). A phalanx's
        silhouettes barely tell nail from pad, and a nail-down hypothesis often scores as
        well as the truth; fingers that work a touch screen face it with the pad, so the
        defaults keep the nail within ±60° of up. The first roll's hypothesis along the
        views' axis is a frame's first (:func:`start_hypotheses`): the one that a warm start
        is checked against before the others are scored
        (:attr:`~autolabel.fit.TrackingSettings.rescore_margin`).
    min_plane_angle_deg : the two views' planes through the tip and its image direction
        must meet at least at this angle for their intersection to be taken as the axis
        (3°: below that the axis swings with a pixel of noise).
    hover_mm : height above the screen's centre of the start tip of frames whose tips do
        not triangulate (they are not fitted; the pose only fills the row).
    typical_axis : also score a hypothesis along the digit's typical axis
        (:func:`default_axis`), nail up, where the views give an axis. Two planes that meet
        at a few degrees give an axis tens of degrees off, and every hypothesis around it
        can start the fit in a wrong basin: a right thumb re-entering the view on a raw
        session started 112–125° off, its fit 10 mm off and its warm-started successors
        with it, while the typical axis scored 2.6–3.2× lower and fitted within 3.5 mm.
        On 16 raw synthetic sessions of a seed not used to choose it, the accepted labels
        more than 5 mm off went from 56 to 42 (masks of a network trained on 50) and from
        1 to 0 (built-in segmenter); on ``benchmarks/bench_raw.py``'s own 16, 20 → 20 (a
        network's masks). Scoring one hypothesis more costs about 1/7 of the scoring:
        when every frame's were scored (then in ``autolabel label``'s ``targets`` stage),
        the CLI went from 11.37 to 10.79 frames/s (``benchmarks/bench_label.py``, 0.95×).
    """

    rolls: tuple[float, ...] = (0.0, -np.pi / 3, np.pi / 3)
    min_plane_angle_deg: float = 3.0
    hover_mm: float = 15.0
    typical_axis: bool = True


def default_axis(hand: str, digit: str) -> np.ndarray:
    """Return the typical phalanx direction ``(3,)`` (unit, toward the tip) of a hand's digit.

    An index finger reaches up the screen (``+y``); a thumb reaches across it from its
    hand's side, at 45° (a left thumb toward ``+x``).
    """
    if digit == "index":
        return np.array([0.0, 1.0, 0.0])
    return np.array([1.0 if hand == "left" else -1.0, 1.0, 0.0]) / np.sqrt(2.0)


def hypotheses(mesh_tip: np.ndarray, tip_mm: np.ndarray, axis: np.ndarray, rolls) -> tuple[np.ndarray, np.ndarray]:
    """Candidate poses ``(R (K, 3, 3), t (K, 3))``: ``axis`` and its flip, each at every roll.

    The mesh's ``+x`` goes along the axis, its ``+y`` (nail) starts toward the phone's
    ``+z`` (``+y`` for an axis near ``z``), and the tip vertex sits on ``tip_mm``.
    """
    Rs = []
    for d in (axis, -axis):
        up = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.95 else np.array([0.0, 1.0, 0.0])
        y = up - (up @ d) * d
        y /= np.linalg.norm(y)
        z = np.cross(d, y)
        for r in rolls:
            c, s = np.cos(r), np.sin(r)
            Rs.append(np.stack([d, c * y + s * z, -s * y + c * z], axis=1))
    R = np.stack(Rs)
    return R, tip_mm[None] - R @ mesh_tip


@functools.partial(jax.jit, static_argnames=("settings",))
def best_starts(
    mesh: MeshArrays, cameras: Camera, views: ViewTargets, starts: Pose, settings: FitSettings
) -> tuple[Pose, jax.Array]:
    """Return each frame's hypothesis of least first-stage loss ``(N,)`` among ``starts`` ``(N, K)``, and that loss.

    ``views`` are the frames' stacked targets ``(N, V, ...)``; one compiled call.
    """
    loss_settings = settings.stage_losses()[0]
    return jax.vmap(lambda v, s: best_start(FitProblem(mesh, cameras, v, loss_settings, settings.silhouette), s))(
        views, starts)


def start_hypotheses(
    mesh: MeshArrays, rig: Rig, tips_uv: np.ndarray, axes_uv: np.ndarray, ok: np.ndarray, axis: np.ndarray,
    settings: InitSettings = InitSettings(),
) -> Pose:
    """Return every frame's start hypotheses ``(N, K)``, unscored (arguments as :func:`geometric_init`).

    A frame's first hypothesis lies along the views' axis at ``settings.rolls[0]``; its tip
    vertex sits on the triangulated tip (frames whose tips do not triangulate hover over the
    screen's centre).
    """
    cameras = [rig[v] for v in VIEWS]
    mesh_tip = np.asarray(mesh.tip, np.float64)
    fallback = rig.phone.screen_centre_mm + np.array([0.0, 0.0, settings.hover_mm])
    Rs, ts = [], []
    for i in range(len(ok)):
        tip_mm, a = fallback, None
        if ok[i]:
            X, _ = triangulate(cameras, tips_uv[i])
            if X is not None:
                tip_mm = X
                a = phalanx_axis(cameras, tips_uv[i], axes_uv[i], X, settings.min_plane_angle_deg)
        R, t = hypotheses(mesh_tip, tip_mm, axis if a is None else a, settings.rolls)
        if settings.typical_axis:  # every frame, for one compiled shape; nail up, not flipped
            R2, t2 = hypotheses(mesh_tip, tip_mm, axis, (0.0,))
            R, t = np.concatenate([R, R2[:1]]), np.concatenate([t, t2[:1]])
        Rs.append(R)
        ts.append(t)
    return Pose.from_matrix(jnp.asarray(np.stack(Rs), jnp.float32), jnp.asarray(np.stack(ts), jnp.float32))


def geometric_init(
    mesh: MeshArrays, rig: Rig, views: ViewTargets, tips_uv: np.ndarray, axes_uv: np.ndarray, ok: np.ndarray,
    axis: np.ndarray, fit: FitSettings = FitSettings(), settings: InitSettings = InitSettings(),
) -> tuple[Pose, jax.Array]:
    """Start poses ``(N,)`` and their first-stage losses ``(N,)``, the best hypothesis per frame.

    Parameters
    ----------
    mesh : the phalanx.
    rig : the cameras (views in :data:`~autolabel.conventions.VIEWS` order) and the phone.
    views : stacked :class:`~autolabel.losses.ViewTargets` ``(N, V, ...)``.
    tips_uv : ``(N, V, 2)`` 2D tips; axes_uv : ``(N, V, 2)`` unit image directions of the
        phalanx, toward the tip.
    ok : ``(N,)`` frames with every view's tip found.
    axis : the axis used where the views do not determine one (:func:`default_axis`).
    fit : the fit's settings (the hypotheses are scored with its first stage).
    settings : :class:`InitSettings`.
    """
    starts = start_hypotheses(mesh, rig, tips_uv, axes_uv, ok, axis, settings)
    return best_starts(mesh, rig.stacked(VIEWS), views, starts, fit)
