"""Drawing without our rasterizer: masks by OpenCV polygon fill, flat-shaded RGB views."""

from __future__ import annotations

import cv2
import numpy as np

from ..geometry import depth_of, project_points
from ..rasterizer import Camera
from ._rig import PHONE

__all__ = ["SKIN_RGB", "background", "draw_mask", "draw_rgb", "fill_triangles", "project_cv"]


def project_cv(camera: Camera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``(n, 2)`` and depths ``(n,)`` of world points, through OpenCV (not our renderer)."""
    return project_points(camera, points), depth_of(camera, np.asarray(points, np.float64).reshape(-1, 3))


_SHIFT = 4  # fixed-point bits for sub-pixel polygon fill


def fill_triangles(image: np.ndarray, uv: np.ndarray, faces: np.ndarray, value) -> None:
    """Fill each projected triangle in place (pixel centres at integer coordinates)."""
    pts = np.round(uv[faces] * (1 << _SHIFT)).astype(np.int32)
    for tri in pts:
        cv2.fillConvexPoly(image, tri, value, lineType=cv2.LINE_8, shift=_SHIFT)


def draw_mask(camera: Camera, parts, R, t) -> np.ndarray:
    """Binary mask ``(H, W)`` of the union of ``parts`` posed by ``(R, t)``."""
    w, h = camera.image_size
    mask = np.zeros((h, w), np.uint8)
    for verts, faces in parts:
        uv, depth = project_cv(camera, verts @ R.T + t)
        keep = np.all(depth[faces] > 1.0, axis=1)
        fill_triangles(mask, uv, faces[keep], 255)
    return mask > 0


def background(camera: Camera, seed: int) -> np.ndarray:
    """Paint a fixed RGB background for a view: the phone's screen and body over a textured desk."""
    w, h = camera.image_size
    rng = np.random.default_rng(seed)
    noise = cv2.resize(rng.uniform(0, 1, (h // 8, w // 8, 3)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    img = (70 + 60 * noise).astype(np.float32)
    img[..., 0] *= 0.8  # a warm, brownish surround
    pw, ph = PHONE.body_mm
    body = np.array([[-pw / 2, 0, 0], [pw / 2, 0, 0], [pw / 2, -ph, 0], [-pw / 2, -ph, 0]], float)
    for corners, colour in ((body, (40, 40, 45)), (PHONE.screen_corners_mm, (25, 60, 110))):
        uv, depth = project_cv(camera, corners)
        if np.all(depth > 1):
            cv2.fillConvexPoly(img, np.round(uv * 16).astype(np.int32), colour, cv2.LINE_AA, 4)
    # A few app icons make the screen less uniform, as a real one is.
    for i in range(6):
        x, y = -20 + 8 * i, -30 - 11 * (i % 3)
        sq = np.array([[x, y, 0], [x + 6, y, 0], [x + 6, y - 6, 0], [x, y - 6, 0]], float)
        uv, depth = project_cv(camera, sq)
        if np.all(depth > 1):
            colour = (200, 160 - 20 * i, 60 + 25 * i)
            cv2.fillConvexPoly(img, np.round(uv * 16).astype(np.int32), colour, cv2.LINE_AA, 4)
    return np.clip(img, 0, 255).astype(np.uint8)


SKIN_RGB = np.array([224.0, 172.0, 140.0])


def draw_rgb(camera: Camera, parts, R, t, bg: np.ndarray, rng, supersample: int = 2) -> np.ndarray:
    """Paint the finger over ``bg``: faces back to front, Lambertian shading, antialiased."""
    w, h = camera.image_size
    ss = supersample
    img = cv2.resize(bg, (w * ss, h * ss), interpolation=cv2.INTER_NEAREST).astype(np.float32)
    light = np.array([0.3, 0.4, 1.0])
    light /= np.linalg.norm(light)
    cam_center = -np.asarray(camera.R, float).T @ np.asarray(camera.t, float)
    all_uv, all_depth, all_col = [], [], []
    for verts, faces in parts:
        world = verts @ R.T + t
        uv, depth = project_cv(camera, world)
        tri = world[faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
        facing = np.sum(n * (cam_center - tri.mean(1)), axis=1) > 0
        shade = 0.35 + 0.65 * np.clip(n @ light, 0, 1)
        keep = facing & np.all(depth[faces] > 1.0, axis=1)
        all_uv.append((uv[faces] + 0.5) * ss - 0.5)
        all_depth.append(depth[faces].mean(1))
        all_col.append(shade[:, None] * SKIN_RGB)
        all_uv[-1], all_depth[-1], all_col[-1] = all_uv[-1][keep], all_depth[-1][keep], all_col[-1][keep]
    uv, depth, col = (np.concatenate(a) for a in (all_uv, all_depth, all_col))
    for i in np.argsort(-depth):
        cv2.fillConvexPoly(img, np.round(uv[i] * (1 << _SHIFT)).astype(np.int32), col[i].tolist(), cv2.LINE_8, _SHIFT)
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    img += rng.normal(0, 2.0, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)
