"""Session folders (DESIGN.md's input contract): opening and validating one, and its masks.

:func:`open_session` checks a folder and preprocesses raw ``frames/`` into ``views/`` when
it has no views yet; :class:`MaskSource` gives a chunk's masks, the session's own where it
has them, else the segmenter's.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .conventions import DIGITS, HANDS, VIEWS
from .errors import MaskError, SessionError
from .io import list_images, read_json, read_rgb
from .preprocess import preprocess_session
from .rig import Rig, load_rig
from .segment import BackgroundSkinSegmenter, load_masks, run_segmenter

__all__ = ["MaskSource", "Session", "SessionError", "open_session"]


@dataclass(frozen=True)
class Session:
    """A validated session folder (DESIGN.md's input contract).

    Attributes
    ----------
    path : the folder, absolute.
    name : its name, the dataset's ``session`` column.
    rig : its cameras and phone (``rig.json``).
    hand, digit : whose finger (``session.json`` or the caller).
    stems : the frames, in time order.
    fps : frames per second (``session.json``, default 30).
    no_finger_frames : frames the session names as showing no finger (background frames).
    has_masks : whether the session has external masks (``masks/`` or ``masks.npz``).
    """

    path: Path
    name: str
    rig: Rig
    hand: str
    digit: str
    stems: tuple[str, ...]
    fps: float = 30.0
    no_finger_frames: tuple[str, ...] = ()
    has_masks: bool = False


def open_session(path, hand: str | None = None, digit: str | None = None, preprocess: bool = True) -> Session:
    """Validate a session folder; preprocess raw ``frames/`` into ``views/`` when needed.

    Parameters
    ----------
    path : the session folder.
    hand, digit : override ``session.json``.
    preprocess : run :func:`~autolabel.preprocess.preprocess_session` on raw ``frames/``
        when the session has no ``views/`` yet.

    Raises
    ------
    SessionError, RigError
        naming the file: missing or malformed ``rig.json``/``session.json``, no frames,
        stems that differ between the views.
    """
    path = Path(path)
    if not path.is_dir():
        raise SessionError(f"{path}: session folder not found")
    rig = load_rig(path / "rig.json")
    meta = _session_json(path / "session.json")
    hand = hand or meta.get("hand")
    digit = digit or meta.get("digit")
    if hand not in HANDS:
        raise SessionError(f"{path}: hand must be 'left' or 'right' (give --hand or session.json 'hand'), got {hand!r}")
    if digit not in DIGITS:
        raise SessionError(
            f"{path}: digit must be 'thumb' or 'index' (give --digit or session.json 'digit'), got {digit!r}")
    views_dir = path / "views"
    if preprocess and (path / "frames").is_dir() and not all((views_dir / v).is_dir() for v in VIEWS):
        preprocess_session(path, rig)
    stems = {}
    for v in VIEWS:
        folder = views_dir / v
        if not folder.is_dir():
            raise SessionError(f"{folder}: missing view folder (a session needs frames/ or views/rear and views/top)")
        stems[v] = tuple(list_images(folder))
    if stems["rear"] != stems["top"]:
        only_r = sorted(set(stems["rear"]) - set(stems["top"]))[:5]
        only_t = sorted(set(stems["top"]) - set(stems["rear"]))[:5]
        raise SessionError(
            f"{views_dir}: frame stems differ between views (only in rear: {only_r}, only in top: {only_t})")
    if not stems["rear"]:
        raise SessionError(f"{views_dir}: the session has no frames")
    has_masks = (path / "masks.npz").is_file() or all((path / "masks" / v).is_dir() for v in VIEWS)
    return Session(
        path.absolute(), path.name, rig, hand, digit, stems["rear"], meta.get("fps", 30.0),
        tuple(meta.get("no_finger_frames", ())), has_masks,
    )


def _session_json(path: Path) -> dict:
    """Read and validate an optional ``session.json`` (errors name the file and field)."""
    if not path.is_file():
        return {}
    meta = read_json(path, SessionError)
    if not isinstance(meta, dict):
        raise SessionError(f"{path}: expected a JSON object, got {type(meta).__name__}")
    for key, allowed in (("hand", HANDS), ("digit", DIGITS)):
        if key in meta and meta[key] not in allowed:
            raise SessionError(f"{path}: {key} must be one of {allowed}, got {meta[key]!r}")
    if "fps" in meta:
        fps = meta["fps"]
        if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0 or fps == float("inf"):
            raise SessionError(f"{path}: fps must be a positive number, got {fps!r}")
        meta["fps"] = float(fps)
    empty = meta.get("no_finger_frames", [])
    if not isinstance(empty, list) or not all(isinstance(x, str) for x in empty):
        raise SessionError(f"{path}: no_finger_frames must be a list of frame stems (strings), got {empty!r}")
    return meta


class MaskSource:
    """Masks of a session by stem: external masks when the session has them, else a segmenter's.

    Parameters
    ----------
    session : the session.
    segmenter : a :class:`~autolabel.segment.Segmenter` for sessions without masks (default
        :class:`~autolabel.segment.BackgroundSkinSegmenter`, fitted here on the session's
        no-finger frames, or on frames it chooses).
    """

    def __init__(self, session: Session, segmenter: Callable | None = None):
        self.session = session
        self.segmenter = None
        if not session.has_masks:
            seg = segmenter or BackgroundSkinSegmenter()
            if isinstance(seg, BackgroundSkinSegmenter) and seg.backgrounds is None:
                # Background model from the frames the session names as empty, else chosen.
                step = 4
                for v in VIEWS:
                    every = session.stems[: step * seg.max_background_frames : step]
                    names = list(session.no_finger_frames) or list(every)
                    imgs = np.stack([read_rgb(session.path / "views" / v / f"{s}.png") for s in names])
                    frames = list(range(len(names))) if session.no_finger_frames else None
                    seg = seg.fit(imgs, v, frames=frames)
            self.segmenter = seg

    def masks(self, stems: Sequence[str]) -> dict[str, dict[str, np.ndarray]]:
        """``{view: {stem: (H, W) bool}}``; a stem without a mask file gets an empty mask."""
        out = {}
        for v in VIEWS:
            w, h = self.session.rig[v].image_size
            if self.segmenter is None:
                got = load_masks(self.session.path, v, list(stems), (w, h))
            else:
                imgs = np.stack([read_rgb(self.session.path / "views" / v / f"{s}.png") for s in stems])
                if imgs.shape[1:3] != (h, w):
                    raise MaskError(f"{self.session.path / 'views' / v}: views are {imgs.shape[2]}×{imgs.shape[1]}, "
                                    f"rig says {w}×{h}")
                got = dict(zip(stems, run_segmenter(self.segmenter, imgs, v), strict=True))
            out[v] = {s: np.asarray(got.get(s, np.zeros((h, w), bool)), bool) for s in stems}
        return out
