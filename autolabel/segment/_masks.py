"""External masks (``SESSION/masks/<view>/<stem>.png`` or ``masks.npz``) and checks of a mask."""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..conventions import MIN_FINGER_AREA_PX
from ..errors import MaskError
from ..io import ImageReadError, list_images, read_mask

__all__ = ["MASKS_DIR", "MASKS_NPZ", "MaskQuality", "MaskWarning", "check_mask", "is_no_finger", "load_masks"]

MASKS_DIR = "masks"
MASKS_NPZ = "masks.npz"


class MaskWarning(UserWarning):
    """A mask that is usable but suspicious (e.g. several large regions); names the frame."""


def _fmt_size(shape: Sequence[int]) -> str:
    return f"{shape[1]}×{shape[0]}"


def load_masks(
    session_dir: str | os.PathLike,
    view: str,
    stems: Sequence[str] | None = None,
    size: tuple[int, int] | None = None,
    problems: dict[str, str] | None = None,
) -> dict[str, np.ndarray]:
    """External masks of one view, by frame stem.

    Parameters
    ----------
    session_dir : the session folder. Masks come from ``SESSION/masks/<view>/<stem>.png``
        (any image format; nonzero in any colour channel = finger), or from
        ``SESSION/masks.npz`` holding ``stems`` (N,) strings and one ``(N, H, W)`` array per
        view (``rear``, ``top``; nonzero = finger). Having both is an error.
    view : ``"rear"`` or ``"top"``.
    stems : the frames wanted; ``None`` for all. Frames without a mask are simply absent
        from the result (a few hundred hand-drawn masks may cover part of a session).
    size : expected ``(w, h)`` of the view (its camera's ``image_size``); ``None`` skips
        the check.
    problems : where given, a mask file that cannot be used (unreadable, the wrong size) is
        left out of the result and its message stored here by stem, instead of raised: one
        bad file then costs its frame, not the session.

    Returns
    -------
    ``{stem: (H, W) bool}`` in stem order; empty when the session has no masks for the view.

    Raises
    ------
    MaskError
        Naming the file (and key) when a mask is unreadable, has the wrong size (expected vs
        actual ``w×h``), or the npz is malformed.
    """
    session = Path(session_dir)
    folder, npz = session / MASKS_DIR, session / MASKS_NPZ
    if folder.is_dir() and npz.is_file():
        raise MaskError(f"{session}: both {MASKS_DIR}/ and {MASKS_NPZ} exist; keep one source of masks")
    want = None if stems is None else list(stems)
    if npz.is_file():
        masks = _masks_from_npz(npz, view, want)
    else:
        masks = _masks_from_folder(folder / view, want, problems)
    if size is not None:
        expected = (int(size[1]), int(size[0]))
        for stem, (mask, where) in list(masks.items()):
            if mask.shape != expected:
                message = (f"{where}: mask is {_fmt_size(mask.shape)}, expected {_fmt_size(expected)} (w×h) "
                           f"for view {view!r}")
                if problems is None:
                    raise MaskError(message)
                problems[stem] = message
                del masks[stem]
    return {stem: masks[stem][0] for stem in sorted(masks)}


def _masks_from_folder(
    folder: Path, want: list[str] | None, problems: dict[str, str] | None = None
) -> dict[str, tuple[np.ndarray, str]]:
    try:
        files = list_images(folder)
    except ImageReadError as e:
        raise MaskError(str(e)) from None
    out = {}
    for stem in (files if want is None else want):
        path = files.get(stem)
        if path is None:
            continue
        try:
            out[stem] = (read_mask(path), str(path))
        except ImageReadError as e:
            if problems is None:
                raise MaskError(str(e)) from None
            problems[stem] = str(e)
    return out


