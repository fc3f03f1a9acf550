"""Multi-view geometry of calibrated cameras, in NumPy and OpenCV (outside ``jit``).

The pipeline's front end reasons about points and directions seen in two views: where a
tip seen in both lies in 3D (:func:`triangulate`), how deep it is in each view
(:func:`depth_of`, :func:`depth_at_plane`), and which 3D direction the phalanx has, given its
image direction in each view (:func:`phalanx_axis`). Cameras are anything with the
:class:`~autolabel.rasterizer.Camera` fields ``K, dist, R, t``; conventions in
:mod:`autolabel.conventions`. Points and pixels go through OpenCV (``cv2.projectPoints``,
``cv2.undistortPoints``), independently of the JAX renderer.

Views come as sequences in a fixed order (``cameras[j]`` sees ``uv[j]``); a view without a
point has a NaN row.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

__all__ = [
    "camera_centre", "depth_at_plane", "depth_of", "phalanx_axis", "pixel_rays", "project_points", "triangulate",
]


def _arrays(camera) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return (np.asarray(camera.K, np.float64), np.asarray(camera.dist, np.float64),
            np.asarray(camera.R, np.float64), np.asarray(camera.t, np.float64))


def camera_centre(camera) -> np.ndarray:
    """``(3,)`` the camera's optical centre in the phone frame, ``−Rᵀ t``."""
    _, _, R, t = _arrays(camera)
    return -R.T @ t


def project_points(camera, points_mm) -> np.ndarray:
    """Pixels ``(n, 2)`` of phone-frame points ``(n, 3)`` (or ``(3,)``: one point), by ``cv2.projectPoints``.

    Points behind the camera are projected too; check :func:`depth_of` where that matters.
    """
    K, dist, R, t = _arrays(camera)
    pts = np.asarray(points_mm, np.float64).reshape(-1, 1, 3)
    uv, _ = cv2.projectPoints(pts, cv2.Rodrigues(R)[0], t, K, dist)
    return uv.reshape(-1, 2)


def depth_of(camera, points_mm) -> np.ndarray:
    """Camera-frame depths (mm) of phone-frame points ``(..., 3)``: shape ``(...)``."""
    _, _, R, t = _arrays(camera)
    return (np.asarray(points_mm, np.float64) @ R.T + t)[..., 2]


