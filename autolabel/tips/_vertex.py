"""The two-view vertex correction (step 7 of :mod:`autolabel.tips`).

Steps 1–6 find a point of the silhouette's contour, while the mesh's tip vertex projects
inside the silhouette when the phalanx points toward the camera. With the phalanx's 3D axis
from both views' image directions, and its tip cap modelled as a sphere, the vertex's image
offset from the contour tip is predicted per view (:func:`vertex_offset`), and the views where
it is large are moved onto the projected vertex. The 3D geometry is :mod:`autolabel.geometry`'s.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from ..geometry import camera_centre, phalanx_axis, project_points, triangulate
from ._curves import _axis_toward, chord_axis, disc_cut, extreme_point
from ._rules import TipSettings

if TYPE_CHECKING:
    from ..rig import Rig
    from ._detect import TipResult

__all__ = ["correct_vertices", "rim_theta", "vertex_offset"]


def _stack_uv(points: Mapping[str, np.ndarray | None], views: Sequence[str]) -> np.ndarray:
    """Stack the views' points ``(V, 2)`` in the order of ``views``, NaN rows for None.

    That is how :mod:`autolabel.geometry` takes points seen in several views.
    """
    return np.array([np.full(2, np.nan) if points.get(v) is None else np.asarray(points[v], float) for v in views])


def vertex_offset(camera, tip_mm, axis_mm, radius_mm: float) -> np.ndarray:
    """Image offset ``(2,)`` px from the silhouette's tip to the projected tip vertex.

    The tip cap is modelled as a sphere of ``radius_mm`` whose far point along ``axis_mm`` is
    the vertex ``tip_mm``. The silhouette point farthest along the projected axis is the
    sphere's point in the direction of the axis's component across the line of sight, so the
    vertex lies inside by about r·(1 − sin α)·f/Z (α between the axis and the line of sight).

    Parameters
    ----------
    camera : a camera (``K, dist, R, t``).
    tip_mm : (3,) the tip vertex, phone frame.
    axis_mm : (3,) unit phalanx axis, toward the tip.
    radius_mm : the tip cap's radius.

    Returns
    -------
    (2,) px, vertex minus silhouette tip; zero when the axis is the line of sight.
    """
    X, a = np.asarray(tip_mm, float), np.asarray(axis_mm, float)
    d = camera_centre(camera) - X
    d /= np.linalg.norm(d)
    n = a - (a @ d) * d
    nn = np.linalg.norm(n)
    if nn < 1e-9:  # seen exactly end-on: the silhouette has no tip along the axis
        return np.zeros(2)
    c = X - radius_mm * a
    p = project_points(camera, np.stack([X, c + radius_mm * n / nn]))
    return p[0] - p[1]


def rim_theta(camera, tip_mm, axis_mm, length_mm: float, rim_mm: float, centre_uv, margin: float = 1.05) -> float:
    """Cut radius (px) around ``centre_uv`` that reaches the projected rim of the DIP end.

    Parameters
    ----------
    camera : a camera (``K, dist, R, t``).
    tip_mm : (3,) the tip, phone frame.
    axis_mm : (3,) unit phalanx axis, toward the tip.
    length_mm : phalanx length; the DIP end's centre is ``tip − length · axis``.
    rim_mm : radius of the DIP end's rim, a circle across the axis.
    centre_uv : (2,) px, the cut's centre.
    margin : factor over the farthest projected rim point's distance from ``centre_uv``.

    Returns
    -------
    The radius in px.
    """
    X, a = np.asarray(tip_mm, float), np.asarray(axis_mm, float)
    e1 = np.cross(a, [0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else np.cross(a, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    psi = np.linspace(0.0, 2.0 * np.pi, 48, endpoint=False)
    rim = X - length_mm * a + rim_mm * (np.cos(psi)[:, None] * e1 + np.sin(psi)[:, None] * e2)
    return float(margin * np.max(np.linalg.norm(project_points(camera, rim) - np.asarray(centre_uv, float), axis=1)))


def correct_vertices(
    results: Mapping[str, TipResult],
    rig: Rig,
    tip_mm,
    length_mm: float,
    settings: TipSettings = TipSettings(),
    digit: str | None = None,
) -> tuple[dict[str, TipResult], np.ndarray | None]:
    """Move each view's tip onto the projected tip vertex where it lies inside the silhouette.

    The phalanx's 3D axis comes from the views' image directions
    (:func:`autolabel.geometry.phalanx_axis`; :func:`~autolabel.tips.chord_axis` in
    ``settings.chord_axis_views``, the refined part's principal axis elsewhere); with the tip
    cap as a sphere of radius ``settings.tip_radius_factor_for(digit) · length_mm``,
    :func:`vertex_offset` says how far inside each view's vertex projects. Views where that is at least
    ``settings.vertex_min_px`` have their tip shifted by it, the tip is triangulated again,
    and those views take its projection as their tip (which also pulls them onto the other
    view's epipolar line), with the cut redone around it at the radius that reaches the
    projected DIP end (:func:`rim_theta`, never more than before; views with θ fixed by
    ``settings.theta_px`` keep it). Nothing is moved when the axis disagrees with a view's
    image direction, or when a moved view's silhouette tip lies farther from its contour tip
    than the tip cap's image radius, that factor ``/ theta_factor · θ``.

    Parameters
    ----------
    results : view → :class:`~autolabel.tips.TipResult` from :func:`~autolabel.tips.detect_tip`.
    rig : the cameras, ``rig[view]``, views in the order of ``rig.views``.
    tip_mm : (3,) mm, the tip triangulated from ``results``, or None (nothing is done).
    length_mm : phalanx length.
    settings : :class:`~autolabel.tips.TipSettings`.
    digit : ``"thumb"`` or ``"index"``, for the tip cap's radius; None: ``settings.tip_radius_factor``.

    Returns
    -------
    (results with the corrected views replaced, the corrected tip (3,) mm or ``tip_mm``).
    """
    # The views with a tip and the mask it was found on (a result that is ok has both).
    tip = {v: r.tip_uv for v, r in results.items() if r.ok and r.tip_uv is not None}
    mask = {v: r.mask for v, r in results.items() if r.ok and r.mask is not None}
    views = [v for v in rig.views if v in tip and v in mask]
    if settings.vertex_min_px is None or tip_mm is None or len(views) < 2:
        return dict(results), tip_mm
    cams = [rig[v] for v in views]
    theta = {v: results[v].theta_px for v in views}
    axes = {v: chord_axis(mask[v], tip[v], results[v].axis_uv, theta[v]) if v in settings.chord_axis_views
            else results[v].axis_uv for v in views}
    a = phalanx_axis(cams, _stack_uv(tip, views), _stack_uv(axes, views), tip_mm, settings.min_plane_angle_deg)
    if a is None:
        return dict(results), tip_mm
    X = np.asarray(tip_mm, float)
    for v in views:  # the axis must point toward the tip in every view, not only on balance
        p = project_points(rig[v], np.stack([X, X + a]))
        if (p[1] - p[0]) @ np.asarray(axes[v], float) <= 0:
            return dict(results), tip_mm
    factor = settings.tip_radius_factor_for(digit)
    radius = factor * length_mm
    moved = [v for v in views if np.hypot(*vertex_offset(rig[v], X, a, radius)) >= settings.vertex_min_px]
    if not moved:
        return dict(results), tip_mm
    base = dict(tip)
    for v in moved:  # the model's silhouette tip: the contour's extreme along the projected axis
        p = project_points(rig[v], np.stack([X, X + a]))
        base[v] = extreme_point(mask[v], tip[v], p[1] - p[0], theta[v])
        # Both are points of the tip cap, whose image radius is about this (θ = factor·f·L/Z):
        # farther apart, the axis does not fit this view.
        cap_px = factor / settings.theta_factor * theta[v]
        if np.hypot(*(base[v] - tip[v])) > cap_px:
            return dict(results), tip_mm
    for _ in range(2):  # the offsets depend a little on the tip's position
        uv = {v: base[v] + (vertex_offset(rig[v], X, a, radius) if v in moved else 0.0) for v in views}
        X_new, _ = triangulate(cams, _stack_uv(uv, views))
        if X_new is None:
            return dict(results), tip_mm
        X = X_new
    out = dict(results)
    for v in moved:
        vertex = project_points(rig[v], X)[0]
        cut = theta[v]
        if settings.theta_for(v) is None:
            cut = min(cut, rim_theta(rig[v], X, a, length_mm, settings.rim_radius_factor * length_mm, vertex,
                                     settings.rim_margin))
        refined = disc_cut(mask[v], vertex, cut)
        out[v] = replace(results[v], tip_uv=np.asarray(vertex, np.float64), refined=refined, theta_px=float(cut),
                         axis_uv=_axis_toward(refined, vertex), on_vertex=True)
    return out, X
