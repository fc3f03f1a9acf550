"""Reading a labelled dataset for display: its rows, rigs and meshes, and each row's layers.

A row's layers per view (:class:`~autolabel.report.ViewLayers`) are drawn from the dataset
alone: the view image and target mask the fit was given, the fitted silhouette rendered by
our own rasterizer from the row's pose, the estimated 2D tip, and the row's 3D tip projected
by :func:`autolabel.geometry.project_points`.
"""

from __future__ import annotations

import functools
import hashlib
import textwrap
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import jax
import numpy as np

from ..conventions import DIGITS, VIEWS
from ..datasets import DatasetError, load, metadata
from ..datasets._reader import dataset_root, read_mask, read_view_image, view_image_path
from ..datasets._schema import dataset_mesh_arrays
from ..errors import SettingsError
from ..geometry import depth_of, project_points
from ..meshes import Mesh, builtin
from ..quality import QualitySettings
from ..rasterizer import Camera, SilhouetteSettings, render_silhouette
from ..rig import PhoneGeometry, Rig, load_rig, rig_from_json
from ..settings import from_dict, to_dict
from ._overlay import ViewLayers, _finite, crop_box, draw_layers

__all__ = [
    "Fits", "dataset_mesh", "distinct_sessions", "fitted_rows", "fitted_silhouette", "frame_layers", "frame_overlays",
    "load_fits", "row_caption", "select_frames", "worst_frames",
]


def _fmt(x, spec: str = ".2f") -> str:
    """Format a number for captions and tables: ``-`` when it is not finite, ``str`` when not a number."""
    try:
        x = float(x)
    except (TypeError, ValueError):
        return str(x)
    return "-" if not np.isfinite(x) else format(x, spec)


