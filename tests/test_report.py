"""Reports: overlays, contact sheets, plots and the HTML page of a dataset; the rig's mirrors.

The dataset here is written directly from a synthetic session's ground truth (no fitting),
so every layer has a known right answer: the fitted silhouette is the true distal phalanx
(drawn independently by OpenCV polygon fill in :mod:`autolabel.synth`), the projected tip is
the truth's ``tip_2d`` (``cv2.projectPoints``).
"""

from __future__ import annotations

import functools
import json
import re

import cv2
import numpy as np
import pytest
from matplotlib.figure import Figure

from autolabel import synth
from autolabel.conventions import VIEWS
from autolabel.datasets import DatasetError, DatasetWriter, make_row, mesh_metadata
from autolabel.label import LabelSettings
from autolabel.meshes import builtin
from autolabel.report import (
    MASK_RGB,
    SILHOUETTE_RGB,
    TIP_EST_RGB,
    TIP_PROJ_RGB,
    contact_sheet,
    dataset_mesh,
    draw_fit_overlay,
    draw_phone,
    fit_figure,
    frame_layers,
    frustum_corners,
    inspect_dataset,
    load_fits,
    mirror_planes,
    select_frames,
    worst_frames,
)
from autolabel.rig import PhoneGeometry

N_FRAMES = 5  # after one frame without a finger


def _write_dataset(tmp_path, mesh_meta=None, name="truth.parquet"):
    truth = synth.make_session(tmp_path / "s1", "right", "index", "tap", N_FRAMES, no_finger_frames=1, seed=3)
    rig = synth.paper_rig()
    mesh = builtin("index")
    meta = {
        "settings": LabelSettings().to_json(),
        "mesh": {"index": mesh_meta or mesh_metadata(mesh)},
        "rig": {"s1": rig.to_json()},
        "version": "test",
    }
    out = tmp_path / name
    rng = np.random.default_rng(0)
    with DatasetWriter(out, meta) as w:
        rows = []
        for i, stem in enumerate(truth.stems):
            base = dict(session="s1", frame=stem, index=i, hand="right", digit="index",
                        session_path=str(truth.path))
            if not truth.present[i]:
                rows.append(make_row(**base, label="no_finger", reason="no finger"))
                continue
            masks = {v: w.write_mask("s1", v, stem, truth.distal_mask[i, j]) for j, v in enumerate(VIEWS)}
            # A detected 2D tip a few px off the truth, as tip detection gives.
            est = truth.tip_2d[i] + rng.uniform(-3, 3, (2, 2))
            accepted = i % 2 == 1
            rows.append(make_row(
                **base, rotation=truth.rotation[i], translation=truth.translation[i], tip=truth.tip[i],
                tip_2d_rear=est[0], tip_2d_top=est[1], iou_rear=0.95 - 0.02 * i, iou_top=0.9 + 0.01 * i,
                loss=10.0 * i, steps=5 + i, tip_error_2d_rear=1.0, tip_error_2d_top=2.0, accepted=accepted,
                reason="" if accepted else "IoU rear 0.75 < 0.8", mask_rear=masks["rear"], mask_top=masks["top"],
            ))
        w.write_chunk("s1", 0, rows, metadata={"rig": rig.to_json()})
    return out, truth


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return _write_dataset(tmp_path_factory.mktemp("inspect"))


def _iou(a, b):
    return np.logical_and(a, b).sum() / np.logical_or(a, b).sum()


