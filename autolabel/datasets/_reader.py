"""Reading datasets: whole tables, numpy arrays, metadata and training batches.

Every function takes either a dataset directory (as written by :class:`DatasetWriter`) or a
single ``.parquet`` file (an :func:`export_parquet` output, or one part). Arrays follow one
layout, shared with the npz export::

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
"""

from __future__ import annotations

import json
import os
import struct
import warnings
from collections.abc import Iterator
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
from ._schema import CLASS_NAMES, SCHEMA, VIEWS, DatasetError, decode_metadata
from ._writer import MANIFEST, PART_GLOB

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


# -- files ---------------------------------------------------------------------------------
def _resolve(path: str | os.PathLike) -> Path:
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such dataset directory or parquet file")
    return path


class DatasetWarning(UserWarning):
    """A dataset that reads, but is not what a finished run writes (an interrupted run's)."""


def part_files(path: str | os.PathLike) -> list[Path]:
    """List the parquet files that make up ``path``: its parts if a directory, else itself.

    Raises
    ------
    DatasetError
        for a directory that is not a dataset (no manifest and no part files).

    Warns
    -----
    DatasetWarning
        for a dataset whose run has not finished (interrupted, or stopped by an error):
        its rows are whole, but frames are missing until it is resumed.
    """
    path = _resolve(path)
    if not path.is_dir():
        return [path]
    files = sorted(path.glob(PART_GLOB))
    manifest = path / MANIFEST
    if not manifest.is_file():
        if not files:
            raise DatasetError(f"{path}: not an autolabel dataset (no {MANIFEST} and no part files)")
        return files
    try:
        complete = json.loads(manifest.read_text()).get("complete", True)
    except (ValueError, AttributeError):
        raise DatasetError(f"{manifest}: not a readable manifest") from None
    if not complete:
        warnings.warn(DatasetWarning(f"{path}: the run that writes this dataset has not finished (interrupted or "
                                     "stopped by an error); resume it (autolabel label ... --resume) to complete it"),
                      stacklevel=3)
    return files


def dataset_root(path: str | os.PathLike) -> Path:
    """Return the folder that relative ``mask_rear``/``mask_top`` paths are resolved against."""
    path = _resolve(path).absolute()
    return path if path.is_dir() else path.parent


def raw_metadata(path: str | os.PathLike) -> dict[str, str]:
    """Read the dataset-wide key-value metadata as stored (text values).

    A directory's comes from its manifest (the part files add only their chunk id and
    per-session entries); a file's from its footer.
    """
    path = _resolve(path)
    if path.is_dir():
        manifest = path / MANIFEST
        if manifest.is_file():
            return dict(json.loads(manifest.read_text()).get("metadata", {}))
        files = part_files(path)
        if not files:
            return {}
        path = files[0]
    meta = pq.read_schema(path).metadata or {}
    return {k.decode(): v.decode() for k, v in meta.items()}


def metadata(path: str | os.PathLike, session: str | None = None) -> dict[str, Any]:
    """Read and parse the metadata: ``{"rig": dict, "mesh": dict, "settings": dict, "version": str, ...}``.

    Parameters
    ----------
    path : dataset directory or parquet file.
    session : if given, the metadata of that session's first part file, which includes
        entries the writer added per session (e.g. its own ``rig``).
    """
    if session is None:
        return decode_metadata(raw_metadata(path))
    for file in part_files(path):
        meta = decode_metadata(pq.read_schema(file).metadata)
        # The writer names each part's session in its metadata; other files are searched.
        owner = meta.get("chunk", {}).get("session")
        if owner is None:
            owner = session if session in pq.read_table(file, columns=["session"])["session"].to_pylist() else None
        if owner == session:
            return meta
    raise DatasetError(f"{path}: no rows of session {session!r}")


