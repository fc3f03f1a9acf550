"""Synthetic two-mirror sessions with ground truth, drawn without our rasterizer.

The rig follows the paper's apparatus (section 4.3): a Pixel-3-sized phone, a top mirror
parallel to the screen 78 mm above it and a rear mirror at 70° just above the front camera.
Each mirror view is a virtual camera, already un-mirrored, with a proper rotation:

* ``top`` sits at the front camera reflected in the plane ``z = 78`` (so 156 mm above the
  screen) and looks down at the screen; image up is the phone's top edge (+y).
* ``rear`` sits above the top edge and looks down the length of the phone toward the user;
  image right is the phone's −x, image down the phone's −z.

Fingers are a rigid distal phalanx (the mesh that is later fitted) plus a bent middle (or,
for the thumb, proximal) phalanx and the next segment, as a segmenter would see them. Masks
are drawn by OpenCV polygon fill of the projected triangles (``cv2.projectPoints``), so
nothing here shares code with :mod:`autolabel.rasterizer` beyond the camera parameters.
RGB views are painted back to front with Lambertian shading over a fixed background.

The last section renders what a user captures to calibrate the rig: a ChArUco board in
several poses and the screen's ArUco markers, seen through a view's camera
(:func:`synthetic_calibration_views`). Its planar-texture renderer (:func:`render_plane`)
maps every sub-pixel exactly through the lens and the plane's homography, so it shares
nothing with :mod:`autolabel.calibrate` beyond the pattern images.
"""

from __future__ import annotations

import functools
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import trimesh

from .conventions import VIEWS
from .geometry import depth_of, project_points
from .io import write_png
from .meshes import Mesh, builtin
from .rasterizer import Camera
from .rig import PhoneGeometry, Rig, save_rig

if TYPE_CHECKING:
    from .calibrate import BoardSpec, ScreenMarkers

__all__ = [
    "BOARD_POSES", "FINGERS", "FPS", "PHONE", "SKIN_RGB", "FingerShape", "FingerState", "MaskNoise", "SessionTruth",
    "background", "corrupt_mask", "draw_mask", "draw_rgb", "fill_triangles", "finger_parts", "gross_failure",
    "load_truth", "look_at", "make_session", "paper_rig", "pose_from_state", "project_cv", "render_plane",
    "synthetic_calibration_views", "trajectory", "undistort_normalized",
]

FPS = 30
#: The paper's phone (a Pixel 3), whose screen and front camera the synthetic rig is built around.
PHONE = PhoneGeometry()


# ----------------------------------------------------------------------------- the rig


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


# ----------------------------------------------------------------------------- the finger


@dataclass(frozen=True)
class FingerShape:
    """Segments proximal to the distal phalanx: lengths and radii in mm."""

    lengths_mm: tuple[float, float]
    radii_mm: tuple[float, float]


FINGERS = {
    "index": FingerShape((24.0, 40.0), (8.0, 9.0)),
    "thumb": FingerShape((31.0, 40.0), (9.5, 11.0)),
}


def _segment_mesh(length: float, radius: float) -> trimesh.Trimesh:
    """Build a capsule from the origin along −x, in the segment's own frame."""
    cap = trimesh.creation.capsule(height=length, radius=radius, count=[12, 12])
    cap.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    cap.apply_translation([-length / 2.0, 0.0, 0.0])
    return cap


def _bend(angle: float) -> np.ndarray:
    """Rotation about the mesh z axis that folds −x toward the pad (−y)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, s, 0], [-s, c, 0], [0, 0, 1.0]])


def finger_parts(mesh: Mesh, digit: str, flexion: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Pose the distal mesh and the two proximal segments, all in the distal mesh frame.

    ``flexion`` (rad) bends each joint toward the pad. Returns ``[(vertices, faces), ...]``
    with the distal phalanx first.
    """
    shape = FINGERS[digit]
    parts = [(np.asarray(mesh.vertices, float), np.asarray(mesh.faces))]
    origin, R = np.zeros(3), np.eye(3)
    for length, radius in zip(shape.lengths_mm, shape.radii_mm, strict=True):
        R = R @ _bend(flexion)
        seg = _segment_mesh(length, radius)
        parts.append((seg.vertices @ R.T + origin, np.asarray(seg.faces)))
        origin = origin + R @ np.array([-length, 0.0, 0.0])
    return parts


# ----------------------------------------------------------------------------- motion


@dataclass(frozen=True)
class FingerState:
    """One frame's pose: tip position (mm), axis direction, roll and flexion (rad)."""

    tip: np.ndarray
    axis: np.ndarray
    roll: float
    flexion: float


