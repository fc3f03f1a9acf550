"""The built-in segmenter: a per-pixel background model weighted by a skin-colour prior."""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from ..conventions import MIN_FINGER_AREA_PX
from ..errors import MaskError
from ._masks import MaskWarning, _components
from ._refine import refine_boundary

__all__ = [
    "BackgroundModel", "BackgroundSkinSegmenter", "choose_background_frames", "clean_mask", "fill_holes",
    "fit_background", "hysteresis", "mask_centroid", "skin_likelihood", "to_lab",
]


def to_lab(rgb: np.ndarray) -> np.ndarray:
    """CIE L*a*b* of ``uint8`` RGB images ``(..., H, W, 3)``.

    Returns
    -------
    ``float32`` of the same shape: L* in [0, 100], a*, b* roughly in [-128, 127] — a space
    where Euclidean distance approximates perceived colour difference, so one threshold
    serves dark and bright backgrounds alike.
    """
    rgb = np.asarray(rgb)
    flat = rgb.reshape(-1, rgb.shape[-2], 3).astype(np.float32) * np.float32(1 / 255)
    return cv2.cvtColor(flat, cv2.COLOR_RGB2Lab).reshape(rgb.shape)


@dataclass(frozen=True)
class BackgroundModel:
    """Per-pixel background colour of one view: robust centre and spread over still frames.

    Attributes
    ----------
    median_lab : ``(H, W, 3)`` float32, the per-pixel median in L*a*b*.
    sigma_lab : ``(H, W, 3)`` float32, ``1.4826 · MAD``: the standard deviation for Gaussian
        noise, unmoved by the few frames where something passed.
    n_frames : frames it was fitted on.
    """

    median_lab: np.ndarray = field(repr=False)
    sigma_lab: np.ndarray = field(repr=False)
    n_frames: int = 0

    @property
    def size(self) -> tuple[int, int]:
        """The view's ``(w, h)`` in pixels."""
        return int(self.median_lab.shape[1]), int(self.median_lab.shape[0])


def fit_background(frames: np.ndarray) -> BackgroundModel:
    """Fit a :class:`BackgroundModel` to frames showing no finger.

    Parameters
    ----------
    frames : ``(K, H, W, 3)`` ``uint8`` RGB, K ≥ 1 (with K = 1 the spread is 0 and the
        segmenter's noise floor alone sets the tolerance).

    Returns
    -------
    :class:`BackgroundModel`.
    """
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[0] < 1 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be (K ≥ 1, H, W, 3), got {frames.shape}")
    lab = to_lab(frames)
    median = np.median(lab, axis=0)
    mad = np.median(np.abs(lab - median), axis=0)
    return BackgroundModel(median.astype(np.float32), (1.4826 * mad).astype(np.float32), int(frames.shape[0]))


def _changed_fraction(views: np.ndarray, reference: np.ndarray, diff_threshold: float) -> np.ndarray:
    """Per frame, the fraction of pixels whose difference to ``reference`` exceeds the threshold.

    The difference is the largest channel's, averaged over 5 × 5 px: a finger is a blob many
    pixels wide, while sensor noise is independent per pixel and averages out (its spread
    drops 5×), so the threshold need not follow the camera's noise level.
    """
    out = np.empty(len(views))
    ref = reference.astype(np.float32)
    for i, frame in enumerate(views):  # a loop keeps memory at one frame, not N
        diff = np.abs(frame.astype(np.float32) - ref).max(axis=-1)
        out[i] = np.mean(cv2.blur(diff, (5, 5)) > diff_threshold)
    return out