def _masks_from_npz(path: Path, view: str, want: list[str] | None) -> dict[str, tuple[np.ndarray, str]]:
    try:
        with np.load(path, allow_pickle=False) as data:
            if view not in data.files:
                return {}
            if "stems" not in data.files:
                raise MaskError(f"{path}: no 'stems' array (have {data.files})")
            stems, stack = data["stems"], data[view]
    except MaskError:
        raise
    except (OSError, ValueError) as e:  # not a zip, or object arrays (pickle refused)
        raise MaskError(f"{path}: unreadable ({e})") from None
    if stems.ndim != 1 or stems.dtype.kind not in "US":
        raise MaskError(f"{path}['stems']: expected a 1-D array of strings, got {stems.dtype} {stems.shape}")
    if stack.ndim != 3 or stack.shape[0] != stems.shape[0]:
        raise MaskError(f"{path}[{view!r}]: expected (N, H, W) with N = {stems.shape[0]} stems, got {stack.shape}")
    index = {str(s): i for i, s in enumerate(stems.astype(str))}
    if len(index) != len(stems):
        raise MaskError(f"{path}['stems']: repeated stems")
    return {stem: (stack[index[stem]] != 0, f"{path}[{view!r}][{stem}]")
            for stem in (index if want is None else want) if stem in index}


def _components(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Labels ``(H, W)``, areas ``(K,)`` and centroids ``(K, 2)`` (x, y) of 8-connected regions."""
    _, labels, stats, centroids = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    return labels, stats[1:, cv2.CC_STAT_AREA], centroids[1:]


def is_no_finger(mask: np.ndarray, min_area_px: int = MIN_FINGER_AREA_PX) -> bool:
    """Whether a mask shows no finger: no connected region of at least ``min_area_px`` px.

    Parameters
    ----------
    mask : ``(H, W)`` array, nonzero = finger.
    min_area_px : smallest region that counts as a finger (scattered specks do not add up).

    Returns
    -------
    ``True`` for an empty or speck-only mask.
    """
    m = (np.asarray(mask) != 0).astype(np.uint8)
    # Its regions all lie in its bounding box: labelling that alone costs the finger's pixels, not the view's.
    x, y, w, h = cv2.boundingRect(m)
    if w == 0:
        return True
    _, areas, _ = _components(m[y : y + h, x : x + w])
    return not np.any(areas >= min_area_px)


@dataclass(frozen=True)
class MaskQuality:
    """Flags of one mask; a flagged mask is still returned, never an exception.

    Attributes
    ----------
    stem, view : the frame and view.
    area_px : finger pixels in the mask.
    n_large : connected regions of at least ``min_area_px``.
    no_finger : no such region (:func:`is_no_finger`).
    warning : empty when fine; else a message naming the frame.
    """

    stem: str
    view: str
    area_px: int
    n_large: int
    no_finger: bool
    warning: str = ""

    @property
    def ok(self) -> bool:
        """Whether the mask raised no warning."""
        return not self.warning


def check_mask(mask: np.ndarray, stem: str, view: str, min_area_px: int = MIN_FINGER_AREA_PX,
               warn: bool = True) -> MaskQuality:
    """Flag a mask with several large regions (the fit expects one finger per view).

    Parameters
    ----------
    mask : ``(H, W)``, nonzero = finger.
    stem, view : name the frame in the record and the warning.
    min_area_px : regions at least this large count.
    warn : also issue the message as a :class:`MaskWarning`.

    Returns
    -------
    :class:`MaskQuality`.
    """
    mask = np.asarray(mask) != 0
    _, areas, _ = _components(mask)
    large = np.sort(areas[areas >= min_area_px])[::-1]
    message = ""
    if large.size > 1:
        message = (f"{view}/{stem}: {large.size} separate regions of ≥ {min_area_px} px "
                   f"(areas {', '.join(str(int(a)) for a in large)}); expected one finger")
        if warn:
            warnings.warn(MaskWarning(message), stacklevel=2)
    return MaskQuality(stem, view, int(mask.sum()), int(large.size), large.size == 0, message)
