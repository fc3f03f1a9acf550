"""The calibrated rig in the phone frame: the mirrors its virtual cameras imply, and a 3D figure.

A plane mirror shows the phone's front camera a virtual camera: the real camera reflected in
the mirror plane. So from a calibrated view (its camera centre ``c'``) and the front camera's
position ``c`` (:attr:`autolabel.rig.PhoneGeometry.front_camera_mm`) the mirror follows: the
perpendicular bisector of ``c c'``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import cast

import numpy as np
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d import Axes3D
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from ..geometry import camera_centre, depth_of, pixel_rays
from ..rasterizer import Camera
from ..rig import Rig

__all__ = ["frustum_corners", "mirror_planes", "rig_figure"]

#: The paper's mirrors (section 4.3: rear 65 × 65 mm, top 65 × 80 mm) as drawn: mm along the
#: phone's z axis projected into the mirror (the phone's y for the top mirror), then across.
_MIRROR_SIZES_MM = {"rear": (65.0, 65.0), "top": (80.0, 65.0)}
_VIEW_COLOURS = {"rear": "tab:orange", "top": "tab:green"}


def mirror_planes(rig: Rig) -> dict[str, dict[str, np.ndarray | float]]:
    """Find the plane mirror that makes each virtual camera from the phone's front camera.

    A plane mirror reflects the real camera centre ``c`` (``rig.phone.front_camera_mm``)
    into the virtual one ``c'``, so the mirror is their perpendicular bisector: normal
    ``n = (c' − c) / ‖c' − c‖`` through ``(c + c') / 2``.

    Parameters
    ----------
    rig : Rig
        The calibrated rig; its ``phone`` gives the front camera.

    Returns
    -------
    dict
        ``{view: {"point", "normal", "centre", "angle_deg", "camera_mm"}}``: a ``(3,)`` point
        of the plane, its unit normal, where the view's optical axis meets it (the middle of
        the mirror in use), the angle between the mirror and the screen (degrees), and the
        virtual camera's centre ``c'``; all in the phone frame, mm.
    """
    c = np.asarray(rig.phone.front_camera_mm, float)
    out = {}
    for view in rig.views:
        cam = rig[view]
        cv = camera_centre(cam)
        n = (cv - c) / np.linalg.norm(cv - c)
        p = (c + cv) / 2
        axis = np.asarray(cam.R, float)[2]
        denom = axis @ n
        centre = cv + ((p - cv) @ n / denom) * axis if abs(denom) > 1e-9 else p
        angle = float(np.degrees(np.arccos(np.clip(abs(n[2]), 0, 1))))
        out[view] = {"point": p, "normal": n, "centre": centre, "angle_deg": angle, "camera_mm": cv}
    return out


def frustum_corners(camera: Camera, depth_mm: float) -> np.ndarray:
    """Find where the rays through a view's image corners reach a depth.

    Parameters
    ----------
    camera : Camera
        The view's camera; distortion is undone (:func:`autolabel.geometry.pixel_rays`).
    depth_mm : float
        Camera-frame depth of the corners.

    Returns
    -------
    ``(4, 3)`` array
        Phone-frame points (mm) of the outer corners of the top-left, top-right,
        bottom-right and bottom-left pixels.
    """
    w, h = camera.image_size
    px = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]], np.float64)
    return camera_centre(camera) + depth_mm * pixel_rays(camera, px)


def _square_in_plane(centre, normal, size, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Return the ``(4, 3)`` corners of a ``size`` rectangle in a plane, one side along ``up``'s projection."""
    n = np.asarray(normal, float)
    a = np.asarray(up, float) - (np.asarray(up, float) @ n) * n
    if np.linalg.norm(a) < 1e-6:
        a = np.array([0.0, 1.0, 0.0]) - n[1] * n
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    sa, sb = size
    return np.array([centre + da * sa / 2 * a + db * sb / 2 * b for da, db in ((-1, -1), (-1, 1), (1, 1), (1, -1))])


def _mark(ax: Axes3D, point_mm, label: str, colour: str, dot_pt: float, fontsize: float) -> None:
    """Draw a dot of ``dot_pt`` points at a phone-frame point ``(3,)`` and label it."""
    x, y, z = (float(v) for v in point_mm)
    ax.plot([x], [y], [z], "o", color=colour, ms=dot_pt)
    ax.text(x, y, z, label, color=colour, fontsize=fontsize)


def rig_figure(rig: Rig, depth_mm: Mapping[str, float] | float | None = None, mirrors: bool = True) -> Figure:
    """Draw the virtual cameras' frusta, the mirrors and the phone in 3D, in the phone frame.

    Parameters
    ----------
    rig : Rig
        The calibrated rig; its ``phone`` gives the body, screen and front camera drawn.
    depth_mm : float or mapping, optional
        Depth of each frustum's far end (one for all views, or ``{view: depth}``); default the
        depth of the screen centre in that view.
    mirrors : bool
        Draw the mirrors of :func:`mirror_planes`, with the paper's sizes (rear 65 × 65 mm,
        top 65 × 80 mm), around the point where the optical axis meets them.

    Returns
    -------
    Figure
        One 3D axes with equal scales.
    """
    phone = rig.phone
    fig = Figure(figsize=(9, 8), layout="constrained")
    ax = cast(Axes3D, fig.add_subplot(projection="3d"))
    pw, ph = phone.body_mm
    body = np.array([[-pw / 2, 0, 0], [pw / 2, 0, 0], [pw / 2, -ph, 0], [-pw / 2, -ph, 0]])
    ax.add_collection3d(Poly3DCollection([body], facecolor="0.3", alpha=0.3, edgecolor="k"))
    ax.add_collection3d(Poly3DCollection([phone.screen_corners_mm], facecolor="tab:blue", alpha=0.25,
                                         edgecolor="tab:blue"))
    _mark(ax, phone.front_camera_mm, " front camera", "k", 4, 7)
    planes = mirror_planes(rig)
    extent = [body]
    for view in rig.views:
        cam = rig[view]
        col = _VIEW_COLOURS.get(view, "tab:purple")
        cv = camera_centre(cam)
        if depth_mm is None:
            d = float(depth_of(cam, phone.screen_centre_mm))
        else:
            d = float(depth_mm[view] if isinstance(depth_mm, Mapping) else depth_mm)
        corners = frustum_corners(cam, d)
        extent += [corners, cv[None]]
        for c in corners:
            ax.plot(*np.stack([cv, c]).T, color=col, lw=0.8)
        ax.plot(*np.vstack([corners, corners[:1]]).T, color=col, lw=1.2)
        _mark(ax, cv, f"  {view} (virtual)", col, 5, 8)
        if mirrors:
            centre = np.asarray(planes[view]["centre"])
            sq = _square_in_plane(centre, planes[view]["normal"], _MIRROR_SIZES_MM.get(view, (65.0, 65.0)))
            ax.add_collection3d(Poly3DCollection([sq], facecolor=col, alpha=0.2, edgecolor=col))
            x, y, z = centre
            ax.text(x, y, z, f" {view} mirror {planes[view]['angle_deg']:.0f}°", color=col, fontsize=7)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    pts = np.vstack(extent)
    lo, hi = pts.min(0) - 5, pts.max(0) + 5
    mid, half = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=22, azim=-55)
    ax.set_title("virtual cameras, frusta and mirrors (phone frame)", fontsize=10)
    return fig