@dataclass
class Fits:
    """A loaded dataset with what is needed to draw its fits.

    Attributes
    ----------
    path : Path
        The dataset (directory or parquet file).
    root : Path
        The folder that the ``mask_<view>`` paths are relative to.
    arrays : dict of arrays
        :func:`autolabel.datasets.load` arrays, rows sorted by ``(session, index, digit)``.
    meta : dict
        The dataset-wide metadata.
    meshes : dict
        ``{digit: Mesh or None}``: the mesh each digit's poses refer to, at scale 1 (each
        session's poses refer to it scaled by :meth:`finger_scale`).
    notes : list of str
        What could not be drawn, and why (shown on the page).
    """

    path: Path
    root: Path
    arrays: dict[str, np.ndarray]
    meta: dict
    meshes: dict[str, Mesh | None]
    notes: list[str] = field(default_factory=list)
    _rigs: dict[str, Rig | None] = field(default_factory=dict, repr=False)
    _scales: dict[str, float] = field(default_factory=dict, repr=False)
    _session_meta: dict[str, dict] = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return len(self.arrays.get("frame", ()))

    @property
    def sessions(self) -> list[str]:
        """Session names in the order of their first row."""
        return list(dict.fromkeys(str(s) for s in self.arrays.get("session", ())))

    @property
    def quality(self) -> dict:
        """The acceptance thresholds the labelling used (``settings.quality`` of the metadata)."""
        return dict(self.meta.get("settings", {}).get("quality", {}))

    def segmented(self, session: str) -> bool | None:
        """Whether autolabel segmented a session's masks (its ``masks`` metadata: ``"segmented"`` or ``"given"``).

        None where the dataset does not say (written before 2026-12-24).
        """
        source = self._entry(session, "masks")
        return None if source is None else source == "segmented"

    def quality_for(self, session: str) -> dict:
        """Return the thresholds applied to a session's frames: :attr:`quality`, stricter where it was segmented.

        As :meth:`autolabel.quality.QualitySettings.for_masks`; :attr:`quality` where :meth:`segmented` is
        not True or the stored thresholds are not this version's.
        """
        if not self.segmented(session):
            return self.quality
        try:
            return to_dict(from_dict(QualitySettings, self.quality).for_masks(segmented=True))
        except SettingsError:
            return self.quality

    def _meta_of(self, session: str) -> dict:
        """Return the metadata of a session's first part file (:func:`autolabel.datasets.metadata`); {} if none."""
        if session not in self._session_meta:
            try:
                self._session_meta[session] = metadata(self.path, session=session)
            except DatasetError:
                self._session_meta[session] = {}
        return self._session_meta[session]

    def _entry(self, session: str, key: str):
        """Return a per-session metadata entry (``{session: value}``, by the part files' writer), or None."""
        entries = self._meta_of(session).get(key, {})
        if not isinstance(entries, dict):
            return None
        # Keyed by session id: the part's own session is its only entry.
        return entries.get(session, next(iter(entries.values())) if len(entries) == 1 else None)

    @property
    def silhouette_settings(self) -> SilhouetteSettings:
        """The rasterizer settings the fit used; the defaults where the metadata has none."""
        sil = self.meta.get("settings", {}).get("fit", {}).get("silhouette", {})
        known = {k: v for k, v in sil.items() if k in SilhouetteSettings.__dataclass_fields__}
        try:
            return SilhouetteSettings(**known)
        except (TypeError, ValueError):
            return SilhouetteSettings()

    @property
    def phone(self) -> PhoneGeometry:
        """The phone of the first session with a rig; the paper's when no session has one."""
        for session in self.sessions:
            rig = self.rig(session)
            if rig is not None:
                return rig.phone
        return PhoneGeometry()

    def rig(self, session: str) -> Rig | None:
        """Find a session's rig: its metadata entry, else ``session_path/rig.json``; None if neither."""
        if session not in self._rigs:
            self._rigs[session] = self._find_rig(session)
        return self._rigs[session]

    def _find_rig(self, session: str) -> Rig | None:
        entry = self._meta_of(session).get("rig")
        if isinstance(entry, dict) and session in entry and "views" not in entry:
            entry = entry[session]
        if entry is None:
            entry = self.meta.get("rig", {}).get(session)
        if isinstance(entry, dict) and "views" in entry:
            try:
                return rig_from_json(entry, f"{self.path} metadata (rig of session {session})")
            except ValueError as e:
                self.notes.append(str(e))
        rows = np.nonzero(self.arrays["session"] == session)[0]
        if len(rows) and self.arrays["session_path"][rows[0]]:
            path = Path(str(self.arrays["session_path"][rows[0]])) / "rig.json"
            if path.is_file():
                return load_rig(path)
        self.notes.append(f"session {session}: no rig in the metadata nor a rig.json; tips are not projected")
        return None

    def finger_scale(self, session: str) -> float:
        """Return the scale of the mesh that a session's poses refer to (:mod:`autolabel.scale`).

        The session's ``finger_scale`` metadata, else the settings' fixed scale, else 1.
        """
        if session not in self._scales:
            entry = self._entry(session, "finger_scale")
            fixed = self.meta.get("settings", {}).get("finger_scale", {}).get("scale", 1.0)
            self._scales[session] = float(entry["scale"]) if isinstance(entry, dict) else float(fixed)
        return self._scales[session]

    def row(self, i: int) -> dict:
        """Row ``i`` as a dict of numpy values."""
        return {k: v[i] for k, v in self.arrays.items()}


def dataset_mesh(mesh_meta: Mapping | None, digit: str) -> tuple[Mesh | None, str]:
    """Rebuild the mesh a dataset's metadata names.

    A built-in mesh (``name`` ``thumb``/``index``) is rebuilt by :func:`autolabel.meshes.builtin`,
    scaled to ``length_mm`` when that differs, and accepted when its vertex hash matches
    ``sha1`` (or the metadata has no hash). Anything else cannot be rebuilt.

    Parameters
    ----------
    mesh_meta : mapping, optional
        The metadata's mesh entry (:func:`autolabel.datasets.mesh_metadata`).
    digit : str
        The digit it is for (named in the note).

    Returns
    -------
    (mesh, note) : (Mesh or None, str)
        The mesh and an empty note, or None and why not.
    """
    if not mesh_meta:
        return None, f"{digit}: the dataset names no mesh"
    name = str(mesh_meta.get("name", ""))
    try:
        stored = dataset_mesh_arrays(mesh_meta)
    except DatasetError as e:
        return None, f"{digit}: {e}"
    if stored is not None:
        vertices, faces, tip = stored
        return Mesh(vertices, faces, tip, float(mesh_meta.get("length_mm", 0.0)), name), ""
    if name not in DIGITS:
        return None, f"{digit}: mesh {name!r} is not built in; pass mesh= to draw silhouettes"
    m = builtin(name)
    want = mesh_meta.get("length_mm")
    if want and abs(float(want) - m.length_mm) > 1e-3:
        m = builtin(name, scale=float(want) / m.length_mm)
    sha = mesh_meta.get("sha1")
    got = hashlib.sha1(np.ascontiguousarray(np.asarray(m.vertices, np.float32)).tobytes()).hexdigest()
    if sha and sha != got:
        return None, (f"{digit}: the dataset's mesh {name!r} (sha1 {sha[:8]}) differs from the built-in "
                      f"one ({got[:8]}); pass mesh= to draw silhouettes")
    return m, ""


