"""The paper's losses (section 3.3, equations 1–5), and a touch term, as residual vectors and as a scalar.

Per view ``v`` with rendered soft silhouette ``m_proj``, refined mask ``m_est`` and 2D tip
``t``::

    L_sil  = ‖w ⊙ (m_proj − m_est)‖²                                          (1)
    w(p)   = exp(−d/θ) if d < θ else 1,   d = ‖p − t‖                         (2)
    L_dist = ‖m_proj^x − m_est^x‖² / W + ‖m_proj^y − m_est^y‖² / H            (3)
    L_tips = ‖Tip_proj − t‖²                                                  (4)
    L      = Σ_v L_sil + α L_dist + β L_tips                                  (5)
    L_touch = ‖contact − touch‖²   (beyond the paper; 0 unless asked for)     (6)

with ``m^x``, ``m^y`` the column and row sums over the whole ``W × H`` view. At a frame
with a touch down, (6) adds ``touch_per_mm2 · L_touch``: the posed mesh's contact point
(:func:`autolabel.touches.contact_point`) against the touch on the screen (:class:`TouchTarget`).
Every term is a sum of squares, so :meth:`FitProblem.residuals` returns the vector ``r`` with
``L = ‖r‖² + c``; the constant ``c`` (mask mass outside the rendered window, where
``m_proj = 0``) is carried in :class:`ViewTargets` so that :meth:`FitProblem.loss` is the
paper's ``L`` exactly.

The silhouette is rendered in a window of ``S × S`` samples at pitch ``scale`` (view px),
see :func:`autolabel.rasterizer.soft_silhouette`; each sample stands for ``scale²`` view
pixels, which the residuals weight accordingly. Targets are box-averaged onto the same
samples by :func:`prepare_view`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .errors import SettingsError
from .meshes import MeshArrays
from .rasterizer import Camera, Pose, SilhouetteSettings, project, soft_silhouette
from .touches import contact_point

__all__ = ["FitProblem", "LossSettings", "TouchTarget", "ViewTargets", "choose_window", "matched_target",
           "prepare_view", "touch_target", "view_residuals", "view_target_arrays", "weight_map"]


@dataclass(frozen=True)
class LossSettings:
    """Weights of the general loss (5) and the silhouette weight map.

    Attributes
    ----------
    alpha : weight of the distribution-alignment loss (3).
    beta : weight of the tip-distance loss (4), per px².
    weight : ``"paper"`` for equation (2); ``"tip"`` for ``1 + tip_gain · exp(−d²/2θ_t²)``
        with ``θ_t = θ / 3``, which stresses the tip end where the label is read.
    tip_gain : the peak extra weight of the ``"tip"`` map.
    target : ``"matched"`` compares the silhouette with the mask's boundary drawn with
        the same soft profile (:func:`matched_target`); ``"binary"`` with the 0/1 mask
        itself, as the paper does. A closed mesh puts two layers on its contour, so
        its soft silhouette is 0.75 on the true boundary and ~1 px wider at 0.5
        (σ = 1): against a binary mask the optimum shrinks the silhouette, tilting and
        pushing the phalanx away from the cameras by about a millimetre.
    beta_vertex : the tip weight in views whose 2D tip is the projected tip vertex rather
        than a contour point (:attr:`ViewTargets.tip_on_vertex`); ``None``: ``beta``.
    uncertain_beyond : finger pixels (of the mask before the θ cut) farther than this
        fraction of θ from the tip are left out of every term: whether they belong to
        the distal phalanx is exactly what the cut guesses, and fitting the cut's arc
        tilted the fits by ~8° and moved tips by ~0.5 mm on synthetic sessions.
        ``None`` fits the refined mask everywhere, as the paper does.
    touch_per_mm2 : weight of the touch term (6), per mm², at frames with a touch down; 0
        leaves it out (the targets then carry no touches, and the fits are today's).
    """

    alpha: float = 1.0
    beta: float = 1.0
    weight: str = "paper"
    tip_gain: float = 2.0
    target: str = "matched"
    uncertain_beyond: float | None = 0.8
    beta_vertex: float | None = None
    touch_per_mm2: float = 0.0

    def __post_init__(self):
        if not self.touch_per_mm2 >= 0.0:
            raise SettingsError(f"touch_per_mm2 must be >= 0, got {self.touch_per_mm2}")
        if self.weight not in ("paper", "tip"):
            raise SettingsError(f"weight must be 'paper' or 'tip', got {self.weight!r}")
        if self.target not in ("matched", "binary"):
            raise SettingsError(f"target must be 'matched' or 'binary', got {self.target!r}")


class ViewTargets(eqx.Module):
    """One view's fitting targets on the window's samples (leading axes allowed).

    Attributes
    ----------
    mask : ``(S, S)`` refined mask box-averaged onto the samples, in ``[0, 1]``.
    weight : ``(S, S)`` the weight map ``w`` at the samples.
    care : ``(S, S)`` 1 where the samples count, 0 where the target is uncertain.
    origin : ``(2,)`` view-pixel position of sample ``[0, 0]``.
    scale : ``()`` sample pitch in view px.
    tip : ``(2,)`` the detected 2D tip (view px).
    tip_valid : ``()`` 1.0 where the tip was found, else 0.0.
    tip_on_vertex : ``()`` 1.0 where the tip is the projected tip vertex (see
        :attr:`autolabel.tips.TipResult.on_vertex`), else 0.0.
    col_target, row_target : ``(S,)`` the mask's column (row) sums over the whole view
        height (width), summed over each sample's ``scale`` columns (rows).
    constant : ``()`` the part of ``L_sil + α L_dist`` that the window cannot change.
    image_size : ``(2,)`` ``(W, H)`` of the view, px (an array, so views of different sizes stack).
    """

    mask: Float[Array, "S S"]
    weight: Float[Array, "S S"]
    care: Float[Array, "S S"]
    origin: Float[Array, " 2"]
    scale: Float[Array, ""]
    tip: Float[Array, " 2"]
    tip_valid: Float[Array, ""]
    tip_on_vertex: Float[Array, ""]
    col_target: Float[Array, " S"]
    row_target: Float[Array, " S"]
    constant: Float[Array, ""]
    image_size: Float[Array, " 2"]


def weight_map(
    u: np.ndarray, v: np.ndarray, tip_uv, theta_px: float, settings: LossSettings
) -> np.ndarray:
    """Compute the silhouette weight ``w`` of equation (2) (or the ``"tip"`` variant) at pixels ``(u, v)``."""
    if tip_uv is None or not np.all(np.isfinite(tip_uv)):
        return np.ones_like(u, dtype=np.float32)
    d = np.hypot(u - tip_uv[0], v - tip_uv[1])
    if settings.weight == "paper":
        w = np.where(d < theta_px, np.exp(-d / theta_px), 1.0)
    else:
        w = 1.0 + settings.tip_gain * np.exp(-(d**2) / (2.0 * (theta_px / 3.0) ** 2))
    return w.astype(np.float32)


def matched_target(mask: np.ndarray, sigma: float) -> np.ndarray:
    """Re-draw the binary ``mask`` with a closed mesh's soft contour profile, ``(H, W)`` float32.

    With ``d`` the distance from a pixel centre to the mask boundary (signed, + inside),
    ``D = sigmoid(±d²/σ)`` and the value is ``1 − (1 − D)²``: the two layers (front and
    back faces) that meet on a silhouette's contour.
    """
    m = (np.asarray(mask) > 0.5).astype(np.uint8)
    if not m.any():
        return np.zeros(m.shape, np.float32)
    import cv2

    d_in = cv2.distanceTransform(m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) - 0.5
    d_out = cv2.distanceTransform(1 - m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) - 0.5
    sd2 = np.where(m > 0, d_in**2, -(d_out**2))
    D = 1.0 / (1.0 + np.exp(-np.clip(sd2 / sigma, -60.0, 60.0)))
    return (1.0 - (1.0 - D) ** 2).astype(np.float32)


def choose_window(mask: np.ndarray, window: int, fill: float = 0.75) -> tuple[np.ndarray, int]:
    """Origin and integer pitch of a window that holds ``mask``'s bounding box.

    The pitch is the smallest integer for which the box, grown by 1/``fill``, fits.
    """
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        h, w = mask.shape
        return np.round(np.array([(w - window) / 2.0, (h - window) / 2.0])), 1
    extent = max(xs.max() - xs.min(), ys.max() - ys.min()) + 1
    scale = max(1, int(math.ceil(extent / (fill * window))))
    center = np.array([(xs.min() + xs.max()) / 2.0, (ys.min() + ys.max()) / 2.0])
    # Samples sit at the centres of whole-pixel blocks: half-integer origins for even pitches.
    first = np.round(center - scale * window / 2.0)
    return first + (scale - 1) / 2.0, scale


def view_target_arrays(
    mask: np.ndarray,
    tip_uv,
    theta_px: float,
    window: int,
    settings: LossSettings = LossSettings(),
    sigma: float = 1.0,
    origin=None,
    scale: int | None = None,
    full_mask: np.ndarray | None = None,
    tip_on_vertex: bool = False,
) -> dict[str, np.ndarray]:
    """Targets of one view from its refined mask ``(H, W)`` and 2D tip, as NumPy arrays.

    :func:`prepare_view` gives the same as :class:`ViewTargets`; a track's arrays are
    stacked on the host and sent to the device in one transfer
    (:func:`autolabel.targets.frame_targets`).

    The window is placed on the mask by :func:`choose_window` unless ``origin`` (integer)
    and ``scale`` are given. With ``settings.target == "matched"`` sample ``[i, j]`` is
    :func:`matched_target` (at ``sigma``, px²) at view pixel ``origin + scale · (j, i)``,
    as the silhouette is sampled; a binary target averages the ``scale × scale`` pixels
    around it instead. ``full_mask``, the mask before the θ cut, marks which pixels
    ``settings.uncertain_beyond`` leaves out. ``tip_on_vertex`` says the tip is the
    projected vertex (``settings.beta_vertex`` then weighs it).
    """
    m = np.asarray(mask, np.float32)
    if m.ndim != 2:
        raise ValueError(f"mask must be 2-D (H, W), got shape {m.shape}")
    H, W = m.shape
    if origin is None or scale is None:
        origin, scale = choose_window(m > 0.5, window)
    s = int(scale)
    # Sample [i, j] is the centre of the s × s pixel block starting at (ox + s j, oy + s i).
    ox, oy = (int(round(o - (s - 1) / 2.0)) for o in np.asarray(origin, np.float64))
    origin = np.array([ox, oy], np.float64) + (s - 1) / 2.0
    n = window * s
    # Work on the part of the view that holds the window and the mask with a margin: every
    # array is 0 beyond it (the matched target's tail is below float precision past
    # sqrt(60 σ) px), so this changes nothing but the cost.
    margin = int(math.ceil(math.sqrt(60.0 * sigma))) + 2
    rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    x0, x1, y0, y1 = ox, ox + n, oy, oy + n
    if len(rows):
        x0, x1 = min(x0, cols[0] - margin), max(x1, cols[-1] + 1 + margin)
        y0, y1 = min(y0, rows[0] - margin), max(y1, rows[-1] + 1 + margin)
    x0, x1, y0, y1 = max(x0, 0), max(min(x1, W), 0), max(y0, 0), max(min(y1, H), 0)
    x1, y1 = max(x1, x0), max(y1, y0)
    m = m[y0:y1, x0:x1]
    yy, xx = np.mgrid[y0:y1, x0:x1]
    care_full = np.ones(m.shape, np.float32)
    tip_ok = tip_uv is not None and bool(np.all(np.isfinite(tip_uv)))
    if full_mask is not None and settings.uncertain_beyond is not None and tip_uv is not None and tip_ok:
        far = np.hypot(xx - tip_uv[0], yy - tip_uv[1]) > settings.uncertain_beyond * theta_px
        care_full[(np.asarray(full_mask)[y0:y1, x0:x1] > 0) & far] = 0.0
    pad = n + 2
    if settings.target == "matched":
        m = matched_target(m, sigma)

    def blocks(img, reduce):
        b = np.pad(img, pad)[oy - y0 + pad : oy - y0 + pad + n, ox - x0 + pad : ox - x0 + pad + n]
        return reduce(b.reshape(window, s, window, s), axis=(1, 3))

    sampled = blocks(m, np.mean)
    care = blocks(care_full, np.min)
    # Column / row sums over the whole view (counted pixels), grouped by the samples' columns / rows.
    m = m * care_full
    colsum, rowsum = np.zeros(W + 2 * pad, np.float32), np.zeros(H + 2 * pad, np.float32)
    colsum[x0 + pad : x1 + pad] = m.sum(axis=0)
    rowsum[y0 + pad : y1 + pad] = m.sum(axis=1)
    col_t = colsum[ox + pad : ox + pad + n].reshape(window, s).sum(1)
    row_t = rowsum[oy + pad : oy + pad + n].reshape(window, s).sum(1)
    jj = origin[0] + s * np.arange(window)
    ii = origin[1] + s * np.arange(window)
    uu, vv = np.meshgrid(jj, ii)
    w = weight_map(uu, vv, tip_uv, theta_px, settings)
    # What the window cannot see: mask pixels outside it (rendered 0 there).
    inside = (xx >= ox) & (xx < ox + n) & (yy >= oy) & (yy < oy + n)
    w_full = weight_map(xx.astype(np.float64), yy.astype(np.float64), tip_uv, theta_px, settings)
    outside_sil = float(np.sum((w_full * m)[~inside] ** 2))
    col_out = colsum[pad:-pad].copy()
    col_out[max(ox, 0) : max(ox + n, 0)] = 0.0
    row_out = rowsum[pad:-pad].copy()
    row_out[max(oy, 0) : max(oy + n, 0)] = 0.0
    outside_dist = settings.alpha * (np.sum(col_out**2) / W + np.sum(row_out**2) / H)
    f32 = np.float32
    return dict(
        mask=sampled.astype(f32), weight=w.astype(f32), care=care.astype(f32), origin=origin.astype(f32),
        scale=np.asarray(s, f32), tip=np.asarray(tip_uv if tip_ok else (0.0, 0.0), f32),
        tip_valid=np.asarray(tip_ok, f32), tip_on_vertex=np.asarray(tip_ok and tip_on_vertex, f32),
        col_target=col_t.astype(f32), row_target=row_t.astype(f32),
        constant=np.asarray(outside_sil + outside_dist, f32), image_size=np.asarray([W, H], f32),
    )


@functools.wraps(view_target_arrays, assigned=("__module__", "__qualname__", "__type_params__"))
def prepare_view(*args, **kwargs) -> ViewTargets:
    """Targets of one view as :class:`ViewTargets` (device arrays); arguments as :func:`view_target_arrays`."""
    return ViewTargets(**jax.device_put(view_target_arrays(*args, **kwargs)))


def render_view(
    pose: Pose, mesh: MeshArrays, camera: Camera, target: ViewTargets, sil: SilhouetteSettings
) -> tuple[Float[Array, "S S"], Float[Array, " 2"]]:
    """Render the window's soft silhouette ``(S, S)`` and the projected tip vertex ``(2,)`` for one view."""
    uv, depth = project(camera, pose.apply(mesh.vertices))
    A = soft_silhouette(uv, mesh.faces, target.origin, sil, depth, target.scale)
    tip_uv, _ = project(camera, pose.apply(mesh.tip))
    return A, tip_uv


def view_residuals(
    A: Float[Array, "S S"], tip_uv: Float[Array, " 2"], target: ViewTargets, settings: LossSettings
) -> Float[Array, " R"]:
    """Residuals of one view: silhouette ``S²``, distribution ``2S``, tip ``2``."""
    s = target.scale
    W, H = target.image_size[0], target.image_size[1]
    sil = (s * target.weight * target.care * (A - target.mask)).ravel()
    mass = s * s
    counted = target.care * A
    col = (mass * counted.sum(0) - target.col_target) / jnp.sqrt(s * W)
    row = (mass * counted.sum(1) - target.row_target) / jnp.sqrt(s * H)
    dist = math.sqrt(settings.alpha) * jnp.concatenate([col, row])
    weight = math.sqrt(settings.beta)
    if settings.beta_vertex is not None:
        weight = jnp.where(target.tip_on_vertex > 0, math.sqrt(settings.beta_vertex), weight)
    tip = weight * target.tip_valid * (tip_uv - target.tip)
    return jnp.concatenate([sil, dist, tip])


class TouchTarget(eqx.Module):
    """Where one frame's touch says the finger meets the screen (leading axes allowed).

    Attributes
    ----------
    point : ``(3,)`` the touch on the screen, phone frame (mm); 0 where there is none.
    valid : ``()`` 1.0 at a frame with a touch down, else 0.0.
    """

    point: Float[Array, " 3"]
    valid: Float[Array, ""]


def touch_target(point_mm) -> dict[str, np.ndarray]:
    """:class:`TouchTarget` fields of touch points ``(..., 3)`` mm, NaN where a frame has none (NumPy)."""
    p = np.asarray(point_mm, np.float32)
    ok = np.all(np.isfinite(p), axis=-1)
    return dict(point=np.where(ok[..., None], p, 0.0).astype(np.float32), valid=ok.astype(np.float32))


class FitProblem(eqx.Module):
    """One frame's fitting problem: the mesh, the views' cameras and targets, and the loss.

    A pytree, so it passes through ``jit`` and ``vmap`` (stack the ``targets`` for frames);
    the settings are static. The paper's loss (5) is :meth:`loss`; it equals
    ``‖residuals‖² + Σ targets.constant``.

    Attributes
    ----------
    mesh : the phalanx as device arrays.
    cameras : the views' cameras, stacked along a leading view axis ``(V,)``.
    targets : the views' targets, stacked the same way ``(V, ...)``.
    settings : the loss weights (static).
    silhouette : how silhouettes are rendered (static).
    touch : the frame's touch (term (6)), or None: no touch term.

    Examples
    --------
    >>> problem = FitProblem(mesh, rig.stacked(), targets, LossSettings(), SilhouetteSettings())  # doctest: +SKIP
    >>> float(problem.loss(pose)), problem.terms(pose)["tips"]  # doctest: +SKIP
    """

    mesh: MeshArrays
    cameras: Camera
    targets: ViewTargets
    settings: LossSettings = eqx.field(static=True)
    silhouette: SilhouetteSettings = eqx.field(static=True)
    touch: TouchTarget | None = None

    def with_settings(self, settings: LossSettings, silhouette: SilhouetteSettings | None = None) -> FitProblem:
        """Return the same problem with other loss weights (and silhouette settings)."""
        return FitProblem(self.mesh, self.cameras, self.targets, settings, silhouette or self.silhouette, self.touch)

    def render(self, pose: Pose) -> tuple[Float[Array, "V S S"], Float[Array, "V 2"]]:
        """Each view's soft silhouette in its window and its projected tip vertex."""
        return jax.vmap(lambda c, t: render_view(pose, self.mesh, c, t, self.silhouette))(self.cameras, self.targets)

    def residuals(self, pose: Pose) -> Float[Array, " R"]:
        """All residuals of equation (5), the views one after the other."""
        A, tip_uv = self.render(pose)
        r = jax.vmap(lambda a, u, t: view_residuals(a, u, t, self.settings))(A, tip_uv, self.targets).ravel()
        if self.touch is None:
            return r
        gap = contact_point(pose.apply(self.mesh.vertices)) - self.touch.point
        return jnp.concatenate([r, math.sqrt(self.settings.touch_per_mm2) * self.touch.valid * gap])

    def loss(self, pose: Pose) -> Float[Array, ""]:
        """Compute the scalar general loss ``L`` of equation (5), constants included."""
        r = self.residuals(pose)
        return jnp.sum(r * r) + jnp.sum(self.targets.constant)

    def terms(self, pose: Pose) -> dict[str, Float[Array, " V"]]:
        """Each term of (5) per view, unweighted (``L_sil`` without the outside constant)."""
        A, tip_uv = self.render(pose)
        unit = dataclasses.replace(self.settings, alpha=1.0, beta=1.0, beta_vertex=None)

        def one(a, u, t):
            r = view_residuals(a, u, t, unit)
            S = a.shape[0]
            return {
                "silhouette": jnp.sum(r[: S * S] ** 2),
                "dist": jnp.sum(r[S * S : S * S + 2 * S] ** 2),
                "tips": jnp.sum(r[-2:] ** 2),
            }

        return jax.vmap(one)(A, tip_uv, self.targets)
