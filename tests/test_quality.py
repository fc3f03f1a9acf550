"""Judging a track: fit checks, smoothing, the label check (pure functions, no fitting).

Ground truth: smooth synthetic motions with white noise of known σ, so the expected label
error has a closed form to check against (Monte Carlo).
"""

from __future__ import annotations

import numpy as np

from autolabel.datasets import EVIDENCE_COLUMNS
from autolabel.quality import (
    FrontEvidence,
    QualitySettings,
    beside_a_failure,
    beside_a_pass,
    judge_track,
    nearest_fitted,
    quality_reasons,
)
from autolabel.smooth import SmoothSettings

RUN_END = "unconfirmed: the nearest fitted frame before or after it failed its checks"


def _judge(tips, q=None, sigma_factor=1.0, fitted=None):
    n = len(tips)
    fitted = np.ones(n, bool) if fitted is None else fitted
    return judge_track(tips, fitted, [""] * n, np.full((n, 2), 0.9), np.full((n, 2), 1.0),
                       q or QualitySettings(), SmoothSettings(sigma_factor=sigma_factor))


def _gaps(ray_gaps_mm) -> FrontEvidence:
    """A track's front-end evidence that knows only its ray gaps ``(N,)``."""
    return FrontEvidence.for_frames(len(ray_gaps_mm), ray_gap_mm=ray_gaps_mm)


def _motion(n=40):
    t = np.arange(n, dtype=np.float64)
    return np.stack([20 + 8 * np.sin(t / 7.0), -30 + 4 * np.cos(t / 5.0), 150 + 0.01 * t**2], axis=1)


def test_judge_track_predicts_the_label_error():
    # White fit noise of σ = 1 mm per coordinate: the labels' RMS error matches their
    # predicted error σ·sqrt(3·Σw²) (σ estimated from each track), middle and ends alike.
    truth = _motion()
    errs, sigmas = [], []
    for seed in range(150):
        v = _judge(truth + np.random.default_rng(seed).normal(0, 1.0, truth.shape))
        errs.append(np.sum((v.tips - truth) ** 2, axis=1))
        sigmas.append(v.label_sigma_mm)
    rms, predicted = np.sqrt(np.mean(errs, axis=0)), np.sqrt(np.mean(np.square(sigmas), axis=0))
    np.testing.assert_allclose(predicted, rms, rtol=0.2)
    assert rms[[0, -1]].min() > 1.4 * rms[15:25].max()  # one-sided fits at the ends: larger errors
    assert np.sqrt(np.mean(errs)) < 0.75 * np.sqrt(3.0)  # smoothing beat the raw fits


def test_judge_track_rejects_a_spike_and_uncertain_labels():
    truth = _motion()
    tips = truth + np.random.default_rng(7).normal(0, 1.0, truth.shape)
    tips[20] += [0.0, 15.0, 0.0]
    fitted = np.ones(len(tips), bool)
    fitted[30] = False
    v = _judge(tips, fitted=fitted)
    assert not v.accepted[20] and not v.smoothed[20]
    assert any("off trend" in r or "jump" in r for r in v.reasons[20])
    assert np.linalg.norm(v.tips[20] - truth[20]) < 3.0  # its label: what its neighbours predict
    assert np.linalg.norm(v.tips[19] - truth[19]) < 3.0  # the spike did not drag its neighbours
    assert not v.accepted[30] and v.reasons[30] == []  # unfitted: judged elsewhere
    assert v.accepted[[5, 10, 15, 25]].all()
    # A label threshold between the middle's expected error and the ends': the ends go.
    mid, end = np.nanmax(v.label_sigma_mm[10:18]), v.label_sigma_mm[0]
    assert end > mid
    strict = _judge(tips, QualitySettings(max_label_sigma_mm=(mid + end) / 2), fitted=fitted)
    assert not strict.accepted[0] and "label uncertain" in strict.reasons[0][0]
    assert strict.accepted[10:18].all()


