"""Judging fits and labels: which frames of a track are accepted, and why the others are not.

A frame's fit is checked on its own first (:func:`quality_reasons`: the solver's outcome,
the fitted silhouettes' IoU with the masks, the projected tip against the detected 2D tip,
an implausible jump), then against its neighbours (outliers from the local trend of the
track). The fits that pass are smoothed in time (:mod:`autolabel.smooth`), and each smoothed
label is checked for its expected error. :func:`judge_track` does all three over one track,
as a pure function of the fits, so a benchmark can replay it with other thresholds.
:func:`measure_fits` computes the per-view figures the checks need, in one compiled call.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from .conventions import VIEWS
from .losses import FitProblem, LossSettings, ViewTargets
from .meshes import MeshArrays
from .rasterizer import Camera, Pose, SilhouetteSettings
from .smooth import SmoothSettings, choose_half_window, noise_gain, noise_sigma, smooth_track, trend_deviations

__all__ = ["FrontEvidence", "QualitySettings", "TrackJudgement", "beside_a_failure", "beside_a_pass",
           "evidence_reasons", "judge_track", "measure_fits", "nearest_fitted", "neighbour_jumps",
           "neighbour_verdicts", "quality_reasons", "touch_reasons"]


def _unknown_per_view() -> np.ndarray:
    return np.full(len(VIEWS), np.nan)


@dataclass(frozen=True)
class FrontEvidence:
    """What the front end saw of one frame, or of a track's ``N`` frames, for the checks of its masks and tips.

    :func:`autolabel.targets.prepare_frame` measures it; :func:`quality_reasons` judges it.
    The fields of one frame have shape ``(V,)`` (views in :data:`VIEWS` order) or ``()``; of a
    track, ``(N, V)`` or ``(N,)`` (:meth:`stack`, :meth:`for_frames`). NaN: not known, which
    passes its check.

    Attributes
    ----------
    skin : ``(V,)`` mean skin likelihood (:func:`autolabel.segment.skin_likelihood`) of the
        view image under the refined mask: low where a "finger" is a segmentation ghost
        (changed background, screen content).
    tip_not_skin : ``(V,)`` the fraction of the refined mask's pixels near the 2D tip (within
        :data:`autolabel.targets.TIP_CAP` · θ) that do not look like skin
        (:data:`autolabel.targets.NOT_SKIN`): high where the mask runs on past the finger's
        end over something else, and the tip with it.
    tip_width : ``(V,)`` the refined mask's width :data:`autolabel.targets.TIP_WIDTH_AT` · θ
        behind the 2D tip over the finger's (its median over
        :data:`autolabel.targets.FINGER_WIDTH_AT`). A finger's rounded tip is nearly as wide
        there as further back (0.75 and more on the true masks of raw synthetic sessions); a
        spur of the mask past the finger, over screen content of the finger's colour, is
        narrower. NaN where the mask has no pixels there.
    finger_past_tip : ``(V,)`` the fraction of the pixels just past the 2D tip (outside the
        whole-finger mask, ahead of the tip along the axis, within
        :data:`autolabel.targets.TIP_CAP` · θ of it) that look like the finger (its own chroma,
        :data:`autolabel.targets.LIKE_FINGER`): high where the mask stops short of the
        finger's end and the finger goes on, low over what lies beyond a finger. NaN where
        nothing of the image lies past the tip.
    ray_gap_mm : ``()`` how far apart the two views' tip rays pass (RMS, mm): large where the
        views found different things. NaN where not triangulated.
    """

    skin: np.ndarray = field(default_factory=_unknown_per_view)
    tip_not_skin: np.ndarray = field(default_factory=_unknown_per_view)
    tip_width: np.ndarray = field(default_factory=_unknown_per_view)
    finger_past_tip: np.ndarray = field(default_factory=_unknown_per_view)
    ray_gap_mm: np.ndarray = field(default_factory=lambda: np.array(np.nan))

    def __post_init__(self):
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, np.asarray(getattr(self, f.name), np.float64))

    @classmethod
    def for_frames(cls, n: int, **known) -> FrontEvidence:
        """Evidence of ``n`` frames: the fields given in ``known`` (``(N, V)``, ray gaps ``(N,)``), NaN the others."""
        one = cls()
        unknown = {f.name: np.full((n, *getattr(one, f.name).shape), np.nan)
                   for f in dataclasses.fields(cls) if f.name not in known}
        return cls(**unknown, **known)

    @classmethod
    def stack(cls, frames: Sequence[FrontEvidence]) -> FrontEvidence:
        """One track's evidence from its frames' (a leading axis ``N`` on every field)."""
        return cls(**{f.name: np.stack([getattr(e, f.name) for e in frames]) for f in dataclasses.fields(cls)})

    def __getitem__(self, index) -> FrontEvidence:
        """Return the evidence of one frame (or of a slice of frames) of a track."""
        return FrontEvidence(**{f.name: getattr(self, f.name)[index] for f in dataclasses.fields(self)})

    def columns(self) -> dict[str, float]:
        """Return one frame's evidence as the dataset's columns (``skin_rear``, ..., ``ray_gap_mm``)."""
        out = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if value.ndim:
                out.update({f"{f.name}_{v}": float(x) for v, x in zip(VIEWS, value, strict=True)})
            else:
                out[f.name] = float(value)
        return out

    @classmethod
    def from_columns(cls, table: Mapping[str, np.ndarray]) -> FrontEvidence:
        """Build the evidence of a dataset's rows ``(N,)`` from its columns (:meth:`columns`; NaN where absent)."""
        n, unknown = len(next(iter(table.values()))), cls()

        def column(name):
            return np.asarray(table[name], np.float64) if name in table else np.full(n, np.nan)

        return cls(**{f.name: np.stack([column(f"{f.name}_{v}") for v in VIEWS], axis=1)
                      if getattr(unknown, f.name).ndim else column(f.name) for f in dataclasses.fields(cls)})