def pixel_rays(camera, uv) -> np.ndarray:
    """Phone-frame directions ``(n, 3)`` of the rays through pixels ``(n, 2)``, one unit of depth long.

    Distortion is undone (``cv2.undistortPoints``); the rays start at :func:`camera_centre`.
    """
    K, dist, R, _ = _arrays(camera)
    xy = cv2.undistortPoints(np.asarray(uv, np.float64).reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    return np.column_stack([xy, np.ones(len(xy))]) @ R


def _ray_distance(X: np.ndarray, centre: np.ndarray, direction: np.ndarray) -> float:
    d = direction / np.linalg.norm(direction)
    off = X - centre
    return float(np.linalg.norm(off - (off @ d) * d))


def triangulate(cameras: Sequence, uv, min_ray_angle_deg: float = 0.1) -> tuple[np.ndarray | None, float]:
    """Find the 3D point seen at pixels ``uv`` by ``cameras``, by linear (DLT) triangulation.

    Each view's undistorted, normalised point ``x`` gives two rows ``x P₃ − P₁``,
    ``y P₃ − P₂`` of ``A X = 0`` with ``P = [R | t]`` (as ``cv2.triangulatePoints`` does for
    undistorted points); ``X`` is the right singular vector of ``A``. In normalised
    coordinates each row's error is the point's offset from the ray at its depth, in mm, so
    this is close to the point nearest all rays.

    Parameters
    ----------
    cameras : one camera per view.
    uv : ``(V, 2)`` pixels, a NaN row for a view without the point.
    min_ray_angle_deg : rays closer to parallel than this (every pair) give no point.

    Returns
    -------
    (X, rms) : ``(3,)`` mm, or None with fewer than two views, nearly parallel rays, or a
        point behind a camera; and the RMS distance (mm) from ``X`` to the views' rays (NaN
        without a point).

    Examples
    --------
    >>> from autolabel.synth import paper_rig
    >>> rig = paper_rig(); cams = [rig["rear"], rig["top"]]
    >>> X = np.array([5.0, -60.0, 12.0])
    >>> Y, rms = triangulate(cams, np.stack([project_points(c, X)[0] for c in cams]))
    >>> bool(np.allclose(X, Y, atol=1e-4)), bool(rms < 1e-4)
    (True, True)
    """
    uv = np.asarray(uv, np.float64).reshape(len(cameras), 2)
    seen = [j for j in range(len(cameras)) if np.all(np.isfinite(uv[j]))]
    if len(seen) < 2:
        return None, float("nan")
    rows, rays = [], []
    for j in seen:
        K, dist, R, t = _arrays(cameras[j])
        x, y = cv2.undistortPoints(uv[j].reshape(1, 1, 2), K, dist).reshape(2)
        P = np.hstack([R, t[:, None]])
        rows += [x * P[2] - P[0], y * P[2] - P[1]]
        rays.append((camera_centre(cameras[j]), R.T @ np.array([x, y, 1.0])))
    units = [d / np.linalg.norm(d) for _, d in rays]
    widest = max(float(np.arccos(np.clip(a @ b, -1.0, 1.0))) for i, a in enumerate(units) for b in units[i + 1:])
    if widest < np.radians(min_ray_angle_deg):
        return None, float("nan")
    Xh = np.linalg.svd(np.asarray(rows))[2][-1]
    if abs(Xh[3]) < 1e-12:
        return None, float("nan")
    X = Xh[:3] / Xh[3]
    if any(depth_of(cameras[j], X) <= 0 for j in seen):
        return None, float("nan")
    rms = float(np.sqrt(np.mean([_ray_distance(X, c, d) ** 2 for c, d in rays])))
    return X, rms


def depth_at_plane(camera, uv, z_mm: float) -> float:
    """Depth (mm) of the point where the ray through pixel ``uv`` meets the plane ``z = z_mm``.

    NaN when the ray is parallel to the plane or meets it behind the camera.
    """
    centre = camera_centre(camera)
    ray = pixel_rays(camera, np.asarray(uv, float)[None])[0]
    if abs(ray[2]) < 1e-9:
        return float("nan")
    depth = (z_mm - centre[2]) / ray[2]  # the ray has unit depth, so its parameter is the depth
    return float(depth) if depth > 0 else float("nan")


def phalanx_axis(cameras: Sequence, tips_uv, axes_uv, point_mm, min_angle_deg: float) -> np.ndarray | None:
    """Phone-frame unit direction ``(3,)`` of a line from its image directions in two views.

    A view's image direction ``axes_uv[j]`` at ``tips_uv[j]`` spans, with the camera centre,
    a plane that holds the 3D line; the direction is the two planes' intersection. It is
    signed so that, projected at ``point_mm`` (a point on the line, e.g. the triangulated
    tip), it points along the image directions (summed over the views).

    Parameters
    ----------
    cameras : one camera per view (the first two views with a direction are used).
    tips_uv, axes_uv : ``(V, 2)`` each: a point on the line's image and the unit image
        direction there; NaN rows for views without.
    point_mm : ``(3,)`` a point near the line.
    min_angle_deg : planes that meet at less than this angle give None (the direction is
        then poorly determined).

    Returns
    -------
    ``(3,)`` unit vector, or None.
    """
    tips_uv, axes_uv = np.asarray(tips_uv, float), np.asarray(axes_uv, float)
    seen = [j for j in range(len(cameras)) if np.all(np.isfinite(tips_uv[j])) and np.all(np.isfinite(axes_uv[j]))]
    if len(seen) < 2:
        return None
    normals = []
    for j in seen[:2]:
        d = pixel_rays(cameras[j], np.stack([tips_uv[j], tips_uv[j] + 5.0 * axes_uv[j]]))
        n = np.cross(d[0], d[1])
        normals.append(n / np.linalg.norm(n))
    a = np.cross(normals[0], normals[1])
    s = float(np.linalg.norm(a))
    if s < np.sin(np.radians(min_angle_deg)):
        return None
    a /= s
    X = np.asarray(point_mm, float)
    votes = 0.0
    for j in seen:
        p = project_points(cameras[j], np.stack([X, X + a]))
        votes += float((p[1] - p[0]) @ axes_uv[j])
    return a if votes >= 0 else -a
