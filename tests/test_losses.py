"""The paper's losses (eqs. 1–5) against an independent NumPy evaluation on whole images.

Ground truth: a synthetic session (masks drawn by OpenCV polygon fill, never by our
rasterizer); the projected mesh and tip vertex come from ``cv2.projectPoints``; the soft
silhouette over the whole 256² view is the dense SoftRas formula
(``soft_silhouette_reference``) rendered tile by tile. The equations are then evaluated
pixel by pixel in NumPy, with the weight map of eq. (2) written out here, and compared with
:meth:`autolabel.losses.FitProblem.loss`, which renders only a window (fast tiled path) and
carries the rest as a constant.
"""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autolabel import losses, synth
from autolabel.conventions import VIEWS
from autolabel.fit import stack
from autolabel.meshes import MeshArrays, builtin
from autolabel.rasterizer import Pose, SilhouetteSettings, so3_log, soft_silhouette_reference
from autolabel.rig import load_rig

FRAME = 2
THETAS = (45.0, 38.0)
TIP_OFFSETS = np.array([[1.5, -1.0], [0.7, 2.0]])  # detected tips are never exact
POSE_OFFSET = (np.array([0.04, -0.03, 0.05]), np.array([0.6, -0.4, 0.3]))  # rad, mm


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    truth = synth.make_session(tmp_path_factory.mktemp("loss_session"), "left", "thumb", "tap", FRAME + 1, rgb=False)
    rig = load_rig(truth.path / "rig.json")
    mesh = builtin("thumb")
    R, t = truth.rotation[FRAME], truth.translation[FRAME]
    dR = cv2.Rodrigues(POSE_OFFSET[0])[0]
    R_off = dR @ R  # a pose off the truth, so that every term is substantial
    t_off = t + POSE_OFFSET[1]
    return dict(truth=truth, rig=rig, mesh=mesh, arrays=MeshArrays.from_mesh(mesh),
                masks=truth.distal_mask[FRAME], tips=truth.tip_2d[FRAME] + TIP_OFFSETS, R=R_off, t=t_off)


def project_cv(cam, X):
    rvec = cv2.Rodrigues(np.asarray(cam.R, np.float64))[0]
    uv, _ = cv2.projectPoints(np.asarray(X, np.float64).reshape(-1, 1, 3), rvec, np.asarray(cam.t, np.float64),
                              np.asarray(cam.K, np.float64), np.asarray(cam.dist, np.float64))
    return uv.reshape(-1, 2)


def full_silhouette(cam, mesh, R, t, sigma=1.0, tile=64):
    """Render the dense soft silhouette over the whole view, ``(H, W)`` float64, tile by tile."""
    X = mesh.vertices @ R.T + t
    uv = jnp.asarray(project_cv(cam, X), jnp.float32)
    depth = jnp.asarray((X @ np.asarray(cam.R, np.float64).T + np.asarray(cam.t, np.float64))[:, 2], jnp.float32)
    faces = jnp.asarray(mesh.faces, jnp.int32)
    w, h = cam.image_size
    settings = SilhouetteSettings(sigma=sigma, window=tile)
    A = np.zeros((h, w))
    for v0 in range(0, h, tile):
        for u0 in range(0, w, tile):
            A[v0:v0 + tile, u0:u0 + tile] = np.asarray(
                soft_silhouette_reference(uv, faces, jnp.array([u0, v0], jnp.float32), settings, depth))
    return A


def paper_terms(A, mask, tip_est, tip_proj, theta, care=None):
    """Eqs. (1)–(4) for one view, pixel by pixel: ``(L_sil, L_dist, L_tips)``.

    ``care`` (optional, 0/1 per pixel) drops pixels from every term.
    """
    m = np.asarray(mask, np.float64)
    H, W = m.shape
    vv, uu = np.mgrid[0:H, 0:W]
    d = np.hypot(uu - tip_est[0], vv - tip_est[1])
    w = np.where(d < theta, np.exp(-d / theta), 1.0)  # eq. (2)
    c = np.ones_like(m) if care is None else care
    l_sil = np.sum((c * w * (A - m)) ** 2)  # eq. (1)
    cA, cm = c * A, c * m
    l_dist = np.sum((cA.sum(0) - cm.sum(0)) ** 2) / W + np.sum((cA.sum(1) - cm.sum(1)) ** 2) / H  # eq. (3)
    l_tips = float(np.sum((np.asarray(tip_proj) - np.asarray(tip_est)) ** 2))  # eq. (4)
    return l_sil, l_dist, l_tips