@dataclass(frozen=True)
class QualitySettings:
    """Thresholds that accept or reject a frame, in two steps.

    First each fit is checked (``min_iou`` … ``min_trend_mm``); the fits that
    pass are smoothed in time (:mod:`autolabel.smooth`), and each smoothed label is then
    checked for its expected error (``max_label_sigma_mm``). Defaults from
    ``benchmarks/bench_flags.py``, whose docstring gives the figures they reach. The fit
    checks are loose on purpose, for gross failures only: every fit they remove costs its
    neighbours' labels some smoothing, and on noisy sessions tighter ones made more labels
    wrong than they caught.

    Attributes
    ----------
    min_iou : the fitted silhouette's IoU with the refined mask, in each view, for masks the
        session brings: those may be rough (``bench_flags``' harsh masks fit to good labels at
        IoUs down to 0.14), so only a gross disagreement counts.
    min_iou_segmented : the same where autolabel segmented the frames itself (the built-in or
        a network segmenter; :class:`~autolabel.session.MaskSource`). Those masks follow the
        image's edges, so a fit that leaves this much of them uncovered has followed
        something else: on raw synthetic sessions, another finger's knuckles beside a thumb's
        tip, or clutter (``benchmarks/bench_raw.py``; see :meth:`for_masks`). 0.72 (0.65
        before) rejected the last two accepted labels more than 5 mm off on 16 raw synthetic
        sessions (a network trained on 50 masks, seed 11: a rear mask that takes in the curled
        fingers' knuckles, IoU 0.68 and 0.71), for 8 others of 446 (6 within 2 mm); on the
        benchmark's own 16 sessions it cost 6 of 483 (4 within 2 mm), on 4 photoreal sessions
        5 of 22 (3 within 2 mm), whose network masks are poorer. Chosen on those two labels:
        the margin is thin. 0.65 keeps more labels where a wrong one costs less.
    max_tip_error_px : distance between the projected 3D tip and the detected 2D tip.
    max_jump_mm : a fitted tip farther than this from its fitted neighbours on both sides
        (per frame at 30 fps, scaled by the session's fps) is an implausible jump; a spike,
        not a fast motion, since a real motion stays near one neighbour.
    max_trend_ratio, min_trend_mm : a fitted tip is an outlier when its distance from the
        quadratic trend of its neighbours within ``trend_half_window`` frames (leave-one-out;
        :func:`autolabel.smooth.trend_deviations`) exceeds ``min_trend_mm`` and,
        standardized by its expected scatter, ``max_trend_ratio`` times the track's median.
        Relative, because fits of noisy masks scatter a few mm without being outliers (their
        labels are what smoothing is for), while on clean masks a 3 mm spike is one.
    trend_half_window : neighbours each side for the trend.
    max_label_sigma_mm : a label's expected 3D error, ``σ · sqrt(3 · Σ w²)``: the track's
        fit scatter σ (per coordinate, :func:`autolabel.smooth.noise_sigma` times
        ``SmoothSettings.sigma_factor``) through the smoother's weights ``w``
        (:func:`autolabel.smooth.noise_gain`). High where the masks are poor and a label
        rests on few fits: at a session's ends, beside rejected frames.
    min_skin : the view image under each refined mask must look like skin at least this
        much (mean skin likelihood, :func:`autolabel.segment.skin_likelihood`): a
        segmenter's ghost of a changed background or of screen content fits as well as a
        finger, but is not skin-coloured. On raw synthetic sessions real fingers scored
        0.4–0.9 (darker in the top view), ghosts 0.05–0.17 (``benchmarks/bench_raw.py``).
    max_tip_not_skin : at most this fraction of each refined mask's pixels near the 2D tip
        may look unlike skin (:attr:`FrontEvidence.tip_not_skin`); None: not
        checked, as for masks the session brings (rough ones run past the tip).
    max_tip_not_skin_segmented : the same where autolabel segmented the frames itself (see
        :meth:`for_masks`). A network's mask that runs on past the finger's end over screen
        content (text lines it takes for skin) takes the tip along, and the vertex
        correction carries the other view's tip with it, so the two views agree on a wrong
        point. On 16 raw synthetic sessions segmented by a network trained on 50 masks, the
        two accepted labels more than 5 mm off had 0.47 and 0.32 of their top-view tip cap
        unlike skin, the 457 within 2 mm at most 0.05 (p99), 0 in the rear view
        (``benchmarks/bench_raw.py``); on 4 photoreal sessions a good label had 0.27 (0.2
        rejected it). What it costs: a tip smeared over the screen by motion blur (a fast
        tap) is unlike skin too, and so is a painted nail (set this to 1 for such hands).
    min_tip_width : each refined mask's width a quarter of θ behind the 2D tip over the
        finger's width further back (:attr:`FrontEvidence.tip_width`) must be
        at least this; None: not checked, as for masks the session brings.
    min_tip_width_segmented : the same where autolabel segmented the frames itself (see
        :meth:`for_masks`). A network's mask that runs on past the finger over screen
        content of the finger's own colour ends in a spur, which the tip follows. On 16 raw
        synthetic sessions segmented by a network trained on 50 masks (``--seed 11``), 6 of
        the 10 accepted labels more than 5 mm off (5.8–7.5 mm, cluttered indexes) ended in
        spurs of 0.44–0.61 in the top view; the 418 within 2 mm had 0.80 and more there,
        0.72 and more in the rear view. On the benchmark's own sessions (seed 0, not used
        to choose it) the good labels had 0.76 (top) and 0.45 (rear) and more
        (``benchmarks/bench_raw.py``).
    max_finger_past_tip : in at least one view, at most this fraction of what lies just past
        the 2D tip may look like the finger (:attr:`FrontEvidence.finger_past_tip`);
        None: not checked, as for masks the session brings.
    max_finger_past_tip_segmented : the same where autolabel segmented the frames itself (see
        :meth:`for_masks`). A network's masks that stop short of the finger's end in both
        views (the end taken for something else) move both tips back along the finger, the
        fit slides back with them, and the two views agree on the wrong point. Both views,
        because past a right tip one view may see more of the hand (a thumb's rear view sees
        the fingers it points at), seldom both. On 4 photoreal sessions segmented by a
        network trained on 100 masks, the 6 accepted labels more than 5 mm off (a left thumb,
        13.6–15.2 mm) had 0.43–0.93 in both views, the good ones 0.00; on 32 raw synthetic
        sessions (two networks trained on 50 masks), the good labels had at most 0.13 and no
        label changed (``benchmarks/bench_raw.py``). What it costs: on the true masks of those
        36 sessions (a perfect segmenter), 4 frames of 1,344 have more than 0.35, all in
        cluttered scenes whose screen or table has the finger's colour just past its tip.
    max_ray_gap_mm : the two views' 2D tips must be the same point: their rays may pass at
        most this far apart (RMS, mm); farther, the views found different things. Tips on
        the finger meet within 1.4 mm (p90) on raw synthetic sessions and 2 mm on noisy masks;
        3 mm rejects 2.6 % of the noisy masks' frames, every one with a 2D tip > 5 px off.
    max_ray_gap_mm_segmented : the same where autolabel segmented the frames itself (see
        :meth:`for_masks`): its masks follow the image, so its tips meet closer where they are
        right, and a network's mask that stops short of the tip in one view (over screen
        content of the finger's colour) moves that view's tip along the finger. On 16 raw
        synthetic sessions not used to choose it (a seed of their own), 2 mm took the
        accepted labels more than 5 mm off from 65 to 56 (a network trained on 50 masks) and
        from 25 to 14 (after self-training), for 20 and 14 accepted labels fewer, and cost
        the built-in segmenter none of 415; on the benchmark's own 16 sessions it changed
        19 → 20 and 20 → 21 (10 and 5 labels fewer) and 448 → 447
        (``benchmarks/bench_raw.py``).
    min_confirming : a fit that passes its own checks while a fitted neighbour within
        ``trend_half_window`` frames failed needs at least this many passing neighbours there
        (0: not checked). Where the front end fails next door it is likely wrong here too,
        only less visibly: a segmenter's masks degrade over a stretch of frames, and the fits
        that still pass inside it, alone or in short runs, are the ones off by more. On 16
        raw synthetic sessions segmented by a network trained on 50 masks, 3 took the
        accepted labels more than 5 mm off from 30 to 19 and lost no good one; on 16 others
        (another seed) 72 → 65; after a round of self-training 25 → 20 and 30 → 25; with the
        built-in segmenter it cost 0 and 2 good labels of 448 and 417
        (``benchmarks/bench_raw.py``). 1 is the rule of before: a fit is unconfirmed only
        when none of its fitted neighbours passed. A fit with fewer than two fitted
        neighbours has too little to go on and passes. A fit left unconfirmed confirms no
        other: the check repeats until it leaves none (on 4 photoreal sessions it rejects
        a label 24.9 mm off, at a finger's fast return into view, whose confirmers were
        themselves unconfirmed, and 2 good ones beside it; on the 32 others, learned, and 16
        with the built-in segmenter, no row changed). Nor is a fit confirmed whose nearest
        fitted neighbours, before and after, both failed (:func:`beside_a_pass`), however
        many pass further away: with the ``scaled-gn`` solver, a label 5.3 mm off at a
        session's last frame, after two failures, had 3 passing neighbours 3–5 frames back
        (the default solver had left it unconfirmed only because those were noisier); the
        rule rejects it. With the default solver it cost 3 good labels of 477 (learned, 16
        sessions), 1 of 446 (built-in) and none on 4 photoreal sessions.
    confirm_run_ends, confirm_run_ends_segmented : a fit whose nearest fitted neighbour
        before or after it (within ``trend_half_window``) failed its own checks is
        unconfirmed too, at whichever end of a run of passing fits it stands; for given masks
        and for masks autolabel made. Where a segmenter's masks degrade over a few frames,
        the fit follows them in both views until its checks fail, and the last fits before
        that pass, off by more. On 16 raw sessions of a seed that none of the checks above was
        chosen on (``bench_raw.py --seed 12``, a network trained on 50 masks) both accepted
        labels more than 5 mm off (5.2 and 7.1 mm) were such fits, and this rule was made for
        them: it took them, and 30 good labels of 435 (7 %). Elsewhere it cost 34 of 474 and
        18 of 436 labels (seeds 0 and 11, learned), 23 of 445 and 18 of 420 (built-in) and 1
        of 7 (photoreal), none of them more than 5 mm off, the accepted labels' p95 falling or
        within 0.06 mm. It is applied once, to the fits' own verdicts: repeated, it would wear
        every run away from its ends. A frame with a finger that the front end could not
        prepare for a fit (the finger in one view only, no tip found:
        :attr:`~autolabel.targets.FramePrep.front_failed`) counts as such a failed neighbour:
        where a finger crosses a view's border, the frames beside are the ones whose masks end
        at the border or stop short. On ``bench_raw.py --seed 12``'s sessions, with masks of a
        network trained on 50 masks (``NetworkSegmenter.grow_above`` 0.3), it took the one
        accepted label more than 5 mm off (6.1 mm, the first frame after the finger came back
        into the top view) and 6 others (386 → 379 accepted, p95 1.66 → 1.50 mm); on seeds 0 and
        14, 443 → 436 and 392 → 385 (p95 1.80 → 1.78 and 2.02 → 2.00 mm, none of the labels lost
        more than 5 mm off); with the built-in segmenter (seed 0) 416 → 408, none more than 5 mm
        off before or after. Replayed on the datasets (:func:`judge_track`).
    max_touch_error_mm, max_touch_height_mm : at a frame with a touch down, the label's
        contact point may lie at most this far from the touch on the screen (in its plane),
        and at most this far above or below the screen (:func:`touch_reasons`); None: not
        checked.
    """

    min_iou: float = 0.3
    min_iou_segmented: float = 0.72
    max_tip_error_px: float = 12.0
    max_jump_mm: float = 30.0
    max_trend_ratio: float = 5.0
    min_trend_mm: float = 2.0
    trend_half_window: int = 5
    max_label_sigma_mm: float = 3.5
    min_skin: float = 0.25
    max_tip_not_skin: float | None = None
    max_tip_not_skin_segmented: float = 0.3
    min_tip_width: float | None = None
    min_tip_width_segmented: float = 0.65
    max_finger_past_tip: float | None = None
    max_finger_past_tip_segmented: float = 0.35
    max_ray_gap_mm: float = 3.0
    max_ray_gap_mm_segmented: float = 2.0
    min_confirming: int = 3
    confirm_run_ends: bool = False
    confirm_run_ends_segmented: bool = True
    max_touch_error_mm: float | None = None
    max_touch_height_mm: float | None = None

    def for_masks(self, segmented: bool) -> QualitySettings:
        """Return the thresholds for a session's masks: the ``…_segmented`` ones where autolabel made them."""
        if not segmented:
            return self
        def stricter(pick, given, ours):
            return ours if given is None else pick(given, ours)

        return dataclasses.replace(
            self, min_iou=max(self.min_iou, self.min_iou_segmented),
            max_ray_gap_mm=min(self.max_ray_gap_mm, self.max_ray_gap_mm_segmented),
            max_tip_not_skin=stricter(min, self.max_tip_not_skin, self.max_tip_not_skin_segmented),
            min_tip_width=stricter(max, self.min_tip_width, self.min_tip_width_segmented),
            max_finger_past_tip=stricter(min, self.max_finger_past_tip, self.max_finger_past_tip_segmented),
            confirm_run_ends=self.confirm_run_ends or self.confirm_run_ends_segmented)


