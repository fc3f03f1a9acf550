"""Preprocessing: ROI → view homographies, the pixel-centre convention, un-mirroring, sessions.

Raw frames are built independently of the code under test: by ``cv2.resize`` into
axis-aligned boxes (whose sampling grid is the documented convention) or by warping known
view images with a homography the test computes itself from the documented corner table.
"""

from __future__ import annotations

import inspect
import json
import os

import cv2
import imageio.v3 as iio
import numpy as np
import pytest

from autolabel.errors import RigError
from autolabel.io import read_rgb
from autolabel.preprocess import (
    FrameError,
    PreprocessError,
    check_roi,
    iter_frames,
    preprocess_session,
    roi_is_mirrored,
    view_corners,
    view_homography,
    warp_view,
)


def write_rig(path, rois: dict, size=(64, 48)):
    """Write a rig.json with simple cameras; only ``image_size`` and ``roi`` matter here."""
    w, h = size
    views = {}
    for name, roi in rois.items():
        views[name] = {"image_size": [w, h], "K": [[100, 0, w / 2 - 0.5], [0, 100, h / 2 - 0.5], [0, 0, 1]],
                       "dist": [0, 0, 0, 0, 0], "R": np.eye(3).tolist(), "t": [0, 0, 100]}
        if roi is not None:
            views[name]["roi"] = np.asarray(roi, float).tolist()
    path.write_text(json.dumps({"schema": "autolabel.rig/1", "views": views}))
    return path


def ramp_view(w, h, slope_x=2.5, slope_y=1.5, colour=(1.0, 0.6, 0.3)):
    """Draw a linear ramp, which bilinear resampling reproduces exactly.

    So any residual is a geometric error (a half-pixel shift costs ``slope / 2`` grey levels).
    """
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    grey = 10 + slope_x * u + slope_y * v
    return np.clip(np.stack([grey * c + 20 * (1 - c) for c in colour], -1), 0, 255).round().astype(np.uint8)


def box_roi(c0, r0, bw, bh, mirrored=False):
    """Return the ROI of the pixel box ``[c0, c0 + bw) × [r0, r0 + bh)``.

    Its outer edges, in pixel-centre coordinates. ``mirrored`` lists it left-right reversed.
    """
    x0, y0, x1, y1 = c0 - 0.5, r0 - 0.5, c0 + bw - 0.5, r0 + bh - 0.5
    if mirrored:
        return np.array([[x1, y0], [x0, y0], [x0, y1], [x1, y1]])
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


# --------------------------------------------------------------------------- geometry


def test_full_frame_roi_is_identity():
    H = view_homography(view_corners((64, 48)), (64, 48))
    np.testing.assert_allclose(H, np.eye(3), atol=1e-6)


def test_box_roi_matches_resize_grid_and_unmirrors():
    """A view upsampled 2× into a box by cv2.resize comes back exactly (pixel-centre convention).

    And the left-right reflected copy, with its ROI listed reversed, comes back un-mirrored.
    """
    w, h = 64, 48
    view = ramp_view(w, h)
    frame = np.zeros((200, 300, 3), np.uint8)
    big = cv2.resize(view, (2 * w, 2 * h), interpolation=cv2.INTER_LINEAR)
    frame[10:10 + 2 * h, 20:20 + 2 * w] = big
    frame[100:100 + 2 * h, 160:160 + 2 * w] = big[:, ::-1]          # what a mirror shows
    plain, mirror = box_roi(20, 10, 2 * w, 2 * h), box_roi(160, 100, 2 * w, 2 * h, mirrored=True)
    assert not roi_is_mirrored(plain) and roi_is_mirrored(mirror)
    inner = (slice(2, -2), slice(2, -2))
    for roi in (plain, mirror):
        got = warp_view(frame, view_homography(roi, (w, h)), (w, h)).astype(float)
        err = got[inner] - view[inner]
        # A half-pixel convention error would leave a mean offset of ~(2.5 + 1.5) / 2 grey levels.
        assert abs(err.mean()) < 0.3, err.mean()
        assert np.abs(err).mean() < 0.6
    # Without the reversed corner order the mirrored copy would read backwards.
    wrong = warp_view(frame, view_homography(box_roi(160, 100, 2 * w, 2 * h), (w, h)), (w, h))
    assert np.abs(wrong[inner].astype(float) - view[inner]).mean() > 30


