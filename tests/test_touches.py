"""Touch events: reading and matching ``touches.csv``, contact points, the touch term, synthetic touch logs.

Ground truth: closed forms (a flat or tilted patch's contact point, interpolation between two
events, the screen's pixel grid), and synthetic sessions whose touch logs come from the true
poses (the pad resting on the screen plane), written by :mod:`autolabel.synth` and read back
here by the code under test.
"""

from __future__ import annotations

import dataclasses
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autolabel import synth
from autolabel.conventions import VIEWS
from autolabel.datasets import load
from autolabel.errors import SessionError, SettingsError
from autolabel.label import LabelSettings, label_sessions
from autolabel.losses import FitProblem, LossSettings, TouchTarget, prepare_view, touch_target
from autolabel.meshes import MeshArrays, builtin
from autolabel.rasterizer import Pose, SilhouetteSettings
from autolabel.report import inspect_dataset, load_fits, worst_frames
from autolabel.rig import PhoneGeometry, load_rig
from autolabel.touches import (
    CONTACT_DEPTH_MM,
    contact_point,
    frame_times,
    frame_touches,
    read_touches,
    session_touches,
    summarize_touches,
    touch_errors,
)

PHONE = PhoneGeometry()
STEMS = tuple(f"{i:06d}" for i in range(10))


def write(path, text):
    path.write_text(text)
    return path


# ----------------------------------------------------------------------------- contact points


def test_contact_of_a_level_patch_is_its_centre_and_height():
    # Four vertices level at z = 2 (the patch), one far above: equal weights, the mean.
    v = np.array([[0.0, 0.0, 2.0], [4.0, 0.0, 2.0], [4.0, 2.0, 2.0], [0.0, 2.0, 2.0], [9.0, 9.0, 2.0 + 5.0]])
    np.testing.assert_allclose(contact_point(v), [2.0, 1.0, 2.0])


def test_contact_weights_fall_linearly_with_depth_and_vanish_at_the_patch_edge():
    d = CONTACT_DEPTH_MM
    v = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.25 * d], [0.0, 5.0, d], [7.0, 7.0, 2 * d]])
    w = np.array([1.0, 0.75, 0.0, 0.0])  # (d − depth) / d, nothing beyond d
    np.testing.assert_allclose(contact_point(v), [*(w @ v[:, :2] / w.sum()), 0.0])


def test_contact_is_continuous_as_the_lowest_vertex_changes():
    mesh = builtin("index")
    R = np.asarray(jax.device_get(Pose(jnp.array([0.0, 0.3, 0.0]), jnp.zeros(3)).rotation), np.float64)
    angles = np.linspace(-0.3, 0.3, 301)
    points = []
    for a in angles:  # roll the phalanx about its axis: the lowest vertex changes many times
        c, s = np.cos(a), np.sin(a)
        roll = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
        points.append(contact_point(np.asarray(mesh.vertices, np.float64) @ (R @ roll).T))
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    # An edge of the mesh is ~2.5 mm: the point of the lowest vertex alone would jump that far.
    assert steps.max() < 0.1


def test_contact_in_jax_equals_numpy_and_has_finite_gradients():
    mesh = builtin("index")
    pose = Pose(jnp.array([0.2, -0.4, 0.1]), jnp.array([1.0, -40.0, 6.0]))
    posed = pose.apply(jnp.asarray(mesh.vertices))
    np.testing.assert_allclose(np.asarray(contact_point(posed)), contact_point(np.asarray(posed, np.float64)),
                               atol=1e-4)
    J = jax.jacfwd(lambda d: contact_point(pose.retract(d).apply(jnp.asarray(mesh.vertices))))(jnp.zeros(6))
    assert np.all(np.isfinite(np.asarray(J)))
    np.testing.assert_allclose(np.asarray(J[:, 3:]), np.eye(3), atol=1e-5)  # a translation moves it as much


