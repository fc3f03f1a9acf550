"""Shared fixtures for the rasterizer tests: a phalanx mesh, a calibrated test camera, poses.

Ground truth in these tests never comes from the code under test: projections are checked
against ``cv2.projectPoints``, rotations against ``cv2.Rodrigues``, silhouettes against an
OpenCV polygon-fill rasterizer (see ``test_silhouette.py``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import jax
import numpy as np
import pytest

# Persistent XLA compilation cache (repo-root .jax_cache/, git-ignored): the rasterizer tests
# are dominated by compiling jitted Jacobians (2–3 s each on 2 cores); a warm cache cuts a
# rerun to well under half. Set JAX_COMPILATION_CACHE_DIR to use another place, or "" to
# switch it off.
_cache = os.environ.get("JAX_COMPILATION_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".jax_cache"))
if _cache:
    jax.config.update("jax_compilation_cache_dir", _cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)

#: Test camera: 256² view, ~2.5 px/mm at the 150 mm working distance of the mirror views.
IMAGE_SIZE = (256, 256)
FOCAL_PX = 375.0
DISTANCE_MM = 150.0
#: Moderate OpenCV distortion (k1, k2, p1, p2, k3), all non-zero.
DIST = np.array([-0.12, 0.03, 1.5e-3, -1.0e-3, 0.004])
#: Where the camera looks: a fingertip hovering above the screen (phone frame, mm).
TARGET_MM = np.array([5.0, -30.0, 20.0])


@dataclass(frozen=True)
class PhalanxMesh:
    vertices: np.ndarray  # (V, 3) float32, mm, mesh frame (+x toward the tip)
    faces: np.ndarray  # (F, 3) int32
    tip_index: int
    name: str

    @property
    def center(self) -> np.ndarray:
        """Bounding-box centre in the mesh frame."""
        return 0.5 * (self.vertices.min(0) + self.vertices.max(0))

    @property
    def length(self) -> float:
        return float(np.ptp(self.vertices[:, 0]))


def load_test_mesh() -> PhalanxMesh:
    """Load the built-in index phalanx."""
    from autolabel.meshes import builtin

    m = builtin("index")
    return PhalanxMesh(np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int32), int(m.tip_index),
                       "builtin:index")


def look_at(eye, target, up=(0.0, 0.0, 1.0)):
    """OpenCV extrinsics ``(R, t)`` of a camera at ``eye`` looking at ``target``.

    The image's ``+v`` (down) axis leans toward ``up``: these test cameras see the world
    upside down, which exercises nothing special but keeps the tests' measured figures.
    """
    from autolabel.synth import look_at as synth_look_at

    return synth_look_at(eye, target, down_hint=up)


def frame_with_axis(axis, roll=0.0):
    """Return a rotation matrix whose first column (the mesh +x axis) is ``axis``, rolled by ``roll``."""
    a = np.asarray(axis, float)
    a /= np.linalg.norm(a)
    helper = np.array([0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    b = np.cross(helper, a)
    b /= np.linalg.norm(b)
    c = np.cross(a, b)
    b, c = np.cos(roll) * b + np.sin(roll) * c, -np.sin(roll) * b + np.cos(roll) * c
    return np.stack([a, b, c], axis=1)


@dataclass(frozen=True)
class CameraSpec:
    """Plain-numpy camera parameters (for OpenCV) alongside the code under test."""

    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    image_size: tuple[int, int]

    @property
    def rvec(self) -> np.ndarray:
        return cv2.Rodrigues(self.R)[0].ravel()

    @property
    def eye(self) -> np.ndarray:
        return -self.R.T @ self.t

    def camera(self, dtype=np.float32):
        from autolabel.rasterizer import Camera

        return Camera(
            self.K.astype(dtype), self.dist.astype(dtype), self.R.astype(dtype),
            self.t.astype(dtype), self.image_size,
        )

    def project_cv(self, points) -> np.ndarray:
        uv, _ = cv2.projectPoints(
            np.asarray(points, np.float64).reshape(-1, 1, 3), self.rvec, self.t, self.K, self.dist
        )
        return uv.reshape(-1, 2)


def make_spec(eye, target=TARGET_MM, focal=FOCAL_PX, dist=DIST, up=(0.0, 0.0, 1.0)) -> CameraSpec:
    R, t = look_at(eye, target, up)
    w, h = IMAGE_SIZE
    K = np.array([[focal, 0.0, (w - 1) / 2.0], [0.0, focal * 1.01, (h - 1) / 2.0 + 3.0], [0, 0, 1.0]])
    return CameraSpec(K, np.asarray(dist, float), R, t, IMAGE_SIZE)


#: A generic viewing direction (not axis-aligned), DISTANCE_MM from the target.
_EYE_DIR = np.array([0.35, -0.55, 0.76])
EYE_MM = TARGET_MM + DISTANCE_MM * _EYE_DIR / np.linalg.norm(_EYE_DIR)


@pytest.fixture(scope="session")
def mesh() -> PhalanxMesh:
    return load_test_mesh()


@pytest.fixture(scope="session")
def cam_spec() -> CameraSpec:
    return make_spec(EYE_MM)


@pytest.fixture(scope="session")
def camera(cam_spec):
    return cam_spec.camera()


def pose_matrices(mesh: PhalanxMesh, spec: CameraSpec) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Named mesh→phone rotations and translations that put the mesh centre on the target.

    ``end_on``: the phalanx axis along the line of sight, tip toward the camera;
    ``end_away``: tip away from the camera; ``sideways``: axis across the line of sight;
    ``oblique``: 40° from the line of sight.
    """
    view = TARGET_MM - spec.eye
    view /= np.linalg.norm(view)
    across = np.cross(view, [0.0, 0.0, 1.0])
    across /= np.linalg.norm(across)
    oblique = np.cos(np.radians(40)) * -view + np.sin(np.radians(40)) * across
    out = {}
    for name, axis, roll in [
        ("end_on", -view, 0.3), ("end_away", view, 1.1), ("sideways", across, 0.4),
        ("oblique", oblique, -0.7),
    ]:
        R = frame_with_axis(axis, roll)
        out[name] = (R, TARGET_MM - R @ mesh.center.astype(float))
    return out


@pytest.fixture(scope="session")
def poses(mesh, cam_spec):
    return pose_matrices(mesh, cam_spec)
