"""Merging datasets into one (``autolabel merge A B --out C``).

The sessions of every source go into a new dataset (format 2), chunk by chunk, with their
refined masks copied and their paths made relative to the new dataset's session root. A
session found in several sources (the same session id) is taken once where the copies
agree: chunk by chunk, so complementary halves of one session (labelled on two machines, say)
add up too; where two copies of a chunk differ, the merge refuses before it writes
anything, and names the session, the sources and the first difference. Datasets of format 1
are read and upgraded (their ``session`` names become session ids). The sources must share
their settings (a dataset has one set) and must not disagree in their other metadata (a
session's rig, a digit's mesh). Written by :class:`DatasetWriter`, so a merge is crash-safe
and ``resume`` continues an interrupted one.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from ._reader import _resolve_paths, _upgrade, first_difference, raw_metadata, session_root_of, unfinished_sessions
from ._schema import FORMAT_V1, VIEWS, DatasetError, decode_metadata, union_metadata
from ._writer import (
    MANIFEST,
    PART_GLOB,
    DatasetWriter,
    _differences,
    read_manifest,
    read_session_manifests,
)

__all__ = ["MergeReport", "merge_datasets"]


@dataclass(frozen=True)
class MergeReport:
    """What a merge did.

    Attributes
    ----------
    out : the merged dataset.
    sessions : sessions in it.
    rows : rows written by this merge.
    duplicate_chunks : chunks found in more than one source (with equal rows), written once.
    skipped_chunks : chunks an interrupted merge had written already (``resume``).
    incomplete : session ids whose run had not finished in any source (readers warn).
    """

    out: Path
    sessions: int
    rows: int
    duplicate_chunks: int
    skipped_chunks: int
    incomplete: tuple[str, ...]


@dataclass(frozen=True)
class _Part:
    source: int
    file: Path


def _source(path: str | os.PathLike) -> tuple[Path, dict[str, Any]]:
    path = Path(path).absolute()
    if not (path / MANIFEST).is_file():
        raise DatasetError(f"{path}: merge reads dataset folders (with {MANIFEST}), written by 'autolabel label' "
                           "or 'autolabel merge'")
    return path, read_manifest(path)


def _chunk_id(file: Path) -> tuple[str, int]:
    chunk = decode_metadata(pq.read_schema(file).metadata).get("chunk")
    if not isinstance(chunk, dict) or "session" not in chunk or "chunk" not in chunk:
        raise DatasetError(f"{file}: a part without its chunk id (autolabel.chunk metadata)")
    return str(chunk["session"]), int(chunk["chunk"])


def _read_part(file: Path, root: Path, session_root: Path):
    table = _upgrade(pq.read_table(file)).replace_schema_metadata(None)
    return _resolve_paths(table, root, session_root)


def merge_datasets(
    sources: Sequence[str | os.PathLike],
    out: str | os.PathLike,
    session_root: str | os.PathLike | None = None,
    resume: bool = False,
    durable: bool = True,
) -> MergeReport:
    """Merge dataset folders into a new one (module docstring).

    Parameters
    ----------
    sources : dataset folders (format 2 or 1).
    out : the merged dataset's folder; must not exist (or be empty) unless ``resume``.
    session_root : the folder the merged dataset's ``session_path`` values are relative to;
        default the new dataset's folder.
    resume : continue an interrupted merge into ``out``.
    durable : ``fsync`` every file (:class:`DatasetWriter`).

    Returns
    -------
    MergeReport

    Raises
    ------
    DatasetError
        a source is not a dataset folder, the sources' settings differ, their metadata
        conflict (a session's rig, a digit's mesh), or a session is in two sources with
        different rows; each names the sources and what differs.

    Examples
    --------
    >>> merge_datasets(["host1/D.parquet", "host2/D.parquet"], "all.parquet")  # doctest: +SKIP
    MergeReport(out=PosixPath('all.parquet'), sessions=12, rows=4810, ...)
    """
    out = Path(out).absolute()
    opened = [_source(s) for s in sources]
    if not opened:
        raise DatasetError("merge: no source dataset given")
    paths = [p for p, _ in opened]
    if out in paths:
        raise DatasetError(f"{out}: the merged dataset cannot be one of its sources")
    settings = opened[0][1].get("settings")
    fingerprint = opened[0][1].get("settings_fingerprint")
    merged: dict[str, Any] = {}
    for path, manifest in opened:
        if manifest.get("settings_fingerprint") != fingerprint:
            keys = _differences(settings, manifest.get("settings")) or ["<fingerprint only>"]
            raise DatasetError(f"{paths[0]} and {path} were labelled with different settings (at {', '.join(keys)}); "
                               "a dataset has one set of settings: merge only datasets labelled alike")
        meta = decode_metadata(raw_metadata(path))
        for key in ("settings", "version", "session_root", "chunk", "format"):
            meta.pop(key, None)
        merged, conflicts = union_metadata(merged, meta)
        if conflicts:
            raise DatasetError(f"{path} disagrees with {', '.join(str(p) for p in paths[:paths.index(path)])} at "
                               f"{', '.join(conflicts)} (a session's rig or a digit's mesh; a session id that names "
                               "two different sessions: relabel one with another --session-id)")

    parts: dict[str, dict[int, list[_Part]]] = {}
    complete: set[str] = set()
    for i, (path, manifest) in enumerate(opened):
        v1 = manifest.get("format") == FORMAT_V1
        for file in sorted(path.glob(PART_GLOB)):
            session, chunk = _chunk_id(file)
            parts.setdefault(session, {}).setdefault(chunk, []).append(_Part(i, file))
        unfinished = set(unfinished_sessions(path))
        if v1:
            ids = {s for s in parts if any(p.source == i for c in parts[s].values() for p in c)}
            complete |= set() if unfinished else ids
        else:
            listed = read_session_manifests(path)
            for session in listed:  # a session with no chunk yet still says that its run did not finish
                parts.setdefault(session, {})
            complete |= {s for s in listed if s not in unfinished}

    roots = [(path, session_root_of(path)) for path in paths]
    duplicates = 0
    for session, chunks in sorted(parts.items()):
        for chunk, copies in sorted(chunks.items()):
            if len(copies) < 2:
                continue
            duplicates += len(copies) - 1
            first = _read_part(copies[0].file, *roots[copies[0].source])
            for other in copies[1:]:
                diff = first_difference(first, _read_part(other.file, *roots[other.source]))
                if diff:
                    raise DatasetError(
                        f"session {session!r} is in {paths[copies[0].source]} and in {paths[other.source]} with "
                        f"different rows in chunk {chunk} ({diff}): they are two labellings of one session, or two "
                        "sessions with one id; leave one out, or relabel one with another --session-id"
                    )

    writer = DatasetWriter(out, {**merged, "settings": settings}, resume=resume, durable=durable,
                           sessions=sorted(parts), session_root=session_root)
    rows = skipped = 0
    try:
        for session, chunks in sorted(parts.items()):
            for chunk, copies in sorted(chunks.items()):
                if writer.is_done(session, chunk):
                    skipped += 1
                    continue
                part = copies[0]
                records = _read_part(part.file, *roots[part.source]).to_pylist()
                for row in records:
                    for view in VIEWS:
                        src = row[f"mask_{view}"]
                        if src:
                            data = Path(src).read_bytes()
                            row[f"mask_{view}"] = writer.write_mask_png(session, view, row["frame"], data)
                footer = decode_metadata(pq.read_schema(part.file).metadata)
                extra = {"rig": footer["rig"]} if "rig" in footer else None
                writer.write_chunk(session, chunk, records, metadata=extra)
                rows += len(records)
        writer.finish(sorted(complete & set(parts)))
    finally:
        writer.close()
    incomplete = tuple(sorted(set(parts) - complete))
    return MergeReport(out, len(parts), rows, duplicates, skipped, incomplete)
