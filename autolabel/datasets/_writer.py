"""Incremental, crash-safe dataset writer, of which several may write one dataset at once.

On-disk layout of a dataset ``DATASET.parquet/`` (a directory), format 2::

    DATASET.parquet/
      part-<session_id>-<chunk:06d>.parquet    one file per finished chunk, all columns
      _manifest.json                            format, settings, every writer's metadata, runs
      __sessions/<session_id>.json              a session's finished chunks; whether its run finished
      __masks/<session_id>/<view>/<frame>.png   refined masks (uint8 0/255), paths in mask_rear/top
      __locks/session-<session_id>.lock         held by the process that writes the session
      __locks/dataset.lock                      held while _manifest.json changes
      .<name>.tmp-<host>-<pid>-<random>         only while a file is being written

The parts are flat and un-partitioned: hive directories plus the same column in the files
break a plain ``pyarrow.parquet.read_table(root)``. Every other name is one that each reader
skips: pyarrow, pandas and polars (``*.parquet``) skip names starting with ``_`` or ``.``,
Hugging Face ``datasets`` skips folders starting with ``__`` and files starting with ``.``
(a ``_masks`` folder of PNGs made ``datasets.load_dataset(folder)`` take the dataset for an
image folder). Temporary files start with a dot and do not end in ``.parquet``.

**Several writers.** A session is written by one process at a time: a writer takes the
session's lock (``flock``; the kernel releases it when the process dies, ``kill -9``
included) before it reads the session's manifest, and keeps it until it closes. Holding it,
and only then, it removes that session's leftovers: parts its manifest does not list (a
writer died between the part and the manifest), parts that do not read back whole, the
session's temporary files. Nothing of another session is touched, so a live writer never
loses a file. Parts are published with a hard link that fails if the name is taken, so even
a file system whose locks do not reach other hosts gives an error, never an overwrite; their
names are unique because session ids are (:mod:`autolabel.datasets._session_id`).
``_manifest.json`` changes only under the dataset lock, when a writer starts: the settings
fingerprint must match, the metadata must not conflict (:func:`union_metadata`: ``rig`` per
session and ``mesh`` per digit add up), and the writer appends itself to ``runs``.

**Crashes.** Every file is written to a temporary name in its folder, flushed to disk
(``durable``) and renamed (atomic on POSIX), so a killed process leaves only whole files.
Resuming a session keeps exactly the chunks its manifest lists and that read back whole,
so a chunk is never lost or written twice. A writer that created the dataset and wrote
nothing (an input error before the first chunk) removes it again.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import re
import shutil
import uuid
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from autolabel import __version__

from ..io import (
    FileLock,
    atomic_write_bytes,
    fsync_dir,
    host_name,
    is_stale_temporary,
    lock_holder,
    parse_temporary,
    publish_exclusive,
    read_json,
    temporary_path,
)
from ._paths import relative_path
from ._schema import (
    FORMAT,
    FORMAT_V1,
    VIEWS,
    DatasetError,
    canonical_json,
    decode_metadata,
    encode_metadata,
    rows_to_table,
    settings_fingerprint,
    union_metadata,
)
from ._session_id import check_session_id

MANIFEST = "_manifest.json"
SESSIONS_DIR = "__sessions"
MASKS_DIR = "__masks"
LOCKS_DIR = "__locks"
PART_GLOB = "part-*.parquet"
_OWN_DIRS = (SESSIONS_DIR, MASKS_DIR, LOCKS_DIR)
_PART = re.compile(r"^part-(?P<session>.+)-(?P<chunk>\d{6})\.parquet$")
_INFO_KEYS = ("session", "session_path", "hand", "digit")

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]")


def safe_name(name: str) -> str:
    """Return a file-name-safe, collision-free form of a session or frame name.

    Names made only of ``[A-Za-z0-9._-]`` (not starting with a dot) are kept; any other
    name is sanitised and suffixed with 8 hex digits of its SHA-1, so that ``"a b"`` and
    ``"a_b"`` do not collide and ``".."`` cannot escape the dataset directory.
    """
    name = str(name)
    cleaned = _UNSAFE.sub("_", name)
    cleaned = re.sub(r"^\.+", lambda m: "_" * len(m.group()), cleaned)
    if cleaned == name and name:
        return name
    return f"{cleaned}-{hashlib.sha1(name.encode()).hexdigest()[:8]}"


def part_name(session: str, chunk: int) -> str:
    """``part-<session_id>-<chunk:06d>.parquet``; injective because the chunk has no dash."""
    return f"part-{safe_name(session)}-{int(chunk):06d}.parquet"


def part_session(name: str) -> str | None:
    """Return the (safe) session id in a part file name, ``None`` for another name."""
    m = _PART.match(name)
    return m["session"] if m else None


def _fsync_file(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def _atomic_write_table(table, path: Path, durable: bool = True) -> None:
    """Write a part under a temporary name and publish it; a part already there is an error."""
    tmp = temporary_path(path)
    try:
        pq.write_table(table, tmp)
        if durable:
            _fsync_file(tmp)
        try:
            publish_exclusive(tmp, path)
        except FileExistsError:
            raise DatasetError(
                f"{path}: written meanwhile by another process; the file system's locks do not "
                "reach all writers (NFS without lock daemon?): write each session from one process"
            ) from None
    finally:
        tmp.unlink(missing_ok=True)
    if durable:
        fsync_dir(path.parent)


def read_manifest(root: Path) -> dict[str, Any]:
    """Read the parsed ``_manifest.json`` of a dataset directory (format 2 or 1); :class:`DatasetError` if absent."""
    path = Path(root) / MANIFEST
    if not path.is_file():
        raise DatasetError(f"{root}: not an autolabel dataset (no {MANIFEST})")
    manifest = read_json(path, DatasetError)
    found = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
    if found not in (FORMAT, FORMAT_V1):
        raise DatasetError(f"{path}: format {found!r}, expected {FORMAT!r} (or the older {FORMAT_V1!r})")
    return manifest


def session_manifest_path(root: Path, session: str) -> Path:
    """``__sessions/<session_id>.json`` of a dataset."""
    return Path(root) / SESSIONS_DIR / f"{safe_name(session)}.json"


def read_session_manifests(root: Path) -> dict[str, dict[str, Any]]:
    """Every session manifest of a format-2 dataset, by session id."""
    out = {}
    folder = Path(root) / SESSIONS_DIR
    for path in sorted(folder.glob("*.json")) if folder.is_dir() else ():
        entry = read_json(path, DatasetError)
        if not isinstance(entry, dict) or "session_id" not in entry:
            raise DatasetError(f"{path}: not a session manifest")
        out[str(entry["session_id"])] = entry
    return out


def _differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    """Dotted keys at which two JSON values differ."""
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for key in sorted(set(old) | set(new)):
            where = f"{prefix}.{key}" if prefix else str(key)
            if key not in old or key not in new:
                out.append(where)
            else:
                out.extend(_differences(old[key], new[key], where))
        return out
    return [] if canonical_json(old) == canonical_json(new) else [prefix or "<value>"]


def _is_temporary(name: str) -> bool:
    return name.startswith(".") and ".tmp-" in name


def _reads_back(path: Path, rows: int) -> bool:
    """Whether a part file is there, whole (its footer reads) and holds ``rows`` rows."""
    try:
        return path.is_file() and pq.read_metadata(path).num_rows == rows
    except (OSError, ValueError):  # pyarrow's ArrowInvalid is a ValueError
        return False


def _session_infos(sessions) -> dict[str, dict[str, Any]]:
    if sessions is None:
        return {}
    if isinstance(sessions, Mapping):
        return {str(k): dict(v or {}) for k, v in sessions.items()}
    return {str(s): {} for s in sessions}


@dataclass
class _Session:
    """A session this writer holds: its lock and its manifest."""

    lock: FileLock
    manifest: dict[str, Any] = field(default_factory=dict)


class DatasetWriter:
    """Writes a dataset directory one finished chunk at a time (layout and guarantees: module docstring).

    Parameters
    ----------
    root : the dataset directory, e.g. ``out/DATASET.parquet``; created if absent.
    metadata : this writer's key-value metadata, ``{"rig": {session_id: dict}, "mesh":
        {digit: dict}, "settings": dict}`` (dicts become JSON; keys are stored as
        ``autolabel.<key>``; ``autolabel.version`` is added). ``settings`` is fingerprinted:
        every writer of a dataset needs the same fingerprint. The dataset's metadata is the
        union of its writers' (:func:`union_metadata`); a conflict is an error.
    resume : continue an existing dataset (its unfinished sessions, or new sessions beside
        those of other writers, live or not) instead of refusing to touch it.
    durable : also ``fsync`` every file, so that finished chunks survive a power cut; a
        killed process needs only the atomic renames. Masks are synced in one batch before
        the chunk that refers to them is committed (about 1 ms per mask here, against 5 ms
        one by one).
    sessions : the session ids this writer writes, claimed at once (each is locked, its
        finished chunks read and its leftovers removed); or ``{session_id: {"session": name,
        "session_path": folder, "hand": ..., "digit": ...}}``, which also refuses a session
        folder that the dataset holds under another id already. Other sessions are claimed
        when first named.
    session_root : the folder that rows' ``session_path`` is stored relative to (absolute
        paths are made relative to it); default the dataset directory. A dataset has one:
        a writer that joins adopts it, and giving another is an error.

    Raises
    ------
    DatasetError
        ``root`` exists and is not empty and ``resume`` is false; or on resume, it is not an
        autolabel dataset, or its settings, other metadata or session root differ (the keys
        are named); or a session is being written by another live process.

    Examples
    --------
    >>> with DatasetWriter("out/DATASET.parquet", {"settings": {"chunk": 64}}, resume=True,
    ...                    sessions=["s01"]) as w:
    ...     for i, rows in enumerate(chunks):
    ...         if not w.is_done("s01", i):
    ...             w.write_chunk("s01", i, rows)
    """

    def __init__(
        self,
        root: str | os.PathLike,
        metadata: Mapping[str, Any],
        resume: bool = False,
        durable: bool = True,
        sessions: Mapping[str, Mapping[str, Any]] | Iterable[str] | None = None,
        session_root: str | os.PathLike | None = None,
    ):
        self.root = Path(root).absolute()
        self.durable = durable
        self._unsynced_masks: list[Path] = []
        settings = metadata.get("settings", metadata.get("autolabel.settings", {}))
        if isinstance(settings, str):
            settings = json.loads(settings) if settings[:1] in "{[" else settings
        self.settings = settings
        self.fingerprint = settings_fingerprint(self.settings)
        self._metadata = encode_metadata(metadata)
        self.session_root = None if session_root is None else Path(session_root).absolute()
        self._chunks: dict[tuple[str, int], dict[str, Any]] = {}
        self._sessions: dict[str, _Session] = {}
        self._run = {
            "host": host_name(), "pid": os.getpid(), "token": uuid.uuid4().hex[:12], "version": __version__,
            "started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        }
        self._closed = self._created = False
        if self.root.exists() and not self.root.is_dir():
            raise DatasetError(f"{self.root}: exists and is not a directory")
        self._created_dir = not self.root.exists()
        try:
            with self._dataset_lock():
                manifest = self._open_or_create(resume)
                self._remove_stale_temporaries()
                infos = _session_infos(sessions)
                known = read_session_manifests(self.root) if infos else {}
                listing = [p.name for p in self.root.iterdir()] if infos else None
                for session, info in infos.items():
                    self._claim(session, info, known, listing)
                if not self._created:  # a writer that cannot have its sessions does not join
                    self._write_dataset_manifest(manifest)
        except BaseException:
            self._release_locks()
            raise

    # -- the dataset ----------------------------------------------------------------------
    @contextmanager
    def _dataset_lock(self) -> Iterator[None]:
        path = self.root / LOCKS_DIR / "dataset.lock"
        while True:
            lock = FileLock.acquire(path)
            assert lock is not None
            # A writer that removed the dataset meanwhile removed this lock file with it.
            if lock.still_at_path():
                break
            lock.release()
        try:
            yield
        finally:
            lock.release()

    def _open_or_create(self, resume: bool) -> dict[str, Any]:
        """Check and join the dataset's manifest (returned, this run added), or create it (written at once)."""
        path = self.root / MANIFEST
        if path.is_file():
            if not resume:
                raise DatasetError(
                    f"{self.root}: output exists and is not empty; pass resume=True (--resume) to continue it "
                    "(or to add sessions to it), or choose another path"
                )
            manifest = read_manifest(self.root)
            if manifest.get("format") == FORMAT_V1:
                raise DatasetError(
                    f"{path}: format {FORMAT_V1!r}, written by an older autolabel: it reads, but cannot be "
                    f"continued; 'autolabel merge {self.root} --out NEW' copies it into format {FORMAT!r}"
                )
            self._join(manifest)
        else:
            # What a kill during the very first manifest write leaves (temporary files and
            # the lock folder) is as good as empty.
            foreign = sorted(p.name for p in self.root.iterdir() if not _is_temporary(p.name) and p.name != LOCKS_DIR)
            if foreign and resume:
                raise DatasetError(f"{self.root}: not an autolabel dataset (no {MANIFEST}; holds {foreign[:3]})")
            if foreign:
                raise DatasetError(
                    f"{self.root}: output exists and is not empty; pass resume=True (--resume) to continue it, "
                    "or choose another path"
                )
            manifest = {
                "format": FORMAT, "settings_fingerprint": self.fingerprint, "settings": self.settings,
                "metadata": self._metadata,
                "session_root": None if self.session_root is None else str(self.session_root), "runs": [],
            }
            self._created = True
        manifest["runs"] = [*manifest.get("runs", []), self._run]
        if self._created:
            self._write_dataset_manifest(manifest)
        return manifest

    def _write_dataset_manifest(self, manifest: Mapping[str, Any]) -> None:
        atomic_write_bytes(self.root / MANIFEST, json.dumps(manifest, indent=1).encode(), self.durable)

    def _join(self, manifest: dict[str, Any]) -> None:
        if manifest.get("settings_fingerprint") != self.fingerprint:
            keys = _differences(manifest.get("settings"), self.settings) or ["<fingerprint only>"]
            raise DatasetError(
                f"{self.root}: cannot resume, settings differ from the stored ones at "
                f"{', '.join(keys)} (stored fingerprint {manifest.get('settings_fingerprint')}, "
                f"now {self.fingerprint})"
            )
        stored_root = manifest.get("session_root")
        if self.session_root is None:
            self.session_root = Path(stored_root) if stored_root else None
        elif str(self.session_root) != stored_root:
            raise DatasetError(
                f"{self.root}: cannot resume, its session paths are relative to "
                f"{stored_root or 'the dataset folder'}, not {self.session_root}"
            )
        old = decode_metadata(manifest.get("metadata", {}))
        new = decode_metadata(self._metadata)
        # A newer toolkit may finish an older run; the settings were compared above.
        fixed = {k: old[k] for k in ("version", "settings") if k in old}
        merged, conflicts = union_metadata({k: v for k, v in old.items() if k not in fixed},
                                           {k: v for k, v in new.items() if k not in ("version", "settings")})
        if conflicts:
            raise DatasetError(f"{self.root}: cannot resume, metadata differs at {', '.join(conflicts)}")
        manifest["metadata"] = encode_metadata({**merged, **fixed})

    def _remove_stale_temporaries(self) -> None:
        """Remove temporary files whose writer is dead (this host, no such process); others may be live."""
        for folder in (self.root, self.root / SESSIONS_DIR):
            for path in folder.iterdir() if folder.is_dir() else ():
                if is_stale_temporary(path.name):
                    path.unlink(missing_ok=True)

    # -- sessions -------------------------------------------------------------------------
    def _claim(self, session: str, info: Mapping[str, Any] | None = None,
               known: Mapping[str, Mapping[str, Any]] | None = None, listing: list[str] | None = None) -> _Session:
        """Lock a session, read what of it is finished, remove its leftovers; once per session.

        ``known`` (the session manifests) and ``listing`` (the dataset folder's names) save
        reading them again for every session a writer claims at once.
        """
        if session in self._sessions:
            return self._sessions[session]
        check_session_id(session, f"{self.root}: session id")
        lock_path = self.root / LOCKS_DIR / f"session-{safe_name(session)}.lock"
        lock = FileLock.acquire(lock_path, blocking=False)
        if lock is None:
            raise DatasetError(
                f"{self.root}: session {session!r} is being written by another process ({lock_holder(lock_path)}); "
                "one process writes a session at a time: leave it out of this run, or wait for that one to end"
            )
        try:
            path = session_manifest_path(self.root, session)
            stored = read_json(path, DatasetError) if path.is_file() else {}
            chunks = {}
            for entry in stored.get("chunks", []):
                # A listed part that has gone missing or no longer reads back whole is recomputed.
                if _reads_back(self.root / entry["file"], int(entry.get("rows", -1))):
                    chunks[int(entry["chunk"])] = entry
            self._remove_leftovers(session, {e["file"] for e in chunks.values()}, listing)
            info = {k: v for k, v in (info or {}).items() if k in _INFO_KEYS and v not in (None, "")}
            if "session_path" in info:
                info["session_path"] = self._stored_path(str(info["session_path"]))
            self._check_info(session, stored, info, known)
            manifest = {
                "format": FORMAT, "session_id": session, **{k: stored.get(k) for k in _INFO_KEYS}, **info,
                "settings_fingerprint": self.fingerprint, "complete": bool(stored.get("complete", False)),
                "chunks": [chunks[c] for c in sorted(chunks)], "writer": self._run,
            }
            state = self._sessions[session] = _Session(lock, manifest)
            for c, entry in chunks.items():
                self._chunks[(session, c)] = entry
            if manifest != stored:
                self._write_session_manifest(session)
        except BaseException:
            self._sessions.pop(session, None)
            lock.release()
            raise
        return state

    def _check_info(self, session: str, stored: Mapping[str, Any], info: Mapping[str, Any],
                    known: Mapping[str, Mapping[str, Any]] | None) -> None:
        for key in ("hand", "digit"):
            if stored.get(key) and info.get(key) and stored[key] != info[key]:
                raise DatasetError(
                    f"{self.root}: session {session!r} was labelled with {key} {stored[key]!r}, this run says "
                    f"{info[key]!r}; give this run another session id"
                )
        if stored or "session_path" not in info:
            return
        for other, entry in (known if known is not None else read_session_manifests(self.root)).items():
            same = all(entry.get(k) == info.get(k) for k in ("session_path", "hand", "digit"))
            if other != session and same:
                raise DatasetError(
                    f"{self.root}: the session folder {info['session_path']!r} is in this dataset as {other!r}, but "
                    f"this run calls it {session!r} (its rig.json, session.json or frames changed since, or another "
                    "session id was given): label it into another dataset, or give it the session id "
                    f"{other!r} to continue that one"
                )

    def _remove_leftovers(self, session: str, listed: set[str], names: list[str] | None = None) -> None:
        """Delete the session's temporary files and the parts its manifest does not list.

        Called holding the session's lock: whatever of the session is not listed was left
        by a writer that died, and nothing else is touched.
        """
        safe = safe_name(session)
        for name in names if names is not None else [p.name for p in self.root.iterdir()]:
            tmp = parse_temporary(name)
            if part_session(tmp.final if tmp else name) == safe and (tmp is not None or name not in listed):
                (self.root / name).unlink(missing_ok=True)
        masks = self.root / MASKS_DIR / safe
        for path in masks.rglob(".*") if masks.is_dir() else ():
            if parse_temporary(path.name) is not None:
                path.unlink(missing_ok=True)
        sessions = self.root / SESSIONS_DIR
        for path in sessions.iterdir() if sessions.is_dir() else ():
            tmp = parse_temporary(path.name)
            if tmp is not None and tmp.final == f"{safe}.json":
                path.unlink(missing_ok=True)

    def _stored_path(self, path: str) -> str:
        """Return a session path as rows store it: relative to the session root, ``/`` separators."""
        if not path:
            return ""
        if os.path.isabs(path):
            return relative_path(path, self.session_root or self.root)
        return Path(path).as_posix()

    def _write_session_manifest(self, session: str) -> None:
        path = session_manifest_path(self.root, session)
        data = json.dumps(self._sessions[session].manifest, indent=1).encode()
        atomic_write_bytes(path, data, self.durable)

    def _release_locks(self) -> None:
        for state in self._sessions.values():
            state.lock.release()

    # -- state ----------------------------------------------------------------------------
    def done_chunks(self) -> set[tuple[str, int]]:
        """Return the finished ``(session_id, chunk)`` pairs of the sessions this writer holds."""
        return set(self._chunks)

    def is_done(self, session: str, chunk: int) -> bool:
        """Whether chunk ``chunk`` of ``session`` is finished (skip it on resume); claims the session."""
        self._check_open()
        self._claim(str(session))
        return (str(session), int(chunk)) in self._chunks

    def _check_open(self) -> None:
        if self._closed:
            raise DatasetError(f"{self.root}: writer is closed")

    def _sync_masks(self) -> None:
        # A chunk must never be on disk before the masks its rows point to.
        if self.durable and self._unsynced_masks:
            for path in self._unsynced_masks:
                _fsync_file(path)
            for folder in {p.parent for p in self._unsynced_masks}:
                fsync_dir(folder)
        self._unsynced_masks.clear()

    # -- writing --------------------------------------------------------------------------
    def write_chunk(
        self,
        session: str,
        chunk_index: int,
        rows: Iterable[Mapping[str, Any]],
        metadata: Mapping[str, Any] | None = None,
    ) -> Path:
        """Validate ``rows`` and write them as one part file, then record the chunk.

        Parameters
        ----------
        session : the session id; every row's ``session_id`` must equal it.
        chunk_index : non-negative chunk number within the session.
        rows : rows as from :func:`make_row` (may be empty: the chunk is still recorded).
            Absolute ``session_path`` values are stored relative to the session root.
        metadata : per-file additions, e.g. ``{"rig": ...}`` of this session.

        Returns
        -------
        Path
            The part file.
        """
        self._check_open()
        session, chunk_index = str(session), int(chunk_index)
        if chunk_index < 0:
            raise DatasetError(f"{self.root}: chunk index must be >= 0, got {chunk_index}")
        state = self._claim(session)
        if (session, chunk_index) in self._chunks:
            raise DatasetError(
                f"{self.root}: chunk {chunk_index} of session {session!r} is already written "
                "(check is_done() before computing it)"
            )
        rows = list(rows)
        table = rows_to_table(rows)
        others = set(table.column("session_id").to_pylist()) - {session}
        if others:
            raise DatasetError(f"{self.root}: chunk of session {session!r} holds rows of {sorted(others)}")
        stored = [self._stored_path(p) for p in table.column("session_path").to_pylist()]
        table = table.set_column(table.schema.get_field_index("session_path"), table.schema.field("session_path"),
                                 pa.array(stored, pa.string()))
        names = table.column("session").to_pylist()
        file_meta = dict(self._metadata)
        if metadata:
            file_meta.update(encode_metadata(metadata))
        file_meta["autolabel.format"] = FORMAT
        file_meta["autolabel.chunk"] = canonical_json(
            {"session": session, "session_name": names[0] if names else None, "chunk": chunk_index})
        if self.session_root is not None:
            file_meta["autolabel.session_root"] = str(self.session_root)
        table = table.replace_schema_metadata(file_meta)
        for view in VIEWS:
            for rel in table.column(f"mask_{view}").to_pylist():
                if rel and not (self.root / rel).is_file():
                    raise DatasetError(f"{self.root / rel}: refined mask named by a row does not exist")
        path = self.root / part_name(session, chunk_index)
        self._sync_masks()
        _atomic_write_table(table, path, self.durable)
        entry = {"session": session, "chunk": chunk_index, "file": path.name, "rows": table.num_rows}
        self._chunks[(session, chunk_index)] = entry
        manifest = state.manifest
        if rows:
            first = rows[0]
            for key in _INFO_KEYS:
                if not manifest.get(key):
                    manifest[key] = self._stored_path(str(first[key])) if key == "session_path" else first[key]
        manifest["chunks"] = sorted([*manifest["chunks"], entry], key=lambda e: e["chunk"])
        manifest["complete"] = False
        self._write_session_manifest(session)
        return path

    def mask_path(self, session: str, view: str, frame: str) -> str:
        """Where the refined mask of ``(session_id, view, frame)`` goes, relative to the root.

        Returns
        -------
        str
            ``__masks/<session_id>/<view>/<frame>.png`` (POSIX separators), the value for the
            ``mask_rear``/``mask_top`` column.
        """
        if view not in VIEWS:
            raise DatasetError(f"view {view!r} is not one of {VIEWS}")
        return f"{MASKS_DIR}/{safe_name(session)}/{view}/{safe_name(frame)}.png"

    def write_mask(self, session: str, view: str, frame: str, mask: np.ndarray) -> str:
        """Write a refined mask atomically as a 0/255 PNG.

        Parameters
        ----------
        mask : ``(H, W)`` bool or integer array; nonzero = finger.

        Returns
        -------
        str
            The relative path (:meth:`mask_path`) to store in the row.
        """
        mask = np.asarray(mask)
        if mask.ndim != 2:
            raise DatasetError(f"mask of {session}/{view}/{frame}: expected (H, W), got {mask.shape}")
        ok, png = cv2.imencode(".png", np.where(mask != 0, 255, 0).astype(np.uint8))
        if not ok:
            raise DatasetError(f"{self.root / self.mask_path(session, view, frame)}: PNG encoding failed")
        return self.write_mask_png(session, view, frame, png.tobytes())

    def write_mask_png(self, session: str, view: str, frame: str, png: bytes) -> str:
        """Write an encoded mask PNG as it is (e.g. copied from another dataset); returns its relative path."""
        self._check_open()
        self._claim(str(session))
        rel = self.mask_path(session, view, frame)
        path = self.root / rel
        atomic_write_bytes(path, png, durable=False)
        self._unsynced_masks.append(path)
        return rel

    def finish(self, sessions: Iterable[str] | None = None) -> None:
        """Mark sessions complete (every chunk of their run written) and close the writer.

        Parameters
        ----------
        sessions : the session ids whose run finished; default every session this writer holds.
        """
        self._check_open()
        for session in self._sessions if sessions is None else sessions:
            state = self._sessions.get(str(session)) or self._claim(str(session))
            if not state.manifest["complete"]:
                state.manifest["complete"] = True
                self._write_session_manifest(str(session))
        self.close(_finished=True)

    def close(self, _finished: bool = False) -> None:
        """Stop writing; what is on disk is complete up to the last written chunk.

        Without :meth:`finish` the sessions say they are incomplete (resume them to complete
        them); a writer that created the dataset and wrote nothing removes it again, unless
        another writer has joined it meanwhile.
        """
        if self._closed:
            return
        self._sync_masks()
        self._closed = True
        try:
            if self._created and not self._chunks and not _finished:
                self._remove_if_untouched()
        finally:
            self._release_locks()

    def _remove_if_untouched(self) -> None:
        with self._dataset_lock():
            try:
                runs = read_manifest(self.root).get("runs", [])
            except DatasetError:
                return
            others = [r for r in runs if r.get("token") != self._run["token"]]
            mine = {safe_name(s) for s in self._sessions}
            foreign_sessions = [p for p in (self.root / SESSIONS_DIR).glob("*.json") if p.stem not in mine]
            if others or foreign_sessions or any(self.root.glob(PART_GLOB)):
                return
            if self._created_dir:
                shutil.rmtree(self.root, ignore_errors=True)
                return
            (self.root / MANIFEST).unlink(missing_ok=True)
            for name in _OWN_DIRS:
                shutil.rmtree(self.root / name, ignore_errors=True)

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, *exc) -> None:
        # Leaving the block normally means every chunk was written; an exception leaves it incomplete.
        if exc_type is None and not self._closed:
            self.finish()
        else:
            self.close()