def distinct_sessions(arrays: Mapping[str, np.ndarray]) -> np.ndarray:
    """Return the ``session`` column with each name that several session ids share replaced by the ids.

    Parameters
    ----------
    arrays : a dataset's columns (:func:`autolabel.datasets.load`); ``session_id`` optional.

    Returns
    -------
    ``(N,)`` one distinct value per session: its name where that is unique, else its id.
    """
    names = np.asarray(arrays["session"])
    ids = arrays.get("session_id")
    if ids is None:
        return names
    ids = np.asarray(ids)
    out = names.astype(object)
    for name in dict.fromkeys(names.tolist()):
        rows = names == name
        if len(set(ids[rows].tolist())) > 1:
            out[rows] = ids[rows]
    return out.astype(str)


def load_fits(dataset, mesh: Mesh | Mapping[str, Mesh] | None = None, session: str | None = None) -> Fits:
    """Read a labelled dataset for inspection.

    Parameters
    ----------
    dataset : str or Path
        Dataset directory or parquet file.
    mesh : Mesh or mapping, optional
        The mesh the poses refer to (or ``{digit: Mesh}``); default: rebuilt from the
        metadata (:func:`dataset_mesh`).
    session : str, optional
        Keep only this session's rows: a session name (every session of that name) or id.

    Returns
    -------
    Fits
        The rows, metadata and meshes; rigs are read when first asked for. Sessions that
        share a folder name (``day1/s01`` and ``day2/s01``) are kept apart: their rows'
        ``session`` is their session id, which the report groups and titles by.
    """
    path = Path(dataset)
    arrays = load(path)
    if session is not None:
        keep = (arrays["session"] == session) | (arrays.get("session_id", arrays["session"]) == session)
        if not keep.any():
            raise DatasetError(f"{path}: no rows of session {session!r} "
                               f"(sessions: {sorted(set(arrays['session'].tolist()))})")
        arrays = {k: v[keep] for k, v in arrays.items()}
    arrays["session"] = distinct_sessions(arrays)
    meta = metadata(path)
    meshes, notes = {}, []
    for d in sorted({str(d) for d in arrays.get("digit", ())}):
        if isinstance(mesh, Mesh):
            meshes[d] = mesh
        elif isinstance(mesh, Mapping) and d in mesh:
            meshes[d] = mesh[d]
        else:
            entry = meta.get("mesh", {})
            entry = entry.get(d, entry if "name" in entry else None)
            meshes[d], note = dataset_mesh(entry, d)
            if note:
                notes.append(note)
    return Fits(path, dataset_root(path), arrays, meta, meshes, notes)


@functools.partial(jax.jit, static_argnames=("settings",))
def _render_window(camera: Camera, vertices, faces, origin, settings: SilhouetteSettings):
    return render_silhouette(camera, vertices, faces, origin, settings)


