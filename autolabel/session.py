"""Session folders (DESIGN.md's input contract): opening and validating one, and its masks.

:func:`open_session` checks a folder and preprocesses raw ``frames/`` into ``views/`` when
it has no views yet; :class:`MaskSource` gives a chunk's masks, the session's own where it
has them, else the segmenter's.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .conventions import DIGITS, HANDS, VIEWS
from .errors import ImageReadError, MaskError, SessionError
from .io import list_images, read_json, read_rgb
from .preprocess import FrameError, preprocess_session
from .rig import Rig, check_rig, load_rig
from .segment import BackgroundSkinSegmenter, load_masks, run_segmenter
from .touches import FrameTouches, session_touches

__all__ = ["FrameInputs", "MaskSource", "Session", "SessionError", "open_session"]

#: Frames among which the built-in segmenter's background frames are chosen, when the
#: session names none (a bound on memory: the candidates of a view are held at once).
BACKGROUND_CANDIDATES = 128


@dataclass(frozen=True)
class Session:
    """A validated session folder (DESIGN.md's input contract).

    Attributes
    ----------
    path : the folder, absolute.
    name : its name, the dataset's ``session`` column.
    rig : its cameras and phone (``rig.json``).
    hand, digit : whose finger (``session.json`` or the caller).
    stems : every frame, in time order (those of ``bad_frames`` included).
    fps : frames per second (``session.json``, default 30).
    no_finger_frames : frames the session names as showing no finger (background frames).
    has_masks : whether the session has external masks (``masks/`` or ``masks.npz``).
    bad_frames : frames that cannot be used, with the reason (a raw frame that could not be
        read or has another size): they get a rejected row, not a fit.
    touches : the touch at each frame (``touches.csv``, :mod:`autolabel.touches`), or None
        where the session has no touch log.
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
    bad_frames: Mapping[str, str] = field(default_factory=dict)
    touches: FrameTouches | None = None


def open_session(path, hand: str | None = None, digit: str | None = None, preprocess: bool = True,
                 progress: Callable[[int, int | None], None] | None = None) -> Session:
    """Validate a session folder; cut raw ``frames/`` into ``views/``, completing what is missing.

    Parameters
    ----------
    path : the session folder.
    hand, digit : override ``session.json``.
    preprocess : run :func:`~autolabel.preprocess.preprocess_session` on raw ``frames/``. It
        skips the frames whose views are already written, so an interrupted preprocessing
        is completed here, and frames it cannot use become :attr:`Session.bad_frames`.
    progress : called as ``progress(frames_done, total)`` while preprocessing
        (:func:`~autolabel.preprocess.preprocess_session`).

    Raises
    ------
    SessionError, RigError
        naming the file: missing or malformed ``rig.json``/``session.json``, a rig whose views
        cannot be the two mirrors', no frames, views that belong to no raw frame, masks for
        one view only, a ``touches.csv`` or ``frame_times.csv`` that cannot be read (naming the
        line). A frame with a view missing is a bad frame, not an error.
    """
    path = Path(path)
    if not path.is_dir():
        raise SessionError(f"{path}: session folder not found")
    rig = load_rig(path / "rig.json")
    check_rig(rig, str(path / "rig.json"))
    meta = _session_json(path / "session.json")
    hand = hand or meta.get("hand")
    digit = digit or meta.get("digit")
    if hand not in HANDS:
        raise SessionError(f"{path}: hand must be 'left' or 'right' (give --hand or session.json 'hand'), got {hand!r}")
    if digit not in DIGITS:
        raise SessionError(
            f"{path}: digit must be 'thumb' or 'index' (give --digit or session.json 'digit'), got {digit!r}")
    views_dir, frames_dir = path / "views", path / "frames"
    bad: dict[str, str] = {}
    if preprocess and frames_dir.exists():
        failures: list[FrameError] = []
        preprocess_session(path, rig, progress=progress, on_error=failures.append)
        bad = {f.stem: str(f) for f in failures if f.stem is not None}
    stems = {}
    for v in VIEWS:
        folder = views_dir / v
        if not folder.is_dir():
            raise SessionError(f"{folder}: missing view folder (a session needs frames/ or views/rear and views/top)")
        stems[v] = set(list_images(folder))
    seen = set.union(*stems.values())
    for v in VIEWS:  # a frame with a view missing is one bad frame, not a bad session
        for s in seen - stems[v]:
            bad.setdefault(s, f"{views_dir / v / s}.png: view missing")
    if frames_dir.is_dir():
        raw = list_images(frames_dir)
        stray = sorted(seen - set(raw))
        if raw and stray:
            raise SessionError(f"{views_dir}: views {stray[:5]} belong to no frame of {frames_dir} (views of another "
                               "capture?): remove views/ to cut them again from the frames")
    all_stems = tuple(sorted(seen | set(bad)))
    if not all_stems:
        raise SessionError(f"{views_dir}: the session has no frames")
    has_masks = (path / "masks.npz").is_file() or (path / "masks").is_dir()
    if (path / "masks").is_dir():
        present = [v for v in VIEWS if (path / "masks" / v).is_dir()]
        if len(present) != len(VIEWS):
            missing = [v for v in VIEWS if v not in present]
            raise SessionError(f"{path / 'masks'}: has {present or 'no view folders'} but not {missing}: give every "
                               "view's masks, or remove masks/ to use a segmenter")
    fps = meta.get("fps", 30.0)
    return Session(
        path.absolute(), path.name, rig, hand, digit, all_stems, fps,
        tuple(meta.get("no_finger_frames", ())), has_masks, bad, session_touches(path, all_stems, fps, rig.phone),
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


@dataclass(frozen=True)
class FrameInputs:
    """What the front end reads of some frames.

    Attributes
    ----------
    images : ``{view: {stem: (H, W, 3) uint8 RGB}}`` for the frames whose views could be read.
    masks : ``{view: {stem: (H, W) bool}}`` for every frame asked for (empty where none).
    problems : ``{stem: reason}`` for frames whose view or mask file cannot be used.
    """

    images: Mapping[str, Mapping[str, np.ndarray]]
    masks: Mapping[str, Mapping[str, np.ndarray]]
    problems: Mapping[str, str]


class MaskSource:
    """Masks of a session by stem: external masks when the session has them, else a segmenter's.

    Every frame's view images are read (the segmenter needs them, the dataset's exports and
    report will), so a view or mask file that cannot be used is found here and costs only its
    frame: :meth:`masks` reports it as a problem instead of raising.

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
        #: Why the default segmenter cannot serve this session (every frame is then rejected
        #: with it): its background model would hold the finger or a changing scene.
        self.failure = ""
        if not session.has_masks:
            seg = segmenter or BackgroundSkinSegmenter()
            if isinstance(seg, BackgroundSkinSegmenter) and seg.backgrounds is None:
                # Background model from the frames the session names as empty, else chosen among
                # up to BACKGROUND_CANDIDATES frames spread over the whole session (empty frames
                # are often a few in a row, anywhere).
                stems = [st for st in session.stems if st not in session.bad_frames]
                every = stems[:: max(1, -(-len(stems) // BACKGROUND_CANDIDATES))]
                for v in VIEWS:
                    names = list(session.no_finger_frames) or list(every)
                    images, _ = self._views(v, names)
                    if not images:
                        raise SessionError(f"{session.path / 'views' / v}: none of the frames {names[:5]} can be read "
                                           "to fit the background model")
                    imgs = np.stack(list(images.values()))
                    frames = list(range(len(imgs))) if session.no_finger_frames else None
                    try:
                        seg = seg.fit(imgs, v, frames=frames, strict=True)
                    except MaskError as e:
                        self.failure = f"{session.path / 'views' / v}: the built-in segmenter cannot be used: {e}"
                        break
            self.segmenter = seg

    def _views(self, view: str, stems: Sequence[str]) -> tuple[dict[str, np.ndarray], dict[str, str]]:
        """Read the view images of ``stems`` that exist and have the rig's size; say why the others cannot be used."""
        w, h = self.session.rig[view].image_size
        images, problems = {}, {}
        for s in stems:
            if s in self.session.bad_frames:
                problems[s] = self.session.bad_frames[s]
                continue
            path = self.session.path / "views" / view / f"{s}.png"
            try:
                image = read_rgb(path)
            except ImageReadError as e:
                problems[s] = str(e)
                continue
            if image.shape[:2] != (h, w):
                problems[s] = f"{path}: view is {image.shape[1]}×{image.shape[0]}, rig.json says {w}×{h}"
                continue
            images[s] = image
        return images, problems

    def masks(self, stems: Sequence[str]) -> tuple[Mapping[str, Mapping[str, np.ndarray]], Mapping[str, str]]:
        """Masks of ``stems`` and the frames that cannot be used.

        Returns
        -------
        (masks, problems) : ``{view: {stem: (H, W) bool}}`` (a frame without a mask file gets an
            empty mask), and ``{stem: reason}`` for frames whose view or mask file cannot be used
            (their masks are empty).
        """
        got = self.read(stems)
        return got.masks, got.problems

    def read(self, stems: Sequence[str]) -> FrameInputs:
        """Read the view images, masks and problems of ``stems`` (:class:`FrameInputs`)."""
        out, problems, seen = {}, {}, {}
        for v in VIEWS:
            w, h = self.session.rig[v].image_size
            images, bad = self._views(v, stems)
            seen[v] = images
            problems.update(bad)
            if self.failure:
                problems.update({s: self.failure for s in stems if s not in problems})
                images = {}
            if self.segmenter is None:
                got = load_masks(self.session.path, v, list(images), (w, h), problems)
            else:
                good = list(images)
                got = {}
                if good:
                    got = dict(zip(good, run_segmenter(self.segmenter, np.stack([images[s] for s in good]), v),
                                   strict=True))
            out[v] = {s: np.asarray(got.get(s, np.zeros((h, w), bool)), bool) for s in stems}
        return FrameInputs(seen, out, problems)
