"""Looking at fits: overlays, contact sheets, quality plots and one static HTML page.

The entry point is :func:`inspect_dataset` (what ``autolabel inspect`` calls). It reads a
labelled dataset (DESIGN.md's output contract) and writes into ``out_dir``::

    index.html              one static page; every image is a relative link
    sheet_<group>.png       contact sheets: both views of each chosen frame
    timeline_<session>.png  loss, IoU (rear, top), steps and tip x, y, z over the frame index
    histograms.png          the quality figures, the acceptance thresholds as vertical lines
    trajectory.png          3D tips in the phone frame, top (x–y) and side (y–z) projections

A contact-sheet cell shows a frame's view image with four layers (:func:`draw_fit_overlay`):

* the **target** mask (the refined distal-phalanx mask the fit was given): a green tint;
* the **fitted silhouette**, rendered by our own rasterizer
  (:func:`autolabel.rasterizer.render_silhouette`, windows tiled over the view) from the
  row's pose and the dataset's mesh, thresholded at 0.5: a magenta outline;
* the **estimated 2D tip** of the row (``tip_2d_<view>``, what tip detection found): a
  yellow cross;
* the **projected 3D tip** (the row's ``tip`` through the view's camera): a cyan dot.

A good fit has the magenta outline on the green tint's border and the cyan dot in the
yellow cross. Sheets show 256 px crops around the finger (``zoom``, :func:`crop_box`);
:func:`fit_figure` shows the whole views and the crops. Cameras come from the dataset's metadata (per session), falling back on the
session's ``rig.json``; the mesh from the metadata's ``mesh`` entry, rebuilt with
:func:`autolabel.meshes.builtin` when it is a built-in one (checked by its vertex hash), else
given by the caller. Without a mesh the silhouette layer is left out and the page says so.

Figures are built with :class:`matplotlib.figure.Figure` (no pyplot state), so this module
works headless and leaves a notebook's backend alone. The notebooks use :func:`fit_figure`.

The last section holds what the
calibration notebook needs: a planar-texture renderer for
synthetic ChArUco/marker views (:func:`render_plane`, :func:`synthetic_calibration_views`),
the mirror planes implied by a rig (:func:`mirror_planes`) and a 3D figure of the virtual
cameras (:func:`rig_figure`).
"""

from __future__ import annotations

import functools
import hashlib
import html
import textwrap
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import cv2
import jax
import numpy as np
from matplotlib.figure import Figure

from .datasets import DatasetError, dataset_root, load, metadata, safe_name
from .datasets._reader import read_mask, read_view_image, view_image_path
from .meshes import Mesh, builtin
from .rasterizer import Camera, SilhouetteSettings, project, render_silhouette
from .rig import PhoneGeometry, Rig, load_rig, rig_from_json

_PHONE = PhoneGeometry()
PHONE_SIZE_MM, SCREEN_SIZE_MM, SCREEN_TOP_MM = _PHONE.body_mm, _PHONE.screen_size_mm, 9.5
FRONT_CAMERA_MM, TOP_MIRROR_Z_MM = _PHONE.front_camera_mm, _PHONE.top_mirror_z_mm

VIEWS = ("rear", "top")

#: Overlay colours (RGB).
MASK_RGB = (40, 220, 60)
SILHOUETTE_RGB = (255, 0, 255)
TIP_EST_RGB = (255, 235, 0)
TIP_PROJ_RGB = (0, 230, 255)
ACCEPTED_COLOUR = "tab:blue"
REJECTED_COLOUR = "tab:red"

#: Phone body thickness for the side projection (Pixel 3), mm.
PHONE_THICKNESS_MM = 7.9

QUALITY_FIGURES = ("iou_rear", "iou_top", "tip_error_2d_rear", "tip_error_2d_top", "loss", "steps")


# ----------------------------------------------------------------------------- drawing


def _to_px(uv, scale: float) -> np.ndarray:
    """View pixel → pixel of a ``scale``× image (pixel centres at integers in both)."""
    return (np.asarray(uv, np.float64) + 0.5) * scale - 0.5


def _finite(uv) -> bool:
    return uv is not None and bool(np.all(np.isfinite(np.asarray(uv, np.float64))))


def draw_fit_overlay(
    view_rgb: np.ndarray,
    mask: np.ndarray | None = None,
    silhouette: np.ndarray | None = None,
    tip_est=None,
    tip_proj=None,
    scale: int = 1,
    mask_alpha: float = 0.35,
) -> np.ndarray:
    """One view image with the fit's layers drawn over it.

    Parameters
    ----------
    view_rgb : (H, W, 3) uint8 RGB view image (a grey (H, W) image is accepted).
    mask : (H, W) target mask (nonzero = finger), drawn as a green tint; None to skip.
    silhouette : (H, W) fitted soft silhouette in [0, 1] (or bool); its 0.5 level set is
        drawn as a magenta outline (``cv2.findContours`` / ``cv2.drawContours``).
    tip_est : (2,) estimated 2D tip (px): a yellow cross. NaN or None to skip.
    tip_proj : (2,) projected 3D tip (px): a cyan dot, drawn last, so the pixel at its
        position is :data:`TIP_PROJ_RGB`.
    scale : integer upscaling of the output, for legibility (coordinates follow).
    mask_alpha : opacity of the tint.

    Returns
    -------
    (H·scale, W·scale, 3) uint8 RGB.

    Example
    -------
    >>> img = np.zeros((64, 64, 3), np.uint8)
    >>> out = draw_fit_overlay(img, tip_proj=(30.0, 20.0))
    >>> tuple(out[20, 30]) == TIP_PROJ_RGB
    True
    """
    img = np.asarray(view_rgb)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    img = img[..., :3].astype(np.uint8)
    s = max(1, int(scale))
    h, w = img.shape[:2]
    out = cv2.resize(img, (w * s, h * s), interpolation=cv2.INTER_NEAREST) if s > 1 else img.copy()
    if mask is not None:
        m = np.asarray(mask) > 0
        if m.shape != (h, w):
            raise ValueError(f"mask is {m.shape[1]}x{m.shape[0]} px, view image {w}x{h}")
        if s > 1:
            m = cv2.resize(m.astype(np.uint8), (w * s, h * s), interpolation=cv2.INTER_NEAREST) > 0
        tint = np.asarray(MASK_RGB, np.float32)
        out[m] = np.round((1 - mask_alpha) * out[m].astype(np.float32) + mask_alpha * tint).astype(np.uint8)
    if silhouette is not None:
        a = np.asarray(silhouette, np.float32)
        if a.shape != (h, w):
            raise ValueError(f"silhouette is {a.shape[1]}x{a.shape[0]} px, view image {w}x{h}")
        if s > 1:
            a = cv2.resize(a, (w * s, h * s), interpolation=cv2.INTER_LINEAR)
        contours, _ = cv2.findContours((a >= 0.5).astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, SILHOUETTE_RGB, 1 if s < 3 else 2, cv2.LINE_8)
    if _finite(tip_est):
        u, v = np.round(_to_px(tip_est, s)).astype(int)
        cv2.drawMarker(out, (int(u), int(v)), TIP_EST_RGB, cv2.MARKER_CROSS, 6 * s + 3, 1, cv2.LINE_8)
    if _finite(tip_proj):
        u, v = np.round(_to_px(tip_proj, s)).astype(int)
        cv2.circle(out, (int(u), int(v)), max(2, s + 1), TIP_PROJ_RGB, -1, cv2.LINE_8)
    return out