def pose_from_state(mesh: Mesh, state: FingerState) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` mesh → phone for a finger whose tip vertex is at ``state.tip``."""
    x = state.axis / np.linalg.norm(state.axis)
    up = np.array([0.0, 0.0, 1.0])
    y = up - (up @ x) * x
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    c, s = np.cos(state.roll), np.sin(state.roll)
    y, z = c * y + s * z, -s * y + c * z
    R = np.stack([x, y, z], axis=1)
    t = state.tip - R @ np.asarray(mesh.tip, float)
    # Nothing goes through the screen: lift the whole finger until its lowest point is on it.
    lowest = (mesh.vertices @ R.T + t)[:, 2].min()
    if lowest < 0.0:
        t = t + [0.0, 0.0, -lowest]
    return R, t


def _smooth(rng, n: int, scale: float, period_frames: float) -> np.ndarray:
    """Draw a smooth random signal: a few sinusoids, amplitude ~``scale``."""
    k = np.arange(n)
    out = np.zeros(n)
    for _ in range(3):
        f = rng.uniform(0.5, 1.5) / period_frames
        out += rng.normal() * np.sin(2 * np.pi * f * k + rng.uniform(0, 2 * np.pi))
    return scale * out / np.sqrt(3)


def trajectory(hand: str, digit: str, motion: str, n_frames: int, seed: int = 0) -> list[FingerState]:
    """Fingertip states at 30 fps for tapping, hovering or dragging.

    Thumbs reach in from their hand's side (a left thumb points to +x and up the screen);
    index fingers come from below and point up the screen and down at it.
    """
    if hand not in ("left", "right") or digit not in ("thumb", "index"):
        raise ValueError(f"hand must be left/right and digit thumb/index, got {hand}/{digit}")
    rng = np.random.default_rng(seed)
    k = np.arange(n_frames)
    side = 1.0 if hand == "left" else -1.0
    if digit == "thumb":
        yaw0 = np.pi / 2 - side * np.radians(rng.uniform(40, 60))
        pitch0, roll0 = np.radians(-15.0), side * np.radians(35.0)
        x0 = -side * 6.0
    else:
        yaw0 = np.pi / 2 + side * np.radians(rng.uniform(0, 15))
        pitch0, roll0 = np.radians(-45.0), 0.0
        x0 = 0.0
    # Tip positions over the screen.
    cx = x0 + 12.0 * np.sin(2 * np.pi * k / rng.uniform(70, 110) + rng.uniform(0, 6))
    cy = PHONE.screen_centre_mm[1] + 24.0 * np.sin(2 * np.pi * k / rng.uniform(90, 140) + rng.uniform(0, 6))
    if motion == "tap":
        phase = (k % 24) / 24.0
        z = 4.0 + 16.0 * np.clip(np.abs(np.cos(np.pi * phase)) * 1.3 - 0.3, 0.0, None)
        # One target per tap; the finger moves on to the next while it is lifted.
        hold = k // 24 + np.clip((phase - 0.7) / 0.3, 0.0, 1.0)
        hold = np.floor(hold) + 0.5 - 0.5 * np.cos(np.pi * (hold - np.floor(hold)))
        cx = x0 + 12.0 * np.sin(1.7 * hold)
        cy = PHONE.screen_centre_mm[1] + 22.0 * np.cos(1.1 * hold)
    elif motion == "hover":
        z = 18.0 + 8.0 * np.sin(2 * np.pi * k / 80.0)
    elif motion == "drag":
        z = np.full(n_frames, 4.0)
    else:
        raise ValueError(f"motion must be tap, hover or drag, got {motion!r}")
    yaw = yaw0 + _smooth(rng, n_frames, np.radians(8), 60)
    pitch = pitch0 + _smooth(rng, n_frames, np.radians(8), 50)
    roll = roll0 + _smooth(rng, n_frames, np.radians(10), 70)
    flex = np.radians(25.0) + _smooth(rng, n_frames, np.radians(8), 60)
    states = []
    for i in range(n_frames):
        axis = np.array([np.cos(pitch[i]) * np.cos(yaw[i]), np.cos(pitch[i]) * np.sin(yaw[i]), np.sin(pitch[i])])
        states.append(FingerState(np.array([cx[i], cy[i], z[i]]), axis, float(roll[i]), float(flex[i])))
    return states


# ----------------------------------------------------------------------------- drawing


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


# ----------------------------------------------------------------------------- mask noise


@dataclass(frozen=True)
class MaskNoise:
    """Corruptions that make a drawn mask look like a segmenter's output.

    Attributes
    ----------
    boundary_px : amplitude of a smooth random displacement of the boundary.
    grow_px : the mask is dilated (or eroded, if negative) by up to this many px.
    blobs : spurious blobs added away from the finger, per view.
    holes : small holes punched inside the finger, per view.
    failures : probability, per frame and view, of a gross segmentation failure at the
        distal phalanx (:func:`gross_failure`): the outliers that quality flags are for.
    """

    boundary_px: float = 1.5
    grow_px: int = 2
    blobs: int = 1
    holes: int = 1
    failures: float = 0.0


def corrupt_mask(mask: np.ndarray, noise: MaskNoise, rng) -> np.ndarray:
    """Apply :class:`MaskNoise` to a boolean mask."""
    h, w = mask.shape
    m = mask.astype(np.uint8) * 255
    if noise.boundary_px > 0:
        field = rng.normal(0, 1, (2, 8, 8)).astype(np.float32)
        dx = cv2.resize(field[0], (w, h), interpolation=cv2.INTER_CUBIC) * noise.boundary_px
        dy = cv2.resize(field[1], (w, h), interpolation=cv2.INTER_CUBIC) * noise.boundary_px
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        m = cv2.remap(m, gx + dx, gy + dy, cv2.INTER_LINEAR)
    g = int(rng.integers(-noise.grow_px, noise.grow_px + 1)) if noise.grow_px else 0
    if g:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * abs(g) + 1, 2 * abs(g) + 1))
        m = cv2.dilate(m, k) if g > 0 else cv2.erode(m, k)
    m = m > 127
    ys, xs = np.nonzero(m)
    for _ in range(noise.holes if len(xs) else 0):
        i = rng.integers(len(xs))
        cv2.circle(m.view(np.uint8), (int(xs[i]), int(ys[i])), int(rng.integers(1, 3)), 0, -1)
    for _ in range(noise.blobs):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        if len(xs) and np.hypot(xs.mean() - c[0], ys.mean() - c[1]) < 40:
            continue  # keep blobs apart from the finger, as a segmenter's false positives are
        axes = (int(rng.integers(2, 6)), int(rng.integers(2, 5)))
        cv2.ellipse(m.view(np.uint8), c, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    return m


def gross_failure(mask: np.ndarray, distal: np.ndarray, rng) -> np.ndarray:
    """Spoil the distal phalanx of ``mask``, as a segmenter's gross failure does.

    Either a bite is taken out of the distal phalanx ``distal`` (glare, a shadow) or a disc
    of false skin is merged onto it (a neighbouring finger), each of about its size.
    """
    ys, xs = np.nonzero(distal)
    if not len(xs):
        return mask
    r = int(round(rng.uniform(0.6, 1.0) * np.sqrt(len(xs) / np.pi)))
    m = mask.astype(np.uint8)
    if rng.random() < 0.5:
        i = rng.integers(len(xs))
        cv2.circle(m, (int(xs[i]), int(ys[i])), r, 0, -1)
    else:
        edge = distal & ~cv2.erode(distal.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        ey, ex = np.nonzero(edge)
        i = rng.integers(len(ex))
        out = np.array([ex[i] - xs.mean(), ey[i] - ys.mean()])
        c = np.array([ex[i], ey[i]]) + out / max(np.linalg.norm(out), 1e-9) * 0.7 * r
        cv2.circle(m, (int(c[0]), int(c[1])), r, 1, -1)
    return m.astype(bool)


# ----------------------------------------------------------------------------- sessions


@dataclass(frozen=True)
class SessionTruth:
    """Ground truth of a synthetic session (also saved as ``truth.npz``).

    ``present[i]`` is False for the "no finger" frames; their poses are NaN.
    """

    path: Path
    stems: tuple[str, ...]
    hand: str
    digit: str
    rotation: np.ndarray  # (N, 3, 3) mesh → phone
    translation: np.ndarray  # (N, 3) mm
    tip: np.ndarray  # (N, 3) mm, phone frame
    tip_2d: np.ndarray  # (N, 2, 2) px, views (rear, top)
    present: np.ndarray  # (N,) bool
    distal_mask: np.ndarray = field(repr=False)  # (N, 2, H, W) bool


def truth_prep(truth: SessionTruth, i: int, rig: Rig, mesh: Mesh, on_vertex: bool = False):
    """Return what a perfect front end would find on frame ``i``: a :class:`~autolabel.targets.FramePrep`.

    The true distal-phalanx masks as the refined masks, the projected tip vertex as each
    view's 2D tip (``on_vertex`` marks it as such for the fit), the phalanx's image direction
    from the mask's principal axis, θ from the true tip's depth. It isolates the fitter from
    the tip detector in tests and benchmarks.
    """
    from .targets import FramePrep
    from .tips import default_theta, principal_axis

    stem = truth.stems[i]
    if not truth.present[i]:
        return FramePrep(stem, reason="no finger", label="no_finger")
    prep = FramePrep(stem, label=truth.digit)
    reference = rig.phone.screen_centre_mm
    for j, v in enumerate(VIEWS):
        m, tip = truth.distal_mask[i, j], truth.tip_2d[i, j]
        c, a = principal_axis(m)
        prep.tips[j], prep.axes[j] = tip, a if a @ (tip - c) >= 0 else -a
        prep.theta[j] = default_theta(rig[v], mesh.length_mm, tip_mm=truth.tip[i], reference_mm=reference)
        prep.on_vertex[j] = on_vertex
        prep.refined.append(m)
    return prep


def make_session(
    out_dir: str | os.PathLike,
    hand: str = "right",
    digit: str = "index",
    motion: str = "tap",
    n_frames: int = 48,
    noise: MaskNoise | None = None,
    seed: int = 0,
    rgb: bool = True,
    no_finger_frames: int = 0,
    mesh: Mesh | None = None,
    view_size: int = 256,
) -> SessionTruth:
    """Write a synthetic session folder (DESIGN.md's input contract) and return its truth.

    Writes ``rig.json``, ``session.json``, ``masks/{rear,top}/NNNNNN.png`` (the whole visible
    finger, optionally corrupted by ``noise``), ``views/{rear,top}/NNNNNN.png`` when ``rgb``,
    and ``truth.npz``. The first ``no_finger_frames`` frames show no finger.
    """
    out = Path(out_dir)
    rig = paper_rig(view_size)
    mesh = mesh if mesh is not None else builtin(digit)
    rng = np.random.default_rng(seed + 1000)
    states = trajectory(hand, digit, motion, n_frames, seed)
    views = VIEWS
    for sub in ("masks", "views") if rgb else ("masks",):
        for v in views:
            (out / sub / v).mkdir(parents=True, exist_ok=True)
    save_rig(rig, out / "rig.json")
    stems = tuple(f"{i:06d}" for i in range(no_finger_frames + n_frames))
    (out / "session.json").write_text(json.dumps({
        "hand": hand, "digit": digit, "fps": FPS, "synthetic": True, "motion": motion,
        "no_finger_frames": list(stems[:no_finger_frames]),
    }, indent=1))
    bgs = {v: background(rig[v], seed=7 + i) for i, v in enumerate(views)}
    n = len(stems)
    h, w = rig["rear"].image_size[1], rig["rear"].image_size[0]
    rot = np.full((n, 3, 3), np.nan)
    trans = np.full((n, 3), np.nan)
    tip = np.full((n, 3), np.nan)
    tip_2d = np.full((n, 2, 2), np.nan)
    distal = np.zeros((n, 2, h, w), bool)
    present = np.zeros(n, bool)
    for i, stem in enumerate(stems):
        if i < no_finger_frames:
            parts, R, t = [], np.eye(3), np.zeros(3)
        else:
            st = states[i - no_finger_frames]
            R, t = pose_from_state(mesh, st)
            parts = finger_parts(mesh, digit, st.flexion)
            rot[i], trans[i], tip[i], present[i] = R, t, R @ mesh.tip + t, True
        for j, v in enumerate(views):
            cam = rig[v]
            full = draw_mask(cam, parts, R, t) if parts else np.zeros((h, w), bool)
            if parts:
                distal[i, j] = draw_mask(cam, parts[:1], R, t)
                tip_2d[i, j] = project_cv(cam, tip[i][None])[0][0]
            shown = corrupt_mask(full, noise, rng) if noise is not None else full
            if noise is not None and noise.failures > 0 and parts and rng.random() < noise.failures:
                shown = gross_failure(shown, distal[i, j], rng)
            write_png(out / "masks" / v / f"{stem}.png", shown.astype(np.uint8) * 255)
            if rgb:
                view = draw_rgb(cam, parts, R, t, bgs[v], rng) if parts else bgs[v]
                write_png(out / "views" / v / f"{stem}.png", view)
    np.savez_compressed(
        out / "truth.npz", stems=np.array(stems), rotation=rot, translation=trans, tip=tip,
        tip_2d=tip_2d, present=present, distal_mask=distal, hand=hand, digit=digit,
    )
    return SessionTruth(out, stems, hand, digit, rot, trans, tip, tip_2d, present, distal)


def load_truth(session_dir: str | os.PathLike) -> SessionTruth:
    """Read ``truth.npz`` written by :func:`make_session`."""
    p = Path(session_dir)
    z = np.load(p / "truth.npz", allow_pickle=False)
    return SessionTruth(
        p, tuple(str(s) for s in z["stems"]), str(z["hand"]), str(z["digit"]), z["rotation"],
        z["translation"], z["tip"], z["tip_2d"], z["present"], z["distal_mask"],
    )


# ----------------------------------------------------------------------------- calibration views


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
    from .calibrate import BoardSpec, ScreenMarkers, board_image, screen_marker_image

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