@functools.partial(jax.jit, static_argnames=("silhouette",))
def measure_fits(
    poses: Pose, mesh: MeshArrays, cameras: Camera, views: ViewTargets, silhouette: SilhouetteSettings
) -> tuple[jax.Array, jax.Array]:
    """Each view's IoU of the fitted silhouette with its target, and the projected tips.

    Parameters
    ----------
    poses : ``(N,)`` fitted poses.
    mesh, cameras : the phalanx and the views' stacked cameras ``(V,)``.
    views : the targets ``(N, V, ...)`` the poses were fitted to.
    silhouette : rasterizer settings.

    Returns
    -------
    (iou, tip_uv) : ``(N, V)`` IoU of the silhouette's 0.5 level set with the target's
        (both over the fit's window), and ``(N, V, 2)`` the projected tip vertex (px).
    """

    def frame(pose, v):
        A, tip_uv = FitProblem(mesh, cameras, v, LossSettings(), silhouette).render(pose)
        a, b = A >= 0.5, v.mask >= 0.5
        union = jnp.sum(a | b, axis=(-2, -1))
        inter = jnp.sum(a & b, axis=(-2, -1))
        return jnp.where(union > 0, inter / jnp.maximum(union, 1), 0.0), tip_uv

    return jax.vmap(frame)(poses, views)


