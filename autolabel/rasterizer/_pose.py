"""SO(3) and 6-DoF poses as rotation vectors plus translations.

Convention: a rotation vector ``w`` (radians) is ``angle * axis``; ``so3_exp(w)`` is the
rotation matrix ``exp([w]_x)``. A :class:`Pose` maps mesh-frame points to the phone frame,
``X = R(w) @ x + t``. Both maps are finite and differentiable at zero rotation (Taylor
branches selected with the double-``where`` trick, so no NaN reaches a gradient).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

_SMALL = 1e-6  # squared angle below which the Taylor series is used


def hat(w: Float[Array, "*b 3"]) -> Float[Array, "*b 3 3"]:
    """The skew matrix ``[w]_x`` such that ``[w]_x v = w × v``."""
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def so3_exp(w: Float[Array, "*b 3"]) -> Float[Array, "*b 3 3"]:
    """Rodrigues' formula ``I + A [w] + B [w]^2`` with series near zero."""
    theta2 = jnp.sum(w * w, axis=-1)
    small = theta2 < _SMALL
    t2 = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(t2)
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / t2)
    W = hat(w)
    eye = jnp.eye(3, dtype=w.dtype)
    return eye + a[..., None, None] * W + b[..., None, None] * (W @ W)


def matrix_to_quaternion(R: Float[Array, "*b 3 3"]) -> Float[Array, "*b 4"]:
    """Unit quaternion ``(w, x, y, z)`` with ``w >= 0``, by Shepperd's branch choice."""
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cands = jnp.stack(
        [
            jnp.stack([1 + tr, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1),
            jnp.stack([R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0]], -1),
            jnp.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22, R[..., 1, 2] + R[..., 2, 1]], -1),
            jnp.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22], -1),
        ],
        -2,
    )
    # The candidate with the largest diagonal term has the best-conditioned normalisation.
    best = jnp.argmax(jnp.stack([tr, m00, m11, m22], -1), axis=-1)
    q = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return q * jnp.where(q[..., :1] < 0, -1.0, 1.0)


def so3_log(R: Float[Array, "*b 3 3"]) -> Float[Array, "*b 3"]:
    """Rotation vector of ``R``, angle in ``[0, π]``; stable at zero and near π."""
    q = matrix_to_quaternion(R)
    w, v = q[..., 0], q[..., 1:]
    n2 = jnp.sum(v * v, axis=-1)
    small = n2 < _SMALL
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    # angle = 2 atan2(|v|, w); the series 2/w (1 - |v|^2 / (3 w^2)) is used near zero.
    w_safe = jnp.where(small, w, 1.0)
    scale = jnp.where(small, 2.0 / w_safe - 2.0 * n2 / (3.0 * w_safe**3), 2.0 * jnp.arctan2(n, w) / n)
    return v * scale[..., None]


class Pose(eqx.Module):
    """A rigid transform mesh frame → phone frame: ``X = so3_exp(rotvec) @ x + translation``.

    Fields may carry leading batch axes; everything broadcasts over them.
    """

    rotvec: Float[Array, "*b 3"]
    translation: Float[Array, "*b 3"]

    @staticmethod
    def identity() -> "Pose":
        return Pose(jnp.zeros(3, jnp.float32), jnp.zeros(3, jnp.float32))

    @staticmethod
    def from_matrix(R: Float[Array, "*b 3 3"], t: Float[Array, "*b 3"]) -> "Pose":
        return Pose(so3_log(jnp.asarray(R)), jnp.asarray(t))

    @property
    def rotation(self) -> Float[Array, "*b 3 3"]:
        return so3_exp(self.rotvec)

    def apply(self, points: Float[Array, "*n 3"]) -> Float[Array, "*n 3"]:
        """Map mesh-frame points ``(N, 3)`` into the phone frame."""
        return points @ jnp.swapaxes(self.rotation, -1, -2) + self.translation[..., None, :]

    def retract(self, delta: Float[Array, "6"], pivot: Float[Array, "3"] | None = None) -> "Pose":
        """The pose moved by a tangent ``delta = (dw, dt)``.

        The rotation increment acts in the mesh frame about ``pivot`` (mesh-frame point,
        default the origin), so that rotating leaves the pivot in place and translation and
        rotation stay decoupled; ``dt`` is a phone-frame translation of the pivot, in mm.
        """
        R0 = self.rotation
        R = R0 @ so3_exp(delta[:3])
        if pivot is None:
            t = self.translation + delta[3:]
        else:
            # Keep the pivot's image fixed under dw:  R p + t' = R0 p + t0 + dt.
            t = self.translation + delta[3:] + (R0 - R) @ pivot
        return Pose(so3_log(R), t)
