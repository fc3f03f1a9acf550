"""The front end's evidence on one frame: what ``targets.prepare_frame`` measures in the view images.

Ground truth: a flat raw synthetic session (noise and JPEG) drawn by ``autolabel.synth`` with
its true finger masks, and a flap drawn past the top view's tip here, by hand: screen text
(not skin) or the finger's own colour.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from autolabel import synth
from autolabel.conventions import VIEWS
from autolabel.io import read_rgb
from autolabel.meshes import builtin
from autolabel.quality import FrontEvidence, QualitySettings, quality_reasons
from autolabel.session import open_session
from autolabel.targets import _tip_width, prepare_frame
from autolabel.tips import TipSettings


@pytest.fixture(scope="module")
def frame(tmp_path_factory):
    truth = synth.make_raw_session(tmp_path_factory.mktemp("targets") / "s", "right", "index", "tap", 4,
                                   synth.SCENES["flat"], seed=3, view_size=128)
    session = open_session(truth.path)
    assert truth.no_finger is not None and truth.full_mask is not None
    i = int(np.flatnonzero(~truth.no_finger)[0])
    stem = truth.stems[i]
    images = {v: read_rgb(session.path / "views" / v / f"{stem}.png") for v in VIEWS}
    masks = {v: truth.full_mask[i, j] for j, v in enumerate(VIEWS)}
    return session.rig, stem, masks, images


#: A fit that passes its own checks: IoUs, 2D tip errors (px), jump (mm).
FIT_OK = ((0.9, 0.9), (1.0, 1.0), 0.5)


def _meeting(prep, **changed) -> FrontEvidence:
    """The frame's evidence with views whose tips meet (the edits here move one view's tip), and ``changed``."""
    return dataclasses.replace(prep.evidence, ray_gap_mm=1.0, **changed)


def _with_flap(masks, images, tip, axis, colour):
    """The top mask and image with a disc of ``colour`` joined to the finger's end, beyond the tip."""
    centre = tuple(int(round(x)) for x in tip + 5 * axis)
    disc = np.zeros(masks["top"].shape, np.uint8)
    cv2.circle(disc, centre, 5, 1, -1)
    flap = disc.astype(bool) & ~masks["top"]
    image = images["top"].copy()
    image[flap] = colour
    if tuple(colour) == (205, 205, 200):  # screen text: dark lines on light grey
        image[flap & (np.arange(image.shape[0])[:, None] % 3 == 0)] = (40, 40, 40)
    return {**masks, "top": masks["top"] | flap}, {**images, "top": image}


def test_frames_the_front_end_cannot_prepare_are_marked(frame):
    """A finger in one view only, or a tip not found, is the front end's failure; no finger is not."""
    rig, stem, masks, _ = frame
    mesh = builtin("index")
    good = prepare_frame(stem, masks, rig, "right", "index", mesh)
    assert not good.reason and not good.front_failed
    empty = np.zeros_like(masks["top"])
    one = prepare_frame(stem, {**masks, "top": empty}, rig, "right", "index", mesh)
    assert one.reason.startswith("finger in one view only") and one.front_failed
    ruleless = TipSettings(directions=[(k, d) for k, d in TipSettings().directions if k[0] != "top"])
    tipless = prepare_frame(stem, masks, rig, "right", "index", mesh, ruleless)   # no rule says where its tip is
    assert tipless.reason.startswith("tip not found") and tipless.front_failed
    none = prepare_frame(stem, {v: empty for v in VIEWS}, rig, "right", "index", mesh)
    assert none.reason == "no finger" and not none.front_failed


def test_a_mask_past_the_finger_over_screen_text_is_caught(frame):
    rig, stem, masks, images = frame
    mesh = builtin("index")
    good = prepare_frame(stem, masks, rig, "right", "index", mesh, images=images)
    assert not good.reason and np.all(good.evidence.tip_not_skin <= 0.05), good.evidence.tip_not_skin
    j = VIEWS.index("top")
    skin_colour = np.median(images["top"][masks["top"]], axis=0).astype(np.uint8)
    for colour, caught in (((205, 205, 200), True), (skin_colour, False)):
        m, im = _with_flap(masks, images, good.tips[j], good.axes[j], colour)
        bad = prepare_frame(stem, m, rig, "right", "index", mesh, images=im)
        # The flap takes the top tip with it, whatever its colour; only its colour tells.
        assert np.linalg.norm(bad.tips[j] - good.tips[j]) > 5
        caps = bad.evidence.tip_not_skin
        assert caps[1 - j] == good.evidence.tip_not_skin[1 - j]
        assert (caps[j] > 0.5) == caught, (colour, caps)
        reasons = quality_reasons("", *FIT_OK, QualitySettings().for_masks(segmented=True), evidence=_meeting(bad))
        assert (reasons[:1] == [f"the top mask runs past the finger: {caps[j]:.2f} of its tip cap is "
                                "not skin (> 0.3)"]) == caught, reasons
        # Masks a session brings are not held to it: rough ones run past the tip.
        assert quality_reasons("", *FIT_OK, QualitySettings().for_masks(segmented=False), evidence=_meeting(bad)) == []


