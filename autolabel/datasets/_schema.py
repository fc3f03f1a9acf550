"""The dataset's columns, row validation and the key-value metadata of every file.

One row per labelled ``(frame, digit)`` (DESIGN.md, "Dataset (output contract)"). Units:
millimetres in the phone frame, pixels in the view images (pixel ``(0, 0)`` is the centre of
the top-left pixel). ``rotation`` is a row-major 3×3 matrix mapping the phalanx-mesh frame to
the phone frame. A row whose fit did not happen (no finger, no tip found) still exists; its
float fields are NaN, never null, so that every reader sees one dtype per column.

Format 2 (:data:`FORMAT`) added ``session_id`` (what identifies a session's rows,
:mod:`autolabel.datasets._session_id`; ``session`` stays the folder name) and stores
``session_path`` relative to the dataset's session root (:mod:`autolabel.datasets._paths`).
Format 1 datasets read as if ``session_id`` were ``session``; their absolute paths are kept.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pyarrow as pa

from autolabel import __version__

from ..conventions import DIGITS, HANDS
from ..conventions import VIEWS as VIEWS  # re-exported to _reader, _writer and _export
from ..errors import DatasetError

NO_FINGER = "no_finger"
CLASS_NAMES = (NO_FINGER, "thumb", "index")  # class id of a label = its position here
FORMAT = "autolabel.dataset/2"
FORMAT_V1 = "autolabel.dataset/1"

# Hugging Face datasets' ``Image`` feature is stored as this struct; PNG bytes or a path.
IMAGE_STRUCT = pa.struct([("bytes", pa.binary()), ("path", pa.string())])




def _vec(n: int, **meta: str) -> tuple[pa.DataType, dict]:
    return pa.list_(pa.float32(), n), meta


def _field(name: str, type_: pa.DataType | tuple, unit: str | None = None) -> pa.Field:
    if isinstance(type_, tuple):
        type_, meta = type_
    else:
        meta = {"unit": unit} if unit else None
    # Every field stays nullable: Hugging Face datasets turns non-nullable fields nullable
    # anyway, and its Image detection compares whole fields.
    return pa.field(name, type_, nullable=True, metadata=meta)


#: The front end's evidence on a frame (:class:`autolabel.quality.FrontEvidence`), one column
#: per figure and view: what the checks of its masks and tips judged, NaN where not measured.
EVIDENCE_COLUMNS = (
    *(f"{name}_{view}" for name in ("skin", "tip_not_skin", "tip_width", "finger_past_tip") for view in VIEWS),
    "ray_gap_mm",
)

SCHEMA = pa.schema([
    _field("session", pa.string()),
    _field("session_id", pa.string()),
    _field("frame", pa.string()),
    _field("index", pa.int64()),
    _field("hand", pa.string()),
    _field("digit", pa.string()),
    _field("label", pa.string()),
    _field("rotation", _vec(9, layout="row-major 3x3, mesh frame -> phone frame")),
    _field("translation", _vec(3, unit="mm")),
    _field("tip", _vec(3, unit="mm")),
    _field("tip_fit", _vec(3, unit="mm")),
    _field("tip_2d_rear", _vec(2, unit="px")),
    _field("tip_2d_top", _vec(2, unit="px")),
    _field("iou_rear", pa.float32()),
    _field("iou_top", pa.float32()),
    _field("loss", pa.float32()),
    _field("steps", pa.int32()),
    _field("tip_error_2d_rear", pa.float32(), "px"),
    _field("tip_error_2d_top", pa.float32(), "px"),
    _field("accepted", pa.bool_()),
    _field("reason", pa.string()),
    _field("result", pa.string()),
    _field("session_path", pa.string()),
    _field("mask_rear", pa.string()),
    _field("mask_top", pa.string()),
    _field("touch", _vec(3, unit="mm")),
    _field("contact", _vec(3, unit="mm")),
    _field("touch_error_mm", pa.float32(), "mm"),
    _field("touch_height_mm", pa.float32(), "mm"),
    *(_field(name, pa.float32(), "mm" if name.endswith("_mm") else None) for name in EVIDENCE_COLUMNS),
])
"""The columns of every dataset file, in this order."""

#: Columns a row may leave out, with their defaults: the touch and evidence columns came
#: later, and rows built without them (by hand, by an older writer) still validate.
OPTIONAL = {"touch": None, "contact": None, "touch_error_mm": math.nan, "touch_height_mm": math.nan,
            **dict.fromkeys(EVIDENCE_COLUMNS, math.nan)}

COLUMNS = tuple(SCHEMA.names)
VECTOR_SIZES = {f.name: f.type.list_size for f in SCHEMA if pa.types.is_fixed_size_list(f.type)}
FLOAT_COLUMNS = tuple(f.name for f in SCHEMA if f.type == pa.float32())
STRING_COLUMNS = tuple(f.name for f in SCHEMA if f.type == pa.string())
_REQUIRED_TEXT = ("session", "session_id", "frame", "hand")


def make_row(
    *,
    session: str,
    frame: str,
    index: int,
    session_id: str | None = None,
    hand: str,
    digit: str,
    label: str | None = None,
    rotation=None,
    translation=None,
    tip=None,
    tip_fit=None,
    tip_2d_rear=None,
    tip_2d_top=None,
    iou_rear: float = math.nan,
    iou_top: float = math.nan,
    loss: float = math.nan,
    steps: int = 0,
    tip_error_2d_rear: float = math.nan,
    tip_error_2d_top: float = math.nan,
    accepted: bool = False,
    reason: str = "",
    result: str = "",
    session_path: str = "",
    mask_rear: str = "",
    mask_top: str = "",
    touch=None,
    contact=None,
    touch_error_mm: float = math.nan,
    touch_height_mm: float = math.nan,
    evidence: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """One validated dataset row; absent vectors and figures become NaN.

    Parameters
    ----------
    session, frame, index : session (folder) name, frame stem and its time order within the session.
    session_id : the session's stable id (:func:`~autolabel.datasets.default_session_id`);
        defaults to ``session``.
    hand, digit : ``"left"``/``"right"`` and ``"thumb"``/``"index"`` (the session's finger).
    label : class for a trainer, one of :data:`CLASS_NAMES`; defaults to ``digit``. A frame
        without a finger has ``label="no_finger"`` and NaN pose.
    rotation : ``(3, 3)`` or ``(9,)`` row-major, mesh frame → phone frame.
    translation, tip : ``(3,)`` mm in the phone frame: the label, after temporal smoothing
        (:mod:`autolabel.smooth`) where it was applied.
    tip_fit : ``(3,)`` mm: the frame's own fit before smoothing (defaults to ``tip``).
    tip_2d_rear, tip_2d_top : ``(2,)`` px; NaN when the tip was not found in that view.
    accepted, reason : ``reason`` must be empty exactly when ``accepted`` (a rejected row
        says why).
    session_path : folder of the session (exports read ``views/{rear,top}/<frame>.png``
        there): absolute, or relative to the dataset's session root. The writer stores
        absolute paths relative to that root.
    mask_rear, mask_top : refined mask PNG relative to the dataset root, or ``""``.
    touch : ``(3,)`` mm: where the phone's touch log puts the finger on the screen at this
        frame (:mod:`autolabel.touches`); NaN without a touch down.
    contact : ``(3,)`` mm: the label's contact point, where the posed mesh meets the screen
        plane (:func:`autolabel.touches.contact_point`); its ``z`` is the height above it.
    touch_error_mm, touch_height_mm : at frames with a touch, the contact point's in-plane
        distance from the touch and its height above the screen (:func:`autolabel.touches.touch_errors`).
    evidence : the front end's figures by column name (:data:`EVIDENCE_COLUMNS`,
        :meth:`autolabel.quality.FrontEvidence.columns`); those left out are NaN.

    Returns
    -------
    dict
        Column name → value, every column of :data:`SCHEMA` present.

    Examples
    --------
    >>> row = make_row(session="s", frame="000000", index=0, hand="right", digit="index",
    ...                reason="no finger", label="no_finger")
    >>> row["tip"].tolist()
    [nan, nan, nan]
    """
    row = dict(
        session=session, session_id=session if session_id is None else session_id, frame=frame, index=index,
        hand=hand, digit=digit,
        label=digit if label is None else label,
        rotation=rotation, translation=translation, tip=tip, tip_fit=tip if tip_fit is None else tip_fit,
        tip_2d_rear=tip_2d_rear, tip_2d_top=tip_2d_top,
        iou_rear=iou_rear, iou_top=iou_top, loss=loss, steps=steps,
        tip_error_2d_rear=tip_error_2d_rear, tip_error_2d_top=tip_error_2d_top,
        accepted=accepted, reason=reason, result=result, session_path=session_path,
        mask_rear=mask_rear, mask_top=mask_top, touch=touch, contact=contact, touch_error_mm=touch_error_mm,
        touch_height_mm=touch_height_mm,
    )
    unknown = sorted(set(evidence or {}) - set(EVIDENCE_COLUMNS))
    if unknown:
        raise DatasetError(f"make_row: unknown evidence column(s) {unknown}; they are {list(EVIDENCE_COLUMNS)}")
    return _normalise_row({**row, **(evidence or {})}, "make_row")


def _vector(value, n: int, where: str) -> np.ndarray:
    if value is None:
        return np.full(n, np.nan, np.float32)
    try:
        arr = np.asarray(value, dtype=np.float32).reshape(-1)
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: expected {n} numbers, got {value!r}") from None
    if arr.size != n:
        raise DatasetError(f"{where}: expected {n} numbers, got shape {np.shape(value)}")
    return arr


def _normalise_row(row: Mapping[str, Any], where: str) -> dict[str, Any]:
    """Check one row against the contract and convert it to plain values."""
    row = {**{c: v for c, v in OPTIONAL.items() if c not in row}, **row}
    missing = [c for c in COLUMNS if c not in row]
    if missing:
        raise DatasetError(f"{where}: missing column(s) {missing}; every row needs {list(COLUMNS)}")
    extra = sorted(set(row) - set(COLUMNS))
    if extra:
        raise DatasetError(f"{where}: unknown column(s) {extra}")
    out: dict[str, Any] = {}
    for name in STRING_COLUMNS:
        value = row[name]
        out[name] = "" if value is None else str(value)
    for name in _REQUIRED_TEXT:
        if not out[name]:
            raise DatasetError(f"{where}: column {name!r} must not be empty")
    if out["hand"] not in HANDS:
        raise DatasetError(f"{where}: hand {out['hand']!r} is not one of {HANDS}")
    if out["label"] not in CLASS_NAMES:
        raise DatasetError(f"{where}: label {out['label']!r} is not one of {CLASS_NAMES}")
    # A finger row's class is its digit; only a no-finger row may leave the digit open.
    if out["label"] != NO_FINGER and out["label"] != out["digit"]:
        raise DatasetError(f"{where}: label {out['label']!r} disagrees with digit {out['digit']!r}")
    if out["digit"] not in DIGITS and not (out["label"] == NO_FINGER and out["digit"] == ""):
        raise DatasetError(f"{where}: digit {out['digit']!r} is not one of {DIGITS}")
    for name, n in VECTOR_SIZES.items():
        out[name] = _vector(row[name], n, f"{where}: column {name!r}")
    for name in FLOAT_COLUMNS:
        value = row[name]
        try:
            out[name] = np.float32(np.nan if value is None else value)
        except (TypeError, ValueError):
            raise DatasetError(f"{where}: column {name!r} expects a number, got {value!r}") from None
    try:
        out["index"] = int(row["index"])
        out["steps"] = 0 if row["steps"] is None else int(row["steps"])
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: 'index' and 'steps' must be integers") from None
    out["accepted"] = bool(row["accepted"])
    if out["accepted"] == bool(out["reason"]):
        raise DatasetError(
            f"{where}: reason must be empty exactly when accepted "
            f"(accepted={out['accepted']}, reason={out['reason']!r})"
        )
    return {c: out[c] for c in COLUMNS}


def rows_to_table(rows: Sequence[Mapping[str, Any]], metadata: Mapping[str, Any] | None = None) -> pa.Table:
    """Validate rows and build a table with :data:`SCHEMA` and the encoded metadata.

    Parameters
    ----------
    rows : dicts with every column of :data:`SCHEMA` (e.g. from :func:`make_row`).
    metadata : key-value metadata, see :func:`encode_metadata`; ``None`` for none.

    Returns
    -------
    pyarrow.Table
        ``len(rows)`` rows; :class:`DatasetError` names the first bad row and column.
    """
    clean = [_normalise_row(r, f"row {i}") for i, r in enumerate(rows)]
    n = len(clean)
    arrays = []
    for field in SCHEMA:
        name = field.name
        if name in VECTOR_SIZES:
            flat = np.stack([r[name] for r in clean]).reshape(-1) if n else np.zeros(0, np.float32)
            arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(flat, pa.float32()), type=field.type))
        elif field.type == pa.float32():
            arrays.append(pa.array(np.array([r[name] for r in clean], np.float32), pa.float32()))
        else:
            arrays.append(pa.array([r[name] for r in clean], field.type))
    table = pa.Table.from_arrays(arrays, schema=SCHEMA)
    return table.replace_schema_metadata(encode_metadata(metadata) if metadata is not None else None)


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"metadata value of type {type(value).__name__} is not JSON serialisable")


def canonical_json(value) -> str:
    """JSON with sorted keys and no spaces, so equal settings give equal text and hashes."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=_jsonable)


