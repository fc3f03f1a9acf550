"""Planar textures seen through a camera, every sub-pixel mapped exactly through the lens."""

from __future__ import annotations

import functools

import cv2
import numpy as np

__all__ = ["render_plane", "undistort_normalized"]


def undistort_normalized(xy_d: np.ndarray, dist, iters: int = 30) -> np.ndarray:
    """Invert OpenCV's lens distortion by fixed-point iteration.

    Parameters
    ----------
    xy_d : ``(..., 2)`` array
        Distorted normalised image coordinates.
    dist : ``(4,)`` or ``(5,)`` array
        OpenCV's ``(k1, k2, p1, p2[, k3])``.
    iters : int
        Fixed-point iterations; 30 reach ~1e-12 for the mild lenses of mirror views.

    Returns
    -------
    ``(..., 2)`` array
        The undistorted normalised coordinates.
    """
    k1, k2, p1, p2, k3 = (list(np.asarray(dist, float).ravel()) + [0.0] * 5)[:5]
    xy = xy_d.copy()
    for _ in range(iters):
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        xy = np.stack([(xy_d[..., 0] - dx) / radial, (xy_d[..., 1] - dy) / radial], -1)
    return xy


@functools.lru_cache(maxsize=8)
def _view_rays(K_bytes: bytes, dist_bytes: bytes, size: tuple[int, int], ss: int) -> np.ndarray:
    """Undistorted normalised coordinates ``(h·ss, w·ss, 2)`` of every sub-pixel centre of a view.

    Keyed by bytes so that the cache sees equal cameras as equal: every board pose of a view
    reuses the same rays.
    """
    K = np.frombuffer(K_bytes, np.float64).reshape(3, 3)
    dist = np.frombuffer(dist_bytes, np.float64)
    w, h = size
    us = (np.arange(w * ss) + 0.5) / ss - 0.5
    vs = (np.arange(h * ss) + 0.5) / ss - 0.5
    u, v = np.meshgrid(us, vs)
    yd = (v - K[1, 2]) / K[1, 1]
    xd = (u - K[0, 2] - K[0, 1] * yd) / K[0, 0]
    xy = np.stack([xd, yd], -1)
    return undistort_normalized(xy, dist) if np.any(dist != 0) else xy


def render_plane(
    texture: np.ndarray, A: np.ndarray, R, t, K, dist, size: tuple[int, int] = (256, 256), ss: int = 4,
    blur_px: float = 0.5, border: float | tuple[float, ...] = 255,
) -> np.ndarray:
    """Render a planar texture through a camera, independently of :mod:`autolabel.calibrate`.

    Each of the ``ss``² sub-pixels of a view pixel is undistorted exactly
    (:func:`undistort_normalized`) and sent through the inverse of the plane's homography
    ``H = [r1 r2 t] A`` into the texture (``cv2.remap``); a Gaussian blur of ``blur_px`` view
    px (a lens's point spread, which moves no straight edge) and area averaging make an
    antialiased camera. What lies off the texture or behind the camera is ``border``.

    Parameters
    ----------
    texture : ``(th, tw)`` or ``(th, tw, c)`` uint8 array
        The plane's image (a board, the screen; RGBA to composite it over another).
    A : ``(3, 3)`` array
        Texture pixel ``(u, v, 1)`` → plane mm ``(x, y, 1)``.
    R, t : ``(3, 3)`` and ``(3,)`` arrays
        The plane's pose: a point ``(x, y, 0)`` of the plane is ``R (x, y, 0) + t`` in the camera.
    K, dist : ``(3, 3)`` and ``(4,)`` or ``(5,)`` arrays
        The camera's intrinsics and OpenCV distortion.
    size : (int, int)
        The view's ``(w, h)`` in px.
    ss : int
        Supersampling factor per axis.
    blur_px : float
        σ of the lens blur in view px; 0 for none.
    border : float or tuple
        The value (per channel) of what lies off the texture; white by default.

    Returns
    -------
    ``(h, w)`` or ``(h, w, c)`` uint8 array
        The view.
    """
    rays = _view_rays(np.asarray(K, float).tobytes(), np.asarray(dist, float).ravel().tobytes(), tuple(size), ss)
    R, t = np.asarray(R, float), np.asarray(t, float)
    H = np.column_stack([R[:, 0], R[:, 1], t]) @ A
    q = np.concatenate([rays, np.ones(rays.shape[:2] + (1,))], -1) @ np.linalg.inv(H).T
    with np.errstate(divide="ignore", invalid="ignore"):
        m = (q[..., :2] / q[..., 2:]).astype(np.float32)
    # Rays parallel to the plane or meeting it behind the camera see no texture.
    m[~np.isfinite(m)] = -1e6
    m[q[..., 2] <= 0] = -1e6
    big = cv2.remap(texture, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=border)
    big = big.astype(np.float32)
    if blur_px > 0:
        big = cv2.GaussianBlur(big, (0, 0), blur_px * ss)
    small = cv2.resize(big, tuple(size), interpolation=cv2.INTER_AREA)
    return np.clip(np.round(small), 0, 255).astype(np.uint8)
