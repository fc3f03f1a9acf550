"""Segmentation: external masks, the plug-in interface, the built-in background/skin segmenter.

Ground truth is drawn by OpenCV (thick round-capped lines for fingers) on synthetic
textured backgrounds; the segmenter under test never sees the truth masks.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from autolabel.errors import MaskError
from autolabel.io import write_png
from autolabel.segment import (
    BackgroundSkinSegmenter,
    MaskWarning,
    Segmenter,
    check_mask,
    choose_background_frames,
    fit_background,
    is_no_finger,
    load_masks,
    run_segmenter,
    skin_likelihood,
)
from autolabel.segment._background import clean_mask

SIZE = 256
SKIN = [(224, 172, 140), (150, 95, 62), (198, 134, 96)]             # light, dark, medium tones


def background(seed=0):
    """Textured background: low-frequency colour noise, gradients and fine grain."""
    rng = np.random.default_rng(seed)
    coarse = cv2.resize(rng.uniform(30, 220, (8, 8, 3)).astype(np.float32), (SIZE, SIZE),
                        interpolation=cv2.INTER_CUBIC)
    u, v = np.meshgrid(np.linspace(-1, 1, SIZE), np.linspace(-1, 1, SIZE))
    gradient = (30 * u + 20 * v)[..., None] * np.array([1.0, 0.5, -0.5])
    grain = cv2.GaussianBlur(rng.normal(0, 12, (SIZE, SIZE, 3)).astype(np.float32), (0, 0), 1.0)
    return np.clip(coarse + gradient + grain, 0, 255).astype(np.float32)


def finger(start, end, radius, tone):
    """Truth mask (OpenCV thick line = capsule) and a shaded skin image (cylinder-like)."""
    truth = np.zeros((SIZE, SIZE), np.uint8)
    cv2.line(truth, start, end, 1, thickness=2 * radius + 1)
    depth = cv2.distanceTransform(truth, cv2.DIST_L2, 5) / radius      # 0 at the rim, 1 on the axis
    shade = 0.55 + 0.45 * np.sqrt(np.clip(depth, 0, 1))
    return truth.astype(bool), shade[..., None] * np.asarray(tone, np.float32)


# (start, end, radius): fingers entering from the border, at different places and angles.
FINGERS = [((-20, 200), (90, 150), 13), ((40, 270), (120, 140), 12), ((276, 60), (170, 110), 14),
           ((128, -20), (140, 90), 12), ((276, 230), (150, 170), 13), ((-10, 40), (100, 60), 11),
           ((200, 276), (180, 150), 14)]
NO_FINGER = {0, 1, 2, 3, 8}


def session_views(seed=0, noise_sd=1.5):
    """Make views (N, H, W, 3) uint8 and truth masks (N, H, W): frames in NO_FINGER are empty."""
    rng = np.random.default_rng(seed)
    bg = background(seed)
    views, truths, k = [], [], 0
    for i in range(len(FINGERS) + len(NO_FINGER)):
        img, truth = bg.copy(), np.zeros((SIZE, SIZE), bool)
        if i not in NO_FINGER:
            start, end, radius = FINGERS[k]
            truth, skin = finger(start, end, radius, SKIN[k % len(SKIN)])
            img[truth] = skin[truth]
            k += 1
        img += rng.normal(0, noise_sd, img.shape)                         # sensor noise
        views.append(np.clip(img, 0, 255).round().astype(np.uint8))
        truths.append(truth)
    return np.stack(views), np.stack(truths)


def iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


# --------------------------------------------------------------------------- built-in segmenter


def test_builtin_segmenter_iou_and_no_finger_frames():
    views, truth = session_views()
    chosen = choose_background_frames(views)
    assert set(chosen.tolist()) == NO_FINGER                           # frames where nothing moves
    seg = BackgroundSkinSegmenter()
    assert isinstance(seg, Segmenter)
    masks = run_segmenter(seg, views, "rear")
    finger_frames = [i for i in range(len(views)) if i not in NO_FINGER]
    ious = [iou(masks[i], truth[i]) for i in finger_frames]
    print(f"built-in segmenter IoU: mean {np.mean(ious):.3f}, min {np.min(ious):.3f}")
    assert np.mean(ious) >= 0.9 and np.min(ious) >= 0.85, ious
    assert all(is_no_finger(masks[i]) for i in NO_FINGER)
    assert not any(is_no_finger(masks[i]) for i in finger_frames)


def test_fitted_on_named_frames_recognises_an_unseen_empty_frame():
    views, truth = session_views(seed=3)
    seg = BackgroundSkinSegmenter().fit(views, "top", frames=[0, 1, 2])   # frames 3 and 8 unseen
    other = session_views(seed=3, noise_sd=1.5)[0][[3, 8]]                 # same scene, same noise seed
    rng = np.random.default_rng(7)
    fresh = np.clip(other.astype(float) + rng.normal(0, 1.5, other.shape), 0, 255).astype(np.uint8)
    masks = seg(np.concatenate([fresh, views[4:8]]), "top")
    assert is_no_finger(masks[0]) and is_no_finger(masks[1])
    assert min(iou(m, t) for m, t in zip(masks[2:], truth[4:8], strict=True)) >= 0.85


def test_no_finger_counts_regions_not_pixels():
    """One 8-connected region of ``min_area_px`` is a finger; specks adding up to more are not."""
    m = np.zeros((64, 80), bool)
    assert is_no_finger(m)
    m[0, 0] = m[63, 79] = m[0, 79] = m[63, 0] = True  # specks at every corner: the whole view's box
    m[10:20:2, 10:60:2] = True                         # 125 isolated pixels
    assert is_no_finger(m, min_area_px=30)
    m[40:45, 30:36] = True                             # 30 px, touching no speck
    assert not is_no_finger(m, min_area_px=30) and is_no_finger(m, min_area_px=31)
    m[45, 36] = True                                   # joins it diagonally (8-connected): 31 px
    assert not is_no_finger(m, min_area_px=31)
    alone = np.zeros_like(m)
    alone[40:45, 30:36] = True                         # the region is its own bounding box
    assert not is_no_finger(alone, min_area_px=30) and is_no_finger(alone, min_area_px=31)


def test_background_difference_alone_is_not_skin_prior_alone():
    """The skin prior is a weight, not a detector: skin-coloured background stays background."""
    views, _ = session_views()
    bg = views[0].copy()
    bg[20:80, 150:230] = SKIN[0]                                     # a skin-coloured patch in the scene
    frames = np.stack([bg] * 3 + [views[4]])
    frames[3, 20:80, 150:230] = SKIN[0]
    masks = BackgroundSkinSegmenter().fit(frames, "rear", frames=[0, 1, 2])(frames, "rear")
    assert masks[3, 20:80, 150:230].sum() == 0
    assert skin_likelihood(np.asarray([[SKIN[0]]], np.uint8))[0, 0] > 0.5
    assert skin_likelihood(np.asarray([[(60, 90, 200)]], np.uint8))[0, 0] < 0.01


def test_clean_mask_keeps_component_nearest_prior():
    raw = np.zeros((100, 100), bool)
    raw[10:40, 10:40] = True                                         # large
    raw[70:85, 70:85] = True                                         # small
    raw[50, 50] = True                                               # speck
    raw[20:25, 20:25] = False                                        # a hole
    largest = clean_mask(raw)
    assert largest[15:35, 15:35].all() and not largest[70:85, 70:85].any() and not largest[50, 50]
    near = clean_mask(raw, prior_centroid=(80.0, 75.0))
    assert near[72:83, 72:83].all() and not near[10:40, 10:40].any()
    assert not clean_mask(raw, min_area_px=10_000).any()


def test_fit_background_is_robust_median():
    frames = np.full((5, 4, 4, 3), 100, np.uint8)
    frames[2] = 250                                                  # one outlier frame
    model = fit_background(frames)
    ref = fit_background(frames[:1])
    np.testing.assert_allclose(model.median_lab, ref.median_lab, atol=1e-4)
    assert np.all(model.sigma_lab == 0) and model.n_frames == 5 and model.size == (4, 4)


def test_no_still_frame_warns():
    views, _ = session_views()
    moving = views[[i for i in range(len(views)) if i not in NO_FINGER]]
    with pytest.warns(MaskWarning, match="no two frames without the finger agree"):
        assert len(choose_background_frames(moving)) == 1
    with pytest.raises(MaskError, match="no two frames without the finger agree"):
        choose_background_frames(moving, strict=True)


# --------------------------------------------------------------------------- plug-ins and quality


def test_run_segmenter_checks_plugin_output():
    views = np.zeros((3, 16, 20, 3), np.uint8)

    def threshold_model(v, view):                                   # a "learned model": any callable
        return v.mean(-1) > 0.5

    assert run_segmenter(threshold_model, views, "rear").shape == (3, 16, 20)
    with pytest.raises(ValueError, match=r"expected \(3, 16, 20\)"):
        run_segmenter(lambda v, view: v[..., 0].T, views, "rear")


def test_check_mask_flags_several_large_regions():
    mask = np.zeros((64, 64), bool)
    mask[5:20, 5:20] = True
    assert check_mask(mask, "000007", "rear").ok
    mask[40:60, 40:60] = True
    with pytest.warns(MaskWarning, match="rear/000007: 2 separate regions"):
        q = check_mask(mask, "000007", "rear")
    assert not q.ok and q.n_large == 2 and q.area_px == 15 * 15 + 20 * 20 and not q.no_finger
    assert check_mask(np.zeros((8, 8)), "000001", "top").no_finger


# --------------------------------------------------------------------------- external masks


def test_load_masks_from_folder_with_size_check(tmp_path):
    m = np.zeros((48, 64), bool)
    m[10:20, 5:30] = True
    write_png(tmp_path / "masks" / "rear" / "000000.png", m)
    colour = np.zeros((48, 64, 3), np.uint8)
    colour[0, 0] = (0, 0, 9)                                         # nonzero in any channel counts
    write_png(tmp_path / "masks" / "rear" / "000002.png", colour)
    got = load_masks(tmp_path, "rear", ["000000", "000001", "000002"], size=(64, 48))
    assert list(got) == ["000000", "000002"]                         # 000001 has no mask
    np.testing.assert_array_equal(got["000000"], m)
    assert got["000002"].sum() == 1 and got["000002"][0, 0]
    assert load_masks(tmp_path, "top") == {}
    write_png(tmp_path / "masks" / "rear" / "000003.png", np.zeros((80, 100), bool))
    with pytest.raises(MaskError) as info:
        load_masks(tmp_path, "rear", size=(64, 48))
    message = str(info.value)
    assert "000003.png" in message and "100×80" in message and "64×48" in message
    (tmp_path / "masks" / "rear" / "000004.png").write_bytes(b"garbage")
    with pytest.raises(MaskError, match="000004.png"):
        load_masks(tmp_path, "rear", ["000004"])


def test_load_masks_from_npz(tmp_path):
    rear = np.zeros((3, 48, 64), np.uint8)
    rear[1, 5:9, 5:9] = 255
    np.savez(tmp_path / "masks.npz", stems=np.array(["000000", "000001", "000002"]), rear=rear,
             top=np.zeros((3, 40, 64), np.uint8))
    got = load_masks(tmp_path, "rear", ["000001", "000009"], size=(64, 48))
    assert list(got) == ["000001"] and got["000001"].dtype == bool and got["000001"].sum() == 16
    with pytest.raises(MaskError) as info:
        load_masks(tmp_path, "top", size=(64, 48))
    assert "masks.npz" in str(info.value) and "64×40" in str(info.value) and "64×48" in str(info.value)
    (tmp_path / "masks" / "rear").mkdir(parents=True)
    with pytest.raises(MaskError, match="keep one"):
        load_masks(tmp_path, "rear")
