"""Fingertip detection and the distal cut (paper 3.2.2) on masks drawn from known geometry.

Ground truth comes from :func:`autolabel.synth.make_session`: masks of the whole finger drawn
by OpenCV polygon fill, the projected tip vertex (``tip_2d``) and the mask of the distal
phalanx alone (``distal_mask``). Two truths of the tip are used:

* the *vertex*: the mesh's tip vertex projected. It lies on the silhouette's contour only
  when the phalanx is seen side-on; a phalanx pointing toward the camera puts it inside (the
  synthetic right thumb in the rear view: 5-7 px inside in every frame).
* the *contour tip*: the point where the projected phalanx axis (projected DIP-end centre
  → projected tip vertex) leaves the true distal silhouette, i.e. the silhouette point
  farthest along the axis: what a 2D heuristic can find. Computed here from the truth alone.

The cut's figures are session pixel-count ratios per view: kept = |refined ∧ distal| /
|distal| and removed = 1 − |refined ∧ rest| / |rest|, rest = full mask ∖ distal.
"""

from __future__ import annotations

import dataclasses
import functools
import json

import cv2
import numpy as np
import pytest

from autolabel import geometry, settings, synth, tips
from autolabel.conventions import MIN_FINGER_AREA_PX, VIEWS
from autolabel.meshes import builtin
from autolabel.rig import load_rig

COMBOS = [("left", "thumb"), ("right", "thumb"), ("left", "index"), ("right", "index")]
N_FRAMES = 24  # one tap: down, press, up
#: The combination whose rear view sees the phalanx nearly end-on (see the module docstring).
END_ON = ("right", "thumb", "rear")