def test_each_fit_check_names_its_reason():
    q = QualitySettings()
    assert quality_reasons("", (0.9, 0.9), (1.0, 1.0), 0.5, q) == []
    (r,) = quality_reasons("", (0.9, q.min_iou / 2), (1.0, 1.0), 0.5, q)
    assert r.startswith("IoU top")
    (r,) = quality_reasons("", (0.9, 0.9), (q.max_tip_error_px + 1, 1.0), 0.5, q)
    assert r.startswith("tip error rear")
    (r,) = quality_reasons("", (0.9, 0.9), (1.0, 1.0), q.max_jump_mm + 1, q)
    assert r.startswith("jump")
    # The jump limit is per frame at 30 fps: at 60 fps half the distance is already a jump.
    assert quality_reasons("", (0.9, 0.9), (1.0, 1.0), 0.6 * q.max_jump_mm, q, fps=60.0)
    assert quality_reasons("nonlinear_divergence", (0.9, 0.9), (1.0, 1.0), 0.5, q) == ["solver: nonlinear_divergence"]


def test_a_solver_failure_is_rejected_and_relabelled():
    t = np.arange(30, dtype=np.float64)
    truth = np.stack([t, 0.5 * t, 20 + 0 * t], axis=1)
    failures = [""] * 30
    failures[12] = "nonlinear_divergence"
    v = judge_track(truth, np.ones(30, bool), failures, np.full((30, 2), 0.9), np.full((30, 2), 1.0))
    assert not v.accepted[12] and v.reasons[12] == ["solver: nonlinear_divergence"] and not v.smoothed[12]
    assert v.accepted[np.arange(30) != 12].all()


def test_ghosts_and_disagreeing_views_are_rejected():
    q = QualitySettings()
    ok = ((0.9, 0.9), (1.0, 1.0), 0.5, q)
    assert quality_reasons("", *ok, evidence=FrontEvidence(skin=(0.8, 0.5), ray_gap_mm=1.0)) == []
    (r,) = quality_reasons("", *ok, evidence=FrontEvidence(skin=(0.8, 0.1), ray_gap_mm=1.0))
    assert r.startswith("not skin under the top mask")
    (r,) = quality_reasons("", *ok, evidence=FrontEvidence(skin=(0.8, 0.5), ray_gap_mm=14.0))
    assert r.startswith("the views' tips do not meet")
    assert quality_reasons("", *ok) == []  # unknown evidence (NaN) passes
    # Through the track: a ghost frame is rejected and its label filled from its neighbours.
    t = np.arange(30, dtype=np.float64)
    track = np.stack([t, 0.5 * t, 20 + 0 * t], axis=1)
    skin = np.full((30, 2), 0.7)
    skin[7] = (0.1, 0.05)
    v = judge_track(track, np.ones(30, bool), [""] * 30, np.full((30, 2), 0.9), np.full((30, 2), 1.0),
                    evidence=FrontEvidence.for_frames(30, skin=skin))
    assert not v.accepted[7] and "not skin" in v.reasons[7][0] and v.accepted[np.arange(30) != 7].all()


def test_a_tracks_evidence_is_its_frames_stacked():
    frames = [FrontEvidence(skin=(0.7, 0.6), ray_gap_mm=float(i)) for i in range(3)]
    track = FrontEvidence.stack(frames)
    assert track.skin.shape == (3, 2) and track.ray_gap_mm.shape == (3,) and np.isnan(track.tip_width).all()
    assert track[1].ray_gap_mm == 1.0 and track[1].skin.tolist() == [0.7, 0.6]
    known = FrontEvidence.for_frames(3, ray_gap_mm=[0.0, 1.0, 2.0])
    assert known.skin.shape == (3, 2) and np.isnan(known.skin).all()
    np.testing.assert_array_equal(known.ray_gap_mm, track.ray_gap_mm)
    np.testing.assert_array_equal(known.finger_past_tip, track.finger_past_tip)