def reference(scene, masks, alpha, beta, cares=(None, None), target="binary"):
    """Eq. (5) and the per-view terms, all in NumPy."""
    rig, mesh, R, t = scene["rig"], scene["mesh"], scene["R"], scene["t"]
    total, terms = 0.0, []
    for j, v in enumerate(VIEWS):
        A = full_silhouette(rig[v], mesh, R, t)
        m = masks[j] if target == "binary" else losses.matched_target(masks[j], 1.0)
        tip_proj = project_cv(rig[v], R @ mesh.tip + t)[0]
        ls, ld, lt = paper_terms(A, m, scene["tips"][j], tip_proj, THETAS[j], cares[j])
        terms.append((ls, ld, lt))
        total += ls + alpha * ld + beta * lt
    return total, np.array(terms)


def ours(scene, views, settings, window):
    pose = Pose(so3_log(jnp.asarray(scene["R"], jnp.float32)), jnp.asarray(scene["t"], jnp.float32))
    cams = scene["rig"].stacked(VIEWS)
    sil = SilhouetteSettings(window=window)
    problem = losses.FitProblem(scene["arrays"], cams, views, settings, sil)
    L = float(problem.loss(pose))
    T = problem.terms(pose)
    return L, np.stack([np.asarray(T["silhouette"]), np.asarray(T["dist"]), np.asarray(T["tips"])], axis=1)


def targets(scene, masks, settings, window, scale=None, parity=0, full_masks=(None, None)):
    out = []
    for j in range(2):
        origin = None
        if scale is not None:
            ys, xs = np.nonzero(scene["masks"][j])
            c = np.array([(xs.min() + xs.max()) / 2.0, (ys.min() + ys.max()) / 2.0])
            origin = np.round(c - scale * (window - 1) / 2.0) + parity
        out.append(losses.prepare_view(masks[j], scene["tips"][j], THETAS[j], window, settings,
                                       origin=origin, scale=scale, full_mask=full_masks[j]))
    return stack(out)


# ----------------------------------------------------------------------------- eq. (1)-(5)


def test_total_loss_is_the_papers_equations_on_the_whole_image(scene):
    alpha, beta = 0.7, 0.3
    settings = losses.LossSettings(alpha=alpha, beta=beta, target="binary")
    views = targets(scene, scene["masks"], settings, window=96)
    assert np.all(np.asarray(views.scale) == 1)
    L_ref, terms_ref = reference(scene, scene["masks"], alpha, beta)
    L, terms = ours(scene, views, settings, window=96)
    assert terms_ref.min() > 1.0  # every term is substantial at this pose
    np.testing.assert_allclose(terms, terms_ref, rtol=2e-3)
    assert L == pytest.approx(L_ref, rel=2e-3)
    # The weights enter as in eq. (5): changing alpha and beta moves L by exactly their terms.
    s2 = losses.LossSettings(alpha=2.0, beta=5.0, target="binary")
    L2, _ = ours(scene, targets(scene, scene["masks"], s2, window=96), s2, window=96)
    expected = terms_ref[:, 0].sum() + 2.0 * terms_ref[:, 1].sum() + 5.0 * terms_ref[:, 2].sum()
    assert L2 == pytest.approx(expected, rel=2e-3)


def test_mask_outside_the_window_is_carried_by_the_constant(scene):
    """Mask pixels the window cannot see (a stray blob) still count in eqs. (1) and (3)."""
    masks = scene["masks"].copy()
    blob = np.zeros_like(masks[0])
    cv2.circle(blob.view(np.uint8), (20, 230), 6, 1, -1)
    masks[0] = masks[0] | blob
    settings = losses.LossSettings(alpha=0.7, beta=0.3, target="binary")
    views = stack([
        losses.prepare_view(masks[j], scene["tips"][j], THETAS[j], 96, settings,
                            origin=losses.choose_window(scene["masks"][j], 96)[0], scale=1)
        for j in range(2)
    ])
    o = np.asarray(views.origin[0])
    assert not (o[0] <= 20 <= o[0] + 95 and o[1] <= 230 <= o[1] + 95)  # the blob lies outside
    assert float(views.constant[0]) > 100.0
    L_ref, _ = reference(scene, masks, 0.7, 0.3)
    L, _ = ours(scene, views, settings, window=96)
    assert L == pytest.approx(L_ref, rel=2e-3)


