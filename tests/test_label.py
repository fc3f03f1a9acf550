"""Labelling sessions end to end: session folders in, the dataset contract out.

Ground truth comes from :mod:`autolabel.synth` sessions (masks drawn by OpenCV polygon
fill, poses known). Raw frames are composed here by warping the synthetic views into a
frame with OpenCV, independently of :mod:`autolabel.preprocess`. Fitting is slow on a
small CPU, so sessions are a dozen frames in chunks of 4 and one labelled dataset is shared
by the tests of this module.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import autolabel
from autolabel import synth
from autolabel.conventions import VIEWS
from autolabel.datasets import DatasetError, load, metadata, read_table
from autolabel.errors import RigError, SessionError, SettingsError
from autolabel.label import LabelSettings, label_sessions
from autolabel.meshes import builtin
from autolabel.preprocess import roi_is_mirrored, view_homography
from autolabel.report import load_fits
from autolabel.segment import BackgroundSkinSegmenter, describe_segmenter
from autolabel.session import open_session

pytestmark = pytest.mark.slow  # labels or fits whole sessions

# Chunks of 4 frames, each fitted with its 2 × 6 frames of context as one 16-frame track.
SETTINGS = LabelSettings(chunk=4)
N_FRAMES, N_EMPTY = 10, 2


def _rel_error_rows(d, truth):
    """Return the indices into the truth of the dataset's rows (by frame stem)."""
    order = {s: i for i, s in enumerate(truth.stems)}
    return np.array([order[f] for f in d["frame"]])


def _read_gray(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, f"{path}: not a readable image"
    return img


# ----------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    """Label a clean right-index tap session (10 finger + 2 empty frames), once."""
    root = tmp_path_factory.mktemp("label")
    truth = synth.make_session(root / "tap", "right", "index", "tap", N_FRAMES, rgb=True,
                               no_finger_frames=N_EMPTY)
    out = root / "tap.parquet"
    report = label_sessions([truth.path], out, SETTINGS, progress=False)
    return truth, out, report


def test_one_row_per_frame_in_time_order(labelled):
    truth, out, report = labelled
    d = load(out)
    assert report.frames == len(truth.stems) == N_FRAMES + N_EMPTY
    assert list(d["frame"]) == list(truth.stems)
    assert list(d["index"]) == list(range(len(truth.stems)))
    assert set(d["session"]) == {"tap"}
    assert set(d["hand"]) == {"right"} and set(d["digit"]) == {"index"}
    # One part file per finished chunk of 4.
    assert len(list(out.glob("part-*.parquet"))) == 3
    assert report.accepted == int(d["accepted"].sum())


def test_no_finger_rows(labelled):
    truth, out, _ = labelled
    d = load(out)
    empty = ~truth.present[_rel_error_rows(d, truth)]
    assert empty.sum() == N_EMPTY
    assert list(d["label"][empty]) == ["no_finger"] * N_EMPTY
    assert not d["accepted"][empty].any()
    assert list(d["reason"][empty]) == ["no finger"] * N_EMPTY
    assert np.isnan(d["tip"][empty]).all() and np.isnan(d["rotation"][empty]).all()
    assert list(d["mask_rear"][empty]) == [""] * N_EMPTY
    # Every finger frame is labelled with the digit's class.
    assert set(d["label"][~empty]) == {"index"}


def test_accepted_tips_match_the_truth(labelled):
    truth, out, _ = labelled
    d = load(out)
    idx = _rel_error_rows(d, truth)
    acc = d["accepted"].astype(bool)
    # A clean session: every finger frame passes the quality checks.
    assert acc.sum() == N_FRAMES
    assert truth.present[idx[acc]].all()
    err = np.linalg.norm(d["tip"][acc] - truth.tip[idx[acc]], axis=1)
    assert np.median(err) < 1.0, err
    assert err.max() < 2.5, err
    # Rotations are proper and close to the truth.
    R = d["rotation"][acc].astype(np.float64)
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-4)
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-4)
    cos = (np.trace(np.swapaxes(R, 1, 2) @ truth.rotation[idx[acc]], axis1=1, axis2=2) - 1) / 2
    assert np.median(np.degrees(np.arccos(np.clip(cos, -1, 1)))) < 10.0
    # tip = R · mesh tip + translation, the contract's pose convention.
    mesh_tip = np.asarray(builtin("index").tip, np.float64)
    assert np.allclose(R @ mesh_tip + d["translation"][acc], d["tip"][acc], atol=1e-3)
    # Smoothing moves a clean session's labels by a fraction of a millimetre at most; each
    # row keeps its own fit in ``tip_fit``; rows without a fit (no finger) have neither.
    moved = np.linalg.norm(d["tip"] - d["tip_fit"], axis=1)
    assert np.nanmax(moved[acc]) < 0.5, moved
    assert np.array_equal(d["tip"][~acc], d["tip_fit"][~acc], equal_nan=True)
    # The 2D tips found on the masks are near the projected truth; fits overlap the masks.
    for j, v in enumerate(VIEWS):
        e2d = np.linalg.norm(d[f"tip_2d_{v}"][acc] - truth.tip_2d[idx[acc], j], axis=1)
        assert np.median(e2d) < 2.0, (v, e2d)
        assert (d[f"iou_{v}"][acc] >= SETTINGS.quality.min_iou).all()
    assert (d["reason"][acc] == "").all()
    assert (d["steps"][acc] > 0).all() and np.isfinite(d["loss"][acc]).all()


