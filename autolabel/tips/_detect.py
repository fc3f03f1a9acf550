"""Tip detection in one view and in both.

:func:`detect_tip` is steps 1–6 of :mod:`autolabel.tips` on one mask; :func:`detect_tips`
runs it in every view with θ from the triangulated tip, then the vertex correction (step 7).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import cv2
import numpy as np

from ..geometry import depth_at_plane, depth_of, pixel_rays, triangulate
from ._curves import (
    _axis_toward,
    _fit_points,
    _transitions,
    clean_mask,
    curve_crossings,
    disc_cut,
    fit_curve,
    without_broad_parts,
)
from ._rules import TipSettings, direction_vector
from ._vertex import _stack_uv, correct_vertices

if TYPE_CHECKING:
    from ..rig import Rig

__all__ = ["SCREEN_REF_Z_MM", "TipResult", "default_theta", "detect_tip", "detect_tips"]

#: Height (mm) above the screen at which a fingertip is assumed to be for a depth from one view.
SCREEN_REF_Z_MM = 10.0


@dataclass(frozen=True, eq=False)
class TipResult:
    """What :func:`detect_tip` found on one mask.

    Attributes
    ----------
    tip_uv : ``(2,)`` float64 fingertip ``(u, v)`` on the contour (px), or None on failure;
        inside the contour where :func:`~autolabel.tips.correct_vertices` moved it onto the
        projected vertex.
    refined : ``(H, W)`` bool, the distal phalanx: the cleaned mask cut by the disc of radius
        ``theta_px`` around the tip; all False on failure.
    theta_px : the cut radius used (px); NaN when no cut was made.
    reason : ``""`` when a tip was found, else why not: ``"no finger"``, ``"mask too small
        (...)"``, ``"tip not found"``, ``"no direction rule for ..."``, ``"bad mask ..."``,
        ``"bad theta ..."``.
    warnings : notes that do not stop the detection (other large components, fallbacks).
    axis_uv : ``(2,)`` unit principal direction of ``refined``, signed from its centroid
        toward the tip (the distal phalanx's image direction, for a fitter's start); NaN on
        failure.
    candidates : ``(k, 2)`` crossings of the last fitted curve with the contour (px).
    mask : ``(H, W)`` bool, the cleaned mask the curves were fitted to (None if none).
    on_vertex : True where :func:`~autolabel.tips.correct_vertices` put the tip on the
        projected vertex (then it is not a contour point, and carries no foreshortening bias).
    """

    tip_uv: np.ndarray | None
    refined: np.ndarray = field(repr=False)
    theta_px: float = float("nan")
    reason: str = ""
    warnings: tuple[str, ...] = ()
    axis_uv: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))
    candidates: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    mask: np.ndarray | None = field(default=None, repr=False)
    on_vertex: bool = False

    @property
    def ok(self) -> bool:
        """True when a tip was found."""
        return self.tip_uv is not None and not self.reason


def default_theta(
    camera, length_mm: float, tip_uv=None, *, tip_mm=None, reference_mm=None,
    factor: float = TipSettings.theta_factor, z_mm: float = SCREEN_REF_Z_MM, min_elevation_deg: float = 45.0,
    fallback_px: float = TipSettings.theta_fallback_px,
) -> float:
    """Cut radius θ (px) for a phalanx of ``length_mm`` seen by ``camera``.

    θ = factor · f_px · length_mm / depth: the image length of the phalanx held across the
    line of sight at the tip's depth, with a margin. A phalanx seen obliquely is shorter in
    the image and stays inside the disc. ``f_px`` is the mean of ``K[0, 0]`` and ``K[1, 1]``.

    The depth, best first: of ``tip_mm``; of the ray through ``tip_uv`` at the plane
    ``z = z_mm`` where that ray falls at least ``min_elevation_deg`` below the horizontal
    (a height error Δz then costs Δz / sin(elevation) of depth: the top view's rays are near
    vertical, while the rear camera, 30 mm above the screen, would put a tip at z = 20 mm at
    twice its depth); else the typical depth, that of ``reference_mm``. If none is positive,
    ``fallback_px``.

    Parameters
    ----------
    camera : an :class:`autolabel.rasterizer.Camera` (anything with ``K, dist, R, t``).
    length_mm : phalanx length, DIP joint to tip (``Mesh.length_mm``).
    tip_uv : optional (2,) px, the detected tip in this view.
    tip_mm : optional (3,) mm, the tip in the phone frame (e.g. triangulated from both views).
    reference_mm : optional (3,) mm, a typical tip position in the phone frame: the screen
        centre at ``SCREEN_REF_Z_MM`` above it (``rig.phone.screen_centre_mm``), as
        :func:`detect_tips` passes it.
    factor : margin over the phalanx's image length (``TipSettings.theta_factor``).
    z_mm : height (mm) of the plane a steep ray through ``tip_uv`` is followed to.
    min_elevation_deg : the least angle below the horizontal for that.
    fallback_px : θ without a positive depth (``TipSettings.theta_fallback_px``).

    Returns
    -------
    θ in px (float).

    Examples
    --------
    >>> from autolabel.synth import paper_rig
    >>> rig = paper_rig()
    >>> ref = rig.phone.screen_centre_mm + (0.0, 0.0, SCREEN_REF_Z_MM)
    >>> round(default_theta(rig["top"], 22.0, reference_mm=ref), 1)  # 1.1 · 250 px · 22 mm / 162 mm
    37.3
    """
    K = np.asarray(camera.K, np.float64)
    f = 0.5 * (K[0, 0] + K[1, 1])
    depth = float("nan")
    if reference_mm is not None:
        depth = float(depth_of(camera, reference_mm))
    if tip_mm is not None and np.all(np.isfinite(np.asarray(tip_mm, float))):
        depth = float(depth_of(camera, tip_mm))
    elif tip_uv is not None and np.all(np.isfinite(np.asarray(tip_uv, float))):
        ray = pixel_rays(camera, np.asarray(tip_uv, float)[None])[0]
        elevation = np.degrees(np.arcsin(np.clip(-ray[2] / np.linalg.norm(ray), -1.0, 1.0)))
        d = depth_at_plane(camera, tip_uv, z_mm)
        if elevation >= min_elevation_deg and np.isfinite(d):
            depth = d
    if not (np.isfinite(depth) and depth > 0):
        return float(fallback_px)
    return float(factor * f * length_mm / depth)


def _pick(cands: np.ndarray, d: np.ndarray, shape: tuple[int, int], border_px: float) -> np.ndarray:
    """Pick the candidate farthest along ``d``, passing over those on the image border.

    ``cands`` is ``(k ≥ 1, 2)``, ``d`` a ``(2,)`` unit vector, ``shape`` the image's ``(H, W)``;
    returns the ``(2,)`` candidate.
    """
    h, w = shape
    inner = (
        (cands[:, 0] > border_px - 0.5) & (cands[:, 0] < w - 0.5 - border_px)
        & (cands[:, 1] > border_px - 0.5) & (cands[:, 1] < h - 0.5 - border_px)
    )
    pool = cands[inner] if inner.any() else cands
    return pool[np.argmax(pool @ d)]


#: Background kept around the mask's bounding box: the 3 × 3 morphology and the sampled curves' steps
#: beyond the contour stay inside it.
_CROP_MARGIN_PX = 8


def _crop_box(mask: np.ndarray, margin: int) -> tuple[tuple[slice, slice], np.ndarray]:
    """Return the slices of ``mask``'s bounding box grown by ``margin`` (within the view), and its origin ``(u, v)``."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    v0, v1 = max(rows[0] - margin, 0), min(rows[-1] + margin + 1, mask.shape[0])
    u0, u1 = max(cols[0] - margin, 0), min(cols[-1] + margin + 1, mask.shape[1])
    return (slice(v0, v1), slice(u0, u1)), np.array([u0, v0], np.float64)


