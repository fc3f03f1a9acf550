"""Corruptions that make a drawn mask look like a segmenter's output."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["MaskNoise", "corrupt_mask", "gross_failure"]


@dataclass(frozen=True)
class MaskNoise:
    """Corruptions that make a drawn mask look like a segmenter's output.

    Attributes
    ----------
    boundary_px : amplitude of a smooth random displacement of the boundary.
    grow_px : the mask is dilated (or eroded, if negative) by up to this many px.
    blobs : spurious blobs added away from the finger, per view.
    holes : small holes punched inside the finger, per view.
    failures : probability, per frame and view, of a gross segmentation failure at the
        distal phalanx (:func:`gross_failure`): the outliers that quality flags are for.
    """

    boundary_px: float = 1.5
    grow_px: int = 2
    blobs: int = 1
    holes: int = 1
    failures: float = 0.0


def corrupt_mask(mask: np.ndarray, noise: MaskNoise, rng) -> np.ndarray:
    """Apply :class:`MaskNoise` to a boolean mask."""
    h, w = mask.shape
    m = mask.astype(np.uint8) * 255
    if noise.boundary_px > 0:
        field = rng.normal(0, 1, (2, 8, 8)).astype(np.float32)
        dx = cv2.resize(field[0], (w, h), interpolation=cv2.INTER_CUBIC) * noise.boundary_px
        dy = cv2.resize(field[1], (w, h), interpolation=cv2.INTER_CUBIC) * noise.boundary_px
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        m = cv2.remap(m, gx + dx, gy + dy, cv2.INTER_LINEAR)
    g = int(rng.integers(-noise.grow_px, noise.grow_px + 1)) if noise.grow_px else 0
    if g:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * abs(g) + 1, 2 * abs(g) + 1))
        m = cv2.dilate(m, k) if g > 0 else cv2.erode(m, k)
    m = m > 127
    ys, xs = np.nonzero(m)
    for _ in range(noise.holes if len(xs) else 0):
        i = rng.integers(len(xs))
        cv2.circle(m.view(np.uint8), (int(xs[i]), int(ys[i])), int(rng.integers(1, 3)), 0, -1)
    for _ in range(noise.blobs):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        if len(xs) and np.hypot(xs.mean() - c[0], ys.mean() - c[1]) < 40:
            continue  # keep blobs apart from the finger, as a segmenter's false positives are
        axes = (int(rng.integers(2, 6)), int(rng.integers(2, 5)))
        cv2.ellipse(m.view(np.uint8), c, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    return m


def gross_failure(mask: np.ndarray, distal: np.ndarray, rng) -> np.ndarray:
    """Spoil the distal phalanx of ``mask``, as a segmenter's gross failure does.

    Either a bite is taken out of the distal phalanx ``distal`` (glare, a shadow) or a disc
    of false skin is merged onto it (a neighbouring finger), each of about its size.
    """
    ys, xs = np.nonzero(distal)
    if not len(xs):
        return mask
    r = int(round(rng.uniform(0.6, 1.0) * np.sqrt(len(xs) / np.pi)))
    m = mask.astype(np.uint8)
    if rng.random() < 0.5:
        i = rng.integers(len(xs))
        cv2.circle(m, (int(xs[i]), int(ys[i])), r, 0, -1)
    else:
        edge = distal & ~cv2.erode(distal.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        ey, ex = np.nonzero(edge)
        i = rng.integers(len(ex))
        out = np.array([ex[i] - xs.mean(), ey[i] - ys.mean()])
        c = np.array([ex[i], ey[i]]) + out / max(np.linalg.norm(out), 1e-9) * 0.7 * r
        cv2.circle(m, (int(c[0]), int(c[1])), r, 1, -1)
    return m.astype(bool)
