"""Reading datasets: whole tables, numpy arrays, metadata and training batches.

Every function takes a dataset directory (as written by :class:`DatasetWriter` or
:func:`~autolabel.datasets.merge_datasets`), a folder of parquet files (a sharded
:func:`export_parquet`), a single ``.parquet`` file (an export, or one part), or a list of
these, read as one: rows sorted by ``(session, session_id, index, digit)``; a session in two
of them counts once where its rows agree and is an error where they do not. Arrays follow
one layout, shared with the npz export::

    rotation     (N, 3, 3) float32   row-major, mesh frame -> phone frame
    translation  (N, 3)    float32   mm
    tip          (N, 3)    float32   mm, phone frame
    tip_2d       (N, 2, 2) float32   px, [view (rear, top), (u, v)]; NaN when not found
    class        (N,)      int64     index into CLASS_NAMES = (no_finger, thumb, index)
    images       (N, 2, H, W, 3) uint8  RGB, [view (rear, top)]        (with_images only)
    masks        (N, 2, H, W)    uint8  1 = finger, 0 elsewhere or absent (with_images only)
    has_mask     (N, 2)    bool      whether a refined mask exists       (with_images only)

plus every column of :data:`SCHEMA` under its own name (``tip_2d_rear`` (N, 2), ``iou_rear``
(N,), ...). Strings are fixed-width numpy unicode arrays (``dtype.kind == "U"``), never
object arrays, so that the same dict can be saved to npz without pickle.

Paths come back absolute: ``session_path`` resolved against the dataset's session root, or
against ``root`` where the caller gives one (sessions moved to another place or machine);
``mask_rear``/``mask_top`` against the dataset folder (:mod:`autolabel.datasets._paths`).
The files themselves hold them relative.
"""

from __future__ import annotations

import json
import os
import struct
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from ..io import read_mask as read_bool_mask
from ..io import read_rgb
from ._paths import resolve_path
from ._schema import (
    CLASS_NAMES,
    EVIDENCE_COLUMNS,
    FORMAT_V1,
    SCHEMA,
    VIEWS,
    DatasetError,
    decode_metadata,
    encode_metadata,
    union_metadata,
)
from ._writer import MANIFEST, PART_GLOB, read_manifest, read_session_manifests

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_SORT_KEYS = ("session", "session_id", "index", "digit")
#: Columns that say where things are, not what was labelled: they differ between copies of a session.
PATH_COLUMNS = ("session_path", "mask_rear", "mask_top")

Source = str | os.PathLike
Sources = Source | Sequence[Source]


# -- files ---------------------------------------------------------------------------------
def _resolve(path: Source) -> Path:
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such dataset directory or parquet file")
    return path


def _sources(path: Sources) -> list[Path]:
    """Return the datasets that ``path`` names: one, or each of a list."""
    if isinstance(path, (str, os.PathLike)):
        return [_resolve(path)]
    paths = [_resolve(p) for p in path]
    if not paths:
        raise DatasetError("no dataset given (an empty list)")
    return paths


def _roots(root, n: int) -> list[Source | None]:
    if root is None or isinstance(root, (str, os.PathLike)):
        return [root] * n
    roots = list(root)
    if len(roots) != n:
        raise DatasetError(f"{len(roots)} roots given for {n} datasets; give one root, or one per dataset")
    return roots


class DatasetWarning(UserWarning):
    """A dataset that reads, but is not what a finished run writes (an interrupted run's)."""


def unfinished_sessions(path: Source) -> list[str]:
    """List the session ids of a dataset directory whose run has not finished (``["*"]``: format 1, all of them)."""
    path = Path(path)
    manifest = read_manifest(path)
    if manifest.get("format") == FORMAT_V1:
        return [] if manifest.get("complete", True) else ["*"]
    return sorted(s for s, m in read_session_manifests(path).items() if not m.get("complete", False))


