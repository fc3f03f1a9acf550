"""Raw synthetic sessions: phone-camera frames holding both mirror views, with exact ground truth.

The truth masks come from OpenCV polygon fill (``synth.draw_labels``); these tests check
them against what the frames show and against :mod:`autolabel.preprocess`, which must cut
the rendered views back out of the raw frames.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import sys

import cv2
import numpy as np
import pytest

from autolabel import synth
from autolabel.conventions import VIEWS
from autolabel.errors import AutolabelError, SettingsError
from autolabel.geometry import project_points
from autolabel.io import read_rgb
from autolabel.meshes import builtin
from autolabel.preprocess import preprocess_session, roi_is_mirrored, view_homography, warp_view
from autolabel.rasterizer import Camera
from autolabel.rig import load_rig
from autolabel.session import open_session
from autolabel.settings import from_dict, to_dict

needs_mitsuba = pytest.mark.skipif(importlib.util.find_spec("mitsuba") is None,
                                   reason="the photoreal extra (Mitsuba 3) is not installed")

#: A cluttered scene small enough for tests: every kind of frame in 18 frames.
SMALL = dataclasses.replace(synth.SCENES["cluttered"], leading_empty=1, middle_empty=1, trailing_empty=1,
                            dwell_frames=3, leave_frames=7)
N_SMALL = 18
#: The same with no timing events, for sessions of a frame or two.
SMALL_STILL = dataclasses.replace(SMALL, leading_empty=0, middle_empty=0, trailing_empty=0, dwell_frames=0,
                                  leave_frames=0)
#: A clean flat scene: no noise, lossless frames.
CLEAN = dataclasses.replace(synth.SCENES["flat"], leading_empty=1, noise_sigma=0.0, jpeg_quality=None)


def _small(path, **kw):
    return synth.make_raw_session(path, "right", "index", "tap", N_SMALL, SMALL, seed=1, view_size=128, **kw)


@pytest.fixture(scope="module")
def cluttered(tmp_path_factory):
    return _small(tmp_path_factory.mktemp("raw") / "cluttered", rendered=True)


def _rendered(truth, view, i) -> np.ndarray:
    return read_rgb(truth.path / "rendered" / view / f"{truth.stems[i]}.png").astype(float)


def _iou(a, b) -> float:
    return (a & b).sum() / max((a | b).sum(), 1)


def test_same_seed_gives_the_same_bytes(cluttered, tmp_path):
    again = _small(tmp_path / "again")
    files = sorted(p.relative_to(cluttered.path) for p in cluttered.path.rglob("*")
                   if p.is_file() and p.parts[len(cluttered.path.parts)] != "rendered")
    assert len(files) == N_SMALL + 4  # frames, rig.json, session.json, touches.csv, truth.npz
    for f in files:
        assert (again.path / f).read_bytes() == (cluttered.path / f).read_bytes(), f
    one, two = (synth.make_raw_session(tmp_path / f"seed{k}", "right", "index", "tap", 2, SMALL_STILL, seed=k,
                                       view_size=128) for k in (1, 2))
    assert (one.path / "frames" / "000001.jpg").read_bytes() != (two.path / "frames" / "000001.jpg").read_bytes()


def test_session_layout(cluttered):
    s = cluttered.path
    assert sorted(p.name for p in (s / "frames").iterdir()) == [f"{stem}.jpg" for stem in cluttered.stems]
    assert not (s / "views").exists() and not (s / "masks").exists()
    rig = load_rig(s / "rig.json")
    frame = read_rgb(s / "frames" / "000000.jpg")
    assert frame.shape == (240, 320, 3)  # a 4:3 frame for 128 px views
    for v in VIEWS:
        assert rig[v].image_size == (128, 128)
        assert roi_is_mirrored(rig.rois[v])  # a mirror shows each view reflected
    meta = json.loads((s / "session.json").read_text())
    assert meta["hand"] == "right" and meta["digit"] == "index" and "no_finger_frames" not in meta
    back = synth.load_truth(s)
    for name in ("rotation", "tip_2d", "present", "distal_mask", "full_mask", "distractor_mask", "no_finger"):
        np.testing.assert_array_equal(getattr(back, name), getattr(cluttered, name))
    assert from_dict(synth.RawScene, json.loads(str(np.load(s / "truth.npz")["scene"]))) == SMALL


def test_preprocessing_recovers_the_rendered_views(tmp_path):
    truth = synth.make_raw_session(tmp_path / "clean", "left", "index", "hover", 4, CLEAN, seed=3, rendered=True)
    rep = preprocess_session(truth.path)
    assert rep.ok and rep.written == truth.stems
    rig = load_rig(truth.path / "rig.json")
    layout = synth.raw_layout(256)
    inner = np.s_[3:-3, 3:-3]
    for i, stem in enumerate(truth.stems):
        for j, v in enumerate(VIEWS):
            got = read_rgb(truth.path / "views" / v / f"{stem}.png").astype(float)
            want = _rendered(truth, v, i)
            err = np.abs(got - want)[inner].mean()
            assert err < 0.5, (stem, v, err)  # grey levels; ≈ 0.1 measured
            if truth.present[i]:
                # Un-mirrored by the corner order: far from the view reflected.
                assert np.abs(got - want[:, ::-1])[inner].mean() > 3 * err, (stem, v)
                # The truth mask, composed into a raw frame and cut out again, is the same mask.
                mask = truth.full_mask[i, j]
                raw = synth.compose_raw_frame({v: mask.astype(np.float32)}, layout, np.zeros(layout.frame_size[::-1],
                                                                                             np.float32))
                back = warp_view(raw, view_homography(rig.rois[v], (256, 256)), (256, 256)) > 0.5
                assert _iou(back, mask) >= 0.97, (stem, v, _iou(back, mask))
                # And the finger found in the recovered view by its colour is the truth mask.
                found = np.abs(got - CLEAN.flat_grey).max(-1) > 12
                assert _iou(found, mask) >= 0.97, (stem, v, _iou(found, mask))
    session = open_session(truth.path)
    assert session.stems == truth.stems and session.no_finger_frames == truth.stems[:1]


def test_no_finger_frames_are_empty_and_listed(cluttered, tmp_path):
    absent = [0, N_SMALL // 2, N_SMALL - 1]  # leading, middle, trailing
    assert np.flatnonzero(~cluttered.present).tolist() == absent
    assert cluttered.no_finger[absent].all()
    assert not cluttered.full_mask[absent].any() and not cluttered.distal_mask[absent].any()
    assert not cluttered.distractor_mask[absent].any()  # the whole hand is away
    assert np.isnan(cluttered.tip[absent]).all()
    listed = synth.make_raw_session(tmp_path / "listed", "left", "thumb", "tap", 3, CLEAN, seed=0, view_size=128)
    meta = json.loads((listed.path / "session.json").read_text())
    assert meta["no_finger_frames"] == ["000000"] and listed.no_finger.tolist() == [True, False, False]


def test_distractors_show_as_skin_outside_the_truth_mask(cluttered):
    skin = np.asarray(SMALL.skin_rgb) / np.linalg.norm(SMALL.skin_rgb)
    frames = 0
    for i in np.flatnonzero(cluttered.present):
        for j, v in enumerate(VIEWS):
            other, full = cluttered.distractor_mask[i, j], cluttered.full_mask[i, j]
            assert not (other & full).any()
            if other.sum() < 100:
                continue
            img = _rendered(cluttered, v, i)
            # Shaded skin is a multiple of the albedo: the colour's direction is the albedo's.
            inner = cv2.erode(other.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
            cosine = img[inner] @ skin / np.linalg.norm(img[inner], axis=1)
            assert np.mean(cosine > 0.995) > 0.8, (i, v)
            frames += 1
    assert frames >= 10


def test_finger_leaves_the_top_view_across_its_lower_edge(cluttered):
    top = VIEWS.index("top")
    second = np.arange(N_SMALL // 2 + 1, N_SMALL - 1)  # the second half, with the exit in it
    touches = cluttered.distal_mask[:, top, -1, :].any(-1)
    assert not touches[: N_SMALL // 2].any()  # in the first half the distal phalanx is well inside
    assert touches[second].any()
    gone = cluttered.present & ~cluttered.full_mask[:, top].any((-1, -2))
    assert gone[second].sum() >= 2
    assert np.all(cluttered.tip_2d[gone, top, 1] > 127)  # the tip is below the view
    assert not cluttered.no_finger[gone].any()  # the rear view still sees it


def test_dwell_holds_the_pose(cluttered):
    same = [i for i in range(1, N_SMALL) if cluttered.present[i - 1] and cluttered.present[i]
            and np.array_equal(cluttered.tip[i], cluttered.tip[i - 1])]
    assert len(same) == SMALL.dwell_frames - 1
    for i in same:
        np.testing.assert_array_equal(cluttered.full_mask[i], cluttered.full_mask[i - 1])


def test_the_screen_changes_from_frame_to_frame():
    tones = np.array(list(synth.SKIN_TONES.values()))
    skin_like = []
    for seed in range(2):
        frames = [synth.screen_content(f, seed) for f in range(50, 80)]  # an app opens in there
        assert np.array_equal(frames[0], synth.screen_content(50, seed))  # deterministic
        changed = [np.any(a != b, axis=-1).mean() for a, b in zip(frames, frames[1:], strict=False)]
        assert min(changed) > 0.001, seed  # something moves every frame
        assert max(changed) > 0.3, seed  # and the app changes
        colours = np.concatenate([f.reshape(-1, 3) for f in frames[::6]]).astype(float)
        skin_like.append((np.linalg.norm(colours[:, None] - tones[None], axis=-1).min(1) < 20).mean())
    assert 0.01 < np.mean(skin_like) < 0.5  # some of the screen is skin-coloured, not most of it


def test_noise_has_the_stated_sigma(tmp_path):
    scene = dataclasses.replace(CLEAN, noise_sigma=4.0)
    truth = synth.make_raw_session(tmp_path / "noisy", "right", "index", "tap", 2, scene, seed=0, view_size=128)
    raw = read_rgb(truth.path / "frames" / "000000.png").astype(float)
    patch = raw[:, 150:160]  # between the two views: the flat surround
    assert patch.std() == pytest.approx(4.0, rel=0.2)
    assert patch.mean() == pytest.approx(CLEAN.flat_grey, abs=0.5)


def test_jpeg_loses_more_at_lower_quality(tmp_path):
    base = dataclasses.replace(SMALL_STILL, noise_sigma=0.0, motion_blur=0.0)
    frames = {}
    for q in (None, 95, 40):
        scene = dataclasses.replace(base, jpeg_quality=q)
        t = synth.make_raw_session(tmp_path / f"q{q}", "right", "index", "tap", 1, scene, seed=0, view_size=128)
        path = next((t.path / "frames").iterdir())
        assert path.suffix == (".png" if q is None else ".jpg")
        frames[q] = read_rgb(path).astype(float)
    err95, err40 = (np.abs(frames[q] - frames[None]).mean() for q in (95, 40))
    assert 0.2 < err95 < 2.5 and err40 > 2 * err95, (err95, err40)  # ≈ 1.4 and 3.7 measured


def test_motion_blur_smears_the_view_not_the_truth(cluttered, tmp_path):
    still = dataclasses.replace(SMALL, motion_blur=0.0)
    truth = synth.make_raw_session(tmp_path / "still", "right", "index", "tap", N_SMALL, still, seed=1,
                                   view_size=128, rendered=True)
    np.testing.assert_array_equal(truth.full_mask, cluttered.full_mask)
    moving = [i for i in range(2, N_SMALL // 2) if cluttered.present[i] and not np.array_equal(
        cluttered.tip[i], cluttered.tip[i - 1])]
    changed = [np.abs(_rendered(truth, "top", i) - _rendered(cluttered, "top", i)).max() > 20 for i in moving]
    assert any(changed)
    dwell = [i for i in range(1, N_SMALL - 1) if cluttered.present[i - 1] and np.array_equal(
        cluttered.tip[i], cluttered.tip[i - 1]) and np.array_equal(cluttered.tip[i], cluttered.tip[i + 1])]
    for i in dwell:  # a still finger is not blurred
        np.testing.assert_allclose(_rendered(truth, "top", i), _rendered(cluttered, "top", i), atol=1)


def test_skin_tones_range_from_light_to_dark(tmp_path):
    means = []
    for tone in ("light", "dark"):
        scene = dataclasses.replace(CLEAN, leading_empty=0, skin_rgb=synth.SKIN_TONES[tone])
        t = synth.make_raw_session(tmp_path / tone, "right", "index", "tap", 1, scene, seed=0, view_size=128,
                                   rendered=True)
        means.append(_rendered(t, "top", 0)[t.full_mask[0, 1]].mean())
    assert means[0] > 2 * means[1]


def test_bad_scenes_are_refused():
    with pytest.raises(SettingsError, match="background"):
        synth.RawScene(background="beach")
    with pytest.raises(SettingsError, match="jpeg_quality"):
        synth.RawScene(jpeg_quality=0)
    with pytest.raises(ValueError, match="cannot hold"):
        synth.timeline("right", "index", "tap", 10, leading=4, middle=4, trailing=4)
    for scene in synth.SCENES.values():
        assert from_dict(synth.RawScene, to_dict(scene)) == scene


# ----------------------------------------------------------------------------- photoreal (Mitsuba 3)


def test_photoreal_without_mitsuba_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "mitsuba", None)  # makes ``import mitsuba`` fail
    with pytest.raises(AutolabelError, match=r"pip install -e '\.\[photoreal\]'"):
        synth.make_raw_session(tmp_path / "p", n_frames=2, scene=CLEAN, view_size=64,
                               photoreal=synth.PhotorealSettings(spp=1))


@needs_mitsuba
def test_mitsuba_camera_is_the_opencv_camera():
    import trimesh

    rig = synth.paper_rig(64)
    top = rig["top"]
    K = np.asarray(top.K).copy()
    K[0, 2] += 5.0
    K[1, 2] -= 3.0  # an off-centre principal point
    cams = [rig["rear"], top, Camera(K, top.dist, top.R, top.t, top.image_size)]
    ball = trimesh.creation.icosphere(subdivisions=3, radius=2.5)
    for cam in cams:
        for point in ([5.0, -50.0, 15.0], [-15.0, -95.0, 4.0]):
            cover = synth.render_coverage(cam, [(np.asarray(ball.vertices) + point, np.asarray(ball.faces))], spp=32)
            ys, xs = np.mgrid[: cover.shape[0], : cover.shape[1]]
            centroid = np.array([(xs * cover).sum(), (ys * cover).sum()]) / cover.sum()
            want = project_points(cam, np.array(point))[0]
            assert np.linalg.norm(centroid - want) < 1.0, (centroid, want)


@needs_mitsuba
def test_photoreal_views_show_skin_where_the_truth_mask_is(tmp_path):
    settings = synth.PhotorealSettings(spp=8)
    truth = synth.make_raw_session(tmp_path / "photo", "right", "index", "tap", 1, dataclasses.replace(CLEAN,
                                   leading_empty=0), seed=0, view_size=64, rendered=True, photoreal=settings)
    state = synth.timeline("right", "index", "tap", 1, seed=0)[0]
    assert state is not None
    mesh = builtin("index")
    R, t = synth.pose_from_state(mesh, state)
    finger = [(v @ R.T + t, f) for v, f in synth.finger_parts(mesh, "index", state.flexion)]
    skin = np.asarray(CLEAN.skin_rgb) / np.linalg.norm(CLEAN.skin_rgb)
    rig = load_rig(truth.path / "rig.json")
    for j, v in enumerate(VIEWS):
        mask = truth.full_mask[0, j]
        seen = synth.render_coverage(rig[v], finger, spp=16, settings=settings) > 0.5
        # OpenCV's fill takes in the pixels the outline touches (half a pixel wider than the
        # area Mitsuba covers), so the masks agree to a pixel, which at 64 px is IoU ≈ 0.9.
        kernel = np.ones((3, 3), np.uint8)
        assert not (cv2.erode(mask.astype(np.uint8), kernel).astype(bool) & ~seen).any(), v
        assert not (seen & ~cv2.dilate(mask.astype(np.uint8), kernel).astype(bool)).any(), v
        assert _iou(seen, mask) >= 0.85, (v, _iou(seen, mask))
        img = _rendered(truth, v, 0)
        inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        cosine = img[inner] @ skin / np.linalg.norm(img[inner], axis=1)
        assert np.median(cosine) > 0.98, v
        outside = ~cv2.dilate(mask.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
        assert np.median(np.ptp(img[outside], axis=1)) < 8  # the flat backdrop is grey
    again = synth.make_raw_session(tmp_path / "again", "right", "index", "tap", 1, dataclasses.replace(CLEAN,
                                   leading_empty=0), seed=0, view_size=64, photoreal=settings)
    assert (again.path / "frames" / "000000.png").read_bytes() == (truth.path / "frames" / "000000.png").read_bytes()


def test_vertex_normals_point_outward_and_default_to_the_plane_where_flattened():
    import trimesh

    from autolabel.synth._photoreal import vertex_normals

    sphere = trimesh.creation.icosphere(subdivisions=2, radius=5.0)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    n = vertex_normals(v, f)
    # A sphere's normal at a vertex is its direction from the centre.
    assert np.all(np.sum(n * v / 5.0, axis=1) > 0.99)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    # Clipped flat onto z = 0 as the hand's parts are: the bottom cap's faces lose their area.
    flat = np.column_stack([v[:, :2], np.maximum(v[:, 2], 0.0)])
    flat[:, :2] *= np.where(v[:, 2:] < -4.0, 0.0, 1.0)  # the lowest vertices collapse to one point
    n = vertex_normals(flat, f)
    assert np.all(np.isfinite(n)) and np.allclose(np.linalg.norm(n, axis=1), 1.0)
    lonely = v[:, 2] < -4.9  # the pole: every face around it is now degenerate
    assert lonely.any() and np.allclose(n[lonely], [0.0, 0.0, 1.0])
