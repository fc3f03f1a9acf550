"""Labelled datasets: schema, crash-safe incremental writers, readers, merges, exports and mixup.

A dataset is a directory ``DATASET.parquet/`` of flat part files, one per finished
``(session_id, chunk)``, that plain ``pyarrow.parquet.read_table(dir)``, ``pyarrow.dataset``,
``pandas.read_parquet(dir)``, ``polars.read_parquet(dir + "/*.parquet")`` and Hugging Face
``datasets.load_dataset(dir)`` read as one table (layout in :mod:`autolabel.datasets._writer`).
Several processes, on several hosts, may write one dataset at once, a session each; a
killed writer is resumed without losing or doubling a row. One row per labelled ``(frame,
digit)``; columns in :data:`SCHEMA` (format :data:`FORMAT`); rig, mesh and settings in
every file's key-value metadata (``autolabel.rig``, ``autolabel.mesh``,
``autolabel.settings``, ``autolabel.version``). Sessions are identified by ``session_id``
(:func:`default_session_id`); their folders are stored relative to a root that readers can
change (:mod:`autolabel.datasets._paths`). Array layouts (``rotation`` (N, 3, 3), ``tip_2d``
(N, 2, 2) [rear, top], ...) are in :mod:`autolabel.datasets._reader`; merging in
:mod:`autolabel.datasets._merge`; mixed two-finger samples in :mod:`autolabel.datasets._mixup`.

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
from ._merge import MergeReport, merge_datasets
from ._mixup import mixup, mixup_pairs
from ._reader import DatasetWarning, FrameDataset, iter_batches, label_to_class, load, metadata, read_table
from ._schema import CLASS_NAMES, EVIDENCE_COLUMNS, FORMAT, SCHEMA, dataset_mesh_arrays, make_row, mesh_metadata
from ._session_id import assign_session_ids, default_session_id, session_id_of
from ._writer import DatasetWriter

__all__ = [
    "CLASS_NAMES", "EVIDENCE_COLUMNS", "FORMAT", "SCHEMA", "DatasetError", "DatasetWarning", "DatasetWriter",
    "FrameDataset", "MergeReport", "assign_session_ids", "dataset_mesh_arrays", "default_session_id", "export_npz",
    "export_parquet", "iter_batches", "label_to_class", "load", "make_row", "merge_datasets", "mesh_metadata",
    "metadata", "mixup", "mixup_pairs", "read_table", "session_id_of",
]