def _crossings(m: np.ndarray, settings: TipSettings, along=None) -> tuple[np.ndarray, str]:
    """Crossings ``(k, 2)`` with the contour of the curve fitted to ``m``, and the curve's ``along``.

    ``along`` is ``fit_curve``'s (None: by the bounding box).
    """
    curve = fit_curve(m, settings.degree, along=along)
    if curve is None:
        return np.zeros((0, 2)), ""
    return curve_crossings(m, curve, settings.sample_step_px), curve.along


def _contour_crossings(m: np.ndarray, settings: TipSettings) -> tuple[np.ndarray, tuple[str, ...]]:
    """Crossings ``(k, 2)`` of the curve with the contour (steps 2–3), and a warning where it took the other curve."""
    cands, along = _crossings(m, settings)
    if len(cands) < 2:
        # The bounding box misleads on a blob; the other orientation is the paper's other curve.
        cands2, _ = _crossings(m, settings, along="v" if along == "u" else "u")
        if len(cands2) >= 2:
            return cands2, ("the curve of the bounding box's orientation crossed the contour < 2 times",)
    return cands, ()


def _refit(
    m: np.ndarray, tip: np.ndarray, r: float, d: np.ndarray, settings: TipSettings,
) -> tuple[np.ndarray, np.ndarray] | None:
    """One local refit on ``disc_cut(m, tip, r)`` (step 5).

    The part's principal axis is signed away from its stump (the part's pixels next to mask
    pixels outside it), or by the direction rule ``d`` when it has none (a distal-only mask).
    A part too round for a principal axis (eigenvalue ratio < 1.3) uses the direction from
    the stump's centroid to its own. Returns ``(tip (2,), exits (k, 2))``, or None when the
    part is too small or the curve does not leave the mask.
    """
    part = disc_cut(m, tip, r)
    if part.sum() < 3:
        return None
    vs, us = np.nonzero(part)
    pts = np.stack([us, vs], 1).astype(float)
    c = pts.mean(0)
    ev, vecs = np.linalg.eigh(np.cov((pts - c).T))
    axis = vecs[:, 1]
    ring = part & cv2.dilate((m & ~part).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    away = d
    if ring.any():
        rv, ru = np.nonzero(ring)
        a = c - np.array([ru.mean(), rv.mean()])
        if np.linalg.norm(a) > 1e-6:
            away = a / np.linalg.norm(a)
    if ev[1] < 1.3 * ev[0]:
        axis = away
    elif axis @ away < 0:
        axis = -axis
    axis = direction_vector(axis)
    curve = _fit_points(pts, settings.degree, axis, np.array([-axis[1], axis[0]]), c)
    s = np.arange(0.0, 2.0 * r + 2.0, settings.sample_step_px)
    exits = _transitions(m, curve, s, exits_only=True)
    if len(exits) == 0:
        return None
    return exits[0], exits


def detect_tip(
    mask: np.ndarray,
    view: str,
    hand: str,
    digit: str,
    settings: TipSettings = TipSettings(),
    theta_px: float | Callable[[np.ndarray], float] | None = None,
    hint_uv=None,
) -> TipResult:
    """Fingertip on a mask, and the distal phalanx around it (paper 3.2.2; steps 1–6).

    Parameters
    ----------
    mask : (H, W) array, nonzero = finger (the whole visible finger or the distal phalanx).
    view, hand, digit : select the direction rule (``settings.directions``).
    settings : :class:`~autolabel.tips.TipSettings`.
    theta_px : the cut radius θ (px) when ``settings.theta_px`` fixes none for ``view``: a
        number, or a function of the tip ``(2,)`` → px such as
        ``functools.partial(default_theta, camera, mesh.length_mm, reference_mm=...)``. None:
        ``settings.theta_fallback_px``. The local refits use the same radius.
    hint_uv : optional (2,) px: keep the mask component nearest it instead of the largest.

    Returns
    -------
    :class:`TipResult`. Never raises on a bad mask; ``reason`` says what went wrong.

    Examples
    --------
    >>> m = np.zeros((40, 60), bool); m[15:25, 5:50] = True
    >>> r = detect_tip(m, "rear", "left", "thumb", theta_px=20.0)
    >>> np.round(r.tip_uv, 2).tolist(), r.reason, int(r.refined[:, 25:].sum())
    ([4.5, 19.5], '', 0)
    """
    return _detect(_MaskWork.of(mask, settings, hint_uv), view, hand, digit, settings, theta_px)


@dataclass(eq=False)
class _MaskWork:
    """What :func:`detect_tip` finds on a mask before θ matters, kept for another pass with another θ.

    ``arr`` is the mask as bool (None with ``reason`` for a bad one); on a mask with pixels,
    ``window`` and ``offset`` are its bounding box with a margin and that box's origin, ``m``
    the cleaned mask in the box, ``warnings`` what cleaning noted, ``hint`` the hint in box
    coordinates; ``crossings`` caches the curve crossings on ``m``.
    """

    arr: np.ndarray | None
    reason: str = ""
    window: tuple[slice, slice] = (slice(0), slice(0))
    offset: np.ndarray = field(default_factory=lambda: np.zeros(2))
    m: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), bool))
    warnings: tuple[str, ...] = ()
    hint: np.ndarray | None = None
    crossings: tuple[np.ndarray, tuple[str, ...]] | None = None

    @staticmethod
    def of(mask, settings: TipSettings, hint_uv=None) -> _MaskWork:
        try:
            arr = np.asarray(mask)
            if arr.ndim == 3 and arr.shape[2] in (1, 3, 4):
                arr = arr.any(axis=2)
            if arr.ndim != 2 or arr.size == 0:
                raise ValueError
            arr = arr != 0
        except (ValueError, TypeError):
            return _MaskWork(None, f"bad mask of shape {np.shape(mask)}")
        if not arr.any():
            return _MaskWork(arr)
        # Work on the mask's bounding box with a margin of background: every step is local to the
        # mask's pixels, so this changes nothing but the cost (a tenth of a 256² view's pixels).
        window, offset = _crop_box(arr, _CROP_MARGIN_PX)
        hint = None if hint_uv is None else np.asarray(hint_uv, float) - offset
        m, warnings = clean_mask(arr[window], settings.max_hole_px, settings.warn_fraction, hint)
        return _MaskWork(arr, "", window, offset, m, warnings, hint)