def neighbour_jumps(tips: np.ndarray, fitted: np.ndarray) -> np.ndarray:
    """Distance (mm) from each fitted tip ``(N, 3)`` to the nearer of its fitted neighbours.

    Frames without a fitted neighbour, and unfitted frames, get 0.
    """
    out = np.zeros(len(tips))
    idx = np.flatnonzero(fitted)
    for k, i in enumerate(idx):
        before = tips[idx[k - 1]] if k > 0 else None
        after = tips[idx[k + 1]] if k + 1 < len(idx) else None
        d = [np.linalg.norm(tips[i] - x) for x in (before, after) if x is not None]
        out[i] = min(d) if d else 0.0
    return out


def neighbour_verdicts(fitted: np.ndarray, passed: np.ndarray, half_window: int) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, how many of its neighbours within ``half_window`` frames passed, and how many failed.

    ``fitted`` and ``passed`` are ``(N,)`` bool over consecutive frames; a neighbour *failed*
    when it was fitted and did not pass. Returns ``(passed_around, failed_around)``, ``(N,)`` int.
    """
    passed = np.asarray(passed, bool)
    failed = np.asarray(fitted, bool) & ~passed
    i = np.arange(len(passed))
    lo, hi = np.maximum(i - half_window, 0), np.minimum(i + half_window + 1, len(passed))

    def around(x):
        total = np.concatenate([[0], np.cumsum(x, dtype=int)])
        return total[hi] - total[lo] - x

    return around(passed), around(failed)


def nearest_fitted(fitted: np.ndarray, half_window: int) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the nearest fitted frame before it and the one after it, within ``half_window``.

    ``fitted`` is ``(N,)`` bool over consecutive frames. Returns ``(before, after)``, ``(N,)``
    int indices, -1 where there is none.
    """
    fitted = np.asarray(fitted, bool)
    n = len(fitted)
    i = np.arange(n)
    if not n:
        return i, i
    before = np.concatenate([[-1], np.maximum.accumulate(np.where(fitted, i, -1))[:-1]])
    after = np.concatenate([np.minimum.accumulate(np.where(fitted, i, n)[::-1])[::-1][1:], [n]])
    before = np.where((before >= 0) & (i - before <= half_window), before, -1)
    after = np.where((after < n) & (after - i <= half_window), after, -1)
    return before, after