def test_layers_match_the_independent_truth(dataset):
    path, truth = dataset
    fits = load_fits(path)
    assert fits.notes == []
    for i in (1, 4):
        layers = frame_layers(fits, i)
        for j, v in enumerate(VIEWS):
            L = layers[v]
            # Projected 3D tip = the truth's cv2.projectPoints tip.
            np.testing.assert_allclose(L.tip_proj, truth.tip_2d[i, j], atol=0.02)
            # Our rasterizer at the true pose, thresholded, against OpenCV polygon fill.
            assert _iou(L.silhouette >= 0.5, truth.distal_mask[i, j]) > 0.85  # σ = 1: the 0.5 level lies ~1 px outside
            assert np.array_equal(L.mask > 0, truth.distal_mask[i, j])
            assert L.image.shape == (256, 256, 3)
    empty = frame_layers(fits, 0)
    assert all(empty[v].silhouette is None and empty[v].tip_proj is None and empty[v].mask is None for v in VIEWS)


def _pixel(image, scale, u, v):
    """Read the colour of an upscaled drawing at view pixel ``(u, v)``."""
    return tuple(image[int(round((v + 0.5) * scale - 0.5)), int(round((u + 0.5) * scale - 0.5))])


def test_overlay_marks_the_tips_and_outlines():
    img = np.full((64, 64, 3), 90, np.uint8)
    mask = np.zeros((64, 64), bool)
    mask[20:40, 10:30] = True
    sil = np.zeros((64, 64), np.float32)
    sil[22:42, 12:32] = 1.0
    for scale in (1, 3):
        out = draw_fit_overlay(img, mask, sil, tip_est=(50.0, 10.0), tip_proj=(45.0, 52.0), scale=scale)
        assert out.shape == (64 * scale, 64 * scale, 3)
        px = functools.partial(_pixel, out, scale)
        assert px(45.0, 52.0) == TIP_PROJ_RGB
        assert px(50.0, 10.0) == TIP_EST_RGB  # the cross's centre
        assert px(52.0, 10.0) == TIP_EST_RGB  # and its arm
        # Tint inside the mask (away from the outline), untouched background elsewhere.
        inside = np.array(px(15.0, 25.0), float)
        assert np.all(np.abs(inside - (0.65 * 90 + 0.35 * np.array(MASK_RGB))) <= 1)
        assert px(5.0, 5.0) == (90, 90, 90)
        # The silhouette outline runs along the 0.5 level set (rows 22..41, cols 12..31).
        outline = np.all(out == SILHOUETTE_RGB, axis=2)
        ys, xs = np.nonzero(outline)
        u, v = (xs + 0.5) / scale - 0.5, (ys + 0.5) / scale - 0.5
        assert len(xs) > 40
        assert np.all((u > 10.5) & (u < 32.5) & (v > 20.5) & (v < 42.5))
        assert not outline[int((32 + 0.5) * scale), int((22 + 0.5) * scale)]  # the interior is not outlined
    # NaN / None layers are skipped.
    out = draw_fit_overlay(img, None, None, tip_est=(np.nan, np.nan), tip_proj=None)
    assert np.array_equal(out, img)


def test_inspect_dataset_writes_the_page(dataset, tmp_path):
    path, truth = dataset
    page = inspect_dataset(path, tmp_path / "out", worst=3)
    assert page == tmp_path / "out" / "index.html"
    text = page.read_text()
    links = re.findall(r"src='([^']+)'", text)
    for expected in ("sheet_highest_loss.png", "sheet_lowest_IoU.png", "sheet_rejected.png", "timeline_s1.png",
                     "histograms.png", "trajectory.png"):
        assert expected in links
    for link in links:
        assert not link.startswith("/") and "://" not in link  # relative links only
        img = cv2.imread(str(page.parent / link))
        assert img is not None and img.shape[0] > 100 and img.shape[1] > 100
        assert img.std() > 10, f"{link} looks blank"
    # Highest loss first: frames 5, 4, 3 (loss 10·i); rejected: fitted ones first, the empty frame last.
    assert text.index("000005") < text.index("000004")
    assert "no finger" in text
    sheet = cv2.cvtColor(cv2.imread(str(page.parent / "sheet_highest_loss.png")), cv2.COLOR_BGR2RGB)
    for colour in (TIP_PROJ_RGB, SILHOUETTE_RGB):
        assert np.all(sheet == colour, axis=2).sum() > 50, colour


