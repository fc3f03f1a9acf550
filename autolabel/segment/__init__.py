"""Finger masks per view (paper 3.2.1): external masks first, a built-in segmenter otherwise.

The paper segments the distal phalanx with a fine-tuned BASNet. Here any segmenter plugs in:

- **External masks** are first-class input: ``SESSION/masks/<view>/<stem>.png`` (nonzero =
  finger) or ``SESSION/masks.npz`` (:func:`load_masks`).
- **Any callable** with the :class:`Segmenter` signature ``(views (N, H, W, 3) uint8, view)
  -> (N, H, W) bool`` drops in; a learned model is wrapped in a few lines (see
  :class:`Segmenter`), and :func:`run_segmenter` checks what it returns.
- **Learned**: :class:`NetworkSegmenter`, a small U-Net in equinox that
  :func:`train_segmenter` fits on a few hundred masks (:func:`load_samples` reads them from
  session folders), with augmentation for what changes in a capture (screen content, skin
  tone, light, noise, compression), its outline snapped to the full-resolution view by
  :func:`refine_boundary`; :func:`save_segmenter` / :func:`load_segmenter` keep it
  in one versioned ``.npz`` file (:data:`MODEL_FORMAT`); :func:`write_session_masks` writes
  a session's ``masks/`` with it.
- **Built-in**: :class:`BackgroundSkinSegmenter`, a per-pixel background model fitted on
  the session's frames without a finger, weighted by a skin-colour prior. It needs a static
  background and a few frames without the finger; where that does not hold, give masks.

A mask here is the whole visible finger; :mod:`autolabel.tips` cuts it down to the distal
phalanx around the detected tip. Masks are ``bool`` arrays ``(H, W)``; sizes ``(w, h)``.

One concept per private module: ``_masks`` (external masks, mask checks), ``_background``
(the built-in background/skin segmenter), ``_network`` (the U-Net, its segmenter and model
file), ``_train`` (training data, augmentation, loss, optimiser), ``_refine`` (a mask's boundary
snapped to the image).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..settings import to_dict
from ._background import (
    BackgroundModel,
    BackgroundSkinSegmenter,
    choose_background_frames,
    fit_background,
    skin_likelihood,
)
from ._masks import MASKS_DIR, MASKS_NPZ, MaskQuality, MaskWarning, check_mask, is_no_finger, load_masks
from ._network import (
    MODEL_FORMAT,
    NetworkSegmenter,
    NetworkSettings,
    UNet,
    hysteresis_mask,
    load_segmenter,
    read_model_header,
    save_segmenter,
    weights_sha256,
    write_session_masks,
)
from ._refine import refine_boundary
from ._train import (
    AugmentSettings,
    Sample,
    TrainReport,
    TrainSettings,
    augment,
    load_samples,
    mask_iou,
    segmentation_loss,
    train_segmenter,
)

__all__ = [
    "MASKS_DIR", "MASKS_NPZ", "MODEL_FORMAT", "AugmentSettings", "BackgroundModel", "BackgroundSkinSegmenter",
    "MaskQuality", "MaskWarning", "NetworkSegmenter", "NetworkSettings", "Sample", "Segmenter", "TrainReport",
    "TrainSettings", "UNet", "augment", "check_mask", "choose_background_frames", "describe_segmenter",
    "fit_background", "hysteresis_mask", "is_no_finger", "load_masks", "load_samples", "load_segmenter", "mask_iou",
    "read_model_header", "refine_boundary", "run_segmenter", "save_segmenter", "segmentation_loss",
    "skin_likelihood", "train_segmenter", "write_session_masks",
]


@runtime_checkable
class Segmenter(Protocol):
    """Anything that turns a stack of view images into finger masks.

    ``segmenter(views, view) -> masks`` with ``views`` a ``uint8`` array ``(N, H, W, 3)``
    (RGB, time order, one view of consecutive frames), ``view`` its name (``"rear"`` or
    ``"top"``, so one model may behave per view) and ``masks`` an ``(N, H, W)`` array,
    nonzero = finger. A learned model drops in as a function::

        def basnet(views, view):
            prob = my_model.predict(views.astype(np.float32) / 255)   # (N, H, W) in [0, 1]
            return prob > 0.5

    and so does :class:`BackgroundSkinSegmenter`. Use :func:`run_segmenter` to call one:
    it checks the shape and converts to ``bool``.
    """

    def __call__(self, views: np.ndarray, view: str) -> np.ndarray:
        """Return the ``(N, H, W)`` masks of ``views``, nonzero = finger."""
        ...


def run_segmenter(segmenter: Segmenter, views: np.ndarray, view: str) -> np.ndarray:
    """Call a segmenter and check its answer.

    Parameters
    ----------
    segmenter : any :class:`Segmenter` callable.
    views : ``(N, H, W, 3)`` ``uint8`` RGB view images.
    view : the view name.

    Returns
    -------
    ``(N, H, W)`` ``bool`` masks.

    Raises
    ------
    ValueError
        Naming the segmenter when the masks do not have shape ``(N, H, W)``.
    """
    views = np.asarray(views)
    if views.ndim != 4 or views.shape[-1] != 3:
        raise ValueError(f"views must be (N, H, W, 3), got {views.shape}")
    masks = np.asarray(segmenter(views, view))
    if masks.shape != views.shape[:3]:
        raise ValueError(f"segmenter {segmenter!r} returned masks of shape {masks.shape} for "
                         f"views {views.shape}; expected {views.shape[:3]}")
    return masks.astype(bool, copy=False)


def describe_segmenter(segmenter: Segmenter | None) -> dict[str, Any]:
    """Say what makes a session's masks, as JSON types: what a dataset records, and a resume compares.

    ``None`` is the default :class:`BackgroundSkinSegmenter`. The built-in segmenter is its
    settings (``{"kind": "built-in", ...}``, without the fitted backgrounds), a
    :class:`NetworkSegmenter` its weights' SHA-256, ``refine_px`` and ``grow_above`` (``{"kind": "model",
    ...}``), any other callable its type (``{"kind": "custom", "type": ...}``).
    """
    segmenter = BackgroundSkinSegmenter() if segmenter is None else segmenter
    if isinstance(segmenter, BackgroundSkinSegmenter):
        fields = [f.name for f in dataclasses.fields(segmenter) if f.compare]
        return {"kind": "built-in", **{name: to_dict(getattr(segmenter, name)) for name in fields}}
    if isinstance(segmenter, NetworkSegmenter):
        return {"kind": "model", "weights_sha256": weights_sha256(segmenter.net), "refine_px": segmenter.refine_px,
                "grow_above": segmenter.grow_above}
    kind = type(segmenter)
    return {"kind": "custom", "type": f"{kind.__module__}.{kind.__qualname__}"}
