"""Labelled datasets: schema, crash-safe incremental writer, readers, exports and mixup.

A dataset is a directory ``DATASET.parquet/`` of flat part files, one per finished
``(session, chunk)``, that plain ``pyarrow.parquet.read_table(dir)``, ``pandas.read_parquet(dir)``
and ``polars.read_parquet(dir + "/*.parquet")`` read as one table (layout in
:mod:`autolabel.datasets._writer`). One row per labelled ``(frame, digit)``; columns in
:data:`SCHEMA`; rig, mesh and settings in every file's key-value metadata
(``autolabel.rig``, ``autolabel.mesh``, ``autolabel.settings``, ``autolabel.version``).
Array layouts (``rotation`` (N, 3, 3), ``tip_2d`` (N, 2, 2) [rear, top], ...) are in
:mod:`autolabel.datasets._reader`; mixed two-finger samples in :mod:`autolabel.datasets._mixup`.

Imports nothing of ``autolabel`` but its version, so trainers can use it without JAX.

Example
-------
>>> from autolabel.datasets import DatasetWriter, make_row, load
>>> with DatasetWriter("out/DATASET.parquet", {"settings": {}, "rig": {}, "mesh": {}}) as w:
...     w.write_chunk("s01", 0, [make_row(session="s01", frame="000000", index=0,
...                                       hand="right", digit="index", reason="no tip")])
>>> load("out/DATASET.parquet")["tip"].shape
(1, 3)
"""

from ._export import IMAGE_COLUMNS, export_npz, export_parquet
from ._mixup import mixup, mixup_pairs
from ._reader import (
    dataset_root,
    iter_batches,
    label_to_class,
    load,
    metadata,
    part_files,
    raw_metadata,
    read_table,
    table_to_arrays,
)
from ._schema import (
    CLASS_NAMES,
    COLUMNS,
    DIGITS,
    FORMAT,
    HANDS,
    IMAGE_STRUCT,
    NO_FINGER,
    SCHEMA,
    VIEWS,
    DatasetError,
    decode_metadata,
    encode_metadata,
    make_row,
    mesh_metadata,
    rows_to_table,
    settings_fingerprint,
)
from ._writer import MANIFEST, MASKS_DIR, DatasetWriter, part_name, safe_name

__all__ = [
    "CLASS_NAMES", "COLUMNS", "DIGITS", "FORMAT", "HANDS", "IMAGE_COLUMNS", "IMAGE_STRUCT",
    "MANIFEST", "MASKS_DIR", "NO_FINGER", "SCHEMA", "VIEWS",
    "DatasetError", "DatasetWriter",
    "dataset_root", "decode_metadata", "encode_metadata", "export_npz", "export_parquet",
    "iter_batches", "label_to_class", "load", "make_row", "mesh_metadata", "metadata",
    "mixup", "mixup_pairs", "part_files", "part_name", "raw_metadata", "read_table",
    "rows_to_table", "safe_name", "settings_fingerprint", "table_to_arrays",
]