def _nearest_where(fitted: np.ndarray, mark: np.ndarray, half_window: int) -> np.ndarray:
    """Per frame, whether ``mark`` holds at the nearest fitted frame before it or at the one after it."""
    mark = np.asarray(mark, bool)
    return np.any([(j >= 0) & mark[np.maximum(j, 0)] for j in nearest_fitted(fitted, half_window)], axis=0)


def beside_a_pass(fitted: np.ndarray, passed: np.ndarray, half_window: int) -> np.ndarray:
    """Per frame, whether the nearest fitted frame before it or the one after it passed.

    Only fitted frames within ``half_window`` count (:func:`nearest_fitted`); a frame with
    none there is False. ``fitted`` and ``passed`` are ``(N,)`` bool over consecutive frames;
    returns ``(N,)`` bool.
    """
    return _nearest_where(fitted, passed, half_window)


def beside_a_failure(fitted: np.ndarray, passed: np.ndarray, half_window: int) -> np.ndarray:
    """Per frame, whether the nearest fitted frame before it or the one after it failed (:func:`beside_a_pass`)."""
    return _nearest_where(fitted, ~np.asarray(passed, bool), half_window)


def evidence_reasons(evidence: FrontEvidence, q: QualitySettings) -> list[str]:
    """Why one frame's masks and tips should not be used, from the front end's evidence alone (empty: they pass).

    These checks need no fit: a frame they reject is rejected whatever its fit, so it is not
    fitted (:attr:`autolabel.label.LabelSettings.fit_refused`). NaN passes every check.
    """
    e = evidence
    reasons = []
    for v, value in zip(VIEWS, e.skin, strict=True):
        if value < q.min_skin:
            reasons.append(f"not skin under the {v} mask ({value:.2f} < {q.min_skin})")
    if q.max_tip_not_skin is not None:
        for v, value in zip(VIEWS, e.tip_not_skin, strict=True):
            if value > q.max_tip_not_skin:
                reasons.append(f"the {v} mask runs past the finger: {value:.2f} of its tip cap is not skin "
                               f"(> {q.max_tip_not_skin})")
    if q.min_tip_width is not None:
        for v, value in zip(VIEWS, e.tip_width, strict=True):
            if value < q.min_tip_width:
                reasons.append(f"the {v} mask ends in a spur: {value:.2f} of the finger's width behind its tip "
                               f"(< {q.min_tip_width})")
    if q.max_finger_past_tip is not None and np.min(e.finger_past_tip) > q.max_finger_past_tip:
        reasons.append("both masks stop short of the finger's end: " + " and ".join(
            f"{value:.2f} ({v})" for v, value in zip(VIEWS, e.finger_past_tip, strict=True))
            + f" of what lies past their tips looks like the finger (> {q.max_finger_past_tip})")
    if e.ray_gap_mm > q.max_ray_gap_mm:
        reasons.append(f"the views' tips do not meet (rays {e.ray_gap_mm:.1f} mm apart > {q.max_ray_gap_mm})")
    return reasons