def choose_background_frames(
    views: np.ndarray,
    max_frames: int = 16,
    still_fraction: float = 0.002,
    diff_threshold: float = 20.0,
    sample: int = 128,
    skin_margin: float = 0.002,
    strict: bool = False,
) -> np.ndarray:
    """Pick frames where nothing is in front of the background.

    A frame without the finger has the least skin in it: the frames whose skin-coloured
    area (:func:`skin_likelihood` > ½) is within ``skin_margin`` of the least are taken as
    the reference (their median), and every frame is scored by the fraction of its pixels
    that differ from that reference by more than ``diff_threshold``. A temporal median of
    all frames would not do: a finger that stays in one region of a view for more than half
    of the session (the rear view sees it from behind, moving little) is in that median.

    Parameters
    ----------
    views : ``(N, H, W, 3)`` ``uint8`` RGB, one view in time order.
    max_frames : at most this many are returned (the stillest).
    still_fraction : a frame qualifies when at most this fraction of its pixels changed
        (0.002 of a 256 × 256 view is 131 px, below any visible finger).
    diff_threshold : grey levels (0–255; largest channel, 5 × 5 px mean) for a pixel to
        count as changed.
    sample : frames considered (evenly spaced; memory and time stay bounded on long sessions).
    skin_margin : fraction of the view's pixels by which a reference frame's skin area may
        exceed the least.
    strict : raise :class:`~autolabel.errors.MaskError` instead of warning when no two frames
        agree (a background model would hold the finger, or a changing scene).

    Returns
    -------
    Sorted ``int`` indices into ``views``; at least one. When fewer than two frames agree
    with the reference (one frame alone may hold the smallest finger), the stillest is
    returned and a :class:`MaskWarning` says the background model may contain the finger.
    """
    views = np.asarray(views)
    n = len(views)
    if n == 0:
        raise ValueError("no views to choose background frames from")
    pick = np.unique(np.linspace(0, n - 1, min(n, sample)).round().astype(int))
    skin = np.array([np.mean(cv2.blur(skin_likelihood(views[i]), (5, 5)) > 0.5) for i in pick])
    seed = pick[skin <= skin.min() + skin_margin]
    fraction = np.full(n, np.inf)
    fraction[pick] = _changed_fraction(views[pick], np.median(views[seed], axis=0), diff_threshold)
    order = np.argsort(fraction, kind="stable")
    chosen = [i for i in order[:max_frames] if fraction[i] <= still_fraction]
    # One frame alone proves nothing (it matches itself): it may be the frame with the
    # smallest finger. Frames without the finger come in agreeing pairs at least.
    if len(chosen) < 2:
        chosen = chosen or [int(order[0])]
        message = (f"no two frames without the finger agree (the frames with the least skin, e.g. {int(seed[0])}, "
                   f"differ from each other or hold a finger); a background model would hold the finger or a "
                   "changing scene: give the session's no-finger frames, external masks or a trained segmenter")
        if strict:
            raise MaskError(message)
        warnings.warn(MaskWarning(message), stacklevel=2)
    return np.sort(np.asarray(chosen, dtype=int))


def skin_likelihood(rgb: np.ndarray, mean_crcb: tuple[float, float] = (150.0, 108.0),
                    sd_crcb: tuple[float, float] = (12.0, 14.0)) -> np.ndarray:
    """Unnormalised Gaussian skin-colour likelihood in the YCrCb chroma plane.

    Skin of all tones clusters tightly in (Cr, Cb) once luma is dropped (Chai & Ngan 1999:
    Cr 133–173, Cb 77–127 in 8-bit YCrCb); the defaults centre a Gaussian on that cluster.

    Parameters
    ----------
    rgb : ``(H, W, 3)`` ``uint8`` RGB.
    mean_crcb, sd_crcb : the Gaussian's centre and per-axis standard deviation (8-bit units).

    Returns
    -------
    ``(H, W)`` float32 in (0, 1]: 1 at the skin centre.
    """
    ycrcb = cv2.cvtColor(np.asarray(rgb), cv2.COLOR_RGB2YCrCb).astype(np.float32)
    zr = (ycrcb[..., 1] - mean_crcb[0]) / sd_crcb[0]
    zb = (ycrcb[..., 2] - mean_crcb[1]) / sd_crcb[1]
    return np.exp(-0.5 * (zr * zr + zb * zb))


def _disk(diameter_px: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (diameter_px, diameter_px))


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill every enclosed background region of the mask (``(H, W)`` bool)."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = np.zeros(mask.shape, np.uint8)
    cv2.drawContours(out, contours, -1, 1, thickness=cv2.FILLED)
    return out.astype(bool) | mask


def hysteresis(score: np.ndarray, high: float, low: float) -> np.ndarray:
    """Pixels above ``low`` that are 8-connected to a pixel above ``high`` (as in Canny).

    Where the finger passes in front of a background of nearly its own colour its score
    sags; hysteresis keeps those pixels when they hang together with confidently changed
    ones, while isolated noise above ``low`` is dropped.

    Parameters
    ----------
    score : ``(H, W)`` float.
    high, low : thresholds, ``low <= high``.

    Returns
    -------
    ``(H, W)`` bool.
    """
    weak = (score > low).astype(np.uint8)
    _, labels = cv2.connectedComponents(weak, connectivity=8)
    seeds = np.unique(labels[score > high])
    return np.isin(labels, seeds[seeds > 0])


