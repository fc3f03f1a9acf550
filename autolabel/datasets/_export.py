"""Exports: one npz of arrays (with both view images), and self-contained parquet (one file or shards).

Both read the view images from ``session_path/views/{rear,top}/<frame>.png`` and the
refined masks from the dataset's ``__masks`` folder, and check every image against the
session's view size (``rig.json``), naming the file at fault. Either takes one dataset or
several (read as one, :func:`~autolabel.datasets.read_table`) and a ``root`` for sessions
that have moved. A parquet export is a dataset too: its ``session_path`` and mask paths are
relative to the export's folder.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..io import temporary_path
from ._paths import relative_path
from ._reader import (
    PATH_COLUMNS,
    ImageSizes,
    Source,
    Sources,
    load_views,
    mask_file,
    png_size,
    raw_metadata,
    read_table,
    table_to_arrays,
    view_image_path,
)
from ._schema import CLASS_NAMES, FORMAT, IMAGE_STRUCT, VIEWS, DatasetError, canonical_json, decode_metadata

# Columns whose npz array is reshaped or derived; the rest keep their names and layouts.
_NPZ_SKIP = ("tip_2d_rear", "tip_2d_top")
IMAGE_COLUMNS = ("image_rear", "image_top", "mask_rear_image", "mask_top_image")


class _NpzStream:
    """Writes ``.npy`` members into a zip one slab at a time, so the images never sit in memory.

    ``numpy.load`` reads the result like any ``np.savez`` file (stored, not compressed,
    unless ``compress``).
    """

    def __init__(self, path: Path, compress: bool):
        mode = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
        self.zip = zipfile.ZipFile(path, "w", compression=mode, allowZip64=True)

    def add(self, name: str, array: np.ndarray) -> None:
        array = np.asarray(array)
        if array.dtype.hasobject:
            raise DatasetError(f"npz member {name!r} is an object array; it would need pickle")
        with self.zip.open(f"{name}.npy", "w", force_zip64=True) as f:
            np.lib.format.write_array(f, array, allow_pickle=False)

    def begin(self, name: str, shape: tuple[int, ...], dtype: np.dtype):
        """Open a member for ``shape``/``dtype``; write C-ordered bytes in row order."""
        f = self.zip.open(f"{name}.npy", "w", force_zip64=True)
        header = {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": False, "shape": shape}
        np.lib.format.write_array_header_2_0(f, header)
        return f

    def copy_npy(self, name: str, path: Path) -> None:
        """Copy an existing ``.npy`` file in as member ``name``."""
        with open(path, "rb") as src, self.zip.open(f"{name}.npy", "w", force_zip64=True) as dst:
            shutil.copyfileobj(src, dst, 1 << 20)

    def close(self) -> None:
        self.zip.close()

    def abort(self) -> None:
        """Release the file after a failure (an open member would make ``close`` raise)."""
        if self.zip.fp is not None:
            self.zip.fp.close()
            self.zip.fp = None


def export_npz(
    dataset: Sources,
    out_path: str | os.PathLike,
    image_size: int | None = None,
    accepted_only: bool = False,
    compress: bool = False,
    root: Source | Sequence[Source] | None = None,
) -> Path:
    """Write the dataset and both view images as one ``.npz`` (no pickle needed to load it).

    Parameters
    ----------
    dataset : dataset directory or parquet file, or a list of them (read as one).
    out_path : the ``.npz`` file; written to a temporary name and renamed when complete.
    image_size : resize every view to ``S × S`` (images by area averaging, masks nearest);
        ``tip_2d`` is mapped to the resized pixels and ``image_scale`` records the factors.
        ``None`` keeps the native size, which must then be the same for every row.
    accepted_only : export only accepted rows.
    compress : deflate the members (smaller, slower to load).
    root : where the sessions are now, if they moved (:func:`~autolabel.datasets.read_table`).

    Returns
    -------
    Path
        ``out_path``. Members: ``images`` (N, 2, S, S, 3) uint8 RGB [rear, top], ``masks``
        (N, 2, S, S) uint8 (1 = finger; zeros where no refined mask, see ``has_mask``
        (N, 2) bool), ``rotation`` (N, 3, 3) f32, ``translation`` (N, 3), ``tip`` (N, 3),
        ``tip_2d`` (N, 2, 2) [view, (u, v)] px, ``class`` (N,) int64 and ``class_names``,
        ``image_scale`` (N, 2, 2) [view, (sx, sy)], every other column under its own name
        (strings as fixed-width unicode; ``session_path`` absolute), and ``metadata`` (0-d
        unicode, JSON).

    Examples
    --------
    >>> _ = export_npz("out/DATASET.parquet", "train.npz", image_size=128)
    >>> data = np.load("train.npz", allow_pickle=False); data["images"].shape
    (N, 2, 128, 128, 3)
    """
    out_path = Path(out_path)
    table = read_table(dataset, accepted_only=accepted_only, root=root)
    arrays = table_to_arrays(table)
    n = table.num_rows
    sizes = ImageSizes()
    if image_size is not None:
        h = w = int(image_size)
    elif n and arrays["session_path"][0]:
        w, h = png_size(view_image_path(str(arrays["session_path"][0]), VIEWS[0], str(arrays["frame"][0])))
    else:
        h = w = 0  # no rows, or load_views is about to report the empty session_path
    tmp = temporary_path(out_path)
    # A zip takes one open member at a time: images stream straight in, masks go through a
    # memory-mapped .npy beside it and are copied in afterwards.
    spool = tmp.with_name(tmp.name + "-masks.npy")
    stream = _NpzStream(tmp, compress)
    try:
        masks = np.lib.format.open_memmap(spool, mode="w+", dtype=np.uint8, shape=(n, 2, h, w))
        has_mask = np.zeros((n, 2), bool)
        scale = np.ones((n, 2, 2), np.float32)
        with stream.begin("images", (n, 2, h, w, 3), np.dtype(np.uint8)) as images:
            for i, (im, mk, has, sc) in enumerate(load_views(arrays, None, sizes, image_size)):
                if im.shape[1:3] != (h, w):
                    raise DatasetError(
                        f"{view_image_path(str(arrays['session_path'][i]), VIEWS[0], str(arrays['frame'][i]))}: "
                        f"view is {im.shape[2]}x{im.shape[1]} px but earlier rows are {w}x{h}; "
                        "pass image_size to resize all views to one size"
                    )
                images.write(np.ascontiguousarray(im).tobytes())
                masks[i], has_mask[i], scale[i] = mk, has, sc
        masks.flush()
        del masks
        stream.copy_npy("masks", spool)
        stream.add("has_mask", has_mask)
        stream.add("image_scale", scale)
        tip_2d = arrays["tip_2d"].copy()
        # Pixel centres are at integer coordinates, so scaling pivots on the pixel corner -0.5.
        tip_2d = (tip_2d + 0.5) * scale - 0.5
        stream.add("tip_2d", tip_2d.astype(np.float32))
        for name, value in arrays.items():
            if name not in _NPZ_SKIP and name != "tip_2d":
                stream.add(name, value)
        stream.add("class_names", np.array(CLASS_NAMES, dtype=str))
        stream.add("metadata", np.array(json.dumps(decode_metadata(raw_metadata(dataset)))))
        stream.close()
        os.replace(tmp, out_path)
    except BaseException:
        stream.abort()
        tmp.unlink(missing_ok=True)
        raise
    finally:
        spool.unlink(missing_ok=True)
    return out_path


def _png_resized(path: Path, size: int, mask: bool) -> bytes:
    """Read a PNG file and return its image resized to ``size × size`` (area; nearest for a mask) as PNG bytes."""
    data = np.fromfile(path, np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DatasetError(f"{path}: not a readable PNG")
    image = cv2.resize(image, (size, size), interpolation=cv2.INTER_NEAREST if mask else cv2.INTER_AREA)
    ok, png = cv2.imencode(".png", image)
    if not ok:
        raise DatasetError(f"{path}: PNG encoding failed")
    return png.tobytes()


def _image_column(paths: list[Path | None], embed: bool, size: int | None = None, mask: bool = False) -> pa.StructArray:
    """Hugging Face ``Image`` structs: PNG bytes (``embed``; resized to ``size``) or null bytes, absolute path."""
    def data(p: Path | None) -> bytes | None:
        if not embed or p is None:
            return None
        return p.read_bytes() if size is None else _png_resized(p, size, mask)

    names = [str(p.absolute()) if p is not None else None for p in paths]
    valid = np.array([p is not None for p in paths], bool)
    return pa.StructArray.from_arrays(
        [pa.array([data(p) for p in paths], pa.binary()), pa.array(names, pa.string())],
        fields=list(IMAGE_STRUCT),
        mask=pa.array(~valid),
    )


def _hf_metadata(columns: list[str]) -> str:
    # datasets' Features.from_arrow_schema takes features listed here (when their arrow type
    # matches) and infers the rest, so naming only the image columns is enough.
    return json.dumps({"info": {"features": {c: {"_type": "Image"} for c in columns}}})


def _relative_paths(part: pa.Table, folder: Path) -> pa.Table:
    """Make the path columns (absolute, as read) relative to the export's folder."""
    for name in PATH_COLUMNS:
        if name in part.column_names:
            values = [relative_path(v, folder) if v else "" for v in part.column(name).to_pylist()]
            at = part.column_names.index(name)
            part = part.set_column(at, part.schema.field(at), pa.array(values, pa.string()))
    return part