def quality_reasons(
    failure: str, ious, tip_errors_px, jump_mm: float, q: QualitySettings, fps: float = 30.0, *,
    evidence: FrontEvidence | None = None,
) -> list[str]:
    """Why one frame's fit should not be used (empty: it passes), view order as :data:`VIEWS`.

    Parameters
    ----------
    failure : the solver's outcome where it left no usable pose (``""`` where it did).
    ious, tip_errors_px : per view, the fitted silhouette's IoU and the projected tip's
        distance from the detected 2D tip.
    jump_mm : :func:`neighbour_jumps`' figure.
    q : the thresholds.
    fps : the session's frame rate (the jump limit is per frame at 30 fps).
    evidence : the front end's, of this frame (:class:`FrontEvidence`, :func:`evidence_reasons`);
        None: not known, passes.
    """
    reasons = [f"solver: {failure}"] if failure else []
    reasons += evidence_reasons(FrontEvidence() if evidence is None else evidence, q)
    for v, value, err in zip(VIEWS, ious, tip_errors_px, strict=True):
        if not value >= q.min_iou:
            reasons.append(f"IoU {v} {value:.2f} < {q.min_iou}")
        if not err <= q.max_tip_error_px:
            reasons.append(f"tip error {v} {err:.1f} px > {q.max_tip_error_px}")
    max_jump = q.max_jump_mm * 30.0 / max(fps, 1e-6)
    if jump_mm > max_jump:
        reasons.append(f"jump {jump_mm:.1f} mm > {max_jump:.1f}")
    return reasons


