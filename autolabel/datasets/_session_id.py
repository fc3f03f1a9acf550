"""Session ids: what identifies a session's rows in a dataset, stable across runs and machines.

A session folder's name is unique only within one run (``s01`` of two captures, two days).
The default id is the folder name and a short hash of what the labels are made from: the
parsed ``rig.json`` and ``session.json`` (as canonical JSON, so reformatting a file keeps
the id), the frame stems, the hand and digit labelled, and the frames themselves: the names
and sizes of the files in ``frames/`` (else ``views/``) and the bytes of the first, middle
and last one (a calibrated rig is often copied into every session of a phone, and frame
stems repeat; what the camera saw does not). Nothing that copying changes (times, place)
counts, so the same capture gets the same id wherever it lies, and ``--resume`` and merges
recognise it; two different sessions that share a folder name do not collide.
``autolabel label --session-id`` chooses an id instead.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..errors import DatasetError, SessionError, SettingsError
from ._schema import canonical_json

__all__ = ["assign_session_ids", "check_session_id", "default_session_id", "session_id_of"]

_HASH_CHARS = 8
_SAMPLE_BYTES = 1 << 16  # of each sampled frame file (a video's first 64 KiB)


def _json_or_none(path: Path):
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        raise DatasetError(f"{path}: not valid JSON, cannot derive the session id") from None


def _frame_files(folder: Path) -> dict[str, Any]:
    """List a session's frame files (names, sizes) and hash the bytes of the first, middle and last one."""
    source = folder / "frames" if (folder / "frames").is_dir() else folder / "views"
    found = source.rglob("*") if source.is_dir() else ()
    files = sorted(p for p in found if p.is_file() and not p.name.startswith("."))
    sample = hashlib.sha1()
    for path in dict.fromkeys([files[0], files[len(files) // 2], files[-1]] if files else []):
        with open(path, "rb") as f:
            sample.update(f.read(_SAMPLE_BYTES))
    return {"files": [[p.relative_to(source).as_posix(), p.stat().st_size] for p in files],
            "sample": sample.hexdigest()}


def default_session_id(folder: str | os.PathLike, stems: Sequence[str], hand: str, digit: str) -> str:
    """``<folder name>-<8 hex digits>``: the session's default id (module docstring).

    Parameters
    ----------
    folder : the session folder (``rig.json``, the optional ``session.json`` and the frame
        files are read).
    stems : its frame stems in time order (:attr:`autolabel.session.Session.stems`).
    hand, digit : what is labelled (``session.json``'s, or the overrides).

    Examples
    --------
    >>> default_session_id("captures/day1/s01", ["000000", "000001"], "right", "index")  # doctest: +SKIP
    's01-5d41402a'
    """
    folder = Path(folder)
    content = {
        "rig": _json_or_none(folder / "rig.json"),
        "session": _json_or_none(folder / "session.json"),
        "frames": [str(s) for s in stems],
        "frame_files": _frame_files(folder),
        "hand": hand,
        "digit": digit,
    }
    digest = hashlib.sha1(canonical_json(content).encode()).hexdigest()[:_HASH_CHARS]
    return f"{folder.absolute().name}-{digest}"


def check_session_id(session_id: str, where: str = "session id") -> str:
    """Return ``session_id`` if usable (non-empty, no path separator or control character); else raise."""
    if not isinstance(session_id, str) or not session_id.strip():
        raise DatasetError(f"{where}: must be a non-empty string, got {session_id!r}")
    if any(c in session_id for c in "/\\") or any(ord(c) < 32 for c in session_id):
        raise DatasetError(f"{where}: {session_id!r} must not hold a path separator or a control character")
    return session_id


def session_id_of(session: Any) -> str:
    """Return the default id of an opened session (any object with ``path``, ``stems``, ``hand``, ``digit``)."""
    return default_session_id(session.path, session.stems, session.hand, session.digit)


def assign_session_ids(sessions: Sequence[Any], given: Sequence[str] | None = None) -> dict[Path, str]:
    """Map each opened session's folder to its id: ``given`` in order, else :func:`session_id_of`.

    Raises
    ------
    SettingsError
        ``given`` does not hold one id per session, or an id is not usable.
    SessionError
        two sessions would get one id (the same folder twice, or a copy of it), naming both.
    """
    if given is not None and len(given) != len(sessions):
        raise SettingsError(f"{len(given)} session id(s) given for {len(sessions)} session(s); give one per session")
    ids = [check_session_id(i, "--session-id") for i in given] if given is not None else [
        session_id_of(s) for s in sessions]
    folders: dict[str, Path] = {}
    for s, sid in zip(sessions, ids, strict=True):
        if sid in folders:
            raise SessionError(f"{folders[sid]} and {s.path} have the same session id {sid!r} (the same folder twice, "
                               "or a copy of it?); give each its own --session-id")
        folders[sid] = Path(s.path)
    by_path = {Path(s.path): sid for s, sid in zip(sessions, ids, strict=True)}
    if len(by_path) != len(sessions):
        raise SessionError(f"a session folder is given twice: {[str(s.path) for s in sessions]}")
    return by_path