def part_files(path: Source) -> list[Path]:
    """List the parquet files that make up ``path``: its parts if a directory, else itself.

    Raises
    ------
    DatasetError
        for a directory that is not a dataset (no manifest and no parquet files).

    Warns
    -----
    DatasetWarning
        for a dataset with a session whose run has not finished (interrupted, stopped by an
        error, or still running): its rows are whole, but frames are missing until it is
        resumed.
    """
    path = _resolve(path)
    if not path.is_dir():
        return [path]
    if not (path / MANIFEST).is_file():
        files = sorted(p for p in path.glob("*.parquet") if not p.name.startswith((".", "_")))
        if not files:
            raise DatasetError(f"{path}: not an autolabel dataset (no {MANIFEST} and no parquet files)")
        return files
    files = sorted(path.glob(PART_GLOB))
    unfinished = unfinished_sessions(path)
    if unfinished:
        which = "this dataset" if unfinished == ["*"] else f"session(s) {', '.join(unfinished[:5])}" + (
            f" and {len(unfinished) - 5} more" if len(unfinished) > 5 else "")
        warnings.warn(DatasetWarning(f"{path}: the run that writes {which} has not finished (interrupted, stopped by "
                                     "an error, or still running); resume it (autolabel label ... --resume) to "
                                     "complete it"), stacklevel=3)
    return files


def dataset_root(path: Source) -> Path:
    """Return the folder that relative ``mask_rear``/``mask_top`` paths are resolved against."""
    path = _resolve(path).absolute()
    return path if path.is_dir() else path.parent


def _raw_metadata_one(path: Path) -> dict[str, str]:
    if path.is_dir():
        if (path / MANIFEST).is_file():
            manifest = read_manifest(path)
            out = dict(manifest.get("metadata", {}))
            if manifest.get("session_root"):
                out["autolabel.session_root"] = str(manifest["session_root"])
            return out
        files = part_files(path)
        if not files:
            return {}
        path = files[0]
    meta = pq.read_schema(path).metadata or {}
    return {k.decode(): v.decode() for k, v in meta.items()}


def raw_metadata(path: Sources) -> dict[str, str]:
    """Read the dataset-wide key-value metadata as stored (text values).

    A directory's comes from its manifest (the part files add only their chunk id and
    per-session entries); a file's from its footer. For several datasets, the union of
    theirs (:func:`~autolabel.datasets._schema.union_metadata`), keys on which they
    disagree left out.
    """
    paths = _sources(path)
    if len(paths) == 1:
        return _raw_metadata_one(paths[0])
    merged: dict[str, Any] = {}
    dropped: set[str] = set()
    for p in paths:
        merged, conflicts = union_metadata(merged, decode_metadata(_raw_metadata_one(p)))
        dropped |= {c.split(".")[0] for c in conflicts}
    return encode_metadata({k: v for k, v in merged.items() if k not in dropped})


def metadata(path: Sources, session: str | None = None) -> dict[str, Any]:
    """Read and parse the metadata: ``{"rig": dict, "mesh": dict, "settings": dict, "version": str, ...}``.

    Parameters
    ----------
    path : dataset directory or parquet file (or several: :func:`raw_metadata`).
    session : if given, the metadata of that session's first part file, which includes
        entries the writer added per session (e.g. its own ``rig``); a session id or a
        session (folder) name.
    """
    if session is None:
        return decode_metadata(raw_metadata(path))
    for file in (f for p in _sources(path) for f in part_files(p)):
        meta = decode_metadata(pq.read_schema(file).metadata)
        # The writer names each part's session in its metadata; other files are searched.
        chunk = meta.get("chunk", {})
        owners = {chunk.get("session"), chunk.get("session_name")} - {None}
        if not owners:
            names = pq.read_table(file, columns=["session"])["session"].to_pylist()
            owners = {session} if session in names else set()
        if session in owners:
            return meta
    raise DatasetError(f"{path}: no rows of session {session!r}")