def test_a_fit_passing_among_failures_is_unconfirmed():
    # Frames 0-19 fitted; the front end failed on 5-19 (disagreeing views) except at 12 and
    # at 19, whose fits pass their own checks: nothing around them agrees, so both go.
    t = np.arange(20, dtype=np.float64)
    track = np.stack([t, 0.5 * t, 20 + 0 * t], axis=1)
    gaps = np.full(20, 1.0)
    gaps[5:] = 14.0
    gaps[[12, 19]] = 1.0
    ious, errs = np.full((20, 2), 0.9), np.full((20, 2), 1.0)
    v = judge_track(track, np.ones(20, bool), [""] * 20, ious, errs, evidence=_gaps(gaps))
    assert v.accepted[:5].all() and not v.accepted[5:].any()
    assert v.reasons[12] == ["unconfirmed: 0 of its 10 fitted neighbours within 5 frames passed their checks "
                             "(fewer than 3)"]
    assert v.reasons[19][0].startswith("unconfirmed: 0 of its 5 fitted")
    # Beside an accepted run, a passing fit is confirmed; with the check off, nothing changes.
    gaps[4:6] = 1.0
    v = judge_track(track, np.ones(20, bool), [""] * 20, ious, errs, evidence=_gaps(gaps))
    assert v.accepted[:6].all() and not v.accepted[12]
    off = judge_track(track, np.ones(20, bool), [""] * 20, ious, errs, QualitySettings(min_confirming=0),
                      evidence=_gaps(gaps))
    assert off.accepted[[12, 19]].all()
    # A lone frame, or one whose only fitted neighbour failed, has too little to go on: it passes.
    one = judge_track(track[:1], np.ones(1, bool), [""], ious[:1], errs[:1])
    assert one.accepted.all()
    two = judge_track(track[:2], np.ones(2, bool), [""] * 2, ious[:2], errs[:2], evidence=_gaps(np.array([14.0, 1.0])))
    assert two.accepted.tolist() == [False, True]


def test_short_runs_among_failures_need_confirming_neighbours():
    # Fits fail from frame 8 on, except for a run of two (14-15) and a run of four (22-25):
    # each fit of the pair has one passing neighbour, fewer than the 3 asked, so both go;
    # the four confirm one another (3 each), as the fits at the end of the good run do.
    t = np.arange(32, dtype=np.float64)
    track = np.stack([t, 0.5 * t, 20 + 0 * t], axis=1)
    gaps = np.full(32, 14.0)
    gaps[:8] = gaps[14:16] = gaps[22:26] = 1.0
    ious, errs = np.full((32, 2), 0.9), np.full((32, 2), 1.0)
    v = judge_track(track, np.ones(32, bool), [""] * 32, ious, errs, evidence=_gaps(gaps))
    assert np.flatnonzero(v.accepted).tolist() == [*range(8), 22, 23, 24, 25]
    assert v.reasons[14] == ["unconfirmed: 1 of its 10 fitted neighbours within 5 frames passed their checks "
                             "(fewer than 3)"]
    # min_confirming=1 is the rule that only asks for one passing neighbour: the pair stays.
    one = judge_track(track, np.ones(32, bool), [""] * 32, ious, errs, QualitySettings(min_confirming=1),
                      evidence=_gaps(gaps))
    assert np.flatnonzero(one.accepted).tolist() == [*range(8), 14, 15, 22, 23, 24, 25]
    # Frames not fitted at all (the finger out of view) are no failures: a run of two between
    # them is not questioned.
    fitted = np.zeros(32, bool)
    fitted[14:16] = True
    alone = judge_track(track, fitted, [""] * 32, ious, errs, evidence=_gaps(np.full(32, 1.0)))
    assert np.flatnonzero(alone.accepted).tolist() == [14, 15]
    # Nor is a short track whose fits all pass.
    short = judge_track(track[:3], np.ones(3, bool), [""] * 3, ious[:3], errs[:3], evidence=_gaps(np.full(3, 1.0)))
    assert short.accepted.all()


def test_a_fit_left_unconfirmed_confirms_no_other():
    # Fits pass at 0-8, fail at 9-13, pass at 14, none at 15-18 (the finger out of a view),
    # pass at 19-21, none after. 14 has one passing neighbour (19): unconfirmed. 19-21 have
    # no failed neighbour but 14; once 14 is out, they have 2 passing ones each: out too.
    t = np.arange(30, dtype=np.float64)
    track = np.stack([t, 0.5 * t, 20 + 0 * t], axis=1)
    fitted = np.zeros(30, bool)
    fitted[:15] = fitted[19:22] = True
    gaps = np.full(30, 1.0)
    gaps[9:14] = 14.0
    v = judge_track(track, fitted, [""] * 30, np.full((30, 2), 0.9), np.full((30, 2), 1.0), evidence=_gaps(gaps))
    assert np.flatnonzero(v.accepted).tolist() == list(range(9))
    assert v.reasons[14] == ["unconfirmed: 1 of its 6 fitted neighbours within 5 frames passed their checks "
                             "(fewer than 3)"]
    assert v.reasons[19] == ["unconfirmed: 2 of its 3 fitted neighbours within 5 frames passed their checks "
                             "(fewer than 3)"]
    assert v.reasons[20] == v.reasons[21] == [
        "unconfirmed: 1 of its 2 fitted neighbours within 5 frames passed their checks (fewer than 3)"]


