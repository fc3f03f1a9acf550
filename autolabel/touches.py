"""Touch events: where the phone says the finger meets the screen, matched to frames.

A session may hold ``touches.csv`` (DESIGN.md, "Touches"): one row per touch event, in time
order, under a header that names the columns::

    time_s,x_px,y_px,action,pointer
    1.033333,512.400,1403.000,down,0
    1.066667,514.000,1401.200,move,0
    1.200000,515.100,1400.700,up,0

``x_px, y_px`` are screen pixels (:class:`~autolabel.rig.PhoneGeometry`, the screen upright);
``action`` is ``down``, ``move`` or ``up``; ``pointer`` (optional, default 0) tells
simultaneous touches apart; other columns are ignored. ``frame`` (a frame stem) may stand
instead of ``time_s``, and wins where a file has both. Frame ``k`` of a session (its stems
in order) is at ``k / fps`` seconds, or at the time ``frame_times.csv`` (``frame,time_s``,
every frame) gives it; ``time_s`` counts on that clock. A pointer is down at a frame from
its ``down`` (included) to its ``up`` (excluded), at the position interpolated between the
events of its stroke around the frame's time (:func:`frame_touches`). A frame counts as
touched when exactly one pointer is down: with two, which one is the labelled finger is not
known.

The label's side is its **contact point** (:func:`contact_point`), where the posed phalanx
mesh meets the screen plane ``z = 0``: its height is that of the mesh's lowest point, and
its position the centre of pressure of a pad pressed :data:`CONTACT_DEPTH_MM` into the
screen, so that it moves continuously as the mesh rolls from one vertex onto the next.
:func:`touch_errors` compares it with the touch: the in-plane distance and the height above
the screen (0 for a finger that touches).
"""

from __future__ import annotations

import csv
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .errors import SessionError
from .rig import PhoneGeometry

__all__ = [
    "ACTIONS", "CONTACT_DEPTH_MM", "FrameTouches", "TouchLog", "TouchSummary", "contact_point", "frame_times",
    "frame_touches", "read_touches", "session_touches", "summarize_touches", "touch_errors",
]

#: Touch actions, as ``touches.csv`` spells them.
ACTIONS = ("down", "move", "up")
#: How deep (mm) the rigid mesh is taken to press into the screen for its contact point: the
#: vertices within this of the lowest one are the contact patch, weighted by their depth in it.
CONTACT_DEPTH_MM = 1.0
#: Events this close to a frame's time (s, or frames for a frame-keyed log) count as at it.
_TOLERANCE = 1e-4


def contact_point(vertices):
    """Find the contact point ``(..., 3)`` of posed meshes ``(..., V, 3)`` (phone frame, mm) with the plane ``z = 0``.

    ``z`` is the lowest vertex's height; ``x, y`` are the mean of the vertices within
    :data:`CONTACT_DEPTH_MM` of it, each weighted by how far within. The weights vanish
    continuously at the patch's edge, so the point is continuous in the pose. NumPy arrays
    give a NumPy result, JAX arrays (traced ones included) a JAX one.

    Examples
    --------
    >>> contact_point(np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 2.5], [5.0, 5.0, 9.0]]))
    array([0.33333333, 0.        , 2.        ])
    """
    xp = jnp if isinstance(vertices, jax.Array) else np
    z = vertices[..., 2]
    low = z.min(-1, keepdims=True)
    w = xp.maximum(CONTACT_DEPTH_MM - (z - low), 0.0)
    xy = (w[..., None] * vertices[..., :2]).sum(-2) / w.sum(-1, keepdims=True)
    return xp.concatenate([xy, low], -1)


