"""2D fingertip detection and distal-phalanx refinement on a segmentation mask (paper 3.2.2).

The paper's heuristic, per view, and what we add to it:

1. **Clean** the mask: keep one 8-connected component (the largest, or the one holding or
   nearest a hint) and fill its small holes. Other large components become a warning.
2. **Fit** a polynomial curve to the mask pixels by least squares. Two curves are possible,
   ``v = f(u)`` and ``u = f(v)``; the one along the finger is chosen by the aspect ratio of
   the bounding box of the mask's contour: wider than tall gives ``v = f(u)``, else
   ``u = f(v)``. The box is the axis-aligned one (``cv2.boundingRect`` of the contour, which
   is the mask's pixel extent), not ``cv2.minAreaRect``: the two curves are functions of the
   image axes, so the question is which image axis the finger spans more of.
3. **Intersect** the curve with the contour: the curve is sampled densely over the box and
   every point where it enters or leaves the mask is a candidate (at least two are needed).
4. **Pick** the tip among the candidates by a per-(view, hand, digit) direction rule: the
   extreme candidate toward ``"left"``, ``"right"``, ``"up"`` (smaller ``v``), ``"down"`` or a
   diagonal such as ``"down-right"``. Candidates on the image border (where the finger enters
   the view) are passed over while others remain.
5. **Refit** (ours; ``TipSettings.local_refits``, 0 gives the paper's single fit). The curve of
   step 2 follows the whole finger, and where the distal phalanx bends away from the proximal
   segments it leaves the contour off the tip (by a median 12 px in the synthetic rear view
   of a left thumb, 5–8 px in the thumbs' other views). So the fit is repeated on the part
   that the cut of step 6 keeps, the distal phalanx: the same polynomial regression, written
   in the frame of that part's principal axis (an axis-aligned regression of a short, fat
   blob is biased toward the horizontal or vertical), signed away from the *stump* where the
   disc cuts the finger. The tip moves to the curve's exit from the mask; this repeats until
   it moves less than ¼ px.
6. **Cut** the mask by a disc of radius θ around the tip and keep the connected component of
   ``mask ∧ disc`` that touches the tip: the distal phalanx (paper Fig. 3b). θ is per view; by
   default it is the image length of the phalanx at the tip's depth (:func:`default_theta`),
   with the depth from the two views' tips triangulated (:func:`detect_tips`) or, from one
   view, a typical one.

7. **Vertex** (ours, two views; :func:`correct_vertices`, ``TipSettings.vertex_min_px``). Steps
   1–6 find a point of the *contour*. The mesh's tip vertex (DESIGN.md: the point of the distal
   phalanx farthest along its axis) projects onto the contour only when the phalanx is seen
   side-on; when its axis points toward the camera the vertex projects inside the silhouette,
   by about r·(1 − sin α)·f/Z for a tip cap of radius r whose axis makes an angle α with the
   line of sight (5–7 px for the synthetic right thumb in the rear view, which reaches toward
   that camera; ≤ 2 px elsewhere). :func:`detect_tips` therefore takes the phalanx's 3D axis
   from the two views' image directions, moves the tips of the views where the vertex is
   predicted ≥ ``vertex_min_px`` inside by that offset, triangulates again and uses the
   projection of that point (on both views' rays) as those views' tip, cutting again around
   it with a radius that reaches the projected DIP end (smaller than θ when foreshortened).
   In the rear view the middle phalanx projects right behind the distal one, so the disc's
   principal axis is pulled toward it; the direction there is read from chord midpoints near
   the tip instead (:func:`chord_axis`, ``TipSettings.chord_axis_views``).

Coordinates follow DESIGN.md: ``(u, v) = (column, row)`` in pixels, pixel centres at integers,
so the mask pixel ``[v, u]`` covers ``[u − ½, u + ½] × [v − ½, v + ½]`` and a contour point lies
on those pixel edges. Nothing here raises on a bad mask: a failure is a :class:`TipResult` with
a ``reason``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np

#: Unit ``(u, v)`` vectors of the direction words (image ``v`` grows downward).
DIRECTION_UV: dict[str, tuple[float, float]] = {
    "left": (-1.0, 0.0),
    "right": (1.0, 0.0),
    "up": (0.0, -1.0),
    "down": (0.0, 1.0),
}

#: The direction rule for the paper's rig (and :func:`autolabel.synth.paper_rig`). ``"*"``
#: matches any hand or digit. The paper: "for the rear view, if the digit is the left thumb,
#: we pick the leftmost intersection point. For the top view, we choose the top point". In
#: the rear view a fingertip is also the finger's lowest point (it comes down to the screen),
#: and the diagonals were measured to be safer on 720 synthetic frames per combination
#: (10 seeds × tap, hover, drag; the candidate picked vs. the one nearest the true tip):
#: left thumb "left" 97.4 % right, "down-left" 99.9 %; right thumb "right" 78.1 % (the rear
#: camera sits 20 mm left of the centre line and the right thumb reaches toward it, so it runs
#: down the image), "down-right" 99.7 %; index "down" ≥ 99.9 %.
DEFAULT_DIRECTIONS: tuple[tuple[tuple[str, str, str], str], ...] = (
    (("rear", "left", "thumb"), "down-left"),
    (("rear", "right", "thumb"), "down-right"),
    (("rear", "*", "index"), "down"),
    (("top", "*", "*"), "up"),
)

#: Height (mm) above the screen at which a fingertip is assumed to be for a depth from one view.
SCREEN_REF_Z_MM = 10.0
#: The middle of the screen in the phone frame (mm): x = 0, y = −(9.5 + 125 / 2).
SCREEN_CENTRE_MM = (0.0, -72.0)
#: θ = factor · (image length of the phalanx). The built-in meshes reach √(L² + w²) ≈ 1.08 L
#: from the tip to the rim of their DIP end (L the length, w the half width).
THETA_FACTOR = 1.1


def _pairs(value: Any, what: str) -> tuple:
    """A mapping or an iterable of ``(key, value)`` pairs as a hashable tuple of pairs."""
    items = value.items() if isinstance(value, Mapping) else value
    out = []
    for item in items:
        try:
            key, val = item
        except (TypeError, ValueError):
            raise ValueError(f"{what}: expected (key, value) pairs, got {item!r}") from None
        key = tuple(key) if isinstance(key, (list, tuple)) else key
        val = tuple(val) if isinstance(val, (list, np.ndarray)) else val
        out.append((key, val))
    return tuple(out)


def direction_vector(direction) -> np.ndarray:
    """Unit ``(u, v)`` vector of a direction word or of a ``(2,)`` vector.

    Words are ``left``, ``right``, ``up``, ``down``, or two of them joined by ``-`` for the
    diagonal between them (``"down-right"``). Raises ValueError for anything else.

    Examples
    --------
    >>> direction_vector("down-right").round(4).tolist()
    [0.7071, 0.7071]
    """
    if isinstance(direction, str):
        words = direction.split("-")
        if not 1 <= len(words) <= 2 or any(w not in DIRECTION_UV for w in words):
            raise ValueError(f"bad direction {direction!r}: use left/right/up/down or two joined by '-'")
        d = np.sum([DIRECTION_UV[w] for w in words], axis=0)
    else:
        d = np.asarray(direction, float).reshape(2)
    n = float(np.linalg.norm(d))
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"bad direction {direction!r}: zero or not finite")
    return d / n


@dataclass(frozen=True)
class TipSettings:
    """Settings of :func:`detect_tip`.

    Attributes:
        directions: the direction rule: ``((view, hand, digit), direction)`` pairs or a mapping
            of the same; ``direction`` as :func:`direction_vector` takes it; ``hand`` and
            ``digit`` may be ``"*"``. The most specific match wins. Default
            :data:`DEFAULT_DIRECTIONS`.
        degree: degree of the fitted polynomial (the paper's regression curve), for the fit on
            the whole mask and for the local refits. 2 follows a flexed finger's bend.
        theta_px: a fixed cut radius θ per view, ``(view, px)`` pairs or a mapping. A view not
            listed takes θ from the ``theta_px`` argument of :func:`detect_tip`, else
            ``theta_fallback_px``.
        theta_fallback_px: θ when nothing else gives one: 1.1 times the image length of a
            22 mm phalanx over the screen centre in the synthetic rig is 42 px in the rear view
            (170 px focal length, 98 mm depth) and 37 px in the top view (250 px, 162 mm).
        min_area_px: masks smaller than this after cleaning are rejected ("mask too small").
        max_hole_px: holes up to this area inside the kept component are filled.
        warn_fraction: other components of at least this fraction of the kept one's area are
            reported in ``TipResult.warnings``.
        sample_step_px: step along a curve's free coordinate when looking for its crossings
            of the contour (each one found is then bisected onto the pixel edge).
        local_refits: at most this many refits on the distal part (module docstring, step 5);
            0 is the paper's heuristic alone.
        border_px: candidates within this distance of the image border are passed over while
            others remain.
        vertex_min_px: the two-view vertex correction (module docstring, step 7) moves a view's
            tip only where the phalanx's tip vertex is predicted to lie at least this far
            inside the silhouette; None turns the correction off. 4 px, measured through the
            fit (``benchmarks/bench_fit.py``, seed 0): it took the right thumb from 2.55 to
            1.56 mm median; at 1.5 px it also corrected the index fingers' rear views, whose
            fits got worse (right index 0.22 → 0.49 mm), mostly by the smaller cut radius.
        tip_radius_factor: radius of the sphere that models the tip cap, over the phalanx
            length (the built-in meshes: a 9 × 8.5 × 6–7.6 mm cap on a 23.5 mm thumb,
            7.5 × 7.2 × 5–6.4 mm on a 19.5 mm index; 0.34 fitted the synthetic views).
        rim_radius_factor: radius of the phalanx's DIP end over its length (the built-in
            meshes: half widths 9.5 and 8 mm), for the cut radius of a corrected view.
        chord_axis_views: views whose phalanx direction, for the 3D axis of the correction, is
            measured from chord midpoints near the tip (:func:`chord_axis`) rather than from
            the cut part's principal axis: in the rear view a finger reaching toward the
            camera puts its middle phalanx right behind the distal one, inside the disc.
        min_plane_angle_deg: the 3D axis is the intersection of the two views' planes through
            the tip and its image direction; planes closer than this angle give no correction.
        rim_margin: a corrected view's cut radius is this times the farthest projected point
            of the DIP end's rim from its tip (:func:`rim_theta`).
    """

    directions: Any = DEFAULT_DIRECTIONS
    degree: int = 2
    theta_px: Any = ()
    theta_fallback_px: float = 42.0
    min_area_px: int = 30
    max_hole_px: int = 200
    warn_fraction: float = 0.2
    sample_step_px: float = 0.25
    local_refits: int = 8
    border_px: float = 1.0
    vertex_min_px: float | None = 4.0
    tip_radius_factor: float = 0.34
    rim_radius_factor: float = 0.41
    chord_axis_views: tuple[str, ...] = ("rear",)
    min_plane_angle_deg: float = 15.0
    rim_margin: float = 1.05

    def __post_init__(self):
        dirs = _pairs(self.directions, "directions")
        for key, d in dirs:
            if not (isinstance(key, tuple) and len(key) == 3):
                raise ValueError(f"directions: key must be (view, hand, digit), got {key!r}")
            direction_vector(d)
        object.__setattr__(self, "directions", dirs)
        thetas = _pairs(self.theta_px, "theta_px")
        for view, px in thetas:
            if px is not None and not (np.isfinite(float(px)) and float(px) > 0):
                raise ValueError(f"theta_px[{view!r}] must be positive, got {px!r}")
        object.__setattr__(self, "theta_px", tuple((v, None if p is None else float(p)) for v, p in thetas))
        if int(self.degree) < 1:
            raise ValueError(f"degree must be >= 1, got {self.degree}")
        if not self.sample_step_px > 0:
            raise ValueError(f"sample_step_px must be positive, got {self.sample_step_px}")
        if not self.theta_fallback_px > 0:
            raise ValueError(f"theta_fallback_px must be positive, got {self.theta_fallback_px}")
        if self.vertex_min_px is not None and not self.vertex_min_px >= 0:
            raise ValueError(f"vertex_min_px must be >= 0 or None, got {self.vertex_min_px}")
        if not (self.tip_radius_factor > 0 and self.rim_radius_factor > 0):
            raise ValueError("tip_radius_factor and rim_radius_factor must be positive")
        views = (self.chord_axis_views,) if isinstance(self.chord_axis_views, str) else self.chord_axis_views
        object.__setattr__(self, "chord_axis_views", tuple(views))

    def direction(self, view: str, hand: str, digit: str):
        """The tip direction for ``(view, hand, digit)``, or None if the rule has no entry."""
        best, score = None, -1
        for (kv, kh, kd), d in self.directions:
            if kv != view or kh not in (hand, "*") or kd not in (digit, "*"):
                continue
            s = (kh != "*") + (kd != "*")
            if s > score:
                best, score = d, s
        return best

    def theta_for(self, view: str) -> float | None:
        """θ fixed for ``view`` by these settings, or None."""
        for v, px in self.theta_px:
            if v == view:
                return px
        return None


@dataclass(frozen=True, eq=False)
class TipResult:
    """What :func:`detect_tip` found on one mask.

    Attributes:
        tip_uv: ``(2,)`` float64 fingertip ``(u, v)`` on the contour (px), or None on failure;
            inside the contour where :func:`correct_vertices` moved it onto the projected vertex.
        refined: ``(H, W)`` bool, the distal phalanx: the cleaned mask cut by the disc of
            radius ``theta_px`` around the tip; all False on failure.
        theta_px: the cut radius used (px); NaN when no cut was made.
        reason: ``""`` when a tip was found, else why not: ``"no finger"``, ``"mask too small
            (...)"``, ``"tip not found"``, ``"no direction rule for ..."``, ``"bad mask ..."``,
            ``"bad theta ..."``.
        warnings: notes that do not stop the detection (other large components, fallbacks).
        axis_uv: ``(2,)`` unit principal direction of ``refined``, signed from its centroid
            toward the tip (the distal phalanx's image direction, for a fitter's start); NaN
            on failure.
        candidates: ``(k, 2)`` crossings of the last fitted curve with the contour (px).
        mask: ``(H, W)`` bool, the cleaned mask the curves were fitted to (None if none).
        on_vertex: True where :func:`correct_vertices` put the tip on the projected vertex
            (then it is not a contour point, and carries no foreshortening bias).
    """

    tip_uv: np.ndarray | None
    refined: np.ndarray = field(repr=False)
    theta_px: float = float("nan")
    reason: str = ""
    warnings: tuple[str, ...] = ()
    axis_uv: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))
    candidates: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    mask: np.ndarray | None = field(default=None, repr=False)
    on_vertex: bool = False

    @property
    def ok(self) -> bool:
        """True when a tip was found."""
        return self.tip_uv is not None and not self.reason

    @property
    def refined_mask(self) -> np.ndarray:
        """``refined`` under the name docs/CONTRACTS.md uses."""
        return self.refined


# ----------------------------------------------------------------------------- cleaning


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


# ----------------------------------------------------------------------------- curves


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


def _chord_midpoints(mask: np.ndarray, tip_uv, axis_uv, s: np.ndarray, half_px: float, step_px: float = 0.5):
    """Midpoints ``(k, 2)``, widths ``(k,)`` and stations ``(k,)`` of the mask's chords across
    ``axis_uv`` at distances ``s`` behind the tip (chords whose axis point is outside are skipped)."""
    t, a = np.asarray(tip_uv, float), np.asarray(axis_uv, float)
    n = np.array([-a[1], a[0]])
    q = np.arange(-half_px, half_px + step_px / 2, step_px)
    k0 = int(np.argmin(np.abs(q)))
    mids, widths, kept = [], [], []
    for si in s:
        c = t - si * a
        inside = _inside(mask, c + q[:, None] * n)
        if not inside[k0]:
            continue
        out_lo = np.nonzero(~inside[:k0])[0]
        out_hi = np.nonzero(~inside[k0:])[0]
        lo = q[out_lo[-1] + 1] if len(out_lo) else q[0]
        hi = q[k0 + out_hi[0] - 1] if len(out_hi) else q[-1]
        mids.append(c + 0.5 * (lo + hi) * n)
        widths.append(hi - lo)
        kept.append(si)
    return np.reshape(mids, (-1, 2)), np.asarray(widths), np.asarray(kept)


def chord_axis(
    mask: np.ndarray, tip_uv, axis_uv, theta_px: float, span=(0.2, 0.6), widen: float = 1.12, iters: int = 3,
) -> np.ndarray:
    """Image direction of the phalanx from the midpoints of chords across it near the tip.

    Chords are taken across the current direction every pixel from ``span[0]·θ`` to
    ``span[1]·θ`` behind the tip, and stop where the mask widens by more than ``widen`` times
    its width over the first third of them (another segment beside the phalanx); the line
    through their midpoints is the new direction, ``iters`` times. Unlike the principal axis
    of the disc cut, it is not pulled toward a middle phalanx that projects behind the distal
    one. Returns a ``(2,)`` unit vector signed like ``axis_uv`` (``axis_uv`` itself when fewer
    than 4 chords are found).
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
    refits use a part's principal axis. ``coef`` are the polynomial's coefficients in
    ``(s − offset) / scale``, lowest order first; ``[lo, hi]`` is the range of ``s`` the fitted
    pixels span.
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
        f = np.polynomial.polynomial.polyval((s - self.offset) / self.scale, self.coef)
        return self.origin + s[:, None] * self.axis + f[:, None] * self.normal

    @property
    def along(self) -> str:
        """``"u"`` for ``v = f(u)``, ``"v"`` for ``u = f(v)``, ``""`` for a rotated frame."""
        if np.array_equal(self.axis, [1.0, 0.0]) and np.array_equal(self.normal, [0.0, 1.0]):
            return "u"
        if np.array_equal(self.axis, [0.0, 1.0]) and np.array_equal(self.normal, [1.0, 0.0]):
            return "v"
        return ""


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
        normal = axis[::-1].copy()
        o = np.zeros(2)
    else:
        axis = direction_vector(along)
        normal = np.array([-axis[1], axis[0]])
        o = pts.mean(0) if origin is None else np.asarray(origin, float)
    s = (pts - o) @ axis
    f = (pts - o) @ normal
    offset = 0.5 * (s.min() + s.max())
    scale = max(0.5 * float(np.ptp(s)), 1.0)
    deg = int(max(0, min(degree, len(np.unique(np.round(s, 6))) - 1)))
    coef = np.atleast_1d(np.polynomial.polynomial.polyfit((s - offset) / scale, f, deg))
    return Curve(o, axis, normal, coef, float(offset), float(scale), float(s.min()), float(s.max()))