def test_uncertain_pixels_leave_every_term(scene):
    """``full_mask`` + ``uncertain_beyond``: finger pixels beyond that fraction of θ drop out."""
    full = scene["truth"].distal_mask[FRAME]  # stands in for the uncut mask
    refined = np.stack([
        full[j] & (np.hypot(*(np.mgrid[0:256, 0:256][::-1] - scene["tips"][j][:, None, None])) <= 0.9 * THETAS[j])
        for j in range(2)
    ])
    settings = losses.LossSettings(alpha=0.7, beta=0.3, target="binary", uncertain_beyond=0.6)
    views = targets(scene, refined, settings, window=96, full_masks=full)
    cares = []
    for j in range(2):
        vv, uu = np.mgrid[0:256, 0:256]
        far = np.hypot(uu - scene["tips"][j][0], vv - scene["tips"][j][1]) > 0.6 * THETAS[j]
        cares.append(1.0 - (full[j] & far))
        assert (full[j] & far).sum() > 50  # something is left out
    L_ref, terms_ref = reference(scene, refined, 0.7, 0.3, cares=cares)
    L, terms = ours(scene, views, settings, window=96)
    np.testing.assert_allclose(terms, terms_ref, rtol=2e-3)
    assert L == pytest.approx(L_ref, rel=2e-3)
    L_paper, _ = reference(scene, refined, 0.7, 0.3)
    assert abs(L_paper - L_ref) > 0.05 * L_ref  # ... and that changes the loss


@pytest.mark.parametrize("target", ["binary", "matched"])
@pytest.mark.parametrize("parity", [0, 1])
def test_scale2_window_approximates_the_whole_image(scene, target, parity):
    """At pitch 2 each sample stands for 2×2 pixels: the terms stay close to the full image's.

    Point-sampling the silhouette at pitch 2 is a quadrature of sums concentrated on the
    contour. Against a binary target (box-averaged, so softened) the silhouette term comes
    out ~20–30 % low by construction; against the matched target within ~10 %. The
    distribution term (whole-silhouette sums) must agree to ~10 % and the tip term exactly.
    ``parity`` moves the window by one pixel: the result must not depend on it.
    """
    alpha, beta = 0.7, 0.3
    settings = losses.LossSettings(alpha=alpha, beta=beta, target=target)
    views = targets(scene, scene["masks"], settings, window=64, scale=2, parity=parity)
    L_ref, terms_ref = reference(scene, scene["masks"], alpha, beta, target=target)
    L, terms = ours(scene, views, settings, window=64)
    np.testing.assert_allclose(terms[:, 2], terms_ref[:, 2], rtol=2e-3)
    np.testing.assert_allclose(terms[:, 1], terms_ref[:, 1], rtol=0.15)
    np.testing.assert_allclose(terms[:, 0], terms_ref[:, 0], rtol=0.4 if target == "binary" else 0.2)
    assert L == pytest.approx(L_ref, rel=0.3 if target == "binary" else 0.12)


def _box_mean(img, centres_u, centres_v, s):
    """Mean of ``img`` (pixels as unit squares) over the ``s × s`` squares centred on the points."""

    def weights(centres, n):
        # Overlap of [c - s/2, c + s/2] with pixel k's [k - 1/2, k + 1/2].
        k = np.arange(n)
        lo = np.maximum(centres[:, None] - s / 2.0, k[None] - 0.5)
        hi = np.minimum(centres[:, None] + s / 2.0, k[None] + 0.5)
        return np.clip(hi - lo, 0.0, None)

    H, W = img.shape
    wu, wv = weights(centres_u, W), weights(centres_v, H)
    return (wv @ img @ wu.T) / (s * s), (img.sum(0) @ wu.T), (img.sum(1) @ wv.T)