def test_a_fit_whose_nearest_neighbours_failed_is_unconfirmed():
    # 48 frames: fits pass at 0-44, fail at 45-46 (ray gap), pass at 47, the last. 47 has 3
    # passing neighbours within 5 frames (42-44), enough by count; but the two frames next
    # to it failed and there is none after it: nothing close confirms it.
    t = np.arange(48, dtype=np.float64)
    track = np.stack([t, 0.5 * t, 20 + 0 * t], axis=1)
    gaps = np.full(48, 1.0)
    gaps[45:47] = 14.0
    v = judge_track(track, np.ones(48, bool), [""] * 48, np.full((48, 2), 0.9), np.full((48, 2), 1.0),
                    evidence=_gaps(gaps))
    assert np.flatnonzero(v.accepted).tolist() == list(range(45))
    assert v.reasons[47] == ["unconfirmed: its nearest fitted neighbours, before and after, failed their checks"]
    # With a passing fit after it, the same frame is confirmed.
    gaps = np.concatenate([gaps, [1.0]])
    track = np.concatenate([track, track[-1:] + 1.0])
    v = judge_track(track, np.ones(49, bool), [""] * 49, np.full((49, 2), 0.9), np.full((49, 2), 1.0),
                    evidence=_gaps(gaps))
    assert v.accepted[47] and v.accepted[48]


def test_beside_a_pass_looks_at_the_nearest_fitted_frame_on_each_side():
    fitted = np.array([1, 1, 1, 1, 1, 1, 0, 1, 1], bool)
    passed = np.array([1, 1, 1, 0, 0, 1, 0, 0, 1], bool)
    # 5: its nearest fitted frames are 4 and 7 (6 has no fit), both failed; 8: 7 failed, none after.
    assert beside_a_pass(fitted, passed, 5).astype(int).tolist() == [1, 1, 1, 1, 1, 0, 1, 1, 0]
    # A nearest fitted frame beyond the half window does not count.
    fitted = np.array([1, 0, 0, 1], bool)
    assert beside_a_pass(fitted, np.ones(4, bool), 2).tolist() == [False, True, True, False]
    assert beside_a_pass(np.zeros(0, bool), np.zeros(0, bool), 5).shape == (0,)


def _run_with_failures():
    """40 frames on a line: fits that fail at 20-24 (their views' rays 14 mm apart), none at 31-33."""
    t = np.arange(40, dtype=np.float64)
    track = np.stack([t, 0.5 * t, 20 + 0 * t], axis=1)
    fitted = np.ones(40, bool)
    fitted[31:34] = False
    gaps = np.full(40, 1.0)
    gaps[20:25] = 14.0
    return (track, fitted, [""] * 40, np.full((40, 2), 0.9), np.full((40, 2), 1.0)), fitted, gaps


def test_the_ends_of_a_run_beside_failures_are_unconfirmed():
    # 40 frames: fits fail at 20-24 (ray gap), none at 31-33 (out of view). With the rule on,
    # 19 and 25 (the runs' ends next to the failures) go, and only they: it looks at the
    # fits' own verdicts once, so 18 and 26 stay. 30 and 34 border frames without a fit: they stay.
    args, fitted, gaps = _run_with_failures()
    on = judge_track(*args, QualitySettings(confirm_run_ends=True), evidence=_gaps(gaps))
    assert np.flatnonzero(fitted & ~on.accepted).tolist() == [19, *range(20, 25), 25]
    assert on.reasons[19] == on.reasons[25] == [RUN_END]
    off = judge_track(*args, QualitySettings(), evidence=_gaps(gaps))
    assert np.flatnonzero(fitted & ~off.accepted).tolist() == list(range(20, 25))
    # For masks autolabel made it is on by default; for given masks off.
    assert QualitySettings().for_masks(segmented=True).confirm_run_ends
    assert not QualitySettings().for_masks(segmented=False).confirm_run_ends
    assert not QualitySettings(confirm_run_ends_segmented=False).for_masks(segmented=True).confirm_run_ends