def _inside(mask: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Whether each point ``(n, 2)`` rounds to a set pixel (outside the image: False)."""
    h, w = mask.shape
    iu, iv = np.round(pts[:, 0]).astype(np.int64), np.round(pts[:, 1]).astype(np.int64)
    valid = (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
    out = np.zeros(len(pts), bool)
    out[valid] = mask[iv[valid], iu[valid]]
    return out


def _transitions(mask: np.ndarray, curve: "Curve", s: np.ndarray, exits_only: bool = False) -> np.ndarray:
    """Where ``curve`` changes between inside and outside ``mask`` along the samples ``s``.

    Each change between two samples is bisected (12 halvings) on the curve parameter, so a
    crossing lands on the pixel edge to ``step / 4096``. Returns ``(k, 2)`` points.
    """
    inside = _inside(mask, curve(s))
    if exits_only:
        k = np.nonzero(inside[:-1] & ~inside[1:])[0]
    else:
        k = np.nonzero(inside[1:] != inside[:-1])[0]
    if len(k) == 0:
        return np.zeros((0, 2))
    a, b = s[k].copy(), s[k + 1].copy()
    side_a = inside[k]
    for _ in range(12):
        mid = 0.5 * (a + b)
        same = _inside(mask, curve(mid)) == side_a
        a = np.where(same, mid, a)
        b = np.where(same, b, mid)
    return curve(0.5 * (a + b))


def curve_crossings(mask: np.ndarray, curve: Curve, step_px: float = 0.25) -> np.ndarray:
    """Points where ``curve`` crosses the contour of ``mask``: ``(k, 2)`` ``(u, v)`` in curve order.

    The curve is sampled every ``step_px`` of its free coordinate, from one pixel before to
    one pixel after the fitted pixels' span, so both ends start outside. A point is inside
    when the pixel it rounds to is set (beyond the image: outside), so the contour is the
    pixels' outer edges; each change between samples is bisected onto that edge.

    Examples
    --------
    >>> m = np.zeros((30, 60), bool); m[10:15, 5:55] = True
    >>> np.round(curve_crossings(m, fit_curve(m)), 2).tolist()
    [[4.5, 12.0], [54.5, 12.0]]
    """
    s = np.arange(curve.lo - 1.0, curve.hi + 1.0 + step_px / 2, step_px)
    return _transitions(mask, curve, s)


def disc_cut(mask: np.ndarray, tip_uv, theta_px: float) -> np.ndarray:
    """The connected component of ``mask ∧ disc(tip_uv, θ)`` that touches the tip.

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


# ----------------------------------------------------------------------------- theta


def _camera_arrays(camera):
    return (np.asarray(camera.K, np.float64), np.asarray(camera.dist, np.float64),
            np.asarray(camera.R, np.float64), np.asarray(camera.t, np.float64))


def _ray(camera, uv) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre and the phone-frame ray through pixel ``uv``, one unit of depth long."""
    K, dist, R, t = _camera_arrays(camera)
    xy = cv2.undistortPoints(np.asarray(uv, np.float64).reshape(1, 1, 2), K, dist).reshape(2)
    return -R.T @ t, R.T @ np.array([xy[0], xy[1], 1.0])


def depth_of(camera, point_mm) -> float:
    """Camera-frame depth (mm) of a phone-frame point ``(3,)``."""
    _, _, R, t = _camera_arrays(camera)
    return float((R @ np.asarray(point_mm, float) + t)[2])


def depth_at_plane(camera, uv, z_mm: float = SCREEN_REF_Z_MM) -> float:
    """Depth (mm) of the point where the ray through pixel ``uv`` meets the plane z = z_mm.

    NaN when the ray is parallel to the plane or meets it behind the camera.
    """
    centre, ray = _ray(camera, uv)
    if abs(ray[2]) < 1e-9:
        return float("nan")
    depth = (z_mm - centre[2]) / ray[2]  # the ray has unit depth, so its parameter is the depth
    return float(depth) if depth > 0 else float("nan")


def triangulate(cameras: Mapping, tips_uv: Mapping) -> tuple[np.ndarray | None, float]:
    """Phone-frame point ``(3,)`` mm nearest (least squares) to the rays through the tips.

    Parameters
    ----------
    cameras : view → camera (a :class:`autolabel.rasterizer.Rig` works).
    tips_uv : view → ``(2,)`` px or None; at least two views with a tip are needed.

    Returns
    -------
    (point (3,) or None, RMS distance (mm) from the point to the rays; NaN without a point).
    None also when the point is behind a camera or the rays are nearly parallel.
    """
    rays = []
    for view, uv in tips_uv.items():
        if uv is None or not np.all(np.isfinite(np.asarray(uv, float))):
            continue
        c, d = _ray(cameras[view], uv)
        rays.append((view, c, d / np.linalg.norm(d)))
    if len(rays) < 2:
        return None, float("nan")
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for _, c, d in rays:
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c
    if np.linalg.cond(A) > 1e6:
        return None, float("nan")
    X = np.linalg.solve(A, b)
    if any(depth_of(cameras[v], X) <= 0 for v, _, _ in rays):
        return None, float("nan")
    rms = float(np.sqrt(np.mean([np.sum(((np.eye(3) - np.outer(d, d)) @ (X - c)) ** 2) for _, c, d in rays])))
    return X, rms


def _centre(camera) -> np.ndarray:
    _, _, R, t = _camera_arrays(camera)
    return -R.T @ t


def _project(camera, points_mm) -> np.ndarray:
    """Pixels ``(n, 2)`` of phone-frame points ``(n, 3)``."""
    K, dist, R, t = _camera_arrays(camera)
    rvec, _ = cv2.Rodrigues(R)
    uv, _ = cv2.projectPoints(np.asarray(points_mm, np.float64).reshape(-1, 1, 3), rvec, t, K, dist)
    return uv.reshape(-1, 2)


def phalanx_axis(cameras: Mapping, tips_uv: Mapping, axes_uv: Mapping, point_mm, min_angle_deg: float = 15.0):
    """Phone-frame unit direction ``(3,)`` of the phalanx from its image directions in two views.

    Each view's direction ``axes_uv[view]`` (signed toward the tip) at ``tips_uv[view]`` spans,
    with the camera centre, a plane that holds the 3D axis; the axis is the two planes'
    intersection, signed by the first view. None when fewer than two views are given or the
    planes meet at less than ``min_angle_deg``. ``point_mm`` (a point near the tip, e.g. the
    triangulated one) only signs the result.
    """
    views = [v for v in tips_uv if tips_uv[v] is not None and axes_uv.get(v) is not None
             and np.all(np.isfinite(np.asarray(axes_uv[v], float))) and np.all(np.isfinite(np.asarray(tips_uv[v], float)))]
    if len(views) < 2:
        return None
    normals = []
    for v in views[:2]:
        uv = np.asarray(tips_uv[v], float)
        _, d1 = _ray(cameras[v], uv)
        _, d2 = _ray(cameras[v], uv + 5.0 * np.asarray(axes_uv[v], float))
        n = np.cross(d1, d2)
        normals.append(n / np.linalg.norm(n))
    a = np.cross(normals[0], normals[1])
    s = float(np.linalg.norm(a))
    if s < np.sin(np.radians(min_angle_deg)):
        return None
    a /= s
    v0 = views[0]
    p = _project(cameras[v0], np.stack([point_mm, np.asarray(point_mm, float) + a]))
    return a if (p[1] - p[0]) @ np.asarray(axes_uv[v0], float) >= 0 else -a


def vertex_offset(camera, tip_mm, axis_mm, radius_mm: float) -> np.ndarray:
    """Image offset ``(2,)`` px from the silhouette's tip to the projected tip vertex.

    The tip cap is modelled as a sphere of ``radius_mm`` whose far point along ``axis_mm`` is
    the vertex ``tip_mm``. The silhouette point farthest along the projected axis is the
    sphere's point in the direction of the axis's component across the line of sight, so the
    vertex lies inside by about r·(1 − sin α)·f/Z (α between the axis and the line of sight).
    """
    X, a = np.asarray(tip_mm, float), np.asarray(axis_mm, float)
    d = _centre(camera) - X
    d /= np.linalg.norm(d)
    n = a - (a @ d) * d
    nn = np.linalg.norm(n)
    if nn < 1e-9:  # seen exactly end-on: the silhouette has no tip along the axis
        return np.zeros(2)
    c = X - radius_mm * a
    p = _project(camera, np.stack([X, c + radius_mm * n / nn]))
    return p[0] - p[1]


def rim_theta(camera, tip_mm, axis_mm, length_mm: float, rim_mm: float, centre_uv, margin: float = 1.05) -> float:
    """Cut radius (px) around ``centre_uv`` that reaches the projected rim of the DIP end.

    The rim is the circle of radius ``rim_mm`` about ``tip − length · axis`` across the axis;
    the result is ``margin`` times its farthest projected point from ``centre_uv``.
    """
    X, a = np.asarray(tip_mm, float), np.asarray(axis_mm, float)
    e1 = np.cross(a, [0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else np.cross(a, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    psi = np.linspace(0.0, 2.0 * np.pi, 48, endpoint=False)
    rim = X - length_mm * a + rim_mm * (np.cos(psi)[:, None] * e1 + np.sin(psi)[:, None] * e2)
    return float(margin * np.max(np.linalg.norm(_project(camera, rim) - np.asarray(centre_uv, float), axis=1)))


def default_theta(
    camera, length_mm: float, tip_uv=None, *, tip_mm=None, factor: float = THETA_FACTOR,
    z_mm: float = SCREEN_REF_Z_MM, min_elevation_deg: float = 45.0, fallback_px: float = 42.0,
) -> float:
    """Cut radius θ (px) for a phalanx of ``length_mm`` seen by ``camera``.

    θ = factor · f_px · length_mm / depth: the image length of the phalanx held across the
    line of sight at the tip's depth, with a margin. A phalanx seen obliquely is shorter in
    the image and stays inside the disc. ``f_px`` is the mean of ``K[0, 0]`` and ``K[1, 1]``.

    The depth, best first: of ``tip_mm`` (the tip in the phone frame, e.g. triangulated from
    both views by :func:`triangulate`); of the ray through ``tip_uv`` at the plane
    ``z = z_mm`` where that ray falls at least ``min_elevation_deg`` below the horizontal
    (a height error Δz then costs Δz / sin(elevation) of depth: the top view's rays are near
    vertical, while the rear camera, 30 mm above the screen, would put a tip at z = 20 mm at
    twice its depth); else the typical depth, that of :data:`SCREEN_CENTRE_MM` at
    ``z = z_mm``. If none is positive, ``fallback_px``.

    Parameters
    ----------
    camera : an :class:`autolabel.rasterizer.Camera` (anything with ``K, dist, R, t``).
    length_mm : phalanx length, DIP joint to tip (``Mesh.length_mm``).
    tip_uv : optional (2,) px, the detected tip in this view.
    tip_mm : optional (3,) mm, the tip in the phone frame.
    factor : margin over the phalanx's image length (:data:`THETA_FACTOR`).

    Returns
    -------
    θ in px (float).

    Examples
    --------
    >>> from autolabel.synth import paper_rig
    >>> round(default_theta(paper_rig()["top"], 22.0), 1)  # 1.1 · 250 px · 22 mm / 162 mm
    37.3
    """
    K = np.asarray(camera.K, np.float64)
    f = 0.5 * (K[0, 0] + K[1, 1])
    depth = depth_of(camera, (SCREEN_CENTRE_MM[0], SCREEN_CENTRE_MM[1], z_mm))
    if tip_mm is not None and np.all(np.isfinite(np.asarray(tip_mm, float))):
        depth = depth_of(camera, tip_mm)
    elif tip_uv is not None and np.all(np.isfinite(np.asarray(tip_uv, float))):
        _, ray = _ray(camera, tip_uv)
        elevation = np.degrees(np.arcsin(np.clip(-ray[2] / np.linalg.norm(ray), -1.0, 1.0)))
        d = depth_at_plane(camera, tip_uv, z_mm)
        if elevation >= min_elevation_deg and np.isfinite(d):
            depth = d
    if not (np.isfinite(depth) and depth > 0):
        return float(fallback_px)
    return float(factor * f * length_mm / depth)


# ----------------------------------------------------------------------------- detection


def _pick(cands: np.ndarray, d: np.ndarray, shape, border_px: float) -> np.ndarray:
    """The candidate farthest along ``d``, passing over those on the image border."""
    h, w = shape
    inner = (
        (cands[:, 0] > border_px - 0.5) & (cands[:, 0] < w - 0.5 - border_px)
        & (cands[:, 1] > border_px - 0.5) & (cands[:, 1] < h - 0.5 - border_px)
    )
    pool = cands[inner] if inner.any() else cands
    return pool[np.argmax(pool @ d)]


def _refit(m: np.ndarray, tip: np.ndarray, r: float, d: np.ndarray, settings: TipSettings):
    """One local refit on ``disc_cut(m, tip, r)`` (module docstring, step 5).

    The part's principal axis is signed away from its stump (the part's pixels next to mask
    pixels outside it), or by the direction rule ``d`` when it has none (a distal-only mask).
    A part too round for a principal axis (eigenvalue ratio < 1.3) uses the direction from
    the stump's centroid to its own. Returns ``(tip (2,), exits (k, 2))`` or ``(None, None)``.
    """
    part = disc_cut(m, tip, r)
    if part.sum() < 3:
        return None, None
    vs, us = np.nonzero(part)
    pts = np.stack([us, vs], 1).astype(float)
    c = pts.mean(0)
    ev, vecs = np.linalg.eigh(np.cov((pts - c).T))
    axis = vecs[:, 1]
    ring = part & cv2.dilate((m & ~part).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    away = d
    if ring.any():
        rv, ru = np.nonzero(ring)
        a = c - np.array([ru.mean(), rv.mean()])
        if np.linalg.norm(a) > 1e-6:
            away = a / np.linalg.norm(a)
    if ev[1] < 1.3 * ev[0]:
        axis = away
    elif axis @ away < 0:
        axis = -axis
    curve = fit_curve(part, settings.degree, along=axis, origin=c)
    s = np.arange(0.0, 2.0 * r + 2.0, settings.sample_step_px)
    exits = _transitions(m, curve, s, exits_only=True)
    if len(exits) == 0:
        return None, None
    return exits[0], exits


def detect_tip(
    mask: np.ndarray,
    view: str,
    hand: str,
    digit: str,
    settings: TipSettings = TipSettings(),
    theta_px: float | Callable[[np.ndarray], float] | None = None,
    hint_uv=None,
) -> TipResult:
    """Fingertip on a mask, and the distal phalanx around it (paper 3.2.2; module docstring).

    Parameters
    ----------
    mask : (H, W) array, nonzero = finger (the whole visible finger or the distal phalanx).
    view, hand, digit : select the direction rule (``settings.directions``).
    settings : :class:`TipSettings`.
    theta_px : the cut radius θ (px) when ``settings.theta_px`` fixes none for ``view``: a
        number, or a function of the tip ``(2,)`` → px such as
        ``functools.partial(default_theta, camera, mesh.length_mm)``. None:
        ``settings.theta_fallback_px``. The local refits use the same radius.
    hint_uv : optional (2,) px: keep the mask component nearest it instead of the largest.

    Returns
    -------
    :class:`TipResult`. Never raises on a bad mask; ``reason`` says what went wrong.

    Examples
    --------
    >>> m = np.zeros((40, 60), bool); m[15:25, 5:50] = True
    >>> r = detect_tip(m, "rear", "left", "thumb", theta_px=20.0)
    >>> np.round(r.tip_uv, 2).tolist(), r.reason, int(r.refined[:, 25:].sum())
    ([4.5, 19.5], '', 0)
    """
    try:
        arr = np.asarray(mask)
        if arr.ndim == 3 and arr.shape[2] in (1, 3, 4):
            arr = arr.any(axis=2)
        if arr.ndim != 2 or arr.size == 0:
            raise ValueError
        arr = arr != 0
    except (ValueError, TypeError):
        return TipResult(None, np.zeros((0, 0), bool), reason=f"bad mask of shape {np.shape(mask)}")
    empty = np.zeros(arr.shape, bool)
    direction = settings.direction(view, hand, digit)
    if direction is None:
        return TipResult(None, empty, reason=f"no direction rule for ({view}, {hand}, {digit})")
    d = direction_vector(direction)
    if not arr.any():
        return TipResult(None, empty, reason="no finger")
    m, warnings = clean_mask(arr, settings.max_hole_px, settings.warn_fraction, hint_uv)
    area = int(m.sum())
    if area < settings.min_area_px:
        return TipResult(None, empty, reason=f"mask too small ({area} px < {settings.min_area_px})",
                         warnings=warnings, mask=m)

    curve = fit_curve(m, settings.degree)
    cands = curve_crossings(m, curve, settings.sample_step_px)
    if len(cands) < 2:
        # The bounding box misleads on a blob; the other orientation is the paper's other curve.
        other = fit_curve(m, settings.degree, along="v" if curve.along == "u" else "u")
        cands2 = curve_crossings(m, other, settings.sample_step_px)
        if len(cands2) >= 2:
            cands = cands2
            warnings += ("the curve of the bounding box's orientation crossed the contour < 2 times",)
    if len(cands) < 2:
        return TipResult(None, empty, reason="tip not found", warnings=warnings, candidates=cands, mask=m)
    tip = _pick(cands, d, m.shape, settings.border_px)

    theta = settings.theta_for(view)
    if theta is None:
        theta = theta_px if theta_px is not None else settings.theta_fallback_px

    def radius(at):
        try:
            return float(theta(at)) if callable(theta) else float(theta)
        except Exception as e:  # a caller's θ function must not take the frame down
            return f"theta function failed: {e!r}"

    r = radius(tip)
    for _ in range(settings.local_refits):
        if isinstance(r, str) or not (np.isfinite(r) and r > 0):
            break
        new, exits = _refit(m, tip, r, d, settings)
        if new is None:
            break
        moved = float(np.hypot(*(new - tip)))
        tip, cands = new, exits
        r = radius(tip)
        if moved < 0.25:
            break
    if isinstance(r, str) or not (np.isfinite(r) and r > 0):
        return TipResult(None, empty, reason=r if isinstance(r, str) else f"bad theta {r!r}",
                         warnings=warnings, candidates=cands, mask=m)
    refined = disc_cut(m, tip, r)
    c, a = principal_axis(refined)
    if np.all(np.isfinite(a)) and a @ (tip - c) < 0:
        a = -a
    return TipResult(np.asarray(tip, np.float64), refined, float(r), "", warnings, a, np.asarray(cands), m)


def extreme_point(mask: np.ndarray, near_uv, direction, radius_px: float) -> np.ndarray:
    """The point of the mask's contour farthest along ``direction`` within ``radius_px`` of ``near_uv``.

    Pixels are squares, so the extreme is taken over their corners; corners within ½ px of
    the farthest one along ``direction`` are averaged (a pixel row across it gives its middle).
    Returns ``near_uv`` when no pixel is that close.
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


