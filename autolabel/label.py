"""Label captured sessions into a dataset: the orchestration of DESIGN.md's data flow.

Per session, chunk by chunk::

    views ─MaskSource─▶ masks ─prepare_frame─▶ tips, refined masks, θ ─frame_targets─▶ targets, starts
        ─fit_sequence─▶ poses ─measure_fits─▶ IoU, 2D tip errors ─judge_track─▶ labels, reasons
        ─▶ DatasetWriter (one part file per chunk, refined masks beside it)

Every frame gets a row. Frames that cannot or should not be fitted (no finger, a finger in
one view only, a tip not found) are rows with ``accepted = False`` and a ``reason``;
:func:`autolabel.quality.judge_track` judges the rest. A chunk is fitted with
``LabelSettings.context`` frames on each side, on its own, so chunk edges are judged and
smoothed like any other frame and a resumed run writes what an uninterrupted one would.
Chunks are written as they finish; ``resume=True`` skips the finished ones.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import numpy as np

from . import __version__
from . import settings as _settings
from ._progress import Progress, StageTimes
from .conventions import VIEWS
from .datasets import DatasetWriter, assign_session_ids, make_row, mesh_metadata, metadata, session_id_of
from .errors import SessionError, SettingsError
from .fit import FitSettings, FrameTargets, result_name
from .init import InitSettings
from .losses import FitProblem
from .meshes import Mesh, MeshArrays, builtin
from .quality import QualitySettings, touch_reasons
from .rasterizer import Pose
from .scale import FingerScaleSettings, estimate_scale
from .session import MaskSource, Session, open_session
from .smooth import SmoothSettings, smooth_rotations
from .targets import FramePrep, frame_targets, prepare_frame
from .tips import TipSettings
from .touches import TouchSummary, contact_point, summarize_touches, touch_errors
from .track import FittedFrames, SessionFits, fit_frames, judge_fits

__all__ = [
    "FrameProblem", "LabelReport", "LabelSettings", "RunSettings", "frame_problem", "judged_rows", "label_chunk",
    "label_sessions",
]


@dataclass(frozen=True)
class LabelSettings:
    """Everything that decides the labels; stored in the dataset, and fingerprinted for resume.

    Attributes
    ----------
    fit : how poses are solved.
    init : how start poses are chosen.
    tips : 2D tip detection and the distal-phalanx cut.
    quality : which fits and labels are accepted.
    smooth : temporal smoothing of the accepted fits.
    chunk : frames per dataset chunk, the unit written (and resumed) at once.
    context : frames fitted beyond each end of a chunk, so that smoothing and the trend and
        jump checks are two-sided at chunk edges as everywhere else (at least the largest
        smoothing half-window). Their fits serve as neighbours only.
    finger_scale : the size of each session's finger relative to the mesh, fixed or
        estimated (:mod:`autolabel.scale`).
    """

    fit: FitSettings = FitSettings()
    init: InitSettings = InitSettings()
    tips: TipSettings = TipSettings()
    quality: QualitySettings = QualitySettings()
    smooth: SmoothSettings = SmoothSettings()
    chunk: int = 32
    context: int = 6
    finger_scale: FingerScaleSettings = FingerScaleSettings()

    def __post_init__(self):
        if self.chunk < 1:
            raise SettingsError(f"chunk must be at least 1, got {self.chunk}")
        if self.context < 0:
            raise SettingsError(f"context must be >= 0, got {self.context}")

    def to_json(self) -> dict:
        """Return these settings as JSON types (:func:`autolabel.settings.to_dict`)."""
        return _settings.to_dict(self)

    @staticmethod
    def from_dict(data) -> LabelSettings:
        """Build settings from :meth:`to_json`'s output (unknown keys are errors that name them)."""
        return _settings.from_dict(LabelSettings, data)


@dataclass(frozen=True)
class RunSettings:
    """How a run executes; nothing here changes a label, so none of it blocks a resume.

    Attributes
    ----------
    lanes : fit runs solved side by side under ``vmap`` (pays off on a GPU).
    """

    lanes: int = 1

    def __post_init__(self):
        if self.lanes < 1:
            raise SettingsError(f"lanes must be at least 1, got {self.lanes}")