# -- tables --------------------------------------------------------------------------------
def read_table(
    path: str | os.PathLike,
    columns: list[str] | None = None,
    accepted_only: bool = False,
) -> pa.Table:
    """Read the whole dataset as one table, sorted by ``(session, index, digit)``.

    Parameters
    ----------
    path : dataset directory or parquet file.
    columns : columns to read (all when ``None``).
    accepted_only : keep only rows with ``accepted`` true.

    Returns
    -------
    pyarrow.Table
        With the dataset-wide metadata (see :func:`raw_metadata`).
    """
    files = part_files(path)
    meta = raw_metadata(path)
    if not files:
        table = SCHEMA.empty_table()
        return (table.select(columns) if columns else table).replace_schema_metadata(meta)
    dataset = ds.dataset([str(f) for f in files], format="parquet")
    wanted = list(columns) if columns else None
    if wanted is not None:
        # Sorting needs these, whether or not the caller asked for them.
        wanted += [c for c in ("session", "index", "digit") if c not in wanted and c in dataset.schema.names]
    table = dataset.to_table(
        columns=wanted, filter=(ds.field("accepted") == True) if accepted_only else None  # noqa: E712
    )
    keys = [(c, "ascending") for c in ("session", "index", "digit") if c in table.column_names]
    table = table.sort_by(keys) if keys else table
    if columns:
        table = table.select(columns)
    return table.replace_schema_metadata(meta)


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


def load(path: str | os.PathLike, accepted_only: bool = False) -> dict[str, np.ndarray]:
    """All rows as numpy arrays (module layout), sorted by ``(session, index, digit)``.

    Examples
    --------
    >>> labels = load("out/DATASET.parquet")
    >>> labels["rotation"].shape, labels["frame"].dtype.kind
    ((N, 3, 3), 'U')
    """
    return table_to_arrays(read_table(path, accepted_only=accepted_only))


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


def mask_file(root: Path, rel: str) -> Path | None:
    """Return the mask PNG a ``mask_rear``/``mask_top`` value points to, or ``None`` when empty."""
    return (root / rel) if rel else None


def load_views(
    arrays: dict[str, np.ndarray],
    root: Path,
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
    path: str | os.PathLike,
    batch_size: int,
    accepted_only: bool = True,
    shuffle: bool = False,
    seed: int = 0,
    with_images: bool = False,
    drop_last: bool = False,
) -> Iterator[dict[str, np.ndarray]]:
    """Batches of rows as numpy dicts (module layout), optionally with both view images.

    Parameters
    ----------
    path : dataset directory or parquet file.
    batch_size : rows per batch (the last may be smaller unless ``drop_last``).
    accepted_only : skip rejected rows (a trainer's default).
    shuffle, seed : visit rows in a ``numpy.random.default_rng(seed)`` permutation instead
        of ``(session, index)`` order.
    with_images : add ``images`` (B, 2, H, W, 3) uint8, ``masks`` (B, 2, H, W) uint8 and
        ``has_mask`` (B, 2), read from ``session_path/views`` and the dataset's refined
        masks. Sizes are checked (see :class:`ImageSizes`).
    drop_last : skip the last batch when it is smaller than ``batch_size``.

    Yields
    ------
    dict[str, numpy.ndarray]
        One batch; a single sample is ``{k: v[i] for k, v in batch.items()}``.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    table = read_table(path, accepted_only=accepted_only)
    n = table.num_rows
    order = np.random.default_rng(seed).permutation(n) if shuffle else np.arange(n)
    root, sizes = dataset_root(path), ImageSizes()
    for start in range(0, n, batch_size):
        idx = order[start:start + batch_size]
        if drop_last and len(idx) < batch_size:
            break
        batch = table_to_arrays(table.take(pa.array(idx)))
        if with_images:
            views = list(load_views(batch, root, sizes))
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
    path : dataset directory or parquet file.
    accepted_only : keep only accepted rows (a trainer's default).
    with_images : samples carry ``images (2, H, W, 3)`` uint8, ``masks (2, H, W)`` uint8 and
        ``has_mask (2,)`` (views in :data:`~autolabel.conventions.VIEWS` order).
    image_size : resize both views to ``S × S`` (and scale ``tip_2d`` to match).

    Examples
    --------
    >>> frames = FrameDataset("out/DATASET.parquet")  # doctest: +SKIP
    >>> sample = frames[0]; sample["tip"].shape, sample["images"].shape  # doctest: +SKIP
    ((3,), (2, 256, 256, 3))
    """

    def __init__(self, path: str | os.PathLike, accepted_only: bool = True, with_images: bool = True,
                 image_size: int | None = None):
        self.path = Path(path)
        self.arrays = load(path, accepted_only=accepted_only)
        self.root = dataset_root(path)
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
            images, masks, has, scale = next(load_views(self.arrays, self.root, None, self.image_size, i, i + 1))
            sample.update(images=images, masks=masks, has_mask=has)
            if self.image_size is not None:
                sample["tip_2d"] = ((sample["tip_2d"] + 0.5) * scale - 0.5).astype(np.float32)
        return sample
