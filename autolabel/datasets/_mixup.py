"""Mixup of two single-finger samples into one two-finger sample (paper section 3.4.1).

A source sample is paired with a complementary one — a finger of the *other* hand — and
the two are blended, ``I_aug = γ I_src + (1 − γ) I_tar`` with ``γ ~ U(0.3, 0.7)`` (Eq. 8);
the mask of the blend is the Boolean OR of the two masks, and the labels of both fingers
are kept.

Input sample (one row of :func:`iter_batches` ``with_images=True`` or of the npz export,
``{k: v[i] for k, v in batch.items()}``)::

    images       (2, H, W, 3)  [view (rear, top)], any numeric dtype
    masks        (2, H, W)     nonzero = finger
    label        str           "no_finger" | "thumb" | "index"  (or ``class`` int)
    hand         str           "left" | "right"
    rotation (3, 3), translation (3,), tip (3,), tip_2d (2, 2)   NaN when no finger

Mixed sample: poses sit in one slot per hand (:data:`HANDS` order, left then right); a pair
is always of two hands, so a slot never holds two fingers::

    images       (2, H, W, 3) float32   γ a + (1 − γ) b, in the inputs' value range
    masks        (2, H, W)    bool      a | b
    gamma        float
    class        (3,) float32           multi-hot over CLASS_NAMES (no_finger, thumb, index);
                                        no_finger is 1 only if neither sample shows a finger
    present      (2,) bool              [hand] a finger of that hand is in the blend
    digit        (2,) unicode           [hand] its digit, "" when absent
    rotation (2, 3, 3), translation (2, 3), tip (2, 3), tip_2d (2, 2, 2)   [hand, ...]; NaN absent
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from ._schema import CLASS_NAMES, DIGITS, HANDS, NO_FINGER

_POSE_SHAPES = {"rotation": (3, 3), "translation": (3,), "tip": (3,), "tip_2d": (2, 2)}


def _label(sample: Mapping[str, Any]) -> str:
    if "label" in sample:
        return str(sample["label"])
    return CLASS_NAMES[int(sample["class"])]


def mixup(
    sample_a: Mapping[str, Any],
    sample_b: Mapping[str, Any],
    rng: np.random.Generator,
    gamma_range: tuple[float, float] = (0.3, 0.7),
) -> dict[str, Any]:
    """Blend two samples and merge their labels (layouts in the module docstring).

    Parameters
    ----------
    sample_a, sample_b : the source and its complementary sample (e.g. chosen by
        :func:`mixup_pairs`).
    rng : draws ``γ ~ U(gamma_range)``.
    gamma_range : bounds of the weight of ``sample_a``; the paper uses ``(0.3, 0.7)``.

    Returns
    -------
    dict
        The mixed sample.

    Raises
    ------
    ValueError
        Both samples show a finger of the same hand (not complementary), or their images
        differ in shape.
    """
    image_a, image_b = np.asarray(sample_a["images"]), np.asarray(sample_b["images"])
    if image_a.shape != image_b.shape:
        raise ValueError(f"mixup: image shapes differ, {image_a.shape} vs {image_b.shape}")
    lo, hi = gamma_range
    if not 0.0 <= lo <= hi <= 1.0:
        raise ValueError(f"mixup: gamma_range must satisfy 0 <= lo <= hi <= 1, got {gamma_range}")
    gamma = float(rng.uniform(lo, hi))
    images = gamma * image_a.astype(np.float32) + (1.0 - gamma) * image_b.astype(np.float32)
    masks = (np.asarray(sample_a["masks"]) != 0) | (np.asarray(sample_b["masks"]) != 0)

    out: dict[str, Any] = {
        "images": images.astype(np.float32),
        "masks": masks,
        "gamma": gamma,
        "class": np.zeros(len(CLASS_NAMES), np.float32),
        "present": np.zeros(len(HANDS), bool),
        "digit": np.array([""] * len(HANDS), dtype=f"<U{max(map(len, DIGITS))}"),
    }
    for name, shape in _POSE_SHAPES.items():
        out[name] = np.full((len(HANDS), *shape), np.nan, np.float32)
    for sample in (sample_a, sample_b):
        label = _label(sample)
        if label == NO_FINGER:
            continue
        slot = HANDS.index(str(sample["hand"]))
        if out["present"][slot]:
            raise ValueError(f"mixup: both samples show a finger of the {HANDS[slot]} hand; pair other hands")
        out["present"][slot] = True
        out["digit"][slot] = label
        out["class"][CLASS_NAMES.index(label)] = 1.0
        for name, shape in _POSE_SHAPES.items():
            out[name][slot] = np.asarray(sample[name], np.float32).reshape(shape)
    if not out["present"].any():
        out["class"][CLASS_NAMES.index(NO_FINGER)] = 1.0
    return out


def mixup_pairs(
    labels: Mapping[str, np.ndarray],
    rng: np.random.Generator,
    same_digit: bool = False,
) -> np.ndarray:
    """For each source row, a random complementary row to blend it with.

    A finger source pairs with a finger of the other hand — by default the other digit too
    (a thumb with an index finger), with ``same_digit=True`` either digit, as the paper's
    "a thumb or index finger from the other hand" also allows two thumbs. A no-finger source
    pairs with any finger row. Rows with ``accepted`` false (when that key is given) take
    no part: they get no partner and are never chosen as one.

    Parameters
    ----------
    labels : ``label`` (N,) str (or ``class`` (N,) int), ``hand`` (N,) str, optionally
        ``accepted`` (N,) bool — e.g. the output of :func:`load`.
    rng : draws the partners.
    same_digit : allow a partner of the same digit (still of the other hand).

    Returns
    -------
    numpy.ndarray
        ``(N,)`` int64 partner row per source; ``-1`` where no complementary row exists
        (or the source is not accepted).

    Examples
    --------
    >>> labels = load("out/DATASET.parquet", accepted_only=True)
    >>> partner = mixup_pairs(labels, np.random.default_rng(0))
    """
    if "label" in labels:
        names = np.asarray(labels["label"], dtype=str)
    else:
        names = np.asarray(CLASS_NAMES, dtype=str)[np.asarray(labels["class"], np.int64)]
    hands = np.asarray(labels["hand"], dtype=str)
    n = len(names)
    usable = np.asarray(labels["accepted"], bool) if "accepted" in labels else np.ones(n, bool)
    is_finger = names != NO_FINGER
    partner = np.full(n, -1, np.int64)
    # Sources with the same (hand, label) share one candidate pool: draw for them at once.
    for hand in np.unique(hands):
        for label in np.unique(names):
            sources = np.flatnonzero((hands == hand) & (names == label) & usable)
            if label == NO_FINGER:
                ok = is_finger
            else:
                ok = is_finger & (hands != hand)
                if not same_digit:
                    ok &= names != label
            pool = np.flatnonzero(ok & usable)
            if len(sources) and len(pool):
                partner[sources] = pool[rng.integers(0, len(pool), size=len(sources))]
    return partner
