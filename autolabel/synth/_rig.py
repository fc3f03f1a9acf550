"""The synthetic rig: the paper's two-mirror mount as two virtual cameras."""

from __future__ import annotations

import numpy as np

from ..rasterizer import Camera
from ..rig import PhoneGeometry, Rig

__all__ = ["PHONE", "look_at", "paper_rig"]


#: The paper's phone (a Pixel 3), whose screen and front camera the synthetic rig is built around.
PHONE = PhoneGeometry()


def look_at(center, target, down_hint) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` of an OpenCV camera at ``center`` looking at ``target``.

    ``down_hint`` is the world direction that should point down the image (+v).
    """
    center, target = np.asarray(center, float), np.asarray(target, float)
    z = target - center
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(down_hint, float), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ center


def paper_rig(view_size: int = 256) -> Rig:
    """Build the virtual cameras of the paper's two-mirror mount, for ``view_size``² views."""
    s = view_size / 256.0
    c = (view_size - 1) / 2.0
    cam_top = np.array(PHONE.front_camera_mm) * [1, 1, -1] + [0, 0, 2 * PHONE.top_mirror_z_mm]
    R_top, t_top = look_at(cam_top, PHONE.screen_centre_mm, down_hint=(0, -1, 0))
    R_rear, t_rear = look_at((-20.0, 22.0, 30.0), (0.0, -75.0, 8.0), down_hint=(0, 0, -1))
    cams = {}
    for name, R, t, f in (("rear", R_rear, t_rear, 170.0), ("top", R_top, t_top, 250.0)):
        K = np.array([[f * s, 0, c], [0, f * s, c], [0, 0, 1]])
        cams[name] = Camera(
            K.astype(np.float32), np.zeros(5, np.float32), R.astype(np.float32),
            t.astype(np.float32), (view_size, view_size),
        )
    return Rig(cams, {"rear": None, "top": None}, PHONE)