def export_parquet(
    dataset: Sources,
    out_path: str | os.PathLike,
    images: Literal["embed", "path", "none"] = "embed",
    accepted_only: bool = False,
    rows_per_group: int = 256,
    image_size: int | None = None,
    max_rows_per_file: int | None = None,
    root: Source | Sequence[Source] | None = None,
) -> Path:
    """Write the dataset as parquet, one file or shards, optionally carrying the view images.

    Parameters
    ----------
    dataset : dataset directory or parquet file, or a list of them (read as one).
    out_path : the ``.parquet`` file; with ``max_rows_per_file``, a folder (created; it must
        not exist or be empty) of ``data-<i:05d>-of-<n:05d>.parquet`` shards. Written under a
        temporary name, renamed when complete.
    images : ``"embed"``: add ``image_rear``, ``image_top``, ``mask_rear_image``,
        ``mask_top_image``, each ``struct<bytes: binary, path: string>`` (Hugging Face
        datasets' ``Image`` layout) holding the PNG file's bytes; ``"path"``: the same
        structs with null bytes and the absolute path; ``"none"``: the label columns only. A
        row without a refined mask has a null mask struct.
    accepted_only : export only accepted rows.
    rows_per_group : rows per parquet row group; images are read one group at a time.
    image_size : resize the embedded images to ``S × S`` (area averaging; masks nearest)
        and map ``tip_2d_rear``/``tip_2d_top`` to the resized pixels (``u' = (u + 0.5) s -
        0.5``); the factors go into ``image_scale_rear``/``image_scale_top`` ``(sx, sy)``.
        Needs ``images="embed"``.
    max_rows_per_file : shard the export: at most this many rows per file.
    root : where the sessions are now, if they moved (:func:`~autolabel.datasets.read_table`).

    Returns
    -------
    Path
        ``out_path``; every file's metadata is the dataset's, plus ``huggingface`` features
        naming the image columns and ``autolabel.export`` (``image_size``, ``accepted_only``).

    Examples
    --------
    >>> export_parquet("out/DATASET.parquet", "hf", accepted_only=True, max_rows_per_file=5000)  # doctest: +SKIP
    >>> datasets.load_dataset("hf", split="train")  # doctest: +SKIP
    """
    if images not in ("embed", "path", "none"):
        raise ValueError(f"images must be 'embed', 'path' or 'none', got {images!r}")
    if image_size is not None and (images != "embed" or int(image_size) < 1):
        raise DatasetError(f"image_size={image_size}: resizing needs images='embed' and a size of at least 1 px")
    if max_rows_per_file is not None and int(max_rows_per_file) < 1:
        raise DatasetError(f"max_rows_per_file must be at least 1, got {max_rows_per_file}")
    out_path = Path(out_path).absolute()
    table = read_table(dataset, accepted_only=accepted_only, root=root)
    table = table.drop_columns([c for c in IMAGE_COLUMNS if c in table.column_names])
    meta = dict(raw_metadata(dataset))
    for key in ("autolabel.chunk", "autolabel.session_root"):
        meta.pop(key, None)
    meta["autolabel.format"] = FORMAT
    meta["autolabel.export"] = canonical_json({"image_size": image_size, "accepted_only": accepted_only})
    columns = list(IMAGE_COLUMNS) if images != "none" else []
    if image_size is not None:
        columns += [f"image_scale_{v}" for v in VIEWS]
    if images != "none":
        meta["huggingface"] = _hf_metadata(list(IMAGE_COLUMNS))
    schema = pa.schema(list(table.schema) + [pa.field(c, IMAGE_STRUCT if c in IMAGE_COLUMNS else pa.list_(
        pa.float32(), 2)) for c in columns]).with_metadata(meta)
    sharded = max_rows_per_file is not None
    folder = out_path if sharded else out_path.parent
    if sharded and out_path.exists() and (not out_path.is_dir() or any(out_path.iterdir())):
        raise DatasetError(f"{out_path}: exists and is not an empty folder; remove it or choose another path")
    n_files = max(1, math.ceil(table.num_rows / int(max_rows_per_file))) if sharded else 1
    per_file = int(max_rows_per_file) if sharded else max(table.num_rows, 1)
    sizes = ImageSizes()
    tmp = temporary_path(out_path)
    try:
        if sharded:
            tmp.mkdir()
        for k in range(n_files):
            target = tmp / f"data-{k:05d}-of-{n_files:05d}.parquet" if sharded else tmp
            rows = table.slice(k * per_file, per_file)
            with pq.ParquetWriter(target, schema) as writer:
                for start in range(0, max(rows.num_rows, 1), rows_per_group):
                    part = rows.slice(start, rows_per_group)
                    if images != "none":
                        part = _with_image_columns(part, sizes, images == "embed", image_size)
                    part = _relative_paths(part, folder)
                    writer.write_table(part.select(schema.names).cast(schema))
        if sharded and out_path.is_dir():
            out_path.rmdir()
        os.replace(tmp, out_path)
    except BaseException:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        tmp.unlink(missing_ok=True)
        raise
    return out_path