def contour_tip(distal: np.ndarray, tip_uv: np.ndarray, dip_uv: np.ndarray) -> np.ndarray:
    """Where the ray from ``dip_uv`` through ``tip_uv`` last leaves ``distal`` (to 0.05 px)."""
    a = tip_uv - dip_uv
    n = np.linalg.norm(a)
    a = a / n
    s = np.arange(-n, n + 400.0, 0.05)
    p = dip_uv + s[:, None] * a
    iu, iv = np.round(p[:, 0]).astype(int), np.round(p[:, 1]).astype(int)
    h, w = distal.shape
    ok = (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
    inside = np.zeros(len(s), bool)
    inside[ok] = distal[iv[ok], iu[ok]]
    k = np.nonzero(inside[:-1] & ~inside[1:])[0][-1]
    return 0.5 * (p[k] + p[k + 1])


def _read_masks(path, n):
    return [
        {v: cv2.imread(str(path / "masks" / v / f"{i:06d}.png"), cv2.IMREAD_GRAYSCALE) > 0 for v in VIEWS}
        for i in range(n)
    ]


#: Steps 1-6 alone: the contour tip, before the two-view vertex correction (step 7).
CONTOUR_ONLY = tips.TipSettings(vertex_min_px=None)


def _evaluate(path, hand, digit):
    """Evaluate the detections (two-view θ) against the truth, every frame and view of a session.

    ``err_contour`` is the contour tip of steps 1-6 (vertex correction off) against the true
    contour tip; everything else is the final detection (with the correction).
    """
    truth = synth.load_truth(path)
    rig = load_rig(path / "rig.json")
    mesh = builtin(digit)
    frames = _read_masks(path, len(truth.stems))
    out = {v: dict(err_vertex=[], err_contour=[], inside=[], axis_deg=[], kept=0, distal=0, rest_kept=0,
                   rest=0, results=[]) for v in VIEWS}
    for i, masks in enumerate(frames):
        contour, X = tips.detect_tips(masks, rig, hand, digit, mesh.length_mm, CONTOUR_ONLY)
        results, _ = tips.correct_vertices(contour, rig, X, mesh.length_mm, digit=digit)  # = detect_tips' default
        dip = {v: synth.project_cv(rig[v], truth.translation[i][None])[0][0] for v in VIEWS}
        for j, v in enumerate(VIEWS):
            r, o = results[v], out[v]
            o["results"].append(r)
            vertex = truth.tip_2d[i, j]
            ct = contour_tip(truth.distal_mask[i, j], vertex, dip[v])
            o["inside"].append(float(np.hypot(*(ct - vertex))))
            if r.tip_uv is None:
                o["err_vertex"].append(np.inf)
                o["err_contour"].append(np.inf)
                continue
            o["err_vertex"].append(float(np.hypot(*(r.tip_uv - vertex))))
            o["err_contour"].append(float(np.hypot(*(contour[v].tip_uv - ct))))
            axis = (vertex - dip[v]) / np.linalg.norm(vertex - dip[v])
            o["axis_deg"].append(float(np.degrees(np.arccos(np.clip(axis @ r.axis_uv, -1.0, 1.0)))))
            distal = truth.distal_mask[i, j]
            rest = masks[v] & ~distal
            o["kept"] += int((r.refined & distal).sum())
            o["distal"] += int(distal.sum())
            o["rest_kept"] += int((r.refined & rest).sum())
            o["rest"] += int(rest.sum())
    for o in out.values():
        for k in ("err_vertex", "err_contour", "inside", "axis_deg"):
            o[k] = np.asarray(o[k])
    return out


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    """Clean and noisy tap sessions for the four hand/digit combinations, evaluated once."""
    root = tmp_path_factory.mktemp("tips")
    out = {}
    for hand, digit in COMBOS:
        for noisy in (False, True):
            path = root / f"{hand}_{digit}{'_noisy' if noisy else ''}"
            synth.make_session(
                path, hand, digit, motion="tap", n_frames=N_FRAMES, rgb=False, seed=0,
                noise=synth.MaskNoise() if noisy else None,
            )
            out[hand, digit, noisy] = _evaluate(path, hand, digit)
            out[hand, digit, noisy]["path"] = path
    return out


def _fmt(e):
    return f"median {np.median(e):.2f} px, p90 {np.percentile(e, 90):.2f} px, max {np.max(e):.2f} px"


@pytest.mark.parametrize("hand,digit", COMBOS)
@pytest.mark.parametrize("view", VIEWS)
def test_tip_on_contour(sessions, hand, digit, view):
    """Steps 1-6 find the contour point at the end of the phalanx axis."""
    e = sessions[hand, digit, False][view]["err_contour"]
    if (hand, digit, view) == END_ON:
        # The middle phalanx projects right behind the distal one and the part around the
        # tip loses the distal axis: over 10 seeds the median was 0.7-3.2 px, max up to 12 px.
        # (The final tip is inside, on the vertex: test_tip_near_projected_vertex.)
        assert np.median(e) <= 4.0 and np.max(e) <= 15.0, f"{hand} {digit} {view}: {_fmt(e)}"
        return
    # Over 10 seeds (24-frame taps) the worst session had median 1.7, p90 2.4, max 4.3 px.
    assert np.median(e) <= 2.0 and np.percentile(e, 90) <= 2.5 and np.max(e) <= 5.0, \
        f"{hand} {digit} {view}: {_fmt(e)}"


@pytest.mark.parametrize("hand,digit", COMBOS)
@pytest.mark.parametrize("view", VIEWS)
def test_tip_near_projected_vertex(sessions, hand, digit, view):
    """Where the tip vertex projects onto the contour (within 1 px), the tip is near it."""
    s = sessions[hand, digit, False][view]
    if (hand, digit, view) == END_ON:
        # End-on: the vertex projects inside the silhouette, farther than a contour point can
        # reach; the two-view correction (the 3D axis, a spherical tip cap) puts the tip on it.
        # Measured median 1.1, p90 1.9, max 2.4 px (the contour tip of steps 1-6: median 5.3,
        # p90 6.7 px).
        assert np.median(s["inside"]) > 3.0, f"vertex inside by {_fmt(s['inside'])}"
        e = s["err_vertex"]
        assert np.median(e) <= 2.0 and np.percentile(e, 90) <= 4.0 and np.max(e) <= 6.0, \
            f"{hand} {digit} {view}: {_fmt(e)}"
        return
    side_on = s["inside"] <= 1.0
    e = s["err_vertex"][side_on]
    if len(e) < 3:
        pytest.skip(f"{side_on.sum()} frames with the vertex on the contour")
    assert np.median(e) <= 2.0 and np.max(e) <= 3.0, f"{hand} {digit} {view}: {_fmt(e)}"


@pytest.mark.parametrize("hand,digit", COMBOS)
@pytest.mark.parametrize("view", VIEWS)
def test_cut_keeps_distal_removes_rest(sessions, hand, digit, view):
    """The disc cut keeps ≥ 95 % of the distal phalanx and removes ≥ 90 % of the rest."""
    s = sessions[hand, digit, False][view]
    kept = s["kept"] / s["distal"]
    removed = 1.0 - s["rest_kept"] / s["rest"]
    assert kept >= 0.95, f"kept {kept:.3f}"
    if (hand, digit, view) == END_ON:
        # A disc around the tip of a phalanx seen end-on also covers the middle phalanx,
        # which projects right behind it; even θ from the true pose removes only ~0.9 of it.
        # Over 10 seeds the session ratio was 0.73-0.82 with θ from the unforeshortened
        # length; the corrected view's θ reaches the projected DIP end instead.
        assert removed >= 0.80, f"removed {removed:.3f}"
    else:
        assert removed >= 0.90, f"removed {removed:.3f}"


@pytest.mark.parametrize("hand,digit", COMBOS)
def test_noisy_masks(sessions, hand, digit):
    """Segmenter-like masks (warped boundary, grown or eroded, blobs, holes) still give tips."""
    for view in VIEWS:
        s = sessions[hand, digit, True][view]
        assert np.all(np.isfinite(s["err_vertex"])), f"{view}: a frame without a tip"
        if (hand, digit, view) == END_ON:
            # The corrected tip against the vertex, seed 0: median 4.4, p90 6.5 px (6.2 with the
            # midpoint triangulation of before; seeds 0-9 spread either way by more). The contour
            # tip of steps 1-6 alone: median 5.6, p90 9.2 px, which these bounds refuse.
            e = s["err_vertex"]
            assert np.median(e) <= 4.8 and np.percentile(e, 90) <= 7.0, f"{hand} {digit} {view}: {_fmt(e)}"
            continue
        e = s["err_contour"]
        assert np.median(e) <= 3.5 and np.percentile(e, 90) <= 6.5, f"{hand} {digit} {view}: {_fmt(e)}"


@pytest.mark.parametrize("hand,digit", COMBOS)
def test_distal_only_masks(sessions, hand, digit):
    """Masks of the distal phalanx alone (the paper's segmenter output) work as well."""
    path = sessions[hand, digit, False]["path"]
    truth = synth.load_truth(path)
    rig = load_rig(path / "rig.json")
    length = builtin(digit).length_mm
    err = {v: [] for v in VIEWS}
    err_vertex = []
    for i in range(len(truth.stems)):
        masks = {v: truth.distal_mask[i, j] for j, v in enumerate(VIEWS)}
        contour, X = tips.detect_tips(masks, rig, hand, digit, length, CONTOUR_ONLY)
        results, _ = tips.correct_vertices(contour, rig, X, length, digit=digit)
        for j, v in enumerate(VIEWS):
            dip = synth.project_cv(rig[v], truth.translation[i][None])[0][0]
            ct = contour_tip(truth.distal_mask[i, j], truth.tip_2d[i, j], dip)
            err[v].append(np.hypot(*(contour[v].tip_uv - ct)))
            if (hand, digit, v) == END_ON:
                err_vertex.append(np.hypot(*(results[v].tip_uv - truth.tip_2d[i, j])))
            assert results[v].refined.sum() >= 0.95 * masks[v].sum()
    for v in VIEWS:
        e = np.asarray(err[v])
        # Measured medians 0.4–1.7 px, except the rear right thumb (pointing at the camera,
        # its tip end seen nearly end-on): 2.1 px on the smoothed tap trajectory.
        assert np.median(e) <= 2.5 and np.max(e) <= 3.0, f"{v}: {_fmt(e)}"
    if err_vertex:
        # The corrected end-on tip against the vertex (the contour tip: 5-7 px off); without
        # the middle phalanx the chords see the whole part: measured median 3.1, max 5.7 px.
        e = np.asarray(err_vertex)
        assert np.median(e) <= 3.5 and np.max(e) <= 6.5, f"vertex: {_fmt(e)}"


@pytest.mark.parametrize("hand,digit", COMBOS)
@pytest.mark.parametrize("view", VIEWS)
def test_axis_points_along_the_phalanx(sessions, hand, digit, view):
    """``axis_uv`` is the distal phalanx's image direction, DIP → tip (projected truth)."""
    s = sessions[hand, digit, False][view]
    dirs = np.array([r.axis_uv for r in s["results"]])
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0)
    a = s["axis_deg"]
    msg = f"axis error median {np.median(a):.1f}°, max {np.max(a):.1f}°"
    if (hand, digit, view) == END_ON:
        # The refined mask holds much of the middle phalanx (see the cut test): only the sign.
        assert np.max(a) < 60.0, msg
    else:
        # Over seeds 0-5 the worst view (left thumb, rear) had median 9°, max 12°.
        assert np.median(a) <= 10.0 and np.max(a) <= 20.0, msg


