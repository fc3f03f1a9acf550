"""Label captured sessions: masks → tips → fits → quality flags → dataset rows.

The orchestration of DESIGN.md's data flow, one session chunk at a time::

    frames ─preprocess─▶ views ─segment─▶ masks ─tips─▶ tip + refined mask + θ ─fit─▶ pose
                                                                                   │
                                                         rows + quality ─▶ DatasetWriter

Every frame gets a row. Frames that cannot or should not be fitted (no finger, a finger in
one view only, a tip not found) are rows with ``accepted = False`` and a ``reason``.
:func:`judge_track` does the rest (:class:`QualitySettings`): each fit is checked on its
own, the fits that pass are smoothed in time (:mod:`autolabel.smooth`, whose strength is
chosen from the fits' scatter, so clean sessions stay nearly as fitted), and each label is
checked for its expected error; ``tip_fit`` keeps each frame's own fit. A chunk is fitted
with a few frames of context on each side, so chunk edges are judged and smoothed like any
other frame. Chunks are written as they finish, so an interrupted run keeps every finished
chunk and ``resume=True`` skips them.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from . import __version__
from .datasets import DatasetError, DatasetWriter, make_row, mesh_metadata
from .fit import FitSettings, FrameTargets, fit_sequence, geometric_init, result_name, stack
from .io import list_images, read_rgb
from .losses import ViewTargets, prepare_view, render_view
from .meshes import Mesh, MeshArrays, builtin
from .preprocess import preprocess_session
from .rasterizer import Camera, Pose
from .rig import Rig, load_rig
from .segment import BackgroundSkinSegmenter, MaskError, is_no_finger, load_masks
from .smooth import (
    SmoothSettings,
    choose_half_window,
    noise_gain,
    noise_sigma,
    smooth_rotations,
    smooth_track,
    trend_deviations,
)
from .tips import TipSettings, detect_tips

VIEWS = ("rear", "top")


class SessionError(ValueError):
    """A session folder that cannot be labelled; the message names the file at fault."""


@dataclass(frozen=True)
class QualitySettings:
    """Thresholds that accept or reject a frame, in two steps.

    First each fit is checked (``min_iou`` … ``min_trend_mm``); the fits that
    pass are smoothed in time (:mod:`autolabel.smooth`), and each smoothed label is then
    checked for its expected error (``max_label_sigma_mm``). Defaults from
    ``benchmarks/bench_flags.py``, whose docstring gives the figures they reach. The fit
    checks are loose on purpose, for gross failures only: every fit they remove costs its
    neighbours' labels some smoothing, and on noisy sessions tighter ones made more labels
    wrong than they caught.

    Attributes:
        min_iou: the fitted silhouette's IoU with the refined mask, in each view.
        max_tip_error_px: distance between the projected 3D tip and the detected 2D tip.
        max_jump_mm: a fitted tip farther than this from its fitted neighbours on both
            sides (per frame at 30 fps, scaled by the session's fps) is an implausible jump;
            a spike, not a fast motion, since a real motion stays near one neighbour.
        max_trend_ratio, min_trend_mm: a fitted tip is an outlier when its distance from
            the quadratic trend of its neighbours within ``trend_half_window`` frames
            (leave-one-out; :func:`autolabel.smooth.trend_deviations`) exceeds
            ``min_trend_mm`` and, standardized by its expected scatter, ``max_trend_ratio``
            times the track's median. Relative, because fits of noisy masks scatter a few mm
            without being outliers (their labels are what smoothing is for), while on clean
            masks a 3 mm spike is one.
        trend_half_window: neighbours each side for the trend.
        max_label_sigma_mm: a label's expected 3D error, ``σ · sqrt(3 · Σ w²)``: the
            track's fit scatter σ (per coordinate, :func:`autolabel.smooth.noise_sigma`
            times ``SmoothSettings.sigma_factor``) through the smoother's weights ``w``
            (:func:`autolabel.smooth.noise_gain`). High where the masks are poor and a
            label rests on few fits: at a session's ends, beside rejected frames.
    """

    min_iou: float = 0.3
    max_tip_error_px: float = 12.0
    max_jump_mm: float = 30.0
    max_trend_ratio: float = 5.0
    min_trend_mm: float = 2.0
    trend_half_window: int = 5
    max_label_sigma_mm: float = 3.5


@dataclass(frozen=True)
class LabelSettings:
    """Everything that decides the labels (stored in the dataset's metadata).

    Attributes:
        chunk: frames per dataset chunk, the unit written (and resumed) at once.
        context: frames fitted beyond each end of a chunk, so that smoothing and the trend
            and jump checks are two-sided at chunk edges as everywhere else (at least the
            largest smoothing half-window). Their fits serve as neighbours only; each
            chunk is fitted on its own, so a resumed run writes what an uninterrupted one
            would.
    """

    fit: FitSettings = FitSettings()
    tips: TipSettings = TipSettings()
    quality: QualitySettings = QualitySettings()
    smooth: SmoothSettings = SmoothSettings()
    min_mask_area_px: int = 150
    theta_factor: float = 1.1
    chunk: int = 32
    context: int = 6

    def to_json(self) -> dict:
        return _jsonable(dataclasses.asdict(self))


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


# ----------------------------------------------------------------------------- sessions


@dataclass(frozen=True)
class Session:
    """A validated session folder (DESIGN.md's input contract)."""

    path: Path
    name: str
    rig: Rig
    hand: str
    digit: str
    stems: tuple[str, ...]
    fps: float = 30.0
    no_finger_frames: tuple[str, ...] = ()
    has_masks: bool = False


def open_session(path, hand: str | None = None, digit: str | None = None, preprocess: bool = True) -> Session:
    """Validate a session folder; preprocess raw ``frames/`` into ``views/`` when needed.

    Raises :class:`SessionError` (or :class:`~autolabel.rasterizer.RigError`) naming the
    file: missing or malformed ``rig.json``/``session.json``, no frames, stems that differ
    between the views.
    """
    path = Path(path)
    if not path.is_dir():
        raise SessionError(f"{path}: session folder not found")
    rig = load_rig(path / "rig.json")
    meta = {}
    if (path / "session.json").is_file():
        try:
            meta = json.loads((path / "session.json").read_text())
        except json.JSONDecodeError as e:
            raise SessionError(f"{path / 'session.json'}: not valid JSON ({e})") from None
    hand = hand or meta.get("hand")
    digit = digit or meta.get("digit")
    if hand not in ("left", "right"):
        raise SessionError(f"{path}: hand must be 'left' or 'right' (give --hand or session.json 'hand'), got {hand!r}")
    if digit not in ("thumb", "index"):
        raise SessionError(f"{path}: digit must be 'thumb' or 'index' (give --digit or session.json 'digit'), got {digit!r}")
    views_dir = path / "views"
    if preprocess and (path / "frames").is_dir() and not all((views_dir / v).is_dir() for v in VIEWS):
        preprocess_session(path, rig)
    stems = {}
    for v in VIEWS:
        folder = views_dir / v
        if not folder.is_dir():
            raise SessionError(f"{folder}: missing view folder (a session needs frames/ or views/rear and views/top)")
        stems[v] = tuple(list_images(folder))
    if stems["rear"] != stems["top"]:
        only_r = sorted(set(stems["rear"]) - set(stems["top"]))[:5]
        only_t = sorted(set(stems["top"]) - set(stems["rear"]))[:5]
        raise SessionError(f"{views_dir}: frame stems differ between views (only in rear: {only_r}, only in top: {only_t})")
    if not stems["rear"]:
        raise SessionError(f"{views_dir}: the session has no frames")
    has_masks = (path / "masks.npz").is_file() or all((path / "masks" / v).is_dir() for v in VIEWS)
    return Session(
        path.absolute(), path.name, rig, hand, digit, stems["rear"], float(meta.get("fps", 30.0)),
        tuple(meta.get("no_finger_frames", ())), has_masks,
    )


class MaskSource:
    """Masks of a session by stem: external masks when the session has them, else the built-in segmenter."""

    def __init__(self, session: Session, segmenter: Callable | None = None, max_background: int = 16):
        self.session = session
        self.segmenter = None
        if not session.has_masks:
            seg = segmenter or BackgroundSkinSegmenter()
            if isinstance(seg, BackgroundSkinSegmenter) and seg.backgrounds is None:
                # Background model from the frames the session names as empty, else chosen.
                for v in VIEWS:
                    names = list(session.no_finger_frames) or list(session.stems[: 4 * max_background : 4])
                    imgs = np.stack([read_rgb(session.path / "views" / v / f"{s}.png") for s in names])
                    frames = list(range(len(names))) if session.no_finger_frames else None
                    seg = seg.fit(imgs, v, frames=frames)
            self.segmenter = seg

    def masks(self, stems: Sequence[str]) -> dict[str, dict[str, np.ndarray]]:
        """``{view: {stem: (H, W) bool}}``; a stem without a mask file gets an empty mask."""
        out = {}
        for v in VIEWS:
            w, h = self.session.rig[v].image_size
            if self.segmenter is None:
                got = load_masks(self.session.path, v, list(stems), (w, h))
            else:
                imgs = np.stack([read_rgb(self.session.path / "views" / v / f"{s}.png") for s in stems])
                if imgs.shape[1:3] != (h, w):
                    raise MaskError(f"{self.session.path / 'views' / v}: views are {imgs.shape[2]}×{imgs.shape[1]}, rig says {w}×{h}")
                got = dict(zip(stems, self.segmenter(imgs, v)))
            out[v] = {s: np.asarray(got.get(s, np.zeros((h, w), bool)), bool) for s in stems}
        return out


# ----------------------------------------------------------------------------- one chunk


@dataclass
class FramePrep:
    """What the front end found for one frame."""

    stem: str
    reason: str = ""
    label: str = ""
    tips: np.ndarray = field(default_factory=lambda: np.full((2, 2), np.nan))
    axes: np.ndarray = field(default_factory=lambda: np.tile([0.0, -1.0], (2, 1)))
    refined: list = field(default_factory=list)
    full: list = field(default_factory=list)
    theta: np.ndarray = field(default_factory=lambda: np.full(2, 40.0))
    on_vertex: np.ndarray = field(default_factory=lambda: np.zeros(2, bool))


def prepare_frame(stem: str, masks: dict[str, np.ndarray], session: Session, mesh: Mesh, settings: LabelSettings) -> FramePrep:
    """Segmentation checks and tip detection of one frame (no fitting)."""
    prep = FramePrep(stem, label=session.digit)
    empty = {v: is_no_finger(masks[v], settings.min_mask_area_px) for v in VIEWS}
    if all(empty.values()):
        prep.reason, prep.label = "no finger", "no_finger"
        return prep
    if any(empty.values()):
        prep.reason = "finger in one view only (" + ", ".join(v for v in VIEWS if empty[v]) + " empty)"
        return prep
    results, _ = detect_tips(masks, session.rig, session.hand, session.digit, mesh.length_mm, settings.tips, settings.theta_factor)
    bad = [f"{v}: {r.reason}" for v, r in results.items() if not r.ok]
    if bad:
        prep.reason = "tip not found (" + "; ".join(bad) + ")"
        return prep
    for j, v in enumerate(VIEWS):
        r = results[v]
        prep.tips[j] = r.tip_uv
        prep.axes[j] = r.axis_uv
        prep.theta[j] = r.theta_px
        prep.on_vertex[j] = r.on_vertex
        prep.refined.append(r.refined)
        prep.full.append(r.mask)
    return prep


@functools.partial(jax.jit, static_argnames=("sil",))
def render_windows(poses: Pose, mesh: MeshArrays, cameras, views: ViewTargets, sil):
    """Fitted silhouettes ``(N, 2, S, S)`` and projected tips ``(N, 2, 2)`` for ``N`` frames."""

    def frame(pose, v):
        return jax.vmap(lambda c, t: render_view(pose, mesh, c, t, sil))(cameras, v)

    return jax.vmap(frame)(poses, views)


def neighbour_jumps(tips: np.ndarray, fitted: np.ndarray) -> np.ndarray:
    """Distance (mm) from each fitted tip ``(N, 3)`` to the nearer of its fitted neighbours.

    Frames without a fitted neighbour, and unfitted frames, get 0.
    """
    out = np.zeros(len(tips))
    idx = np.flatnonzero(fitted)
    for k, i in enumerate(idx):
        before = tips[idx[k - 1]] if k > 0 else None
        after = tips[idx[k + 1]] if k + 1 < len(idx) else None
        d = [np.linalg.norm(tips[i] - x) for x in (before, after) if x is not None]
        out[i] = min(d) if d else 0.0
    return out


def quality_reasons(
    result: str, finite: bool, ious, tip_errors_px, jump_mm: float, q: QualitySettings, fps: float = 30.0,
) -> list[str]:
    """Why a fit should not be used (empty: accepted), view order (rear, top).

    ``jump_mm`` is :func:`neighbour_jumps`' figure. The checks of one frame's own fit;
    :func:`judge_track` adds those that need the whole track.
    """
    reasons = []
    if result not in ("successful", "max_steps_reached", "nonlinear_max_steps_reached"):
        reasons.append(f"solver: {result}")
    if not finite:
        reasons.append("solver: non-finite pose")
    for v, value, err in zip(VIEWS, ious, tip_errors_px):
        if not value >= q.min_iou:
            reasons.append(f"IoU {v} {value:.2f} < {q.min_iou}")
        if not err <= q.max_tip_error_px:
            reasons.append(f"tip error {v} {err:.1f} px > {q.max_tip_error_px}")
    max_jump = q.max_jump_mm * 30.0 / max(fps, 1e-6)
    if jump_mm > max_jump:
        reasons.append(f"jump {jump_mm:.1f} mm > {max_jump:.1f}")
    return reasons


@dataclass(frozen=True)
class TrackJudgement:
    """:func:`judge_track`'s verdict on a track of ``N`` consecutive frames.

    Attributes:
        reasons: per frame, why it is rejected (empty: accepted; unfitted frames: empty).
        smoothed: ``(N,)`` the frames whose fits passed the fit checks and were smoothed.
        tips: ``(N, 3)`` labels: the local polynomial of the ``smoothed`` frames, evaluated
            at every frame (a rejected fit is replaced by what its neighbours predict),
            each frame's own fit where there are too few neighbours or no smoothing.
        half_window: the smoothing half-window chosen for the track.
        label_sigma_mm: ``(N,)`` each label's expected 3D error (NaN where the track's
            scatter can't be estimated).
    """

    reasons: list
    smoothed: np.ndarray
    tips: np.ndarray
    half_window: int
    label_sigma_mm: np.ndarray

    @property
    def accepted(self) -> np.ndarray:
        return self.smoothed & np.array([not r for r in self.reasons], bool)


def judge_track(
    tips: np.ndarray, fitted: np.ndarray, results: Sequence[str], ious: np.ndarray, tip_errors_px: np.ndarray,
    quality: QualitySettings = QualitySettings(), smooth: SmoothSettings = SmoothSettings(), fps: float = 30.0,
) -> TrackJudgement:
    """Check each fit, smooth the ones that pass, check each label: pure, over one track.

    Args:
        tips: ``(N, 3)`` each frame's fitted tip (mm), consecutive frames.
        fitted: ``(N,)`` frames with a fit (the others are ignored and get no reasons).
        results: ``N`` solver result names; ``ious``, ``tip_errors_px``: ``(N, 2)`` per view.
    """
    tips = np.asarray(tips, np.float64)
    fitted = np.asarray(fitted, bool) & np.all(np.isfinite(tips), axis=1)
    jumps = neighbour_jumps(tips, fitted)
    reasons = [
        quality_reasons(results[i], True, ious[i], tip_errors_px[i], jumps[i], quality, fps)
        if fitted[i] else [] for i in range(len(tips))
    ]
    use = fitted & np.array([not r for r in reasons], bool)
    # Outliers from the trend, the worst first: an outlier also pulls its neighbours' trends.
    for _ in range(len(tips)):
        trends, scale = trend_deviations(tips, use, quality.trend_half_window)
        z = trends / scale
        if not np.any(np.isfinite(z)):
            break
        median = float(np.nanmedian(z))
        over = np.flatnonzero((z > quality.max_trend_ratio * median) & (trends > quality.min_trend_mm))  # NaN passes
        if not len(over):
            break
        worst = over[np.argmax(z[over])]
        reasons[worst].append(f"off trend {trends[worst]:.1f} mm ({z[worst] / median:.1f}× the track's median)")
        use[worst] = False
    h = choose_half_window(tips, use, smooth)
    labels = np.where(fitted[:, None], smooth_track(tips, use, h, smooth.order, fill=True), tips)
    sigma = smooth.sigma_factor * noise_sigma(tips, use)
    label_sigma = np.where(fitted, sigma * np.sqrt(3.0 * noise_gain(use, h, smooth.order, fill=True)), np.nan)
    for i in np.flatnonzero(use):
        if label_sigma[i] > quality.max_label_sigma_mm:  # NaN (scatter unknown) passes
            reasons[i].append(f"label uncertain: expected error {label_sigma[i]:.1f} mm > {quality.max_label_sigma_mm}")
    return TrackJudgement(reasons, use, labels, h, label_sigma)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 0.0


def frame_targets(preps: Sequence[FramePrep], session: Session, mesh_arrays: MeshArrays, settings: LabelSettings) -> FrameTargets:
    """The fit's inputs for prepared frames: per-view targets, geometric start poses, validity."""
    fs = settings.fit
    h, w = session.rig["rear"].image_size[1], session.rig["rear"].image_size[0]
    empty = np.zeros((h, w), bool)
    views = []
    for p in preps:
        per_view = []
        for j in range(2):
            m = p.refined[j] if p.refined else empty
            tip = p.tips[j] if not p.reason else None
            per_view.append(prepare_view(m, tip, float(p.theta[j]), fs.silhouette.window, fs.loss,
                                         fs.silhouette.sigma, full_mask=p.full[j] if p.full else None,
                                         tip_on_vertex=bool(p.on_vertex[j])))
        views.append(stack(per_view))
    views = stack(views)
    ok = np.array([not p.reason for p in preps])
    tips_uv = np.stack([p.tips for p in preps])
    axes_uv = np.stack([p.axes for p in preps])
    if session.digit == "index":
        default_axis = np.array([0.0, 1.0, 0.0])
    else:  # a thumb reaches across the screen from its hand's side
        default_axis = np.array([1.0 if session.hand == "left" else -1.0, 1.0, 0.0]) / np.sqrt(2)
    cams_list = [session.rig[v] for v in VIEWS]
    init, init_loss = geometric_init(mesh_arrays, cams_list, session.rig.stacked(VIEWS), views,
                                     np.nan_to_num(tips_uv), axes_uv, ok, default_axis, fs, return_loss=True)
    return FrameTargets(views, init, jnp.asarray(ok), init_loss)


def label_chunk(
    session: Session, stems: Sequence[str], masks, mesh: Mesh, mesh_arrays: MeshArrays,
    settings: LabelSettings, own: slice = slice(None),
) -> tuple[list[dict], dict]:
    """Rows for the frames ``stems[own]`` of consecutive ``stems``, and their refined masks.

    All of ``stems`` are fitted (as one track, on their own) and judged together; the
    frames outside ``own`` are the chunk's context (:attr:`LabelSettings.context`).
    """
    fs = settings.fit
    cams = session.rig.stacked(VIEWS)
    preps = [prepare_frame(s, {v: masks[v][s] for v in VIEWS}, session, mesh, settings) for s in stems]
    frames = frame_targets(preps, session, mesh_arrays, settings)
    views = frames.views
    out = fit_sequence(mesh_arrays, cams, frames, fs)
    A, tip_proj = render_windows(out.pose, mesh_arrays, cams, views, fs.silhouette)
    A, tip_proj = np.asarray(A), np.asarray(tip_proj)
    R = np.asarray(out.pose.rotation, np.float64)
    t = np.asarray(out.pose.translation, np.float64)
    tip3d = np.einsum("nij,j->ni", R, np.asarray(mesh.tip, np.float64)) + t
    loss = np.asarray(out.loss)
    results = [result_name(r) for r in np.asarray(out.result)]
    target = np.asarray(views.mask)
    n = len(preps)
    fitted = np.array([not p.reason and bool(np.all(np.isfinite(tip3d[i])) and np.isfinite(loss[i])) for i, p in enumerate(preps)])
    ious = np.array([[iou(A[i, j] >= 0.5, target[i, j] >= 0.5) for j in range(2)] for i in range(n)])
    tip_err = np.linalg.norm(tip_proj - np.stack([p.tips for p in preps]), axis=-1)
    verdict = judge_track(tip3d, fitted, results, ious, tip_err, settings.quality, settings.smooth, session.fps)
    R_out = smooth_rotations(R, verdict.smoothed, verdict.half_window, settings.smooth.order, fill=True)
    R_out = np.where(fitted[:, None, None], R_out, R)
    accepted = verdict.accepted
    tip_out = verdict.tips
    t_out = tip_out - np.einsum("nij,j->ni", R_out, np.asarray(mesh.tip, np.float64))
    rows = []
    for i in range(n)[own]:
        p = preps[i]
        base = dict(session=session.name, frame=p.stem, index=session.stems.index(p.stem), hand=session.hand,
                    digit=session.digit, label=p.label or session.digit, session_path=str(session.path))
        if p.reason:
            rows.append(make_row(**base, reason=p.reason, tip_2d_rear=_nan2(p.tips[0]), tip_2d_top=_nan2(p.tips[1])))
            continue
        reasons = verdict.reasons[i] if fitted[i] else ["solver: non-finite pose"]
        rows.append(make_row(
            **base, rotation=R_out[i].reshape(9), translation=t_out[i], tip=tip_out[i], tip_fit=tip3d[i],
            tip_2d_rear=p.tips[0],
            tip_2d_top=p.tips[1], iou_rear=ious[i, 0], iou_top=ious[i, 1], loss=float(loss[i]), steps=int(out.steps[i]),
            tip_error_2d_rear=float(tip_err[i, 0]), tip_error_2d_top=float(tip_err[i, 1]), accepted=bool(accepted[i]),
            reason="; ".join(reasons), result=results[i],
        ))
    refined = {p.stem: p.refined for p in preps[own] if p.refined}
    return rows, refined


def _nan2(x):
    return np.asarray(x, np.float64) if np.all(np.isfinite(x)) else None


# ----------------------------------------------------------------------------- one frame, by hand


@dataclass
class FrameProblem:
    """One frame's fitting problem, as :func:`autolabel.label.label_chunk` poses it.

    Attributes:
        stem: the frame.
        prep: :class:`autolabel.label.FramePrep` (tips, axes, θ, refined masks, reason).
        views: stacked :class:`autolabel.losses.ViewTargets` ``(2, ...)`` [rear, top].
        cameras: stacked cameras ``(2,)``.
        mesh: :class:`autolabel.losses.MeshArrays`.
        init: the geometric initial :class:`autolabel.rasterizer.Pose`.
    """

    stem: str
    prep: object
    views: object
    cameras: Camera
    mesh: object
    init: object


def frame_problem(session, stem: str, settings=None, mesh: Mesh | None = None, masks=None) -> FrameProblem:
    """Targets, cameras and start pose of one frame, built as the labelling builds them.

    Parameters
    ----------
    session : an opened :class:`autolabel.label.Session` (or its folder).
    stem : the frame.
    settings : :class:`autolabel.label.LabelSettings` (default ones).
    mesh : default the built-in mesh of the session's digit.
    masks : ``{view: {stem: mask}}`` (default the session's own, through ``MaskSource``).

    Raises ValueError when the frame cannot be fitted (the front end's reason).
    """
    session = session if isinstance(session, Session) else open_session(session)
    settings = settings or LabelSettings()
    mesh = mesh if mesh is not None else builtin(session.digit)
    masks = masks if masks is not None else MaskSource(session).masks([stem])
    prep = prepare_frame(stem, {v: masks[v][stem] for v in VIEWS}, session, mesh, settings)
    if prep.reason:
        raise ValueError(f"{session.path}: frame {stem} is not fitted: {prep.reason}")
    arrays = MeshArrays.from_mesh(mesh)
    frames = frame_targets([prep], session, arrays, settings)
    first = lambda tree: jax.tree.map(lambda x: x[0], tree)  # noqa: E731
    views, init, cameras = first(frames.views), first(frames.init), session.rig.stacked(VIEWS)
    return FrameProblem(stem, prep, views, cameras, arrays, init)


# ----------------------------------------------------------------------------- progress


class Progress:
    """A progress line with frames/s and ETA on a terminal, plain log lines otherwise."""

    def __init__(self, total: int, stream=None, every_s: float = 5.0):
        self.total, self.done, self.t0 = total, 0, time.perf_counter()
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.every_s, self._last = every_s, 0.0

    def update(self, n: int, what: str = "") -> None:
        self.done += n
        el = time.perf_counter() - self.t0
        fps = self.done / el if el > 0 else 0.0
        eta = (self.total - self.done) / fps if fps > 0 else float("nan")
        line = f"{self.done}/{self.total} frames  {fps:5.1f} frames/s  ETA {eta:5.0f} s  {what}"
        if self.tty:
            self.stream.write("\r" + line.ljust(100))
            if self.done >= self.total:
                self.stream.write("\n")
        elif el - self._last >= self.every_s or self.done >= self.total:
            self.stream.write(line + "\n")
            self._last = el
        self.stream.flush()


# ----------------------------------------------------------------------------- sessions → dataset


@dataclass(frozen=True)
class LabelReport:
    """What a labelling run did."""

    out: Path
    frames: int
    accepted: int
    skipped_chunks: int
    seconds: float


def label_sessions(
    sessions: Sequence,
    out,
    settings: LabelSettings = LabelSettings(),
    mesh: Mesh | None = None,
    hand: str | None = None,
    digit: str | None = None,
    resume: bool = False,
    segmenter: Callable | None = None,
    progress: bool = True,
) -> LabelReport:
    """Label every frame of ``sessions`` into the dataset directory ``out``.

    Args:
        sessions: session folders (or opened :class:`Session` objects).
        out: the dataset directory (``DATASET.parquet``); must not exist unless ``resume``.
        mesh: the phalanx mesh; default the built-in one of each session's digit.
        hand, digit: override ``session.json``.
        resume: continue an interrupted run, skipping its finished chunks.
        segmenter: a callable ``(views (N, H, W, 3), view) -> masks`` for sessions without
            masks (default :class:`~autolabel.segment.BackgroundSkinSegmenter`).
    """
    t0 = time.perf_counter()
    track = settings.chunk + 2 * settings.context
    if settings.fit.chunk > track:
        # Warm starts never cross a fitted track (a chunk and its context, fitted on its
        # own): a longer fit chunk would only solve padding.
        settings = dataclasses.replace(settings, fit=dataclasses.replace(settings.fit, chunk=track))
    opened = [s if isinstance(s, Session) else open_session(s, hand, digit) for s in sessions]
    names = [s.name for s in opened]
    if len(set(names)) != len(names):
        raise SessionError(f"two sessions share a folder name: {names}")
    meshes = {s.digit: mesh if mesh is not None else builtin(s.digit) for s in opened}
    metadata = {
        "settings": settings.to_json(),
        "mesh": {d: mesh_metadata(m) for d, m in sorted(meshes.items())},
        "rig": {s.name: s.rig.to_json() for s in opened},
        "version": __version__,
    }
    writer = DatasetWriter(out, metadata, resume=resume)
    total = sum(len(s.stems) for s in opened)
    bar = Progress(total) if progress else None
    accepted = frames = skipped = 0
    try:
        for s in opened:
            m = meshes[s.digit]
            ma = MeshArrays.from_mesh(m)
            source = None
            n = len(s.stems)
            for c, start in enumerate(range(0, n, settings.chunk)):
                end = min(start + settings.chunk, n)
                if writer.is_done(s.name, c):
                    skipped += 1
                    if bar:
                        bar.update(end - start, f"{s.name}: chunk {c} done before")
                    continue
                source = source or MaskSource(s, segmenter)
                lo, hi = max(0, start - settings.context), min(n, end + settings.context)
                stems = s.stems[lo:hi]
                masks = source.masks(stems)
                rows, refined = label_chunk(s, stems, masks, m, ma, settings, slice(start - lo, end - lo))
                for row in rows:
                    if row["frame"] in refined:
                        for j, v in enumerate(VIEWS):
                            row[f"mask_{v}"] = writer.write_mask(s.name, v, row["frame"], refined[row["frame"]][j])
                writer.write_chunk(s.name, c, rows, metadata={"rig": {s.name: s.rig.to_json()}})
                frames += len(rows)
                accepted += sum(bool(r["accepted"]) for r in rows)
                if bar:
                    bar.update(end - start, f"{s.name}: {accepted}/{frames} accepted")
    finally:
        writer.close()
    return LabelReport(Path(out), frames, accepted, skipped, time.perf_counter() - t0)