def _detect(
    work: _MaskWork, view: str, hand: str, digit: str, settings: TipSettings,
    theta_px: float | Callable[[np.ndarray], float] | None,
) -> TipResult:
    """:func:`detect_tip` on a prepared mask."""
    if work.arr is None:
        return TipResult(None, np.zeros((0, 0), bool), reason=work.reason)
    arr, window, offset, hint = work.arr, work.window, work.offset, work.hint
    empty = np.zeros(arr.shape, bool)
    direction = settings.direction(view, hand, digit)
    if direction is None:
        return TipResult(None, empty, reason=f"no direction rule for ({view}, {hand}, {digit})")
    d = direction_vector(direction)
    if not arr.any():
        return TipResult(None, empty, reason="no finger")

    def full(part: np.ndarray) -> np.ndarray:
        out = np.zeros(arr.shape, bool)
        out[window] = part
        return out

    m, warnings = work.m, work.warnings
    area = int(m.sum())
    if area < settings.min_area_px:
        return TipResult(None, empty, reason=f"mask too small ({area} px < {settings.min_area_px})",
                         warnings=warnings, mask=full(m))

    theta = settings.theta_for(view)
    if theta is None:
        theta = theta_px if theta_px is not None else settings.theta_fallback_px

    def radius(at: np.ndarray) -> float | str:
        try:
            return float(theta(at + offset)) if callable(theta) else float(theta)
        except Exception as e:  # a caller's θ function must not take the frame down
            return f"theta function failed: {e!r}"

    cut = 0
    if settings.max_width_factor is not None:
        # θ is the phalanx's image length with a margin; its DIP end's half width follows.
        r0 = radius(np.argwhere(m).mean(0)[::-1])
        if not isinstance(r0, str) and np.isfinite(r0) and r0 > 0:
            half_width = settings.rim_radius_factor / settings.theta_factor * r0
            m, cut = without_broad_parts(m, settings.max_width_factor * half_width, settings.min_area_px, hint)
            if cut:
                warnings += (f"cut away {cut} px of parts wider than a finger (a palm, a fist)",)

    if not cut and work.crossings is not None:  # the cleaned mask, as in the pass before
        cands, noted = work.crossings
    else:
        cands, noted = _contour_crossings(m, settings)
        if not cut:
            work.crossings = cands, noted
    warnings += noted
    if len(cands) < 2:
        return TipResult(None, empty, reason="tip not found", warnings=warnings, candidates=cands + offset,
                         mask=full(m))
    tip = _pick(cands + offset, d, arr.shape, settings.border_px) - offset  # the view's border, not the box's
    r = radius(tip)
    for _ in range(settings.local_refits):
        if isinstance(r, str) or not (np.isfinite(r) and r > 0):
            break
        refit = _refit(m, tip, r, d, settings)
        if refit is None:
            break
        new, exits = refit
        moved = float(np.hypot(*(new - tip)))
        tip, cands = new, exits
        r = radius(tip)
        if moved < 0.25:
            break
    if isinstance(r, str) or not (np.isfinite(r) and r > 0):
        return TipResult(None, empty, reason=r if isinstance(r, str) else f"bad theta {r!r}",
                         warnings=warnings, candidates=cands + offset, mask=full(m))
    refined = disc_cut(m, tip, r)
    return TipResult(np.asarray(tip + offset, np.float64), full(refined), float(r), "", warnings,
                     _axis_toward(refined, tip), np.asarray(cands) + offset, full(m))