def test_columns_and_types_follow_the_contract(labelled):
    _, out, _ = labelled
    table = pq.read_table(out)  # plain pyarrow on the dataset directory
    assert table.num_rows == N_FRAMES + N_EMPTY
    schema = table.schema
    strings = ("session", "frame", "hand", "digit", "reason")
    for name in strings:
        assert schema.field(name).type == pa.string(), name
    assert schema.field("index").type == pa.int64()
    for name, n in (("rotation", 9), ("translation", 3), ("tip", 3), ("tip_2d_rear", 2), ("tip_2d_top", 2)):
        t = schema.field(name).type
        assert pa.types.is_fixed_size_list(t) and t.list_size == n and t.value_type == pa.float32(), (name, t)
    for name in ("iou_rear", "iou_top", "loss"):
        assert pa.types.is_floating(schema.field(name).type), name
    assert pa.types.is_integer(schema.field("steps").type)
    assert schema.field("accepted").type == pa.bool_()
    # The package's own reader agrees with plain pyarrow.
    ours = read_table(out)
    assert ours.num_rows == table.num_rows
    assert sorted(ours.column("frame").to_pylist()) == sorted(table.column("frame").to_pylist())


def test_refined_masks_written_for_fitted_rows(labelled):
    truth, out, _ = labelled
    d = load(out)
    idx = _rel_error_rows(d, truth)
    fitted = truth.present[idx]
    for i in np.flatnonzero(fitted):
        for j, v in enumerate(VIEWS):
            path = Path(str(d[f"mask_{v}"][i]))  # load() gives absolute paths; the files hold them relative
            assert path.is_absolute() and path.is_relative_to(out)
            m = _read_gray(path)
            assert m.shape == (256, 256) and set(np.unique(m)) <= {0, 255}
            refined = m > 0
            full = _read_gray(truth.path / "masks" / v / f"{truth.stems[idx[i]]}.png") > 0
            distal = truth.distal_mask[idx[i], j]
            # Cut from the input mask around the tip: a part of it, and mostly the distal phalanx.
            assert refined.sum() > 100
            assert not (refined & ~full).any()
            assert refined.sum() < full.sum()
            inter = (refined & distal).sum()
            assert inter / refined.sum() > 0.8 and inter / distal.sum() > 0.6, (v, i)


def test_metadata_holds_rig_mesh_settings_version(labelled):
    truth, out, _ = labelled
    rig_json = json.loads((truth.path / "rig.json").read_text())
    part = sorted(out.glob("part-*.parquet"))[0]
    raw = pq.read_schema(part).metadata  # each file's own key-value metadata
    footer = {k.decode()[len("autolabel."):]: v.decode() for k, v in raw.items() if k.startswith(b"autolabel.")}
    footer = {k: json.loads(v) if v[:1] in "{[" else v for k, v in footer.items()}
    dataset_wide = metadata(out)
    # Part files and the dataset-wide entry hold the rigs by session id alike.
    sid = str(load(out)["session_id"][0])
    assert sid.startswith("tap-")
    for meta, rig in ((footer, footer["rig"][sid]), (dataset_wide, dataset_wide["rig"][sid])):
        assert {"rig", "mesh", "settings", "version"} <= set(meta)
        assert meta["version"] == autolabel.__version__
        for v in VIEWS:
            assert np.allclose(rig["views"][v]["K"], rig_json["views"][v]["K"])
            assert np.allclose(rig["views"][v]["R"], rig_json["views"][v]["R"])
            assert list(rig["views"][v]["image_size"]) == [256, 256]
        assert meta["mesh"]["index"]["tip_index"] == builtin("index").tip_index
        assert meta["settings"]["chunk"] == 4
        assert meta["settings"]["quality"]["min_iou"] == SETTINGS.quality.min_iou


