"""Labelled datasets: schema, crash-safe incremental writer, readers, exports and mixup.

A dataset is a directory ``DATASET.parquet/`` of flat part files, one per finished
``(session, chunk)``, that plain ``pyarrow.parquet.read_table(dir)``, ``pandas.read_parquet(dir)``
and ``polars.read_parquet(dir + "/*.parquet")`` read as one table (layout in
:mod:`autolabel.datasets._writer`). One row per labelled ``(frame, digit)``; columns in
:data:`SCHEMA`; rig, mesh and settings in every file's key-value metadata
(``autolabel.rig``, ``autolabel.mesh``, ``autolabel.settings``, ``autolabel.version``).
Array layouts (``rotation`` (N, 3, 3), ``tip_2d`` (N, 2, 2) [rear, top], ...) are in
:mod:`autolabel.datasets._reader`; mixed two-finger samples in :mod:`autolabel.datasets._mixup`.

Imports nothing of ``autolabel`` but its version, conventions and errors, so trainers can use
it without JAX.

Examples
--------
>>> from autolabel.datasets import DatasetWriter, make_row, load
>>> with DatasetWriter("out/DATASET.parquet", {"settings": {}, "rig": {}, "mesh": {}}) as w:
...     w.write_chunk("s01", 0, [make_row(session="s01", frame="000000", index=0,
...                                       hand="right", digit="index", reason="no tip")])
>>> load("out/DATASET.parquet")["tip"].shape
(1, 3)
"""

from ..errors import DatasetError
from ._export import export_npz, export_parquet
from ._mixup import mixup, mixup_pairs
from ._reader import DatasetWarning, FrameDataset, iter_batches, label_to_class, load, metadata, read_table
from ._schema import CLASS_NAMES, SCHEMA, make_row, mesh_metadata
from ._writer import DatasetWriter

__all__ = [
    "CLASS_NAMES", "SCHEMA", "DatasetError", "DatasetWarning", "DatasetWriter", "FrameDataset", "export_npz",
    "export_parquet", "iter_batches", "label_to_class", "load", "make_row", "mesh_metadata", "metadata", "mixup",
    "mixup_pairs", "read_table",
]