def touch_reasons(error_mm: float, height_mm: float, q: QualitySettings) -> list[str]:
    """Why a label disagrees with its frame's touch (empty: it agrees, or the frame has no touch).

    Parameters
    ----------
    error_mm, height_mm : :func:`autolabel.touches.touch_errors` of the label's contact point
        (NaN: no touch, passes).
    q : the thresholds ``max_touch_error_mm`` and ``max_touch_height_mm``.
    """
    reasons = []
    if q.max_touch_error_mm is not None and error_mm > q.max_touch_error_mm:
        reasons.append(f"touch error {error_mm:.1f} mm > {q.max_touch_error_mm}")
    if q.max_touch_height_mm is not None and abs(height_mm) > q.max_touch_height_mm:
        reasons.append(f"touching {height_mm:+.1f} mm off the screen (at most {q.max_touch_height_mm})")
    return reasons


@dataclass(frozen=True)
class TrackJudgement:
    """:func:`judge_track`'s verdict on a track of ``N`` consecutive frames.

    Attributes
    ----------
    reasons : per frame, why it is rejected (empty: accepted; unfitted frames: empty).
    smoothed : ``(N,)`` the frames whose fits passed the fit checks and were smoothed.
    tips : ``(N, 3)`` labels: the local polynomial of the ``smoothed`` frames, evaluated at
        every frame (a rejected fit is replaced by what its neighbours predict), each frame's
        own fit where there are too few neighbours or no smoothing.
    half_window : the smoothing half-window chosen for the track.
    label_sigma_mm : ``(N,)`` each label's expected 3D error (NaN where the track's scatter
        can't be estimated).
    """

    reasons: list[list[str]]
    smoothed: np.ndarray
    tips: np.ndarray
    half_window: int
    label_sigma_mm: np.ndarray

    @property
    def accepted(self) -> np.ndarray:
        """``(N,)`` frames whose fit was smoothed and whose label passed every check."""
        return self.smoothed & np.array([not r for r in self.reasons], bool)