# ----------------------------------------------------------------------------- small cases


def bar(h=40, w=60, rows=(15, 25), cols=(5, 50)):
    m = np.zeros((h, w), bool)
    m[rows[0]:rows[1], cols[0]:cols[1]] = True
    return m


@pytest.mark.parametrize("shift", [(37, 21), (-40, -30)])
def test_detection_moves_with_the_finger(sessions, shift):
    """A finger moved in the view (away from its borders) gives the same tip, moved.

    The detector works on the mask's neighbourhood; where that sits in the view changes nothing.
    """
    path = sessions["right", "index", True]["path"]
    du, dv = shift
    for v in VIEWS:
        for stem in ("000003", "000007"):
            mask = cv2.imread(str(path / "masks" / v / f"{stem}.png"), cv2.IMREAD_GRAYSCALE) > 0
            canvas = np.zeros((mask.shape[0] + 100, mask.shape[1] + 100), bool)
            canvas[50:-50, 50:-50] = mask
            moved = np.roll(canvas, (dv, du), axis=(0, 1))
            a = tips.detect_tip(canvas, v, "right", "index", theta_px=40.0)
            b = tips.detect_tip(moved, v, "right", "index", theta_px=40.0)
            assert a.ok and b.ok
            np.testing.assert_allclose(b.tip_uv, a.tip_uv + (du, dv), atol=1e-6)
            np.testing.assert_array_equal(b.refined, np.roll(a.refined, (dv, du), axis=(0, 1)))
            np.testing.assert_allclose(b.candidates, a.candidates + (du, dv), atol=1e-6)