def correct_vertices(
    results: Mapping[str, TipResult], cameras: Mapping, tip_mm, length_mm: float,
    settings: TipSettings = TipSettings(),
) -> tuple[dict[str, TipResult], np.ndarray | None]:
    """Move each view's tip onto the projected tip vertex where it lies inside the silhouette.

    Module docstring, step 7. The phalanx's 3D axis comes from the views' image directions
    (:func:`phalanx_axis`; :func:`chord_axis` in ``settings.chord_axis_views``, the refined
    part's principal axis elsewhere); with the tip cap as a sphere of radius
    ``settings.tip_radius_factor · length_mm``, :func:`vertex_offset` says how far inside each
    view's vertex projects. Views where that is at least ``settings.vertex_min_px`` have
    their tip shifted by it, the tip is triangulated again, and those views take its
    projection as their tip (which also pulls them onto the other view's epipolar line),
    with the cut redone around it at the radius that reaches the projected DIP end
    (:func:`rim_theta`, never more than before; views with θ fixed by ``settings.theta_px``
    keep it).

    Parameters
    ----------
    results : view → :class:`TipResult` from :func:`detect_tip`.
    cameras : view → camera.
    tip_mm : (3,) the tip triangulated from ``results`` (or None: nothing is done).
    length_mm : phalanx length.

    Returns
    -------
    (results with the corrected views replaced, the corrected tip (3,) mm or ``tip_mm``).
    """
    ok = {v: r for v, r in results.items() if r.ok}
    if settings.vertex_min_px is None or tip_mm is None or len(ok) < 2:
        return dict(results), tip_mm
    axes = {v: chord_axis(r.mask, r.tip_uv, r.axis_uv, r.theta_px) if v in settings.chord_axis_views
            else r.axis_uv for v, r in ok.items()}
    a = phalanx_axis(cameras, {v: r.tip_uv for v, r in ok.items()}, axes, tip_mm, settings.min_plane_angle_deg)
    if a is None:
        return dict(results), tip_mm
    X = np.asarray(tip_mm, float)
    for v in ok:  # the axis must point toward the tip in every view, not only the first
        p = _project(cameras[v], np.stack([X, X + a]))
        if (p[1] - p[0]) @ np.asarray(axes[v], float) <= 0:
            return dict(results), tip_mm
    radius = settings.tip_radius_factor * length_mm
    moved = [v for v in ok if np.hypot(*vertex_offset(cameras[v], X, a, radius)) >= settings.vertex_min_px]
    if not moved:
        return dict(results), tip_mm
    base = {v: r.tip_uv for v, r in ok.items()}
    for v in moved:  # the model's silhouette tip: the contour's extreme along the projected axis
        p = _project(cameras[v], np.stack([X, X + a]))
        base[v] = extreme_point(ok[v].mask, ok[v].tip_uv, p[1] - p[0], ok[v].theta_px)
        # Both are points of the tip cap, whose image radius is about this (θ ≈ 1.1·f·L/Z):
        # farther apart, the axis does not fit this view.
        if np.hypot(*(base[v] - ok[v].tip_uv)) > settings.tip_radius_factor / THETA_FACTOR * ok[v].theta_px:
            return dict(results), tip_mm
    for _ in range(2):  # the offsets depend a little on the tip's position
        uv = {v: base[v] + (vertex_offset(cameras[v], X, a, radius) if v in moved else 0.0) for v in ok}
        X_new, _ = triangulate(cameras, uv)
        if X_new is None:
            return dict(results), tip_mm
        X = X_new
    out = dict(results)
    for v in moved:
        r = ok[v]
        tip = _project(cameras[v], X[None])[0]
        theta = r.theta_px
        if settings.theta_for(v) is None:
            theta = min(theta, rim_theta(cameras[v], X, a, length_mm, settings.rim_radius_factor * length_mm, tip,
                                          settings.rim_margin))
        refined = disc_cut(r.mask, tip, theta)
        c, ax = principal_axis(refined)
        if np.all(np.isfinite(ax)) and ax @ (tip - c) < 0:
            ax = -ax
        out[v] = replace(r, tip_uv=np.asarray(tip, np.float64), refined=refined, theta_px=float(theta), axis_uv=ax,
                         on_vertex=True)
    return out, X