def touch_errors(contact_mm, touch_mm) -> tuple[np.ndarray, np.ndarray]:
    """In-plane distance and height (mm) of contact points ``(..., 3)`` from touch points ``(..., 3)``.

    Returns
    -------
    (error, height) : ``‖contact_xy − touch_xy‖`` and ``contact_z − touch_z`` (the touch lies on
        the screen), NaN where either point is missing.
    """
    c, t = np.asarray(contact_mm, np.float64), np.asarray(touch_mm, np.float64)
    return np.linalg.norm(c[..., :2] - t[..., :2], axis=-1), c[..., 2] - t[..., 2]


@dataclass(frozen=True)
class TouchLog:
    """The events of a ``touches.csv``, in file order (``M`` events).

    Attributes
    ----------
    path : the file.
    key : ``"time_s"`` or ``"frame"``: what :attr:`when` counts.
    when : ``(M,)`` each event's time (s), or its frame's position among the session's stems.
    xy_px : ``(M, 2)`` screen pixels.
    action : ``(M,)`` one of :data:`ACTIONS`.
    pointer : ``(M,)`` pointer ids.
    line : ``(M,)`` each event's line in the file (the header is line 1).
    """

    path: Path
    key: str
    when: np.ndarray
    xy_px: np.ndarray
    action: tuple[str, ...]
    pointer: np.ndarray
    line: np.ndarray


def _rows(path: Path, required: Sequence[str], alternatives: Sequence[str] = ()) -> tuple[list[str], list]:
    """Header and ``(line, {column: text})`` rows of a CSV file; errors name the file."""
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.reader(f)
            header = [h.strip() for h in next(reader, [])]
            rows = [(reader.line_num, r) for r in reader if any(c.strip() for c in r)]
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise SessionError(f"{path}: cannot be read as CSV: {e}") from None
    if not header:
        columns = ([" or ".join(alternatives)] if alternatives else []) + list(required)
        raise SessionError(f"{path}: line 1: empty file; expected a header row ({','.join(columns)})")
    missing = [c for c in required if c not in header]
    if alternatives and not any(c in header for c in alternatives):
        missing.append(" or ".join(alternatives))
    if missing:
        raise SessionError(f"{path}: line 1: header lacks {', '.join(missing)} (has {','.join(header)})")
    out = []
    for line, r in rows:
        if len(r) != len(header):
            raise SessionError(f"{path}: line {line}: {len(r)} fields, the header has {len(header)}")
        out.append((line, {h: c.strip() for h, c in zip(header, r, strict=True)}))
    return header, out