def test_touch_errors_split_the_plane_and_the_height():
    err, height = touch_errors([[3.0, 4.0, 1.5], [np.nan] * 3], [[0.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    np.testing.assert_allclose(err, [5.0, np.nan])
    np.testing.assert_allclose(height, [1.5, np.nan])


# ----------------------------------------------------------------------------- the screen


def test_phone_to_screen_inverts_screen_to_phone():
    xy = np.array([[0.0, 0.0], [1079.0, 2159.0], [512.25, 1403.5]])
    np.testing.assert_allclose(PHONE.phone_to_screen(PHONE.screen_to_phone(xy)), xy, atol=1e-9)
    # Pixel (0, 0) is the screen's origin, and one pixel right is one pitch along +x.
    np.testing.assert_allclose(PHONE.phone_to_screen(np.asarray(PHONE.screen_origin_mm)), [0.0, 0.0], atol=1e-9)
    step = PHONE.screen_to_phone([1.0, 1.0]) - PHONE.screen_to_phone([0.0, 0.0])
    np.testing.assert_allclose(step, [PHONE.mm_per_px[0], -PHONE.mm_per_px[1], 0.0])


# ----------------------------------------------------------------------------- reading touches.csv

GOOD = "time_s,x_px,y_px,action,pointer\n0.1,100,200,down,0\n0.2,110,220,move,0\n0.3,120,240,up,0\n"


@pytest.mark.parametrize("text, line, words", [
    ("", 1, "empty file"),
    ("time_s,x_px,action\n", 1, "y_px"),
    ("x_px,y_px,action\n", 1, "frame or time_s"),
    ("time_s,x_px,y_px,action\n0.1,100,200\n", 2, "3 fields"),
    ("time_s,x_px,y_px,action\n0.1,abc,200,down\n", 2, "not a number"),
    ("time_s,x_px,y_px,action\nnan,100,200,down\n", 2, "not a finite number"),
    ("time_s,x_px,y_px,action\n-0.5,100,200,down\n", 2, "before the first frame"),
    ("time_s,x_px,y_px,action\n0.1,100,200,down\n0.05,100,200,up\n", 3, "back in time"),
    ("time_s,x_px,y_px,action\n0.1,2000,200,down\n", 2, "off the 1080×2160 px screen"),
    ("time_s,x_px,y_px,action\n0.1,100,200,press\n", 2, "not one of down, move, up"),
    ("time_s,x_px,y_px,action,pointer\n0.1,100,200,down,-1\n", 2, "not a non-negative integer"),
    ("time_s,x_px,y_px,action\n0.1,100,200,move\n", 2, "not down"),
    ("time_s,x_px,y_px,action\n0.1,100,200,down\n0.2,100,200,down\n", 3, "down again (down since line 2)"),
    ("frame,x_px,y_px,action\n000042,100,200,down\n", 2, "not a frame of the session"),
])
def test_bad_touch_logs_name_the_file_and_line(tmp_path, text, line, words):
    path = write(tmp_path / "touches.csv", text)
    with pytest.raises(SessionError) as e:
        read_touches(path, STEMS, PHONE.screen_size_px)
    assert str(path) in str(e.value) and f"line {line}" in str(e.value) and words in str(e.value)


def test_a_good_log_reads_in_order(tmp_path):
    log = read_touches(write(tmp_path / "touches.csv", GOOD + "\n"), STEMS, PHONE.screen_size_px)
    assert log.key == "time_s" and log.action == ("down", "move", "up")
    np.testing.assert_allclose(log.when, [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(log.line, [2, 3, 4])


# ----------------------------------------------------------------------------- matching to frames


def test_a_stroke_covers_its_frames_from_down_to_up_with_interpolated_points(tmp_path):
    log = read_touches(write(tmp_path / "touches.csv", GOOD), STEMS, PHONE.screen_size_px)
    times = np.arange(10) / 20.0  # 20 fps: frames at 0, 0.05, 0.1, ...
    xy, count = frame_touches(log, times)
    np.testing.assert_array_equal(count, [0, 0, 1, 1, 1, 1, 0, 0, 0, 0])  # down at 0.1, up at 0.3 (excluded)
    np.testing.assert_allclose(xy[2:6], [[100, 200], [105, 210], [110, 220], [115, 230]])
    assert np.all(np.isnan(xy[[0, 1, 6]]))


def test_frames_with_two_pointers_down_have_no_touch_point(tmp_path):
    text = ("frame,x_px,y_px,action,pointer\n000001,10,10,down,0\n000002,500,900,down,1\n"
            "000003,12,10,up,0\n000004,500,900,up,1\n")
    log = read_touches(write(tmp_path / "touches.csv", text), STEMS, PHONE.screen_size_px)
    xy, count = frame_touches(log, np.arange(10.0))
    np.testing.assert_array_equal(count[:6], [0, 1, 2, 1, 0, 0])
    np.testing.assert_allclose(xy[[1, 3]], [[10, 10], [500, 900]])
    assert np.all(np.isnan(xy[2]))


def test_session_touches_use_frame_times_where_the_session_has_them(tmp_path):
    write(tmp_path / "touches.csv", GOOD)
    by_fps = session_touches(tmp_path, STEMS, 10.0)  # frames at 0.0, 0.1, 0.2, ...
    assert by_fps is not None
    np.testing.assert_array_equal(by_fps.touched, [k in (1, 2) for k in range(10)])
    write(tmp_path / "frame_times.csv", "frame,time_s\n" + "".join(f"{s},{0.05 * k:.2f}\n" for k, s in
                                                               enumerate(STEMS)))
    timed = session_touches(tmp_path, STEMS, 10.0)
    assert timed is not None
    np.testing.assert_array_equal(timed.touched, [k in (2, 3, 4, 5) for k in range(10)])
    np.testing.assert_allclose(timed.point_mm[3], PHONE.screen_to_phone([105.0, 210.0]))
    np.testing.assert_allclose(timed.at(STEMS[3]), timed.point_mm[3])
    assert np.all(np.isnan(timed.at("elsewhere")))


@pytest.mark.parametrize("text, words", [
    ("frame,time_s\n000000,0.0\n000000,0.1\n", "listed twice"),
    ("frame,time_s\n" + "".join(f"{s},{0.1 * k:.1f}\n" for k, s in enumerate(STEMS[:-1])), "no time for frame"),
    ("frame,time_s\n" + "".join(f"{s},{0.1 * (k % 5):.1f}\n" for k, s in enumerate(STEMS)), "is not later than"),
])
def test_bad_frame_times_name_the_file(tmp_path, text, words):
    path = write(tmp_path / "frame_times.csv", text)
    with pytest.raises(SessionError, match=words) as e:
        frame_times(path, STEMS)
    assert str(path) in str(e.value)


def test_summary_of_touch_errors():
    s = summarize_touches([0.5, 1.0, 1.5, 9.0], [0.1, -0.3, 0.2, 4.0], [True, True, True, False])
    assert (s.frames, s.accepted) == (4, 3)
    assert s.error_mm == pytest.approx(1.0) and s.height_mm == pytest.approx(0.1)
    assert "3 accepted" in s.line() and "median 1.00 mm" in s.line()


# ----------------------------------------------------------------------------- the touch term


def test_the_touch_term_adds_its_weighted_distance_to_the_loss(tmp_path):
    truth = synth.make_session(tmp_path / "s", "right", "thumb", "tap", 12, rgb=False)
    i = int(np.flatnonzero(truth.touching)[0])
    rig = load_rig(tmp_path / "s" / "rig.json")
    mesh = builtin("thumb")
    views = [prepare_view(truth.distal_mask[i, j], truth.tip_2d[i, j], 40.0, 64) for j in range(len(VIEWS))]
    views = jax.tree.map(lambda *x: jnp.stack(x), *views)
    moved = truth.translation[i] + [1.0, 0.0, 0.5]
    pose = Pose.from_matrix(jnp.asarray(truth.rotation[i], jnp.float32), jnp.asarray(moved, jnp.float32))
    touch = TouchTarget(**jax.device_put(touch_target(truth.contact[i])))
    base = FitProblem(MeshArrays.from_mesh(mesh), rig.stacked(VIEWS), views, LossSettings(), SilhouetteSettings())
    w = 4.0
    with_touch = FitProblem(base.mesh, base.cameras, views, LossSettings(touch_per_mm2=w), SilhouetteSettings(), touch)
    # The pose is 1 mm off in x and 0.5 mm up: the contact point moves with it.
    expected = w * (1.0**2 + 0.5**2)
    assert float(with_touch.loss(pose) - base.loss(pose)) == pytest.approx(expected, rel=1e-3)
    assert with_touch.residuals(pose).shape[0] == base.residuals(pose).shape[0] + 3
    # A frame without a touch adds nothing.
    none = TouchTarget(**jax.device_put(touch_target(np.full(3, np.nan))))
    untouched = FitProblem(base.mesh, base.cameras, views, LossSettings(touch_per_mm2=w), SilhouetteSettings(), none)
    assert float(untouched.loss(pose)) == pytest.approx(float(base.loss(pose)))


def test_negative_touch_weight_is_refused():
    with pytest.raises(SettingsError, match="touch_per_mm2"):
        LossSettings(touch_per_mm2=-1.0)


# ----------------------------------------------------------------------------- synthetic touch logs


def test_synthetic_touches_are_the_frames_whose_pad_rests_on_the_screen(tmp_path):
    truth = synth.make_session(tmp_path / "s", "right", "index", "press", 30, rgb=False, no_finger_frames=2)
    mesh = builtin("index")
    lowest = np.array([np.min((mesh.vertices @ R.T + t)[:, 2]) if p else np.nan
                       for R, t, p in zip(truth.rotation, truth.translation, truth.present, strict=True)])
    assert truth.touching is not None and truth.contact is not None
    np.testing.assert_array_equal(truth.touching, np.abs(np.nan_to_num(lowest, nan=9.0)) < 1e-6)
    assert 3 <= truth.touching.sum() <= 10  # a press rests on the screen a few frames of its 24
    got = session_touches(tmp_path / "s", truth.stems, synth.FPS)
    assert got is not None
    np.testing.assert_array_equal(got.touched, truth.touching)
    np.testing.assert_allclose(got.point_mm[truth.touching], truth.contact[truth.touching] * [1, 1, 0], atol=1e-4)
    back = synth.load_truth(tmp_path / "s")
    np.testing.assert_array_equal(back.touching, truth.touching)


def test_an_index_tap_stops_above_the_screen_and_logs_no_touch(tmp_path):
    truth = synth.make_session(tmp_path / "s", "right", "index", "tap", 24, rgb=False)
    assert truth.contact is not None and not truth.touching.any()
    assert np.nanmin(truth.contact[:, 2]) > 2.0
    assert (tmp_path / "s" / "touches.csv").read_text().strip() == "time_s,x_px,y_px,action,pointer"


def test_raw_sessions_log_touches_too(tmp_path):
    scene = dataclasses.replace(synth.SCENES["flat"], leading_empty=0)
    truth = synth.make_raw_session(tmp_path / "raw", "right", "thumb", "drag", 6, scene, view_size=128)
    got = session_touches(tmp_path / "raw", truth.stems, synth.FPS)
    assert got is not None and truth.touching is not None and truth.touching.any()
    np.testing.assert_array_equal(got.touched, truth.touching)


def test_a_bigger_finger_has_bigger_proximal_segments(tmp_path):
    mesh = builtin("index")
    small, big = (synth.finger_parts(mesh.scaled(s), "index", 0.3, s) for s in (1.0, 1.25))
    for (v1, f1), (v2, f2) in zip(small, big, strict=True):
        np.testing.assert_array_equal(f1, f2)
        # Each segment (and the distal mesh) is the same shape, 1.25 times as large about the DIP end.
        np.testing.assert_allclose(v2, 1.25 * v1, atol=1e-4)
    t1 = synth.make_session(tmp_path / "a", "right", "index", "hover", 2, rgb=False)
    t2 = synth.make_session(tmp_path / "b", "right", "index", "hover", 2, rgb=False, finger_scale=1.25)
    assert t2.distal_mask.sum() > 1.3 * t1.distal_mask.sum()


# ----------------------------------------------------------------------------- labelling with touches

N_PRESS = 16  # frames 10–14 of a press rest on the screen


@pytest.fixture(scope="module")
def press(tmp_path_factory):
    """A clean right-index press session, labelled with the touch term off, on, and without its touch log."""
    root = tmp_path_factory.mktemp("press")
    truth = synth.make_session(root / "press", "right", "index", "press", N_PRESS)
    bare = root / "bare"
    shutil.copytree(truth.path, bare)
    (bare / "touches.csv").unlink()
    off = LabelSettings(chunk=8)
    on = dataclasses.replace(off, fit=dataclasses.replace(off.fit, loss=LossSettings(touch_per_mm2=10.0)),
                             quality=dataclasses.replace(off.quality, max_touch_error_mm=0.0))
    out = {}
    for name, session, settings in (("off", truth.path, off), ("on", truth.path, on), ("bare", bare, off)):
        report = label_sessions([session], root / f"{name}.parquet", settings, progress=False)
        out[name] = (load(root / f"{name}.parquet"), report)
    return truth, root, out


@pytest.mark.slow
def test_rows_carry_the_touch_and_the_labels_contact(press):
    truth, _, out = press
    d, report = out["off"]
    touching = truth.touching
    assert touching is not None and truth.contact is not None and 3 <= touching.sum() <= 6
    np.testing.assert_array_equal(np.isfinite(d["touch"]).all(1), touching)
    np.testing.assert_allclose(d["touch"][touching], truth.contact[touching] * [1, 1, 0], atol=1e-3)
    np.testing.assert_array_equal(np.isfinite(d["touch_error_mm"]), touching)
    # Clean masks: the labels' contact points lie on the touches, within a fraction of a millimetre.
    assert np.all(d["touch_error_mm"][touching] < 1.0) and np.all(np.abs(d["touch_height_mm"][touching]) < 0.5)
    # Every fitted row has a contact point, touch or not; its height is the label's lowest point's.
    contact_err = np.linalg.norm(d["contact"] - truth.contact, axis=1)
    assert np.all(np.isfinite(d["contact"]).all(1) == np.isfinite(d["loss"]))
    assert np.nanmax(contact_err) < 1.5
    assert report.touches is not None and report.touches.frames == touching.sum()
    assert report.touches.accepted == int(d["accepted"][touching].sum())
    assert "touch error median" in report.touches.line()


@pytest.mark.slow
def test_the_touch_term_pulls_the_labels_onto_the_touches(press):
    truth, _, out = press
    touching = truth.touching
    off, on = out["off"][0], out["on"][0]
    assert np.mean(on["touch_error_mm"][touching]) < 0.8 * np.mean(off["touch_error_mm"][touching])
    tip_off = np.linalg.norm(off["tip"] - truth.tip, axis=1)
    tip_on = np.linalg.norm(on["tip"] - truth.tip, axis=1)
    assert np.median(tip_on) < 1.5 * np.median(tip_off) + 0.1  # the other frames do not pay for it


@pytest.mark.slow
def test_a_label_off_its_touch_is_rejected_with_the_reason(press):
    truth, _, out = press
    d = out["on"][0]  # max_touch_error_mm = 0: every label at a touch is off it by some
    touching = truth.touching
    assert not d["accepted"][touching].any()
    assert all("touch error" in r for r in d["reason"][touching])
    assert not any("touch error" in r for r in d["reason"][~touching])


@pytest.mark.slow
def test_with_the_touch_term_off_the_labels_are_those_of_a_session_without_touches(press):
    _, _, out = press
    with_log, bare = out["off"][0], out["bare"][0]
    touch_columns = {"touch", "touch_error_mm", "touch_height_mm", "session", "session_id", "session_path"}
    for column in set(with_log) - touch_columns:
        if with_log[column].dtype.kind == "f":
            np.testing.assert_array_equal(with_log[column], bare[column], err_msg=column)  # NaN == NaN here
        elif column not in ("mask_rear", "mask_top"):
            np.testing.assert_array_equal(with_log[column], bare[column], err_msg=column)
    assert np.isnan(bare["touch"]).all() and out["bare"][1].touches is None


@pytest.mark.slow
def test_inspect_shows_the_touches(press):
    truth, root, _ = press
    page = inspect_dataset(root / "off.parquet", root / "inspect", worst=3)
    assert (root / "inspect" / "touches.png").is_file()
    text = page.read_text()
    assert "touches.png" in text and "fitted frames with a touch down" in text
    fits = load_fits(root / "off.parquet")
    worst = worst_frames(fits.arrays, 3)["largest touch error"]
    assert all(truth.touching[int(fits.arrays["index"][i])] for i in worst)
