"""Drawing a fit's layers over a view image, and composing drawings into contact sheets.

Images are RGB ``uint8`` arrays ``(H, W, 3)``; colours are RGB triples. Pixel coordinates
follow :mod:`autolabel.conventions` (pixel ``(0, 0)`` is the centre of the top-left pixel),
also in an upscaled drawing, whose pixel centres sit at ``(uv + 0.5) · scale − 0.5``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TypeGuard

import cv2
import numpy as np

__all__ = [
    "MASK_RGB", "SILHOUETTE_RGB", "TIP_EST_RGB", "TIP_PROJ_RGB", "ViewLayers", "contact_sheet", "crop_box",
    "draw_fit_overlay", "draw_layers",
]

#: Tint of the target mask.
MASK_RGB = (40, 220, 60)
#: Outline of the fitted silhouette's 0.5 level set.
SILHOUETTE_RGB = (255, 0, 255)
#: Cross on the estimated 2D tip.
TIP_EST_RGB = (255, 235, 0)
#: Dot on the projected 3D tip.
TIP_PROJ_RGB = (0, 230, 255)
_ACCEPTED_EDGE_RGB = (60, 200, 90)
_REJECTED_EDGE_RGB = (230, 60, 60)


def _finite(uv) -> TypeGuard[np.ndarray]:
    """Tell whether ``uv`` is given and all finite (a missing tip is None or NaN)."""
    return uv is not None and bool(np.all(np.isfinite(np.asarray(uv, np.float64))))


def _to_px(uv, scale: int) -> np.ndarray:
    """Map view pixels ``(..., 2)`` to pixels of the ``scale``× drawing."""
    return (np.asarray(uv, np.float64) + 0.5) * scale - 0.5


def draw_fit_overlay(
    view_rgb: np.ndarray,
    mask: np.ndarray | None = None,
    silhouette: np.ndarray | None = None,
    tip_est=None,
    tip_proj=None,
    scale: int = 1,
    mask_alpha: float = 0.35,
) -> np.ndarray:
    """Draw the fit's layers over one view image.

    Parameters
    ----------
    view_rgb : ``(H, W, 3)`` uint8 array
        The view image; a grey ``(H, W)`` image is accepted.
    mask : ``(H, W)`` array, optional
        Target mask (nonzero = finger), drawn as a :data:`MASK_RGB` tint.
    silhouette : ``(H, W)`` array, optional
        Fitted soft silhouette in [0, 1] (or bool); its 0.5 level set is drawn as a
        :data:`SILHOUETTE_RGB` outline (``cv2.findContours`` / ``cv2.drawContours``).
    tip_est : ``(2,)`` array, optional
        Estimated 2D tip (px): a :data:`TIP_EST_RGB` cross. NaN or None to skip.
    tip_proj : ``(2,)`` array, optional
        Projected 3D tip (px): a :data:`TIP_PROJ_RGB` dot, drawn last, so that the pixel at
        its position has exactly that colour. NaN or None to skip.
    scale : int
        Integer upscaling of the drawing, for legibility; the layers follow.
    mask_alpha : float
        Opacity of the tint.

    Returns
    -------
    ``(H·scale, W·scale, 3)`` uint8 array
        The drawing.

    Examples
    --------
    >>> img = np.zeros((64, 64, 3), np.uint8)
    >>> out = draw_fit_overlay(img, tip_proj=(30.0, 20.0))
    >>> tuple(out[20, 30]) == TIP_PROJ_RGB
    True
    """
    img = np.asarray(view_rgb)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    img = img[..., :3].astype(np.uint8)
    s = max(1, int(scale))
    h, w = img.shape[:2]
    out = cv2.resize(img, (w * s, h * s), interpolation=cv2.INTER_NEAREST) if s > 1 else img.copy()
    if mask is not None:
        m = np.asarray(mask) > 0
        if m.shape != (h, w):
            raise ValueError(f"mask is {m.shape[1]}x{m.shape[0]} px, view image {w}x{h}")
        if s > 1:
            m = cv2.resize(m.astype(np.uint8), (w * s, h * s), interpolation=cv2.INTER_NEAREST) > 0
        tint = np.asarray(MASK_RGB, np.float32)
        out[m] = np.round((1 - mask_alpha) * out[m].astype(np.float32) + mask_alpha * tint).astype(np.uint8)
    if silhouette is not None:
        a = np.asarray(silhouette, np.float32)
        if a.shape != (h, w):
            raise ValueError(f"silhouette is {a.shape[1]}x{a.shape[0]} px, view image {w}x{h}")
        if s > 1:
            # Linear, not nearest: the upscaled level set is smooth, not a staircase.
            a = cv2.resize(a, (w * s, h * s), interpolation=cv2.INTER_LINEAR)
        contours, _ = cv2.findContours((a >= 0.5).astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, SILHOUETTE_RGB, 1 if s < 3 else 2, cv2.LINE_8)
    if _finite(tip_est):
        u, v = np.round(_to_px(tip_est, s)).astype(int)
        cv2.drawMarker(out, (int(u), int(v)), TIP_EST_RGB, cv2.MARKER_CROSS, 6 * s + 3, 1, cv2.LINE_8)
    if _finite(tip_proj):
        u, v = np.round(_to_px(tip_proj, s)).astype(int)
        cv2.circle(out, (int(u), int(v)), max(2, s + 1), TIP_PROJ_RGB, -1, cv2.LINE_8)
    return out


@dataclass(frozen=True)
class ViewLayers:
    """What one view of one dataset row shows; a layer the row lacks is None.

    Attributes
    ----------
    image : ``(H, W, 3)`` uint8 array
        The view image.
    mask : ``(H, W)`` bool array or None
        The target (refined) mask the fit was given.
    silhouette : ``(H, W)`` float32 array or None
        The fitted soft silhouette, in [0, 1].
    tip_est : ``(2,)`` array or None
        The estimated 2D tip (px).
    tip_proj : ``(2,)`` array or None
        The row's 3D tip projected through the view's camera (px).
    """

    image: np.ndarray
    mask: np.ndarray | None
    silhouette: np.ndarray | None
    tip_est: np.ndarray | None
    tip_proj: np.ndarray | None


def crop_box(layers: ViewLayers, margin_px: int = 12, min_side_px: int = 48) -> tuple[int, int, int]:
    """Frame the finger: a square of the view around the mask, the silhouette and the tips.

    Parameters
    ----------
    layers : ViewLayers
        One view's layers.
    margin_px : int
        Room around what is framed.
    min_side_px : int
        The smallest side, so that a tiny finger keeps some context.

    Returns
    -------
    (u0, v0, side) : (int, int, int)
        The square's top-left pixel and side (px), inside the view; the whole view (its
        shorter side) when there is nothing to frame.
    """
    h, w = layers.image.shape[:2]
    us, vs = [], []
    for layer in (layers.mask, None if layers.silhouette is None else layers.silhouette >= 0.5):
        if layer is not None and np.any(layer):
            ys, xs = np.nonzero(layer)
            us += [xs.min(), xs.max()]
            vs += [ys.min(), ys.max()]
    for tip in (layers.tip_est, layers.tip_proj):
        if _finite(tip):
            us.append(float(tip[0]))
            vs.append(float(tip[1]))
    if not us:
        return 0, 0, min(w, h)
    side = int(np.ceil(max(max(us) - min(us), max(vs) - min(vs)))) + 1 + 2 * margin_px
    side = int(min(max(side, min_side_px), w, h))
    cu, cv = (min(us) + max(us)) / 2, (min(vs) + max(vs)) / 2
    u0 = int(np.clip(round(cu - side / 2), 0, w - side))
    v0 = int(np.clip(round(cv - side / 2), 0, h - side))
    return u0, v0, side


def draw_layers(
    layers: ViewLayers, scale: int = 1, box: tuple[int, int, int] | None = None, size_px: int | None = None,
) -> np.ndarray:
    """Draw one view's layers (:func:`draw_fit_overlay`), optionally cropped to a square.

    Parameters
    ----------
    layers : ViewLayers
        One view's layers.
    scale : int
        Integer upscaling, when ``size_px`` is not given.
    box : (int, int, int), optional
        ``(u0, v0, side)`` of the crop (:func:`crop_box`); None draws the whole view.
    size_px : int, optional
        With ``box``: the crop is drawn at the smallest integer scale that reaches this size,
        then resized to ``size_px`` × ``size_px`` by area averaging.

    Returns
    -------
    ``(h, w, 3)`` uint8 array
        The drawing.
    """
    L = layers
    if box is None:
        return draw_fit_overlay(L.image, L.mask, L.silhouette, L.tip_est, L.tip_proj, scale)
    u0, v0, side = box
    sl = (slice(v0, v0 + side), slice(u0, u0 + side))
    shift = np.array([u0, v0], np.float64)

    def crop(x):
        return None if x is None else x[sl]

    def move(tip):
        return None if tip is None else np.asarray(tip, np.float64) - shift

    s = max(1, int(np.ceil(size_px / side))) if size_px else scale
    out = draw_fit_overlay(L.image[sl], crop(L.mask), crop(L.silhouette), move(L.tip_est), move(L.tip_proj), s)
    if size_px and out.shape[0] != size_px:
        out = cv2.resize(out, (size_px, size_px), interpolation=cv2.INTER_AREA)
    return out


def _caption(lines: Sequence[str], width: int, colour=(255, 255, 255), bg=(30, 30, 30)) -> np.ndarray:
    """Write ``lines`` on a dark band ``(14·len(lines) + 4, width, 3)``."""
    line_h = 14
    band = np.full((line_h * len(lines) + 4, width, 3), bg, np.uint8)
    for k, text in enumerate(lines):
        cv2.putText(band, text, (10, 12 + k * line_h), cv2.FONT_HERSHEY_SIMPLEX, 0.38, colour, 1, cv2.LINE_AA)
    return band


def contact_sheet(
    cells: Sequence[tuple[Sequence[np.ndarray], Sequence[str], bool]], cols: int = 3, gap: int = 6,
) -> np.ndarray:
    """Compose cells into one image, ``cols`` to a row.

    Parameters
    ----------
    cells : sequence of (images, caption_lines, accepted)
        Per cell: the drawings of its views (``(h, w, 3)`` uint8, one height), put side by
        side under the caption; the caption band's left edge is green for an accepted row,
        red for a rejected one.
    cols : int
        Cells per row.
    gap : int
        White space between cells (px).

    Returns
    -------
    ``(H, W, 3)`` uint8 array
        The sheet; a small white image when there are no cells.
    """
    if not cells:
        return np.full((40, 300, 3), 255, np.uint8)
    built = []
    n_lines = max(len(c[1]) for c in cells)
    for images, lines, accepted in cells:
        row = [images[0]]
        for im in images[1:]:
            row += [np.full((im.shape[0], 2, 3), 255, np.uint8), im]
        body = np.concatenate(row, axis=1)
        cap = _caption(list(lines) + [""] * (n_lines - len(lines)), body.shape[1])
        cap[:, :6] = _ACCEPTED_EDGE_RGB if accepted else _REJECTED_EDGE_RGB
        built.append(np.concatenate([cap, body], axis=0))
    ch = max(c.shape[0] for c in built)
    cw = max(c.shape[1] for c in built)
    cols = max(1, min(cols, len(built)))
    rows = -(-len(built) // cols)
    sheet = np.full((rows * (ch + gap) + gap, cols * (cw + gap) + gap, 3), 255, np.uint8)
    for k, c in enumerate(built):
        r, q = divmod(k, cols)
        y, x = gap + r * (ch + gap), gap + q * (cw + gap)
        sheet[y : y + c.shape[0], x : x + c.shape[1]] = c
    return sheet