def test_check_roi_rejects_bad_quads():
    size = (400, 640)
    good = [[10, 10], [300, 20], [310, 300], [5, 290]]
    np.testing.assert_array_equal(check_roi(good, size), np.asarray(good, float))
    check_roi(np.asarray(good)[[1, 0, 3, 2]], size)                 # mirrored order is fine
    check_roi(view_corners(size), size)                              # the whole frame is fine
    cases = {
        "outside": [[10, 10], [400.5, 20], [310, 300], [5, 290]],
        "self-intersecting": [[10, 10], [310, 300], [300, 20], [5, 290]],
        "degenerate": [[10, 10], [10.2, 10], [10.2, 10.5], [10, 10.5]],
        "in a line": [[10, 10], [100, 10], [200, 10], [5, 290]],
        "concave": [[10, 10], [300, 10], [100, 100], [10, 300]],
    }
    for word, roi in cases.items():
        with pytest.raises(PreprocessError, match=word) as info:
            check_roi(roi, size, "S/rig.json: views.top.roi")
        assert "S/rig.json: views.top.roi" in str(info.value)


# --------------------------------------------------------------------------- sessions


def textured_view(size, seed, text):
    """Smooth colour texture with large blurred text: asymmetric, so a mirror shows."""
    w, h = size
    rng = np.random.default_rng(seed)
    base = cv2.resize(rng.uniform(40, 200, (6, 6, 3)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    img = np.clip(base, 0, 255).astype(np.uint8)
    cv2.rectangle(img, (8, 8), (48, 48), (250, 250, 250), -1)        # marker at the view's top-left
    cv2.putText(img, text, (60, h // 2 + 30), cv2.FONT_HERSHEY_SIMPLEX, 3.0, (10, 10, 60), 12)
    return cv2.GaussianBlur(img, (0, 0), 2.0)


def render_raw(frame_size, views_rois):
    """Render a raw frame with each view image warped into its ROI by the documented homography.

    The homography is written out here: roi[k] ↔ view outer corner k, in pixel-centre
    coordinates.
    """
    W, H = frame_size
    raw = np.zeros((H, W, 3), np.uint8)
    for view, roi in views_rois:
        h, w = view.shape[:2]
        corners = np.float32([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
        to_view = cv2.getPerspectiveTransform(np.float32(roi), corners)
        warped = cv2.warpPerspective(view, np.linalg.inv(to_view), (W, H), flags=cv2.INTER_LINEAR)
        inside = np.zeros((H, W), np.uint8)
        cv2.fillConvexPoly(inside, np.round(roi).astype(np.int32), 1)
        raw[inside.astype(bool)] = warped[inside.astype(bool)]
    return raw


# The paper's capture: 400 × 640 portrait frames, two mirror views of 256 × 256 stacked.
FRAME = (400, 640)
REAR_ROI = np.array([[30, 350], [375, 335], [390, 620], [15, 630]], float)   # as seen
TOP_ROI = np.array([[360, 20], [40, 10], [20, 300], [385, 310]], float)      # mirrored: reversed


def test_session_recovers_views_and_unmirrors(tmp_path):
    size = (256, 256)
    rear, top = textured_view(size, 1, "R4"), textured_view(size, 2, "T7")
    raw = render_raw(FRAME, [(rear, REAR_ROI), (top[:, ::-1].copy(), TOP_ROI[[1, 0, 3, 2]])])
    # The raw frame really shows the top view mirrored: its top-left marker lies at the
    # quad's top-right, i.e. at TOP_ROI[0].
    ys, xs = np.nonzero((raw[:330] > 240).all(-1))
    assert np.hypot(xs.mean() - TOP_ROI[0, 0], ys.mean() - TOP_ROI[0, 1]) < 60
    (tmp_path / "frames").mkdir()
    cv2.imwrite(str(tmp_path / "frames" / "000000.png"), raw[..., ::-1])
    write_rig(tmp_path / "rig.json", {"rear": REAR_ROI, "top": TOP_ROI}, size)
    report = preprocess_session(tmp_path)
    assert report.written == ("000000",) and report.ok and report.frame_size == FRAME
    inner = (slice(6, -6), slice(6, -6))
    for name, truth in (("rear", rear), ("top", top)):
        got = read_rgb(tmp_path / "views" / name / "000000.png").astype(float)
        assert got.shape == (256, 256, 3)
        err = np.abs(got[inner] - truth[inner]).mean()
        flipped = np.abs(got[inner] - truth[:, ::-1][inner]).mean()
        assert err < 3.0, (name, err)
        assert flipped > 10 * err, (name, flipped)                  # reads the right way round


def test_roi_outside_frame_names_rig_and_view(tmp_path):
    (tmp_path / "frames").mkdir()
    cv2.imwrite(str(tmp_path / "frames" / "000000.png"), np.zeros((640, 400, 3), np.uint8))
    bad_top = TOP_ROI + [0, -30]                                     # off the top edge
    write_rig(tmp_path / "rig.json", {"rear": REAR_ROI, "top": bad_top}, (64, 64))
    with pytest.raises(PreprocessError) as info:
        preprocess_session(tmp_path)
    message = str(info.value)
    assert str(tmp_path / "rig.json") in message and "views.top.roi" in message and "outside" in message


def test_missing_roi_names_view(tmp_path):
    (tmp_path / "frames").mkdir()
    cv2.imwrite(str(tmp_path / "frames" / "000000.png"), np.zeros((640, 400, 3), np.uint8))
    write_rig(tmp_path / "rig.json", {"rear": REAR_ROI, "top": None})
    with pytest.raises(PreprocessError, match=r"views\.top has no 'roi'"):
        preprocess_session(tmp_path)


def test_bad_rig_file_is_rig_error(tmp_path):
    (tmp_path / "frames").mkdir()
    cv2.imwrite(str(tmp_path / "frames" / "000000.png"), np.zeros((8, 8, 3), np.uint8))
    (tmp_path / "rig.json").write_text("{not json")
    with pytest.raises(RigError, match="rig.json"):
        preprocess_session(tmp_path)


def test_unreadable_frame_is_reported_and_rest_processed_then_resumes(tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    rng = np.random.default_rng(0)
    for i in (0, 2, 3):
        cv2.imwrite(str(frames / f"{i:06d}.png"), rng.integers(0, 255, (640, 400, 3), np.uint8))
    (frames / "000001.png").write_bytes(b"not a png at all")
    write_rig(tmp_path / "rig.json", {"rear": REAR_ROI, "top": TOP_ROI})
    seen = []
    with pytest.warns(FrameError, match="000001"):
        report = preprocess_session(tmp_path, progress=lambda done, total: seen.append((done, total)))
    assert report.written == ("000000", "000002", "000003")
    assert len(report.failures) == 1
    failure = report.failures[0]
    assert failure.stem == "000001" and failure.source.endswith("000001.png")
    assert seen[-1] == (4, 4)
    for view in ("rear", "top"):
        assert sorted(p.name for p in (tmp_path / "views" / view).iterdir()) == \
            ["000000.png", "000002.png", "000003.png"]
    # Resume: finished frames are neither re-read nor rewritten.
    mtime = os.stat(tmp_path / "views" / "rear" / "000002.png").st_mtime_ns
    errors = []
    again = preprocess_session(tmp_path, on_error=errors.append)
    assert again.written == () and again.skipped == 3 and [e.stem for e in errors] == ["000001"]
    assert os.stat(tmp_path / "views" / "rear" / "000002.png").st_mtime_ns == mtime
    assert not list((tmp_path / "views" / "rear").glob(".*"))       # no temporary files left


def test_image_folder_order_and_errors_without_session(tmp_path):
    for stem in ("b", "a", "c"):
        cv2.imwrite(str(tmp_path / f"{stem}.jpg"), np.full((4, 6, 3), ord(stem), np.uint8))
    (tmp_path / "notes.txt").write_text("ignored")
    stems = [(s, rgb.shape) for s, rgb in iter_frames(tmp_path)]
    assert stems == [("a", (4, 6, 3)), ("b", (4, 6, 3)), ("c", (4, 6, 3))]
    assert [s for s, _ in iter_frames(tmp_path, skip=lambda s: s == "b")] == ["a", "c"]
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(PreprocessError, match="no frame images or video"):
        list(iter_frames(empty))


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # the test's own ffmpeg writer
def test_video_is_streamed(tmp_path):
    n, (w, h) = 6, (160, 128)                                        # multiples of 16: no resize
    u = np.linspace(0, 1, w)[None, :, None]
    clip = [np.clip(255 * np.concatenate([u.repeat(h, 0), np.full((h, w, 1), i / n),
                                          np.full((h, w, 1), 0.5)], -1), 0, 255).astype(np.uint8)
            for i in range(n)]
    frames = tmp_path / "frames"
    frames.mkdir()
    iio.imwrite(frames / "clip.mp4", np.stack(clip), plugin="FFMPEG", fps=30)
    it = iter_frames(frames)
    assert inspect.isgenerator(it)
    stem, first = next(it)                                           # available before the rest is decoded
    assert stem == "000000" and first.shape == (h, w, 3) and first.dtype == np.uint8
    rest = list(it)
    assert [s for s, _ in rest] == [f"{i:06d}" for i in range(1, n)]
    for i, (_, rgb) in enumerate([(stem, first)] + rest):
        assert np.abs(rgb.astype(float) - clip[i]).mean() < 6       # lossy codec, same content
    roi = box_roi(0, 0, w, h)
    write_rig(tmp_path / "rig.json", {"rear": roi, "top": roi[[1, 0, 3, 2]]}, (w // 2, h // 2))
    report = preprocess_session(tmp_path)
    assert report.written == tuple(f"{i:06d}" for i in range(n)) and report.source == frames
    top = read_rgb(tmp_path / "views" / "top" / "000003.png").astype(float)
    assert top[:, 0, 0].mean() > top[:, -1, 0].mean() + 100          # un-mirrored: red falls to the right


def test_broken_video_raises(tmp_path):
    (tmp_path / "clip.mp4").write_bytes(b"\x00" * 100)
    with pytest.raises(PreprocessError, match="clip.mp4"):
        list(iter_frames(tmp_path / "clip.mp4"))
