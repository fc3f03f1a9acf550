"""SO(3) in rotation vectors, and rigid poses.

Conventions, stated once: a rotation vector ``w`` (radians) is ``angle · axis``;
``so3_exp(w)`` is the rotation matrix ``exp([w]×)`` and ``so3_log`` its inverse, with the
angle in ``[0, π]``. Both are finite and differentiable at zero rotation (Taylor branches
selected with the double-``where`` trick, so no NaN reaches a gradient). A :class:`Pose`
maps mesh-frame points to the phone frame, ``X = R(w) x + t``.

Poses compose as rigid motions (SE(3)). Their tangent coordinates, used by
:meth:`Pose.exp`, :meth:`Pose.log` and :meth:`Pose.retract`, are the *decoupled*
``(ω, t)`` of SO(3) × R³ rather than SE(3)'s twist: rotation and translation stay separate
unknowns, in radians and millimetres, which is how the fit wants them.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = ["Pose", "hat", "matrix_to_quaternion", "so3_exp", "so3_log"]

_SMALL = 1e-6  # squared angle below which the Taylor series is used


def hat(w: Float[Array, "*b 3"]) -> Float[Array, "*b 3 3"]:
    """Return the skew matrix ``[w]×`` such that ``[w]× v = w × v``."""
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def so3_exp(w: Float[Array, "*b 3"]) -> Float[Array, "*b 3 3"]:
    """Rotation matrices of rotation vectors: Rodrigues' ``I + A [w]× + B [w]×²``, series near 0."""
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
    """Convert rotation matrices to unit quaternions ``(w, x, y, z)`` with ``w >= 0``, by Shepperd's branch choice."""
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    r21, r12, r02, r20, r10, r01 = R[..., 2, 1], R[..., 1, 2], R[..., 0, 2], R[..., 2, 0], R[..., 1, 0], R[..., 0, 1]
    cands = jnp.stack(
        [
            jnp.stack([1 + tr, r21 - r12, r02 - r20, r10 - r01], -1),
            jnp.stack([r21 - r12, 1 + m00 - m11 - m22, r01 + r10, r02 + r20], -1),
            jnp.stack([r02 - r20, r01 + r10, 1 - m00 + m11 - m22, r12 + r21], -1),
            jnp.stack([r10 - r01, r02 + r20, r12 + r21, 1 - m00 - m11 + m22], -1),
        ],
        -2,
    )
    # The candidate with the largest diagonal term has the best-conditioned normalisation.
    best = jnp.argmax(jnp.stack([tr, m00, m11, m22], -1), axis=-1)
    q = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return q * jnp.where(q[..., :1] < 0, -1.0, 1.0)


def so3_log(R: Float[Array, "*b 3 3"]) -> Float[Array, "*b 3"]:
    """Rotation vectors of rotation matrices, angle in ``[0, π]``; stable at zero and near π."""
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
    """A rigid transform, mesh frame → phone frame: ``X = so3_exp(rotvec) @ x + translation``.

    Fields may carry leading batch axes ``*b``; every method broadcasts over them.

    Examples
    --------
    >>> a = Pose(jnp.array([0.0, 0.0, jnp.pi / 2]), jnp.array([1.0, 0.0, 0.0]))
    >>> a.apply(jnp.array([1.0, 0.0, 0.0])).round(6).tolist()
    [1.0, 1.0, 0.0]
    >>> (a @ a.inverse()).apply(jnp.array([2.0, 3.0, 4.0])).round(5).tolist()
    [2.0, 3.0, 4.0]
    """

    rotvec: Float[Array, "*b 3"]
    translation: Float[Array, "*b 3"]

    @staticmethod
    def identity() -> Pose:
        """Return the identity pose (float32)."""
        return Pose(jnp.zeros(3, jnp.float32), jnp.zeros(3, jnp.float32))

    @staticmethod
    def from_matrix(R: Float[Array, "*b 3 3"], t: Float[Array, "*b 3"]) -> Pose:
        """Build the pose of rotation matrices ``R`` and translations ``t`` (mm)."""
        return Pose(so3_log(jnp.asarray(R)), jnp.asarray(t))

    @staticmethod
    def exp(tangent: Float[Array, "*b 6"]) -> Pose:
        """Build the pose of tangent coordinates ``(ω, t)``: rotation ``so3_exp(ω)``, translation ``t``."""
        return Pose(tangent[..., :3], tangent[..., 3:])

    def log(self) -> Float[Array, "*b 6"]:
        """Tangent coordinates ``(ω, t)``, the inverse of :meth:`exp`."""
        return jnp.concatenate([self.rotvec, self.translation], axis=-1)

    @property
    def rotation(self) -> Float[Array, "*b 3 3"]:
        """The rotation matrices ``(*b, 3, 3)``."""
        return so3_exp(self.rotvec)

    def apply(self, points: Float[Array, "*n 3"]) -> Float[Array, "*bn 3"]:
        """Map mesh-frame points into the phone frame.

        A point ``(3,)`` gives ``(*b, 3)``; a cloud ``(N, 3)`` gives ``(*b, N, 3)``: every
        pose of a batch maps the whole cloud.
        """
        R = self.rotation
        if points.ndim == 1:
            return jnp.einsum("...ij,j->...i", R, points) + self.translation
        return points @ jnp.swapaxes(R, -1, -2) + self.translation[..., None, :]

    def compose(self, other: Pose) -> Pose:
        """``self ∘ other``: first ``other``, then ``self`` (also written ``self @ other``)."""
        R = self.rotation
        t = jnp.einsum("...ij,...j->...i", R, other.translation) + self.translation
        return Pose(so3_log(R @ other.rotation), t)

    def __matmul__(self, other: Pose) -> Pose:
        """:meth:`compose`."""
        return self.compose(other)

    def inverse(self) -> Pose:
        """Return the inverse transform, phone frame → mesh frame."""
        Rt = jnp.swapaxes(self.rotation, -1, -2)
        return Pose(-self.rotvec, -jnp.einsum("...ij,...j->...i", Rt, self.translation))

    def retract(self, delta: Float[Array, " 6"], pivot: Float[Array, " 3"] | None = None) -> Pose:
        """Return the pose moved by a tangent ``delta = (dω, dt)``.

        The rotation increment acts in the mesh frame about ``pivot`` (a mesh-frame point,
        default the origin), so that rotating leaves the pivot in place and translation and
        rotation stay decoupled; ``dt`` is a phone-frame translation of the pivot, in mm.
        """
        R0 = self.rotation
        R = R0 @ so3_exp(delta[:3])
        if pivot is None:
            t = self.translation + delta[3:]
        else:
            # Keep the pivot's image fixed under dω:  R p + t' = R0 p + t0 + dt.
            t = self.translation + delta[3:] + (R0 - R) @ pivot
        return Pose(so3_log(R), t)