def detect_tips(
    masks: Mapping[str, np.ndarray],
    rig: Rig,
    hand: str,
    digit: str,
    length_mm: float,
    settings: TipSettings = TipSettings(),
    hints: Mapping[str, np.ndarray] | None = None,
) -> tuple[dict[str, TipResult], np.ndarray | None]:
    """:func:`detect_tip` in every view, with θ from the depth of the triangulated tip.

    A first pass takes θ from one view (:func:`default_theta` with ``tip_uv``, and the
    typical tip position ``rig.phone.screen_centre_mm`` raised by :data:`SCREEN_REF_Z_MM`).
    When two or more views find a tip whose rays pass within ``settings.max_ray_gap_mm``
    (RMS) of one point, and that point changes no view's θ by more than
    ``settings.max_theta_ratio`` either way, its depth in each view gives θ and the views are
    detected again with it (the local refits depend on θ). Views whose θ is fixed by
    ``settings.theta_px`` keep it. Then, with the tip triangulated again,
    :func:`~autolabel.tips.correct_vertices` moves the tips of views that see the phalanx
    foreshortened onto the projected tip vertex (step 7).

    Parameters
    ----------
    masks : view → (H, W) mask.
    rig : the calibrated rig: ``rig[view]`` the cameras, ``rig.phone`` the screen.
    hand, digit : as :func:`detect_tip`.
    length_mm : phalanx length (``Mesh.length_mm``).
    settings : :class:`~autolabel.tips.TipSettings`; ``theta_factor`` and
        ``theta_fallback_px`` go to :func:`default_theta`.
    hints : view → ``(2,)`` px, e.g. the previous frame's tip: keep the mask region nearest
        it rather than the largest (``detect_tip``'s ``hint_uv``), so that a hand or another
        finger larger than the labelled one does not take its place.

    Returns
    -------
    ({view: TipResult} in the order of ``masks``, tip (3,) mm in the phone frame (the
    corrected vertex where step 7 applied) or None when not triangulated).
    """
    reference = np.asarray(rig.phone.screen_centre_mm, float) + (0.0, 0.0, SCREEN_REF_Z_MM)

    def theta(view: str, tip_uv=None, tip_mm=None) -> float:
        return default_theta(rig[view], length_mm, tip_uv, tip_mm=tip_mm, reference_mm=reference,
                             factor=settings.theta_factor, fallback_px=settings.theta_fallback_px)

    def triangulated(results: Mapping[str, TipResult]) -> tuple[np.ndarray | None, float]:
        views = [v for v in rig.views if v in results]
        return triangulate([rig[v] for v in views], _stack_uv({v: r.tip_uv for v, r in results.items()}, views))

    hints = hints or {}
    # Cleaning and the curve's crossings do not depend on θ: done once for both passes.
    work = {view: _MaskWork.of(m, settings, hints.get(view)) for view, m in masks.items()}
    out = {view: _detect(w, view, hand, digit, settings, lambda uv, view=view: theta(view, uv))
           for view, w in work.items()}
    X, gap = triangulated(out)
    if X is None or not gap <= settings.max_ray_gap_mm:
        return out, None
    # A tip found at the wrong end in one view can still meet the other view's ray (along its
    # epipolar line); such a point lands far from where one view alone puts the finger.
    for view, r in out.items():
        if r.ok and r.theta_px > 0:
            ratio = theta(view, tip_mm=X) / r.theta_px
            if not 1.0 / settings.max_theta_ratio <= ratio <= settings.max_theta_ratio:
                return out, None
    out = {view: _detect(w, view, hand, digit, settings, theta(view, tip_mm=X)) for view, w in work.items()}
    X2, gap = triangulated(out)
    if X2 is not None and gap <= settings.max_ray_gap_mm:
        X = X2
    return correct_vertices(out, rig, X, length_mm, settings, digit)
