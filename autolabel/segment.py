"""Finger masks per view (paper 3.2.1): external masks first, a built-in segmenter otherwise.

The paper segments the distal phalanx with a fine-tuned BASNet. Here any segmenter plugs in:

- **External masks** are first-class input: ``SESSION/masks/<view>/<stem>.png`` (nonzero =
  finger) or ``SESSION/masks.npz`` (:func:`load_masks`).
- **Any callable** with the :class:`Segmenter` signature ``(views (N, H, W, 3) uint8, view)
  -> (N, H, W) bool`` drops in; a learned model is wrapped in a few lines (see
  :class:`Segmenter`), and :func:`run_segmenter` checks what it returns.
- **Built-in**: :class:`BackgroundSkinSegmenter`, a per-pixel background model fitted on
  the session's frames without a finger, weighted by a skin-colour prior. It needs a static
  background and a few frames without the finger; where that does not hold, give masks.

A mask here is the whole visible finger; :mod:`autolabel.tips` cuts it down to the distal
phalanx around the detected tip. Masks are ``bool`` arrays ``(H, W)``; sizes ``(w, h)``.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from .errors import MaskError
from .io import ImageReadError, list_images, read_mask

MASKS_DIR = "masks"
MASKS_NPZ = "masks.npz"
#: Smallest connected region (px) that counts as a finger in a 256 × 256 view: a distal
#: phalanx seen from either mirror covers several hundred pixels, while sensor noise and
#: compression specks left after morphology are a few tens at most.
MIN_FINGER_AREA_PX = 50


class MaskWarning(UserWarning):
    """A mask that is usable but suspicious (e.g. several large regions); names the frame."""


# --------------------------------------------------------------------------- plug-in interface


@runtime_checkable
class Segmenter(Protocol):
    """Anything that turns a stack of view images into finger masks.

    ``segmenter(views, view) -> masks`` with ``views`` a ``uint8`` array ``(N, H, W, 3)``
    (RGB, time order, one view of consecutive frames), ``view`` its name (``"rear"`` or
    ``"top"``, so one model may behave per view) and ``masks`` an ``(N, H, W)`` array,
    nonzero = finger. A learned model drops in as a function::

        def basnet(views, view):
            prob = my_model.predict(views.astype(np.float32) / 255)   # (N, H, W) in [0, 1]
            return prob > 0.5

    and so does :class:`BackgroundSkinSegmenter`. Use :func:`run_segmenter` to call one:
    it checks the shape and converts to ``bool``.
    """

    def __call__(self, views: np.ndarray, view: str) -> np.ndarray:
        """Return the ``(N, H, W)`` masks of ``views``, nonzero = finger."""
        ...


def run_segmenter(segmenter: Segmenter, views: np.ndarray, view: str) -> np.ndarray:
    """Call a segmenter and check its answer.

    Parameters
    ----------
    segmenter : any :class:`Segmenter` callable.
    views : ``(N, H, W, 3)`` ``uint8`` RGB view images.
    view : the view name.

    Returns
    -------
    ``(N, H, W)`` ``bool`` masks.

    Raises
    ------
    ValueError
        Naming the segmenter when the masks do not have shape ``(N, H, W)``.
    """
    views = np.asarray(views)
    if views.ndim != 4 or views.shape[-1] != 3:
        raise ValueError(f"views must be (N, H, W, 3), got {views.shape}")
    masks = np.asarray(segmenter(views, view))
    if masks.shape != views.shape[:3]:
        raise ValueError(f"segmenter {segmenter!r} returned masks of shape {masks.shape} for "
                         f"views {views.shape}; expected {views.shape[:3]}")
    return masks.astype(bool, copy=False)


# --------------------------------------------------------------------------- external masks


def _fmt_size(shape: Sequence[int]) -> str:
    return f"{shape[1]}×{shape[0]}"


def load_masks(
    session_dir: str | os.PathLike,
    view: str,
    stems: Sequence[str] | None = None,
    size: tuple[int, int] | None = None,
) -> dict[str, np.ndarray]:
    """External masks of one view, by frame stem.

    Parameters
    ----------
    session_dir : the session folder. Masks come from ``SESSION/masks/<view>/<stem>.png``
        (any image format; nonzero in any colour channel = finger), or from
        ``SESSION/masks.npz`` holding ``stems`` (N,) strings and one ``(N, H, W)`` array per
        view (``rear``, ``top``; nonzero = finger). Having both is an error.
    view : ``"rear"`` or ``"top"``.
    stems : the frames wanted; ``None`` for all. Frames without a mask are simply absent
        from the result (a few hundred hand-drawn masks may cover part of a session).
    size : expected ``(w, h)`` of the view (its camera's ``image_size``); ``None`` skips
        the check.

    Returns
    -------
    ``{stem: (H, W) bool}`` in stem order; empty when the session has no masks for the view.

    Raises
    ------
    MaskError
        Naming the file (and key) when a mask is unreadable, has the wrong size (expected vs
        actual ``w×h``), or the npz is malformed.
    """
    session = Path(session_dir)
    folder, npz = session / MASKS_DIR, session / MASKS_NPZ
    if folder.is_dir() and npz.is_file():
        raise MaskError(f"{session}: both {MASKS_DIR}/ and {MASKS_NPZ} exist; keep one source of masks")
    want = None if stems is None else list(stems)
    if npz.is_file():
        masks = _masks_from_npz(npz, view, want)
    else:
        masks = _masks_from_folder(folder / view, want)
    if size is not None:
        expected = (int(size[1]), int(size[0]))
        for mask, where in masks.values():
            if mask.shape != expected:
                raise MaskError(f"{where}: mask is {_fmt_size(mask.shape)}, expected "
                                f"{_fmt_size(expected)} (w×h) for view {view!r}")
    return {stem: masks[stem][0] for stem in sorted(masks)}


def _masks_from_folder(folder: Path, want: list[str] | None) -> dict[str, tuple[np.ndarray, str]]:
    try:
        files = list_images(folder)
    except ImageReadError as e:
        raise MaskError(str(e)) from None
    out = {}
    for stem in (files if want is None else want):
        path = files.get(stem)
        if path is None:
            continue
        try:
            out[stem] = (read_mask(path), str(path))
        except ImageReadError as e:
            raise MaskError(str(e)) from None
    return out


def _masks_from_npz(path: Path, view: str, want: list[str] | None) -> dict[str, tuple[np.ndarray, str]]:
    try:
        with np.load(path, allow_pickle=False) as data:
            if view not in data.files:
                return {}
            if "stems" not in data.files:
                raise MaskError(f"{path}: no 'stems' array (have {data.files})")
            stems, stack = data["stems"], data[view]
    except MaskError:
        raise
    except (OSError, ValueError) as e:  # not a zip, or object arrays (pickle refused)
        raise MaskError(f"{path}: unreadable ({e})") from None
    if stems.ndim != 1 or stems.dtype.kind not in "US":
        raise MaskError(f"{path}['stems']: expected a 1-D array of strings, got {stems.dtype} {stems.shape}")
    if stack.ndim != 3 or stack.shape[0] != stems.shape[0]:
        raise MaskError(f"{path}[{view!r}]: expected (N, H, W) with N = {stems.shape[0]} stems, got {stack.shape}")
    index = {str(s): i for i, s in enumerate(stems.astype(str))}
    if len(index) != len(stems):
        raise MaskError(f"{path}['stems']: repeated stems")
    return {stem: (stack[index[stem]] != 0, f"{path}[{view!r}][{stem}]")
            for stem in (index if want is None else want) if stem in index}


# --------------------------------------------------------------------------- mask quality


def _components(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Labels ``(H, W)``, areas ``(K,)`` and centroids ``(K, 2)`` (x, y) of 8-connected regions."""
    _, labels, stats, centroids = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    return labels, stats[1:, cv2.CC_STAT_AREA], centroids[1:]


def is_no_finger(mask: np.ndarray, min_area_px: int = MIN_FINGER_AREA_PX) -> bool:
    """Whether a mask shows no finger: no connected region of at least ``min_area_px`` px.

    Parameters
    ----------
    mask : ``(H, W)`` array, nonzero = finger.
    min_area_px : smallest region that counts as a finger (scattered specks do not add up).

    Returns
    -------
    ``True`` for an empty or speck-only mask.
    """
    _, areas, _ = _components(np.asarray(mask) != 0)
    return not np.any(areas >= min_area_px)


@dataclass(frozen=True)
class MaskQuality:
    """Flags of one mask; a flagged mask is still returned, never an exception.

    Attributes
    ----------
    stem, view : the frame and view.
    area_px : finger pixels in the mask.
    n_large : connected regions of at least ``min_area_px``.
    no_finger : no such region (:func:`is_no_finger`).
    warning : empty when fine; else a message naming the frame.
    """

    stem: str
    view: str
    area_px: int
    n_large: int
    no_finger: bool
    warning: str = ""

    @property
    def ok(self) -> bool:
        """Whether the mask raised no warning."""
        return not self.warning


def check_mask(mask: np.ndarray, stem: str, view: str, min_area_px: int = MIN_FINGER_AREA_PX,
               warn: bool = True) -> MaskQuality:
    """Flag a mask with several large regions (the fit expects one finger per view).

    Parameters
    ----------
    mask : ``(H, W)``, nonzero = finger.
    stem, view : name the frame in the record and the warning.
    min_area_px : regions at least this large count.
    warn : also issue the message as a :class:`MaskWarning`.

    Returns
    -------
    :class:`MaskQuality`.
    """
    mask = np.asarray(mask) != 0
    _, areas, _ = _components(mask)
    large = np.sort(areas[areas >= min_area_px])[::-1]
    message = ""
    if large.size > 1:
        message = (f"{view}/{stem}: {large.size} separate regions of ≥ {min_area_px} px "
                   f"(areas {', '.join(str(int(a)) for a in large)}); expected one finger")
        if warn:
            warnings.warn(MaskWarning(message), stacklevel=2)
    return MaskQuality(stem, view, int(mask.sum()), int(large.size), large.size == 0, message)


# --------------------------------------------------------------------------- built-in segmenter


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
    sample: int = 64,
) -> np.ndarray:
    """Pick frames where nothing is in front of the background.

    The temporal median of (up to ``sample`` evenly spaced) frames is the background
    wherever the finger covers a pixel in fewer than half of them; each frame is scored by
    the fraction of pixels that differ from it by more than ``diff_threshold``; the median
    is then recomputed from the best-scoring quarter and the frames scored again, which
    removes the finger's trace from the reference.

    Parameters
    ----------
    views : ``(N, H, W, 3)`` ``uint8`` RGB, one view in time order.
    max_frames : at most this many are returned (the stillest).
    still_fraction : a frame qualifies when at most this fraction of its pixels changed
        (0.002 of a 256 × 256 view is 131 px, below any visible finger).
    diff_threshold : grey levels (0–255; largest channel, 5 × 5 px mean) for a pixel to
        count as changed.
    sample : frames used for the median (memory and time stay bounded on long sessions).

    Returns
    -------
    Sorted ``int`` indices into ``views``; at least one. When no frame qualifies, the
    stillest one is returned and a :class:`MaskWarning` says the background model will
    contain whatever did not move away.
    """
    views = np.asarray(views)
    n = len(views)
    if n == 0:
        raise ValueError("no views to choose background frames from")
    pick = np.unique(np.linspace(0, n - 1, min(n, sample)).round().astype(int))
    fraction = _changed_fraction(views, np.median(views[pick], axis=0), diff_threshold)
    # At least 3 frames: the median of one or two frames would be those frames themselves.
    best = np.argsort(fraction, kind="stable")[: min(n, max(3, n // 4))]
    fraction = _changed_fraction(views, np.median(views[best], axis=0), diff_threshold)
    order = np.argsort(fraction, kind="stable")
    chosen = [i for i in order[:max_frames] if fraction[i] <= still_fraction]
    if not chosen:
        chosen = [int(order[0])]
        warnings.warn(MaskWarning(
            f"no frame without motion found (stillest frame {chosen[0]} has "
            f"{100 * fraction[chosen[0]]:.2f} % of its pixels changed); the background model "
            "will contain the finger: give the session's no-finger frames or external masks"), stacklevel=2)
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
    less than a change of hue. It is multiplied by a soft skin weight
    ``skin_floor + (1 - skin_floor) · skin_likelihood`` — a change of non-skin colour must
    be ``1 / skin_floor`` times larger to count — and thresholded with :func:`hysteresis`
    (``threshold``, grown down to ``grow_threshold``); then :func:`clean_mask` (open, close,
    one region tracked from frame to frame, holes filled).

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
    threshold : the score (in robust standard deviations) above which a pixel is finger.
    grow_threshold : the lower score down to which a finger region grows (:func:`hysteresis`).
    skin_mean_crcb, skin_sd_crcb, skin_floor : the skin prior (:func:`skin_likelihood`).
    open_px, close_px, min_area_px : :func:`clean_mask` settings (px).
    max_background_frames : at most this many frames are used to fit a background.
    backgrounds : fitted models by view (``None``: fit on each call).

    Examples
    --------
    >>> seg = BackgroundSkinSegmenter().fit(rear_views, "rear", frames=[0, 1, 2])  # doctest: +SKIP
    >>> masks = seg(rear_views, "rear")                                             # doctest: +SKIP
    """

    sigma_floor_lab: float = 2.0
    luminance_weight: float = 0.5
    threshold: float = 5.0
    grow_threshold: float = 2.5
    skin_mean_crcb: tuple[float, float] = (150.0, 108.0)
    skin_sd_crcb: tuple[float, float] = (12.0, 14.0)
    skin_floor: float = 0.3
    open_px: int = 3
    close_px: int = 7
    min_area_px: int = MIN_FINGER_AREA_PX
    max_background_frames: int = 16
    backgrounds: Mapping[str, BackgroundModel] | None = field(default=None, compare=False, repr=False)

    def fit(self, views: np.ndarray, view: str, frames: Sequence[int] | None = None) -> BackgroundSkinSegmenter:
        """Return a copy holding a background model for ``view``.

        Parameters
        ----------
        views : ``(N, H, W, 3)`` ``uint8``.
        view : the view name.
        frames : indices of frames known to show no finger; ``None`` chooses them
            (:func:`choose_background_frames`).
        """
        views = np.asarray(views)
        chosen = choose_background_frames(views, self.max_background_frames) if frames is None else frames
        model = fit_background(views[np.asarray(chosen, dtype=int)])
        return replace(self, backgrounds={**(self.backgrounds or {}), view: model})

    def score(self, frame: np.ndarray, model: BackgroundModel) -> np.ndarray:
        """Foreground score ``(H, W)`` float32 of one RGB frame against a background model."""
        lab = to_lab(frame)
        spread = np.maximum(model.sigma_lab, np.float32(self.sigma_floor_lab))
        z = (lab - model.median_lab) / spread
        z[..., 0] *= np.float32(self.luminance_weight)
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
            prior = mask_centroid(masks[i]) or prior
        return masks
