"""Snap a mask's boundary to the image: GrabCut (Rother et al., SIGGRAPH 2004) in a narrow band.

A segmenter that sees a downsized view (the U-Net's 128 px for a 256 px view) rounds the
finger's outline by a pixel or two, most at the tip, where the fit is most sensitive: on raw
synthetic sessions such masks moved the labels 2–3 mm although their IoU matched the
built-in segmenter's (``benchmarks/bench_raw.py``). The view itself has the boundary at full
resolution, so the mask is only the prior: pixels more than ``radius`` inside it are finger,
pixels more than ``radius`` outside are background, and GrabCut decides the band between by
colour models of the two (fitted on a crop around the mask) and a contrast-sensitive
smoothness term. The band bounds what it can change, so clutter far from the finger cannot
leak in.

It is biased inward by about a pixel: given the true mask, it drops 1.3–1.5 % of its pixels
on raw synthetic sessions (flat and desk scenes) and 2.6 % on :func:`autolabel.synth.make_session`'s
views, and adds almost none, because the rim of a finger is shaded darker and looks more
like the background than like the lit skin. On raw sessions the labels are still 2–4× closer
with it than without; on ``benchmarks/bench_segmenter.py``'s views the mask IoU is 0.01–0.02
lower with it.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["refine_boundary"]

# GrabCut seeds its colour models by k-means from OpenCV's thread-local RNG; reseeding before each
# call makes a frame's result independent of what was refined before it (and of the worker that runs it).
_SEED = 0x5EED


def refine_boundary(
    image: np.ndarray, mask: np.ndarray, radius: int = 3, iterations: int = 2, grow_only: bool = False,
) -> np.ndarray:
    """Move a mask's boundary, by at most ``radius`` px, onto the image's own edge.

    Parameters
    ----------
    image : ``(H, W, 3)`` ``uint8`` RGB view.
    mask : ``(H, W)`` bool prior mask.
    radius : half-width of the band GrabCut may relabel (px); 0 returns ``mask``.
    iterations : GrabCut iterations. Refining is two thirds of a learned segmenter's time (on
        ``bench_raw``'s 256 px views: network 6 ms a view, this 11–16 ms); 1 iteration halves
        it (top view 14.3 → 6.9 ms), but labelling seed 12's sessions (learned) with it
        accepted a label 6.2 mm off (flat-noisy left index; 404 accepted against 403, none off
        before) and seed 13's 344 against 347: not the default.
    grow_only : only add pixels (the union of ``mask`` and GrabCut's result), for a prior that
        misses the rim but does not overreach
        (:class:`~autolabel.segment.BackgroundSkinSegmenter`).

    Returns
    -------
    ``(H, W)`` bool: ``mask`` with its boundary band relabelled (a copy; ``mask`` unchanged where
    there is nothing to decide: empty, or no background left in its surroundings).
    """
    image, mask = np.asarray(image), np.asarray(mask, bool)
    if image.shape[:2] != mask.shape or image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8 matching the mask {mask.shape}, got "
                         f"{image.shape} {image.dtype}")
    if radius <= 0 or not mask.any():
        return mask.copy()
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    m8 = mask.astype(np.uint8)
    inner, outer = cv2.erode(m8, disk).astype(bool), cv2.dilate(m8, disk).astype(bool)
    # The colour models see the mask and a margin around it: the background next to the finger, not the whole view.
    ys, xs = np.nonzero(outer)
    pad = 4 * radius
    y0, y1 = max(ys.min() - pad, 0), min(ys.max() + pad + 1, mask.shape[0])
    x0, x1 = max(xs.min() - pad, 0), min(xs.max() + pad + 1, mask.shape[1])
    crop = np.s_[y0:y1, x0:x1]
    labels = np.full((y1 - y0, x1 - x0), cv2.GC_BGD, np.uint8)
    labels[outer[crop] & ~mask[crop]] = cv2.GC_PR_BGD
    labels[mask[crop] & ~inner[crop]] = cv2.GC_PR_FGD
    labels[inner[crop]] = cv2.GC_FGD
    if labels.min() != cv2.GC_BGD:  # no background in reach: nothing to contrast the finger with
        return mask.copy()
    bgr = np.ascontiguousarray(image[crop][..., ::-1])
    cv2.setRNGSeed(_SEED)
    cv2.grabCut(bgr, labels, (0, 0, 0, 0), np.zeros((1, 65)), np.zeros((1, 65)), iterations, cv2.GC_INIT_WITH_MASK)
    out = mask.copy()
    out[crop] = (labels == cv2.GC_FGD) | (labels == cv2.GC_PR_FGD)
    return out | mask if grow_only else out
