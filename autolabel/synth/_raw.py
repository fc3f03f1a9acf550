"""The phone camera's raw frame: both mirror views warped into their regions, then the sensor.

A raw frame holds each view inside its region of interest, as :mod:`autolabel.preprocess`
cuts it out: the view is warped into its ROI quad with the inverse of
:func:`~autolabel.preprocess.view_homography`, so that preprocessing gives the view back up
to resampling. Both ROIs are mirrored, as a mirror shows them (the rear view reflected
left–right, the top view top–bottom), so the corner order un-mirrors them
(:func:`~autolabel.preprocess.roi_is_mirrored`). Each ROI is a perspective quad a little
larger than its view, so that the round trip loses little detail. What lies outside the
ROIs is the mirror mount.

The sensor adds Gaussian noise and quantises; the frame is then stored as JPEG (what the
paper's phone streams) or PNG.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np

from ..preprocess import view_homography
from ._scene import RawScene

__all__ = ["RawLayout", "compose_raw_frame", "encode_frame", "raw_layout", "sensor", "surround"]


@dataclass(frozen=True)
class RawLayout:
    """Where the views lie in the raw frame.

    Attributes
    ----------
    frame_size : ``(W, H)`` of the raw frame in px.
    rois : ``{view: (4, 2) float64}`` each view's ROI in the raw frame, in
        :mod:`autolabel.preprocess`'s corner order and pixel convention.
    """

    frame_size: tuple[int, int]
    rois: Mapping[str, np.ndarray]


def raw_layout(view_size: int = 256) -> RawLayout:
    """Lay out a raw frame for square views of ``view_size`` px: a 4:3 frame, the views side by side.

    For 256 px views the frame is 640 × 480. The rear view's quad lies on the left, its top
    edge shorter (the mirror leans away), reflected left–right; the top view's on the right,
    turned by a few degrees, reflected top–bottom. Each quad enlarges its view 1.02–1.76
    times along any direction, so that no view is shrunk on its way into the frame.
    """
    W, H = int(round(2.5 * view_size)), int(round(1.875 * view_size))
    scale = np.array([W, H], float)
    # Outer corners as seen (top-left, top-right, bottom-right, bottom-left), in frame fractions.
    rear = np.array([[0.02, 0.08], [0.47, 0.12], [0.485, 0.92], [0.01, 0.96]]) * scale
    top = np.array([[0.525, 0.06], [0.985, 0.035], [0.97, 0.95], [0.52, 0.92]]) * scale
    return RawLayout((W, H), {
        "rear": rear[[1, 0, 3, 2]],  # reflected left–right: the view's top-left is the quad's top-right
        "top": top[[3, 2, 1, 0]],  # reflected top–bottom: the view's top-left is the quad's bottom-left
    })


def surround(layout: RawLayout, scene: RawScene) -> np.ndarray:
    """Draw what the front camera sees around the mirrors: ``(H, W, 3)`` float32 RGB.

    The flat grey for ``flat`` scenes, else the mount's dark plastic, lit from above.
    """
    W, H = layout.frame_size
    if scene.background == "flat":
        return np.full((H, W, 3), float(scene.flat_grey), np.float32)
    ramp = np.linspace(44.0, 22.0, H, dtype=np.float32)[:, None, None]
    return np.ascontiguousarray(np.broadcast_to(ramp * np.array([1.0, 1.0, 1.08], np.float32), (H, W, 3)))


def compose_raw_frame(views: Mapping[str, np.ndarray], layout: RawLayout, base: np.ndarray) -> np.ndarray:
    """Warp each view into its ROI over ``base``: the raw frame.

    Each view is warped with the inverse of
    :func:`~autolabel.preprocess.view_homography` (bilinear), after replicating its edge by
    two pixels, so that the ROI is covered right up to its outline; the view's edge spills
    up to two view pixels past it, blending into ``base``.

    Parameters
    ----------
    views : ``{view: (h, w) or (h, w, c)}`` images (any dtype OpenCV warps), keys in ``layout.rois``.
    layout : the raw frame's layout.
    base : ``(H, W)`` or ``(H, W, c)`` what lies outside the ROIs (:func:`surround`).

    Returns
    -------
    float32 array shaped like ``base``
        The raw frame.
    """
    W, H = layout.frame_size
    out = np.asarray(base, np.float32).copy()
    pad = 2
    for view, img in views.items():
        h, w = img.shape[:2]
        to_raw = np.linalg.inv(view_homography(layout.rois[view], (w, h)))
        shift = np.array([[1.0, 0, -pad], [0, 1.0, -pad], [0, 0, 1.0]])  # padded pixel → view pixel
        padded = cv2.copyMakeBorder(np.asarray(img, np.float32), pad, pad, pad, pad, cv2.BORDER_REPLICATE)
        warped = cv2.warpPerspective(padded, to_raw @ shift, (W, H), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        cover = cv2.warpPerspective(np.ones(padded.shape[:2], np.float32), to_raw @ shift, (W, H),
                                    flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if out.ndim == 3:
            cover = cover[..., None]
        # warped is premultiplied by the cover (zero outside), so this is "over".
        out = warped + (1.0 - cover) * out
    return out


def sensor(raw: np.ndarray, noise_sigma: float, rng) -> np.ndarray:
    """Read a raw frame as the sensor does: Gaussian noise of σ ``noise_sigma`` grey levels, quantised.

    Parameters
    ----------
    raw : ``(H, W, 3)`` float RGB.
    noise_sigma : σ in grey levels (0: none, and ``rng`` is not drawn from).
    rng : a NumPy ``Generator``.

    Returns
    -------
    ``(H, W, 3)`` uint8
    """
    if noise_sigma > 0:
        raw = raw + rng.normal(0.0, noise_sigma, raw.shape).astype(np.float32)
    return np.clip(np.round(raw), 0, 255).astype(np.uint8)


def encode_frame(rgb: np.ndarray, jpeg_quality: int | None) -> tuple[bytes, str]:
    """Encode an RGB frame as JPEG at ``jpeg_quality`` (4:2:0, as phones stream), or PNG when ``None``.

    Returns
    -------
    ``(data, suffix)``
        The file's bytes and its suffix (``".jpg"`` or ``".png"``).
    """
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if jpeg_quality is None:
        ok, data = cv2.imencode(".png", bgr)
        suffix = ".png"
    else:
        ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        suffix = ".jpg"
    if not ok:
        raise ValueError(f"OpenCV could not encode a frame of shape {rgb.shape}")
    return data.tobytes(), suffix