# -- tables --------------------------------------------------------------------------------
def _upgrade(table: pa.Table, columns: Sequence[str] | None = None) -> pa.Table:
    """Give an older table the columns added since: format 2's ``session_id`` (= ``session``), the evidence (NaN).

    ``columns``: the ones asked for (None: all).
    """
    if "session_id" not in table.column_names and "session" in table.column_names:
        at = table.column_names.index("session") + 1
        table = table.add_column(at, SCHEMA.field("session_id"), table.column("session"))
    for name in EVIDENCE_COLUMNS:
        if name not in table.column_names and (columns is None or name in columns):
            table = table.append_column(SCHEMA.field(name), pa.array(np.full(table.num_rows, np.nan, np.float32)))
    return table


def _resolve_paths(table: pa.Table, folder: Path, session_root: Path) -> pa.Table:
    """Make ``session_path`` and the mask paths absolute (module docstring)."""
    for name in PATH_COLUMNS:
        if name not in table.column_names:
            continue
        base = session_root if name == "session_path" else folder
        stored = pc.fill_null(table.column(name), "").to_pylist()
        done = {v: resolve_path(v, base) for v in set(stored)}
        values = [done[v] for v in stored]
        at = table.column_names.index(name)
        table = table.set_column(at, table.schema.field(at), pa.array(values, pa.string()))
    return table


def _session_mask(table: pa.Table, sessions: Sequence[str]) -> pa.Array:
    """Whether each row's ``session_id`` is one of ``sessions``."""
    ids = np.array(pc.fill_null(table.column("session_id"), "").to_pylist(), dtype=str)
    return pa.array(np.isin(ids, np.array(list(sessions), dtype=str)))


def session_root_of(path: Source, root: Source | None = None) -> Path:
    """Return the folder a dataset's relative ``session_path`` values are resolved against.

    ``root`` when given; else the ``session_root`` recorded when the dataset was written;
    else the dataset folder (a single file's folder).
    """
    if root is not None:
        return Path(root).absolute()
    recorded = decode_metadata(_raw_metadata_one(_resolve(path))).get("session_root")
    return Path(recorded) if recorded else dataset_root(path)


def _read_one(path: Path, columns: list[str] | None, accepted_only: bool, root: Source | None) -> pa.Table:
    files = part_files(path)
    if not files:
        table = SCHEMA.empty_table()
        if columns:
            table = table.select([c for c in dict.fromkeys([*columns, *_SORT_KEYS]) if c in table.column_names])
    else:
        dataset = ds.dataset([str(f) for f in files], format="parquet")
        present = dataset.schema.names
        wanted = None
        if columns is not None:
            # Sorting and combining need these, whether or not the caller asked for them.
            wanted = [c for c in dict.fromkeys([*columns, *_SORT_KEYS, "session"]) if c in present]
        accepted = (ds.field("accepted") == True) if accepted_only else None  # noqa: E712
        table = dataset.to_table(columns=wanted, filter=accepted)
    table = _upgrade(table, columns).replace_schema_metadata(None)
    return _resolve_paths(table, dataset_root(path), session_root_of(path, root))


def _sorted(table: pa.Table, keys: Sequence[str] = _SORT_KEYS) -> pa.Table:
    order = [(c, "ascending") for c in keys if c in table.column_names]
    return table.sort_by(order) if order and table.num_rows else table


