"""A mask's boundary snapped to the image (:func:`autolabel.segment.refine_boundary`).

Ground truth: masks drawn by OpenCV polygon fill, in two scenes: a skin-coloured capsule
drawn here over a noisy, JPEG-compressed background, and the raw desk scene of
:func:`autolabel.synth.make_raw_session` (wood, the rest of the hand, a shadow). The prior
masks are the true ones degraded as a segmenter that sees a downsized view degrades them
(area-downsampled, bilinearly upsampled, thresholded) or shifted by two pixels.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from autolabel import synth
from autolabel.segment import (
    BackgroundSkinSegmenter,
    NetworkSegmenter,
    NetworkSettings,
    UNet,
    hysteresis_mask,
    mask_iou,
    refine_boundary,
)
from autolabel.session import MaskSource, open_session


def _capsule_scene(seed: int = 0, size: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """A finger-like capsule, skin-coloured, on a dark textured background with noise and JPEG."""
    rng = np.random.default_rng(seed)
    image = np.full((size, size, 3), (45, 42, 40), np.uint8)
    for _ in range(30):  # background texture: grey blobs that are not skin
        c = tuple(int(v) for v in rng.integers(0, size, 2))
        cv2.circle(image, c, int(rng.integers(4, 20)), tuple(int(v) for v in rng.integers(20, 90, 3)), -1)
    truth = np.zeros((size, size), np.uint8)
    cv2.line(truth, (90, 230), (150, 70), 1, 26)
    cv2.circle(truth, (150, 70), 13, 1, -1)
    image[truth > 0] = (205, 150, 120)
    noisy = np.clip(image + rng.normal(0, 6, image.shape), 0, 255).astype(np.uint8)
    ok, jpg = cv2.imencode(".jpg", noisy[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 85])
    assert ok
    return cv2.imdecode(jpg, cv2.IMREAD_COLOR)[..., ::-1].copy(), truth.astype(bool)


def _downsized(mask: np.ndarray, factor: int) -> np.ndarray:
    """What a segmenter at ``1/factor`` of the view's size gives: the outline rounded."""
    h, w = mask.shape
    small = cv2.resize(mask.astype(np.float32), (w // factor, h // factor), interpolation=cv2.INTER_AREA)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR) > 0.5


def _shifted(mask: np.ndarray, dx: int, dy: int) -> np.ndarray:
    return np.roll(np.roll(mask, dy, axis=0), dx, axis=1)


@pytest.mark.parametrize("degrade", [lambda m: _downsized(m, 8), lambda m: _shifted(m, 2, -2)],
                         ids=["downsized", "shifted"])
def test_refine_recovers_the_drawn_outline(degrade):
    image, truth = _capsule_scene()
    prior = degrade(truth)
    refined = refine_boundary(image, prior, radius=3)
    wrong_before, wrong_after = np.sum(prior ^ truth), np.sum(refined ^ truth)
    assert wrong_after < 0.4 * wrong_before, (wrong_before, wrong_after)
    assert mask_iou(refined, truth) > 0.97


def test_refine_changes_only_the_band():
    image, truth = _capsule_scene(seed=1)
    prior = _shifted(truth, 6, 0)  # farther off than the band reaches: the band's edge must hold
    radius = 2
    refined = refine_boundary(image, prior, radius=radius)
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    inner = cv2.erode(prior.astype(np.uint8), disk).astype(bool)
    outer = cv2.dilate(prior.astype(np.uint8), disk).astype(bool)
    assert refined[inner].all() and not refined[~outer].any()
    assert np.sum(refined ^ truth) < np.sum(prior ^ truth)


def test_grow_only_adds_the_missed_rim_and_removes_nothing():
    image, truth = _capsule_scene(seed=4)
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    shrunk = cv2.erode(truth.astype(np.uint8), disk).astype(bool)  # a prior that misses a 2 px rim
    grown = refine_boundary(image, shrunk, radius=3, grow_only=True)
    assert grown[shrunk].all()
    assert np.sum(grown ^ truth) < 0.4 * np.sum(shrunk ^ truth), (np.sum(shrunk ^ truth), np.sum(grown ^ truth))
    wide = cv2.dilate(truth.astype(np.uint8), disk).astype(bool)  # one that overreaches: free refinement trims it
    assert np.sum(refine_boundary(image, wide, radius=3) ^ truth) < 0.5 * np.sum(wide ^ truth)
    np.testing.assert_array_equal(refine_boundary(image, wide, radius=3, grow_only=True), wide)


def test_builtin_segmenter_grows_onto_the_noisy_finger_rim(tmp_path):
    """Sensor noise widens the background's spread, and the built-in score misses the shaded rim."""
    noisy = dataclasses.replace(synth.SCENES["flat"], noise_sigma=6.0, jpeg_quality=85)  # bench_raw's flat-noisy
    truth = synth.make_raw_session(tmp_path / "noisy", "left", "index", "tap", 12, noisy, seed=5)
    session = open_session(truth.path)
    got = {px: MaskSource(session, BackgroundSkinSegmenter(refine_px=px)).read(truth.stems).masks for px in (0, 3)}
    ious = {px: [] for px in got}
    for k, stem in enumerate(truth.stems):
        for j, view in enumerate(("rear", "top")):
            true = truth.full_mask[k, j]
            if truth.no_finger[k] or not true.any():
                continue
            assert got[3][view][stem][got[0][view][stem]].all()  # grown only
            for px in got:
                ious[px].append(mask_iou(got[px][view][stem], true))
    before, after = np.mean(ious[0]), np.mean(ious[3])
    assert after > before + 0.01 and after > 0.95, (before, after)


def test_refine_is_deterministic_whatever_ran_before():
    image, truth = _capsule_scene(seed=2)
    prior = _downsized(truth, 8)
    first = refine_boundary(image, prior)
    other_image, other_truth = _capsule_scene(seed=3)
    refine_boundary(other_image, _shifted(other_truth, 3, 1), iterations=4)  # advances OpenCV's RNG
    np.testing.assert_array_equal(refine_boundary(image, prior), first)


def test_refine_leaves_what_it_cannot_decide():
    image, truth = _capsule_scene()
    empty = np.zeros_like(truth)
    np.testing.assert_array_equal(refine_boundary(image, empty), empty)
    np.testing.assert_array_equal(refine_boundary(image, truth, radius=0), truth)
    full = np.ones_like(truth)  # no background in reach
    np.testing.assert_array_equal(refine_boundary(image, full), full)
    with pytest.raises(ValueError, match="uint8"):
        refine_boundary(image.astype(np.float32), truth)
    with pytest.raises(ValueError, match="matching"):
        refine_boundary(image[:100], truth)


def test_refine_on_a_raw_desk_scene(tmp_path):
    """The raw desk scene: the finger beside the rest of the hand, on wood, under a shadow."""
    truth = synth.make_raw_session(tmp_path / "desk", "right", "index", "tap", 10, synth.SCENES["desk"], seed=4)
    session = open_session(truth.path)
    stems = [s for s, empty in zip(truth.stems, truth.no_finger, strict=True) if not empty][:4]
    images = MaskSource(session, lambda views, view: np.zeros(views.shape[:3], bool)).read(stems).images
    before = after = 0
    for view_index, view in enumerate(("rear", "top")):
        for stem in stems:
            true = truth.full_mask[truth.stems.index(stem), view_index]
            prior = _shifted(true, 2, -2)
            before += np.sum(prior ^ true)
            after += np.sum(refine_boundary(images[view][stem], prior) ^ true)
    # What is left is about a pixel's width along the outline: the finger's edge pixels are shaded and
    # mixed with the background, and go to the background (≈ 700 px here, whatever the prior).
    assert after < 0.3 * before, (before, after)


def test_network_segmenter_refines_its_masks():
    """The segmenter's masks are its thresholded (and grown) probabilities with the boundary refined."""
    import jax

    image, _ = _capsule_scene()
    model = NetworkSegmenter(UNet(5, (4, 8), key=jax.random.PRNGKey(0)), NetworkSettings(32, (4, 8)),
                             ("rear", "top"), batch=2, refine_px=3)
    plain = hysteresis_mask(model.probabilities(image[None], "rear")[0], model.grow_above)
    got = model(image[None], "rear")[0]
    np.testing.assert_array_equal(got, refine_boundary(image, plain, 3))
    off = NetworkSegmenter(model.net, model.settings, model.views, batch=2, refine_px=0)
    np.testing.assert_array_equal(off(image[None], "rear")[0], plain)