def metadata_key(key: str) -> str:
    """``"rig"`` → ``"autolabel.rig"``; keys already namespaced are kept."""
    return key if key.startswith("autolabel.") or key == "huggingface" else f"autolabel.{key}"


def encode_metadata(metadata: Mapping[str, Any]) -> dict[str, str]:
    """File key-value metadata: ``autolabel.<key>`` → text, plus ``autolabel.version``.

    Parameters
    ----------
    metadata : ``{"rig": dict, "mesh": dict, "settings": dict, ...}``; dict and list values
        are stored as canonical JSON, strings as they are.

    Returns
    -------
    dict[str, str]
        Ready for ``pa.Schema.with_metadata``.
    """
    out = {}
    for key, value in metadata.items():
        out[metadata_key(key)] = value if isinstance(value, str) else canonical_json(value)
    out.setdefault("autolabel.version", __version__)
    return out


def decode_metadata(raw: Mapping[bytes, bytes] | Mapping[str, str] | None) -> dict[str, Any]:
    """Inverse of :func:`encode_metadata`: ``{"rig": dict, ..., "version": str}``.

    Keys outside the ``autolabel.`` namespace (``pandas``, ``huggingface``) are left out.
    """
    out: dict[str, Any] = {}
    for key, value in (raw or {}).items():
        key = key.decode() if isinstance(key, bytes) else key
        value = value.decode() if isinstance(value, bytes) else value
        if not key.startswith("autolabel."):
            continue
        # Only objects and arrays were JSON-encoded; a bare string stays a string.
        out[key[len("autolabel."):]] = json.loads(value) if value[:1] in "{[" else value
    return out


