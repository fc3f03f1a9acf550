"""The finger's scale: settings, the profile's parabola, and the estimate end to end against the truth.

Ground truth: synthetic sessions whose whole finger (the distal mesh and the proximal
segments) is a known multiple of the built-in one (``make_session(finger_scale=...)``).
"""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest

from autolabel import synth
from autolabel.datasets import load, metadata
from autolabel.errors import SettingsError
from autolabel.label import LabelReport, LabelSettings, label_sessions
from autolabel.meshes import builtin
from autolabel.report import load_fits
from autolabel.scale import FingerScaleSettings, ScaleEstimate, _parabola_vertex

TRUE_SCALE = 1.2
N_FRAMES = 24


def test_settings_round_trip_and_refuse_a_scale_out_of_bounds():
    s = dataclasses.replace(LabelSettings(), finger_scale=FingerScaleSettings(scale=1.1, estimate=True,
                                                                              scan=(0.9, 1.0, 1.3)))
    assert LabelSettings.from_dict(json.loads(json.dumps(s.to_json()))) == s
    with pytest.raises(SettingsError, match="bounds"):
        FingerScaleSettings(scale=2.0)
    with pytest.raises(SettingsError, match="scan"):
        FingerScaleSettings(scan=())


def test_the_parabola_through_three_points_has_its_vertex_at_the_minimum():
    x = np.array([0.85, 1.0, 1.2])
    assert _parabola_vertex(x, 3.0 * (x - 1.07) ** 2 + 5.0) == pytest.approx(1.07)
    assert _parabola_vertex(x, 2.0 * (x - 0.93) ** 2) == pytest.approx(0.93)


def test_the_estimate_is_json_and_the_summary_names_the_sessions():
    est = ScaleEstimate(1.21, 8, 2, 1e4, ((1.0, 50.0), (1.2, 20.0)), (1.19, 1.21))
    entry = json.loads(json.dumps(est.to_json()))
    assert entry["scale"] == 1.21 and entry["estimated"] and entry["profile"][1] == [1.2, 20.0]
    report = LabelReport(None, 0, 0, 0, 0.0, finger_scales={"a": entry, "b": {"scale": 1.0, "estimated": False}})  # type: ignore[arg-type]
    assert report.scale_summary() == "finger scale: a 1.210 (estimated from 8 frames)"
    assert LabelReport(None, 0, 0, 0, 0.0).scale_summary() == ""  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def big_finger(tmp_path_factory):
    """A clean tap session of a finger 1.2× the built-in one, labelled with its scale estimated."""
    root = tmp_path_factory.mktemp("scale")
    truth = synth.make_session(root / "big", "right", "index", "tap", N_FRAMES, finger_scale=TRUE_SCALE)
    settings = dataclasses.replace(LabelSettings(chunk=8), finger_scale=FingerScaleSettings(
        estimate=True, frames=8, iterations=2))
    out = root / "big.parquet"
    report = label_sessions([truth.path], out, settings, progress=False)
    return truth, out, settings, report


@pytest.mark.slow
def test_the_estimate_recovers_the_fingers_scale(big_finger):
    truth, out, _, report = big_finger
    (sid, entry), = report.finger_scales.items()  # keyed by session id
    assert entry["estimated"] and entry["frames"] >= 6
    assert entry["scale"] == pytest.approx(TRUE_SCALE, rel=0.04)
    # The scan's best scale is the one next to the truth.
    scales, losses = np.array(entry["profile"]).T
    assert scales[np.argmin(losses)] == pytest.approx(TRUE_SCALE)
    assert metadata(out, session=sid)["finger_scale"][sid] == entry
    assert report.stage_seconds["scale"] > 0
    d = load(out)
    err = np.linalg.norm(d["tip"] - truth.tip, axis=1)[d["accepted"]]
    assert d["accepted"].sum() >= N_FRAMES - 2 and np.median(err) < 1.0
    assert load_fits(out).finger_scale("big") == entry["scale"]


@pytest.mark.slow
def test_a_resumed_session_keeps_the_scale_of_its_written_chunks(big_finger, tmp_path):
    truth, out, settings, report = big_finger
    copy = tmp_path / "resumed.parquet"
    shutil.copytree(out, copy)
    parts = sorted(copy.glob("part-*.parquet"))
    parts[-1].unlink()  # the last chunk lost: resume recomputes it
    resumed = label_sessions([truth.path], copy, settings, resume=True, progress=False)
    assert resumed.skipped_chunks == len(parts) - 1 and "scale" not in resumed.stage_seconds
    assert resumed.finger_scales == report.finger_scales
    a, b = load(out), load(copy)
    for column in ("tip", "rotation", "accepted", "touch_error_mm"):
        np.testing.assert_array_equal(a[column], b[column], err_msg=column)


@pytest.mark.slow
def test_a_fixed_scale_labels_with_the_scaled_mesh(big_finger, tmp_path):
    truth, _, _, _ = big_finger
    out = tmp_path / "fixed.parquet"
    settings = dataclasses.replace(LabelSettings(chunk=8), finger_scale=FingerScaleSettings(scale=TRUE_SCALE))
    report = label_sessions([truth.path], out, settings, progress=False)
    assert list(report.finger_scales.values()) == [{"scale": TRUE_SCALE, "estimated": False}]
    assert "scale" not in report.stage_seconds
    d = load(out)
    # The rows' poses are the scaled mesh's: its tip vertex, posed, is the label's tip.
    tip = builtin("index").tip.astype(np.float64) * TRUE_SCALE
    fitted = np.isfinite(d["loss"])
    posed = np.einsum("nij,j->ni", d["rotation"].astype(np.float64), tip) + d["translation"]
    np.testing.assert_allclose(posed[fitted], d["tip"][fitted], atol=1e-3)
    err = np.linalg.norm(d["tip"] - truth.tip, axis=1)[d["accepted"]]
    assert np.median(err) < 1.0