def test_fits_beside_a_frame_the_front_end_could_not_prepare_are_unconfirmed():
    # The same track: frames 31-33 without a fit. Where the front end saw a finger there (in one
    # view only, say), 30 and 34 are at the ends of a run beside a failure; where there was no
    # finger at all they stay. Only with the run-end rule, and a fit's own failure says so first.
    args, fitted, gaps = _run_with_failures()
    front = ~fitted
    q = QualitySettings(confirm_run_ends=True)
    on = judge_track(*args, q, evidence=_gaps(gaps), front_failed=front)
    assert np.flatnonzero(fitted & ~on.accepted).tolist() == [19, *range(20, 25), 25, 30, 34]
    assert on.reasons[30] == on.reasons[34] and "front end failed" in on.reasons[30][0]
    assert on.reasons[19] == [RUN_END] and len(on.reasons[30]) == 1
    assert on.reasons[31] == []                                      # not fitted: no verdict of its own
    no_finger = judge_track(*args, q, evidence=_gaps(gaps), front_failed=np.zeros(40, bool))
    assert np.flatnonzero(fitted & ~no_finger.accepted).tolist() == [19, *range(20, 25), 25]
    off = judge_track(*args, QualitySettings(), evidence=_gaps(gaps), front_failed=front)
    assert np.flatnonzero(fitted & ~off.accepted).tolist() == list(range(20, 25))
    # A fitted frame marked as a front-end failure is a fit: its own verdict counts, once.
    both = judge_track(*args, q, evidence=_gaps(gaps), front_failed=np.ones(40, bool))
    assert both.accepted.tolist() == on.accepted.tolist()


def test_nearest_fitted_frames_and_their_verdicts():
    fitted = np.array([1, 1, 0, 1, 1, 0, 0, 0, 1], bool)
    passed = np.array([1, 0, 0, 1, 1, 0, 0, 0, 1], bool)
    before, after = nearest_fitted(fitted, 3)
    assert before.tolist() == [-1, 0, 1, 1, 3, 4, 4, 4, -1]   # 8: its nearest before (4) is 4 frames back
    assert after.tolist() == [1, 3, 3, 4, -1, 8, 8, 8, -1]
    assert beside_a_failure(fitted, passed, 3).astype(int).tolist() == [1, 0, 1, 1, 0, 0, 0, 0, 0]
    assert beside_a_pass(fitted, passed, 3).astype(int).tolist() == [0, 1, 1, 1, 1, 1, 1, 1, 0]
    assert all(x.shape == (0,) for x in nearest_fitted(np.zeros(0, bool), 3))


def test_masks_autolabel_segmented_are_held_to_a_higher_iou():
    # A fit that covers 0.5 of its mask: rough given masks do that with good labels, masks
    # that follow the image's edges (autolabel's segmenters) only when it followed something else.
    q = QualitySettings()
    assert q.min_iou < 0.5 < q.min_iou_segmented
    assert q.for_masks(segmented=False) == q
    strict = q.for_masks(segmented=True)
    assert strict.min_iou == q.min_iou_segmented
    assert QualitySettings(min_iou=0.8).for_masks(segmented=True).min_iou == 0.8  # never loosened
    t = np.arange(30, dtype=np.float64)
    track = np.stack([t, 0.5 * t, 20 + 0 * t], axis=1)
    ious = np.full((30, 2), 0.9)
    ious[9, 0] = 0.5
    given = judge_track(track, np.ones(30, bool), [""] * 30, ious, np.full((30, 2), 1.0), q)
    made = judge_track(track, np.ones(30, bool), [""] * 30, ious, np.full((30, 2), 1.0), strict)
    assert given.accepted.all()
    assert not made.accepted[9] and made.reasons[9] == [f"IoU rear 0.50 < {q.min_iou_segmented}"]
    # Its neighbours, at the ends of the runs of passing fits beside it, go too (confirm_run_ends).
    assert made.reasons[8] == made.reasons[10] == [RUN_END]
    assert np.flatnonzero(~made.accepted).tolist() == [8, 9, 10]