def test_empty_and_tiny_masks_give_reasons():
    r = tips.detect_tip(np.zeros((50, 50), bool), "rear", "left", "thumb")
    assert r.tip_uv is None and r.reason == "no finger" and not r.refined.any()
    assert r.refined.shape == (50, 50) and not r.ok
    tiny = np.zeros((50, 50), np.uint8)
    tiny[10:12, 10:13] = 255
    r = tips.detect_tip(tiny, "top", "right", "index")
    assert r.tip_uv is None and r.reason.startswith("mask too small")
    for bad in (np.zeros(5), np.zeros((0, 4)), None):
        r = tips.detect_tip(bad, "top", "right", "index")
        assert r.tip_uv is None and r.reason


def test_unknown_rule_and_bad_theta_give_reasons():
    r = tips.detect_tip(bar(), "side", "left", "thumb")
    assert r.tip_uv is None and "no direction rule" in r.reason
    r = tips.detect_tip(bar(), "rear", "left", "thumb", theta_px=float("nan"))
    assert r.tip_uv is None and "theta" in r.reason

    def broken(uv):
        raise RuntimeError("boom")

    r = tips.detect_tip(bar(), "rear", "left", "thumb", theta_px=broken)
    assert r.tip_uv is None and "boom" in r.reason


@pytest.mark.parametrize(
    "direction,expected",
    [("left", (4.5, 19.5)), ("right", (49.5, 19.5)), ("up", None), ("down-right", (49.5, 19.5))],
)
def test_direction_rule_picks_the_extreme_crossing(direction, expected):
    """A bar: the paper's curve is its midline and crosses the contour at both ends."""
    settings = tips.TipSettings(directions={("rear", "*", "*"): direction}, local_refits=0)
    r = tips.detect_tip(bar(), "rear", "left", "index", settings, theta_px=10.0)
    assert r.ok and r.candidates.shape == (2, 2)
    np.testing.assert_allclose(np.sort(r.candidates[:, 0]), [4.5, 49.5], atol=1e-3)
    if expected is None:  # "up" ties the two ends; either is a crossing of the midline
        assert np.isclose(r.tip_uv[1], 19.5, atol=1e-3)
    else:
        np.testing.assert_allclose(r.tip_uv, expected, atol=1e-3)
    assert r.refined.sum() < bar().sum() and r.refined[np.round(r.tip_uv[1]).astype(int), :].any()


