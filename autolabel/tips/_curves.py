"""2D geometry on one mask.

Cleaning, principal axes, polynomial curves and their crossings of the contour, chords
across the finger, and the disc cut. Pixel conventions are those of the :mod:`autolabel.tips`
docstring: the mask pixel ``[v, u]`` covers ``[u − ½, u + ½] × [v − ½, v + ½]``, and a point is
inside when the pixel it rounds to is set.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ._rules import direction_vector

__all__ = [
    "Curve", "chord_axis", "clean_mask", "curve_crossings", "disc_cut", "extreme_point", "fit_curve",
    "principal_axis", "without_broad_parts",
]


def clean_mask(
    mask: np.ndarray, max_hole_px: int = 200, warn_fraction: float = 0.2, hint_uv=None
) -> tuple[np.ndarray, tuple[str, ...]]:
    """One connected component of ``mask``, its small holes filled.

    Parameters
    ----------
    mask : (H, W) array, nonzero = finger.
    max_hole_px : holes (4-connected background regions that do not touch the image border)
        up to this area (px) are filled.
    warn_fraction : other components of at least this fraction of the kept one's area give a
        warning.
    hint_uv : optional ``(2,)`` px; the component holding it, else the one with the pixel
        nearest to it, is kept instead of the largest.

    Returns
    -------
    (cleaned (H, W) bool, warnings tuple[str, ...])

    Examples
    --------
    >>> m = np.zeros((20, 20), bool); m[2:10, 2:10] = True; m[5, 5] = False; m[15:17, 15:17] = True
    >>> int(clean_mask(m)[0].sum()), int(clean_mask(m, hint_uv=(16, 16))[0].sum())
    (64, 4)
    """
    m = np.ascontiguousarray(np.asarray(mask) != 0).astype(np.uint8)
    if not m.any():
        return np.zeros(m.shape, bool), ()
    _, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = int(np.argmax(areas)) + 1
    if hint_uv is not None and np.all(np.isfinite(np.asarray(hint_uv, float))):
        u, v = np.asarray(hint_uv, float)
        ys, xs = np.nonzero(labels)
        i = np.argmin((xs - u) ** 2 + (ys - v) ** 2)
        keep = int(labels[ys[i], xs[i]])
    kept_area = int(areas[keep - 1])
    others = [int(a) for j, a in enumerate(areas, start=1) if j != keep and a >= warn_fraction * kept_area]
    warnings = ()
    if others:
        warnings = (f"{len(others)} other large component(s) of {others} px besides the kept {kept_area} px",)
    out = labels == keep
    if max_hole_px > 0:
        h, w = out.shape
        nb, bl, bst, _ = cv2.connectedComponentsWithStats((~out).astype(np.uint8), connectivity=4)
        for j in range(1, nb):
            x, y, bw, bh, a = bst[j]
            if a <= max_hole_px and x > 0 and y > 0 and x + bw < w and y + bh < h:
                out[bl == j] = True
    return out, warnings


def principal_axis(mask: np.ndarray, direction=None) -> tuple[np.ndarray, np.ndarray]:
    """Centroid and principal direction of the mask's pixels (PCA of their ``(u, v)``).

    Parameters
    ----------
    mask : (H, W) array, nonzero = finger.
    direction : optional direction word (``"left"``, ``"down-right"``, ...) or ``(2,)``
        vector, e.g. the rule's ``TipSettings.direction(view, hand, digit)``; the returned
        direction is signed to point that way (non-negative dot product).

    Returns
    -------
    (centroid (2,) float64 px, direction (2,) float64 unit); NaNs for fewer than 2 pixels.

    Examples
    --------
    >>> m = np.zeros((9, 30), bool); m[3:6, 2:28] = True
    >>> c, d = principal_axis(m, "left"); c.tolist(), np.round(d, 6).tolist() == [-1.0, 0.0]
    ([14.5, 4.0], True)
    """
    vs, us = np.nonzero(np.asarray(mask))
    if len(us) < 2:
        return np.full(2, np.nan), np.full(2, np.nan)
    pts = np.stack([us, vs], axis=1).astype(float)
    c = pts.mean(0)
    w, vecs = np.linalg.eigh(np.cov((pts - c).T))
    d = vecs[:, np.argmax(w)]
    if direction is not None and d @ direction_vector(direction) < 0:
        d = -d
    return c, d / np.linalg.norm(d)


def _axis_toward(mask: np.ndarray, tip_uv: np.ndarray) -> np.ndarray:
    """Sign the principal direction ``(2,)`` of ``mask`` from its centroid toward ``tip_uv``."""
    c, a = principal_axis(mask)
    if np.all(np.isfinite(a)) and a @ (tip_uv - c) < 0:
        a = -a
    return a


def _chord_midpoints(mask: np.ndarray, tip_uv, axis_uv, s: np.ndarray, half_px: float, step_px: float = 0.5):
    """Measure the mask's chords across ``axis_uv`` at distances ``s`` behind the tip.

    Returns midpoints ``(k, 2)``, widths ``(k,)`` and stations ``(k,)``; chords whose point on
    the axis is outside the mask are skipped.
    """
    t, a = np.asarray(tip_uv, float), np.asarray(axis_uv, float)
    s = np.asarray(s, float)
    n = np.array([-a[1], a[0]])
    q = np.arange(-half_px, half_px + step_px / 2, step_px)
    k0 = int(np.argmin(np.abs(q)))
    c = t - s[:, None] * a  # (k, 2) the chords' points on the axis
    inside = _inside(mask, (c[:, None, :] + q[None, :, None] * n).reshape(-1, 2)).reshape(len(s), len(q))
    keep = inside[:, k0]
    # Each chord runs from the sample after the last outside one below k0 to the one before
    # the first outside one from k0 on (the ends of the samples where there is none).
    below = ~inside[:, k0 - 1::-1] if k0 > 0 else np.zeros((len(s), 0), bool)
    lo = np.where(below.any(1), k0 - below.argmax(1), 0)
    above = ~inside[:, k0:]
    hi = np.where(above.any(1), k0 + above.argmax(1) - 1, len(q) - 1)
    lo, hi = q[lo[keep]], q[hi[keep]]
    return c[keep] + 0.5 * (lo + hi)[:, None] * n, hi - lo, s[keep]


def chord_axis(
    mask: np.ndarray, tip_uv, axis_uv, theta_px: float, span=(0.2, 0.6), widen: float = 1.12, iters: int = 3,
) -> np.ndarray:
    """Image direction of the phalanx from the midpoints of chords across it near the tip.

    Unlike the principal axis of the disc cut, it is not pulled toward a middle phalanx that
    projects behind the distal one (the rear view of a finger reaching toward its camera).

    Parameters
    ----------
    mask : (H, W) bool, the whole (cleaned) finger.
    tip_uv : (2,) px, the tip.
    axis_uv : (2,) unit, the current direction, signed toward the tip.
    theta_px : the cut radius θ; chords are taken every pixel from ``span[0]·θ`` to
        ``span[1]·θ`` behind the tip, across the current direction.
    span : that range, as fractions of θ.
    widen : chords stop where the mask widens by more than this times its width over the
        first third of them (another segment beside the phalanx).
    iters : the line through the midpoints becomes the new direction this many times.

    Returns
    -------
    (2,) unit vector signed like ``axis_uv``; ``axis_uv`` itself when fewer than 4 chords are
    found or θ or ``axis_uv`` is not finite.
    """
    a = np.asarray(axis_uv, float)
    if not (np.all(np.isfinite(a)) and np.isfinite(theta_px) and theta_px > 0):
        return a
    for _ in range(iters):
        mids, widths, _ = _chord_midpoints(
            mask, tip_uv, a, np.arange(span[0] * theta_px, span[1] * theta_px, 1.0), theta_px)
        if len(mids) < 4:
            return a
        ref = np.median(widths[: max(3, len(widths) // 3)])
        wide = np.nonzero(widths > widen * ref)[0]
        k = max(int(wide[0]), 4) if len(wide) else len(mids)
        pts = mids[:k] - mids[:k].mean(0)
        d = np.linalg.svd(pts, full_matrices=False)[2][0]
        a = d if d @ a >= 0 else -d
    return a


@dataclass(frozen=True)
class Curve:
    """A polynomial curve ``p(s) = origin + s · axis + f(s) · normal`` in pixels.

    The paper's two curves are ``v = f(u)`` (``origin = 0``, ``axis = (1, 0)``,
    ``normal = (0, 1)``) and ``u = f(v)`` (``axis = (0, 1)``, ``normal = (1, 0)``); the local
    refits use a part's principal axis.

    Attributes
    ----------
    origin, axis, normal : ``(2,)`` each; ``axis`` and ``normal`` unit and perpendicular.
    coef : the polynomial's coefficients in ``(s − offset) / scale``, lowest order first.
    offset, scale : that normalisation of ``s``.
    lo, hi : the range of ``s`` that the fitted pixels span.
    """

    origin: np.ndarray
    axis: np.ndarray
    normal: np.ndarray
    coef: np.ndarray
    offset: float
    scale: float
    lo: float
    hi: float

    def __call__(self, s) -> np.ndarray:
        """Curve points ``(n, 2)`` ``(u, v)`` at the free coordinates ``s`` ``(n,)``."""
        s = np.asarray(s, float)
        x = (s - self.offset) / self.scale
        f = self.coef[-1] + 0.0 * x  # Horner, as numpy's polyval (without its per-call overhead)
        for c in self.coef[-2::-1]:
            f = c + f * x
        return self.origin + s[:, None] * self.axis + f[:, None] * self.normal

    @property
    def along(self) -> str:
        """``"u"`` for ``v = f(u)``, ``"v"`` for ``u = f(v)``, ``""`` for a rotated frame."""
        if np.array_equal(self.axis, [1.0, 0.0]) and np.array_equal(self.normal, [0.0, 1.0]):
            return "u"
        if np.array_equal(self.axis, [0.0, 1.0]) and np.array_equal(self.normal, [1.0, 0.0]):
            return "v"
        return ""


def _fit_points(pts: np.ndarray, degree: int, axis: np.ndarray, normal: np.ndarray, origin: np.ndarray) -> Curve:
    """Least-squares polynomial ``(pts − origin)·normal = f((pts − origin)·axis)`` of points ``(n ≥ 1, 2)``."""
    s = (pts - origin) @ axis
    f = (pts - origin) @ normal
    offset = 0.5 * (s.min() + s.max())
    scale = max(0.5 * float(np.ptp(s)), 1.0)
    deg = int(max(0, min(degree, len(np.unique(np.round(s, 6))) - 1)))
    coef = np.atleast_1d(np.polynomial.polynomial.polyfit((s - offset) / scale, f, deg))
    return Curve(origin, axis, normal, coef, float(offset), float(scale), float(s.min()), float(s.max()))


def fit_curve(mask: np.ndarray, degree: int = 2, along=None, origin=None) -> Curve | None:
    """Least-squares polynomial through the pixels of ``mask`` (paper 3.2.2).

    Parameters
    ----------
    mask : (H, W) bool.
    degree : polynomial degree (lowered when the pixels span fewer distinct free coordinates).
    along : ``"u"`` fits ``v = f(u)``, ``"v"`` fits ``u = f(v)``, a ``(2,)`` unit vector fits
        the offset across it as a function of the position along it (from ``origin``, default
        the pixels' centroid); None picks ``"u"`` when the mask's axis-aligned bounding box
        is wider than tall, else ``"v"``.
    origin : optional ``(2,)`` px, the origin of a curve along a vector.

    Returns
    -------
    :class:`Curve`, or None for an empty mask.

    Examples
    --------
    >>> m = np.zeros((30, 60), bool); m[10:15, 5:55] = True
    >>> c = fit_curve(m); c.along, np.round(c(np.array([5.0, 54.0])), 6).tolist()
    ('u', [[5.0, 12.0], [54.0, 12.0]])
    """
    vs, us = np.nonzero(mask)
    if len(us) == 0:
        return None
    pts = np.stack([us, vs], 1).astype(float)
    if along is None:
        along = "u" if np.ptp(us) > np.ptp(vs) else "v"
    if isinstance(along, str):
        if along not in ("u", "v"):
            raise ValueError(f"along must be 'u', 'v' or a vector, got {along!r}")
        axis = np.array([1.0, 0.0]) if along == "u" else np.array([0.0, 1.0])
        return _fit_points(pts, degree, axis, axis[::-1].copy(), np.zeros(2))
    axis = direction_vector(along)
    o = pts.mean(0) if origin is None else np.asarray(origin, float)
    return _fit_points(pts, degree, axis, np.array([-axis[1], axis[0]]), o)


_PARTS = np.arange(17) / 16.0  # one narrowing step of _transitions


def _inside(mask: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Whether each point ``(n, 2)`` rounds to a set pixel (outside the image: False)."""
    h, w = mask.shape
    iu, iv = np.rint(pts).astype(np.int64).T
    valid = (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
    return mask[np.where(valid, iv, 0), np.where(valid, iu, 0)] & valid


def _transitions(mask: np.ndarray, curve: Curve, s: np.ndarray, exits_only: bool = False) -> np.ndarray:
    """Where ``curve`` changes between inside and outside ``mask`` along the samples ``s`` ``(n,)``.

    Each change between two samples is narrowed down on the curve parameter to the first
    change among 16 equal parts, three times over (all changes at once: 3 calls where
    bisection takes 12), so a crossing lands on the pixel edge to ``step / 4096``.
    ``exits_only`` keeps the changes from inside to outside. Returns ``(k, 2)`` points in the
    order of ``s``.
    """
    inside = _inside(mask, curve(s))
    if exits_only:
        k = np.nonzero(inside[:-1] & ~inside[1:])[0]
    else:
        k = np.nonzero(inside[1:] != inside[:-1])[0]
    if len(k) == 0:
        return np.zeros((0, 2))
    a, b = s[k], s[k + 1]
    side_a = inside[k]
    rows = np.arange(len(k))
    for _ in range(3):
        grid = a[:, None] + (b - a)[:, None] * _PARTS  # (k, 17), both ends included
        changed = _inside(mask, curve(grid[:, 1:-1].ravel())).reshape(len(k), -1) != side_a[:, None]
        first = np.where(changed.any(1), changed.argmax(1), changed.shape[1])  # the part ending at the change
        a, b = grid[rows, first], grid[rows, first + 1]
    return curve(0.5 * (a + b))


def curve_crossings(mask: np.ndarray, curve: Curve, step_px: float = 0.25) -> np.ndarray:
    """Points where ``curve`` crosses the contour of ``mask``: ``(k, 2)`` ``(u, v)`` in curve order.

    The curve is sampled every ``step_px`` of its free coordinate, from one pixel before to
    one pixel after the fitted pixels' span, so both ends start outside. A point is inside
    when the pixel it rounds to is set (beyond the image: outside), so the contour is the
    pixels' outer edges; each change between samples is narrowed down onto that edge.

    Parameters
    ----------
    mask : (H, W) bool.
    curve : a :class:`Curve` fitted to it (:func:`fit_curve`).
    step_px : the sampling step.

    Returns
    -------
    (k, 2) float64 crossings, in the order of the curve's free coordinate.

    Examples
    --------
    >>> m = np.zeros((30, 60), bool); m[10:15, 5:55] = True
    >>> np.round(curve_crossings(m, fit_curve(m)), 2).tolist()
    [[4.5, 12.0], [54.5, 12.0]]
    """
    s = np.arange(curve.lo - 1.0, curve.hi + 1.0 + step_px / 2, step_px)
    return _transitions(mask, curve, s)


def disc_cut(mask: np.ndarray, tip_uv, theta_px: float) -> np.ndarray:
    """Keep the connected component of ``mask ∧ disc(tip_uv, θ)`` that touches the tip.

    Parameters
    ----------
    mask : (H, W) bool.
    tip_uv : (2,) px, a point on (or near) the mask.
    theta_px : disc radius (px); a pixel is in the disc when its centre is within θ.

    Returns
    -------
    (H, W) bool: the 8-connected component holding the pixel of ``mask ∧ disc`` nearest the
    tip (all False when the disc misses the mask).
    """
    h, w = mask.shape
    tu, tv = float(tip_uv[0]), float(tip_uv[1])
    r = float(theta_px)
    out = np.zeros((h, w), bool)
    u0, u1 = max(int(np.floor(tu - r)), 0), min(int(np.ceil(tu + r)) + 1, w)
    v0, v1 = max(int(np.floor(tv - r)), 0), min(int(np.ceil(tv + r)) + 1, h)
    if u0 >= u1 or v0 >= v1:
        return out
    gu, gv = np.meshgrid(np.arange(u0, u1), np.arange(v0, v1))
    cut = mask[v0:v1, u0:u1] & ((gu - tu) ** 2 + (gv - tv) ** 2 <= r * r)
    if not cut.any():
        return out
    n, labels = cv2.connectedComponents(cut.astype(np.uint8), connectivity=8)
    if n > 2:
        vs, us = np.nonzero(cut)
        i = np.argmin((us + u0 - tu) ** 2 + (vs + v0 - tv) ** 2)
        cut = labels == labels[vs[i], us[i]]
    out[v0:v1, u0:u1] = cut
    return out


def extreme_point(mask: np.ndarray, near_uv, direction, radius_px: float) -> np.ndarray:
    """Find the point of the mask's contour farthest along ``direction`` within ``radius_px`` of ``near_uv``.

    Pixels are squares, so the extreme is taken over their corners; corners within ½ px of
    the farthest one along ``direction`` are averaged (a pixel row across it gives its middle).

    Parameters
    ----------
    mask : (H, W) bool.
    near_uv : (2,) px, the centre of the search disc.
    direction : a direction word or ``(2,)`` vector (:func:`~autolabel.tips.direction_vector`).
    radius_px : the search disc's radius; pixels whose centre is within it count.

    Returns
    -------
    (2,) float64 px; ``near_uv`` when no pixel is that close.

    Examples
    --------
    >>> m = np.zeros((20, 20), bool); m[5:10, 4:12] = True
    >>> extreme_point(m, (8.0, 7.0), "right", 6.0).tolist()
    [11.5, 7.0]
    """
    d = direction_vector(direction)
    h, w = mask.shape
    c = np.asarray(near_uv, float)
    r = float(radius_px)
    u0, u1 = max(int(np.floor(c[0] - r)), 0), min(int(np.ceil(c[0] + r)) + 1, w)
    v0, v1 = max(int(np.floor(c[1] - r)), 0), min(int(np.ceil(c[1] + r)) + 1, h)
    if u0 >= u1 or v0 >= v1:
        return c
    vs, us = np.nonzero(mask[v0:v1, u0:u1])
    pts = np.stack([us + u0, vs + v0], 1).astype(float)
    pts = pts[np.sum((pts - c) ** 2, axis=1) <= r * r]
    if len(pts) == 0:
        return c
    corners = (pts[:, None, :] + 0.5 * np.array([[-1, -1], [-1, 1], [1, -1], [1, 1]])).reshape(-1, 2)
    along = corners @ d
    return corners[along >= along.max() - 0.5].mean(0)


def without_broad_parts(
    mask: np.ndarray, half_width_px: float, min_area_px: int, hint_uv=None
) -> tuple[np.ndarray, int]:
    """``mask`` without the parts wider than ``2 · half_width_px``: a palm or a fist beside a finger.

    The parts that a disc of radius ``half_width_px`` fits into (a morphological opening)
    are removed, and of what is left the component holding, or nearest, ``hint_uv`` is kept,
    else the largest. A finger is narrower than the disc everywhere, so a mask of a finger
    alone comes back whole. The opening is computed with two exact Euclidean distance
    transforms (erosion: pixels farther than the radius from the background; dilation: pixels
    within it of what is left), which costs the same at any radius, where a structuring
    element of a palm's size costs tens of milliseconds; the image border is not background.

    Parameters
    ----------
    mask : (H, W) bool.
    half_width_px : half the widest a finger can be here (px).
    min_area_px : what is left must keep a region at least this large; otherwise (a mask that
        is all broad, e.g. a finger seen end-on up close) the mask comes back whole.
    hint_uv : optional (2,) px.

    Returns
    -------
    (mask, removed) : the mask, and how many pixels were removed.

    Examples
    --------
    >>> m = np.zeros((60, 90), bool); m[24:32, 2:50] = True; m[10:50, 50:88] = True
    >>> out, removed = without_broad_parts(m, 8.0, 50)
    >>> bool(out[24:32, 2:40].all()), bool(out[20:40, 60:80].any()), removed > 1000
    (True, False, True)
    """
    r = float(half_width_px)
    if not (np.isfinite(r) and r >= 1.0):
        return mask, 0
    m = np.ascontiguousarray(mask, dtype=np.uint8)
    core = cv2.distanceTransform(m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) > r
    if not core.any():
        return mask, 0
    broad = cv2.distanceTransform((~core).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE) <= r
    narrow, _ = clean_mask(mask & ~broad, 0, 1.0, hint_uv)
    if narrow.sum() < min_area_px:
        return mask, 0
    return narrow, int(mask.sum() - narrow.sum())
