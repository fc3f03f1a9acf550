"""From masks to the fit's inputs: each frame's tips and refined masks, then its targets and start.

:func:`prepare_frame` is the front end of one frame: it says whether both views show a
finger, and finds each view's 2D tip and distal-phalanx mask (:func:`autolabel.tips.detect_tips`).
:func:`frame_targets` turns a track of prepared frames into :class:`~autolabel.fit.FrameTargets`:
per-view targets on the fit's windows (:func:`autolabel.losses.prepare_view`) and each
frame's start hypotheses (:func:`autolabel.init.start_hypotheses`), scored here
(:func:`autolabel.init.best_starts`) or left to the fit.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from .conventions import VIEWS
from .fit import FitSettings, FrameTargets
from .geometry import triangulate
from .init import InitSettings, best_starts, default_axis, start_hypotheses
from .losses import TouchTarget, ViewTargets, touch_target, view_target_arrays
from .meshes import Mesh, MeshArrays
from .quality import FrontEvidence
from .rig import Rig
from .segment import is_no_finger, skin_likelihood
from .tips import TipSettings, detect_tips

__all__ = ["FramePrep", "frame_targets", "prepare_frame"]

#: The tip's cap for :attr:`~autolabel.quality.FrontEvidence.tip_not_skin`: the refined pixels within this fraction
#: of the cut radius θ of the 2D tip (a quarter of a phalanx's length: the fingertip's pad).
TIP_CAP = 0.25
#: A pixel whose skin likelihood (:func:`autolabel.segment.skin_likelihood`) is below this
#: does not look like skin: 2.1 standard deviations off the skin cluster's chroma.
NOT_SKIN = 0.1
#: Where :attr:`~autolabel.quality.FrontEvidence.tip_width` measures the refined mask (fractions of θ behind the tip),
#: and the stations whose median width is the finger's.
TIP_WIDTH_AT = 0.25
FINGER_WIDTH_AT = np.linspace(0.45, 0.8, 8)
#: A pixel looks like the finger when its chroma lies within this of the refined mask's median
#: chroma (CIELAB a*, b* in OpenCV's 8-bit units; lightness left out, which shading changes).
LIKE_FINGER = 8.0


def _tip_width(refined: np.ndarray, tip_uv: np.ndarray, axis_uv: np.ndarray, theta_px: float) -> float:
    """Return the mask's width :data:`TIP_WIDTH_AT` · θ behind the tip over the finger's width behind that.

    Widths are taken across ``axis_uv`` (toward the tip), over the pixels of ``refined``
    (``(H, W)`` bool) within 0.75 px of each station; the finger's is their median over
    :data:`FINGER_WIDTH_AT`. NaN where the mask has no pixels there.
    """
    ys, xs = np.nonzero(refined)
    d = np.stack([xs, ys], axis=1) - np.asarray(tip_uv, float)
    along, across = d @ axis_uv, d @ np.array([-axis_uv[1], axis_uv[0]])

    def width(station):
        w = across[np.abs(along + station * theta_px) < 0.75]
        return w.max() - w.min() + 1.0 if len(w) else np.nan

    behind = np.array([width(q) for q in FINGER_WIDTH_AT])
    finger = np.median(behind[np.isfinite(behind)]) if np.isfinite(behind).any() else np.nan
    return float(width(TIP_WIDTH_AT) / finger) if finger > 0 else np.nan


def _past_tip(mask: np.ndarray, tip_uv: np.ndarray, axis_uv: np.ndarray, radius_px: float) -> np.ndarray:
    """Return ``(K, 2)`` the pixels (row, column) just past the tip.

    Those outside ``mask`` (``(H, W)`` bool), ahead of ``tip_uv`` along ``axis_uv`` and within
    ``radius_px`` of it, clipped to the image.
    """
    h, w = mask.shape
    r = int(np.ceil(radius_px))
    x0, y0 = max(int(tip_uv[0]) - r, 0), max(int(tip_uv[1]) - r, 0)
    x1, y1 = min(int(tip_uv[0]) + r + 2, w), min(int(tip_uv[1]) + r + 2, h)
    ys, xs = np.mgrid[y0:y1, x0:x1]
    dx, dy = xs - tip_uv[0], ys - tip_uv[1]
    keep = (dx * axis_uv[0] + dy * axis_uv[1] > 0) & (dx * dx + dy * dy <= radius_px * radius_px) & ~mask[y0:y1, x0:x1]
    return np.stack([ys[keep], xs[keep]], axis=1)


@dataclass
class FramePrep:
    """What the front end found for one frame (views in :data:`~autolabel.conventions.VIEWS` order).

    Attributes
    ----------
    stem : the frame.
    reason : why it cannot be fitted (``""``: it can).
    label : the class of the frame: the digit, or ``"no_finger"``.
    tips : ``(V, 2)`` 2D tips (px), NaN where not found.
    axes : ``(V, 2)`` unit image directions of the distal phalanx, toward the tip.
    refined : per view, the distal-phalanx mask ``(H, W)`` (empty list when not fitted).
    full : per view, the cleaned whole-finger mask the tip was found on.
    theta : ``(V,)`` the cut radii θ (px).
    on_vertex : ``(V,)`` views whose tip is the projected tip vertex.
    evidence : what the checks of the masks and tips judge
        (:class:`~autolabel.quality.FrontEvidence`); its image figures are NaN without view
        images, all of it NaN where the frame cannot be fitted.
    touch_mm : ``(3,)`` the frame's touch on the screen, phone frame (mm); NaN where it has
        none (:class:`autolabel.touches.FrameTouches`).
    front_failed : the front end saw a finger but could not prepare the frame for a fit (in
        one view only, or no tip found): ``reason`` says which.
    """

    stem: str
    reason: str = ""
    label: str = ""
    tips: np.ndarray = field(default_factory=lambda: np.full((len(VIEWS), 2), np.nan))
    axes: np.ndarray = field(default_factory=lambda: np.tile([0.0, -1.0], (len(VIEWS), 1)))
    refined: list = field(default_factory=list)
    full: list = field(default_factory=list)
    theta: np.ndarray = field(default_factory=lambda: np.full(len(VIEWS), 40.0))
    on_vertex: np.ndarray = field(default_factory=lambda: np.zeros(len(VIEWS), bool))
    evidence: FrontEvidence = field(default_factory=FrontEvidence)
    touch_mm: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    front_failed: bool = False


def prepare_frame(
    stem: str, masks: Mapping[str, np.ndarray], rig: Rig, hand: str, digit: str, mesh: Mesh,
    settings: TipSettings = TipSettings(), images: Mapping[str, np.ndarray] | None = None,
    hints: Mapping[str, np.ndarray] | None = None,
) -> FramePrep:
    """Segmentation checks and tip detection of one frame (no fitting).

    Parameters
    ----------
    stem : the frame.
    masks : view → ``(H, W)`` finger mask.
    rig : the session's cameras.
    hand, digit : whose finger.
    mesh : the phalanx (its length sets the cut radius).
    settings : tip detection; ``settings.min_area_px`` is also the "no finger" test.
    images : view → ``(H, W, 3)`` RGB view image, for the evidence's ``skin``,
        ``tip_not_skin`` and ``finger_past_tip``.
    hints : view → ``(2,)`` px where the finger was a frame before (its tip): the mask
        region nearest it is followed (:func:`autolabel.tips.detect_tips`).
    """
    prep = FramePrep(stem, label=digit)
    empty = {v: is_no_finger(masks[v], settings.min_area_px) for v in VIEWS}
    if all(empty.values()):
        prep.reason, prep.label = "no finger", "no_finger"
        return prep
    if any(empty.values()):
        prep.reason = "finger in one view only (" + ", ".join(v for v in VIEWS if empty[v]) + " empty)"
        prep.front_failed = True
        return prep
    results, _ = detect_tips(masks, rig, hand, digit, mesh.length_mm, settings, hints)
    bad = [f"{v}: {r.reason}" for v, r in results.items() if not r.ok]
    if bad:
        prep.reason = "tip not found (" + "; ".join(bad) + ")"
        prep.front_failed = True
        return prep
    skin, tip_not_skin, tip_width, finger_past_tip = (np.full(len(VIEWS), np.nan) for _ in range(4))
    for j, v in enumerate(VIEWS):
        r = results[v]
        prep.tips[j] = r.tip_uv
        prep.axes[j] = r.axis_uv
        prep.theta[j] = r.theta_px
        prep.on_vertex[j] = r.on_vertex
        prep.refined.append(r.refined)
        prep.full.append(r.mask)
        tip_width[j] = _tip_width(r.refined, prep.tips[j], prep.axes[j], prep.theta[j])
        if images is not None and v in images and r.refined.any():
            # Per pixel: the refined pixels alone, as one row of an image (row-major, as nonzero).
            finger = np.ascontiguousarray(images[v][r.refined][None])
            likelihood = skin_likelihood(finger)[0]
            skin[j] = float(likelihood.mean())
            ys, xs = np.nonzero(r.refined)
            cap = (xs - prep.tips[j, 0]) ** 2 + (ys - prep.tips[j, 1]) ** 2 <= (TIP_CAP * prep.theta[j]) ** 2
            if cap.any():
                tip_not_skin[j] = float(np.mean(likelihood[cap] < NOT_SKIN))
            whole = r.refined if r.mask is None else r.mask
            past = _past_tip(whole, prep.tips[j], prep.axes[j], TIP_CAP * prep.theta[j])
            if len(past):
                ahead = np.ascontiguousarray(images[v][past[:, 0], past[:, 1]][None])
                chroma = [cv2.cvtColor(a, cv2.COLOR_RGB2LAB)[0, :, 1:].astype(np.float32) for a in (finger, ahead)]
                off = np.linalg.norm(chroma[1] - np.median(chroma[0], axis=0), axis=1)
                finger_past_tip[j] = float(np.mean(off < LIKE_FINGER))
    _, gap = triangulate([rig[v] for v in VIEWS], prep.tips)
    prep.evidence = FrontEvidence(skin, tip_not_skin, tip_width, finger_past_tip, np.asarray(gap))
    return prep


def frame_targets(
    preps: Sequence[FramePrep], rig: Rig, hand: str, digit: str, mesh: MeshArrays,
    fit: FitSettings = FitSettings(), init: InitSettings = InitSettings(), score: bool = True,
) -> FrameTargets:
    """Build the fit's inputs for a track of prepared frames ``(N,)``: targets, start poses, validity.

    The frames' touches (:attr:`FramePrep.touch_mm`) become targets where the loss weighs
    them (``fit.loss.touch_per_mm2 > 0``). With ``score=False`` the start hypotheses are
    left to :func:`~autolabel.fit.fit_sequence`, which scores those of the frames that need
    them (:attr:`~autolabel.fit.FrameTargets.starts`); ``init`` is then every frame's first
    hypothesis and ``init_loss`` NaN.
    """
    sil = fit.silhouette
    views = []
    for p in preps:
        per_view = []
        for j, v in enumerate(VIEWS):
            w, h = rig[v].image_size
            m = p.refined[j] if p.refined else np.zeros((h, w), bool)
            per_view.append(view_target_arrays(
                m, p.tips[j] if not p.reason else None, float(p.theta[j]), sil.window, fit.loss, sil.sigma,
                full_mask=p.full[j] if p.full else None, tip_on_vertex=bool(p.on_vertex[j])))
        views.append(per_view)
    # Stacked on the host and sent to the device in one transfer (not one small array a field).
    views = ViewTargets(**jax.device_put({k: np.stack([[v[k] for v in per_view] for per_view in views])
                                          for k in views[0][0]}))
    ok = np.array([not p.reason for p in preps])
    tips_uv = np.stack([p.tips for p in preps])
    axes_uv = np.stack([p.axes for p in preps])
    starts = start_hypotheses(mesh, rig, tips_uv, axes_uv, ok, default_axis(hand, digit), init)
    if score:
        start, start_loss = best_starts(mesh, rig.stacked(VIEWS), views, starts, fit)
    else:
        start, start_loss = jax.tree.map(lambda x: x[:, 0], starts), jnp.full(len(preps), jnp.nan, jnp.float32)
    touch = None
    if fit.loss.touch_per_mm2 > 0:
        touch = TouchTarget(**jax.device_put(touch_target(np.stack([p.touch_mm for p in preps]))))
    return FrameTargets(views, start, jnp.asarray(ok), start_loss, touch, None if score else starts)