def _caption(lines: Sequence[str], width: int, colour=(255, 255, 255), bg=(30, 30, 30)) -> np.ndarray:
    line_h = 14
    band = np.full((line_h * len(lines) + 4, width, 3), bg, np.uint8)
    for k, text in enumerate(lines):
        cv2.putText(band, text, (10, 12 + k * line_h), cv2.FONT_HERSHEY_SIMPLEX, 0.38, colour, 1, cv2.LINE_AA)
    return band


def contact_sheet(
    cells: Sequence[tuple[Sequence[np.ndarray], Sequence[str], bool]], cols: int = 3, gap: int = 6
) -> np.ndarray:
    """Compose cells into one RGB image.

    Parameters
    ----------
    cells : ``(images, caption_lines, accepted)`` per cell; the images (one per view, same
        height) are put side by side under the caption; the caption band is green-edged
        for accepted rows, red-edged for rejected ones.
    cols : cells per row.

    Returns
    -------
    (H, W, 3) uint8 RGB.
    """
    if not cells:
        return np.full((40, 300, 3), 255, np.uint8)
    built = []
    n_lines = max(len(c[1]) for c in cells)
    for images, lines, accepted in cells:
        row = [images[0]]
        for im in images[1:]:
            row += [np.full((im.shape[0], 2, 3), 255, np.uint8), im]
        body = np.concatenate(row, axis=1)
        lines = list(lines) + [""] * (n_lines - len(lines))
        cap = _caption(lines, body.shape[1])
        edge = (60, 200, 90) if accepted else (230, 60, 60)
        cap[:, :6] = edge
        built.append(np.concatenate([cap, body], axis=0))
    ch = max(c.shape[0] for c in built)
    cw = max(c.shape[1] for c in built)
    cols = max(1, min(cols, len(built)))
    rows = -(-len(built) // cols)
    sheet = np.full((rows * (ch + gap) + gap, cols * (cw + gap) + gap, 3), 255, np.uint8)
    for k, c in enumerate(built):
        r, q = divmod(k, cols)
        y, x = gap + r * (ch + gap), gap + q * (cw + gap)
        sheet[y : y + c.shape[0], x : x + c.shape[1]] = c
    return sheet


def _write_png(path: Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: could not write image")


# ----------------------------------------------------------------------------- rendering


@functools.partial(jax.jit, static_argnames=("settings",))
def _render_window(camera: Camera, vertices, faces, origin, settings: SilhouetteSettings):
    return render_silhouette(camera, vertices, faces, origin, settings)


def project_points(camera: Camera, points_mm) -> np.ndarray:
    """``(N, 2)`` pixels of phone-frame points ``(N, 3)`` through ``camera`` (our projection)."""
    uv, _ = project(camera, np.asarray(points_mm, np.float32).reshape(-1, 3))
    return np.asarray(uv, np.float64)


def fitted_silhouette(
    camera: Camera,
    mesh: Mesh,
    rotation,
    translation,
    settings: SilhouetteSettings = SilhouetteSettings(),
    margin_px: int = 6,
) -> np.ndarray:
    """The soft silhouette ``(H, W)`` of ``mesh`` posed by ``(rotation, translation)`` over the whole view.

    Windows of ``settings.window`` px (the fit's own renderer,
    :func:`autolabel.rasterizer.render_silhouette`) are tiled over the bounding box of the
    projected vertices grown by ``margin_px``; the rest of the view is 0.

    Parameters
    ----------
    camera : the view's camera.
    mesh : the phalanx mesh (mesh frame).
    rotation : (3, 3) mesh → phone; translation : (3,) mm.
    settings : rasterizer settings (σ in px², window size).
    """
    w, h = camera.image_size
    out = np.zeros((h, w), np.float32)
    R = np.asarray(rotation, np.float64).reshape(3, 3)
    t = np.asarray(translation, np.float64).reshape(3)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return out
    verts = (np.asarray(mesh.vertices, np.float64) @ R.T + t).astype(np.float32)
    uv, depth = project(camera, verts)
    uv, depth = np.asarray(uv), np.asarray(depth)
    front = depth > settings.z_near_mm
    if not front.any():
        return out
    lo = np.floor(uv[front].min(0)) - margin_px
    hi = np.ceil(uv[front].max(0)) + margin_px
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [w - 1, h - 1])
    if np.any(hi < lo):
        return out
    S = settings.window
    faces = np.asarray(mesh.faces, np.int32)
    for v0 in range(int(lo[1]), int(hi[1]) + 1, S):
        for u0 in range(int(lo[0]), int(hi[0]) + 1, S):
            A = np.asarray(_render_window(camera, verts, faces, np.array([u0, v0], np.float32), settings))
            hh, ww = min(S, h - v0), min(S, w - u0)
            out[v0 : v0 + hh, u0 : u0 + ww] = np.maximum(out[v0 : v0 + hh, u0 : u0 + ww], A[:hh, :ww])
    return out


# ----------------------------------------------------------------------------- datasets


@dataclass
class Fits:
    """A loaded dataset with what is needed to draw its fits.

    Attributes:
        path: the dataset.
        root: the folder that ``mask_<view>`` paths are relative to.
        arrays: :func:`autolabel.datasets.load` arrays (module layout), sorted by
            ``(session, index, digit)``.
        meta: the dataset-wide metadata.
        meshes: ``{digit: Mesh or None}``.
        notes: what could not be drawn, and why (shown on the page).
    """

    path: Path
    root: Path
    arrays: dict[str, np.ndarray]
    meta: dict
    meshes: dict[str, Mesh | None]
    notes: list[str] = field(default_factory=list)
    _rigs: dict[str, Rig | None] = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return len(self.arrays.get("frame", ()))

    @property
    def sessions(self) -> list[str]:
        return list(dict.fromkeys(str(s) for s in self.arrays.get("session", ())))

    @property
    def quality(self) -> dict:
        return dict(self.meta.get("settings", {}).get("quality", {}))

    @property
    def silhouette_settings(self) -> SilhouetteSettings:
        sil = self.meta.get("settings", {}).get("fit", {}).get("silhouette", {})
        known = {k: v for k, v in sil.items() if k in SilhouetteSettings.__dataclass_fields__}
        try:
            return SilhouetteSettings(**known)
        except (TypeError, ValueError):
            return SilhouetteSettings()

    def rig(self, session: str) -> Rig | None:
        """The session's rig: its metadata entry, else ``session_path/rig.json``; None if neither."""
        if session not in self._rigs:
            self._rigs[session] = self._find_rig(session)
        return self._rigs[session]

    def _find_rig(self, session: str) -> Rig | None:
        entry = None
        try:
            entry = metadata(self.path, session=session).get("rig")
        except DatasetError:
            pass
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

    def row(self, i: int) -> dict:
        """Row ``i`` as a dict of numpy values."""
        return {k: v[i] for k, v in self.arrays.items()}

    def index_of(self, session: str, frame: str) -> int:
        hit = np.nonzero((self.arrays["session"] == session) & (self.arrays["frame"] == frame))[0]
        if not len(hit):
            raise DatasetError(f"{self.path}: no row for session {session!r}, frame {frame!r}")
        return int(hit[0])


def dataset_mesh(mesh_meta: Mapping | None, digit: str) -> tuple[Mesh | None, str]:
    """Rebuild the mesh a dataset names: ``(Mesh or None, note)``.

    A built-in mesh (``name`` ``thumb``/``index``) is rebuilt by :func:`autolabel.meshes.builtin`,
    scaled by ``length_mm`` when that differs, and accepted when its vertex hash (``sha1``)
    matches, or when the metadata has no hash. Anything else returns None and says why.
    """
    if not mesh_meta:
        return None, f"{digit}: the dataset names no mesh"
    name = str(mesh_meta.get("name", ""))
    if name not in ("thumb", "index"):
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


def load_fits(dataset, mesh: Mesh | Mapping[str, Mesh] | None = None, session: str | None = None) -> Fits:
    """Read ``dataset`` for inspection.

    Parameters
    ----------
    dataset : dataset directory or parquet file.
    mesh : the mesh the poses refer to (or ``{digit: Mesh}``); default from the metadata.
    session : keep only this session's rows.
    """
    path = Path(dataset)
    arrays = load(path)
    if session is not None:
        keep = arrays["session"] == session
        if not keep.any():
            raise DatasetError(f"{path}: no rows of session {session!r} (sessions: {sorted(set(arrays['session'].tolist()))})")
        arrays = {k: v[keep] for k, v in arrays.items()}
    meta = metadata(path)
    digits = sorted(set(str(d) for d in arrays.get("digit", ()))) or []
    meshes, notes = {}, []
    for d in digits:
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


@dataclass
class ViewLayers:
    """What one view of one row shows: image, target mask, fitted silhouette and tips."""

    image: np.ndarray
    mask: np.ndarray | None
    silhouette: np.ndarray | None
    tip_est: np.ndarray | None
    tip_proj: np.ndarray | None


def frame_layers(fits: Fits, i: int) -> dict[str, ViewLayers]:
    """``{view: ViewLayers}`` of row ``i`` (missing layers are None)."""
    a = fits.arrays
    session = str(a["session"][i])
    frame = str(a["frame"][i])
    rig = fits.rig(session)
    mesh = fits.meshes.get(str(a["digit"][i]))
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
        proj = project_points(cam, tip)[0] if cam is not None and np.all(np.isfinite(tip)) else None
        est = a[f"tip_2d_{view}"][i]
        out[view] = ViewLayers(image, mask, sil, est if _finite(est) else None, proj)
    return out


def crop_box(layers: ViewLayers, margin_px: int = 12, min_side_px: int = 48) -> tuple[int, int, int]:
    """A square ``(u0, v0, side)`` of the view around the finger: the mask, the silhouette and the tips.

    The whole view when there is nothing to frame.
    """
    h, w = layers.image.shape[:2]
    us, vs = [], []
    for layer in (layers.mask, None if layers.silhouette is None else layers.silhouette >= 0.5):
        if layer is not None and np.any(layer):
            ys, xs = np.nonzero(layer)
            us += [xs.min(), xs.max()]
            vs += [ys.min(), ys.max()]
    for tip in (layers.tip_est, layers.tip_proj):
        if _finite(tip):
            us.append(float(tip[0]))
            vs.append(float(tip[1]))
    if not us:
        return 0, 0, min(w, h)
    side = int(np.ceil(max(max(us) - min(us), max(vs) - min(vs)))) + 1 + 2 * margin_px
    side = int(min(max(side, min_side_px), w, h))
    cu, cv = (min(us) + max(us)) / 2, (min(vs) + max(vs)) / 2
    u0 = int(np.clip(round(cu - side / 2), 0, w - side))
    v0 = int(np.clip(round(cv - side / 2), 0, h - side))
    return u0, v0, side


def draw_layers(layers: ViewLayers, scale: int = 1, box: tuple[int, int, int] | None = None,
                size_px: int | None = None) -> np.ndarray:
    """:func:`draw_fit_overlay` of one view's layers, optionally cropped to ``box`` (``(u0, v0, side)``).

    With ``size_px`` the crop is drawn at the integer scale that reaches at least that size,
    then resized (area averaging) to ``size_px`` × ``size_px``.
    """
    L = layers
    if box is None:
        return draw_fit_overlay(L.image, L.mask, L.silhouette, L.tip_est, L.tip_proj, scale)
    u0, v0, side = box
    sl = (slice(v0, v0 + side), slice(u0, u0 + side))
    shift = np.array([u0, v0], np.float64)
    crop = lambda x: None if x is None else x[sl]  # noqa: E731
    move = lambda tip: None if tip is None else np.asarray(tip, np.float64) - shift  # noqa: E731
    s = max(1, int(np.ceil(size_px / side))) if size_px else scale
    out = draw_fit_overlay(L.image[sl], crop(L.mask), crop(L.silhouette), move(L.tip_est), move(L.tip_proj), s)
    if size_px and out.shape[0] != size_px:
        out = cv2.resize(out, (size_px, size_px), interpolation=cv2.INTER_AREA)
    return out


def frame_overlays(fits: Fits, i: int, scale: int = 1, zoom: bool = False, size_px: int = 256) -> dict[str, np.ndarray]:
    """``{view: overlay RGB}`` of row ``i`` (:func:`draw_fit_overlay` of :func:`frame_layers`).

    ``zoom``: crop each view to the finger (:func:`crop_box`) and draw it ``size_px`` wide.
    """
    out = {}
    for v, L in frame_layers(fits, i).items():
        out[v] = draw_layers(L, box=crop_box(L), size_px=size_px) if zoom else draw_layers(L, scale)
    return out


def _fmt(x, spec=".2f") -> str:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return str(x)
    return "-" if not np.isfinite(x) else format(x, spec)


def row_caption(row: Mapping) -> list[str]:
    """Two short lines describing a row (for sheets and figure titles)."""
    status = "ok" if bool(row["accepted"]) else "REJ"
    first = (f"{row['session']}/{row['frame']} #{int(row['index'])} {status}  loss {_fmt(row['loss'], '.1f')}"
             f"  steps {int(row['steps'])}")
    second = (f"IoU {_fmt(row['iou_rear'])}/{_fmt(row['iou_top'])}  tip err "
              f"{_fmt(row['tip_error_2d_rear'], '.1f')}/{_fmt(row['tip_error_2d_top'], '.1f')} px")
    lines = [first, second]
    if str(row["reason"]):
        lines += textwrap.wrap(str(row["reason"]), 68, max_lines=2, placeholder=" ...")
    return lines


def fit_figure(fits: Fits, frame, scale: int = 2, truth_tip=None) -> Figure:
    """A figure of one row's two views with the fit's layers (for notebooks): whole views
    above, crops around the finger below.

    Parameters
    ----------
    fits : from :func:`load_fits`.
    frame : row number, ``(session, frame)`` or a frame stem.
    scale : overlay upscaling.
    truth_tip : optional (3,) true tip (mm) to print beside the fitted one.
    """
    i = select_frames(fits.arrays, [frame])[0] if not isinstance(frame, (int, np.integer)) else int(frame)
    row = fits.row(i)
    layers = frame_layers(fits, i)
    fig = Figure(figsize=(9, 9.5), layout="constrained")
    axes = fig.subplots(2, 2)
    for k, v in enumerate(VIEWS):
        axes[0, k].imshow(draw_layers(layers[v], scale))
        axes[0, k].set_title(v)
        box = crop_box(layers[v])
        axes[1, k].imshow(draw_layers(layers[v], box=box, size_px=256 * scale))
        axes[1, k].set_title(f"{v}, zoom: u {box[0]}–{box[0] + box[2]}, v {box[1]}–{box[1] + box[2]}", fontsize=8)
        for ax in axes[:, k]:
            ax.set_axis_off()
    title = "\n".join(row_caption(row))
    tip = row["tip"]
    if np.all(np.isfinite(tip)):
        title += f"\ntip ({tip[0]:.1f}, {tip[1]:.1f}, {tip[2]:.1f}) mm"
        if truth_tip is not None:
            title += f"; truth ({truth_tip[0]:.1f}, {truth_tip[1]:.1f}, {truth_tip[2]:.1f}), error {np.linalg.norm(tip - truth_tip):.2f} mm"
    fig.suptitle(title, fontsize=9)
    fig.legend(handles=_legend_handles(), loc="outside lower center", ncol=4, fontsize=8, frameon=False)
    return fig


def _legend_handles():
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    c = lambda rgb: tuple(x / 255 for x in rgb)  # noqa: E731
    return [
        Patch(color=c(MASK_RGB), alpha=0.6, label="target mask"),
        Line2D([], [], color=c(SILHOUETTE_RGB), label="fitted silhouette (0.5)"),
        Line2D([], [], color=c(TIP_EST_RGB), marker="+", ls="", markersize=10, label="2D tip (detected)"),
        Line2D([], [], color=c(TIP_PROJ_RGB), marker="o", ls="", label="3D tip projected"),
    ]


# ----------------------------------------------------------------------------- choosing frames


def select_frames(arrays: Mapping[str, np.ndarray], frames: Iterable) -> list[int]:
    """Row numbers of ``frames``: ``(session, frame)`` pairs, ``"session/frame"`` or frame stems.

    A bare stem matches that frame in every session; an int is a row number. Raises
    :class:`~autolabel.datasets.DatasetError` naming a frame that matches no row.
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
    """Boolean ``(N,)``: rows whose pose was solved (finite loss and pose)."""
    return np.isfinite(arrays["loss"]) & np.all(np.isfinite(arrays["tip"]), axis=1)


def worst_frames(arrays: Mapping[str, np.ndarray], k: int = 12) -> dict[str, list[int]]:
    """Row numbers of the worst fits, by group.

    Returns ``{"highest loss": ..., "lowest IoU": ..., "rejected": ...}``: the ``k`` fitted
    rows of highest loss, the ``k`` of lowest ``min(iou_rear, iou_top)``, and up to ``k``
    rejected rows (fitted ones first, by loss, then those never fitted). Empty groups are
    left out.
    """
    fitted = np.nonzero(fitted_rows(arrays))[0]
    out: dict[str, list[int]] = {}
    if len(fitted) and k > 0:
        loss = arrays["loss"][fitted]
        out["highest loss"] = fitted[np.argsort(-loss, kind="stable")[:k]].tolist()
        iou = np.minimum(np.nan_to_num(arrays["iou_rear"][fitted], nan=-1), np.nan_to_num(arrays["iou_top"][fitted], nan=-1))
        out["lowest IoU"] = fitted[np.argsort(iou, kind="stable")[:k]].tolist()
    rej = np.nonzero(~arrays["accepted"])[0]
    if len(rej) and k > 0:
        fit = fitted_rows(arrays)[rej]
        loss = np.nan_to_num(arrays["loss"][rej], nan=-np.inf)
        order = np.lexsort((-loss, ~fit))
        out["rejected"] = rej[order][:k].tolist()
    return out


# ----------------------------------------------------------------------------- plots


def _mark_rejected(ax, x, y, accepted):
    ax.plot(x[accepted], y[accepted], "o", ms=3, color=ACCEPTED_COLOUR, ls="")
    ax.plot(x[~accepted], y[~accepted], "x", ms=4, color=REJECTED_COLOUR, ls="")


def plot_timeline(arrays: Mapping[str, np.ndarray], session: str, quality: Mapping | None = None) -> Figure:
    """Loss, IoU (rear, top), steps and tip (x, y, z) over the frame index of one session.

    Accepted rows are blue dots, rejected ones red crosses, rows never fitted grey bands; the
    minimum IoU is a dotted line. The tip panel draws the labels as lines and each frame's own
    fit (``tip_fit``, before temporal smoothing) as faint dots.
    """
    quality = quality or {}
    sel = arrays["session"] == session
    idx = arrays["index"][sel]
    order = np.argsort(idx)
    idx = idx[order]
    get = lambda k: arrays[k][sel][order]  # noqa: E731
    acc = get("accepted")
    fig = Figure(figsize=(9, 9), layout="constrained")
    axes = fig.subplots(4, 1, sharex=True)
    loss = get("loss")
    axes[0].plot(idx, loss, "-", color="0.7", lw=1)
    _mark_rejected(axes[0], idx, loss, acc)
    if np.any(np.isfinite(loss) & (loss > 0)):
        axes[0].set_yscale("log")
    axes[0].set_ylabel("loss")
    for name, style in (("iou_rear", "-"), ("iou_top", "--")):
        axes[1].plot(idx, get(name), style, lw=1, label=name.split("_")[1])
    if "min_iou" in quality:
        axes[1].axhline(quality["min_iou"], color=REJECTED_COLOUR, ls=":", lw=1, label=f"min {quality['min_iou']}")
    axes[1].set_ylabel("IoU")
    axes[1].legend(fontsize=8, loc="lower left")
    steps = get("steps").astype(float)
    axes[2].bar(idx, steps, color=np.where(acc, ACCEPTED_COLOUR, REJECTED_COLOUR), width=0.8)
    axes[2].set_ylabel("steps")
    tip = get("tip")
    raw = get("tip_fit") if "tip_fit" in arrays else tip
    for c, name in enumerate("xyz"):
        line, = axes[3].plot(idx, tip[:, c], "-", lw=1, label=name)
        # Each frame's own fit, where temporal smoothing moved the label away from it.
        axes[3].plot(idx, raw[:, c], ".", ms=3, alpha=0.5, color=line.get_color())
        axes[3].plot(idx[~acc], tip[~acc, c], "x", ms=4, color=REJECTED_COLOUR)
    axes[3].set_ylabel("tip (mm): label, · fit")
    axes[3].set_xlabel("frame index")
    axes[3].legend(fontsize=8, ncol=3, loc="best")
    unfitted = idx[~(np.isfinite(loss) & np.all(np.isfinite(tip), axis=1))]
    for ax in axes:
        ax.grid(alpha=0.3)
        for k in unfitted:
            ax.axvspan(k - 0.5, k + 0.5, color="0.88", lw=0, zorder=0)
    fig.suptitle(f"session {session}: {int(acc.sum())}/{len(acc)} accepted (red x = rejected, grey = not fitted)",
                 fontsize=10)
    return fig


def plot_histograms(arrays: Mapping[str, np.ndarray], quality: Mapping | None = None, max_steps: int | None = None) -> Figure:
    """Histograms of the quality figures of fitted rows, thresholds as vertical lines.

    ``min_iou`` on the IoUs, ``max_tip_error_px`` on the 2D tip errors, ``max_steps`` (the
    solver's step limit over all stages) on the steps.
    """
    quality = quality or {}
    fitted = fitted_rows(arrays)
    acc = arrays["accepted"]
    fig = Figure(figsize=(11, 6.5), layout="constrained")
    axes = fig.subplots(2, 3).ravel()
    thresholds = {
        "iou_rear": quality.get("min_iou"), "iou_top": quality.get("min_iou"),
        "tip_error_2d_rear": quality.get("max_tip_error_px"), "tip_error_2d_top": quality.get("max_tip_error_px"),
        "steps": max_steps,
    }
    for ax, name in zip(axes, QUALITY_FIGURES):
        x = arrays[name][fitted].astype(float)
        a = acc[fitted]
        ok = np.isfinite(x)
        if ok.any():
            lo, hi = np.min(x[ok]), np.max(x[ok])
            th = thresholds.get(name)
            if th is not None:
                lo, hi = min(lo, th), max(hi, th)
            bins = np.linspace(lo, hi if hi > lo else lo + 1, 21)
            ax.hist([x[ok & a], x[ok & ~a]], bins=bins, stacked=True, color=[ACCEPTED_COLOUR, REJECTED_COLOUR],
                    label=["accepted", "rejected"])
        th = thresholds.get(name)
        if th is not None:
            ax.axvline(th, color="k", ls="--", lw=1.2, label=f"threshold {th:g}")
        ax.set_title(f"{name} (median {_fmt(np.nanmedian(x) if ok.any() else np.nan)})", fontsize=9)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.suptitle(f"quality of {int(fitted.sum())} fitted rows", fontsize=10)
    return fig


def draw_phone(ax, plane: str = "xy") -> None:
    """The phone's outline (68.2 × 145.6 mm body, 62.5 × 125 mm screen) in a 2D projection.

    ``plane="xy"``: seen from the front (body and screen rectangles); ``"yz"``: seen from the
    side (the body's section, z from −thickness to 0, and the top mirror at z = 78).
    """
    from matplotlib.patches import Rectangle

    pw, ph = PHONE_SIZE_MM
    sw, sh = SCREEN_SIZE_MM
    if plane == "xy":
        ax.add_patch(Rectangle((-pw / 2, -ph), pw, ph, fill=False, ec="0.2", lw=1.5, label="phone"))
        ax.add_patch(Rectangle((-sw / 2, -SCREEN_TOP_MM - sh), sw, sh, fc="0.9", ec="0.5", lw=1, label="screen"))
        ax.plot(*FRONT_CAMERA_MM[:2], "ks", ms=4, label="front camera")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
    elif plane == "yz":
        ax.add_patch(Rectangle((-ph, -PHONE_THICKNESS_MM), ph, PHONE_THICKNESS_MM, fc="0.85", ec="0.2", lw=1.5, label="phone"))
        ax.plot([-SCREEN_TOP_MM - sh, -SCREEN_TOP_MM], [0, 0], "-", color="0.5", lw=3, label="screen")
        ax.axhline(TOP_MIRROR_Z_MM, color="0.6", ls=":", lw=1, label=f"top mirror z = {TOP_MIRROR_Z_MM:g}")
        ax.set_xlabel("y (mm)")
        ax.set_ylabel("z (mm)")
    else:
        raise ValueError(f"plane must be 'xy' or 'yz', got {plane!r}")
    ax.set_aspect("equal")


def plot_trajectory(arrays: Mapping[str, np.ndarray]) -> Figure:
    """3D tips in the phone frame: top (x–y) and side (y–z) views with the phone's outline."""
    fitted = fitted_rows(arrays)
    acc = arrays["accepted"] & fitted
    rej = ~arrays["accepted"] & fitted
    tip = arrays["tip"]
    fig = Figure(figsize=(11, 6), layout="constrained")
    ax_xy, ax_yz = fig.subplots(1, 2, width_ratios=[1, 1.6])
    draw_phone(ax_xy, "xy")
    draw_phone(ax_yz, "yz")
    for s in dict.fromkeys(arrays["session"].tolist()):
        m = acc & (arrays["session"] == s)
        order = np.argsort(arrays["index"][m])
        ax_xy.plot(tip[m][order, 0], tip[m][order, 1], "-", lw=0.6, color="0.6")
        ax_yz.plot(tip[m][order, 1], tip[m][order, 2], "-", lw=0.6, color="0.6")
    for sel, colour, mk, label in ((acc, ACCEPTED_COLOUR, "o", "accepted"), (rej, REJECTED_COLOUR, "x", "rejected")):
        ax_xy.plot(tip[sel, 0], tip[sel, 1], mk, ms=3.5, color=colour, ls="", label=f"{label} ({int(sel.sum())})")
        ax_yz.plot(tip[sel, 1], tip[sel, 2], mk, ms=3.5, color=colour, ls="", label=label)
    pw, ph = PHONE_SIZE_MM
    ax_xy.set_xlim(-pw / 2 - 10, pw / 2 + 10)
    ax_xy.set_ylim(-ph - 10, 10)
    ax_yz.set_xlim(-ph - 10, 10)
    zmax = max(TOP_MIRROR_Z_MM + 5, float(np.nanmax(tip[fitted, 2])) + 5 if fitted.any() else 0)
    ax_yz.set_ylim(-PHONE_THICKNESS_MM - 5, zmax)
    ax_xy.set_title("top (x–y)")
    ax_yz.set_title("side (y–z)")
    ax_xy.legend(fontsize=7, loc="lower left")
    ax_yz.legend(fontsize=7, loc="upper left")
    for ax in (ax_xy, ax_yz):
        ax.grid(alpha=0.3)
    fig.suptitle("fingertip trajectory, phone frame", fontsize=10)
    return fig


# ----------------------------------------------------------------------------- the page


_TABLE_COLUMNS = ("session", "frame", "index", "accepted", "loss", "steps", "iou_rear", "iou_top",
                  "tip_error_2d_rear", "tip_error_2d_top", "reason")


def _rows_table(arrays, rows: Sequence[int]) -> str:
    head = "".join(f"<th>{html.escape(c)}</th>" for c in _TABLE_COLUMNS)
    body = []
    for i in rows:
        cells = []
        for c in _TABLE_COLUMNS:
            v = arrays[c][i]
            if c in ("loss",):
                text = _fmt(v, ".1f")
            elif isinstance(v, (np.floating, float)):
                text = _fmt(v)
            else:
                text = str(v)
            cells.append(f"<td>{html.escape(text)}</td>")
        cls = "" if bool(arrays["accepted"][i]) else ' class="rej"'
        body.append(f"<tr{cls}>{''.join(cells)}</tr>")
    return f"<table><tr>{head}</tr>{''.join(body)}</table>"


def _summary_table(arrays, sessions) -> str:
    head = ("<tr><th>session</th><th>rows</th><th>fitted</th><th>accepted</th><th>median IoU rear/top</th>"
            "<th>median tip err rear/top (px)</th><th>median loss</th><th>median steps</th></tr>")
    body = []
    fitted_all = fitted_rows(arrays)
    for s in sessions:
        m = arrays["session"] == s
        f = m & fitted_all
        med = lambda k: _fmt(np.nanmedian(arrays[k][f]) if f.any() else np.nan)  # noqa: E731
        body.append(
            f"<tr><td>{html.escape(s)}</td><td>{int(m.sum())}</td><td>{int(f.sum())}</td>"
            f"<td>{int((m & arrays['accepted']).sum())}</td><td>{med('iou_rear')} / {med('iou_top')}</td>"
            f"<td>{med('tip_error_2d_rear')} / {med('tip_error_2d_top')}</td><td>{med('loss')}</td>"
            f"<td>{med('steps')}</td></tr>"
        )
    return f"<table>{head}{''.join(body)}</table>"


_CSS = """body{font-family:sans-serif;margin:1.5em;max-width:1400px}img{max-width:100%;border:1px solid #ccc}
table{border-collapse:collapse;font-size:12px;margin:.5em 0}td,th{border:1px solid #ccc;padding:2px 6px}
tr.rej td{background:#fde8e8}.legend span{display:inline-block;margin-right:1.5em}.note{color:#a33}"""


def inspect_dataset(
    dataset,
    out_dir,
    frames: Sequence | None = None,
    worst: int = 12,
    session: str | None = None,
    mesh: Mesh | Mapping[str, Mesh] | None = None,
    zoom: bool = True,
    cols: int = 3,
) -> Path:
    """Write contact sheets, quality plots and ``index.html`` for a labelled dataset.

    Parameters
    ----------
    dataset : dataset directory or parquet file.
    out_dir : output folder (created; existing files of the same names are replaced).
    frames : frames to show: ``(session, frame)`` pairs, ``"session/frame"`` or frame stems
        (see :func:`select_frames`). Default: the ``worst`` frames of each group of
        :func:`worst_frames` (highest loss, lowest IoU, rejected).
    worst : how many frames per group when ``frames`` is None.
    session : inspect only this session's rows.
    mesh : the phalanx mesh, when the dataset's is not a built-in one.
    zoom : sheets show 256 px crops around the finger (:func:`crop_box`); False shows
        the whole views.
    cols : cells per sheet row.

    Returns
    -------
    Path of ``out_dir/index.html``.

    Example
    -------
    >>> page = inspect_dataset("out/DATASET.parquet", "out/inspect")   # doctest: +SKIP
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fits = load_fits(dataset, mesh, session)
    a = fits.arrays
    n = len(fits)
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>autolabel inspect: {html.escape(str(fits.path.name))}</title>"
             f"<style>{_CSS}</style></head><body>",
             f"<h1>Fits of {html.escape(str(fits.path))}</h1>"]
    if n == 0:
        parts.append("<p>The dataset has no rows.</p></body></html>")
        page = out / "index.html"
        page.write_text("\n".join(parts))
        return page

    groups = {"selected": select_frames(a, frames)} if frames is not None else worst_frames(a, worst)
    # Rendered once per row, whatever groups it is in.
    cache: dict[int, dict[str, np.ndarray]] = {}
    sheets = []
    for name, rows in groups.items():
        cells = []
        for i in rows:
            if i not in cache:
                cache[i] = frame_overlays(fits, i, zoom=zoom)
            cells.append(([cache[i][v] for v in VIEWS], row_caption(fits.row(i)), bool(a["accepted"][i])))
        file = f"sheet_{safe_name(name.replace(' ', '_'))}.png"
        _write_png(out / file, contact_sheet(cells, cols))
        sheets.append((name, file, rows))

    max_steps = None
    fit_settings = fits.meta.get("settings", {}).get("fit", {})
    if "max_steps" in fit_settings:
        stages = 1 if fit_settings.get("beta_final", 0.0) is None else 2
        max_steps = int(fit_settings["max_steps"]) * stages
    plots = []
    for s in fits.sessions:
        file = f"timeline_{safe_name(s)}.png"
        plot_timeline(a, s, fits.quality).savefig(out / file, dpi=90)
        plots.append((f"session {s} over time", file))
    plot_histograms(a, fits.quality, max_steps).savefig(out / "histograms.png", dpi=90)
    plots.append(("quality figures", "histograms.png"))
    plot_trajectory(a).savefig(out / "trajectory.png", dpi=90)
    plots.append(("tip trajectory", "trajectory.png"))

    hexcol = lambda rgb: "#%02x%02x%02x" % tuple(rgb)  # noqa: E731
    q = fits.quality
    parts += [
        f"<p>{n} rows, {int(fitted_rows(a).sum())} fitted, {int(a['accepted'].sum())} accepted. Thresholds: "
        f"IoU ≥ {q.get('min_iou', '?')}, 2D tip error ≤ {q.get('max_tip_error_px', '?')} px, "
        f"jump ≤ {q.get('max_jump_mm', '?')} mm/frame at 30 fps. Version {html.escape(str(fits.meta.get('version', '?')))}.</p>",
        _summary_table(a, fits.sessions),
        "<p class='legend'>"
        f"<span style='color:{hexcol(MASK_RGB)}'>■ target (refined) mask</span>"
        f"<span style='color:{hexcol(SILHOUETTE_RGB)}'>▭ fitted silhouette, 0.5 level (our rasterizer)</span>"
        f"<span style='color:#b8a000'>✚ detected 2D tip</span>"
        f"<span style='color:{hexcol(TIP_PROJ_RGB)}'>● projected 3D tip</span>"
        + ("  Each cell: rear | top, cropped around the finger" if zoom else "  Each cell: rear | top")
        + "; caption: session/frame #index, loss, steps, IoU rear/top, tip error rear/top, reason.</p>",
    ]
    parts += [f"<p class='note'>{html.escape(t)}</p>" for t in dict.fromkeys(fits.notes)]
    for name, file, rows in sheets:
        parts += [f"<h2>{html.escape(name)} ({len(rows)})</h2>", f"<a href='{file}'><img src='{file}' alt='{html.escape(name)}'></a>",
                  _rows_table(a, rows)]
    for title, file in plots:
        parts += [f"<h2>{html.escape(title)}</h2>", f"<img src='{file}' alt='{html.escape(title)}'>"]
    parts.append("</body></html>")
    page = out / "index.html"
    page.write_text("\n".join(parts), encoding="utf-8")
    return page


# ----------------------------------------------------------------------------- calibration views


def undistort_normalized(xy_d: np.ndarray, dist, iters: int = 30) -> np.ndarray:
    """Invert OpenCV's distortion ``(k1, k2, p1, p2, k3)`` by fixed-point iteration."""
    k1, k2, p1, p2, k3 = (list(np.asarray(dist, float).ravel()) + [0.0] * 5)[:5]
    xy = xy_d.copy()
    for _ in range(iters):
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        xy = np.stack([(xy_d[..., 0] - dx) / radial, (xy_d[..., 1] - dy) / radial], -1)
    return xy


@functools.lru_cache(maxsize=8)
def _view_rays(K_bytes: bytes, dist_bytes: bytes, size: tuple[int, int], ss: int) -> np.ndarray:
    """Undistorted normalised coordinates ``(h·ss, w·ss, 2)`` of every sub-pixel of a view."""
    K = np.frombuffer(K_bytes, np.float64).reshape(3, 3)
    dist = np.frombuffer(dist_bytes, np.float64)
    w, h = size
    us = (np.arange(w * ss) + 0.5) / ss - 0.5
    vs = (np.arange(h * ss) + 0.5) / ss - 0.5
    u, v = np.meshgrid(us, vs)
    yd = (v - K[1, 2]) / K[1, 1]
    xd = (u - K[0, 2] - K[0, 1] * yd) / K[0, 0]
    xy = np.stack([xd, yd], -1)
    return undistort_normalized(xy, dist) if np.any(dist != 0) else xy


def render_plane(texture: np.ndarray, A: np.ndarray, R, t, K, dist, size=(256, 256), ss: int = 4,
                 blur_px: float = 0.5) -> np.ndarray:
    """A camera's view ``(h, w)`` uint8 of a planar texture, independent of :mod:`autolabel.calibrate`.

    ``A`` maps texture pixels (homogeneous) to plane mm ``(x, y, 1)``; the plane z = 0 is
    posed by ``X_cam = R X + t``. Each of ``ss``² sub-pixels is undistorted exactly and sent
    through the inverse homography into the texture; a Gaussian blur of ``blur_px`` (view px,
    it moves no straight edge) and area averaging make an antialiased camera.
    """
    rays = _view_rays(np.asarray(K, float).tobytes(), np.asarray(dist, float).ravel().tobytes(), tuple(size), ss)
    R, t = np.asarray(R, float), np.asarray(t, float)
    H = np.column_stack([R[:, 0], R[:, 1], t]) @ A
    q = np.concatenate([rays, np.ones(rays.shape[:2] + (1,))], -1) @ np.linalg.inv(H).T
    with np.errstate(divide="ignore", invalid="ignore"):
        m = (q[..., :2] / q[..., 2:]).astype(np.float32)
    m[~np.isfinite(m)] = -1e6
    m[q[..., 2] <= 0] = -1e6
    big = cv2.remap(texture, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=255)
    big = big.astype(np.float32)
    if blur_px > 0:
        big = cv2.GaussianBlur(big, (0, 0), blur_px * ss)
    small = cv2.resize(big, tuple(size), interpolation=cv2.INTER_AREA)
    return np.clip(np.round(small), 0, 255).astype(np.uint8)


def _rot_xyz(rx: float, ry: float, rz: float) -> np.ndarray:
    R = np.eye(3)
    for axis, ang in zip(np.eye(3), np.radians([rx, ry, rz])):
        R = cv2.Rodrigues(axis * ang)[0] @ R
    return R


#: Board poses in camera coordinates: (tilt x°, tilt y°, roll°, offset x mm, offset y mm,
#: distance mm at f = 300 px; scaled by f / 300 so the board fills the same share of a view).
BOARD_POSES = (
    (0, 0, 0, 0, 0, 110), (30, 0, 5, -18, -12, 100), (-30, 0, -5, 18, 12, 100), (0, 35, 10, 15, -15, 105),
    (0, -35, -10, -15, 15, 105), (25, 25, 20, 21, 18, 115), (-25, 25, -15, -21, 18, 115),
    (25, -25, 0, 21, -18, 115), (-20, -30, 30, -21, -21, 120), (15, 10, 90, 0, 0, 95),
)


def synthetic_calibration_views(camera: Camera, board_spec=None, markers_spec=None, poses=BOARD_POSES, ss: int = 3):
    """Renders of a ChArUco board in several poses and of the screen markers, through ``camera``.

    Returns ``(board_images, screen_image)`` as uint8 grey images: what a user would capture
    for :func:`autolabel.calibrate.calibrate_view`. The board's texture is
    :func:`autolabel.calibrate.board_image` at 10 px/mm, the screen's
    :func:`autolabel.calibrate.screen_marker_image`, placed on the phone's screen by
    ``markers_spec.top_left_mm`` and ``screen_mm`` (rows toward −y).
    """
    from .calibrate import BoardSpec, ScreenMarkers, board_image, screen_marker_image

    board_spec = board_spec or BoardSpec()
    markers_spec = markers_spec or ScreenMarkers()
    K = np.asarray(camera.K, float)
    dist = np.asarray(camera.dist, float)
    size = camera.image_size
    f = 0.5 * (K[0, 0] + K[1, 1])
    px_per_mm = 10.0
    tex = board_image(board_spec, px_per_mm)
    s = 1.0 / px_per_mm
    A_board = np.array([[s, 0, 0.5 * s], [0, s, 0.5 * s], [0, 0, 1.0]])
    centre = np.array([tex.shape[1] * s / 2, tex.shape[0] * s / 2, 0.0])
    boards = []
    for tx, ty, rz, ox, oy, d in poses:
        R = _rot_xyz(tx, ty, rz)
        k = f / 300.0
        t = np.array([ox * k, oy * k, d * k]) - R @ centre
        boards.append(render_plane(tex, A_board, R, t, K, dist, size, ss))
    sx = markers_spec.screen_mm[0] / markers_spec.screen_px[0]
    sy = markers_spec.screen_mm[1] / markers_spec.screen_px[1]
    x0, y0 = markers_spec.top_left_mm
    A_screen = np.array([[sx, 0, x0 + 0.5 * sx], [0, -sy, y0 - 0.5 * sy], [0, 0, 1.0]])
    screen = render_plane(screen_marker_image(markers_spec), A_screen, np.asarray(camera.R, float),
                          np.asarray(camera.t, float), K, dist, size, ss)
    return boards, screen


# ----------------------------------------------------------------------------- rig figure


def mirror_planes(rig: Rig, front_camera_mm=FRONT_CAMERA_MM) -> dict[str, dict[str, np.ndarray | float]]:
    """The plane mirror that makes each virtual camera from the phone's front camera.

    A plane mirror reflects the real camera centre ``c`` into the virtual one ``c'``, so the
    mirror is their perpendicular bisector: normal ``n = (c' − c)/‖c' − c‖`` through
    ``(c + c')/2``. ``centre`` is where the view's optical axis meets it (the middle of the
    mirror in use) and ``angle_deg`` the angle between the mirror and the screen.

    Returns ``{view: {"point", "normal", "centre", "angle_deg", "camera_mm"}}``.
    """
    c = np.asarray(front_camera_mm, float)
    out = {}
    for view in rig.views:
        cam = rig[view]
        R, t = np.asarray(cam.R, float), np.asarray(cam.t, float)
        cv = -R.T @ t
        n = cv - c
        n /= np.linalg.norm(n)
        p = (c + cv) / 2
        axis = R[2]
        denom = axis @ n
        centre = cv + ((p - cv) @ n / denom) * axis if abs(denom) > 1e-9 else p
        angle = float(np.degrees(np.arccos(np.clip(abs(n[2]), 0, 1))))
        out[view] = {"point": p, "normal": n, "centre": centre, "angle_deg": angle, "camera_mm": cv}
    return out


def frustum_corners(camera: Camera, depth_mm: float) -> np.ndarray:
    """``(4, 3)`` phone-frame points of the view's image corners at ``depth_mm`` (undistorted rays)."""
    K = np.asarray(camera.K, float)
    R, t = np.asarray(camera.R, float), np.asarray(camera.t, float)
    w, h = camera.image_size
    px = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]], np.float64)
    xn = cv2.undistortPoints(px.reshape(-1, 1, 2), K, np.asarray(camera.dist, float)).reshape(-1, 2)
    pc = np.column_stack([xn, np.ones(4)]) * depth_mm
    return (pc - t) @ R


