"""Incremental, crash-safe dataset writer.

On-disk layout of a dataset ``DATASET.parquet/`` (a directory)::

    DATASET.parquet/
      part-<session>-<chunk:06d>.parquet   one file per finished chunk, all columns incl. session
      _manifest.json                       finished (session, chunk) pairs, settings, metadata
      _masks/<session>/<view>/<frame>.png  refined masks (uint8 0/255), paths in mask_rear/top
      .<name>.tmp-<host>-<pid>-<random>    only while a file is being written

The layout is flat and un-partitioned on purpose: hive directories plus the same column in
the files break a plain ``pyarrow.parquet.read_table(root)``. Names starting with ``_`` or
``.`` are skipped by pyarrow/pandas dataset discovery, which is why the masks live in
``_masks`` (a ``masks`` folder makes ``read_table(root)`` try to parse the PNGs) and why
temporary files start with a dot and do not end in ``.parquet`` (``polars`` globs
``*.parquet``).

Every file is written to a temporary name in the same directory, flushed to disk
(``durable``) and renamed with ``os.replace`` (atomic on POSIX), so a killed process (even
``kill -9``) leaves only whole files. The manifest is rewritten the same way after each chunk. Resuming
removes stale temporary files and parts missing from the manifest; a chunk is then either
listed and complete, or absent and recomputed; a listed part that no longer reads back
whole (a truncated file) is recomputed too. Part names are a function of
``(session, chunk)`` alone, so recomputing a chunk replaces its file: nothing is duplicated.

The manifest says whether the run finished (``"complete"``): a run that stopped early, by a
kill or an error, leaves a dataset that says it is incomplete, which readers warn about
(:func:`~autolabel.datasets.load`), and that ``--resume`` completes. A run that fails before
its first chunk leaves nothing.

One writer per dataset: the manifest is not locked, so run the writer in one process and
farm out only the computation.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow.parquet as pq

from ..io import atomic_write_bytes, fsync_dir, read_json, temporary_path
from ._schema import (
    FORMAT,
    VIEWS,
    DatasetError,
    canonical_json,
    decode_metadata,
    encode_metadata,
    rows_to_table,
    settings_fingerprint,
)

MANIFEST = "_manifest.json"
MASKS_DIR = "_masks"
PART_GLOB = "part-*.parquet"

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
    """``part-<session>-<chunk:06d>.parquet``; injective because the chunk has no dash."""
    return f"part-{safe_name(session)}-{int(chunk):06d}.parquet"


def _fsync_file(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def _atomic_write_table(table, path: Path, durable: bool = True) -> None:
    tmp = temporary_path(path)
    try:
        pq.write_table(table, tmp)
        if durable:
            _fsync_file(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    if durable:
        fsync_dir(path.parent)


def read_manifest(root: Path) -> dict[str, Any]:
    """Read the parsed ``_manifest.json`` of a dataset directory; :class:`DatasetError` if absent."""
    path = Path(root) / MANIFEST
    if not path.is_file():
        raise DatasetError(f"{root}: not an autolabel dataset (no {MANIFEST})")
    manifest = read_json(path, DatasetError)
    found = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
    if found != FORMAT:
        raise DatasetError(f"{path}: format {found!r}, expected {FORMAT!r}")
    return manifest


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


class DatasetWriter:
    """Writes a dataset directory one finished chunk at a time (see the module docstring).

    Parameters
    ----------
    root : the dataset directory, e.g. ``out/DATASET.parquet``; created if absent.
    metadata : dataset-wide key-value metadata, ``{"rig": dict, "mesh": dict, "settings":
        dict}`` (dicts become JSON; keys are stored as ``autolabel.<key>``;
        ``autolabel.version`` is added). ``settings`` is fingerprinted: resuming requires
        the same fingerprint.
    resume : continue an existing dataset instead of refusing to touch it.
    durable : also ``fsync`` every file, so that finished chunks survive a power cut; a
        killed process needs only the atomic renames. Masks are synced in one batch before
        the chunk that refers to them is committed (about 1 ms per mask here, against 5 ms
        one by one).

    Raises
    ------
    DatasetError
        ``root`` exists and is not empty and ``resume`` is false; or on resume, it is not an
        autolabel dataset, or its settings or other metadata differ (the keys are named).

    Examples
    --------
    >>> with DatasetWriter("out/DATASET.parquet", {"settings": {"chunk": 64}}, resume=True) as w:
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
    ):
        self.root = Path(root).absolute()
        self.durable = durable
        self._unsynced_masks: list[Path] = []
        self.settings = metadata.get("settings", metadata.get("autolabel.settings", {}))
        if isinstance(self.settings, str):
            self.settings = json.loads(self.settings) if self.settings[:1] in "{[" else self.settings
        self.fingerprint = settings_fingerprint(self.settings)
        self._metadata = encode_metadata(metadata)
        self._chunks: dict[tuple[str, int], dict[str, Any]] = {}
        self._closed = self._complete = False
        self._created = not self.root.exists()
        if self.root.exists() and not self.root.is_dir():
            raise DatasetError(f"{self.root}: exists and is not a directory")
        # A folder holding only temporary files is what a kill during the first manifest
        # write leaves: nothing was written, so it is as good as empty.
        if self.root.is_dir() and not any(not _is_temporary(p.name) for p in self.root.iterdir()):
            for path in self.root.iterdir():
                path.unlink()
        if self.root.is_dir() and any(self.root.iterdir()):
            if not resume:
                raise DatasetError(
                    f"{self.root}: output exists and is not empty; pass resume=True (--resume) "
                    "to continue it, or choose another path"
                )
            self._resume()
        else:
            self.root.mkdir(parents=True, exist_ok=True)
        # Written at once so that a run killed before its first chunk can still be resumed.
        self._write_manifest()

    # -- resume ---------------------------------------------------------------------------
    def _resume(self) -> None:
        manifest = read_manifest(self.root)
        if manifest.get("settings_fingerprint") != self.fingerprint:
            keys = _differences(manifest.get("settings"), self.settings) or ["<fingerprint only>"]
            raise DatasetError(
                f"{self.root}: cannot resume, settings differ from the stored ones at "
                f"{', '.join(keys)} (stored fingerprint {manifest.get('settings_fingerprint')}, "
                f"now {self.fingerprint})"
            )
        old = decode_metadata(manifest.get("metadata", {}))
        new = decode_metadata(self._metadata)
        for key in sorted(set(old) | set(new)):
            # A newer toolkit may finish an older run; anything else describes the labels.
            if key in ("version", "settings"):
                continue
            diff = _differences(old.get(key), new.get(key))
            if diff:
                where = ", ".join(f"{key}.{d}" if d != "<value>" else key for d in diff)
                raise DatasetError(f"{self.root}: cannot resume, metadata differs at {where}")
        for entry in manifest.get("chunks", []):
            # A listed part that has gone missing or no longer reads back whole is recomputed.
            if _reads_back(self.root / entry["file"], int(entry.get("rows", -1))):
                self._chunks[(entry["session"], int(entry["chunk"]))] = entry
        self._remove_leftovers()

    def _remove_leftovers(self) -> None:
        """Delete temporary files and parts the manifest does not list (a run died between them)."""
        listed = {e["file"] for e in self._chunks.values()}
        for path in self.root.rglob(".*.tmp-*"):
            path.unlink()
        for path in self.root.glob(PART_GLOB):
            if path.name not in listed:
                path.unlink()

    # -- state ----------------------------------------------------------------------------
    def done_chunks(self) -> set[tuple[str, int]]:
        """Return the finished ``(session, chunk)`` pairs."""
        return set(self._chunks)

    def is_done(self, session: str, chunk: int) -> bool:
        """Whether chunk ``chunk`` of ``session`` is finished (skip it on resume)."""
        return (str(session), int(chunk)) in self._chunks

    def _write_manifest(self) -> None:
        chunks = sorted(self._chunks.values(), key=lambda e: (e["session"], e["chunk"]))
        manifest = {
            "format": FORMAT,
            "settings_fingerprint": self.fingerprint,
            "settings": self.settings,
            "metadata": self._metadata,
            "complete": self._complete,
            "chunks": chunks,
        }
        atomic_write_bytes(self.root / MANIFEST, json.dumps(manifest, indent=1).encode(), self.durable)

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
        session : session name; every row's ``session`` must equal it.
        chunk_index : non-negative chunk number within the session.
        rows : rows as from :func:`make_row` (may be empty: the chunk is still recorded).
        metadata : per-file additions, e.g. ``{"rig": ...}`` of this session where sessions
            differ.

        Returns
        -------
        Path
            The part file.
        """
        if self._closed:
            raise DatasetError(f"{self.root}: writer is closed")
        session, chunk_index = str(session), int(chunk_index)
        if chunk_index < 0:
            raise DatasetError(f"{self.root}: chunk index must be >= 0, got {chunk_index}")
        if self.is_done(session, chunk_index):
            raise DatasetError(
                f"{self.root}: chunk {chunk_index} of session {session!r} is already written "
                "(check is_done() before computing it)"
            )
        file_meta = dict(self._metadata)
        if metadata:
            file_meta.update(encode_metadata(metadata))
        file_meta["autolabel.chunk"] = canonical_json({"session": session, "chunk": chunk_index})
        rows = list(rows)
        table = rows_to_table(rows, file_meta)
        others = set(table.column("session").to_pylist()) - {session}
        if others:
            raise DatasetError(f"{self.root}: chunk of session {session!r} holds rows of {sorted(others)}")
        for view in VIEWS:
            for rel in table.column(f"mask_{view}").to_pylist():
                if rel and not (self.root / rel).is_file():
                    raise DatasetError(f"{self.root / rel}: refined mask named by a row does not exist")
        path = self.root / part_name(session, chunk_index)
        self._sync_masks()
        _atomic_write_table(table, path, self.durable)
        self._chunks[(session, chunk_index)] = {
            "session": session, "chunk": chunk_index, "file": path.name, "rows": table.num_rows,
        }
        self._write_manifest()
        return path

    def mask_path(self, session: str, view: str, frame: str) -> str:
        """Where the refined mask of ``(session, view, frame)`` goes, relative to the root.

        Returns
        -------
        str
            ``_masks/<session>/<view>/<frame>.png`` (POSIX separators), the value for the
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
        rel = self.mask_path(session, view, frame)
        path = self.root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        ok, png = cv2.imencode(".png", np.where(mask != 0, 255, 0).astype(np.uint8))
        if not ok:
            raise DatasetError(f"{path}: PNG encoding failed")
        atomic_write_bytes(path, png.tobytes(), durable=False)
        self._unsynced_masks.append(path)
        return rel

    def finish(self) -> None:
        """Mark the dataset complete (every chunk of the run written) and close the writer."""
        self._complete = True
        self.close()

    def close(self) -> None:
        """Stop writing; what is on disk is complete up to the last written chunk.

        Without :meth:`finish` the dataset says it is incomplete (resume it to complete
        it); a writer that created the folder and wrote no chunk removes it again.
        """
        if self._closed:
            return
        self._sync_masks()
        self._closed = True
        if self._created and not self._chunks and not self._complete:
            shutil.rmtree(self.root, ignore_errors=True)
            return
        self._write_manifest()

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, *exc) -> None:
        # Leaving the block normally means every chunk was written; an exception leaves it incomplete.
        if exc_type is None:
            self.finish()
        else:
            self.close()