def test_existing_output_needs_resume(labelled):
    truth, out, _ = labelled
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    with pytest.raises(DatasetError) as e:
        label_sessions([truth.path], out, SETTINGS, progress=False)
    assert str(out) in str(e.value)
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before


def test_resume_of_a_finished_dataset_computes_nothing(labelled):
    truth, out, _ = labelled
    before = load(out)
    rep = label_sessions([truth.path], out, SETTINGS, resume=True, progress=False)
    assert rep.skipped_chunks == 3 and rep.frames == 0
    after = load(out)
    assert list(after["frame"]) == list(before["frame"])
    np.testing.assert_array_equal(after["tip"], before["tip"])


# ----------------------------------------------------------------------------- raw frames

FRAME_W, FRAME_H = 400, 640
#: Quads in the raw frame: the rear view in the top half, the top view (mirrored) below.
ROI_REAR = [[30.0, 20.0], [370.0, 35.0], [360.0, 300.0], [40.0, 310.0]]
_TL, _TR, _BR, _BL = [50.0, 340.0], [350.0, 330.0], [380.0, 620.0], [20.0, 610.0]
ROI_TOP = [_TR, _TL, _BL, _BR]  # corners listed right to left: a mirror image


def _compose_frame(views: dict[str, np.ndarray], rois: dict[str, list]) -> np.ndarray:
    frame = np.zeros((FRAME_H, FRAME_W, 3), np.uint8)
    for v, img in views.items():
        h, w = img.shape[:2]
        Hinv = np.linalg.inv(view_homography(rois[v], (w, h)))
        warped = cv2.warpPerspective(img, Hinv, (FRAME_W, FRAME_H), flags=cv2.INTER_LINEAR)
        cover = cv2.warpPerspective(np.full((h, w), 255, np.uint8), Hinv, (FRAME_W, FRAME_H)) > 127
        frame[cover] = warped[cover]
    return frame


def _raw_session(tmp_path, n=4, masks=True):
    """A synthetic session whose views are composed into raw frames (frames/, ROIs in rig.json)."""
    truth = synth.make_session(tmp_path / "raw", "right", "index", "tap", n, rgb=True, no_finger_frames=0)
    s = truth.path
    rois = {"rear": ROI_REAR, "top": ROI_TOP}
    rig = json.loads((s / "rig.json").read_text())
    for v in VIEWS:
        rig["views"][v]["roi"] = rois[v]
    (s / "rig.json").write_text(json.dumps(rig))
    originals = {}
    (s / "frames").mkdir()
    for stem in truth.stems:
        views = {v: cv2.cvtColor(cv2.imread(str(s / "views" / v / f"{stem}.png")), cv2.COLOR_BGR2RGB) for v in VIEWS}
        originals[stem] = views
        frame = cv2.cvtColor(_compose_frame(views, rois), cv2.COLOR_RGB2BGR)
        assert cv2.imwrite(str(s / "frames" / f"{stem}.png"), frame)
    shutil.rmtree(s / "views")
    if not masks:
        shutil.rmtree(s / "masks")
    return truth, originals


def test_raw_frames_are_preprocessed_and_labelled(tmp_path):
    assert roi_is_mirrored(np.array(ROI_TOP)) and not roi_is_mirrored(np.array(ROI_REAR))
    truth, originals = _raw_session(tmp_path)
    s = truth.path

    out = tmp_path / "raw.parquet"
    rep = label_sessions([s], out, SETTINGS, progress=False)

    for v in VIEWS:
        assert sorted(p.stem for p in (s / "views" / v).glob("*.png")) == list(truth.stems)
    # The views come back as they were (resampled twice), the mirrored one un-mirrored.
    inner = np.s_[4:-4, 4:-4]
    for stem in truth.stems:
        for v in VIEWS:
            got = cv2.cvtColor(cv2.imread(str(s / "views" / v / f"{stem}.png")), cv2.COLOR_BGR2RGB).astype(float)
            want = originals[stem][v].astype(float)
            err = np.abs(got - want)[inner].mean()
            flipped = np.abs(got - want[:, ::-1])[inner].mean()
            assert err < 4.0 and flipped > 3 * err, (stem, v, err, flipped)
    d = load(out)
    assert rep.frames == 4 and list(d["frame"]) == list(truth.stems)
    assert d["accepted"].all()
    idx = _rel_error_rows(d, truth)
    assert np.median(np.linalg.norm(d["tip"] - truth.tip[idx], axis=1)) < 1.0