def test_sessions_sharing_a_name_are_kept_apart(tmp_path):
    """``day1/s1`` and ``day2/s1`` in one dataset: two sessions in the report, not one of twice the rows."""
    rig, mesh = synth.paper_rig(), builtin("index")
    meta = {"settings": LabelSettings().to_json(), "mesh": {"index": mesh_metadata(mesh)}, "version": "test"}
    out = tmp_path / "two.parquet"
    truths = {}
    with DatasetWriter(out, meta) as w:
        for day, seed in (("day1", 3), ("day2", 4)):
            truth = synth.make_session(tmp_path / day / "s1", "right", "index", "tap", 3, seed=seed)
            sid = f"s1-{day}"
            truths[sid] = truth
            rows = [make_row(session="s1", session_id=sid, frame=stem, index=i, hand="right", digit="index",
                             session_path=str(truth.path), rotation=truth.rotation[i],
                             translation=truth.translation[i], tip=truth.tip[i], accepted=True, loss=float(i))
                    for i, stem in enumerate(truth.stems)]
            w.write_chunk(sid, 0, rows, metadata={"rig": rig.to_json()})
    fits = load_fits(out)
    assert sorted(set(fits.arrays["session"].tolist())) == ["s1-day1", "s1-day2"]
    for sid, truth in truths.items():  # each id's rows are its own session's
        rows = fits.arrays["session"] == sid
        np.testing.assert_allclose(fits.arrays["tip"][rows], truth.tip, atol=1e-6)
    assert len(load_fits(out, session="s1").arrays["frame"]) == 6  # the name selects both
    assert len(load_fits(out, session="s1-day2").arrays["frame"]) == 3
    page = inspect_dataset(out, tmp_path / "report")
    links = re.findall(r"src='([^']+)'", page.read_text())
    assert "timeline_s1-day1.png" in links and "timeline_s1-day2.png" in links


def test_frames_argument_and_the_figure(dataset, tmp_path):
    path, truth = dataset
    page = inspect_dataset(path, tmp_path / "sel", frames=[("s1", "000002"), "000003"])
    assert "sheet_selected.png" in page.read_text()
    with pytest.raises(DatasetError, match="000099"):
        inspect_dataset(path, tmp_path / "bad", frames=["000099"])
    fits = load_fits(path)
    fig = fit_figure(fits, ("s1", "000002"), truth_tip=truth.tip[2])
    assert len(fig.axes) == 4
    assert "error 0.00 mm" in fig.get_suptitle()


def test_selection_and_worst_frames(dataset):
    path, _ = dataset
    a = load_fits(path).arrays
    assert select_frames(a, ["000002", ("s1", "000004"), "s1/000001", 3]) == [2, 4, 1, 3]
    with pytest.raises(DatasetError):
        select_frames(a, [("s2", "000001")])
    groups = worst_frames(a, k=2)
    assert groups["highest loss"] == [5, 4]
    assert groups["lowest IoU"] == [5, 4]  # min(iou_rear, iou_top) falls with i
    rejected = worst_frames(a, k=10)["rejected"]
    assert rejected == [4, 2, 0]  # fitted rejects by loss, then the frame never fitted


def test_unknown_mesh_is_noted(tmp_path):
    # A dataset written before meshes were stored in it: a name and a hash only.
    meta = {k: v for k, v in mesh_metadata(builtin("index")).items() if k not in ("vertices", "faces")}
    meta.update(name="scanned_index", sha1="0" * 40)
    path, _ = _write_dataset(tmp_path, meta)
    fits = load_fits(path)
    assert fits.meshes["index"] is None and "not built in" in fits.notes[0]
    layers = frame_layers(fits, 1)
    assert layers["rear"].silhouette is None and layers["rear"].tip_proj is not None
    page = inspect_dataset(path, tmp_path / "out", worst=2)
    assert "not built in" in page.read_text()
    # The caller's mesh draws them.
    assert frame_layers(load_fits(path, mesh=builtin("index")), 1)["rear"].silhouette is not None


