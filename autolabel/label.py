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

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import numpy as np

from . import __version__
from . import settings as _settings
from ._progress import CountProgress, StageTimes, progress_bar
from .conventions import VIEWS
from .datasets import DatasetWriter, make_row, mesh_metadata
from .errors import AutolabelError, SessionError, SettingsError
from .fit import FitSettings, FrameTargets, result_name
from .init import InitSettings
from .losses import FitProblem
from .meshes import Mesh, MeshArrays, builtin
from .quality import QualitySettings, judge_track
from .rasterizer import Pose
from .session import MaskSource, Session, open_session
from .smooth import SmoothSettings, smooth_rotations
from .targets import FramePrep, frame_targets, prepare_frame
from .tips import TipSettings
from .track import FittedFrames, SessionFits, fit_frames

__all__ = [
    "ChunkLabeller", "ChunkResult", "FrameProblem", "LabelJob", "LabelReport", "LabelSettings", "RunSettings",
    "frame_problem", "judged_rows", "label_chunk", "label_sessions",
]

logger = logging.getLogger(__name__)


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
    """

    fit: FitSettings = FitSettings()
    init: InitSettings = InitSettings()
    tips: TipSettings = TipSettings()
    quality: QualitySettings = QualitySettings()
    smooth: SmoothSettings = SmoothSettings()
    chunk: int = 32
    context: int = 6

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
    jobs : workers: processes of this machine, or Ray actors with ``backend="ray"``.
        ``None``: one per core here (one in all where JAX runs on a GPU), one per GPU of a
        Ray cluster that has GPUs, else one per ``threads`` CPUs of it. ``1`` labels in this
        process. More workers than there are sessions, or pieces of long sessions worth
        splitting, are not started.
    threads : compute threads of each worker (XLA's and OpenCV's thread pools; a Ray
        actor's ``num_cpus``). ``None``: the cores shared out among the workers here, one
        per Ray actor.
    device : ``"cpu"`` or ``"gpu"``: where the fits run; ``None``: JAX's default (Ray
        actors take a GPU each where the cluster has GPUs).
    backend : ``"local"`` (this machine) or ``"ray"`` (a Ray cluster, :mod:`autolabel.parallel`).
    address : the Ray cluster (``"auto"``, ``"HOST:6379"``, ``"ray://HOST:10001"``);
        ``None``: ``RAY_ADDRESS``, else a Ray instance started on this machine.
    retries : workers lost during a run (killed, out of memory, a node gone) that are
        replaced, their unfinished chunks redone, before the run gives up.
    continue_on_error : a session whose input cannot be used is reported (the report's
        ``failures``) and the others are labelled; by default the run stops at it.
    """

    lanes: int = 1
    jobs: int | None = 1
    threads: int | None = None
    device: str | None = None
    backend: str = "local"
    address: str | None = None
    retries: int = 2
    continue_on_error: bool = False

    def __post_init__(self):
        for name in ("lanes", "jobs", "threads"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise SettingsError(f"{name} must be at least 1, got {value}")
        if self.retries < 0:
            raise SettingsError(f"retries must be >= 0, got {self.retries}")
        if self.device not in (None, "cpu", "gpu"):
            raise SettingsError(f"device must be 'cpu' or 'gpu', got {self.device!r}")
        if self.backend not in ("local", "ray"):
            raise SettingsError(f"backend must be 'local' or 'ray', got {self.backend!r}")


def label_chunk(
    session: Session, stems: Sequence[str], masks, mesh: Mesh, settings: LabelSettings = LabelSettings(),
    own: slice = slice(None), run: RunSettings = RunSettings(), problems: Mapping[str, str] | None = None,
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

    Returns
    -------
    (rows, refined) : :func:`autolabel.datasets.make_row` rows, and ``{stem: [mask per view]}``.
    """
    track = fit_frames(session, stems, masks, mesh, settings, problems, run.lanes)
    first = session.stems.index(stems[0])
    return judged_rows(session, track, first, mesh, settings, own)


def judged_rows(
    session: Session, track: FittedFrames, first: int, mesh: Mesh, settings: LabelSettings, own: slice,
) -> tuple[list[dict], dict]:
    """Judge a fitted track (:func:`autolabel.quality.judge_track`) and make the rows of ``track[own]``.

    ``first`` is the session index of the track's first frame. Returns ``(rows, refined)`` as
    :func:`label_chunk` does.
    """
    preps = track.preps
    tips_2d = np.stack([p.tips for p in preps])
    fitted = np.array([not p.reason for p in preps]) & np.all(np.isfinite(track.tip), axis=1) & np.isfinite(track.loss)
    failures = ["" if track.usable[i] else result_name(track.result[i]) for i in range(len(preps))]
    tip_err = np.linalg.norm(track.tip_uv - tips_2d, axis=-1)
    verdict = judge_track(track.tip, fitted, failures, track.iou, tip_err, settings.quality, settings.smooth,
                          session.fps, np.stack([p.skin for p in preps]), np.array([p.ray_gap_mm for p in preps]))
    R = track.rotation
    R_out = smooth_rotations(R, verdict.smoothed, verdict.half_window, settings.smooth.order, fill=True)
    R_out = np.where(fitted[:, None, None], R_out, R)
    t_out = verdict.tips - R_out @ np.asarray(mesh.tip, np.float64)
    rows = []
    for i in range(len(preps))[own]:
        p = preps[i]
        base: dict[str, Any] = dict(
            session=session.name, frame=p.stem, index=first + i, hand=session.hand, digit=session.digit,
            label=p.label or session.digit, session_path=str(session.path))
        if p.reason:
            rows.append(make_row(**base, reason=p.reason, tip_2d_rear=_finite_or_none(p.tips[0]),
                                 tip_2d_top=_finite_or_none(p.tips[1])))
            continue
        reasons = verdict.reasons[i] if fitted[i] else ["solver: non-finite pose"]
        rows.append(make_row(
            **base, rotation=R_out[i].reshape(9), translation=t_out[i], tip=verdict.tips[i], tip_fit=track.tip[i],
            tip_2d_rear=p.tips[0], tip_2d_top=p.tips[1], iou_rear=track.iou[i, 0], iou_top=track.iou[i, 1],
            loss=float(track.loss[i]), steps=int(track.steps[i]), tip_error_2d_rear=float(tip_err[i, 0]),
            tip_error_2d_top=float(tip_err[i, 1]), accepted=bool(verdict.accepted[i]), reason="; ".join(reasons),
            result=result_name(track.result[i]),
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
        ``fit``, ``measure``, ``judge`` and ``write``; summed over the workers.
    failures : ``{session: error}`` for the sessions that could not be labelled (whole or
        in part) under ``RunSettings.continue_on_error``; the dataset then says it is
        incomplete.
    workers : the processes or actors that labelled (1: this process).
    """

    out: Path
    frames: int
    accepted: int
    skipped_chunks: int
    seconds: float
    stage_seconds: Mapping[str, float] = field(default_factory=dict)
    failures: Mapping[str, str] = field(default_factory=dict)
    workers: int = 1


@dataclass(frozen=True)
class LabelJob:
    """Everything a worker needs to label any chunk of a run; sent once to each worker.

    Attributes
    ----------
    sessions : the opened sessions (a chunk names its session by index).
    meshes : the phalanx of each digit.
    settings : what decides the labels.
    segmenter : for the sessions without masks (``None``: the built-in one).
    lanes : :attr:`RunSettings.lanes`.
    """

    sessions: tuple[Session, ...]
    meshes: Mapping[str, Mesh]
    settings: LabelSettings
    segmenter: Callable | None = None
    lanes: int = 1

    def chunks(self, session: int) -> int:
        """How many chunks session ``session`` has."""
        return -(-len(self.sessions[session].stems) // self.settings.chunk)

    def chunk_frames(self, session: int, chunk: int) -> int:
        """How many frames chunk ``chunk`` of session ``session`` holds."""
        n, size = len(self.sessions[session].stems), self.settings.chunk
        return min(size, n - chunk * size)


@dataclass(frozen=True)
class ChunkResult:
    """The rows of one chunk, as a worker hands them to the process that writes the dataset.

    Attributes
    ----------
    session, chunk : which chunk (the session's index in the :class:`LabelJob`).
    rows : :func:`autolabel.datasets.make_row` rows, one per frame of the chunk.
    refined : ``{stem: [refined mask per view]}`` of the fitted frames.
    stage_seconds : the worker's seconds per stage for this chunk.
    """

    session: int
    chunk: int
    rows: list[dict]
    refined: Mapping[str, Any]
    stage_seconds: Mapping[str, float]


class ChunkLabeller:
    """Labels the chunks of a :class:`LabelJob` one at a time, as one worker does.

    Chunks are labelled as :func:`label_sessions` defines them: each with
    ``LabelSettings.context`` frames either side, its fits those of the session's runs
    (:class:`~autolabel.track.SessionFits`), so that a chunk's rows do not depend on which
    worker labels it, nor on what that worker labelled before. The fits of the session
    last labelled are kept for its next chunk (whose context overlaps them); call chunks
    of a session in order to reuse them.
    """

    def __init__(self, job: LabelJob):
        self.job = job
        self.times = StageTimes()
        self._session: int | None = None
        self._fits: SessionFits | None = None

    def label(self, session: int, chunk: int) -> ChunkResult:
        """Label chunk ``chunk`` of the job's session ``session``."""
        job, before = self.job, dict(self.times.seconds)
        s, st = job.sessions[session], job.settings
        if self._fits is None or self._session != session:
            self._fits, self._session = None, None  # let the last session's go first
            with self.times("masks"):
                source = MaskSource(s, job.segmenter)
            self._fits = SessionFits(s, source, job.meshes[s.digit], st, job.lanes, self.times)
            self._session = session
        n = len(s.stems)
        start, end = chunk * st.chunk, min((chunk + 1) * st.chunk, n)
        lo, hi = max(0, start - st.context), min(n, end + st.context)
        track = self._fits.frames(lo, hi)
        with self.times("judge"):
            rows, refined = judged_rows(s, track, lo, job.meshes[s.digit], st, slice(start - lo, end - lo))
        spent = {k: v - before.get(k, 0.0) for k, v in self.times.seconds.items()}
        return ChunkResult(session, chunk, rows, refined, spent)


def label_sessions(
    sessions: Sequence, out, settings: LabelSettings = LabelSettings(), mesh: Mesh | None = None,
    hand: str | None = None, digit: str | None = None, resume: bool = False, segmenter: Callable | None = None,
    progress: bool = True, run: RunSettings = RunSettings(),
) -> LabelReport:
    """Label every frame of ``sessions`` into the dataset directory ``out``.

    Chunks are labelled by ``run.jobs`` workers (this process, processes of this machine or
    Ray actors: :mod:`autolabel.parallel`) and written by this process alone, each as it
    arrives; the rows are the same whoever labels them. With ``jobs`` other than 1, a script
    that calls this must guard its own work with ``if __name__ == "__main__":`` (worker
    processes are spawned, and import the script).

    Parameters
    ----------
    sessions : session folders (or opened :class:`~autolabel.session.Session` objects).
    out : the dataset directory (``DATASET.parquet``); must not exist unless ``resume``.
    settings : what decides the labels (stored in the dataset).
    mesh : the phalanx mesh; default the built-in one of each session's digit.
    hand, digit : override ``session.json``.
    resume : continue an interrupted run, skipping its finished chunks.
    segmenter : a :class:`~autolabel.segment.Segmenter` for sessions without masks.
    progress : show progress on stderr (preprocessing, then the frames labelled).
    run : how the run executes (:class:`RunSettings`; not stored, never blocks a resume).

    Raises
    ------
    AutolabelError
        for input that cannot be used (naming the file), unless ``run.continue_on_error``:
        the session is then listed in the report's ``failures``.
    autolabel.parallel.WorkerError
        when more workers are lost than ``run.retries`` replaces; the chunks written so far
        are kept (resume the run).
    """
    from .parallel import label_chunks

    t0 = time.perf_counter()
    times = StageTimes()
    failures: dict[str, str] = {}
    with times("open"):
        opened = _open_sessions(sessions, hand, digit, progress, failures if run.continue_on_error else None)
    names = [s.name for s in opened]
    if len(set(names)) != len(names):
        raise SessionError(f"two sessions share a folder name: {names}")
    if not opened:
        return LabelReport(Path(out), 0, 0, 0, time.perf_counter() - t0, dict(times.seconds), failures)
    meshes = {s.digit: mesh if mesh is not None else builtin(s.digit) for s in opened}
    metadata = {
        "settings": settings.to_json(),
        "mesh": {d: mesh_metadata(m) for d, m in sorted(meshes.items())},
        "rig": {s.name: s.rig.to_json() for s in opened},
        "version": __version__,
    }
    job = LabelJob(tuple(opened), meshes, settings, segmenter, run.lanes)
    writer = DatasetWriter(out, metadata, resume=resume)
    accepted = frames = 0
    chunks = [(i, c) for i in range(len(opened)) for c in range(job.chunks(i))]
    pending = [(i, c) for i, c in chunks if not writer.is_done(opened[i].name, c)]
    done = sum(job.chunk_frames(i, c) for i, c in chunks) - sum(job.chunk_frames(i, c) for i, c in pending)
    bar = progress_bar(sum(len(s.stems) for s in opened), initial=done, desc="label", enabled=progress)
    logger.info("%s: %d sessions, %d of %d chunks to label", out, len(opened), len(pending), len(chunks))
    workers = 1
    try:
        with label_chunks(job, pending, run, failures) as labelled:
            workers = labelled.workers
            for result in labelled:
                s = opened[result.session]
                times.add(result.stage_seconds)
                with times("write"):
                    _write_chunk(writer, s, result)
                frames += len(result.rows)
                accepted += sum(bool(r["accepted"]) for r in result.rows)
                bar.set_postfix_str(f"{s.name}: {accepted}/{frames} accepted", refresh=False)
                bar.update(job.chunk_frames(result.session, result.chunk))
        if not failures:
            writer.finish()
    finally:
        writer.close()
        bar.close()
    return LabelReport(Path(out), frames, accepted, len(chunks) - len(pending), time.perf_counter() - t0,
                       dict(times.seconds), failures, workers)


def _open_sessions(sessions: Sequence, hand, digit, progress: bool, failures: dict | None) -> list[Session]:
    """Open (and preprocess) the sessions; with ``failures``, record the ones that cannot be used and go on."""
    opened = []
    for s in sessions:
        if isinstance(s, Session):
            opened.append(s)
            continue
        bar = CountProgress(f"preprocess {Path(s).name}", progress)
        try:
            opened.append(open_session(s, hand, digit, progress=bar))
        except AutolabelError as e:
            if failures is None:
                raise
            failures[Path(s).name] = str(e)
            logger.error("%s", e)
        finally:
            bar.close()
    return opened


def _write_chunk(writer: DatasetWriter, session: Session, result: ChunkResult) -> None:
    """Write a chunk's refined masks, then its part file (the one writer of the dataset)."""
    for row in result.rows:
        masks = result.refined.get(row["frame"])
        if masks:
            for j, v in enumerate(VIEWS):
                row[f"mask_{v}"] = writer.write_mask(session.name, v, row["frame"], masks[j])
    writer.write_chunk(session.name, result.chunk, result.rows, metadata={"rig": {session.name: session.rig.to_json()}})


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
    arrays = MeshArrays.from_mesh(mesh)
    frames: FrameTargets = frame_targets([prep], session.rig, session.hand, session.digit, arrays, settings.fit,
                                         settings.init)
    first = lambda tree: jax.tree.map(lambda x: x[0], tree)  # noqa: E731
    problem = FitProblem(arrays, session.rig.stacked(VIEWS), first(frames.views), settings.fit.stage_losses()[0],
                         settings.fit.silhouette)
    return FrameProblem(stem, prep, problem, first(frames.init))
