"""What a user captures to calibrate the rig: ChArUco boards and the screen's markers, rendered."""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from ..rasterizer import Camera
from ._plane import render_plane

if TYPE_CHECKING:
    from ..calibrate import BoardSpec, ScreenMarkers

__all__ = ["BOARD_POSES", "synthetic_calibration_views"]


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
