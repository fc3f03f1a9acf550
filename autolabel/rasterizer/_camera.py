"""Pinhole cameras with OpenCV's distortion model, in JAX.

Convention (stated once, see DESIGN.md): ``X_cam = R @ X_world + t``; a camera-frame point
is divided by its depth ``z``, distorted with OpenCV's ``(k1, k2, p1, p2, k3)`` and mapped
by ``K`` to pixels. Pixel ``(0, 0)`` is the centre of the top-left pixel; ``u`` grows to the
right, ``v`` downward. World units are millimetres.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = ["Z_NEAR_MM", "Camera", "distort", "project", "world_to_camera"]

#: Depths below this (mm) are clamped before the perspective divide, so that a point on or
#: behind the camera plane projects to a large but finite pixel position.
Z_NEAR_MM = 1e-3


class Camera(eqx.Module):
    """One calibrated view: intrinsics ``K``, distortion ``dist`` and extrinsics ``R, t``.

    A pytree, so a stack of cameras (leading axis) vmaps like any array. ``image_size`` is
    static: ``(width, height)`` in pixels.
    """

    K: Float[Array, "3 3"]
    dist: Float[Array, " 5"]
    R: Float[Array, "3 3"]
    t: Float[Array, " 3"]
    image_size: tuple[int, int] = eqx.field(static=True)

    def __init__(self, K, dist, R, t, image_size):
        self.K = jnp.asarray(K)
        d = jnp.zeros(5, self.K.dtype) if dist is None else jnp.asarray(dist, self.K.dtype)
        if d.shape[-1] < 5:  # OpenCV allows (k1, k2, p1, p2): k3 = 0
            d = jnp.concatenate([d, jnp.zeros(d.shape[:-1] + (5 - d.shape[-1],), d.dtype)], -1)
        self.dist = d
        self.R = jnp.asarray(R)
        self.t = jnp.asarray(t)
        self.image_size = (int(image_size[0]), int(image_size[1]))

    @property
    def center_mm(self) -> Float[Array, " 3"]:
        """The optical centre in world coordinates, ``-R^T t``."""
        return -jnp.einsum("...ji,...j->...i", self.R, self.t)


def world_to_camera(camera: Camera, points: Float[Array, "*n 3"]) -> Float[Array, "*n 3"]:
    """Map world (phone-frame) points to the camera frame: ``R @ X + t``."""
    return points @ camera.R.T + camera.t


def distort(dist: Float[Array, " 5"], xy: Float[Array, "*n 2"]) -> Float[Array, "*n 2"]:
    """Apply OpenCV's radial-tangential distortion to normalised image coordinates."""
    k1, k2, p1, p2, k3 = (dist[i] for i in range(5))
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return jnp.stack([xd, yd], axis=-1)


def project(
    camera: Camera, points: Float[Array, "*n 3"]
) -> tuple[Float[Array, "*n 2"], Float[Array, "*n"]]:
    """Project world points to pixels.

    Returns ``(uv, depth)``: pixel coordinates ``(*n, 2)`` and camera-frame depth ``(*n,)``
    in mm. Depths below :data:`Z_NEAR_MM` are clamped for the divide (values and
    derivatives stay finite); callers decide what to do with such points from ``depth``.
    Agrees with ``cv2.projectPoints`` for points in front of the camera.
    """
    pc = world_to_camera(camera, points)
    z = pc[..., 2]
    z_safe = jnp.where(z > Z_NEAR_MM, z, Z_NEAR_MM)
    xy = pc[..., :2] / z_safe[..., None]
    xd = distort(camera.dist, xy)
    K = camera.K
    u = K[0, 0] * xd[..., 0] + K[0, 1] * xd[..., 1] + K[0, 2]
    v = K[1, 1] * xd[..., 1] + K[1, 2]
    return jnp.stack([u, v], axis=-1), z
