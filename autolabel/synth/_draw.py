"""Drawing without our rasterizer: masks and labels by OpenCV polygon fill, shaded RGB views, shadows."""

from __future__ import annotations

import cv2
import numpy as np

from ..geometry import depth_of, project_points
from ..rasterizer import Camera
from ._rig import PHONE

__all__ = [
    "LIGHT", "SKIN_RGB", "background", "draw_labels", "draw_mask", "draw_rgb", "draw_shadow", "fill_triangles",
    "paint_meshes", "project_cv",
]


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
#: Direction toward the key light (phone frame): above the screen, toward its top right.
LIGHT = np.array([0.3, 0.4, 1.0]) / np.linalg.norm([0.3, 0.4, 1.0])


def draw_rgb(camera: Camera, parts, R, t, bg: np.ndarray, rng, supersample: int = 2) -> np.ndarray:
    """Paint the finger over ``bg``: faces back to front, Lambertian shading, antialiased."""
    w, h = camera.image_size
    ss = supersample
    img = cv2.resize(bg, (w * ss, h * ss), interpolation=cv2.INTER_NEAREST).astype(np.float32)
    paint_meshes(camera, [(verts @ R.T + t, faces, SKIN_RGB) for verts, faces in parts], img, ss)
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    img += rng.normal(0, 2.0, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def paint_meshes(camera: Camera, meshes, canvas: np.ndarray, ss: int, ambient: float = 0.35,
                 specular: float = 0.0) -> None:
    """Paint shaded meshes onto a supersampled canvas in place: the painter's algorithm.

    Faces turned away from the camera are culled and the rest filled far to near by their
    mean depth. A face's colour is its mesh's albedo times ``ambient`` plus the rest of the
    light by Lambert's law (:data:`LIGHT`), plus a white Blinn–Phong highlight of strength
    ``specular``.

    Parameters
    ----------
    camera : the view.
    meshes : sequence of ``(vertices (n, 3) mm phone frame, faces (m, 3), albedo (3,) RGB 0–255)``.
    canvas : ``(h·ss, w·ss, 3)`` float32 RGB, painted in place.
    ss : the canvas's supersampling factor per axis.
    ambient, specular : as in :class:`~autolabel.synth.RawScene`.
    """
    cam_center = -np.asarray(camera.R, float).T @ np.asarray(camera.t, float)
    all_uv, all_depth, all_col = [], [], []
    for world, faces, albedo in meshes:
        uv, depth = project_cv(camera, world)
        tri = world[faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
        view = cam_center - tri.mean(1)
        facing = np.sum(n * view, axis=1) > 0
        shade = ambient + (1 - ambient) * np.clip(n @ LIGHT, 0, 1)
        col = shade[:, None] * albedo
        if specular > 0:
            half = view / np.linalg.norm(view, axis=1, keepdims=True) + LIGHT
            half /= np.linalg.norm(half, axis=1, keepdims=True)
            col = col + specular * 255.0 * np.clip(np.sum(n * half, axis=1), 0, 1)[:, None] ** 24
        keep = facing & np.all(depth[faces] > 1.0, axis=1)
        all_uv.append(((uv[faces] + 0.5) * ss - 0.5)[keep])
        all_depth.append(depth[faces].mean(1)[keep])
        all_col.append(col[keep])
    if not all_uv:
        return
    uv, depth, col = (np.concatenate(a) for a in (all_uv, all_depth, all_col))
    pts, colours = np.round(uv * (1 << _SHIFT)).astype(np.int32), col.tolist()
    for i in np.argsort(-depth):
        cv2.fillConvexPoly(canvas, pts[i], colours[i], cv2.LINE_8, _SHIFT)


def draw_labels(camera: Camera, meshes) -> np.ndarray:
    """Which mesh each pixel sees: the painter's algorithm at the view's resolution.

    Unlike :func:`paint_meshes`, no face is culled, so each mesh's pixels are exactly its
    :func:`draw_mask` less what a nearer mesh hides.

    Parameters
    ----------
    camera : the view.
    meshes : sequence of ``(vertices (n, 3) mm phone frame, faces (m, 3), label int 0–127)``.

    Returns
    -------
    ``(h, w)`` int8
        The label of the nearest face at each pixel centre, −1 where there is none.
    """
    w, h = camera.image_size
    labels = np.full((h, w), -1, np.int8)
    all_uv, all_depth, all_label = [], [], []
    for world, faces, label in meshes:
        uv, depth = project_cv(camera, world)
        keep = np.all(depth[faces] > 1.0, axis=1)
        all_uv.append(uv[faces][keep])
        all_depth.append(depth[faces].mean(1)[keep])
        all_label.append(np.full(int(keep.sum()), label))
    if not all_uv:
        return labels
    uv, depth, label = (np.concatenate(a) for a in (all_uv, all_depth, all_label))
    pts = np.round(uv * (1 << _SHIFT)).astype(np.int32)  # as fill_triangles rounds
    for i in np.argsort(-depth, kind="stable"):
        cv2.fillConvexPoly(labels, pts[i], int(label[i]), lineType=cv2.LINE_8, shift=_SHIFT)
    return labels


def draw_shadow(camera: Camera, meshes, blur_px: float = 3.0) -> np.ndarray:
    """Draw the soft shadow that meshes cast on the screen plane ``z = 0`` under :data:`LIGHT`.

    Parameters
    ----------
    camera : the view.
    meshes : sequence of ``(vertices (n, 3) mm phone frame, faces (m, 3))``.
    blur_px : σ of the penumbra in view px.

    Returns
    -------
    ``(h, w)`` float32 in [0, 1]
        How much of the light each pixel's point of the screen plane loses.
    """
    w, h = camera.image_size
    mask = np.zeros((h, w), np.float32)
    for world, faces in meshes:
        # Slide each point along the light onto the plane.
        ground = world - np.asarray(world)[:, 2:] / LIGHT[2] * LIGHT
        uv, depth = project_cv(camera, ground)
        fill_triangles(mask, uv, faces[np.all(depth[faces] > 1.0, axis=1)], 1.0)
    return cv2.GaussianBlur(mask, (0, 0), blur_px) if blur_px > 0 else mask