@pytest.mark.parametrize("parity", [0, 1])
def test_scale2_targets_sit_where_the_samples_are(scene, parity):
    """Sample ``[i, j]`` is the view point ``origin + 2 (j, i)``.

    Its binary target must be the mask averaged over the 2×2-pixel square centred there, and
    the column / row targets the mask sums over that square's columns / rows. A half-pixel
    offset here shifts the optimum of eqs. (1) and (3) by half a pixel.
    """
    settings = losses.LossSettings(target="binary")
    views = targets(scene, scene["masks"], settings, window=64, scale=2, parity=parity)
    for j in range(2):
        o = np.asarray(views.origin[j], np.float64)
        cu, cv = o[0] + 2.0 * np.arange(64), o[1] + 2.0 * np.arange(64)
        mean, cols, rows = _box_mean(scene["masks"][j].astype(np.float64), cu, cv, 2)
        np.testing.assert_allclose(np.asarray(views.mask[j]), mean, atol=1e-6)
        np.testing.assert_allclose(np.asarray(views.col_target[j]), cols, atol=1e-3)
        np.testing.assert_allclose(np.asarray(views.row_target[j]), rows, atol=1e-3)


# ----------------------------------------------------------------------------- eq. (2)


@pytest.mark.parametrize("theta", [12.0, 40.0])
def test_weight_map_is_equation_2(theta):
    tip = np.array([100.3, 50.7])
    d = np.array([0.0, 0.25 * theta, 0.5 * theta, theta - 1e-3, theta + 1e-3, 1.5 * theta, 3 * theta])
    ang = np.linspace(0, 2 * np.pi, len(d), endpoint=False)
    u, v = tip[0] + d * np.cos(ang), tip[1] + d * np.sin(ang)
    w = losses.weight_map(u, v, tip, theta, losses.LossSettings())
    np.testing.assert_allclose(w[:4], np.exp(-d[:4] / theta), rtol=1e-5)
    assert w[0] == pytest.approx(1.0)
    assert w[3] == pytest.approx(np.exp(-1.0), rel=1e-4)  # d → θ⁻: e⁻¹, then a jump back to 1
    np.testing.assert_allclose(w[4:], 1.0)
    # Without a tip every pixel weighs 1.
    np.testing.assert_allclose(losses.weight_map(u, v, None, theta, losses.LossSettings()), 1.0)
    np.testing.assert_allclose(losses.weight_map(u, v, np.array([np.nan, 1.0]), theta, losses.LossSettings()), 1.0)


def test_tip_weight_map_peaks_at_the_tip():
    s = losses.LossSettings(weight="tip", tip_gain=2.0)
    tip = np.array([10.0, 10.0])
    theta = 30.0
    d = np.array([0.0, theta / 3.0, 3 * theta])
    w = losses.weight_map(tip[0] + d, np.full(3, tip[1]), tip, theta, s)
    np.testing.assert_allclose(w, 1.0 + 2.0 * np.exp(-(d**2) / (2 * (theta / 3) ** 2)), rtol=1e-5)
    assert w[0] == pytest.approx(3.0) and w[2] == pytest.approx(1.0, abs=1e-3)


def test_settings_reject_unknown_names():
    with pytest.raises(ValueError):
        losses.LossSettings(weight="gaussian")
    with pytest.raises(ValueError):
        losses.LossSettings(target="soft")


# ----------------------------------------------------------------------------- matched target


def test_matched_target_profile():
    """Deep inside 1, far outside 0, monotone across the edge, 0.75 on the boundary."""
    m = np.zeros((64, 64), bool)
    m[16:48, 20:44] = True
    for sigma in (0.5, 1.0, 2.0):
        mt = losses.matched_target(m, sigma)
        assert mt.dtype == np.float32 and mt.shape == m.shape
        assert mt[32, 32] == pytest.approx(1.0, abs=1e-6)
        assert mt[2, 2] == pytest.approx(0.0, abs=1e-6)
        row = mt[32, 32:64].astype(np.float64)  # centre → right edge (boundary at u = 43.5) → outside
        assert np.all(np.diff(row) <= 1e-7)
        # Pixel centres at signed distance ±(k + ½) from the boundary: 1 − (1 − sigmoid(±d²/σ))².
        for k in range(3):
            d = k + 0.5
            inside = 1 - (1 - 1 / (1 + np.exp(-d * d / sigma))) ** 2
            outside = 1 - (1 - 1 / (1 + np.exp(d * d / sigma))) ** 2
            assert mt[32, 43 - k] == pytest.approx(inside, abs=1e-4)
            assert mt[32, 44 + k] == pytest.approx(outside, abs=1e-4)
        # ... the profile of two layers meeting on the boundary, where it is 1 − (1 − ½)² = 0.75.
        assert mt[32, 43] > 0.75 > mt[32, 44]
    assert losses.matched_target(np.zeros((8, 8)), 1.0).max() == 0.0