def fitted_silhouette(
    camera: Camera,
    mesh: Mesh,
    rotation,
    translation,
    settings: SilhouetteSettings = SilhouetteSettings(),
    margin_px: int = 6,
) -> np.ndarray:
    """Render a posed mesh's soft silhouette over a whole view, with the fit's own rasterizer.

    Windows of ``settings.window`` px (:func:`autolabel.rasterizer.render_silhouette`, as
    the fit renders them) are tiled over the bounding box of the projected vertices grown by
    ``margin_px``; the rest of the view is 0.

    Parameters
    ----------
    camera : Camera
        The view's camera.
    mesh : Mesh
        The phalanx mesh, in its own frame.
    rotation : ``(3, 3)`` array
        Mesh frame → phone frame.
    translation : ``(3,)`` array
        mm.
    settings : SilhouetteSettings
        Rasterizer settings (σ in px², window size, near plane).
    margin_px : int
        Room around the projected vertices, for the silhouette's soft edge.

    Returns
    -------
    ``(H, W)`` float32 array
        The silhouette in [0, 1]; all 0 for a non-finite pose or a mesh behind the camera.
    """
    w, h = camera.image_size
    out = np.zeros((h, w), np.float32)
    R = np.asarray(rotation, np.float64).reshape(3, 3)
    t = np.asarray(translation, np.float64).reshape(3)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return out
    verts = np.asarray(mesh.vertices, np.float64) @ R.T + t
    front = depth_of(camera, verts) > settings.z_near_mm
    if not front.any():
        return out
    uv = project_points(camera, verts[front])
    lo = np.maximum(np.floor(uv.min(0)) - margin_px, 0)
    hi = np.minimum(np.ceil(uv.max(0)) + margin_px, [w - 1, h - 1])
    if np.any(hi < lo):
        return out
    S = settings.window
    verts32, faces = verts.astype(np.float32), np.asarray(mesh.faces, np.int32)
    for v0 in range(int(lo[1]), int(hi[1]) + 1, S):
        for u0 in range(int(lo[0]), int(hi[0]) + 1, S):
            A = np.asarray(_render_window(camera, verts32, faces, np.array([u0, v0], np.float32), settings))
            hh, ww = min(S, h - v0), min(S, w - u0)
            out[v0 : v0 + hh, u0 : u0 + ww] = np.maximum(out[v0 : v0 + hh, u0 : u0 + ww], A[:hh, :ww])
    return out


def frame_layers(fits: Fits, i: int) -> dict[str, ViewLayers]:
    """Gather what each view of row ``i`` shows.

    Parameters
    ----------
    fits : Fits
        From :func:`load_fits`.
    i : int
        Row number.

    Returns
    -------
    dict
        ``{view: ViewLayers}`` in the order of :data:`~autolabel.conventions.VIEWS`. The
        silhouette is None without a pose, a rig or a mesh; the projected tip without a tip or
        a rig; the mask and estimated tip where the row has none.
    """
    a = fits.arrays
    frame = str(a["frame"][i])
    rig = fits.rig(str(a["session"][i]))
    mesh = fits.meshes.get(str(a["digit"][i]))
    factor = fits.finger_scale(str(a["session"][i]))
    if mesh is not None and factor != 1.0:
        mesh = mesh.scaled(factor)
    R, t, tip = a["rotation"][i], a["translation"][i], a["tip"][i]
    fitted = bool(np.all(np.isfinite(R)) and np.all(np.isfinite(t)))
    out = {}
    for view in VIEWS:
        image = read_view_image(view_image_path(str(a["session_path"][i]), view, frame))
        rel = str(a[f"mask_{view}"][i])
        mask = read_mask(fits.root / rel) if rel else None
        cam = rig[view] if rig is not None and view in rig.cameras else None
        sil = None
        if fitted and cam is not None and mesh is not None:
            sil = fitted_silhouette(cam, mesh, R, t, fits.silhouette_settings)
        proj = project_points(cam, tip)[0] if cam is not None and _finite(tip) else None
        est = a[f"tip_2d_{view}"][i]
        out[view] = ViewLayers(image, mask, sil, est if _finite(est) else None, proj)
    return out


def frame_overlays(fits: Fits, i: int, scale: int = 1, zoom: bool = False, size_px: int = 256) -> dict[str, np.ndarray]:
    """Draw each view of row ``i`` with its layers (:func:`frame_layers`, :func:`~autolabel.report.draw_layers`).

    Parameters
    ----------
    fits, i : Fits, int
        The dataset and the row, as for :func:`frame_layers`.
    scale : int
        Integer upscaling of whole views.
    zoom : bool
        Crop each view to the finger (:func:`~autolabel.report.crop_box`) and draw it
        ``size_px`` wide.
    size_px : int
        Side of a zoomed drawing.

    Returns
    -------
    dict
        ``{view: (h, w, 3) uint8 drawing}``.
    """
    out = {}
    for v, L in frame_layers(fits, i).items():
        out[v] = draw_layers(L, box=crop_box(L), size_px=size_px) if zoom else draw_layers(L, scale)
    return out


