"""Soft silhouettes: the tiled fast path, its level set, its Jacobians, degenerate geometry, batching.

The fast path is checked against the dense SoftRas formula, the 0.5 level set against an
independent OpenCV polygon-fill rasterizer, pose Jacobians against finite differences; then
degenerate geometry and jit/vmap batching.

Figures in the docstrings were measured with the built-in index phalanx (260 faces at the
time) at ~2.5 px/mm, 64² window, CPU float32/float64; the assertions leave room around them.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autolabel.rasterizer import (
    Pose,
    SilhouetteSettings,
    project,
    render_silhouette,
    soft_silhouette,
    soft_silhouette_reference,
    window_origin,
)
from autolabel.rasterizer._silhouette import _nearest_faces, tile_overflow
from autolabel.rig import Rig

from conftest import EYE_MM, TARGET_MM, frame_with_axis, make_spec

POSE_NAMES = ("end_on", "end_away", "sideways", "oblique")

#: Enough faces per tile that nothing in reach is dropped for this mesh at σ ≤ 2
#: (checked by each test through ``tile_overflow``), so the fast path must equal the formula.
ROOMY = dict(tile=8, faces_per_tile=160, cull_tail=20.0)  # exact to ~1e-9


# ----------------------------------------------------------------------------- helpers

@functools.partial(jax.jit, static_argnames=("settings", "dense"))
def _render(camera, verts_world, faces, origin, settings, dense=False):
    uv, depth = project(camera, verts_world)
    fn = soft_silhouette_reference if dense else soft_silhouette
    return fn(uv, faces, origin, settings, depth)


@functools.partial(jax.jit, static_argnames=("settings",))
def _overflow(camera, verts_world, faces, origin, settings):
    uv, depth = project(camera, verts_world)
    return tile_overflow(uv, faces, origin, settings, depth)


def _pose_fn(camera, verts, faces, origin, settings, pose, pivot, dense):
    def f(delta):
        world = pose.retract(delta, pivot).apply(verts)
        return _render.__wrapped__(camera, world, faces, origin, settings, dense)
    return f


@functools.partial(jax.jit, static_argnames=("settings", "dense"))
def _jac(camera, verts, faces, origin, pose, pivot, settings, dense=False):
    """6-column Jacobian ``(S, S, 6)`` of the window wrt the pose tangent at zero, by jacfwd."""
    f = _pose_fn(camera, verts, faces, origin, settings, pose, pivot, dense)
    return jax.jacfwd(f)(jnp.zeros(6, verts.dtype))


@functools.partial(jax.jit, static_argnames=("settings", "dense"))
def _grad_weighted(camera, verts, faces, origin, pose, pivot, weights, settings, dense=False):
    """Reverse mode: ∇_delta Σ w·A at zero."""
    f = _pose_fn(camera, verts, faces, origin, settings, pose, pivot, dense)
    return jax.grad(lambda d: jnp.sum(weights * f(d)))(jnp.zeros(6, verts.dtype))


@functools.partial(jax.jit, static_argnames=("settings",))
def _render_delta(camera, verts, faces, origin, pose, pivot, delta, settings):
    return _pose_fn(camera, verts, faces, origin, settings, pose, pivot, False)(delta)


def _world(mesh, poses, name):
    R, t = poses[name]
    return (mesh.vertices.astype(np.float64) @ R.T + t)


def _origin(camera, world, settings):
    uv, _ = project(camera, jnp.asarray(world, jnp.float32))
    return window_origin(0.5 * (uv.min(0) + uv.max(0)), settings)


def hard_silhouette(uv_view, faces, image_size, supersample=8, shift=8):
    """Independent hard rasterizer: OpenCV polygon fill of every triangle, supersampled.

    ``uv_view`` are view pixels (pixel (0, 0) = centre of the top-left pixel). Sample
    ``(j, i)`` of the ``s×`` canvas has its centre at view pixel ``((j + 0.5)/s − 0.5, ...)``,
    so a view point ``u`` sits at canvas coordinate ``s·u + (s − 1)/2``. Returns the coverage
    fraction per view pixel (block mean), ``(h, w)`` float.

    OpenCV fills the samples a polygon's boundary touches (an edge at sample coordinate
    ``k + 0.3`` still fills sample ``k``; see ``test_hard_rasterizer_is_accurate``): each edge
    moves out by about half a sample. At 4× that is 1/8 px, worth ~1 % IoU on a 40 px
    silhouette, so the default here is 8× (1/16 px).
    """
    w, h = image_size
    s = supersample
    canvas = np.zeros((h * s, w * s), np.uint8)
    pts = np.round((np.asarray(uv_view, np.float64) * s + (s - 1) / 2.0) * (1 << shift)).astype(np.int32)
    for f in np.asarray(faces):
        cv2.fillPoly(canvas, [pts[f].reshape(-1, 1, 2)], 1, lineType=cv2.LINE_8, shift=shift)
    return canvas.reshape(h, s, w, s).mean(axis=(1, 3))


@pytest.fixture
def x64():
    """Enable float64 for one test, restored afterwards.

    Function scope on purpose: a wider scope would leave x64 on for every later test of the
    module.
    """
    with jax.enable_x64(True):
        yield
    assert jnp.zeros(1).dtype == jnp.float32


def _iou(a, b):
    return float((a & b).sum()) / float((a | b).sum())


# ------------------------------------------------------------------ a. fast vs dense

@pytest.mark.parametrize("name", POSE_NAMES)
def test_fast_path_equals_dense_reference(mesh, camera, poses, name):
    """Sized so nothing is dropped, the tiled path is the formula: max |Δ| measured 2–6e-7."""
    faces = jnp.asarray(mesh.faces)
    world = jnp.asarray(_world(mesh, poses, name), jnp.float32)
    worst = 0.0
    for sigma in (0.5, 1.0, 2.0):
        s = SilhouetteSettings(sigma=sigma, **ROOMY)
        origin = _origin(camera, world, s)
        assert int(_overflow(camera, world, faces, origin, s)) == 0
        fast = np.asarray(_render(camera, world, faces, origin, s))
        dense = np.asarray(_render(camera, world, faces, origin, s, dense=True))
        assert dense.max() > 0.999 and dense.min() < 1e-6 and 0.05 < dense.mean() < 0.6  # in view
        worst = max(worst, float(np.abs(fast - dense).max()))
    assert worst < 1e-4, worst


@pytest.mark.parametrize("name", POSE_NAMES)
def test_default_settings_do_not_overflow(mesh, camera, poses, name):
    """The defaults meet their stated tolerance (2e-4) for the built-in mesh at ~2.5 px/mm.

    FAILED with the former tile=8, faces_per_tile=48, cull_tail=20: fast − dense max |Δ|
    1e-4–5.3e-3 at σ = 1; and with faces_per_tile=32 (1.5e-2). The default 40: 6.4e-5. A
    tile may still drop faces (``tile_overflow`` > 0) without harm: they are ranked so that
    what is dropped lies behind deeper faces.
    """
    faces = jnp.asarray(mesh.faces)
    world = jnp.asarray(_world(mesh, poses, name), jnp.float32)
    worst = 0.0
    for sigma in (0.5, 1.0):
        s = SilhouetteSettings(sigma=sigma)
        origin = _origin(camera, world, s)
        fast = np.asarray(_render(camera, world, faces, origin, s))
        dense = np.asarray(_render(camera, world, faces, origin, s, dense=True))
        worst = max(worst, float(np.abs(fast - dense).max()))
    assert worst < 2e-4, worst


def test_overflow_diagnostic_is_not_vacuous(mesh, camera, poses):
    """Too few faces per tile: tile_overflow reports it, and the result really is wrong."""
    faces = jnp.asarray(mesh.faces)
    world = jnp.asarray(_world(mesh, poses, "end_on"), jnp.float32)
    s = SilhouetteSettings(sigma=1.0, tile=8, faces_per_tile=6)
    origin = _origin(camera, world, s)
    assert int(_overflow(camera, world, faces, origin, s)) > 0
    fast = np.asarray(_render(camera, world, faces, origin, s))
    dense = np.asarray(_render(camera, world, faces, origin, s, dense=True))
    assert np.abs(fast - dense).max() > 1e-3


@pytest.mark.parametrize("name", POSE_NAMES)
def test_contour_tiles_leave_out_only_tiles_out_of_reach(mesh, camera, poses, name):
    """At tile 4 (256 tiles) with the default 160 contour tiles, the fast path is still the formula.

    The tiles left out are empty or saturated ones (``tile_overflow`` 0 with roomy faces), so
    the window equals the dense reference, and every tile evaluated gives the same values.
    """
    faces = jnp.asarray(mesh.faces)
    world = jnp.asarray(_world(mesh, poses, name), jnp.float32)
    s = SilhouetteSettings(sigma=1.0, tile=4, faces_per_tile=160, cull_tail=20.0)
    assert s.contour_tiles < s.tiles == 256
    origin = _origin(camera, world, s)
    assert int(_overflow(camera, world, faces, origin, s)) == 0
    fast = np.asarray(_render(camera, world, faces, origin, s))
    every = np.asarray(_render(camera, world, faces, origin, dataclasses.replace(s, contour_tiles=s.tiles)))
    dense = np.asarray(_render(camera, world, faces, origin, s, dense=True))
    assert dense.max() > 0.999 and 0.05 < dense.mean() < 0.6  # in view
    assert np.abs(fast - dense).max() < 1e-4
    assert np.abs(fast - every).max() < 1e-6


def test_nearest_faces_are_top_k_within_reach():
    """The bisected face choice is the set of ``jax.lax.top_k`` (the nearest) within reach.

    Rows crowded (more than ``k`` within reach, so depth order decides), sparse (fewer: all
    in reach, in index order), empty, with faces behind the camera (``inf``), and with the
    ``k``-th face 0.25 px from the next: values on a 0.25 px grid, far above the bisection's
    resolution (span / 4096); and with ties at the ``k``-th distance.
    """
    rng = np.random.default_rng(3)
    k, reach, n_faces = 40, 4.0, 260
    grid = np.arange(-120, 400) * 0.25  # distinct values, -30 ... 100 px
    rows = [rng.permutation(grid)[:n_faces] for _ in range(24)]
    rows += [np.concatenate([np.linspace(-2.0, 3.75, 24), np.arange(n_faces - 24) + 10.0])]  # sparse
    rows += [np.arange(n_faces) + 50.0]  # nothing in reach
    behind = rng.permutation(grid)[:n_faces]
    behind[rng.choice(n_faces, 100, replace=False)] = np.inf
    rows += [behind]
    signed = jnp.asarray(np.stack(rows), jnp.float32)
    idx, near = _nearest_faces(signed, k, reach)
    neg, top = jax.lax.top_k(-signed, k)
    assert idx.shape == near.shape == (len(rows), k)
    crowded = 0
    for r in range(len(rows)):
        expected = set(np.asarray(top[r])[np.asarray(-neg[r]) <= reach].tolist())
        got = np.asarray(idx[r])[np.asarray(near[r])].tolist()
        assert len(got) == len(set(got)) and set(got) == expected, r
        crowded += int(np.sum(np.asarray(signed[r]) <= reach) > k)
    assert crowded >= 20 and not np.asarray(near[-2]).any()
    assert np.asarray(near[-3]).sum() == 24
    # Ties at the k-th distance (faces fanned around one vertex): the slots are still filled.
    tied = np.full(n_faces, 50.0, np.float32)
    tied[rng.choice(n_faces, 55, replace=False)] = 2.0
    deep = rng.choice(np.flatnonzero(tied == 50.0), 30, replace=False)
    tied[deep] = -1.0
    idx, near = _nearest_faces(jnp.asarray(tied[None]), k, reach)
    got = np.asarray(idx[0])[np.asarray(near[0])]
    assert len(set(got.tolist())) == k and set(deep.tolist()) <= set(got.tolist())
    assert np.all(tied[got] <= 2.0)


def test_too_few_contour_tiles_are_reported_and_filled_by_side(mesh, camera, poses):
    """Too few contour tiles: ``tile_overflow`` says so, and the window is wrong.

    What is left out is filled with exactly 1 inside the silhouette and 0 outside (not left at 0).
    """
    faces = jnp.asarray(mesh.faces)
    world = jnp.asarray(_world(mesh, poses, "sideways"), jnp.float32)
    s = SilhouetteSettings(sigma=1.0, tile=4, faces_per_tile=160, cull_tail=20.0, contour_tiles=24)
    origin = _origin(camera, world, s)
    assert int(_overflow(camera, world, faces, origin, s)) > 0
    fast = np.asarray(_render(camera, world, faces, origin, s))
    dense = np.asarray(_render(camera, world, faces, origin, s, dense=True))
    assert np.abs(fast - dense).max() > 1e-2
    blocks = fast.reshape(16, 4, 16, 4).transpose(0, 2, 1, 3).reshape(256, 16)
    filled = np.all(blocks == blocks[:, :1], axis=1) & np.isin(blocks[:, 0], (0.0, 1.0))
    assert filled.sum() >= 256 - 24
    # Which side of the outline each tile centre is on: the dense formula, nearly hard
    # (σ = 1e-3 px²), sampled at the 16 × 16 tile centres.
    uv, depth = project(camera, world)
    centres = SilhouetteSettings(sigma=1e-3, window=16, tile=4)
    inside = np.asarray(soft_silhouette_reference(uv, faces, origin + 1.5, centres, depth, scale=4.0)).ravel() > 0.5
    assert 10 < inside.sum() < 200
    np.testing.assert_array_equal(blocks[filled, 0] == 1.0, inside[filled])


# ------------------------------------------------- b. 0.5 level set vs hard rasterizer

def test_hard_rasterizer_is_accurate():
    """The ground truth itself: coverage of known polygons matches their exact area."""
    rng = np.random.default_rng(0)
    size = (40, 40)
    checked = 0
    for _ in range(8):
        tri = rng.uniform(3, 37, (3, 2))
        (ax, ay), (bx, by) = tri[1] - tri[0], tri[2] - tri[0]
        area = 0.5 * abs(ax * by - ay * bx)
        if area < 50:
            continue
        cov = hard_silhouette(tri, np.array([[0, 1, 2]]), size)
        # 8×: the boundary bias is ~1/16 px per edge; perimeter ≤ ~110 px.
        perim = sum(np.linalg.norm(tri[k] - tri[k - 1]) for k in range(3))
        assert abs(cov.sum() - area) < perim / 16 + 2, (cov.sum(), area)
        checked += 1
    assert checked >= 3
    # An axis-aligned square from pixel centre 10 to 20 covers 10×10 px, centred right.
    sq = np.array([[10.0, 10], [20, 10], [20, 20], [10, 20]])
    cov = hard_silhouette(sq, np.array([[0, 1, 2], [0, 2, 3]]), size)
    assert abs(cov.sum() - 100) < 40 / 16 + 0.5
    mask = cov >= 0.5
    assert mask[11:20, 11:20].all() and not mask[:9].any() and not mask[:, 21:].any()


@pytest.mark.parametrize("name", POSE_NAMES)
def test_level_set_matches_hard_rasterizer(mesh, camera, cam_spec, poses, name):
    """IoU(soft ≥ 0.5, hard ≥ 0.5) ≥ 0.99 at σ = 0.005 px²; measured 0.995–0.999.

    σ must be small: with k faces meeting at the rim, A = 1 − Π(1 − D) reaches 0.5 where
    each D is only 1 − 2^(−1/k), i.e. the SoftRas level set lies ~0.9–1.3·√σ outside the hard
    edge (k = 2–4); at σ = 0.05 px² that alone gives IoU 0.973–0.987 on this 40 px silhouette.
    (With 4× instead of 8× supersampled truth: 0.982–0.992, from OpenCV's fill bias.)
    """
    faces = jnp.asarray(mesh.faces)
    world64 = _world(mesh, poses, name)
    world = jnp.asarray(world64, jnp.float32)
    s = SilhouetteSettings(sigma=0.005, **ROOMY)
    origin = _origin(camera, world, s)
    assert int(_overflow(camera, world, faces, origin, s)) == 0
    soft = np.asarray(_render(camera, world, faces, origin, s)) >= 0.5
    # Ground truth: OpenCV's own projection, the whole view, then the window cut out of it.
    cov = hard_silhouette(cam_spec.project_cv(world64), mesh.faces, cam_spec.image_size)
    u0, v0 = (int(x) for x in np.asarray(origin))
    hard = cov[v0:v0 + s.window, u0:u0 + s.window] >= 0.5  # window [i, j] = view (u0 + j, v0 + i)
    assert hard.sum() > 500 and hard.sum() == (cov >= 0.5).sum()  # all of it inside the window
    iou = _iou(soft, hard)
    assert iou >= 0.99, iou
    # Resolving power: a one-pixel shift of the truth is clearly detected.
    assert _iou(soft, np.roll(hard, 1, axis=1)) < 0.97


# ------------------------------------------ window scale (pixel pitch ``scale`` ≥ 1)

@functools.partial(jax.jit, static_argnames=("settings", "dense"))
def _render_scaled(camera, verts_world, faces, origin, scale, settings, dense=False):
    uv, depth = project(camera, verts_world)
    fn = soft_silhouette_reference if dense else soft_silhouette
    return fn(uv, faces, origin, settings, depth, scale)


def _overflow_scaled(camera, world, faces, origin, scale, settings):
    # tile_overflow takes no `scale`; the fast path culls on (uv − origin) / scale, which is
    # what tile_overflow sees given uv / scale and origin / scale.
    uv, depth = project(camera, world)
    return int(tile_overflow(uv / scale, faces, origin / scale, settings, depth))


@pytest.mark.parametrize("scale", [1.5, 2.0])
def test_scaled_window_fast_equals_dense_and_level_set(mesh, camera, cam_spec, poses, scale):
    """A 32² window at pitch `scale` covers the finger: fast = dense (measured ≤ 8e-6).

    Its 0.5 level set samples the hard silhouette at view pixels origin + scale·(j, i) (IoU
    measured 0.986 at 1.5, 0.995 at 2; 0.93/0.91 against the truth shifted by 1 px).
    """
    faces = jnp.asarray(mesh.faces)
    world64 = _world(mesh, poses, "oblique")
    world = jnp.asarray(world64, jnp.float32)
    uv, _ = project(camera, world)
    centre = 0.5 * (uv.min(0) + uv.max(0))
    for sigma in (1.0, 0.005):
        s = SilhouetteSettings(sigma=sigma, window=32, **ROOMY)
        origin = window_origin(centre, s, scale)
        np.testing.assert_allclose(np.asarray(origin + scale * (s.window - 1) / 2), np.asarray(centre), atol=0.5)
        assert _overflow_scaled(camera, world, faces, origin, scale, s) == 0
        fast = np.asarray(_render_scaled(camera, world, faces, origin, scale, s))
        dense = np.asarray(_render_scaled(camera, world, faces, origin, scale, s, dense=True))
        assert np.abs(fast - dense).max() < 1e-4, np.abs(fast - dense).max()
    # Level set (σ = 0.005) vs the hard rasterizer, sampled at the window's view pixels.
    cov = hard_silhouette(cam_spec.project_cv(world64), mesh.faces, cam_spec.image_size, supersample=8)
    u0, v0 = np.asarray(origin, float)
    jj, ii = np.meshgrid(np.arange(s.window), np.arange(s.window))
    us, vs = u0 + scale * jj, v0 + scale * ii
    # Point samples of the hard mask at non-integer view positions: nearest 8× sub-sample.
    canvas_u = np.clip(np.round(8 * us + 3.5).astype(int), 0, 8 * cam_spec.image_size[0] - 1)
    canvas_v = np.clip(np.round(8 * vs + 3.5).astype(int), 0, 8 * cam_spec.image_size[1] - 1)
    fine = np.kron(cov >= 0.5, np.ones((8, 8), bool))  # coverage mask at 8× (block resolution)
    hard = fine[canvas_v, canvas_u]
    soft = fast >= 0.5
    assert hard.sum() > 100
    assert _iou(soft, hard) >= 0.95, _iou(soft, hard)
    assert _iou(soft, np.roll(hard, 1, axis=1)) < _iou(soft, hard) - 0.03


def test_scaled_window_same_as_view_pixels_it_samples(mesh, camera, poses):
    """Scale = 2 with origin o equals scale = 1 with the even view pixels picked out."""
    faces = jnp.asarray(mesh.faces)
    world = jnp.asarray(_world(mesh, poses, "sideways"), jnp.float32)
    s1 = SilhouetteSettings(sigma=1.0, window=64, **ROOMY)
    s2 = SilhouetteSettings(sigma=1.0, window=32, **ROOMY)
    origin = _origin(camera, world, s1)
    full = np.asarray(_render(camera, world, faces, origin, s1))
    half = np.asarray(_render_scaled(camera, world, faces, origin, jnp.float32(2.0), s2))
    assert full.max() > 0.99
    np.testing.assert_allclose(half, full[::2, ::2], atol=1e-5)


def test_derivative_wrt_scale(x64, mesh, cam_spec, poses):
    """Derivative d A / d scale: fast (custom JVP, inv_sigma tangent) vs dense vs central differences."""
    cam = cam_spec.camera(np.float64)
    faces = jnp.asarray(mesh.faces)
    world = jnp.asarray(_world(mesh, poses, "oblique"), jnp.float64)
    s = SilhouetteSettings(sigma=1.0, window=32, **ROOMY)
    scale = 1.7
    uv, _ = project(cam, world)
    origin = window_origin(0.5 * (uv.min(0) + uv.max(0)), s, scale)

    @functools.partial(jax.jit, static_argnames="dense")
    def d_scale(sc, dense):
        def f(x):
            return _render_scaled.__wrapped__(cam, world, faces, origin, x, s, dense)

        return jax.jvp(f, (sc,), (jnp.ones_like(sc),))[1]

    sc = jnp.asarray(scale, jnp.float64)
    J = np.asarray(d_scale(sc, False))
    Jd = np.asarray(d_scale(sc, True))
    h = 1e-6
    fd = (np.asarray(_render_scaled(cam, world, faces, origin, sc + h, s))
          - np.asarray(_render_scaled(cam, world, faces, origin, sc - h, s))) / (2 * h)
    assert np.linalg.norm(fd) > 1.0
    assert np.linalg.norm(J - fd) / np.linalg.norm(fd) < 1e-5, np.linalg.norm(J - fd) / np.linalg.norm(fd)
    assert np.abs(J - Jd).max() < 1e-6 * np.abs(Jd).max()


# ------------------------------------------------------- c. Jacobians wrt the pose

def _pose_setup(mesh, poses, name, dtype):
    R, t = poses[name]
    pose = Pose(jnp.asarray(cv2.Rodrigues(R)[0].ravel(), dtype), jnp.asarray(t, dtype))
    verts = jnp.asarray(mesh.vertices, dtype)
    pivot = jnp.asarray(mesh.vertices[mesh.tip_index], dtype)
    return pose, verts, pivot


def _tip_window_origin(camera, pose, verts, tip_index, settings):
    """Return a window centred on the projected fingertip: small, and full of silhouette edge."""
    uv, _ = project(camera, pose.apply(verts))
    return window_origin(uv[tip_index], settings)


@pytest.mark.parametrize("name", ["sideways", "end_on", "oblique"])
def test_pose_jacobian_matches_finite_differences(x64, mesh, cam_spec, poses, name):
    """float64 jacfwd of the fast path vs central differences, per column (6 pose tangents).

    h = 1e-6 (rad, mm): measured relative error ‖J − J_fd‖/‖J_fd‖ ≤ 3.5e-9. With h = 1e-4
    (checked too, looser) it is 3e-3–9e-3 on the rotation columns, from 1–5 pixels whose
    nearest edge switches within the step (d² is only piecewise smooth on the medial axes),
    not from the derivative: it falls as h while the analytic Jacobian stays put.
    Fast vs dense jacfwd (tip window): measured ≤ 7e-10 of max |J|.
    """
    cam = cam_spec.camera(np.float64)
    pose, verts, pivot = _pose_setup(mesh, poses, name, jnp.float64)
    faces = jnp.asarray(mesh.faces)
    s = SilhouetteSettings(sigma=1.0, **ROOMY)
    origin = _origin(cam_spec.camera(), pose.apply(verts), s).astype(jnp.float64)
    assert int(_overflow(cam, pose.apply(verts), faces, origin, s)) == 0
    J = np.asarray(_jac(cam, verts, faces, origin, pose, pivot, s))
    assert J.shape == (s.window, s.window, 6) and J.dtype == np.float64

    def fd(h):
        out = np.empty_like(J)
        for k in range(6):
            e = jnp.zeros(6, jnp.float64).at[k].set(h)
            out[..., k] = (np.asarray(_render_delta(cam, verts, faces, origin, pose, pivot, e, s))
                           - np.asarray(_render_delta(cam, verts, faces, origin, pose, pivot, -e, s))) / (2 * h)
        return out

    for h, tol in ((1e-6, 1e-6), (1e-4, 3e-2)):
        ref = fd(h)
        col_norm = np.linalg.norm(ref.reshape(-1, 6), axis=0)
        assert np.all(col_norm > 1.0)  # every pose direction moves the silhouette
        rel = np.linalg.norm((J - ref).reshape(-1, 6), axis=0) / col_norm
        assert rel.max() < tol, (h, rel)
    # Fast vs dense forward mode, on a 32² window at the tip (the dense Jacobian is costly).
    s32 = SilhouetteSettings(sigma=1.0, window=32, **ROOMY)
    o32 = _tip_window_origin(cam, pose, verts, mesh.tip_index, s32)
    Jf = np.asarray(_jac(cam, verts, faces, o32, pose, pivot, s32))
    Jd = np.asarray(_jac(cam, verts, faces, o32, pose, pivot, s32, dense=True))
    assert np.abs(Jd).max() > 1.0
    assert np.abs(Jf - Jd).max() <= 1e-7 * np.abs(Jd).max(), np.abs(Jf - Jd).max()


@pytest.mark.parametrize("name", ["sideways", "end_away"])
def test_pose_jacobian_float32_fast_vs_dense_and_reverse(mesh, camera, poses, name):
    """Pose Jacobian in float32, 32² window at the tip: jacfwd fast vs dense, and reverse mode.

    Forward: measured rel. ≤ 6e-7 per column. Reverse mode (jax.grad of Σ w·A) vs Jᵀw, for
    both paths (fast: ≤ 1.4e-6).
    """
    pose, verts, pivot = _pose_setup(mesh, poses, name, jnp.float32)
    faces = jnp.asarray(mesh.faces)
    s = SilhouetteSettings(sigma=1.0, window=32, **ROOMY)
    origin = _tip_window_origin(camera, pose, verts, mesh.tip_index, s)
    J = np.asarray(_jac(camera, verts, faces, origin, pose, pivot, s))
    Jd = np.asarray(_jac(camera, verts, faces, origin, pose, pivot, s, dense=True))
    norms = np.linalg.norm(Jd.reshape(-1, 6), axis=0)
    assert np.all(norms > 1.0)
    rel = np.linalg.norm((J - Jd).reshape(-1, 6), axis=0) / norms
    assert rel.max() < 1e-4, rel
    w = jnp.asarray(np.random.default_rng(1).normal(size=(s.window, s.window)), jnp.float32)
    ref = np.einsum("ijk,ij->k", J.astype(np.float64), np.asarray(w, np.float64))
    for dense in (False, True):
        g = np.asarray(_grad_weighted(camera, verts, faces, origin, pose, pivot, w, s, dense=dense))
        np.testing.assert_allclose(g, ref, rtol=1e-4, atol=1e-4 * np.abs(ref).max())


# ------------------------------------------------------------ d. degenerate geometry

_DEG_SETTINGS = SilhouetteSettings(sigma=1.0, window=32, tile=8, faces_per_tile=16)


def _degenerate_scene():
    """Make window-pixel triangles (origin 0), ordinary and degenerate.

    Ordinary, zero-area, repeated vertex, zero-length edge, all three corners at one point,
    a vertex on a tile centre and on pixel centres.
    """
    uv = np.array([
        [5.0, 5.0], [20.0, 6.0], [12.0, 18.0],  # 0-2 ordinary
        [22.0, 22.0], [26.0, 22.0], [30.0, 22.0],  # 3-5 collinear: zero area
        [8.0, 25.0], [14.0, 28.0],  # 6-7 used as (6, 6, 7): repeated index
        [3.0, 12.0], [3.0, 12.0], [9.0, 14.0],  # 8-10 zero-length edge 8-9
        [16.0, 10.0], [16.0, 10.0], [16.0, 10.0],  # 11-13 a point
        [11.5, 11.5], [27.5, 3.5], [19.5, 11.5],  # 14-16 corners on tile centres
    ], np.float32)
    faces = np.array([[0, 1, 2], [3, 4, 5], [6, 6, 7], [8, 9, 10], [11, 12, 13], [14, 15, 16]], np.int32)
    return uv, faces


@functools.partial(jax.jit, static_argnames=("settings", "dense"))
def _uv_value_and_jac(uv, faces, origin, settings, dense=False):
    fn = soft_silhouette_reference if dense else soft_silhouette
    def f(x):
        return fn(x, faces, origin, settings)

    A = f(uv)
    J = jax.jacfwd(f)(uv)
    w = jnp.cos(jnp.arange(settings.window ** 2, dtype=uv.dtype)).reshape(settings.window, settings.window)
    g = jax.grad(lambda x: jnp.sum(w * f(x)))(uv)
    return A, J, g


def test_degenerate_triangles_finite_and_formula():
    uv, faces = _degenerate_scene()
    origin = jnp.zeros(2, jnp.float32)
    s = _DEG_SETTINGS
    # Rigid motions of the whole scene (x, y shifts; rotation about the window centre):
    # differentiable even where single degenerate vertices are not (a point-triangle's
    # distance has only one-sided derivatives in one vertex; fast and dense pick different
    # subgradients there, both valid).
    rigid = np.stack([
        np.tile([1.0, 0.0], (len(uv), 1)), np.tile([0.0, 1.0], (len(uv), 1)),
        np.stack([-(uv[:, 1] - 16), uv[:, 0] - 16], axis=1),
    ])
    out = {}
    for dense in (False, True):
        A, J, g = (np.asarray(x) for x in _uv_value_and_jac(jnp.asarray(uv), jnp.asarray(faces), origin, s, dense))
        for x in (A, J, g):
            assert np.all(np.isfinite(x))
        assert A.min() >= 0 and A.max() <= 1
        out[dense] = A, np.einsum("ijvc,mvc->ijm", J, rigid), g
    np.testing.assert_allclose(out[False][0], out[True][0], atol=1e-5)
    np.testing.assert_allclose(out[False][1], out[True][1], atol=1e-4)
    A = out[True][0]
    # The formula by hand where only the zero-area triangle is near: on the segment d = 0,
    # outside, so D = sigmoid(0) = 1/2; one pixel off it D = sigmoid(−1/σ).
    assert abs(A[22, 26] - 0.5) < 1e-5
    assert abs(A[23, 26] - 1 / (1 + np.e)) < 1e-5
    # The point-triangle at (16, 10): D = 1/2 on it (other faces nearby only add).
    assert A[10, 16] >= 0.5 - 1e-6
    # A rigid shift moves the degenerate faces' soft edges too: nonzero tangents there.
    assert np.abs(out[True][1][21:24, 24:29, 1]).max() > 0.1


def test_edge_on_triangle_through_camera(cam_spec):
    """A triangle whose plane contains the optical centre projects to a segment."""
    cam = cam_spec.camera()
    c = cam_spec.eye
    p0 = TARGET_MM
    p1 = TARGET_MM + np.array([6.0, 2.0, -1.0])
    p2 = p0 + 0.1 * (p0 - c)  # along the ray through p0
    tris = np.array([p0, p1, p2])
    s = SilhouetteSettings(sigma=1.0, window=32, tile=8, faces_per_tile=8)
    faces = jnp.asarray([[0, 1, 2]], jnp.int32)
    uv, _ = project(cam, jnp.asarray(tris, jnp.float32))
    origin = window_origin(uv.mean(0), s)

    @jax.jit
    def run(verts):
        def f(v):
            return render_silhouette(cam, v, faces, origin, s)

        return f(verts), jax.jacfwd(f)(verts), jax.grad(lambda v: f(v).sum())(verts)

    A, J, g = (np.asarray(x) for x in run(jnp.asarray(tris, jnp.float32)))
    assert all(np.all(np.isfinite(x)) for x in (A, J, g))
    assert 0.45 < A.max() < 0.6  # a segment: D = 1/2 on it, never inside


def _near_plane_scene(mesh, spec, offset_mm):
    """Move the mesh along the line of sight so that it straddles the camera plane."""
    view = TARGET_MM - spec.eye
    view /= np.linalg.norm(view)
    # Tip (x = length) toward the camera; the mesh centre `offset_mm` in front of the camera.
    R = frame_with_axis(-view, 0.2)
    centre = spec.eye + offset_mm * view
    return mesh.vertices.astype(np.float64) @ R.T + (centre - R @ mesh.center)


def _check_finite_near_plane(cam, world, faces, origin, s):
    pose = Pose(jnp.zeros(3, jnp.float32), jnp.zeros(3, jnp.float32))
    pivot = jnp.zeros(3, jnp.float32)
    w = jnp.ones((s.window, s.window), jnp.float32)
    bad = []
    for dense in (False, True):
        path = "dense" if dense else "fast"
        A = np.asarray(_render(cam, world, faces, origin, s, dense=dense))
        assert np.all(np.isfinite(A)) and 0 <= A.min() and A.max() <= 1, path
        J = np.asarray(_jac(cam, world, faces, origin, pose, pivot, s, dense=dense))
        g = np.asarray(_grad_weighted(cam, world, faces, origin, pose, pivot, w, s, dense=dense))
        if not np.all(np.isfinite(J)):
            bad.append(f"{path} jacfwd: {int((~np.isfinite(J)).sum())} non-finite")
        if not np.all(np.isfinite(g)):
            bad.append(f"{path} grad: {g}")
    assert not bad, bad
    return A


@pytest.mark.parametrize("distorted", [False, True])
@pytest.mark.parametrize("offset_mm", [0.3, -2.0, -8.0])
def test_phalanx_straddling_camera_plane(mesh, cam_spec, distorted, offset_mm):
    """The phalanx pushed through the camera plane: faces with a vertex at depth ≤ z_near are dropped.

    Values and gradients stay finite.
    """
    spec = cam_spec if distorted else make_spec(EYE_MM, dist=np.zeros(5))
    cam = spec.camera()
    world = jnp.asarray(_near_plane_scene(mesh, spec, offset_mm), jnp.float32)
    depth = np.asarray(project(cam, world)[1])
    assert depth.min() < 0 and depth.max() > 1.0
    s = SilhouetteSettings(sigma=1.0, window=32, tile=8, faces_per_tile=48)
    _check_finite_near_plane(cam, world, jnp.asarray(mesh.faces), jnp.asarray([112.0, 112.0], jnp.float32), s)


@pytest.mark.parametrize("distorted", [False, True])
@pytest.mark.parametrize("depth_mm", [0.0, 1e-4, -0.5, -5.0])
def test_vertex_at_or_behind_camera_plane(cam_spec, distorted, depth_mm):
    """Three faces, one with a vertex at depth ≈ 0 or < 0, listed first in that face.

    FAILS with the distorted camera on the fast path (jacfwd and grad non-finite): the
    vertex projects to |uv| ~ 7e30 (depth clamped to 1e-3 mm, then k3·r⁶), the squared
    terms in `_closest_edge` overflow (inf · 0 = NaN for the edge starting there), and as
    the dropped face is still among a tile's `faces_per_tile` (F < faces_per_tile)
    `coef = weight * g` is 0 · NaN = NaN in the custom JVP. Fix: see the report.
    """
    spec = cam_spec if distorted else make_spec(EYE_MM, dist=np.zeros(5))
    cam = spec.camera()
    pc = np.array([[-3.0, -3, 120], [4, -2, 121], [0, 4, 119], [4, 4, 118], [20.0, 15.0, depth_mm]])
    world = jnp.asarray((pc - spec.t) @ spec.R, jnp.float32)  # camera-frame points → world
    faces = jnp.asarray([[0, 1, 2], [1, 3, 2], [4, 2, 3]], jnp.int32)
    s = SilhouetteSettings(sigma=1.0, window=32, tile=8, faces_per_tile=48)
    uv, depth = project(cam, world)
    np.testing.assert_allclose(np.asarray(depth)[4], depth_mm, atol=1e-3)
    origin = window_origin(uv[:4].mean(0), s)
    A = _check_finite_near_plane(cam, world, faces, origin, s)
    # The quad of the two valid faces is rendered; the dropped face adds nothing.
    two = np.asarray(_render(cam, world, faces[:2], origin, s, dense=True))
    assert two.max() > 0.99
    np.testing.assert_allclose(A, two, atol=1e-6)


def test_mesh_outside_window_gives_zero_and_zero_gradient(mesh, camera, poses):
    pose, verts, pivot = _pose_setup(mesh, poses, "sideways", jnp.float32)
    faces = jnp.asarray(mesh.faces)
    s = SilhouetteSettings(sigma=1.0, window=32, tile=8, faces_per_tile=48)
    inside = _origin(camera, pose.apply(verts), s)
    for far in ([200.0, 0.0], [0.0, -150.0], [-60.0, 60.0]):
        origin = inside + jnp.asarray(far, jnp.float32)
        for dense in (False, True):
            A = np.asarray(_render(camera, pose.apply(verts), faces, origin, s, dense=dense))
            J = np.asarray(_jac(camera, verts, faces, origin, pose, pivot, s, dense=dense))
            assert A.max() < 1e-6
            assert np.all(np.isfinite(J)) and np.abs(J).max() < 1e-6
        assert int(_overflow(camera, pose.apply(verts), faces, origin, s)) == 0
    # ... and the same window moved back on the finger is not empty (the test can fail).
    assert np.asarray(_render(camera, pose.apply(verts), faces, inside, s)).max() > 0.99


# ------------------------------------------------------------------ e. jit and vmap

def test_vmap_over_frames_and_views_equals_loop(mesh):
    rear = make_spec(EYE_MM)
    top = make_spec(TARGET_MM + np.array([0.0, -40.0, 140.0]), up=(0.0, 1.0, 0.0))
    rig = Rig({"rear": rear.camera(), "top": top.camera()})
    cams = rig.stacked()  # leading axis: views (rear, top)
    verts = jnp.asarray(mesh.vertices)
    faces = jnp.asarray(mesh.faces)
    s = SilhouetteSettings(sigma=1.0, window=64, **ROOMY)
    rng = np.random.default_rng(4)
    R0 = np.eye(3)
    t0 = TARGET_MM - mesh.center
    n = 4
    rotvecs = jnp.asarray(cv2.Rodrigues(R0)[0].ravel() + rng.normal(size=(n, 3)) * 0.1, jnp.float32)
    trans = jnp.asarray(t0 + rng.normal(size=(n, 3)) * 1.0, jnp.float32)
    origins = jnp.stack([_origin(rig[v], jnp.asarray(verts + t0), s) for v in ("rear", "top")])

    def frame(cam, origin, rv, t):
        return render_silhouette(cam, Pose(rv, t).apply(verts), faces, origin, s)

    over_views = jax.vmap(frame, in_axes=(0, 0, None, None))
    batched = jax.jit(jax.vmap(over_views, in_axes=(None, None, 0, 0)))(cams, origins, rotvecs, trans)
    assert batched.shape == (n, 2, s.window, s.window)
    one = jax.jit(frame)
    for k in range(n):
        for v, name in enumerate(("rear", "top")):
            ref = np.asarray(one(rig[name], origins[v], rotvecs[k], trans[k]))
            assert ref.max() > 0.99
            # float32 sums taken in another order under vmap: up to 3.8e-6 on an AMD EPYC CPU
            # (1e-6 had held on the machines before); a wrong batching is off by far more.
            np.testing.assert_allclose(np.asarray(batched[k, v]), ref, atol=2e-5)
    # The views differ (so a wrong stacking would be caught).
    assert np.abs(np.asarray(batched[0, 0]) - np.asarray(batched[0, 1])).max() > 0.5
    # Jacobians batch too: jacfwd under vmap over frames equals the per-frame jacfwd.
    jac_one = jax.jit(jax.jacfwd(lambda rv, t, cam, o: frame(cam, o, rv, t), argnums=(0, 1)))
    jac_b = jax.jit(jax.vmap(jax.jacfwd(lambda rv, t: frame(rig["top"], origins[1], rv, t), argnums=(0, 1))))
    Jb = jac_b(rotvecs, trans)
    for k in range(2):
        Jr, Jt = jac_one(rotvecs[k], trans[k], rig["top"], origins[1])
        np.testing.assert_allclose(np.asarray(Jb[0][k]), np.asarray(Jr), atol=1e-4)
        np.testing.assert_allclose(np.asarray(Jb[1][k]), np.asarray(Jt), atol=1e-4)
