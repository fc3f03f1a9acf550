"""Exports: one npz of arrays (with both view images) and one self-contained parquet file.

Both read the view images from ``session_path/views/{rear,top}/<frame>.png`` and the
refined masks from the dataset's ``_masks`` folder, and check every image against the
session's view size (``rig.json``), naming the file at fault.
"""

from __future__ import annotations

import json
import os
import shutil
import zipfile
from pathlib import Path
from typing import Literal

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..io import temporary_path
from ._reader import (
    ImageSizes,
    dataset_root,
    load_views,
    mask_file,
    png_size,
    raw_metadata,
    read_table,
    table_to_arrays,
    view_image_path,
)
from ._schema import CLASS_NAMES, IMAGE_STRUCT, VIEWS, DatasetError, decode_metadata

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
    dataset: str | os.PathLike,
    out_path: str | os.PathLike,
    image_size: int | None = None,
    accepted_only: bool = False,
    compress: bool = False,
) -> Path:
    """Write the dataset and both view images as one ``.npz`` (no pickle needed to load it).

    Parameters
    ----------
    dataset : dataset directory or parquet file.
    out_path : the ``.npz`` file; written to a temporary name and renamed when complete.
    image_size : resize every view to ``S × S`` (images by area averaging, masks nearest);
        ``tip_2d`` is mapped to the resized pixels and ``image_scale`` records the factors.
        ``None`` keeps the native size, which must then be the same for every row.
    accepted_only : export only accepted rows.
    compress : deflate the members (smaller, slower to load).

    Returns
    -------
    Path
        ``out_path``. Members: ``images`` (N, 2, S, S, 3) uint8 RGB [rear, top], ``masks``
        (N, 2, S, S) uint8 (1 = finger; zeros where no refined mask, see ``has_mask``
        (N, 2) bool), ``rotation`` (N, 3, 3) f32, ``translation`` (N, 3), ``tip`` (N, 3),
        ``tip_2d`` (N, 2, 2) [view, (u, v)] px, ``class`` (N,) int64 and ``class_names``,
        ``image_scale`` (N, 2, 2) [view, (sx, sy)], every other column under its own name
        (strings as fixed-width unicode), and ``metadata`` (0-d unicode, JSON).

    Examples
    --------
    >>> _ = export_npz("out/DATASET.parquet", "train.npz", image_size=128)
    >>> data = np.load("train.npz", allow_pickle=False); data["images"].shape
    (N, 2, 128, 128, 3)
    """
    out_path = Path(out_path)
    table = read_table(dataset, accepted_only=accepted_only)
    arrays = table_to_arrays(table)
    n = table.num_rows
    root, sizes = dataset_root(dataset), ImageSizes()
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
            for i, (im, mk, has, sc) in enumerate(load_views(arrays, root, sizes, image_size)):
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


def _image_column(paths: list[Path | None], embed: bool) -> pa.StructArray:
    """Hugging Face ``Image`` structs: PNG bytes (``embed``) or null bytes, absolute path."""
    data = [p.read_bytes() if (embed and p is not None) else None for p in paths]
    names = [str(p.absolute()) if p is not None else None for p in paths]
    valid = np.array([p is not None for p in paths], bool)
    return pa.StructArray.from_arrays(
        [pa.array(data, pa.binary()), pa.array(names, pa.string())],
        fields=list(IMAGE_STRUCT),
        mask=pa.array(~valid),
    )


def _hf_metadata(columns: list[str]) -> str:
    # datasets' Features.from_arrow_schema takes features listed here (when their arrow type
    # matches) and infers the rest, so naming only the image columns is enough.
    return json.dumps({"info": {"features": {c: {"_type": "Image"} for c in columns}}})


def export_parquet(
    dataset: str | os.PathLike,
    out_path: str | os.PathLike,
    images: Literal["embed", "path", "none"] = "embed",
    accepted_only: bool = False,
    rows_per_group: int = 256,
) -> Path:
    """Write the dataset as one parquet file, optionally carrying the view images.

    Parameters
    ----------
    dataset : dataset directory or parquet file.
    out_path : the ``.parquet`` file (written to a temporary name, renamed when complete).
    images : ``"embed"``: add ``image_rear``, ``image_top``, ``mask_rear_image``,
        ``mask_top_image``, each ``struct<bytes: binary, path: string>`` (Hugging Face
        datasets' ``Image`` layout) holding the PNG file's bytes; ``"path"``: the same
        structs with null bytes and the absolute path; ``"none"``: the label columns only. A
        row without a refined mask has a null mask struct.
    accepted_only : export only accepted rows.
    rows_per_group : rows per parquet row group; images are read one group at a time.

    Returns
    -------
    Path
        ``out_path``; its metadata are the dataset's, plus ``huggingface`` features naming
        the image columns.
    """
    if images not in ("embed", "path", "none"):
        raise ValueError(f"images must be 'embed', 'path' or 'none', got {images!r}")
    out_path = Path(out_path)
    table = read_table(dataset, accepted_only=accepted_only)
    table = table.drop_columns([c for c in IMAGE_COLUMNS if c in table.column_names])
    meta = dict(raw_metadata(dataset))
    meta.pop("autolabel.chunk", None)
    schema = table.schema
    if images != "none":
        schema = pa.schema(list(schema) + [pa.field(c, IMAGE_STRUCT) for c in IMAGE_COLUMNS])
        meta["huggingface"] = _hf_metadata(list(IMAGE_COLUMNS))
    schema = schema.with_metadata(meta)
    root, sizes = dataset_root(dataset), ImageSizes()
    tmp = temporary_path(out_path)
    try:
        with pq.ParquetWriter(tmp, schema) as writer:
            for start in range(0, max(table.num_rows, 1), rows_per_group):
                part = table.slice(start, rows_per_group)
                if images != "none":
                    part = _with_image_columns(part, root, sizes, embed=images == "embed")
                writer.write_table(part.replace_schema_metadata(meta))
        os.replace(tmp, out_path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return out_path


def _with_image_columns(part: pa.Table, root: Path, sizes: ImageSizes, embed: bool) -> pa.Table:
    """``part`` plus the four image struct columns, every file's size checked from its header."""
    frames = part.column("frame").to_pylist()
    session_paths = part.column("session_path").to_pylist()
    for view in VIEWS:
        views, masks = [], []
        for frame, sp, rel in zip(frames, session_paths, part.column(f"mask_{view}").to_pylist(), strict=True):
            if not sp:
                raise DatasetError(f"frame {frame!r}: empty session_path, cannot find its {view} image")
            path = view_image_path(sp, view, frame)
            size = png_size(path)
            sizes.check(path, sp, view, size)
            views.append(path)
            mpath = mask_file(root, rel or "")
            if mpath is not None and (msize := png_size(mpath)) != size:
                w, h = msize
                raise DatasetError(f"{mpath}: mask is {w}x{h} px, view image {size[0]}x{size[1]}")
            masks.append(mpath)
        part = part.append_column(pa.field(f"image_{view}", IMAGE_STRUCT), _image_column(views, embed))
        part = part.append_column(pa.field(f"mask_{view}_image", IMAGE_STRUCT), _image_column(masks, embed))
    return part.select(list(part.column_names[: -4]) + list(IMAGE_COLUMNS))
