"""Camera projection against OpenCV's ``cv2.projectPoints``."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autolabel.rasterizer import Camera, project

from conftest import make_spec  # noqa: E402  (tests/ is on sys.path under pytest)


def _random_rotation(rng):
    return cv2.Rodrigues(rng.normal(size=3) * 0.8)[0]


def _random_case(seed, n=200):
    rng = np.random.default_rng(seed)
    w, h = 320, 240
    fx, fy = rng.uniform(250, 600, size=2)
    K = np.array([[fx, 0, rng.uniform(140, 180)], [0, fy, rng.uniform(100, 140)], [0, 0, 1.0]])
    sign = rng.choice([-1.0, 1.0], size=3)
    dist = np.array([
        rng.uniform(-0.25, -0.05), rng.uniform(0.01, 0.08), sign[0] * rng.uniform(5e-4, 2e-3),
        sign[1] * rng.uniform(5e-4, 2e-3), sign[2] * rng.uniform(2e-3, 0.02),
    ])
    R = _random_rotation(rng)
    t = rng.normal(size=3) * 30.0
    # Points well in front: depth 60..300 mm, within ±0.55 of the optical axis (normalised).
    z = rng.uniform(60, 300, n)
    xy = rng.uniform(-0.55, 0.55, (n, 2)) * z[:, None]
    pc = np.column_stack([xy, z])
    world = (pc - t) @ R  # R^T (pc - t)
    return K, dist, R, t, (w, h), world, z


@pytest.mark.parametrize("seed", range(5))
def test_project_matches_opencv_with_distortion(seed):
    K, dist, R, t, size, world, z = _random_case(seed)
    assert np.all(dist != 0)
    cam = Camera(*(jnp.asarray(a, jnp.float32) for a in (K, dist, R, t)), size)
    uv, depth = project(cam, jnp.asarray(world, jnp.float32))
    assert uv.dtype == jnp.float32 and uv.shape == (len(world), 2) and depth.shape == (len(world),)
    ref, _ = cv2.projectPoints(world.reshape(-1, 1, 3), cv2.Rodrigues(R)[0], t, K, dist)
    ref = ref.reshape(-1, 2)
    err = np.abs(np.asarray(uv, np.float64) - ref).max()
    assert err < 1e-3, err
    np.testing.assert_allclose(np.asarray(depth), z, rtol=1e-5)
    # The distortion is not negligible, so the check above would catch a wrong model.
    undist, _ = cv2.projectPoints(world.reshape(-1, 1, 3), cv2.Rodrigues(R)[0], t, K, np.zeros(5))
    assert np.abs(undist.reshape(-1, 2) - ref).max() > 5.0


def test_project_four_coefficient_dist_means_k3_zero():
    K, dist, R, t, size, world, _ = _random_case(7, n=20)
    cam = Camera(K.astype(np.float32), dist[:4].astype(np.float32), R.astype(np.float32),
                 t.astype(np.float32), size)
    uv, _ = project(cam, jnp.asarray(world, jnp.float32))
    ref, _ = cv2.projectPoints(world.reshape(-1, 1, 3), cv2.Rodrigues(R)[0], t, K, dist[:4])
    assert np.abs(np.asarray(uv) - ref.reshape(-1, 2)).max() < 1e-3


def test_project_batched_leading_axes(cam_spec):
    cam = cam_spec.camera()
    rng = np.random.default_rng(3)
    pts = cam_spec.eye + rng.normal(size=(4, 5, 3)) * 5 + 0.8 * (np.array([5.0, -30, 20]) - cam_spec.eye)
    uv, depth = project(cam, jnp.asarray(pts, jnp.float32))
    assert uv.shape == (4, 5, 2) and depth.shape == (4, 5)
    np.testing.assert_allclose(np.asarray(uv).reshape(-1, 2), cam_spec.project_cv(pts.reshape(-1, 3)), atol=1e-3)


def _camera_frame_points(spec, pc):
    """World points whose camera-frame coordinates are ``pc``."""
    return (np.asarray(pc, float) - spec.t) @ spec.R


@pytest.mark.parametrize("distorted", [False, True])
def test_points_on_and_behind_camera_plane_are_finite(cam_spec, distorted):
    spec = cam_spec if distorted else make_spec(cam_spec.eye, dist=np.zeros(5))
    cam = spec.camera()
    pc = np.array([
        [3.0, -2.0, 0.0],  # on the camera plane
        [0.0, 0.0, 0.0],  # the optical centre itself
        [4.0, 1.0, 1e-6],  # just in front, nearer than the clamp
        [-5.0, 3.0, -2.0],  # behind
        [10.0, 8.0, -50.0],  # well behind
        [2.0, 1.0, 100.0],  # an ordinary point
    ])
    world = jnp.asarray(_camera_frame_points(spec, pc), jnp.float32)
    uv, depth = project(cam, world)
    assert np.all(np.isfinite(np.asarray(uv))) and np.all(np.isfinite(np.asarray(depth)))
    np.testing.assert_allclose(np.asarray(depth), pc[:, 2], atol=1e-3)
    assert np.asarray(depth)[3] < 0 and np.asarray(depth)[4] < 0
    # Gradients with respect to the points and to every camera parameter stay finite.
    jac = jax.jacfwd(lambda X: project(cam, X)[0])(world)
    assert np.all(np.isfinite(np.asarray(jac)))

    def total(X, c):
        return jnp.sum(project(c, X)[0]) + jnp.sum(project(c, X)[1])

    g_pts, g_cam = jax.grad(total, argnums=(0, 1))(world, cam)
    assert np.all(np.isfinite(np.asarray(g_pts)))
    for leaf in jax.tree.leaves(g_cam):
        assert np.all(np.isfinite(np.asarray(leaf)))
    # The ordinary point is unaffected by its neighbours' clamping.
    np.testing.assert_allclose(np.asarray(uv)[5], spec.project_cv(np.asarray(world)[5:6])[0], atol=1e-3)


def test_camera_is_a_pytree_that_vmaps(cam_spec):
    cams = [make_spec(cam_spec.eye + d).camera() for d in ([0, 0, 0], [20, 5, -3], [-15, 10, 8])]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *cams)
    pts = jnp.asarray(np.array([5.0, -30, 20]) + np.random.default_rng(0).normal(size=(7, 3)) * 4, jnp.float32)
    uv_b, d_b = jax.jit(jax.vmap(project, in_axes=(0, None)))(stacked, pts)
    for k, c in enumerate(cams):
        uv, d = project(c, pts)
        np.testing.assert_allclose(np.asarray(uv_b[k]), np.asarray(uv), rtol=1e-6, atol=1e-4)
        np.testing.assert_allclose(np.asarray(d_b[k]), np.asarray(d), rtol=1e-6)


def test_center_mm(cam_spec):
    np.testing.assert_allclose(np.asarray(cam_spec.camera().center_mm), cam_spec.eye, atol=1e-3)