def clean_mask(raw: np.ndarray, open_px: int = 3, close_px: int = 7,
               min_area_px: int = MIN_FINGER_AREA_PX,
               prior_centroid: tuple[float, float] | None = None) -> np.ndarray:
    """Turn a thresholded foreground map into one solid finger region.

    Opening removes specks narrower than ``open_px``; closing bridges gaps narrower than
    ``close_px`` (where the finger's colour matches the background behind it); then the one
    region kept is the one nearest ``prior_centroid`` (the previous frame's finger, so a
    larger distractor does not steal the track) or else the largest, and its holes are filled.

    Parameters
    ----------
    raw : ``(H, W)`` bool.
    open_px, close_px : diameters (px) of the disk structuring elements; ≤ 1 skips the step.
    min_area_px : regions smaller than this are never kept.
    prior_centroid : ``(x, y)`` px, or ``None``.

    Returns
    -------
    ``(H, W)`` bool; all False when no region is large enough.
    """
    m = raw.astype(np.uint8)
    if open_px > 1:
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, _disk(open_px))
    if close_px > 1:
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, _disk(close_px))
    labels, areas, centroids = _components(m)
    candidates = np.flatnonzero(areas >= min_area_px)
    if candidates.size == 0:
        return np.zeros(raw.shape, bool)
    if prior_centroid is None:
        keep = candidates[np.argmax(areas[candidates])]
    else:
        keep = candidates[np.argmin(np.linalg.norm(centroids[candidates] - np.asarray(prior_centroid), axis=1))]
    return fill_holes(labels == keep + 1)


def mask_centroid(mask: np.ndarray) -> tuple[float, float] | None:
    """``(x, y)`` px mean of the mask's pixels, ``None`` for an empty mask."""
    ys, xs = np.nonzero(mask)
    return None if xs.size == 0 else (float(xs.mean()), float(ys.mean()))