def test_contact_sheet_layout():
    cells = [([np.zeros((30, 40, 3), np.uint8)] * 2, ["a", "b"], k % 2 == 0) for k in range(5)]
    sheet = contact_sheet(cells, cols=2)
    assert sheet.shape[0] > 3 * 30 and sheet.shape[1] > 2 * 80


def test_mirrors_and_frusta_of_the_paper_rig():
    rig = synth.paper_rig()
    planes = mirror_planes(rig)
    top = planes["top"]
    assert abs(top["point"][2] - synth.PHONE.top_mirror_z_mm) < 1e-3 and top["angle_deg"] < 1e-3
    # Reflecting the front camera in each mirror gives the virtual camera.
    c = np.array(synth.PHONE.front_camera_mm)
    for v in VIEWS:
        p, n = planes[v]["point"], planes[v]["normal"]
        reflected = c - 2 * ((c - p) @ n) * n
        np.testing.assert_allclose(reflected, np.asarray(rig[v].center_mm), atol=1e-3)
        corners = frustum_corners(rig[v], 100.0)
        R, t = np.asarray(rig[v].R, float), np.asarray(rig[v].t, float)
        uv, _ = cv2.projectPoints(corners, cv2.Rodrigues(R)[0], t, np.asarray(rig[v].K, float), None)
        outer = [[-0.5, -0.5], [255.5, -0.5], [255.5, 255.5], [-0.5, 255.5]]
        np.testing.assert_allclose(uv.reshape(4, 2), outer, atol=1e-3)
        np.testing.assert_allclose((corners @ R.T + t)[:, 2], 100.0, atol=1e-3)


def test_the_phone_drawn_is_the_one_given():
    phone = PhoneGeometry(body_mm=(70.0, 150.0), thickness_mm=9.0, front_camera_mm=(12.0, -5.0, 0.0),
                          top_mirror_z_mm=60.0)
    ax_xy, ax_yz = Figure().subplots(1, 2)
    draw_phone(ax_xy, "xy", phone)
    draw_phone(ax_yz, "yz", phone)
    body, screen = (patch.get_bbox().bounds for patch in ax_xy.patches)  # (x0, y0, width, height)
    np.testing.assert_allclose(body, (-35.0, -150.0, 70.0, 150.0))
    lo, hi = phone.screen_corners_mm.min(0), phone.screen_corners_mm.max(0)
    np.testing.assert_allclose(screen, (lo[0], lo[1], hi[0] - lo[0], hi[1] - lo[1]))
    np.testing.assert_allclose(np.ravel(ax_xy.lines[0].get_xydata()), (12.0, -5.0))
    np.testing.assert_allclose(ax_yz.patches[0].get_bbox().bounds, (-150.0, -9.0, 150.0, 9.0))
    assert any(np.allclose(line.get_ydata(), 60.0) for line in ax_yz.lines)  # the top mirror


def test_a_custom_mesh_is_rebuilt_from_the_dataset_itself(tmp_path):
    # Not a built-in mesh: only the geometry stored in the dataset can draw its silhouettes.
    odd = builtin("index").scaled(1.13)
    odd = type(odd)(odd.vertices, odd.faces, odd.tip_index, odd.length_mm, "my_scan.ply")
    entry = json.loads(json.dumps(mesh_metadata(odd)))  # as the metadata stores it
    mesh, note = dataset_mesh(entry, "index")
    assert note == "" and mesh is not None
    np.testing.assert_array_equal(mesh.vertices, odd.vertices)
    np.testing.assert_array_equal(mesh.faces, odd.faces)
    assert mesh.tip_index == odd.tip_index
    entry["vertices"][0][0] += 1.0
    mesh, note = dataset_mesh(entry, "index")
    assert mesh is None and "do not match their sha1" in note