def test_matched_target_is_a_closed_surface_silhouette():
    """A two-sided rectangle renders as its filled mask's matched target.

    Front and back layers, as on a closed mesh's contour; the binary mask differs from it by
    ~0.25 on the contour.
    """
    u0, u1, v0, v1 = 33.5, 93.5, 43.5, 83.5  # the rectangle's edges lie between pixel centres
    uv = jnp.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1]], jnp.float32)
    faces = jnp.array([[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]], jnp.int32)
    mask = np.zeros((128, 128), bool)
    mask[44:84, 34:94] = True  # pixel centres inside
    A = np.asarray(soft_silhouette_reference(uv, faces, jnp.zeros(2), SilhouetteSettings(sigma=1.0, window=128)))
    mt = losses.matched_target(mask, 1.0)
    # Profiles across the four edges, away from the diagonal the two triangles share.
    for sl in [(64, slice(24, 44)), (64, slice(84, 104)), (slice(34, 54), 64), (slice(74, 94), 64)]:
        assert np.abs(A[sl] - mt[sl]).max() < 0.02
        assert np.abs(A[sl] - mask[sl]).max() > 0.15
    assert A[64, 34] == pytest.approx(mt[64, 34], abs=0.02)


# ----------------------------------------------------------------------------- robustness


def test_residuals_are_finite_for_an_empty_mask(scene):
    empty = np.zeros((256, 256), bool)
    settings = losses.LossSettings()
    views = stack([losses.prepare_view(empty, None, 40.0, 64, settings) for _ in range(2)])
    assert float(views.tip_valid.sum()) == 0.0
    pose = Pose(so3_log(jnp.asarray(scene["R"], jnp.float32)), jnp.asarray(scene["t"], jnp.float32))
    cams = scene["rig"].stacked(VIEWS)
    sil = SilhouetteSettings()
    problem = losses.FitProblem(scene["arrays"], cams, views, settings, sil)
    f = lambda d: problem.residuals(pose.retract(d))  # noqa: E731
    r = f(jnp.zeros(6))
    J = jax.jacfwd(f)(jnp.zeros(6))
    assert np.all(np.isfinite(np.asarray(r))) and np.all(np.isfinite(np.asarray(J)))
    assert np.isfinite(float(problem.loss(pose)))


def test_prepare_view_validates_shapes():
    with pytest.raises(ValueError):
        losses.prepare_view(np.zeros((4, 64, 64)), None, 40.0, 64)
    with pytest.raises(ValueError):
        losses.prepare_view(np.zeros(64), None, 40.0, 64)
    with pytest.raises(ValueError):
        losses.prepare_view(np.zeros((64, 64, 3)), None, 40.0, 64)
    t = losses.prepare_view(np.zeros((100, 80), bool), None, 40.0, 32)
    assert t.mask.shape == (32, 32) and t.weight.shape == (32, 32) and t.col_target.shape == (32,)
    assert tuple(np.asarray(t.image_size)) == (80, 100)


def test_tip_weight_of_vertex_tips():
    # The tip residual is sqrt(β)·(projected − detected), with β_vertex where the detected
    # tip is the projected vertex itself.
    mask = np.zeros((64, 64), bool)
    mask[20:40, 10:50] = True
    A = jnp.zeros((32, 32), jnp.float32)
    proj = jnp.asarray([13.0, 34.0], jnp.float32)
    for on_vertex, expected in ((False, 0.5), (True, 2.0)):
        s = losses.LossSettings(beta=0.25, beta_vertex=4.0)
        t = losses.prepare_view(mask, (10.0, 30.0), 20.0, 32, s, tip_on_vertex=on_vertex)
        r = losses.view_residuals(A, proj, t, s)
        np.testing.assert_allclose(r[-2:], expected * np.array([3.0, 4.0]), rtol=1e-6)
    # Without beta_vertex every tip weighs sqrt(β).
    s = losses.LossSettings(beta=0.25)
    t = losses.prepare_view(mask, (10.0, 30.0), 20.0, 32, s, tip_on_vertex=True)
    np.testing.assert_allclose(losses.view_residuals(A, proj, t, s)[-2:], [1.5, 2.0], rtol=1e-6)