def row_caption(row: Mapping) -> list[str]:
    """Describe a row in a few short lines, for sheets and figure titles.

    Parameters
    ----------
    row : mapping
        One row (:meth:`Fits.row`).

    Returns
    -------
    list of str
        ``session/frame #index``, acceptance, loss and steps; the IoUs and 2D tip errors per
        view (rear/top); then the reason for a rejection, wrapped to two lines at most.
    """
    status = "ok" if bool(row["accepted"]) else "REJ"
    first = (f"{row['session']}/{row['frame']} #{int(row['index'])} {status}  loss {_fmt(row['loss'], '.1f')}"
             f"  steps {int(row['steps'])}")
    second = (f"IoU {_fmt(row['iou_rear'])}/{_fmt(row['iou_top'])}  tip err "
              f"{_fmt(row['tip_error_2d_rear'], '.1f')}/{_fmt(row['tip_error_2d_top'], '.1f')} px")
    lines = [first, second]
    if str(row["reason"]):
        lines += textwrap.wrap(str(row["reason"]), 68, max_lines=2, placeholder=" ...")
    return lines


def select_frames(arrays: Mapping[str, np.ndarray], frames: Iterable) -> list[int]:
    """Find the rows of frames given by name.

    Parameters
    ----------
    arrays : mapping of arrays
        Dataset arrays (:attr:`Fits.arrays`).
    frames : iterable
        ``(session, frame)`` pairs, ``"session/frame"`` strings, frame stems (a bare stem
        matches that frame in every session) or row numbers (ints).

    Returns
    -------
    list of int
        Row numbers, each once, in the order given.

    Raises
    ------
    DatasetError
        Naming a frame that matches no row.
    """
    sess, stem = arrays["session"], arrays["frame"]
    out: list[int] = []
    for f in frames:
        if isinstance(f, (int, np.integer)):
            hit = [int(f)]
        elif isinstance(f, (tuple, list)) and len(f) == 2:
            hit = np.nonzero((sess == str(f[0])) & (stem == str(f[1])))[0].tolist()
        else:
            text = str(f)
            hit = np.nonzero(stem == text)[0].tolist()
            if not hit and "/" in text:
                s, fr = text.rsplit("/", 1)
                hit = np.nonzero((sess == s) & (stem == fr))[0].tolist()
        if not hit:
            raise DatasetError(f"frame {f!r} matches no row (give a stem, 'session/frame' or (session, frame))")
        out += [h for h in hit if h not in out]
    return out


def fitted_rows(arrays: Mapping[str, np.ndarray]) -> np.ndarray:
    """Mark the rows whose pose was solved (finite loss and tip).

    Parameters
    ----------
    arrays : mapping of arrays
        Dataset arrays.

    Returns
    -------
    ``(N,)`` bool array
    """
    return np.isfinite(arrays["loss"]) & np.all(np.isfinite(arrays["tip"]), axis=1)


def worst_frames(arrays: Mapping[str, np.ndarray], k: int = 12) -> dict[str, list[int]]:
    """Rank the worst fits, by group.

    Parameters
    ----------
    arrays : mapping of arrays
        Dataset arrays.
    k : int
        Rows per group.

    Returns
    -------
    dict
        ``{"highest loss": ..., "lowest IoU": ..., "rejected": ..., "largest touch error": ...}``
        row numbers: the ``k`` fitted rows of highest loss, the ``k`` of lowest
        ``min(iou_rear, iou_top)``, up to ``k`` rejected rows (fitted ones first, by loss,
        then those never fitted), and the ``k`` fitted rows farthest from their frame's touch
        (``touch_error_mm``). Empty groups are left out.
    """
    fitted = np.nonzero(fitted_rows(arrays))[0]
    out: dict[str, list[int]] = {}
    if len(fitted) and k > 0:
        loss = arrays["loss"][fitted]
        out["highest loss"] = fitted[np.argsort(-loss, kind="stable")[:k]].tolist()
        iou = np.minimum(np.nan_to_num(arrays["iou_rear"][fitted], nan=-1),
                         np.nan_to_num(arrays["iou_top"][fitted], nan=-1))
        out["lowest IoU"] = fitted[np.argsort(iou, kind="stable")[:k]].tolist()
    rej = np.nonzero(~arrays["accepted"])[0]
    if len(rej) and k > 0:
        fit = fitted_rows(arrays)[rej]
        loss = np.nan_to_num(arrays["loss"][rej], nan=-np.inf)
        order = np.lexsort((-loss, ~fit))
        out["rejected"] = rej[order][:k].tolist()
    touched = np.nonzero(fitted_rows(arrays) & np.isfinite(arrays.get("touch_error_mm", np.nan)))[0]
    if len(touched) and k > 0:
        out["largest touch error"] = touched[np.argsort(-arrays["touch_error_mm"][touched], kind="stable")[:k]].tolist()
    return out