def label_chunk(
    session: Session, stems: Sequence[str], masks, mesh: Mesh, settings: LabelSettings = LabelSettings(),
    own: slice = slice(None), run: RunSettings = RunSettings(), problems: Mapping[str, str] | None = None,
    session_id: str | None = None,
) -> tuple[list[dict], dict]:
    """Rows for the frames ``stems[own]`` of consecutive ``stems``, and their refined masks.

    A chunk fitted on its own, warm starts restarting every ``restart_every`` frames from
    ``stems[0]`` (:func:`label_sessions` aligns them to the session instead); for labelling a
    few frames by hand.

    Parameters
    ----------
    session : the session.
    stems : consecutive frames, fitted as one track and judged together; the frames outside
        ``own`` serve as neighbours only.
    masks : ``{view: {stem: (H, W) bool}}`` (:meth:`autolabel.session.MaskSource.masks`).
    mesh : the phalanx.
    settings, run : what decides the labels, and how the run executes.
    problems : ``{stem: reason}`` for frames whose input cannot be used (from
        :meth:`~autolabel.session.MaskSource.masks`): rejected rows with that reason.
    session_id : the rows' ``session_id``; default :func:`~autolabel.datasets.session_id_of` the session.

    Returns
    -------
    (rows, refined) : :func:`autolabel.datasets.make_row` rows, and ``{stem: [mask per view]}``.
    """
    track = fit_frames(session, stems, masks, mesh, settings, problems, run.lanes)
    first = session.stems.index(stems[0])
    return judged_rows(session, track, first, mesh, settings, own, session_id)


def judged_rows(
    session: Session, track: FittedFrames, first: int, mesh: Mesh, settings: LabelSettings, own: slice,
    session_id: str | None = None,
) -> tuple[list[dict], dict]:
    """Judge a fitted track (:func:`autolabel.quality.judge_track`) and make the rows of ``track[own]``.

    ``first`` is the session index of the track's first frame; ``session_id`` the rows'
    (default :func:`~autolabel.datasets.session_id_of` the session). Returns ``(rows, refined)`` as
    :func:`label_chunk` does.
    """
    preps = track.preps
    verdict, fitted, tip_err = judge_fits(session, track, settings)
    R = track.rotation
    R_out = smooth_rotations(R, verdict.smoothed, verdict.half_window, settings.smooth.order, fill=True)
    R_out = np.where(fitted[:, None, None], R_out, R)
    t_out = verdict.tips - R_out @ np.asarray(mesh.tip, np.float64)
    touch = np.stack([p.touch_mm for p in preps])
    contact = np.full(touch.shape, np.nan)
    posed = np.asarray(mesh.vertices, np.float64) @ R_out[fitted].transpose(0, 2, 1) + t_out[fitted, None]
    contact[fitted] = contact_point(posed)
    touch_err, touch_height = touch_errors(contact, touch)
    rows = []
    for i in range(len(preps))[own]:
        p = preps[i]
        base: dict[str, Any] = dict(
            session=session.name, session_id=session_id or session_id_of(session), frame=p.stem, index=first + i,
            hand=session.hand, digit=session.digit,
            label=p.label or session.digit, session_path=str(session.path), touch=touch[i])
        if p.reason:
            rows.append(make_row(**base, reason=p.reason, tip_2d_rear=_finite_or_none(p.tips[0]),
                                 tip_2d_top=_finite_or_none(p.tips[1])))
            continue
        reasons = verdict.reasons[i] if fitted[i] else ["solver: non-finite pose"]
        off_touch = touch_reasons(touch_err[i], touch_height[i], settings.quality)
        rows.append(make_row(
            **base, rotation=R_out[i].reshape(9), translation=t_out[i], tip=verdict.tips[i], tip_fit=track.tip[i],
            tip_2d_rear=p.tips[0], tip_2d_top=p.tips[1], iou_rear=track.iou[i, 0], iou_top=track.iou[i, 1],
            loss=float(track.loss[i]), steps=int(track.steps[i]), tip_error_2d_rear=float(tip_err[i, 0]),
            tip_error_2d_top=float(tip_err[i, 1]), accepted=bool(verdict.accepted[i]) and not off_touch,
            reason="; ".join(reasons + off_touch), result=result_name(track.result[i]), contact=contact[i],
            touch_error_mm=float(touch_err[i]), touch_height_mm=float(touch_height[i]),
        ))
    refined = {p.stem: p.refined for p in preps[own] if p.refined}
    return rows, refined


def _finite_or_none(x):
    return np.asarray(x, np.float64) if np.all(np.isfinite(x)) else None