def test_interrupted_preprocessing_is_completed_and_bad_frames_get_rows(tmp_path):
    truth, _ = _raw_session(tmp_path, n=5)
    s = truth.path
    open_session(s)  # preprocesses every frame
    # As a kill leaves it: one frame with its rear view only, one with no view at all.
    (s / "views" / "top" / "000001.png").unlink()
    for v in VIEWS:
        (s / "views" / v / "000002.png").unlink()
    # And two raw frames that cannot be used: empty, and of another size.
    (s / "frames" / "000003.png").write_bytes(b"")
    frame = cv2.imread(str(s / "frames" / "000004.png"))
    assert cv2.imwrite(str(s / "frames" / "000004.png"), cv2.resize(frame, (frame.shape[1] // 2, frame.shape[0] // 2)))
    for v in VIEWS:  # their views from before are gone too, as they would be for new frames
        for stem in ("000003", "000004"):
            (s / "views" / v / f"{stem}.png").unlink()
    d = load(_label(s, tmp_path).out)
    assert list(d["frame"]) == list(truth.stems)  # every frame has a row
    for v in VIEWS:  # the interrupted frames were completed
        assert (s / "views" / v / "000001.png").is_file() and (s / "views" / v / "000002.png").is_file()
    reason = dict(zip(d["frame"], d["reason"], strict=True))
    assert str(s / "frames" / "000003.png") in reason["000003"] and "unreadable" in reason["000003"]
    assert "000004" in reason["000004"] and "the session's frames are" in reason["000004"]
    assert not d["accepted"][3:].any()
    assert np.isfinite(d["loss"][:3]).all()  # the completed frames were fitted


def test_views_of_another_capture_are_refused(tmp_path):
    truth, _ = _raw_session(tmp_path, n=3)
    s = truth.path
    open_session(s)
    for v in VIEWS:
        shutil.copy(s / "views" / v / "000000.png", s / "views" / v / "009999.png")
    with pytest.raises(SessionError) as e:
        open_session(s)
    assert "009999" in str(e.value) and "another capture" in str(e.value)


# ----------------------------------------------------------------------------- built-in segmenter


def test_session_without_masks_uses_the_builtin_segmenter(tmp_path):
    n_empty, n = 3, 5
    truth = synth.make_session(tmp_path / "seg", "right", "index", "tap", n, rgb=True, no_finger_frames=n_empty)
    shutil.rmtree(truth.path / "masks")
    session = open_session(truth.path)
    assert not session.has_masks
    assert session.no_finger_frames == truth.stems[:n_empty]
    out = tmp_path / "seg.parquet"
    label_sessions([truth.path], out, SETTINGS, progress=False)
    d = load(out)
    assert list(d["frame"]) == list(truth.stems)
    idx = _rel_error_rows(d, truth)
    present = truth.present[idx]
    assert list(d["label"][~present]) == ["no_finger"] * n_empty
    acc = d["accepted"].astype(bool)
    assert not acc[~present].any()
    assert acc[present].sum() >= n - 1, list(d["reason"])
    err = np.linalg.norm(d["tip"][acc] - truth.tip[idx[acc]], axis=1)
    assert np.median(err) < 1.0, err

    # The dataset records what segmented it; a resume that would segment its frames otherwise is
    # refused, naming what differs (its chunks would mix two segmenters' masks).
    sid = str(d["session_id"][0])
    assert metadata(out, session=sid)["segmenter"] == {sid: describe_segmenter(None)}
    assert describe_segmenter(None)["kind"] == "built-in" and describe_segmenter(None)["refine_px"] == 3
    with pytest.raises(SettingsError, match=r"refine_px 3.*refine_px 0"):
        label_sessions([truth.path], out, SETTINGS, resume=True, segmenter=BackgroundSkinSegmenter(refine_px=0),
                       progress=False)
    label_sessions([truth.path], out, SETTINGS, resume=True, segmenter=BackgroundSkinSegmenter(), progress=False)

    # Its masks are autolabel's own, so they are held to min_iou_segmented; masks a session
    # brings are not (the same frames, with their masks, pass an impossible one).
    impossible = dataclasses.replace(SETTINGS, quality=dataclasses.replace(SETTINGS.quality, min_iou_segmented=0.999))
    label_sessions([truth.path], tmp_path / "strict.parquet", impossible, progress=False)
    strict = load(tmp_path / "strict.parquet")
    assert not strict["accepted"].any()
    assert all("< 0.999" in r for r in strict["reason"][present]), list(strict["reason"])
    given = synth.make_session(tmp_path / "given", "right", "index", "tap", n, rgb=True, no_finger_frames=n_empty)
    label_sessions([given.path], tmp_path / "given.parquet", impossible, progress=False)
    assert load(tmp_path / "given.parquet")["accepted"].sum() >= n - 1

    # The report draws the threshold that applied: the dataset says where the masks came from.
    ours, theirs = load_fits(tmp_path / "strict.parquet"), load_fits(tmp_path / "given.parquet")
    assert ours.segmented(ours.sessions[0]) is True and theirs.segmented(theirs.sessions[0]) is False
    assert ours.quality_for(ours.sessions[0])["min_iou"] == 0.999
    assert theirs.quality_for(theirs.sessions[0])["min_iou"] == SETTINGS.quality.min_iou < 0.999


# ----------------------------------------------------------------------------- bad input


@pytest.fixture
def small(tmp_path):
    """Write a 4-frame synthetic session with views and masks (nothing fitted)."""
    return synth.make_session(tmp_path / "small", "right", "index", "tap", 4, rgb=True, no_finger_frames=0).path


def _label(session, tmp_path):
    return label_sessions([session], tmp_path / "out.parquet", SETTINGS, progress=False)


def test_missing_rig_json(small, tmp_path):
    (small / "rig.json").unlink()
    with pytest.raises(RigError) as e:
        _label(small, tmp_path)
    assert str(small / "rig.json") in str(e.value)
    assert not (tmp_path / "out.parquet").exists()


def test_malformed_rig_json(small, tmp_path):
    (small / "rig.json").write_text('{"schema": "autolabel.rig/1", "views": {')
    with pytest.raises(RigError) as e:
        _label(small, tmp_path)
    assert str(small / "rig.json") in str(e.value) and "JSON" in str(e.value)


def test_rig_json_missing_a_view(small, tmp_path):
    rig = json.loads((small / "rig.json").read_text())
    del rig["views"]["top"]
    (small / "rig.json").write_text(json.dumps(rig))
    with pytest.raises(RigError) as e:
        _label(small, tmp_path)
    assert str(small / "rig.json") in str(e.value) and "top" in str(e.value)


def test_empty_session(tmp_path, small):
    empty = tmp_path / "empty"
    for v in VIEWS:
        (empty / "views" / v).mkdir(parents=True)
    shutil.copy(small / "rig.json", empty / "rig.json")
    (empty / "session.json").write_text(json.dumps({"hand": "right", "digit": "index"}))
    with pytest.raises(SessionError) as e:
        _label(empty, tmp_path)
    assert str(empty / "views") in str(e.value) and "no frames" in str(e.value)


def test_unknown_hand_names_the_session(small, tmp_path):
    (small / "session.json").write_text(json.dumps({"digit": "index"}))
    with pytest.raises(SessionError) as e:
        _label(small, tmp_path)
    assert str(small) in str(e.value) and "hand" in str(e.value)
    # An explicit hand fixes it without touching session.json (nothing else is wrong).
    assert open_session(small, hand="right").hand == "right"


def _garbage(path):
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 500, dtype=np.uint8).tobytes())


def _truncate(path):
    path.write_bytes(path.read_bytes()[:120])


def _resize(path):
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert cv2.imwrite(str(path), cv2.resize(img, (200, 100), interpolation=cv2.INTER_NEAREST))


BAD_FILES = {  # case: (file, how it is broken, frame, fragments of its reason)
    "mask unreadable": ("masks/rear/000001.png", _garbage, "000001", ["not a readable image"]),
    "mask of another size": ("masks/top/000003.png", _resize, "000003", ["200×100", "256×256"]),
    "view missing": ("views/top/000002.png", Path.unlink, "000002", ["view missing"]),
    "view truncated, with masks": ("views/rear/000001.png", _truncate, "000001", ["not a readable image"]),
    "view of another size": ("views/rear/000002.png", _resize, "000002", ["200×100", "256×256"]),
}


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_one_bad_file_costs_its_frame_only(small, tmp_path, case):
    rel, breaks, frame, fragments = BAD_FILES[case]
    breaks(small / rel)
    rep = _label(small, tmp_path)
    d = load(rep.out)
    assert list(d["frame"]) == ["000000", "000001", "000002", "000003"]  # every frame has a row
    i = list(d["frame"]).index(frame)
    assert not d["accepted"][i] and str(small / rel) in d["reason"][i], d["reason"][i]
    assert all(f in d["reason"][i] for f in fragments), d["reason"][i]
    others = [k for k in range(4) if k != i]
    assert np.isfinite(d["loss"][others]).sum() >= 2, list(d["reason"])  # the rest is still fitted


def test_without_background_frames_the_builtin_segmenter_accepts_nothing(tmp_path):
    # Every frame shows the finger: a background model would hold it. Better no labels than wrong ones.
    truth = synth.make_session(tmp_path / "busy", "right", "index", "tap", 6, rgb=True, no_finger_frames=0)
    shutil.rmtree(truth.path / "masks")
    d = load(_label(truth.path, tmp_path).out)
    assert list(d["frame"]) == list(truth.stems) and not d["accepted"].any()
    assert all("built-in segmenter cannot be used" in r and "no two frames" in r for r in d["reason"]), d["reason"]


def test_an_unreadable_view_costs_its_frame_with_the_segmenter(tmp_path):
    truth = synth.make_session(tmp_path / "seg", "right", "index", "tap", 4, rgb=True, no_finger_frames=2)
    shutil.rmtree(truth.path / "masks")
    bad = truth.path / "views" / "top" / f"{truth.stems[3]}.png"
    _garbage(bad)
    d = load(_label(truth.path, tmp_path).out)
    assert list(d["frame"]) == list(truth.stems)
    i = list(d["frame"]).index(truth.stems[3])
    assert not d["accepted"][i] and str(bad) in d["reason"][i] and "not a readable image" in d["reason"][i]
    assert np.isfinite(d["loss"]).sum() >= 2, list(d["reason"])  # the other finger frames are fitted


@pytest.mark.parametrize("fit_refused", [False, True])
def test_a_displaced_frame_is_rejected_and_relabelled_from_its_neighbours(tmp_path, fit_refused):
    truth = synth.make_session(tmp_path / "s", "right", "index", "tap", 12, rgb=True)
    # Frame 6's masks moved by 24 px in both views: a gross segmentation failure.
    for v in VIEWS:
        p = truth.path / "masks" / v / f"{truth.stems[6]}.png"
        cv2.imwrite(str(p), np.roll(_read_gray(p), 24, axis=1))
    out = tmp_path / "s.parquet"
    label_sessions([truth.path], out, dataclasses.replace(SETTINGS, fit_refused=fit_refused), progress=False)
    d = load(out)
    i = int(np.flatnonzero(d["frame"] == truth.stems[6])[0])
    # The masks lie over the background, and their tips' rays miss: the front end's evidence
    # rejects the frame before any fit; fitted anyway, the fit misses too.
    assert not d["accepted"][i] and "not skin under the rear mask" in d["reason"][i], d["reason"][i]
    assert "the views' tips do not meet" in d["reason"][i], d["reason"][i]
    # The rows carry the evidence the checks judged: this frame's figures, as its reason gives them.
    assert f"rays {d['ray_gap_mm'][i]:.1f} mm apart" in d["reason"][i] and d["skin_rear"][i] < 0.25
    others_gaps = np.delete(d["ray_gap_mm"], i)
    assert np.all(others_gaps <= 3.0) and np.all(np.delete(d["skin_rear"], i) >= 0.25), others_gaps
    if fit_refused:
        assert "IoU" in d["reason"][i] or "off trend" in d["reason"][i], d["reason"][i]
        assert np.linalg.norm(d["tip_fit"][i] - truth.tip[6]) > 5.0 and d["steps"][i] > 0
    else:
        assert np.isnan(d["tip_fit"][i]).all() and d["steps"][i] == 0 and d["result"][i] == "not_fitted"
    assert np.linalg.norm(d["tip"][i] - truth.tip[6]) < 2.5  # the label its neighbours predict
    others = np.delete(np.arange(len(d["frame"])), i)
    assert d["accepted"][others].all(), d["reason"][others]
