"""The direction rule that picks the tip among a curve's crossings, and :class:`TipSettings`."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..conventions import MIN_FINGER_AREA_PX

__all__ = ["DEFAULT_DIRECTIONS", "DIRECTION_UV", "TipSettings", "direction_vector"]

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


def _pairs(value: Any, what: str) -> tuple:
    """Turn a mapping or an iterable of ``(key, value)`` pairs into a hashable tuple of pairs.

    Lists (as JSON gives them) become tuples, so that settings read back from a file are
    equal to, and hash like, the ones written.
    """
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
    """Return the unit ``(u, v)`` vector of a direction word or of a ``(2,)`` vector.

    Parameters
    ----------
    direction : ``left``, ``right``, ``up``, ``down``, or two of them joined by ``-`` for the
        diagonal between them (``"down-right"``); or a nonzero ``(2,)`` vector.

    Returns
    -------
    ``(2,)`` float64 unit vector. Raises ValueError for anything else.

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
    """Settings of :func:`~autolabel.tips.detect_tip` and :func:`~autolabel.tips.detect_tips`.

    The steps named here are those of the :mod:`autolabel.tips` docstring.

    Attributes
    ----------
    directions : the direction rule (step 4): ``((view, hand, digit), direction)`` pairs or a
        mapping of the same; ``direction`` as :func:`direction_vector` takes it; ``hand`` and
        ``digit`` may be ``"*"``. The most specific match wins. Default
        :data:`DEFAULT_DIRECTIONS`.
    degree : degree of the fitted polynomial (the paper's regression curve), for the fit on
        the whole mask and for the local refits. 2 follows a flexed finger's bend.
    theta_px : a fixed cut radius θ per view, ``(view, px)`` pairs or a mapping. A view not
        listed takes θ from the ``theta_px`` argument of ``detect_tip``, else
        ``theta_fallback_px``.
    theta_factor : θ = ``theta_factor`` · the image length of the phalanx at the tip's depth
        (``default_theta``). The built-in meshes reach √(L² + w²) ≈ 1.08 L from the tip to the
        rim of their DIP end (L the length, w the half width). The vertex correction (step 7)
        also reads the tip cap's image radius from θ through it.
    theta_fallback_px : θ when nothing else gives one: 1.1 times the image length of a
        22 mm phalanx over the screen centre in the synthetic rig is 42 px in the rear view
        (170 px focal length, 98 mm depth) and 37 px in the top view (250 px, 162 mm).
    min_area_px : masks smaller than this after cleaning are rejected ("mask too small").
        Default :data:`~autolabel.conventions.MIN_FINGER_AREA_PX`, the one value the
        segmenters and the labelling's "no finger" test also use, so that a mask the
        labelling counts as a finger is never too small here (a distal phalanx covers
        several hundred pixels of a 256 px view, noise specks a few tens).
    max_hole_px : holes up to this area inside the kept component are filled.
    warn_fraction : other components of at least this fraction of the kept one's area are
        reported in ``TipResult.warnings``.
    sample_step_px : step along a curve's free coordinate when looking for its crossings
        of the contour (each one found is then narrowed down onto the pixel edge).
    local_refits : at most this many refits on the distal part (step 5); 0 is the paper's
        heuristic alone.
    border_px : candidates within this distance of the image border are passed over while
        others remain.
    max_ray_gap_mm : ``detect_tips`` takes θ from the triangulated tip only when the views'
        rays pass within this RMS distance (mm) of it.
    max_theta_ratio : ... and only when that changes no view's θ by more than this factor
        either way: a tip found at the wrong end in one view can still meet the other view's
        ray (along its epipolar line), far from where one view alone puts the finger.
    vertex_min_px : the two-view vertex correction (step 7) moves a view's tip only where the
        phalanx's tip vertex is predicted to lie at least this far inside the silhouette;
        None turns the correction off. 4 px, measured through the fit
        (``benchmarks/bench_fit.py``, seed 0): it took the right thumb from 2.55 to 1.56 mm
        median; at 1.5 px it also corrected the index fingers' rear views, whose fits got
        worse (right index 0.22 → 0.49 mm), mostly by the smaller cut radius.
    tip_radius_factor : radius of the sphere that models the tip cap, over the phalanx
        length (the built-in meshes: a 9 × 8.5 × 6–7.6 mm cap on a 23.5 mm thumb,
        7.5 × 7.2 × 5–6.4 mm on a 19.5 mm index; 0.34 fitted the synthetic views).
    tip_radius_factor_thumb : the same for a thumb (None: ``tip_radius_factor``). A right
        thumb points at the rear camera, which sees its cap nearly end-on, where a sphere of
        0.34 put the corrected rear tip 2.7–3.3 px from the vertex (median, true masks of
        raw synthetic sessions, biased toward the finger) and 0.40 puts it 1.8–2.0 px.
        Through the fit (``benchmarks/bench_fit.py``, right thumb, seeds 0–3): clean masks
        median 0.84, 1.54, 0.89, 2.30 → 0.51, 0.67, 0.47, 2.16 mm; with ``MaskNoise`` 2.04,
        2.03, 1.84, 2.45 → 2.35, 1.91, 1.89, 2.59 mm (mean +0.09 mm; p95 mean 3.90 → 3.75;
        0.37 between the two: clean mean 1.09, noisy 2.11 mm, against 1.39 and 2.09 at 0.34
        and 0.95 and 2.18 at 0.40), a cost taken for the clean masks and the raw frames:
        labelled from those (``benchmarks/bench_raw.py --seed 14``, the built-in segmenter
        and a learned one) the right thumbs' median went 1.51–1.66 → 0.95–1.10 mm (flat),
        1.63–1.65 → 1.02–1.23 mm (flat-noisy), no label > 5 mm before or after. Left thumbs,
        whose rear view sees the cap from the side, did not change. The index fingers keep
        0.34: 0.40 moved their rows by up to +0.06 mm (noisy left index) and their p95 by up
        to +0.56 mm.
    rim_radius_factor : radius of the phalanx's DIP end over its length (the built-in
        meshes: half widths 9.5 and 8 mm), for the cut radius of a corrected view.
    max_width_factor : before the tip is sought, parts of the mask wider than this times the
        phalanx's expected width (``2 · rim_radius_factor · length`` at the mask's depth) are
        cut away (:func:`~autolabel.tips.without_broad_parts`): a palm or fist joined to the
        finger otherwise bends the fitted curve and takes the tip. None keeps the mask whole.
    chord_axis_views : views whose phalanx direction, for the 3D axis of the correction, is
        measured from chord midpoints near the tip (``chord_axis``) rather than from the cut
        part's principal axis: in the rear view a finger reaching toward the camera puts its
        middle phalanx right behind the distal one, inside the disc.
    min_plane_angle_deg : the 3D axis is the intersection of the two views' planes through
        the tip and its image direction; planes closer than this angle give no correction.
    rim_margin : a corrected view's cut radius is this times the farthest projected point
        of the DIP end's rim from its tip (``rim_theta``).
    """

    directions: Any = DEFAULT_DIRECTIONS
    degree: int = 2
    theta_px: Any = ()
    theta_factor: float = 1.1
    theta_fallback_px: float = 42.0
    min_area_px: int = MIN_FINGER_AREA_PX
    max_hole_px: int = 200
    warn_fraction: float = 0.2
    sample_step_px: float = 0.25
    local_refits: int = 8
    border_px: float = 1.0
    max_ray_gap_mm: float = 10.0
    max_theta_ratio: float = 1.6
    vertex_min_px: float | None = 4.0
    tip_radius_factor: float = 0.34
    tip_radius_factor_thumb: float | None = 0.40
    rim_radius_factor: float = 0.41
    max_width_factor: float | None = 2.5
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
        if not self.theta_factor > 0:
            raise ValueError(f"theta_factor must be positive, got {self.theta_factor}")
        if not self.theta_fallback_px > 0:
            raise ValueError(f"theta_fallback_px must be positive, got {self.theta_fallback_px}")
        if not self.max_ray_gap_mm >= 0:
            raise ValueError(f"max_ray_gap_mm must be >= 0, got {self.max_ray_gap_mm}")
        if not self.max_theta_ratio >= 1:
            raise ValueError(f"max_theta_ratio must be >= 1, got {self.max_theta_ratio}")
        if self.vertex_min_px is not None and not self.vertex_min_px >= 0:
            raise ValueError(f"vertex_min_px must be >= 0 or None, got {self.vertex_min_px}")
        if not (self.tip_radius_factor > 0 and self.rim_radius_factor > 0):
            raise ValueError("tip_radius_factor and rim_radius_factor must be positive")
        if self.tip_radius_factor_thumb is not None and not self.tip_radius_factor_thumb > 0:
            raise ValueError(f"tip_radius_factor_thumb must be positive or None, got {self.tip_radius_factor_thumb}")
        views = (self.chord_axis_views,) if isinstance(self.chord_axis_views, str) else self.chord_axis_views
        object.__setattr__(self, "chord_axis_views", tuple(views))

    def direction(self, view: str, hand: str, digit: str):
        """Look up the tip direction for ``(view, hand, digit)`` in the rule.

        Parameters
        ----------
        view, hand, digit : the view and the finger (DESIGN.md's names).

        Returns
        -------
        The most specific matching entry's direction (a word or a ``(2,)`` vector), as
        :func:`direction_vector` takes it; None when no entry matches.
        """
        best, score = None, -1
        for (kv, kh, kd), d in self.directions:
            if kv != view or kh not in (hand, "*") or kd not in (digit, "*"):
                continue
            s = (kh != "*") + (kd != "*")
            if s > score:
                best, score = d, s
        return best

    def tip_radius_factor_for(self, digit: str | None) -> float:
        """Return the tip cap's radius over the phalanx length for ``digit`` (None: ``tip_radius_factor``)."""
        if digit == "thumb" and self.tip_radius_factor_thumb is not None:
            return self.tip_radius_factor_thumb
        return self.tip_radius_factor

    def theta_for(self, view: str) -> float | None:
        """θ (px) fixed for ``view`` by ``theta_px``, or None."""
        for v, px in self.theta_px:
            if v == view:
                return px
        return None