def test_a_frame_refused_by_its_evidence_judges_as_if_its_fit_had_failed():
    # The 40-frame track above with 20-24's fits left out (NaN tips, as a refused frame has):
    # the same verdicts, reasons and labels, since the evidence alone rejected those frames.
    # Frames 31-33 have no finger: still ignored. A frame up for a fit without a finite tip
    # and no evidence against it failed in the solver.
    t = np.arange(40, dtype=np.float64)
    track = np.stack([t, 0.5 * t, 20 + 0 * t], axis=1) + np.random.default_rng(0).normal(0, 0.2, (40, 3))
    fitted = np.ones(40, bool)
    fitted[31:34] = False
    gaps = np.full(40, 1.0)
    gaps[20:25] = 14.0
    refused = track.copy()
    refused[20:25] = np.nan
    q = QualitySettings(confirm_run_ends=True)
    scores = (np.full((40, 2), 0.9), np.full((40, 2), 1.0))
    fit = judge_track(track, fitted, [""] * 40, *scores, q, evidence=_gaps(gaps))
    skip = judge_track(refused, fitted, [""] * 40, *scores, q, evidence=_gaps(gaps))
    assert skip.reasons == fit.reasons and np.array_equal(skip.accepted, fit.accepted)
    assert skip.reasons[22] == ["the views' tips do not meet (rays 14.0 mm apart > 3.0)"]
    assert skip.half_window > 0 and np.allclose(skip.tips, fit.tips)  # the labels their neighbours predict
    line = np.stack([t, 0.5 * t, 20 + 0 * t], axis=1)
    assert np.all(np.linalg.norm(skip.tips[20:25] - line[20:25], axis=1) < 1.0)
    lost = judge_track(refused, fitted, [""] * 40, *scores, q)  # no evidence against them
    assert lost.reasons[22] == ["solver: non-finite pose"] and lost.reasons[19] == [RUN_END]


def test_masks_autolabel_segmented_are_held_to_a_smaller_ray_gap():
    # Rays 2.5 mm apart: within what rough given masks' tips reach, beyond what autolabel's own
    # masks reach where their tips are right.
    q = QualitySettings()
    assert q.max_ray_gap_mm_segmented < 2.5 < q.max_ray_gap_mm
    strict = q.for_masks(segmented=True)
    assert strict.max_ray_gap_mm == q.max_ray_gap_mm_segmented and strict.min_iou == q.min_iou_segmented
    assert QualitySettings(max_ray_gap_mm=1.0).for_masks(segmented=True).max_ray_gap_mm == 1.0  # never loosened
    t = np.arange(30, dtype=np.float64)
    track = np.stack([t, 0.5 * t, 20 + 0 * t], axis=1)
    gaps = np.full(30, 1.0)
    gaps[9] = 2.5
    args = (track, np.ones(30, bool), [""] * 30, np.full((30, 2), 0.9), np.full((30, 2), 1.0))
    assert judge_track(*args, q, evidence=_gaps(gaps)).accepted.all()
    made = judge_track(*args, strict, evidence=_gaps(gaps))
    assert made.reasons[9] == [f"the views' tips do not meet (rays 2.5 mm apart > {q.max_ray_gap_mm_segmented})"]
    assert made.accepted.sum() == 27 and not made.accepted[8:11].any()


def test_front_evidence_as_dataset_columns_and_back():
    e = FrontEvidence(skin=[0.9, 0.8], tip_not_skin=[0.1, 0.2], tip_width=[0.7, np.nan], finger_past_tip=[0.3, 0.4],
                      ray_gap_mm=1.5)
    columns = e.columns()
    assert tuple(columns) == EVIDENCE_COLUMNS  # the dataset's names, in its order
    assert columns["skin_top"] == 0.8 and columns["ray_gap_mm"] == 1.5 and np.isnan(columns["tip_width_top"])
    rows = {name: np.array([value, 2 * value]) for name, value in columns.items() if name != "skin_rear"}
    back = FrontEvidence.from_columns(rows)
    np.testing.assert_array_equal(back.ray_gap_mm, [1.5, 3.0])
    np.testing.assert_array_equal(back.skin[:, 1], [0.8, 1.6])
    assert np.isnan(back.skin[:, 0]).all()  # a column the table lacks is not known
    np.testing.assert_array_equal(back[0].finger_past_tip, e.finger_past_tip)
