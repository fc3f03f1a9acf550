"""What a user captures to calibrate the rig: ChArUco boards and the screen's markers, rendered."""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import cv2
import numpy as np

from ..rasterizer import Camera

if TYPE_CHECKING:
    from ..calibrate import BoardSpec, ScreenMarkers

__all__ = ["BOARD_POSES", "render_plane", "synthetic_calibration_views", "undistort_normalized"]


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
    blur_px: float = 0.5,
) -> np.ndarray:
    """Render a planar texture through a camera, independently of :mod:`autolabel.calibrate`.

    Each of the ``ss``² sub-pixels of a view pixel is undistorted exactly
    (:func:`undistort_normalized`) and sent through the inverse of the plane's homography
    ``H = [r1 r2 t] A`` into the texture (``cv2.remap``); a Gaussian blur of ``blur_px`` view
    px (a lens's point spread, which moves no straight edge) and area averaging make an
    antialiased camera. What lies off the texture or behind the camera is white.

    Parameters
    ----------
    texture : ``(th, tw)`` uint8 array
        The plane's image (a board or the screen).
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

    Returns
    -------
    ``(h, w)`` uint8 array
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
    big = cv2.remap(texture, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=255)
    big = big.astype(np.float32)
    if blur_px > 0:
        big = cv2.GaussianBlur(big, (0, 0), blur_px * ss)
    small = cv2.resize(big, tuple(size), interpolation=cv2.INTER_AREA)
    return np.clip(np.round(small), 0, 255).astype(np.uint8)


def _rot_xyz(rx_deg: float, ry_deg: float, rz_deg: float) -> np.ndarray:
    """Build the ``(3, 3)`` rotation about x, then y, then z (fixed axes), by angles in degrees."""
    R = np.eye(3)
    for axis, ang in zip(np.eye(3), np.radians([rx_deg, ry_deg, rz_deg]), strict=True):
        R = cv2.Rodrigues(axis * ang)[0] @ R
    return R


#: Board poses in camera coordinates: (tilt x°, tilt y°, roll°, offset x mm, offset y mm,
#: distance mm at f = 300 px; scaled by f / 300 so the board fills the same share of a view).
#: Varied tilts and placements, as OpenCV's calibration needs to separate focal length from distance.
BOARD_POSES = (
    (0, 0, 0, 0, 0, 110), (30, 0, 5, -18, -12, 100), (-30, 0, -5, 18, 12, 100), (0, 35, 10, 15, -15, 105),
    (0, -35, -10, -15, 15, 105), (25, 25, 20, 21, 18, 115), (-25, 25, -15, -21, 18, 115),
    (25, -25, 0, 21, -18, 115), (-20, -30, 30, -21, -21, 120), (15, 10, 90, 0, 0, 95),
)


def synthetic_calibration_views(
    camera: Camera, board_spec: BoardSpec | None = None, markers_spec: ScreenMarkers | None = None,
    poses=BOARD_POSES, ss: int = 3,
) -> tuple[list[np.ndarray], np.ndarray]:
    """Render what a user captures to calibrate a view: board images and the screen markers.

    The board's texture is :func:`autolabel.calibrate.board_image` at 10 px/mm, centred in
    front of the camera in each of ``poses``; the screen's is
    :func:`autolabel.calibrate.screen_marker_image`, placed on the phone's screen by
    ``markers_spec.top_left_mm`` and ``markers_spec.screen_mm`` (rows toward −y) and seen from
    the camera's own pose. Both go through :func:`render_plane`.

    Parameters
    ----------
    camera : Camera
        The view's camera (intrinsics, distortion, pose in the phone frame, image size).
    board_spec : BoardSpec, optional
        The ChArUco board; default :class:`autolabel.calibrate.BoardSpec`.
    markers_spec : ScreenMarkers, optional
        The markers shown on the screen; default :class:`autolabel.calibrate.ScreenMarkers`.
    poses : sequence of 6-tuples
        Board poses in the layout of :data:`BOARD_POSES`.
    ss : int
        Supersampling factor of :func:`render_plane`.

    Returns
    -------
    board_images : list of ``(h, w)`` uint8 arrays
        One per pose.
    screen_image : ``(h, w)`` uint8 array
        The screen markers; input for :func:`autolabel.calibrate.calibrate_view`.
    """
    # Imported here, not at the top: only these views need calibrate's pattern images.
    from ..calibrate import BoardSpec, ScreenMarkers, board_image, screen_marker_image

    board_spec = board_spec or BoardSpec()
    markers_spec = markers_spec or ScreenMarkers()
    K = np.asarray(camera.K, float)
    dist = np.asarray(camera.dist, float)
    size = camera.image_size
    f = 0.5 * (K[0, 0] + K[1, 1])
    px_per_mm = 10.0
    tex = board_image(board_spec, px_per_mm)
    s = 1.0 / px_per_mm
    # Texture pixel (u, v) has its centre at ((u + .5) s, (v + .5) s) mm of the board.
    A_board = np.array([[s, 0, 0.5 * s], [0, s, 0.5 * s], [0, 0, 1.0]])
    centre = np.array([tex.shape[1] * s / 2, tex.shape[0] * s / 2, 0.0])
    boards = []
    for tx, ty, rz, ox, oy, d in poses:
        R = _rot_xyz(tx, ty, rz)
        k = f / 300.0
        t = np.array([ox * k, oy * k, d * k]) - R @ centre
        boards.append(render_plane(tex, A_board, R, t, K, dist, size, ss))
    sx = markers_spec.screen_mm[0] / markers_spec.screen_px[0]
    sy = markers_spec.screen_mm[1] / markers_spec.screen_px[1]
    x0, y0 = markers_spec.top_left_mm
    A_screen = np.array([[sx, 0, x0 + 0.5 * sx], [0, -sy, y0 - 0.5 * sy], [0, 0, 1.0]])
    screen = render_plane(screen_marker_image(markers_spec), A_screen, np.asarray(camera.R, float),
                          np.asarray(camera.t, float), K, dist, size, ss)
    return boards, screen