def test_bounding_box_orientation_chooses_the_curve():
    wide = bar()
    tall = wide.T.copy()
    assert tips.fit_curve(wide).along == "u"
    assert tips.fit_curve(tall).along == "v"
    r = tips.detect_tip(tall, "rear", "left", "index", tips.TipSettings(local_refits=0), theta_px=8.0)
    np.testing.assert_allclose(r.tip_uv, (19.5, 49.5), atol=1e-3)  # "down": the bar's bottom edge


def test_refit_follows_a_bent_finger():
    """An L-shaped finger: the whole-mask curve misses the tip, the local refit finds it."""
    m = np.zeros((120, 120), bool)
    m[10:90, 50:66] = True  # proximal part, vertical
    cv2.ellipse(m.view(np.uint8), (40, 92), (26, 8), 0, 0, 360, 1, -1)  # distal part, to the left
    m = m.astype(bool)
    truth = np.array([40 - 26 - 0.5, 92.0])  # the left end of the ellipse, on the pixel edge
    paper = tips.detect_tip(m, "rear", "left", "thumb", tips.TipSettings(local_refits=0), theta_px=32.0)
    ours = tips.detect_tip(m, "rear", "left", "thumb", theta_px=32.0)
    assert np.hypot(*(ours.tip_uv - truth)) < 1.5, ours.tip_uv
    assert np.hypot(*(paper.tip_uv - truth)) > np.hypot(*(ours.tip_uv - truth))


def test_clean_mask_keeps_one_component_and_fills_holes():
    m = bar()
    m[20, 20] = False  # a hole
    m[2:8, 2:8] = True  # a second, smaller component
    out, warnings = tips.clean_mask(m, warn_fraction=0.05)
    assert out[20, 20] and not out[2:8, 2:8].any() and out.sum() == bar().sum()
    assert len(warnings) == 1 and "36" in warnings[0]
    out, _ = tips.clean_mask(m, hint_uv=(3, 3))
    assert out.sum() == 36
    r = tips.detect_tip(m, "rear", "left", "thumb", tips.TipSettings(warn_fraction=0.05), theta_px=10.0)
    assert r.ok and r.warnings and not r.refined[2:8, 2:8].any()


def test_disc_cut_keeps_the_component_at_the_tip():
    m = np.zeros((40, 40), bool)
    m[10:30, 5:10] = True
    m[10:30, 14:19] = True  # a second finger inside the disc but apart
    cut = tips.disc_cut(m, np.array([7.0, 9.5]), 12.0)
    assert cut[10:22, 5:10].all() and not cut[:, 14:].any()
    assert not cut[22:, :].any()  # beyond the radius


