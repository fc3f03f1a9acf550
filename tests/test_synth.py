"""Synthetic sessions: the paper's rig, views that see the fingertip, truth files, mask noise."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from autolabel import synth
from autolabel.meshes import builtin
from autolabel.rig import load_rig

COMBOS = [("right", "index"), ("left", "index"), ("right", "thumb"), ("left", "thumb")]
N = 6


def camera_centre(cam) -> np.ndarray:
    return -np.asarray(cam.R, np.float64).T @ np.asarray(cam.t, np.float64)


def pinhole(cam, X) -> np.ndarray:
    """Plain pinhole projection (the synthetic rig has no distortion)."""
    assert np.allclose(np.asarray(cam.dist), 0.0)
    x = np.asarray(cam.R, np.float64) @ np.asarray(X, np.float64) + np.asarray(cam.t, np.float64)
    p = np.asarray(cam.K, np.float64) @ (x / x[2])
    return p[:2]


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    return {(h, d): synth.make_session(root / f"{h}_{d}", h, d, "tap", N, rgb=False) for h, d in COMBOS}


def test_rig_rotations_are_proper():
    rig = synth.paper_rig()
    for view in ("rear", "top"):
        R = np.asarray(rig[view].R, np.float64)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-6)
        assert rig[view].image_size == (256, 256)


def test_top_camera_is_the_front_camera_mirrored_78mm_up():
    rig = synth.paper_rig()
    c = camera_centre(rig["top"])
    assert c[2] == pytest.approx(2 * 78.0, abs=1e-3)  # 156 mm above the screen
    np.testing.assert_allclose(c[:2], np.array(synth.PHONE.front_camera_mm[:2]), atol=1e-3)
    # It looks down at the screen: its optical axis has a large −z component.
    assert np.asarray(rig["top"].R, np.float64)[2, 2] < -0.9
    # The rear camera sits above the phone's top edge, above the screen plane.
    rear = camera_centre(rig["rear"])
    assert rear[1] > 0 and rear[2] > 0


def test_rig_scales_with_view_size():
    big = synth.paper_rig(512)
    small = synth.paper_rig(256)
    for view in ("rear", "top"):
        np.testing.assert_allclose(np.asarray(big[view].K)[0, 0], 2 * np.asarray(small[view].K)[0, 0], rtol=1e-6)
        assert big[view].image_size == (512, 512)


@pytest.mark.parametrize("hand,digit", COMBOS)
def test_views_see_the_fingertip(sessions, hand, digit):
    truth = sessions[(hand, digit)]
    rig = load_rig(truth.path / "rig.json")
    mesh = builtin(digit)
    assert truth.tip_2d.shape == (N, 2, 2) and truth.distal_mask.shape == (N, 2, 256, 256)
    for i, stem in enumerate(truth.stems):
        R = truth.rotation[i]
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-6)
        np.testing.assert_allclose(truth.tip[i], R @ mesh.tip + truth.translation[i], atol=1e-6)
        assert truth.tip[i][2] > 0  # above the screen
        for j, view in enumerate(("rear", "top")):
            uv = truth.tip_2d[i, j]
            assert np.all((uv >= 0) & (uv <= 255)), (view, i, uv)  # inside the image
            np.testing.assert_allclose(uv, pinhole(rig[view], truth.tip[i]), atol=1e-4)
            full = cv2.imread(str(truth.path / "masks" / view / f"{stem}.png"), cv2.IMREAD_GRAYSCALE) > 0
            distal = truth.distal_mask[i, j]
            assert distal.sum() > 100 and full.sum() > distal.sum()
            assert not (distal & ~full).any()  # the distal phalanx is part of the drawn finger
            # The tip vertex projects on (or right next to) the distal mask.
            ys, xs = np.nonzero(distal)
            assert np.min(np.hypot(xs - uv[0], ys - uv[1])) <= 1.5


def test_session_files_and_truth_round_trip(sessions):
    truth = sessions[("right", "index")]
    meta = json.loads((truth.path / "session.json").read_text())
    assert meta["hand"] == "right" and meta["digit"] == "index" and meta["fps"] == 30
    back = synth.load_truth(truth.path)
    assert back.stems == truth.stems and back.hand == "right" and back.digit == "index"
    for name in ("rotation", "translation", "tip", "tip_2d", "present", "distal_mask"):
        np.testing.assert_array_equal(getattr(back, name), getattr(truth, name))
    assert back.distal_mask.dtype == bool
    rig = load_rig(truth.path / "rig.json")
    ref = synth.paper_rig()
    for view in ("rear", "top"):
        np.testing.assert_allclose(np.asarray(rig[view].K), np.asarray(ref[view].K), atol=1e-5)
        np.testing.assert_allclose(np.asarray(rig[view].R), np.asarray(ref[view].R), atol=1e-6)


def test_no_finger_frames(tmp_path):
    truth = synth.make_session(tmp_path / "s", "left", "thumb", "hover", 2, rgb=False, no_finger_frames=1)
    assert truth.present.tolist() == [False, True, True]  # n_frames finger frames after the empty ones
    assert np.all(np.isnan(truth.rotation[0])) and not truth.distal_mask[0].any()
    mask = cv2.imread(str(tmp_path / "s" / "masks" / "top" / f"{truth.stems[0]}.png"), cv2.IMREAD_GRAYSCALE)
    assert mask is not None and not mask.any()


def test_noise_changes_masks_but_keeps_them_overlapping(tmp_path, sessions):
    clean = sessions[("left", "thumb")]
    noisy = synth.make_session(tmp_path / "noisy", "left", "thumb", "tap", N, noise=synth.MaskNoise(), rgb=False)
    np.testing.assert_array_equal(noisy.rotation, clean.rotation)  # same motion, same seed
    changed = 0
    for stem in clean.stems:
        for view in ("rear", "top"):
            a = cv2.imread(str(clean.path / "masks" / view / f"{stem}.png"), cv2.IMREAD_GRAYSCALE) > 0
            b = cv2.imread(str(noisy.path / "masks" / view / f"{stem}.png"), cv2.IMREAD_GRAYSCALE) > 0
            iou = (a & b).sum() / (a | b).sum()
            assert iou > 0.7, (stem, view, iou)
            changed += int((a != b).sum() > 20)
    assert changed == 2 * N


def test_bad_arguments():
    with pytest.raises(ValueError):
        synth.trajectory("middle", "index", "tap", 3)
    with pytest.raises(ValueError):
        synth.trajectory("left", "index", "wave", 3)


def test_gross_failures_bite_or_merge_at_the_distal_phalanx(tmp_path):
    clean = synth.make_session(tmp_path / "c", "right", "index", "tap", 12, rgb=False)
    noise = synth.MaskNoise(0.0, 0, 0, 0, failures=0.5)
    bad = synth.make_session(tmp_path / "b", "right", "index", "tap", 12, noise=noise, rgb=False)
    import cv2
    changed = []
    for s in clean.stems:
        for v in ("rear", "top"):
            a = cv2.imread(str(clean.path / "masks" / v / f"{s}.png"), 0) > 0
            b = cv2.imread(str(bad.path / "masks" / v / f"{s}.png"), 0) > 0
            changed.append(np.sum(a != b))
    changed = np.array(changed)
    # About half the views failed, most by a region the size of a large part of the phalanx.
    assert 5 <= np.sum(changed > 0) <= 19
    assert np.median(changed[changed > 0]) > 0.3 * clean.distal_mask.sum(axis=(2, 3)).mean()