def test_tip_width_of_a_capsule_is_its_closed_form():
    # A capsule of radius r along +x, tip at its right end: a quarter of θ behind the tip its
    # width is the chord 2·sqrt(r² − (r − θ/4)²), further back 2r (both + 1 px of pixel extent).
    r, theta = 10.0, 24.0
    mask = np.zeros((64, 96), np.uint8)
    cv2.line(mask, (20, 32), (70, 32), 1, thickness=int(2 * r + 1))
    mask = mask.astype(bool)
    tip = np.array([70.0 + r, 32.0])
    got = _tip_width(mask, tip, np.array([1.0, 0.0]), theta)
    d = theta / 4
    want = (2 * np.sqrt(r * r - (r - d) ** 2) + 1) / (2 * r + 1)
    assert abs(got - want) < 0.06, (got, want)
    # A spur of 3 px beyond the same tip: the width there is the spur's.
    cv2.line(mask.view(np.uint8), (80, 32), (88, 32), 1, thickness=3)
    assert _tip_width(mask, tip + [8.0, 0.0], np.array([1.0, 0.0]), theta) < 0.3


def test_a_mask_ending_in_a_spur_of_the_fingers_colour_is_caught(frame):
    rig, stem, masks, images = frame
    mesh = builtin("index")
    good = prepare_frame(stem, masks, rig, "right", "index", mesh, images=images)
    assert np.all(good.evidence.tip_width >= 0.8), good.evidence.tip_width
    j = VIEWS.index("top")
    start, end = (good.tips[j] - 2 * good.axes[j]), (good.tips[j] + 9 * good.axes[j])
    spur = np.zeros(masks["top"].shape, np.uint8)
    cv2.line(spur, tuple(int(round(x)) for x in start), tuple(int(round(x)) for x in end), 1, thickness=2)
    spur = spur.astype(bool) & ~masks["top"]
    image = images["top"].copy()
    image[spur] = np.median(images["top"][masks["top"]], axis=0).astype(np.uint8)  # skin: not caught by colour
    bad = prepare_frame(stem, {**masks, "top": masks["top"] | spur}, rig, "right", "index", mesh,
                        images={**images, "top": image})
    assert np.linalg.norm(bad.tips[j] - good.tips[j]) > 5
    widths = bad.evidence.tip_width
    assert widths[j] < 0.5 and widths[1 - j] >= 0.8, widths
    assert bad.evidence.tip_not_skin[j] <= 0.3
    for segmented, want in ((True, [f"the top mask ends in a spur: {widths[j]:.2f} of the finger's width "
                                     "behind its tip (< 0.65)"]), (False, [])):
        q = QualitySettings().for_masks(segmented=segmented)
        assert quality_reasons("", *FIT_OK, q, evidence=_meeting(bad)) == want


def test_masks_stopping_short_of_the_fingers_end_in_both_views_are_caught(frame):
    rig, stem, masks, images = frame
    mesh = builtin("index")
    good = prepare_frame(stem, masks, rig, "right", "index", mesh, images=images)
    assert np.all(good.evidence.finger_past_tip <= 0.1), good.evidence.finger_past_tip
    # Each view's mask cut straight across the finger a third of θ behind its tip; the image
    # still shows the finger's end past the cut.
    short = {}
    for j, v in enumerate(VIEWS):
        ys, xs = np.mgrid[:masks[v].shape[0], :masks[v].shape[1]]
        along = (xs - good.tips[j, 0]) * good.axes[j, 0] + (ys - good.tips[j, 1]) * good.axes[j, 1]
        short[v] = masks[v] & (along < -good.theta[j] / 3)
    bad = prepare_frame(stem, short, rig, "right", "index", mesh, images=images)
    assert not bad.reason and np.all(np.linalg.norm(bad.tips - good.tips, axis=1) > 5), bad.tips - good.tips
    past = bad.evidence.finger_past_tip
    assert np.all(past > 0.6), past
    shares = " and ".join(f"{x:.2f} ({v})" for v, x in zip(VIEWS, past, strict=True))
    want = (f"both masks stop short of the finger's end: {shares} of what lies past their tips looks like the finger "
            "(> 0.35)")
    one_view = [past[0], good.evidence.finger_past_tip[1]]
    for segmented, reasons in ((True, [want]), (False, [])):
        q = QualitySettings().for_masks(segmented=segmented)
        assert quality_reasons("", *FIT_OK, q, evidence=_meeting(bad)) == reasons
        # In one view only, past a right tip, the rest of the hand may be seen: not enough.
        assert quality_reasons("", *FIT_OK, q, evidence=_meeting(bad, finger_past_tip=one_view)) == []
