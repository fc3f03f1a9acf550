"""SO(3) maps and poses against OpenCV's Rodrigues and plain matrix algebra."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autolabel.rasterizer import Pose, so3_exp, so3_log
from autolabel.rasterizer._pose import hat, matrix_to_quaternion

# The three generators of so(3): d exp(w)/dw_k at w = 0.
GENERATORS = np.array([
    [[0, 0, 0], [0, 0, -1], [0, 1, 0]],
    [[0, 0, 1], [0, 0, 0], [-1, 0, 0]],
    [[0, -1, 0], [1, 0, 0], [0, 0, 0]],
], float)


def _axes(n, seed):
    a = np.random.default_rng(seed).normal(size=(n, 3))
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def test_hat_is_cross_product():
    rng = np.random.default_rng(0)
    w, v = rng.normal(size=(2, 3))
    np.testing.assert_allclose(np.asarray(hat(jnp.asarray(w))) @ v, np.cross(w, v), rtol=1e-5)


@pytest.mark.parametrize("angle", [1e-8, 1e-4, 1e-3, 0.3, 1.0, 2.0, 3.0, np.pi - 1e-3])
def test_so3_exp_matches_rodrigues(angle):
    for w in _axes(6, 1) * angle:
        R = np.asarray(so3_exp(jnp.asarray(w, jnp.float32)))
        np.testing.assert_allclose(R, cv2.Rodrigues(w)[0], atol=2e-6)


def test_so3_exp_batched():
    w = _axes(8, 2) * np.linspace(0.0, 3.0, 8)[:, None]
    R = np.asarray(so3_exp(jnp.asarray(w.reshape(2, 4, 3), jnp.float32))).reshape(8, 3, 3)
    for k in range(8):
        np.testing.assert_allclose(R[k], cv2.Rodrigues(w[k])[0], atol=2e-6)


@pytest.mark.parametrize("angle", [1e-8, 1e-6, 1e-4, 1e-3, 0.1, 1.0, 2.5, 3.0, np.pi - 1e-2, np.pi - 1e-3])
def test_so3_log_inverts_exp(angle):
    for w in _axes(8, 3) * angle:
        # float32: absolute error ~1e-7 rad, and relative 1e-5 for the tiny angles.
        w32 = jnp.asarray(w, jnp.float32)
        back = np.asarray(so3_log(so3_exp(w32)))
        np.testing.assert_allclose(back, np.asarray(w32), rtol=1e-5, atol=2e-6 * max(angle, 1e-3))
        # ... and the log of OpenCV's matrix, which the code did not produce.
        back_cv = np.asarray(so3_log(jnp.asarray(cv2.Rodrigues(w)[0], jnp.float32)))
        np.testing.assert_allclose(back_cv, w, rtol=1e-5, atol=2e-6 * max(angle, 1e-3))


def test_so3_log_float64_near_pi_and_zero():
    with jax.enable_x64(True):
        for angle in [1e-8, 1e-4, np.pi - 1e-3, np.pi - 1e-6]:
            for w in _axes(5, 4) * angle:
                back = np.asarray(so3_log(jnp.asarray(cv2.Rodrigues(w)[0], jnp.float64)))
                np.testing.assert_allclose(back, w, rtol=1e-9, atol=1e-12)


def test_so3_log_at_pi_has_angle_pi():
    for axis in _axes(4, 5):
        R = cv2.Rodrigues(axis * np.pi)[0]
        w = np.asarray(so3_log(jnp.asarray(R, jnp.float32)))
        assert abs(np.linalg.norm(w) - np.pi) < 1e-5
        np.testing.assert_allclose(cv2.Rodrigues(w.astype(float))[0], R, atol=1e-5)


def test_matrix_to_quaternion_matches_rotation():
    for w in _axes(6, 6) * np.array([0.0, 0.5, 1.5, 2.5, 3.1, np.pi])[:, None]:
        q = np.asarray(matrix_to_quaternion(jnp.asarray(cv2.Rodrigues(w)[0], jnp.float32)))
        angle = np.linalg.norm(w)
        axis = w / angle if angle else np.array([1.0, 0, 0])
        ref = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])
        assert q[0] >= 0
        np.testing.assert_allclose(min(np.abs(q - ref).max(), np.abs(q + ref).max()), 0, atol=1e-6)


def test_gradients_finite_at_zero_rotation():
    zero = jnp.zeros(3, jnp.float32)
    J = np.asarray(jax.jit(jax.jacfwd(so3_exp))(zero))  # (3, 3, 3): d R_ij / d w_k
    np.testing.assert_allclose(np.moveaxis(J, -1, 0), GENERATORS, atol=1e-7)
    Jr = np.asarray(jax.jit(jax.jacrev(so3_exp))(zero))
    np.testing.assert_allclose(Jr, J, atol=1e-7)
    # log ∘ exp is the identity: its Jacobian at 0 is I, in both modes.
    def roundtrip(w):
        return so3_log(so3_exp(w))

    np.testing.assert_allclose(np.asarray(jax.jit(jax.jacfwd(roundtrip))(zero)), np.eye(3), atol=1e-6)
    np.testing.assert_allclose(np.asarray(jax.jit(jax.jacrev(roundtrip))(zero)), np.eye(3), atol=1e-6)
    g = jax.jit(jax.grad(lambda w: jnp.sum(so3_exp(w) * jnp.arange(9.0).reshape(3, 3))))(zero)
    assert np.all(np.isfinite(np.asarray(g)))
    g = jax.jit(jax.grad(lambda w: jnp.sum(so3_log(so3_exp(w)) ** 2)))(zero)
    np.testing.assert_allclose(np.asarray(g), 0.0, atol=1e-7)
    # The log's own derivative at R = I: d log(I + ε G_k) / dε = e_k.
    Jlog = jax.jit(jax.jacfwd(so3_log))(jnp.eye(3, dtype=jnp.float32))  # (3, 3, 3)
    Jlog = np.asarray(Jlog)
    assert np.all(np.isfinite(Jlog))
    for k in range(3):
        np.testing.assert_allclose(np.einsum("aij,ij->a", Jlog, GENERATORS[k]), np.eye(3)[k], atol=1e-6)


def test_jacobian_near_zero_matches_finite_differences():
    # Across the Taylor/closed-form switch (θ² = 1e-6) the Jacobian is continuous.
    jac, exp = jax.jit(jax.jacfwd(so3_exp)), jax.jit(so3_exp)
    with jax.enable_x64(True):
        for angle in [1e-5, 9.9e-4, 1.01e-3, 0.2]:
            w = jnp.asarray(_axes(1, 7)[0] * angle)
            J = np.asarray(jac(w))
            h = 1e-7
            fd = np.stack([(np.asarray(exp(w + h * e)) - np.asarray(exp(w - h * e))) / (2 * h) for e in np.eye(3)], -1)
            np.testing.assert_allclose(J, fd, atol=1e-7)


def test_pose_apply_is_R_x_plus_t():
    rng = np.random.default_rng(8)
    w, t = rng.normal(size=3), rng.normal(size=3) * 20
    x = rng.normal(size=(11, 3)) * 10
    pose = Pose(jnp.asarray(w, jnp.float32), jnp.asarray(t, jnp.float32))
    ref = x @ cv2.Rodrigues(w)[0].T + t
    np.testing.assert_allclose(np.asarray(pose.apply(jnp.asarray(x, jnp.float32))), ref, atol=1e-4)
    np.testing.assert_allclose(np.asarray(pose.rotation), cv2.Rodrigues(w)[0], atol=1e-6)


def test_pose_apply_batched_poses():
    rng = np.random.default_rng(9)
    w, t = rng.normal(size=(4, 3)), rng.normal(size=(4, 3)) * 20
    x = rng.normal(size=(5, 3)) * 10
    out = np.asarray(Pose(jnp.asarray(w, jnp.float32), jnp.asarray(t, jnp.float32)).apply(jnp.asarray(x, jnp.float32)))
    assert out.shape == (4, 5, 3)
    for k in range(4):
        np.testing.assert_allclose(out[k], x @ cv2.Rodrigues(w[k])[0].T + t[k], atol=1e-4)


def test_from_matrix_roundtrip():
    rng = np.random.default_rng(10)
    R, t = cv2.Rodrigues(rng.normal(size=3))[0], rng.normal(size=3)
    p = Pose.from_matrix(jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32))
    np.testing.assert_allclose(np.asarray(p.rotation), R, atol=1e-6)
    np.testing.assert_allclose(np.asarray(p.translation), t, atol=1e-6)
    ident = Pose.identity()
    np.testing.assert_allclose(np.asarray(ident.apply(jnp.ones((2, 3)))), 1.0)


def test_retract_with_pivot_keeps_pivot_fixed():
    rng = np.random.default_rng(11)
    pose = Pose(jnp.asarray(rng.normal(size=3), jnp.float32), jnp.asarray(rng.normal(size=3) * 30, jnp.float32))
    pivot = jnp.asarray([22.0, 0.5, -1.0], jnp.float32)  # e.g. the fingertip
    for dw in [np.array([0.2, -0.1, 0.3]), np.array([0.0, 0.0, 1.5]), np.array([1e-6, 0, 0])]:
        delta = jnp.asarray(np.concatenate([dw, np.zeros(3)]), jnp.float32)
        moved = pose.retract(delta, pivot)
        np.testing.assert_allclose(
            np.asarray(moved.apply(pivot[None])[0]), np.asarray(pose.apply(pivot[None])[0]), atol=1e-4
        )
        # The rotation increment acts in the mesh frame: R' = R0 exp(dw).
        np.testing.assert_allclose(
            np.asarray(moved.rotation), np.asarray(pose.rotation) @ cv2.Rodrigues(dw)[0], atol=2e-6)
        # Without the pivot the origin stays fixed instead, and the pivot moves.
        plain = pose.retract(delta)
        np.testing.assert_allclose(np.asarray(plain.translation), np.asarray(pose.translation), atol=1e-6)
    # A translation delta moves the pivot by exactly dt in the phone frame.
    dt = np.array([1.0, -2.0, 0.5])
    moved = pose.retract(jnp.asarray(np.concatenate([[0.3, 0.1, 0], dt]), jnp.float32), pivot)
    np.testing.assert_allclose(
        np.asarray(moved.apply(pivot[None])[0]), np.asarray(pose.apply(pivot[None])[0]) + dt, atol=1e-4)


def test_retract_zero_is_identity_and_differentiable():
    pose = Pose(jnp.asarray([0.4, -0.2, 1.0], jnp.float32), jnp.asarray([3.0, 4.0, 5.0], jnp.float32))
    pivot = jnp.asarray([20.0, 0.0, 0.0], jnp.float32)
    same = pose.retract(jnp.zeros(6, jnp.float32), pivot)
    np.testing.assert_allclose(np.asarray(same.rotvec), np.asarray(pose.rotvec), atol=1e-6)
    np.testing.assert_allclose(np.asarray(same.translation), np.asarray(pose.translation), atol=1e-5)
    x = jnp.asarray(np.random.default_rng(12).normal(size=(9, 3)) * 10, jnp.float32)
    J = np.asarray(jax.jit(jax.jacfwd(lambda d: pose.retract(d, pivot).apply(x)))(jnp.zeros(6, jnp.float32)))
    assert np.all(np.isfinite(J))
    # d/d(dt) is the identity for every point; d/d(dw) at the pivot is zero.
    np.testing.assert_allclose(J[..., 3:], np.broadcast_to(np.eye(3), (9, 3, 3)), atol=1e-5)
    Jp = np.asarray(jax.jit(jax.jacfwd(lambda d: pose.retract(d, pivot).apply(pivot[None])))(jnp.zeros(6, jnp.float32)))
    np.testing.assert_allclose(Jp[0, :, :3], 0.0, atol=1e-4)


def _random_pose(rng):
    return Pose(jnp.asarray(rng.normal(size=3), jnp.float32), jnp.asarray(rng.normal(size=3) * 20, jnp.float32))


def _matrix(pose):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cv2.Rodrigues(np.asarray(pose.rotvec, np.float64))[0], np.asarray(pose.translation)
    return T


def test_apply_takes_one_point_or_a_cloud():
    rng = np.random.default_rng(13)
    pose = _random_pose(rng)
    x = jnp.asarray(rng.normal(size=3) * 10, jnp.float32)
    one = pose.apply(x)
    assert one.shape == (3,)
    np.testing.assert_allclose(np.asarray(one), np.asarray(pose.apply(x[None]))[0], atol=1e-5)
    np.testing.assert_allclose(np.asarray(one), _matrix(pose)[:3] @ np.append(np.asarray(x, np.float64), 1), atol=1e-3)
    batched = Pose(jnp.stack([pose.rotvec, -pose.rotvec]), jnp.stack([pose.translation, 0 * pose.translation]))
    assert batched.apply(x).shape == (2, 3)  # a point through a batch of poses


def test_compose_inverse_and_matmul_are_rigid_motions():
    rng = np.random.default_rng(14)
    a, b = _random_pose(rng), _random_pose(rng)
    ab = a @ b
    np.testing.assert_allclose(_matrix(ab), _matrix(a) @ _matrix(b), atol=2e-4)
    np.testing.assert_allclose(_matrix(a.inverse()), np.linalg.inv(_matrix(a)), atol=2e-4)
    x = jnp.asarray(rng.normal(size=(4, 3)) * 10, jnp.float32)
    np.testing.assert_allclose(np.asarray(ab.apply(x)), np.asarray(a.apply(b.apply(x))), atol=1e-3)
    np.testing.assert_allclose(np.asarray((a.inverse() @ a).apply(x)), np.asarray(x), atol=1e-3)


def test_exp_and_log_are_inverse_charts():
    rng = np.random.default_rng(15)
    v = jnp.asarray(np.concatenate([rng.normal(size=3) * 0.7, rng.normal(size=3) * 5]), jnp.float32)
    pose = Pose.exp(v)
    np.testing.assert_allclose(np.asarray(pose.log()), np.asarray(v), atol=1e-5)
    np.testing.assert_allclose(np.asarray(pose.rotation), cv2.Rodrigues(np.asarray(v[:3], np.float64))[0], atol=1e-5)
    # The chart is the decoupled SO(3) × R³ one: the translation is taken as it is.
    np.testing.assert_allclose(np.asarray(pose.translation), np.asarray(v[3:]))