@dataclass(frozen=True)
class LabelReport:
    """What a labelling run did.

    Attributes
    ----------
    out : the dataset.
    frames, accepted : rows written by this run, and how many of them are accepted.
    skipped_chunks : chunks an earlier run had finished.
    seconds : the run's wall-clock time.
    stage_seconds : where that time went: ``open`` (sessions, preprocessing), ``masks``
        (reading views and masks, segmenting), ``tips``, ``targets`` (targets and starts),
        ``fit``, ``measure``, ``judge``, ``write`` and ``scale`` (the finger-scale steps).
    touches : how the rows written agree with the sessions' touches, or None where no
        fitted row has a touch down.
    finger_scales : ``{session: finger_scale metadata}`` of the sessions labelled in this run:
        ``scale``, ``estimated``, and for an estimate its ``frames``, ``steps``, ``curvature``.
    """

    out: Path
    frames: int
    accepted: int
    skipped_chunks: int
    seconds: float
    stage_seconds: Mapping[str, float] = field(default_factory=dict)
    touches: TouchSummary | None = None
    finger_scales: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    def scale_summary(self) -> str:
        """One line on the finger scales (``""`` where every session used the mesh as it is)."""
        parts = [f"{name} {entry['scale']:.3f}" + (f" (estimated from {entry['frames']} frames)"
                                                    if entry.get("estimated") else " (fixed)")
                 for name, entry in self.finger_scales.items() if entry.get("estimated") or entry["scale"] != 1.0]
        return "finger scale: " + ", ".join(parts) if parts else ""


def label_sessions(
    sessions: Sequence, out, settings: LabelSettings = LabelSettings(), mesh: Mesh | None = None,
    hand: str | None = None, digit: str | None = None, resume: bool = False, segmenter: Callable | None = None,
    progress: bool = True, run: RunSettings = RunSettings(), session_ids: Sequence[str] | None = None,
    session_root=None,
) -> LabelReport:
    """Label every frame of ``sessions`` into the dataset directory ``out``.

    Parameters
    ----------
    sessions : session folders (or opened :class:`~autolabel.session.Session` objects).
    out : the dataset directory (``DATASET.parquet``); must not exist unless ``resume``.
    settings : what decides the labels (stored in the dataset).
    mesh : the phalanx mesh; default the built-in one of each session's digit.
    hand, digit : override ``session.json``.
    resume : continue an interrupted run, skipping its finished chunks.
    segmenter : a :class:`~autolabel.segment.Segmenter` for sessions without masks.
    progress : print progress to stderr.
    run : how the run executes (:class:`RunSettings`; not stored, never blocks a resume).
    session_ids : one id per session (``--session-id``); default each session's
        :func:`~autolabel.datasets.session_id_of`, from its folder name and content. Rows, part files and resume
        know a session by its id, so two sessions that share a folder name do not collide.
    session_root : the folder that the dataset stores session paths relative to (``--root``);
        default the dataset folder. Readers can point it elsewhere (``load(..., root=)``).
    """
    t0 = time.perf_counter()
    times = StageTimes()
    with times("open"):
        opened = [s if isinstance(s, Session) else open_session(s, hand, digit) for s in sessions]
    ids = assign_session_ids(opened, session_ids)
    meshes = {s.digit: mesh if mesh is not None else builtin(s.digit) for s in opened}
    metadata = {
        "settings": settings.to_json(),
        "mesh": {d: mesh_metadata(m) for d, m in sorted(meshes.items())},
        "rig": {ids[s.path]: s.rig.to_json() for s in opened},
        "version": __version__,
    }
    infos = {ids[s.path]: {"session": s.name, "session_path": str(s.path), "hand": s.hand, "digit": s.digit}
             for s in opened}
    writer = DatasetWriter(out, metadata, resume=resume, sessions=infos, session_root=session_root)
    bar = Progress(sum(len(s.stems) for s in opened)) if progress else None
    accepted = frames = skipped = 0
    scales: dict[str, dict] = {}
    touched: list[dict] = []
    try:
        for s in opened:
            fits = mesh = None
            n = len(s.stems)
            sid = ids[s.path]
            for c, start in enumerate(range(0, n, settings.chunk)):
                end = min(start + settings.chunk, n)
                if writer.is_done(sid, c):
                    skipped += 1
                    if bar:
                        bar.skip(end - start)
                    continue
                if fits is None or mesh is None:
                    source = MaskSource(s, segmenter)
                    scales[sid] = _finger_scale(s, sid, writer, source, meshes[s.digit], settings, run, times)
                    factor = scales[sid]["scale"]
                    mesh = meshes[s.digit] if factor == 1.0 else meshes[s.digit].scaled(factor)
                    fits = SessionFits(s, source, mesh, settings, run.lanes, times)
                lo, hi = max(0, start - settings.context), min(n, end + settings.context)
                track = fits.frames(lo, hi)
                with times("judge"):
                    rows, refined = judged_rows(s, track, lo, mesh, settings, slice(start - lo, end - lo), sid)
                with times("write"):
                    for row in rows:
                        for j, v in enumerate(VIEWS):
                            if row["frame"] in refined:
                                row[f"mask_{v}"] = writer.write_mask(sid, v, row["frame"], refined[row["frame"]][j])
                    writer.write_chunk(sid, c, rows, metadata={"rig": {sid: s.rig.to_json()},
                                                               "finger_scale": {sid: scales[sid]}})
                frames += len(rows)
                accepted += sum(bool(r["accepted"]) for r in rows)
                touched += [r for r in rows if np.isfinite(r["touch_error_mm"])]
                if bar:
                    bar.update(end - start, f"{s.name}: {accepted}/{frames} accepted")
        writer.finish()
    finally:
        writer.close()
    touches = summarize_touches(*(np.array([r[k] for r in touched], float).reshape(-1)
                                  for k in ("touch_error_mm", "touch_height_mm", "accepted"))) if touched else None
    return LabelReport(Path(out), frames, accepted, skipped, time.perf_counter() - t0, dict(times.seconds), touches,
                       scales)