def _square_in_plane(centre, normal, size, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    n = np.asarray(normal, float)
    a = np.asarray(up, float) - (np.asarray(up, float) @ n) * n
    if np.linalg.norm(a) < 1e-6:
        a = np.array([0.0, 1.0, 0.0]) - n[1] * n
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    sa, sb = size
    return np.array([centre + da * sa / 2 * a + db * sb / 2 * b for da, db in ((-1, -1), (-1, 1), (1, 1), (1, -1))])


MIRROR_SIZES_MM = {"rear": (65.0, 65.0), "top": (80.0, 65.0)}


def rig_figure(rig: Rig, depth_mm: Mapping[str, float] | float | None = None, mirrors: bool = True) -> Figure:
    """3D figure of the virtual cameras' frusta and the mirrors, in the phone frame.

    Each frustum runs from the virtual camera centre to its image corners at ``depth_mm``
    (default: the depth of the screen centre in that view). The mirrors are those of
    :func:`mirror_planes`, drawn with the paper's sizes (rear 65 × 65 mm, top 65 × 80 mm)
    around the point where the optical axis meets them.
    """
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    fig = Figure(figsize=(9, 8), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    pw, ph = PHONE_SIZE_MM
    sw, sh = SCREEN_SIZE_MM
    body = np.array([[-pw / 2, 0, 0], [pw / 2, 0, 0], [pw / 2, -ph, 0], [-pw / 2, -ph, 0]])
    screen = np.array([[-sw / 2, -SCREEN_TOP_MM, 0], [sw / 2, -SCREEN_TOP_MM, 0],
                       [sw / 2, -SCREEN_TOP_MM - sh, 0], [-sw / 2, -SCREEN_TOP_MM - sh, 0]])
    ax.add_collection3d(Poly3DCollection([body], facecolor="0.3", alpha=0.3, edgecolor="k"))
    ax.add_collection3d(Poly3DCollection([screen], facecolor="tab:blue", alpha=0.25, edgecolor="tab:blue"))
    ax.scatter(*FRONT_CAMERA_MM, color="k", s=15)
    ax.text(*FRONT_CAMERA_MM, " front camera", fontsize=7)
    colours = {"rear": "tab:orange", "top": "tab:green"}
    planes = mirror_planes(rig)
    screen_centre = np.array([0.0, -SCREEN_TOP_MM - sh / 2, 0.0])
    extent = [body]
    for view in rig.views:
        cam = rig[view]
        col = colours.get(view, "tab:purple")
        cv = planes[view]["camera_mm"]
        if depth_mm is None:
            d = float((np.asarray(cam.R, float) @ screen_centre + np.asarray(cam.t, float))[2])
        else:
            d = float(depth_mm[view] if isinstance(depth_mm, Mapping) else depth_mm)
        corners = frustum_corners(cam, d)
        extent += [corners, cv[None]]
        for c in corners:
            ax.plot(*np.stack([cv, c]).T, color=col, lw=0.8)
        ax.plot(*np.vstack([corners, corners[:1]]).T, color=col, lw=1.2)
        ax.scatter(*cv, color=col, s=25)
        ax.text(*cv, f"  {view} (virtual)", color=col, fontsize=8)
        if mirrors:
            pl = planes[view]
            sq = _square_in_plane(pl["centre"], pl["normal"], MIRROR_SIZES_MM.get(view, (65.0, 65.0)))
            ax.add_collection3d(Poly3DCollection([sq], facecolor=col, alpha=0.2, edgecolor=col))
            ax.text(*pl["centre"], f" {view} mirror {pl['angle_deg']:.0f}°", color=col, fontsize=7)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    pts = np.vstack(extent)
    lo, hi = pts.min(0) - 5, pts.max(0) + 5
    mid, half = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=22, azim=-55)
    ax.set_title("virtual cameras, frusta and mirrors (phone frame)", fontsize=10)
    return fig


__all__ = [
    "Fits", "ViewLayers", "MASK_RGB", "SILHOUETTE_RGB", "TIP_EST_RGB", "TIP_PROJ_RGB",
    "contact_sheet", "crop_box", "dataset_mesh", "draw_layers", "draw_fit_overlay", "draw_phone", "fit_figure", "fitted_rows",
    "fitted_silhouette", "frame_layers", "frame_overlays", "frustum_corners", "inspect_dataset", "load_fits",
    "mirror_planes", "plot_histograms", "plot_timeline", "plot_trajectory", "project_points", "render_plane",
    "rig_figure", "row_caption", "select_frames", "synthetic_calibration_views", "undistort_normalized",
    "worst_frames",
]