def _with_image_columns(part: pa.Table, sizes: ImageSizes, embed: bool, image_size: int | None) -> pa.Table:
    """``part`` plus the image struct columns, every file's size checked from its header.

    With ``image_size``, the images are resized, ``tip_2d_*`` mapped to the new pixels and
    ``image_scale_*`` added.
    """
    frames = part.column("frame").to_pylist()
    session_paths = part.column("session_path").to_pylist()
    for view in VIEWS:
        views, masks, scales = [], [], []
        for frame, sp, rel in zip(frames, session_paths, part.column(f"mask_{view}").to_pylist(), strict=True):
            if not sp:
                raise DatasetError(f"frame {frame!r}: empty session_path, cannot find its {view} image")
            path = view_image_path(sp, view, frame)
            size = png_size(path)
            sizes.check(path, sp, view, size)
            views.append(path)
            mpath = mask_file(None, rel or "")
            if mpath is not None and (msize := png_size(mpath)) != size:
                w, h = msize
                raise DatasetError(f"{mpath}: mask is {w}x{h} px, view image {size[0]}x{size[1]}")
            masks.append(mpath)
            scales.append((1.0, 1.0) if image_size is None else (image_size / size[0], image_size / size[1]))
        part = part.append_column(pa.field(f"image_{view}", IMAGE_STRUCT), _image_column(views, embed, image_size))
        part = part.append_column(pa.field(f"mask_{view}_image", IMAGE_STRUCT),
                                  _image_column(masks, embed, image_size, mask=True))
        if image_size is not None:
            scale = np.asarray(scales, np.float32).reshape(-1, 2)
            name = f"tip_2d_{view}"
            uv = np.asarray(table_to_arrays(part.select([name]))[name], np.float32)
            # Pixel centres are at integer coordinates, so scaling pivots on the pixel corner -0.5.
            moved = ((uv + 0.5) * scale - 0.5).astype(np.float32)
            at = part.column_names.index(name)
            part = part.set_column(at, part.schema.field(at), pa.FixedSizeListArray.from_arrays(
                pa.array(moved.reshape(-1), pa.float32()), 2))
            part = part.append_column(pa.field(f"image_scale_{view}", pa.list_(pa.float32(), 2)),
                                      pa.FixedSizeListArray.from_arrays(pa.array(scale.reshape(-1), pa.float32()), 2))
    return part
