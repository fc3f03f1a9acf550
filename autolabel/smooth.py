"""Temporal smoothing of fitted poses, with the strength chosen from the data.

Per-frame fits of noisy masks scatter around the true motion: a segmenter that grows a
mask by a pixel in one view and shrinks it in the next frame moves a 35 px phalanx by a
millimetre or two in depth, independently frame to frame. At 30 fps a fingertip's path is
smooth, so a local polynomial fit over neighbouring frames (Savitzky–Golay, evaluated at
each frame) removes most of that scatter; on clean masks the same window only rounds off
the motion. The half-window is therefore chosen per track by Stein's unbiased risk
estimate (SURE) of the linear smoother, ``‖y − S y‖² + 2σ² tr S − nσ²``, with the noise
level σ estimated from fourth differences of the track, which a smooth motion barely has.
``half_window = 0`` (no smoothing) has risk ``nσ²``, so smoothing is only chosen where it
is expected to lower the error.

Only frames marked ``ok`` are used; gaps (rejected or missing frames) are bridged by
fitting on the actual frame offsets, and a frame with too few usable neighbours is left as
it was. Frames not ``ok`` are left as they were, or with ``fill`` given the value their
neighbours' polynomial predicts.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from .rasterizer import so3_exp, so3_log


@dataclass(frozen=True)
class SmoothSettings:
    """How fitted tracks are smoothed.

    Attributes
    ----------
    half_windows : candidate half-windows (frames each side); the one of least estimated
        risk is used. ``(0,)`` disables smoothing.
    order : degree of the local polynomial.
    sigma_factor : the noise level used is this multiple of :func:`noise_sigma`. Fits
        warm-started under a temporal prior err alike in consecutive frames, which
        hides part of the noise from differences (by ~20 % on noisy synthetic sessions).
    """

    half_windows: tuple[int, ...] = (0, 2, 3, 4, 5, 6)
    order: int = 2
    sigma_factor: float = 1.25


def _weights(offsets: np.ndarray, order: int) -> np.ndarray | None:
    """Weights ``w`` with ``Σ w_j y_j`` the value at offset 0 of the least-squares polynomial."""
    return _weights_of(tuple(int(o) for o in offsets), order)


@functools.lru_cache(maxsize=4096)
def _weights_of(offsets: tuple[int, ...], order: int) -> np.ndarray | None:
    # A track has few distinct neighbourhoods (whole windows, gaps, ends): each solved once.
    deg = min(order, len(offsets) - 2)
    if deg < 0:
        return None
    X = np.vander(np.asarray(offsets, np.float64), deg + 1, increasing=True)
    # First row of the pseudo-inverse: the fitted polynomial's constant term.
    w = np.linalg.pinv(X)[0]
    w.flags.writeable = False  # shared by every caller
    return w


def smoother_rows(
    ok: np.ndarray, half_window: int, order: int = 2, fill: bool = False
) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """Per frame ``i``: ``(neighbour indices, weights)`` of the local fit, or None to keep it.

    Neighbours are ``ok`` frames within ``half_window`` of ``i`` (``i`` among them when it is
    ``ok``). Rows are made for the ``ok`` frames, and with ``fill`` for the others too: their
    neighbours' local polynomial evaluated at them.
    """
    ok = np.asarray(ok, bool)
    n = len(ok)
    rows: list = [None] * n
    if half_window <= 0:
        return rows
    for i in range(n) if fill else np.flatnonzero(ok):
        lo, hi = max(0, i - half_window), min(n, i + half_window + 1)
        idx = lo + np.flatnonzero(ok[lo:hi])
        if len(idx) < order + 2:
            continue
        w = _weights(idx - i, order)
        if w is not None:
            rows[i] = (idx, w)
    return rows


def noise_sigma(values: np.ndarray, ok: np.ndarray) -> float:
    """Robust per-coordinate noise level of a track ``(N, D)``, from its 4th differences.

    For independent noise of variance σ², a 4th difference has variance 70σ²; a smooth
    motion contributes little. The root mean square rather than a median: segmentation
    noise is heavy-tailed (a mask grown by 2 px in one frame), and a median underestimated
    σ by ~20 % on noisy synthetic sessions, which chose too little smoothing.
    """
    y = np.asarray(values, np.float64)
    ok = np.asarray(ok, bool)
    d = []
    for i in range(len(y) - 4):
        if ok[i : i + 5].all():
            d.append(y[i] - 4 * y[i + 1] + 6 * y[i + 2] - 4 * y[i + 3] + y[i + 4])
    if not d:
        return float("nan")
    return float(np.sqrt(np.mean(np.square(d)) / 70.0))


def smoothing_risk(values: np.ndarray, ok: np.ndarray, half_window: int, sigma: float, order: int = 2) -> float:
    """SURE of smoothing ``values (N, D)`` at ``half_window``, per usable frame and coordinate."""
    y = np.asarray(values, np.float64)
    rows = smoother_rows(ok, half_window, order)
    used = np.flatnonzero(ok)
    if len(used) == 0:
        return float("nan")
    risk = 0.0
    for i in used:
        r = rows[i]
        if r is None:  # kept as is: residual 0, self-weight 1
            risk += y.shape[1] * sigma**2
            continue
        idx, w = r
        fit = w @ y[idx]
        self_w = w[np.flatnonzero(idx == i)[0]]
        risk += float(np.sum((y[i] - fit) ** 2)) + y.shape[1] * (2.0 * sigma**2 * self_w - sigma**2)
    return risk / (len(used) * y.shape[1])


def choose_half_window(values: np.ndarray, ok: np.ndarray, settings: SmoothSettings = SmoothSettings()) -> int:
    """Choose the candidate half-window of least estimated risk (0 where σ can't be estimated)."""
    sigma = settings.sigma_factor * noise_sigma(values, ok)
    if not np.isfinite(sigma):
        return 0
    risks = [smoothing_risk(values, ok, h, sigma, settings.order) for h in settings.half_windows]
    return int(settings.half_windows[int(np.nanargmin(risks))]) if np.any(np.isfinite(risks)) else 0


def smooth_track(
    values: np.ndarray, ok: np.ndarray, half_window: int, order: int = 2, fill: bool = False
) -> np.ndarray:
    """``values (N, D)`` with every ``ok`` frame replaced by its local polynomial fit.

    With ``fill``, frames not ``ok`` get the value their ``ok`` neighbours predict too
    (those without enough neighbours keep theirs).
    """
    y = np.asarray(values, np.float64)
    out = y.copy()
    for i, r in enumerate(smoother_rows(ok, half_window, order, fill)):
        if r is not None:
            out[i] = r[1] @ y[r[0]]
    return out


def noise_gain(ok: np.ndarray, half_window: int, order: int = 2, fill: bool = False) -> np.ndarray:
    """Compute ``Σ_j w_j²`` per frame ``(N,)``, the factor by which smoothing scales noise variance.

    It is the factor for independent noise, 1 where a frame is left as it was.
    ``σ · sqrt(noise_gain)`` is then a smoothed value's standard error per coordinate, for
    fits whose errors scatter independently with standard deviation ``σ``. ``fill`` as for
    :func:`smooth_track`.
    """
    out = np.ones(len(ok))
    for i, r in enumerate(smoother_rows(ok, half_window, order, fill)):
        if r is not None:
            out[i] = float(np.sum(r[1] ** 2))
    return out


_so3_log = jax.jit(so3_log)
_so3_exp = jax.jit(so3_exp)


def _batched(fn, x: np.ndarray) -> np.ndarray:
    """``fn`` of ``x (n, ...)`` with ``n`` padded to a power of two: a few compiled sizes, not one a call."""
    n = len(x)
    size = 1 << max(n - 1, 1).bit_length()
    padded = np.concatenate([x, np.repeat(x[-1:], size - n, axis=0)])
    return np.asarray(fn(jnp.asarray(padded, jnp.float32)), np.float64)[:n]


def smooth_rotations(
    rotations: np.ndarray, ok: np.ndarray, half_window: int, order: int = 2, fill: bool = False
) -> np.ndarray:
    """Rotations ``(N, 3, 3)`` smoothed in the tangent space of each frame's own rotation.

    ``fill`` as for :func:`smooth_track`.
    """
    R = np.asarray(rotations, np.float64)
    out = R.copy()
    rows = [(i, r) for i, r in enumerate(smoother_rows(ok, half_window, order, fill)) if r is not None]
    if not rows:
        return out
    # Every (frame, neighbour) relative rotation through one batched log, one batched exp.
    rel = np.concatenate([np.einsum("ji,njk->nik", R[i], R[idx]) for i, (idx, _) in rows])
    logs = _batched(_so3_log, rel)
    means, k = [], 0
    for _, (idx, w) in rows:
        means.append(w @ logs[k : k + len(idx)])
        k += len(idx)
    steps = _batched(_so3_exp, np.stack(means))
    for (i, _), step in zip(rows, steps, strict=True):
        out[i] = R[i] @ step
    return out


def trend_deviations(
    values: np.ndarray, ok: np.ndarray, half_window: int = 4, order: int = 2
) -> tuple[np.ndarray, np.ndarray]:
    """How far each ``ok`` frame of ``values (N, D)`` lies from its neighbours' local trend.

    Returns ``(residual, scale)``, both ``(N,)``. ``residual`` is the leave-one-out residual
    of the local polynomial fit, ``|y_i − ŷ_i| / (1 − w_ii)``: the distance from frame ``i``
    to the polynomial fitted to the other ``ok`` frames within ``half_window``. Fit noise of
    a frame shows up in full, a smooth motion hardly at all. ``scale`` is
    ``sqrt(1 + Σ_{j≠i} w_j² / (1 − w_ii)²)``, that residual's standard deviation for
    independent noise of unit variance: a one-sided trend at a track's end extrapolates,
    and scatters more, than one between neighbours. NaN where there are too few neighbours
    (and for frames not ``ok``).
    """
    y = np.asarray(values, np.float64)
    ok = np.asarray(ok, bool)
    residual = np.full(len(y), np.nan)
    scale = np.full(len(y), np.nan)
    for i, r in enumerate(smoother_rows(ok, half_window, order)):
        if r is None or len(r[0]) < order + 3:
            continue
        idx, w = r
        self_w = w[np.flatnonzero(idx == i)[0]]
        if self_w < 1.0 - 1e-9:
            residual[i] = float(np.linalg.norm(y[i] - w @ y[idx])) / (1.0 - self_w)
            scale[i] = np.sqrt(1.0 + (np.sum(w**2) - self_w**2) / (1.0 - self_w) ** 2)
    return residual, scale