def detect_tips(
    masks: Mapping[str, np.ndarray],
    cameras: Mapping,
    hand: str,
    digit: str,
    length_mm: float,
    settings: TipSettings = TipSettings(),
    factor: float = THETA_FACTOR,
    max_ray_gap_mm: float = 10.0,
    max_theta_ratio: float = 1.6,
) -> tuple[dict[str, TipResult], np.ndarray | None]:
    """:func:`detect_tip` in every view, with θ from the depth of the triangulated tip.

    A first pass takes θ from one view (:func:`default_theta` with ``tip_uv``); when two or
    more views find a tip whose rays pass within ``max_ray_gap_mm`` (RMS) of one point, and
    that point changes no view's θ by more than ``max_theta_ratio`` either way, its depth in
    each view gives θ and the views are detected again with it (the local refits depend on
    θ). Views whose θ is fixed by ``settings.theta_px`` keep it. Then, with the tip
    triangulated again, :func:`correct_vertices` moves the tips of views that see the phalanx
    foreshortened onto the projected tip vertex (module docstring, step 7).

    Parameters
    ----------
    masks : view → (H, W) mask.
    cameras : view → camera (a :class:`autolabel.rasterizer.Rig` works).
    hand, digit : as :func:`detect_tip`.
    length_mm : phalanx length (``Mesh.length_mm``).
    factor : θ margin (:func:`default_theta`).

    Returns
    -------
    ({view: TipResult}, tip (3,) mm in the phone frame (the corrected vertex where step 7
    applied) or None when not triangulated).
    """
    out = {}
    for view, m in masks.items():
        cam = cameras[view]
        out[view] = detect_tip(
            m, view, hand, digit, settings,
            theta_px=lambda uv, cam=cam: default_theta(cam, length_mm, uv, factor=factor),
        )
    X, gap = triangulate(cameras, {v: r.tip_uv for v, r in out.items()})
    if X is None or not gap <= max_ray_gap_mm:
        return out, None
    # A tip found at the wrong end in one view can still meet the other view's ray (along its
    # epipolar line); such a point lands far from where one view alone puts the finger.
    for view, r in out.items():
        if r.ok and r.theta_px > 0:
            ratio = default_theta(cameras[view], length_mm, tip_mm=X, factor=factor) / r.theta_px
            if not 1.0 / max_theta_ratio <= ratio <= max_theta_ratio:
                return out, None
    for view, m in masks.items():
        theta = default_theta(cameras[view], length_mm, tip_mm=X, factor=factor)
        out[view] = detect_tip(m, view, hand, digit, settings, theta_px=theta)
    X2, gap = triangulate(cameras, {v: r.tip_uv for v, r in out.items()})
    if X2 is not None and gap <= max_ray_gap_mm:
        X = X2
    return correct_vertices(out, cameras, X, length_mm, settings)