@dataclass(frozen=True)
class BackgroundSkinSegmenter:
    """Built-in :class:`Segmenter`: background difference weighted by a skin-colour prior.

    Per pixel, the change score is the distance to the background model in L*a*b*, per
    channel in units of the background's robust spread (floored by ``sigma_floor_lab``),
    with lightness down-weighted by ``luminance_weight`` so that shading and shadows count
    less than a change of hue; a pixel that only darkens (its chroma within ``shadow_chroma``
    robust spreads of the background's) is a shadow, and its lightness change is scaled by
    ``shadow_weight`` (a finger's shadow on a desk otherwise joins the finger's mask, and its
    far end becomes the tip). It is multiplied by a soft skin weight
    ``skin_floor + (1 - skin_floor) · skin_likelihood`` — a change of non-skin colour must
    be ``1 / skin_floor`` times larger to count — and thresholded with :func:`hysteresis`
    (``threshold``, grown down to ``grow_threshold``); then :func:`clean_mask` (open, close,
    one region tracked from frame to frame, holes filled); then the outline may grow by up
    to ``refine_px`` onto the image's own edge (:func:`refine_boundary`, ``grow_only``).

    Calling it fits the background of each call's views from
    :func:`choose_background_frames`, unless :meth:`fit` was given the frames (or
    ``backgrounds`` holds a model for the view). So either call it once with all of a
    view's frames, or :meth:`fit` once and then call it on chunks: a chunk on its own may
    hold no frame without the finger. Frames are tracked in call order (each mask keeps the
    region nearest the previous mask).

    Attributes
    ----------
    sigma_floor_lab : smallest noise spread (L*a*b* units) assumed per channel; it sets the
        tolerance when the background frames agree exactly (renders, K = 1).
    luminance_weight : weight of the L* channel relative to a*, b*.
    shadow_chroma, shadow_weight : what counts as a shadow (above), and how much of its
        lightness change still counts.
    threshold : the score (in robust standard deviations) above which a pixel is finger.
    grow_threshold : the lower score down to which a finger region grows (:func:`hysteresis`).
    skin_mean_crcb, skin_sd_crcb, skin_floor : the skin prior (:func:`skin_likelihood`).
    open_px, close_px, min_area_px : :func:`clean_mask` settings (px).
    max_background_frames : at most this many frames are used to fit a background.
    refine_px : how far the outline may grow (px; 0: not refined). The score misses the
        finger's shaded rim where noise widens the background's spread; on ``bench_raw``'s
        sessions (seeds 0, 12, 13) refining lifts the mean mask IoU of flat views 0.956 /
        0.971 → 0.979 / 0.983 (rear / top) and of flat-noisy ones 0.940 / 0.941 → 0.966 /
        0.953, and the labels' median 0.59–0.61 → 0.46–0.51 mm. Only growing: GrabCut, free
        to shrink the outline too, cuts the shaded rim at a tip that points toward the rear
        camera; that skews the tip's direction, the vertex correction then moves the 2D tip
        7–10 px inside, both views agree on the wrong point, and 2–7 labels a seed 5–7 mm off
        were accepted (flat-noisy sessions). It costs 12 ms a frame (the masks stage 8.6 →
        20.9 ms; 0.87–0.92× the frames/s of seed 13's sessions, labelled in one process).
    backgrounds : fitted models by view (``None``: fit on each call).

    Examples
    --------
    >>> seg = BackgroundSkinSegmenter().fit(rear_views, "rear", frames=[0, 1, 2])  # doctest: +SKIP
    >>> masks = seg(rear_views, "rear")                                             # doctest: +SKIP
    """

    sigma_floor_lab: float = 2.0
    luminance_weight: float = 0.5
    shadow_chroma: float = 3.0
    shadow_weight: float = 0.1
    threshold: float = 5.0
    grow_threshold: float = 2.5
    skin_mean_crcb: tuple[float, float] = (150.0, 108.0)
    skin_sd_crcb: tuple[float, float] = (12.0, 14.0)
    skin_floor: float = 0.3
    open_px: int = 3
    close_px: int = 7
    min_area_px: int = MIN_FINGER_AREA_PX
    max_background_frames: int = 16
    refine_px: int = 3
    backgrounds: Mapping[str, BackgroundModel] | None = field(default=None, compare=False, repr=False)

    def fit(self, views: np.ndarray, view: str, frames: Sequence[int] | None = None,
            strict: bool = False) -> BackgroundSkinSegmenter:
        """Return a copy holding a background model for ``view``.

        Parameters
        ----------
        views : ``(N, H, W, 3)`` ``uint8``.
        view : the view name.
        frames : indices of frames known to show no finger; ``None`` chooses them
            (:func:`choose_background_frames`).
        strict : refuse (``MaskError``) rather than warn when no background frames are found.
        """
        views = np.asarray(views)
        chosen = (choose_background_frames(views, self.max_background_frames, strict=strict) if frames is None
                  else frames)
        model = fit_background(views[np.asarray(chosen, dtype=int)])
        return replace(self, backgrounds={**(self.backgrounds or {}), view: model})

    def score(self, frame: np.ndarray, model: BackgroundModel) -> np.ndarray:
        """Foreground score ``(H, W)`` float32 of one RGB frame against a background model."""
        lab = to_lab(frame)
        spread = np.maximum(model.sigma_lab, np.float32(self.sigma_floor_lab))
        z = (lab - model.median_lab) / spread
        chroma = np.sqrt(z[..., 1] ** 2 + z[..., 2] ** 2)
        shadow = (z[..., 0] < 0) & (chroma < self.shadow_chroma)
        z[..., 0] *= np.where(shadow, np.float32(self.shadow_weight * self.luminance_weight),
                              np.float32(self.luminance_weight))
        change = np.sqrt(np.einsum("hwc,hwc->hw", z, z))
        skin = skin_likelihood(frame, self.skin_mean_crcb, self.skin_sd_crcb)
        return change * (np.float32(self.skin_floor) + np.float32(1 - self.skin_floor) * skin)

    def __call__(self, views: np.ndarray, view: str) -> np.ndarray:
        """Masks ``(N, H, W)`` bool for views ``(N, H, W, 3)`` ``uint8`` in time order."""
        views = np.asarray(views)
        model = (self.backgrounds or {}).get(view)
        if model is None:
            model = fit_background(views[choose_background_frames(views, self.max_background_frames)])
        if model.median_lab.shape != views.shape[1:]:
            raise MaskError(f"view {view!r}: background model is {model.size[0]}×{model.size[1]}, "
                             f"views are {views.shape[2]}×{views.shape[1]}")
        masks = np.zeros(views.shape[:3], bool)
        prior = None
        for i, frame in enumerate(views):
            raw = hysteresis(self.score(frame, model), self.threshold, self.grow_threshold)
            masks[i] = clean_mask(raw, self.open_px, self.close_px, self.min_area_px, prior)
            # One GrabCut iteration: growing only, a second changed the mean IoU by < 0.002 (bench_raw).
            masks[i] = refine_boundary(frame, masks[i], self.refine_px, iterations=1, grow_only=True)
            prior = mask_centroid(masks[i]) or prior
        return masks
