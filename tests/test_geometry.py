"""Two-view geometry against OpenCV and closed forms.

Ground truth: ``cv2.triangulatePoints`` (DLT) on undistorted points, projections of known 3D
points through ``cv2.projectPoints``, and lines whose 3D direction is known.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from autolabel.geometry import (
    camera_centre,
    depth_at_plane,
    depth_of,
    phalanx_axis,
    pixel_rays,
    project_points,
    triangulate,
)

from conftest import DIST, EYE_MM, TARGET_MM, make_spec


@pytest.fixture(scope="module")
def cameras():
    """Two distorting cameras about 60° apart, looking at the target."""
    rear = make_spec(EYE_MM).camera()
    top = make_spec(TARGET_MM + np.array([-20.0, -40.0, 140.0]), up=(0.0, 1.0, 0.0), focal=300.0,
                    dist=0.5 * DIST).camera()
    return [rear, top]


def _undistorted(camera, uv):
    K, d = np.asarray(camera.K, np.float64), np.asarray(camera.dist, np.float64)
    return cv2.undistortPoints(np.asarray(uv, np.float64).reshape(-1, 1, 2), K, d).reshape(-1, 2)


def test_triangulate_matches_opencv_on_noisy_points(cameras):
    rng = np.random.default_rng(0)
    Ps = [np.hstack([np.asarray(c.R, np.float64), np.asarray(c.t, np.float64)[:, None]]) for c in cameras]
    for _ in range(20):
        X = TARGET_MM + rng.normal(0, 15, 3)
        uv = np.stack([project_points(c, X)[0] for c in cameras]) + rng.normal(0, 1.5, (2, 2))
        got, rms = triangulate(cameras, uv)
        xs = [_undistorted(c, u).T for c, u in zip(cameras, uv, strict=True)]
        Xh = cv2.triangulatePoints(Ps[0], Ps[1], xs[0], xs[1]).ravel()
        np.testing.assert_allclose(got, Xh[:3] / Xh[3], atol=1e-6)
        assert 0 < rms < 5.0


def test_triangulate_exact_points_and_ray_gap(cameras):
    X = TARGET_MM + np.array([3.0, -4.0, 6.0])
    uv = np.stack([project_points(c, X)[0] for c in cameras])
    got, rms = triangulate(cameras, uv)
    np.testing.assert_allclose(got, X, atol=1e-4)
    assert rms < 1e-4
    # One view moved along its image: the rays miss each other; rms is the RMS distance of
    # the point to the two rays, which a closed form gives for the returned point.
    uv[1] += [6.0, 0.0]
    got, rms = triangulate(cameras, uv)
    dists = []
    for c, u in zip(cameras, uv, strict=True):
        d = pixel_rays(c, u[None])[0]
        d /= np.linalg.norm(d)
        off = got - camera_centre(c)
        dists.append(np.linalg.norm(off - (off @ d) * d))
    assert rms == pytest.approx(np.sqrt(np.mean(np.square(dists))), rel=1e-9) and rms > 0.1


def test_triangulate_refuses_what_it_cannot_place(cameras):
    X = TARGET_MM.astype(float)
    uv = np.stack([project_points(c, X)[0] for c in cameras])
    assert triangulate(cameras[:1], uv[:1])[0] is None  # one view
    assert triangulate(cameras, np.array([uv[0], [np.nan, np.nan]]))[0] is None  # a view without the point
    same = [cameras[0], cameras[0]]
    assert triangulate(same, np.stack([uv[0], uv[0]]))[0] is None  # parallel rays


def test_projection_depth_and_rays_agree(cameras):
    c = cameras[0]
    X = np.array([[5.0, -30.0, 20.0], [12.0, -50.0, 4.0]])
    uv = project_points(c, X)
    ref, _ = cv2.projectPoints(X.reshape(-1, 1, 3), cv2.Rodrigues(np.asarray(c.R, np.float64))[0],
                               np.asarray(c.t, np.float64), np.asarray(c.K, np.float64), np.asarray(c.dist, np.float64))
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-9)
    z = depth_of(c, X)
    rays = pixel_rays(c, uv)  # unit depth: centre + z · ray is the point
    np.testing.assert_allclose(camera_centre(c) + z[:, None] * rays, X, atol=1e-5)
    assert depth_at_plane(c, uv[0], X[0, 2]) == pytest.approx(z[0], rel=1e-6)


def test_phalanx_axis_recovers_a_known_direction(cameras):
    rng = np.random.default_rng(3)
    for _ in range(10):
        a = rng.normal(size=3)
        a /= np.linalg.norm(a)
        X = TARGET_MM + rng.normal(0, 5, 3)
        tips, dirs = [], []
        for c in cameras:
            p = project_points(c, np.stack([X, X + 8.0 * a]))
            d = p[1] - p[0]
            tips.append(p[0])
            dirs.append(d / np.linalg.norm(d))
        got = phalanx_axis(cameras, np.array(tips), np.array(dirs), X, min_angle_deg=1.0)
        if got is None:  # the two planes nearly coincide for this direction
            continue
        np.testing.assert_allclose(got, a, atol=2e-3)
        flipped = phalanx_axis(cameras, np.array(tips), -np.array(dirs), X, min_angle_deg=1.0)
        np.testing.assert_allclose(flipped, -a, atol=2e-3)


def test_phalanx_axis_needs_two_views_and_distinct_planes(cameras):
    X = TARGET_MM.astype(float)
    uv = np.stack([project_points(c, X)[0] for c in cameras])
    axes = np.array([[1.0, 0.0], [0.0, 1.0]])
    assert phalanx_axis(cameras, np.array([uv[0], [np.nan, np.nan]]), axes, X, 3.0) is None
    same = [cameras[0], cameras[0]]
    assert phalanx_axis(same, np.stack([uv[0], uv[0]]), np.stack([axes[0], axes[0]]), X, 3.0) is None