def test_principal_axis_and_settings():
    m = np.zeros((60, 60), bool)
    for k in range(40):
        m[10 + k, 10 + k // 2] = m[10 + k, 11 + k // 2] = True
    c, d = tips.principal_axis(m, "up")
    assert d[1] < 0 and abs(d[0] / d[1] - 0.5) < 0.05
    _, d2 = tips.principal_axis(m, "down")
    np.testing.assert_allclose(d2, -d)
    s = tips.TipSettings(directions={("rear", "*", "*"): "left", ("rear", "right", "*"): "right"},
                         theta_px={"top": 30})
    assert s.direction("rear", "right", "index") == "right" and s.direction("rear", "left", "thumb") == "left"
    assert s.theta_for("top") == 30.0 and s.theta_for("rear") is None
    same = tips.TipSettings(directions=[(("rear", "*", "*"), "left"), (("rear", "right", "*"), "right")],
                            theta_px=[("top", 30.0)])
    assert s == same and hash(s) == hash(same)  # mappings and pair lists are one value
    assert s != tips.TipSettings(theta_px={"top": 31})
    d = tips.TipSettings()
    assert d.direction("rear", "left", "thumb") == "down-left" and d.direction("top", "right", "index") == "up"
    assert d.direction("rear", "right", "index") == "down"
    with pytest.raises(ValueError):
        tips.TipSettings(directions={("rear", "left", "thumb"): "sideways"})
    with pytest.raises(ValueError):
        tips.TipSettings(directions={("rear", "left", "thumb"): "left-right"})
    with pytest.raises(ValueError):
        tips.TipSettings(theta_px={"rear": -1})
    with pytest.raises(ValueError):
        tips.TipSettings(theta_factor=0.0)
    with pytest.raises(ValueError):
        tips.TipSettings(max_theta_ratio=0.5)
    with pytest.raises(ValueError):
        tips.TipSettings(max_ray_gap_mm=-1.0)
    assert d.min_area_px == MIN_FINGER_AREA_PX


def test_settings_round_trip():
    """Settings written with ``settings.to_dict`` (JSON types) read back equal."""
    for s in (
        tips.TipSettings(),
        tips.TipSettings(directions={("rear", "*", "*"): "left", ("top", "right", "index"): (0.3, -1.0)},
                         theta_px={"top": 30, "rear": None}, theta_factor=1.25, vertex_min_px=None,
                         chord_axis_views=("rear", "top"), max_ray_gap_mm=5.0, max_theta_ratio=2.0),
    ):
        back = settings.from_dict(tips.TipSettings, settings.to_dict(s))
        assert back == s and hash(back) == hash(s)
        assert settings.from_dict(tips.TipSettings, json.loads(json.dumps(settings.to_dict(s)))) == s


def test_theta_and_triangulation():
    rig = synth.paper_rig()
    point = np.array([4.0, -60.0, 12.0])
    uv = {v: synth.project_cv(rig[v], point[None])[0][0] for v in VIEWS}
    cams = [rig[v] for v in VIEWS]
    X, gap = geometry.triangulate(cams, np.stack([uv[v] for v in VIEWS]))
    assert X is not None
    np.testing.assert_allclose(X, point, atol=1e-3)
    assert gap < 1e-3
    X1, gap1 = geometry.triangulate(cams, np.stack([uv["rear"], np.full(2, np.nan)]))
    assert X1 is None and np.isnan(gap1)
    for v in VIEWS:
        cam = rig[v]
        R, t, K = (np.asarray(a, float) for a in (cam.R, cam.t, cam.K))
        depth = (R @ point + t)[2]
        expected = 1.1 * 0.5 * (K[0, 0] + K[1, 1]) * 20.0 / depth
        assert np.isclose(tips.default_theta(cam, 20.0, tip_mm=point), expected)
    # The top view's rays fall steeply: its tip's ray is followed to z = 10 mm.
    top = rig["top"]
    on_plane = np.array([4.0, -60.0, tips.SCREEN_REF_Z_MM])
    uv_top = synth.project_cv(top, on_plane[None])[0][0]
    assert np.isclose(tips.default_theta(top, 20.0, uv_top), tips.default_theta(top, 20.0, tip_mm=on_plane))
    # The rear view's are too shallow for that: the typical tip's (the reference's) depth is used.
    rear = rig["rear"]
    ref = rig.phone.screen_centre_mm + (0.0, 0.0, tips.SCREEN_REF_Z_MM)
    R, t, K = (np.asarray(a, float) for a in (rear.R, rear.t, rear.K))
    expected = 1.1 * 0.5 * (K[0, 0] + K[1, 1]) * 20.0 / (R @ ref + t)[2]
    assert np.isclose(tips.default_theta(rear, 20.0, uv["rear"], reference_mm=ref), expected)
    assert np.isclose(tips.default_theta(rear, 20.0, reference_mm=ref), expected)
    # Without a reference or a usable tip there is no depth: the fallback.
    assert tips.default_theta(rear, 20.0, uv["rear"], fallback_px=33.0) == 33.0
    # A θ function of the tip is called with the tip found.
    seen = []
    r = tips.detect_tip(bar(), "rear", "left", "thumb", theta_px=lambda p: seen.append(p) or 9.0)
    assert r.theta_px == 9.0 and np.allclose(seen[-1], r.tip_uv)
    # Fixed per-view θ wins over the argument.
    r = tips.detect_tip(bar(), "rear", "left", "thumb", tips.TipSettings(theta_px={"rear": 7.0}), theta_px=20.0)
    assert r.theta_px == 7.0 and r.refined[:, 12:].sum() == 0


def test_single_view_theta_function(tmp_path):
    """detect_tip with θ from one view (no triangulation) still finds the tip."""
    path = tmp_path / "one"
    synth.make_session(path, "right", "index", motion="tap", n_frames=4, rgb=False)
    truth = synth.load_truth(path)
    rig = load_rig(path / "rig.json")
    ref = rig.phone.screen_centre_mm + (0.0, 0.0, tips.SCREEN_REF_Z_MM)
    for i, masks in enumerate(_read_masks(path, 4)):
        for j, v in enumerate(VIEWS):
            theta = functools.partial(tips.default_theta, rig[v], builtin("index").length_mm, reference_mm=ref)
            r = tips.detect_tip(masks[v], v, "right", "index", theta_px=theta)
            assert r.ok and np.hypot(*(r.tip_uv - truth.tip_2d[i, j])) < 3.0


def test_single_view_theta_comes_from_the_rigs_phone(sessions):
    """With one view, detect_tips takes the typical depth from ``rig.phone``'s screen centre."""
    path = sessions["right", "index", False]["path"]
    rig = load_rig(path / "rig.json")
    length = builtin("index").length_mm
    mask = _read_masks(path, 1)[0]["rear"]
    phone = rig.phone
    moved = dataclasses.replace(rig, phone=dataclasses.replace(
        phone, screen_origin_mm=tuple(np.add(phone.screen_origin_mm, (0.0, -30.0, 0.0)))))
    cam = rig["rear"]
    R, t, K = (np.asarray(a, float) for a in (cam.R, cam.t, cam.K))
    thetas = []
    for r_, factor in ((rig, 1.1), (moved, 1.1), (rig, 1.3)):
        results, X = tips.detect_tips({"rear": mask}, r_, "right", "index", length,
                                      tips.TipSettings(theta_factor=factor))
        assert X is None and results["rear"].ok
        ref = r_.phone.screen_centre_mm + (0.0, 0.0, tips.SCREEN_REF_Z_MM)
        # The rear view's rays are shallow, so θ is the reference's: factor · f · L / depth.
        expected = factor * 0.5 * (K[0, 0] + K[1, 1]) * length / (R @ ref + t)[2]
        assert np.isclose(results["rear"].theta_px, expected), (results["rear"].theta_px, expected)
        thetas.append(results["rear"].theta_px)
    assert thetas[1] < thetas[0] - 3.0  # a screen 30 mm farther from the rear camera: a smaller θ


def test_theta_factor_reaches_the_vertex_correction(sessions):
    """``TipSettings.theta_factor`` sets the tip cap's image radius that gates the correction."""
    path = sessions[END_ON[0], END_ON[1], False]["path"]
    rig = load_rig(path / "rig.json")
    length = builtin(END_ON[1]).length_mm
    corrected = {}
    for factor in (0.05, 1.1, 1e3):
        s = tips.TipSettings(theta_factor=factor)
        n = 0
        for masks in _read_masks(path, N_FRAMES):
            # The same contour tips and θ for every factor: only the correction's gate differs.
            contour, X = tips.detect_tips(masks, rig, END_ON[0], END_ON[1], length, CONTOUR_ONLY)
            results, X2 = tips.correct_vertices(contour, rig, X, length, s, END_ON[1])
            if results[END_ON[2]].on_vertex:
                n += 1
            else:
                assert X2 is X and all(results[v] is contour[v] for v in VIEWS)
        corrected[factor] = n
    # The default corrects most frames of this end-on view; a huge factor shrinks the cap's
    # radius (tip_radius_factor_for / factor · θ) below any silhouette-tip shift, a tiny one accepts every shift.
    assert corrected[1.1] >= N_FRAMES // 2, corrected
    assert corrected[1e3] == 0, corrected
    assert corrected[0.05] >= corrected[1.1], corrected


def test_detect_tips_is_its_two_passes_of_detect_tip(sessions):
    """``detect_tips`` (which cleans each mask once for both θ passes) equals ``detect_tip`` run twice.

    The reference is the documented procedure built from the public functions: a first pass
    with θ from one view, the tip triangulated, a second pass with θ from its depth. A disc
    touching the finger in the top view, of radii from a finger's width to a palm's, is cut
    away in both passes, in neither, or (θ differing between them) in the first only: a
    second pass that reused the first's crossings on the uncut mask would then differ.
    """
    hand, digit = "left", "index"
    path = sessions[hand, digit, True]["path"]
    rig, length = load_rig(path / "rig.json"), builtin(digit).length_mm
    settings = CONTOUR_ONLY
    ref = np.asarray(rig.phone.screen_centre_mm, float) + (0.0, 0.0, tips.SCREEN_REF_Z_MM)

    def theta(view, uv=None, tip_mm=None):
        return tips.default_theta(rig[view], length, uv, tip_mm=tip_mm, reference_mm=ref,
                                  factor=settings.theta_factor, fallback_px=settings.theta_fallback_px)

    def was_cut(result):
        return any("cut away" in w for w in result.warnings)

    outcomes = set()
    for finger in _read_masks(path, N_FRAMES)[::4]:
        vs, us = np.nonzero(finger["top"])
        centre = (int(us.mean()) + 40, int(vs.max()))  # beside the finger, toward the hand
        for radius in [None, *range(30, 75, 4)]:
            masks = dict(finger)
            if radius is not None:
                masks["top"] = cv2.circle(finger["top"].astype(np.uint8), centre, radius, 1, -1).astype(bool)
            got, _ = tips.detect_tips(masks, rig, hand, digit, length, settings)
            first = {v: tips.detect_tip(m, v, hand, digit, settings, theta_px=functools.partial(theta, v))
                     for v, m in masks.items()}
            X1, gap = geometry.triangulate([rig[v] for v in VIEWS], np.stack([first[v].tip_uv for v in VIEWS]))
            if X1 is None or not gap <= settings.max_ray_gap_mm:
                continue
            want = {v: tips.detect_tip(m, v, hand, digit, settings, theta_px=theta(v, tip_mm=X1))
                    for v, m in masks.items()}
            ratios = [theta(v, tip_mm=X1) / first[v].theta_px for v in VIEWS]
            if not all(1 / settings.max_theta_ratio <= q <= settings.max_theta_ratio for q in ratios):
                want = first  # the triangulated point is not believed: no second pass
            for v in VIEWS:
                assert want[v].ok and got[v].ok
                np.testing.assert_array_equal(got[v].tip_uv, want[v].tip_uv)
                np.testing.assert_array_equal(got[v].refined, want[v].refined)
                assert got[v].theta_px == want[v].theta_px and got[v].warnings == want[v].warnings
            outcomes.add((was_cut(first["top"]), was_cut(want["top"])))
    assert {(False, False), (True, True)} <= outcomes and outcomes - {(False, False), (True, True)}, outcomes


def test_thumb_cap_radius_brings_end_on_tips_nearer_the_vertex(tmp_path):
    """A thumb's tip cap at ``tip_radius_factor_thumb`` puts the end-on view's tips nearer the vertex than 0.34."""
    hand, digit, view = END_ON
    length = builtin(digit).length_mm
    settings = {"thumb": tips.TipSettings(), "index": tips.TipSettings(tip_radius_factor_thumb=None)}
    medians = {name: [] for name in settings}
    for seed in range(8):
        path = tmp_path / f"s{seed}"
        synth.make_session(path, hand, digit, motion="tap", n_frames=N_FRAMES, rgb=False, seed=seed)
        truth = synth.load_truth(path)
        rig = load_rig(path / "rig.json")
        frames = _read_masks(path, N_FRAMES)
        # The contour tips once; only the correction (= detect_tips' last step) differs.
        contours = [tips.detect_tips(masks, rig, hand, digit, length, CONTOUR_ONLY) for masks in frames]
        for name, s in settings.items():
            e = [np.hypot(*(tips.correct_vertices(contour, rig, X, length, s, digit)[0][view].tip_uv
                            - truth.tip_2d[i, VIEWS.index(view)])) for i, (contour, X) in enumerate(contours)]
            medians[name].append(np.median(e))
    # Measured: the mean of the 8 sessions' medians 1.99 against 2.52 px, nearer on 6 of 8, farther
    # on 1 (seed 0: 1.68 against 1.35 px).
    thumb, index = np.mean(medians["thumb"]), np.mean(medians["index"])
    assert thumb <= 0.9 * index, f"thumb factor {np.round(medians['thumb'], 2)}; 0.34 {np.round(medians['index'], 2)}"