def _rows_equal(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``(N,)`` whether row ``i`` of ``u`` and ``v`` agree in every element (NaN equal to NaN)."""
    same = u == v
    if u.dtype.kind == "f":
        same |= np.isnan(u) & np.isnan(v)
    return same.reshape(len(u), -1).all(axis=1)


def first_difference(a: pa.Table, b: pa.Table) -> str:
    """Say where two copies of a session's rows differ (path columns aside); ``""`` when they agree.

    Both are compared sorted by ``(index, digit)``; floats bit for bit but NaN equal to NaN.
    """
    a, b = _sorted(a, ("index", "digit")), _sorted(b, ("index", "digit"))
    if a.num_rows != b.num_rows:
        return f"{a.num_rows} rows against {b.num_rows}"
    x, y = table_to_arrays(a), table_to_arrays(b)
    for name in sorted((set(x) & set(y)) - set(PATH_COLUMNS)):
        rows = np.flatnonzero(~_rows_equal(x[name], y[name]))
        if len(rows):
            return f"column {name!r} differs, first at frame {x['frame'][rows[0]] if 'frame' in x else rows[0]}"
    return ""


def _combine(tables: list[pa.Table], paths: list[Path]) -> pa.Table:
    """One table of several datasets' tables: a session found again is dropped if equal, an error if not."""
    seen: dict[str, int] = {}
    keep = []
    for i, table in enumerate(tables):
        ids = set(table.column("session_id").unique().to_pylist()) if "session_id" in table.column_names else set()
        again = sorted(s for s in ids if s in seen)
        for s in again:
            a = tables[seen[s]].filter(_session_mask(tables[seen[s]], [s]))
            diff = first_difference(a, table.filter(_session_mask(table, [s])))
            if diff:
                raise DatasetError(
                    f"session {s!r} is in {paths[seen[s]]} and in {paths[i]} with different rows ({diff}); read "
                    "one of them, or relabel one with another --session-id"
                )
        if again:
            table = table.filter(pa.array(~np.asarray(_session_mask(table, again))))
        for s in ids:
            seen.setdefault(s, i)
        keep.append(table)
    return pa.concat_tables(keep, promote_options="default")


def read_table(
    path: Sources,
    columns: list[str] | None = None,
    accepted_only: bool = False,
    root: Source | Sequence[Source] | None = None,
) -> pa.Table:
    """Read the whole dataset (or several as one) as one table, sorted by ``(session, session_id, index, digit)``.

    Parameters
    ----------
    path : dataset directory or parquet file, or a list of them.
    columns : columns to read (all when ``None``).
    accepted_only : keep only rows with ``accepted`` true.
    root : the folder the sessions are in now, when they have moved since the dataset was
        written: relative ``session_path`` values are resolved against it instead of the
        dataset's session root. One for all datasets, or one per dataset.

    Returns
    -------
    pyarrow.Table
        With absolute paths (module docstring) and the dataset-wide metadata (see
        :func:`raw_metadata`).

    Raises
    ------
    DatasetError
        a session is in two of the datasets with different rows (named, with the first
        difference).
    """
    paths = _sources(path)
    tables = [_read_one(p, columns, accepted_only, r) for p, r in zip(paths, _roots(root, len(paths)), strict=True)]
    table = _sorted(tables[0] if len(tables) == 1 else _combine(tables, paths))
    if columns:
        table = table.select(columns)
    return table.replace_schema_metadata(raw_metadata(paths))


def _fixed_list_to_numpy(column: pa.ChunkedArray) -> np.ndarray:
    """``(N, k)`` float32; null lists become NaN rows."""
    k = column.type.list_size
    arr = column.combine_chunks() if column.num_chunks != 1 else column.chunk(0)
    if len(arr) == 0:
        return np.zeros((0, k), np.float32)
    # ``values`` ignores the array's slice offset and null entries keep their slots.
    values = arr.values.slice(arr.offset * k, len(arr) * k)
    out = values.to_numpy(zero_copy_only=False).astype(np.float32, copy=True).reshape(len(arr), k)
    if arr.null_count:
        out[~np.asarray(arr.is_valid())] = np.nan
    return out


def _column_to_numpy(column: pa.ChunkedArray) -> np.ndarray | None:
    t = column.type
    if pa.types.is_fixed_size_list(t):
        return _fixed_list_to_numpy(column)
    if pa.types.is_string(t) or pa.types.is_large_string(t):
        return np.array(pc.fill_null(column, "").to_pylist(), dtype=str).reshape(-1)
    if pa.types.is_floating(t):
        return pc.fill_null(column, np.nan).to_numpy().astype(np.float32)
    if pa.types.is_integer(t):
        return pc.fill_null(column, 0).to_numpy()
    if pa.types.is_boolean(t):
        return pc.fill_null(column, False).to_numpy()
    return None  # e.g. embedded image structs: not array data


def table_to_arrays(table: pa.Table) -> dict[str, np.ndarray]:
    """Columns as numpy arrays in the module's layout (``rotation`` (N, 3, 3), ``tip_2d``...)."""
    out: dict[str, np.ndarray] = {}
    for name in table.column_names:
        arr = _column_to_numpy(table.column(name))
        if arr is not None:
            out[name] = arr
    n = table.num_rows
    if "rotation" in out:
        out["rotation"] = out["rotation"].reshape(n, 3, 3)
    if "tip_2d_rear" in out and "tip_2d_top" in out:
        out["tip_2d"] = np.stack([out["tip_2d_rear"], out["tip_2d_top"]], axis=1)
    if "label" in out:
        out["class"] = label_to_class(out["label"])
    return out


def label_to_class(labels: np.ndarray) -> np.ndarray:
    """``(N,)`` int64 class ids (position in :data:`CLASS_NAMES`); unknown labels raise."""
    labels = np.asarray(labels, dtype=str)
    ids = np.full(labels.shape, -1, np.int64)
    for i, name in enumerate(CLASS_NAMES):
        ids[labels == name] = i
    if np.any(ids < 0):
        raise DatasetError(f"unknown label(s) {sorted(set(labels[ids < 0].tolist()))}; expected {CLASS_NAMES}")
    return ids


def load(
    path: Sources, accepted_only: bool = False, root: Source | Sequence[Source] | None = None
) -> dict[str, np.ndarray]:
    """All rows as numpy arrays (module layout), sorted by ``(session, session_id, index, digit)``.

    Parameters
    ----------
    path : dataset directory or parquet file, or a list of them (read as one).
    accepted_only : keep only accepted rows.
    root : where the sessions are now, if they moved (:func:`read_table`).

    Examples
    --------
    >>> labels = load("out/DATASET.parquet")
    >>> labels["rotation"].shape, labels["frame"].dtype.kind
    ((N, 3, 3), 'U')
    >>> both = load(["day1.parquet", "day2.parquet"], root="/data/sessions")  # doctest: +SKIP
    """
    return table_to_arrays(read_table(path, accepted_only=accepted_only, root=root))


# -- images --------------------------------------------------------------------------------
def view_image_path(session_path: str, view: str, frame: str) -> Path:
    """``<session_path>/views/<view>/<frame>.png`` (session folder contract, DESIGN.md)."""
    return Path(session_path) / "views" / view / f"{frame}.png"


def png_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` from a PNG header without decoding the image."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except FileNotFoundError:
        raise DatasetError(f"{path}: image missing") from None
    if head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise DatasetError(f"{path}: not a PNG file")
    return struct.unpack(">II", head[16:24])


class ImageSizes:
    """Expected ``(width, height)`` of each session's views, checked for every image read.

    The reference is the session's ``rig.json`` ``image_size`` (the size the poses were
    fitted at); without a readable rig it is the first image seen of that session and view.
    """

    def __init__(self) -> None:
        self._sizes: dict[tuple[str, str], tuple[int, int]] = {}

    def _rig_size(self, session_path: str, view: str) -> tuple[int, int] | None:
        try:
            rig = json.loads((Path(session_path) / "rig.json").read_text())
            w, h = rig["views"][view]["image_size"]
            return int(w), int(h)
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def check(self, path: Path, session_path: str, view: str, size: tuple[int, int]) -> None:
        """Raise :class:`DatasetError` naming ``path`` if ``size`` is not the expected one."""
        key = (session_path, view)
        if key not in self._sizes:
            self._sizes[key] = self._rig_size(session_path, view) or (int(size[0]), int(size[1]))
        expected = self._sizes[key]
        if tuple(size) != expected:
            raise DatasetError(
                f"{path}: image is {size[0]}x{size[1]} px, expected {expected[0]}x{expected[1]} "
                f"(the {view} view size of session {session_path})"
            )


def read_view_image(path: Path) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB; the error names a missing or unreadable file."""
    if not path.is_file():
        raise DatasetError(f"{path}: view image missing")
    return read_rgb(path)


def read_mask(path: Path) -> np.ndarray:
    """``(H, W)`` uint8, 1 where the mask PNG is nonzero; the error names a missing or unreadable file."""
    if not path.is_file():
        raise DatasetError(f"{path}: mask missing")
    return read_bool_mask(path).astype(np.uint8)


def mask_file(root: Path | None, rel: str) -> Path | None:
    """Return the mask PNG a ``mask_rear``/``mask_top`` value points to, or ``None`` when empty.

    Values as :func:`read_table` gives them are absolute; a relative one is taken relative
    to ``root`` (the dataset folder).
    """
    if not rel:
        return None
    return Path(rel) if os.path.isabs(rel) or root is None else root / rel


def load_views(
    arrays: dict[str, np.ndarray],
    root: Path | None = None,
    sizes: ImageSizes | None = None,
    image_size: int | None = None,
    start: int = 0,
    stop: int | None = None,
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Per row: ``(images (2, H, W, 3), masks (2, H, W), has_mask (2,), scale (2, 2))``.

    ``scale[view] = (sx, sy)`` maps native pixels to the returned ones when ``image_size``
    resizes (``u' = (u + 0.5) sx - 0.5``); ones otherwise.
    """
    sizes = sizes or ImageSizes()
    stop = len(arrays["frame"]) if stop is None else stop
    for i in range(start, stop):
        session_path = str(arrays["session_path"][i])
        if not session_path:
            raise DatasetError(
                f"row {i} (session {arrays['session'][i]!r}, frame {arrays['frame'][i]!r}): "
                "empty session_path, cannot find its view images"
            )
        images, masks, has, scale = [], [], np.zeros(2, bool), np.ones((2, 2), np.float32)
        for v, view in enumerate(VIEWS):
            path = view_image_path(session_path, view, str(arrays["frame"][i]))
            image = read_view_image(path)
            h, w = image.shape[:2]
            sizes.check(path, session_path, view, (w, h))
            mask = np.zeros((h, w), np.uint8)
            mpath = mask_file(root, str(arrays[f"mask_{view}"][i]))
            if mpath is not None:
                mask = read_mask(mpath)
                if mask.shape != (h, w):
                    raise DatasetError(f"{mpath}: mask is {mask.shape[1]}x{mask.shape[0]} px, view image {w}x{h}")
                has[v] = True
            if image_size is not None and (w, h) != (image_size, image_size):
                # Area averaging for the image, nearest for the binary mask.
                image = cv2.resize(image, (image_size, image_size), interpolation=cv2.INTER_AREA)
                mask = cv2.resize(mask, (image_size, image_size), interpolation=cv2.INTER_NEAREST)
                scale[v] = (image_size / w, image_size / h)
            images.append(image)
            masks.append(mask)
        if images[0].shape != images[1].shape:
            raise DatasetError(
                f"{view_image_path(session_path, VIEWS[1], str(arrays['frame'][i]))}: "
                f"{images[1].shape[1]}x{images[1].shape[0]} px, but the {VIEWS[0]} view is "
                f"{images[0].shape[1]}x{images[0].shape[0]}; pass image_size to resize both"
            )
        yield np.stack(images), np.stack(masks), has, scale


def iter_batches(
    path: Sources,
    batch_size: int,
    accepted_only: bool = True,
    shuffle: bool = False,
    seed: int = 0,
    with_images: bool = False,
    drop_last: bool = False,
    root: Source | Sequence[Source] | None = None,
) -> Iterator[dict[str, np.ndarray]]:
    """Batches of rows as numpy dicts (module layout), optionally with both view images.

    Parameters
    ----------
    path : dataset directory or parquet file, or a list of them (read as one).
    batch_size : rows per batch (the last may be smaller unless ``drop_last``).
    accepted_only : skip rejected rows (a trainer's default).
    shuffle, seed : visit rows in a ``numpy.random.default_rng(seed)`` permutation instead
        of ``(session, index)`` order.
    with_images : add ``images`` (B, 2, H, W, 3) uint8, ``masks`` (B, 2, H, W) uint8 and
        ``has_mask`` (B, 2), read from ``session_path/views`` and the dataset's refined
        masks. Sizes are checked (see :class:`ImageSizes`).
    drop_last : skip the last batch when it is smaller than ``batch_size``.
    root : where the sessions are now, if they moved (:func:`read_table`).

    Yields
    ------
    dict[str, numpy.ndarray]
        One batch; a single sample is ``{k: v[i] for k, v in batch.items()}``.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    table = read_table(path, accepted_only=accepted_only, root=root)
    n = table.num_rows
    order = np.random.default_rng(seed).permutation(n) if shuffle else np.arange(n)
    sizes = ImageSizes()
    for start in range(0, n, batch_size):
        idx = order[start:start + batch_size]
        if drop_last and len(idx) < batch_size:
            break
        batch = table_to_arrays(table.take(pa.array(idx)))
        if with_images:
            views = list(load_views(batch, None, sizes))
            shapes = {v[0].shape for v in views}
            if len(shapes) > 1:
                raise DatasetError(f"{path}: view images of different sizes {sorted(shapes)} in one batch")
            batch["images"] = np.stack([v[0] for v in views])
            batch["masks"] = np.stack([v[1] for v in views])
            batch["has_mask"] = np.stack([v[2] for v in views])
        yield batch



class FrameDataset:
    """A dataset's rows as a map-style sequence of samples: ``len(d)``, ``d[i]``.

    What PyTorch's ``DataLoader`` (with worker processes) and ``grain`` take as a data
    source: NumPy only, nothing open between calls, so it pickles into workers cheaply. The
    table is read once; view images and masks are read when a sample is asked for.

    Parameters
    ----------
    path : dataset directory or parquet file, or a list of them (read as one).
    accepted_only : keep only accepted rows (a trainer's default).
    with_images : samples carry ``images (2, H, W, 3)`` uint8, ``masks (2, H, W)`` uint8 and
        ``has_mask (2,)`` (views in :data:`~autolabel.conventions.VIEWS` order).
    image_size : resize both views to ``S × S`` (and scale ``tip_2d`` to match).
    root : where the sessions are now, if they moved (:func:`read_table`).

    Examples
    --------
    >>> frames = FrameDataset("out/DATASET.parquet")  # doctest: +SKIP
    >>> sample = frames[0]; sample["tip"].shape, sample["images"].shape  # doctest: +SKIP
    ((3,), (2, 256, 256, 3))
    """

    def __init__(self, path: Sources, accepted_only: bool = True, with_images: bool = True,
                 image_size: int | None = None, root: Source | Sequence[Source] | None = None):
        self.paths = _sources(path)
        self.arrays = load(self.paths, accepted_only=accepted_only, root=root)
        self.with_images, self.image_size = with_images, image_size

    def __len__(self) -> int:
        return len(self.arrays["frame"])

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        """Sample ``i``: every column of row ``i``, and its images when asked for."""
        n = len(self)
        if not -n <= int(i) < n:
            raise IndexError(f"sample {i} of a dataset of {n}")
        i = int(i) % n
        sample = {k: v[i] for k, v in self.arrays.items()}
        if self.with_images:
            images, masks, has, scale = next(load_views(self.arrays, None, None, self.image_size, i, i + 1))
            sample.update(images=images, masks=masks, has_mask=has)
            if self.image_size is not None:
                sample["tip_2d"] = ((sample["tip_2d"] + 0.5) * scale - 0.5).astype(np.float32)
        return sample