def _finger_scale(session: Session, sid: str, writer: DatasetWriter, source: MaskSource, mesh: Mesh,
                  settings: LabelSettings, run: RunSettings, times: StageTimes) -> dict[str, Any]:
    """Return a session's ``finger_scale`` metadata: fixed, estimated, or as its finished chunks were labelled."""
    fs = settings.finger_scale
    if not fs.estimate:
        return {"scale": fs.scale, "estimated": False}
    if any(name == sid for name, _ in writer.done_chunks()):
        # A resumed session keeps the scale of the chunks already written.
        stored = metadata(writer.root, session=sid).get("finger_scale", {}).get(sid)
        if stored is not None:
            return stored
    return estimate_scale(session, source, mesh, settings, run.lanes, times).to_json()


@dataclass
class FrameProblem:
    """One frame's fitting problem as :func:`label_chunk` poses it, for re-fitting by hand.

    Attributes
    ----------
    stem : the frame.
    prep : what the front end found (:class:`~autolabel.targets.FramePrep`).
    problem : the first stage's :class:`~autolabel.losses.FitProblem` (``problem.with_settings``
        gives the others).
    start : the geometric start pose.
    """

    stem: str
    prep: FramePrep
    problem: FitProblem
    start: Pose


def frame_problem(
    session, stem: str, settings: LabelSettings = LabelSettings(), mesh: Mesh | None = None, masks=None
) -> FrameProblem:
    """Targets, cameras and start pose of one frame, built as the labelling builds them.

    Parameters
    ----------
    session : an opened :class:`~autolabel.session.Session` (or its folder).
    stem : the frame.
    settings : the labelling's settings.
    mesh : default the built-in mesh of the session's digit.
    masks : ``{view: {stem: mask}}`` (default the session's own, through ``MaskSource``).

    Raises
    ------
    SessionError
        when the frame cannot be fitted (the front end's reason).
    """
    session = session if isinstance(session, Session) else open_session(session)
    mesh = mesh if mesh is not None else builtin(session.digit)
    masks = masks if masks is not None else MaskSource(session).masks([stem])[0]
    prep = prepare_frame(stem, {v: masks[v][stem] for v in VIEWS}, session.rig, session.hand, session.digit, mesh,
                         settings.tips)
    if prep.reason:
        raise SessionError(f"{session.path}: frame {stem} is not fitted: {prep.reason}")
    if session.touches is not None:
        prep.touch_mm = session.touches.at(stem)
    arrays = MeshArrays.from_mesh(mesh)
    frames: FrameTargets = frame_targets([prep], session.rig, session.hand, session.digit, arrays, settings.fit,
                                         settings.init)
    first = lambda tree: jax.tree.map(lambda x: x[0], tree)  # noqa: E731
    problem = FitProblem(arrays, session.rig.stacked(VIEWS), first(frames.views), settings.fit.stage_losses()[0],
                         settings.fit.silhouette, first(frames.touch))
    return FrameProblem(stem, prep, problem, first(frames.init))