def union_metadata(old: Mapping[str, Any], new: Mapping[str, Any], prefix: str = "") -> tuple[dict, list[str]]:
    """Merge two decoded metadata dicts key by key, nested dicts alike.

    What several writers of one dataset (or the datasets of a merge) say about it is their
    union: ``rig`` holds one entry per session, ``mesh`` one per digit. Where both hold a
    value for the same key and the values differ, that is a conflict.

    Returns
    -------
    (merged, conflicts) : the union (``old``'s value where they conflict), and the dotted keys
        of the conflicts (``"mesh.index.sha1"``).
    """
    merged, conflicts = dict(old), []
    for key, value in new.items():
        where = f"{prefix}.{key}" if prefix else str(key)
        if key not in merged:
            merged[key] = value
        elif isinstance(merged[key], dict) and isinstance(value, dict):
            merged[key], sub = union_metadata(merged[key], value, where)
            conflicts += sub
        elif canonical_json(merged[key]) != canonical_json(value):
            conflicts.append(where)
    return merged, conflicts


def settings_fingerprint(settings: Any) -> str:
    """Short SHA-1 of the canonical JSON of the settings; resume requires it unchanged."""
    return hashlib.sha1(canonical_json(settings).encode()).hexdigest()[:16]


def mesh_metadata(mesh) -> dict[str, Any]:
    """Build the ``autolabel.mesh`` entry of a mesh (any object with the :class:`Mesh` attributes).

    Returns
    -------
    dict
        ``name``, ``tip_index``, ``length_mm``, ``n_vertices``, ``n_faces``, ``sha1`` of the
        float32 vertex bytes (identifies the exact geometry the poses refer to), and the
        geometry itself: ``vertices`` (mm, mesh frame) and ``faces``, so that a dataset of a
        custom or MANO mesh is self-contained (:func:`dataset_mesh_arrays`).
    """
    vertices = np.ascontiguousarray(np.asarray(mesh.vertices, np.float32))
    faces = np.asarray(mesh.faces, np.int64)
    return {
        "name": str(mesh.name),
        "tip_index": int(mesh.tip_index),
        "length_mm": float(mesh.length_mm),
        "n_vertices": int(vertices.shape[0]),
        "n_faces": int(faces.shape[0]),
        "sha1": hashlib.sha1(vertices.tobytes()).hexdigest(),
        # float32 printed to 9 significant digits reads back to the same bits.
        "vertices": [[float(f"{x:.9g}") for x in row] for row in vertices.tolist()],
        "faces": faces.tolist(),
    }


def dataset_mesh_arrays(entry: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, int] | None:
    """``(vertices (V, 3) float32, faces (F, 3) int32, tip_index)`` stored by :func:`mesh_metadata`.

    None for an entry without the geometry (written before it was stored). Raises
    :class:`DatasetError` when the stored vertices do not match the entry's ``sha1``.
    """
    if "vertices" not in entry or "faces" not in entry:
        return None
    vertices = np.asarray(entry["vertices"], np.float32).reshape(-1, 3)
    faces = np.asarray(entry["faces"], np.int32).reshape(-1, 3)
    sha = entry.get("sha1")
    if sha and hashlib.sha1(np.ascontiguousarray(vertices).tobytes()).hexdigest() != sha:
        raise DatasetError(f"mesh {entry.get('name')!r}: the stored vertices do not match their sha1")
    return vertices, faces, int(entry["tip_index"])