def _number(text: str, path: Path, line: int, column: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise SessionError(f"{path}: line {line}: {column} is {text!r}, not a number") from None
    if not np.isfinite(value):
        raise SessionError(f"{path}: line {line}: {column} is {text!r}, not a finite number")
    return value


def read_touches(path: str | os.PathLike, stems: Sequence[str], screen_size_px: tuple[int, int]) -> TouchLog:
    """Read and check a ``touches.csv`` (module docstring) for a session with frames ``stems``.

    Raises
    ------
    SessionError
        naming the file and line: a missing column, a field that is not a number, a point
        off the screen, an unknown action, a frame the session does not have, events out of
        time order, a ``move`` or ``up`` of a pointer that is not down, a second ``down``.
    """
    path = Path(path)
    header, rows = _rows(path, ("x_px", "y_px", "action"), ("frame", "time_s"))
    key = "frame" if "frame" in header else "time_s"
    position = {s: k for k, s in enumerate(stems)}
    w, h = screen_size_px
    when, xy, actions, pointers, lines = [], [], [], [], []
    down: dict[int, int] = {}  # pointer -> line of its down
    for line, r in rows:
        if key == "frame":
            if r["frame"] not in position:
                raise SessionError(f"{path}: line {line}: frame {r['frame']!r} is not a frame of the session")
            t = float(position[r["frame"]])
        else:
            t = _number(r["time_s"], path, line, "time_s")
            if t < 0:
                raise SessionError(f"{path}: line {line}: time_s is {t}, before the first frame")
        if when and t < when[-1]:
            raise SessionError(f"{path}: line {line}: {key} goes back in time (rows must be in time order)")
        x, y = (_number(r[c], path, line, c) for c in ("x_px", "y_px"))
        if not (-0.5 <= x <= w - 0.5 and -0.5 <= y <= h - 0.5):
            raise SessionError(f"{path}: line {line}: ({x:g}, {y:g}) px is off the {w}×{h} px screen of rig.json")
        action = r["action"].lower()
        if action not in ACTIONS:
            raise SessionError(f"{path}: line {line}: action {r['action']!r} is not one of {', '.join(ACTIONS)}")
        text = r.get("pointer", "") or "0"
        if not text.isdigit():
            raise SessionError(f"{path}: line {line}: pointer {text!r} is not a non-negative integer")
        p = int(text)
        if action == "down":
            if p in down:
                raise SessionError(f"{path}: line {line}: pointer {p} goes down again (down since line {down[p]})")
            down[p] = line
        elif p not in down:
            raise SessionError(f"{path}: line {line}: {action} of pointer {p}, which is not down")
        elif action == "up":
            del down[p]
        when.append(t)
        xy.append((x, y))
        actions.append(action)
        pointers.append(p)
        lines.append(line)
    return TouchLog(path, key, np.asarray(when, float), np.asarray(xy, float).reshape(-1, 2), tuple(actions),
                    np.asarray(pointers, int), np.asarray(lines, int))


def frame_times(path: str | os.PathLike, stems: Sequence[str]) -> np.ndarray:
    """Read ``frame_times.csv`` (``frame,time_s``): ``(N,)`` seconds of ``stems``, which it must all list.

    Raises
    ------
    SessionError
        naming the file and line: a frame listed twice or not in the session, a time that
        is not a number or does not increase with the frames, a frame left out.
    """
    path = Path(path)
    _, rows = _rows(path, ("frame", "time_s"))
    position = {s: k for k, s in enumerate(stems)}
    times = np.full(len(stems), np.nan)
    for line, r in rows:
        k = position.get(r["frame"])
        if k is None:
            raise SessionError(f"{path}: line {line}: frame {r['frame']!r} is not a frame of the session")
        if np.isfinite(times[k]):
            raise SessionError(f"{path}: line {line}: frame {r['frame']!r} is listed twice")
        times[k] = _number(r["time_s"], path, line, "time_s")
    missing = [s for s, t in zip(stems, times, strict=True) if not np.isfinite(t)]
    if missing:
        raise SessionError(f"{path}: no time for frame(s) {missing[:5]}")
    if np.any(np.diff(times) <= 0):
        k = int(np.argmax(np.diff(times) <= 0)) + 1
        raise SessionError(f"{path}: frame {stems[k]!r} is not later than frame {stems[k - 1]!r}")
    return times


def frame_touches(log: TouchLog, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each frame's touch: ``(xy_px (N, 2), pointers (N,))`` for frames at ``times`` (the log's unit).

    A pointer is down at a frame from its ``down`` (included) to its ``up`` (excluded); its
    position is interpolated linearly between the events of the stroke before and after the
    frame's time. ``xy_px`` is NaN unless exactly one pointer is down; ``pointers`` counts them.
    """
    times = np.asarray(times, float)
    xy = np.full((len(times), 2), np.nan)
    count = np.zeros(len(times), int)
    for p in np.unique(log.pointer):
        events = np.flatnonzero(log.pointer == p)
        starts = [k for k in events if log.action[k] == "down"]
        for start in starts:
            stroke = events[(events >= start)]
            ends = [k for k in stroke if log.action[k] == "up"]
            stroke = stroke[: np.searchsorted(stroke, ends[0]) + 1] if ends else stroke
            t = log.when[stroke]
            t_up = t[-1] if ends else np.inf
            on = (times >= t[0] - _TOLERANCE) & (times < t_up - _TOLERANCE)
            pts = np.stack([np.interp(times[on], t, log.xy_px[stroke, c]) for c in range(2)], -1)
            count[on] += 1
            xy[on] = pts
    xy[count != 1] = np.nan
    return xy, count


@dataclass(frozen=True)
class FrameTouches:
    """The touch at each frame of a session, frames in session order (``N`` frames).

    Attributes
    ----------
    stems : the session's frames.
    xy_px : ``(N, 2)`` where the one pointer down touches the screen (px), NaN at frames with
        none or several down.
    point_mm : ``(N, 3)`` the same in the phone frame (on the screen plane).
    pointers : ``(N,)`` how many pointers are down.
    source : the ``touches.csv`` they come from.
    """

    stems: tuple[str, ...]
    xy_px: np.ndarray
    point_mm: np.ndarray
    pointers: np.ndarray
    source: Path
    _index: dict = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "_index", {s: k for k, s in enumerate(self.stems)})

    @property
    def touched(self) -> np.ndarray:
        """``(N,)`` frames with exactly one pointer down."""
        return np.all(np.isfinite(self.xy_px), axis=-1)

    def at(self, stem: str) -> np.ndarray:
        """Return the touch point ``(3,)`` mm of frame ``stem`` (NaN where not touched or not a frame)."""
        k = self._index.get(stem)
        return np.full(3, np.nan) if k is None else self.point_mm[k]


def session_touches(folder: str | os.PathLike, stems: Sequence[str], fps: float,
                    phone: PhoneGeometry = PhoneGeometry()) -> FrameTouches | None:
    """Read the touches of the session in ``folder`` (its ``touches.csv``); None when it has none.

    Frame times come from ``frame_times.csv`` where the session has one, else ``k / fps``.

    Raises
    ------
    SessionError
        naming the file and line (:func:`read_touches`, :func:`frame_times`).
    """
    folder = Path(folder)
    path = folder / "touches.csv"
    if not path.is_file():
        return None
    log = read_touches(path, stems, phone.screen_size_px)
    if log.key == "frame":
        times = np.arange(len(stems), dtype=float)
    elif (folder / "frame_times.csv").is_file():
        times = frame_times(folder / "frame_times.csv", stems)
    else:
        times = np.arange(len(stems)) / float(fps)
    xy, count = frame_touches(log, times)
    return FrameTouches(tuple(stems), xy, phone.screen_to_phone(xy), count, path)


@dataclass(frozen=True)
class TouchSummary:
    """How labels agree with their frames' touches (:func:`summarize_touches`).

    Attributes
    ----------
    frames : fitted frames with a touch down.
    accepted : how many of their labels are accepted; the figures below are theirs.
    error_mm, error_p90_mm : median and 90th percentile of the touch error (in the screen's plane).
    height_mm, height_p90_mm : median of the contact point's height above the screen, and 90th
        percentile of its size.
    """

    frames: int
    accepted: int
    error_mm: float
    error_p90_mm: float
    height_mm: float
    height_p90_mm: float

    def line(self) -> str:
        """One line for ``autolabel label``'s summary."""
        head = f"touches: {self.frames} fitted frames with a touch down, {self.accepted} accepted"
        if not self.accepted:
            return head
        return (f"{head}: touch error median {self.error_mm:.2f} mm (90 %: {self.error_p90_mm:.2f}), "
                f"height above the screen median {self.height_mm:+.2f} mm (90 % within ±{self.height_p90_mm:.2f})")


def summarize_touches(error_mm, height_mm, accepted) -> TouchSummary:
    """Summarize the touch errors and heights ``(M,)`` of the fitted frames with a touch down."""
    error_mm, height_mm = np.asarray(error_mm, float), np.asarray(height_mm, float)
    ok = np.asarray(accepted, bool)
    e, h = error_mm[ok], height_mm[ok]
    figures = (np.median(e), np.percentile(e, 90), np.median(h), np.percentile(np.abs(h), 90)) if ok.any() else (
        np.nan,) * 4
    return TouchSummary(len(error_mm), int(ok.sum()), *(float(x) for x in figures))