def judge_track(
    tips: np.ndarray, fitted: np.ndarray, failures: Sequence[str], ious: np.ndarray, tip_errors_px: np.ndarray,
    quality: QualitySettings = QualitySettings(), smooth: SmoothSettings = SmoothSettings(), fps: float = 30.0, *,
    evidence: FrontEvidence | None = None, front_failed: np.ndarray | None = None,
) -> TrackJudgement:
    """Check each fit, smooth the ones that pass, check each label: pure, over one track.

    Parameters
    ----------
    tips : ``(N, 3)`` each frame's fitted tip (mm), consecutive frames; not finite where a
        frame up for a fit has none (refused by its evidence, or a solve gone astray).
    fitted : ``(N,)`` frames up for a fit (the others, frames without a finger in both views,
        are ignored and get no reasons). Those without a finite tip fail, with their
        evidence's reasons (:func:`evidence_reasons`), and count as failed neighbours.
    failures : per frame, the solver's outcome where it left no usable pose, else ``""``.
    ious, tip_errors_px : ``(N, V)`` per view.
    quality, smooth : the thresholds, and how the fits that pass are smoothed.
    fps : the session's frame rate.
    evidence : the front end's, of the ``N`` frames (:class:`FrontEvidence`); None: not known,
        not checked.
    front_failed : ``(N,)`` frames not up for a fit although the front end saw a finger (in one
        view only, or without a tip): for ``quality.confirm_run_ends``, a failed neighbour like
        a fit that failed its checks. None: none.

    Returns
    -------
    :class:`TrackJudgement`.
    """
    tips = np.asarray(tips, np.float64)
    fitted = np.asarray(fitted, bool)
    has_fit = fitted & np.all(np.isfinite(tips), axis=1)
    jumps = neighbour_jumps(tips, has_fit)
    n = len(tips)
    evidence = FrontEvidence.for_frames(n) if evidence is None else evidence
    reasons = [quality_reasons(failures[i], ious[i], tip_errors_px[i], jumps[i], quality, fps, evidence=evidence[i])
               if has_fit[i] else (evidence_reasons(evidence[i], quality) or ["solver: non-finite pose"])
               if fitted[i] else [] for i in range(n)]
    use = has_fit & np.array([not r for r in reasons], bool)
    # Outliers from the trend, the worst first: an outlier also pulls its neighbours' trends.
    for _ in range(len(tips)):
        trends, scale = trend_deviations(tips, use, quality.trend_half_window)
        z = trends / scale
        if not np.any(np.isfinite(z)):
            break
        median = float(np.nanmedian(z))
        over = np.flatnonzero((z > quality.max_trend_ratio * median) & (trends > quality.min_trend_mm))  # NaN passes
        if not len(over):
            break
        worst = over[np.argmax(z[over])]
        reasons[worst].append(f"off trend {trends[worst]:.1f} mm ({z[worst] / median:.1f}× the track's median)")
        use[worst] = False
    # A fit that passes beside failures needs passing neighbours to confirm it: the front end
    # that failed next door is likely wrong here too, only less visibly. A fit left
    # unconfirmed confirms no other, so this repeats until none is left.
    k, m = quality.trend_half_window, quality.min_confirming
    if quality.confirm_run_ends:
        # Against the fits' own verdicts, once: repeated, it would wear every run away from its ends.
        ends = use & beside_a_failure(fitted, use, k)
        for i in np.flatnonzero(ends):
            reasons[i].append("unconfirmed: the nearest fitted frame before or after it failed its checks")
        if front_failed is not None:
            # Not fitted, so never in ``use``: a failed neighbour wherever it stands nearest.
            beside_front = use & ~ends & beside_a_failure(fitted | np.asarray(front_failed, bool), use, k)
            for i in np.flatnonzero(beside_front):
                reasons[i].append("unconfirmed: the nearest frame before or after it with a finger could not be "
                                  "fitted (the front end failed there)")
            ends |= beside_front
        use[ends] = False
    while m > 0:
        passed_around, failed_around = neighbour_verdicts(fitted, use, k)
        fitted_around = passed_around + failed_around
        alone = ~beside_a_pass(fitted, use, k)
        doubted = use & (failed_around > 0) & (fitted_around >= 2)
        unconfirmed = np.flatnonzero(doubted & ((passed_around < m) | alone))
        if not len(unconfirmed):
            break
        for i in unconfirmed:
            if passed_around[i] < m:
                reasons[i].append(f"unconfirmed: {passed_around[i]} of its {fitted_around[i]} fitted neighbours "
                                  f"within {k} frames passed their checks (fewer than {m})")
            else:
                reasons[i].append("unconfirmed: its nearest fitted neighbours, before and after, failed their checks")
        use[unconfirmed] = False
    h = choose_half_window(tips, use, smooth)
    labels = np.where(fitted[:, None], smooth_track(tips, use, h, smooth.order, fill=True), tips)
    sigma = smooth.sigma_factor * noise_sigma(tips, use)
    label_sigma = np.where(fitted, sigma * np.sqrt(3.0 * noise_gain(use, h, smooth.order, fill=True)), np.nan)
    for i in np.flatnonzero(use):
        if label_sigma[i] > quality.max_label_sigma_mm:  # NaN (scatter unknown) passes
            reasons[i].append(f"label uncertain: expected error {label_sigma[i]:.1f} mm > {quality.max_label_sigma_mm}")
    return TrackJudgement(reasons, use, labels, h, label_sigma)


