"""Label captured sessions into a dataset: the orchestration of DESIGN.md's data flow.

Per session, chunk by chunk::

    views ─MaskSource─▶ masks ─prepare_frame─▶ tips, refined masks, θ ─frame_targets─▶ targets, starts
        ─fit_sequence─▶ poses ─measure_fits─▶ IoU, 2D tip errors ─judge_track─▶ labels, reasons
        ─▶ DatasetWriter (one part file per chunk, refined masks beside it)

Every frame gets a row. Frames that cannot or should not be fitted (no finger, a finger in
one view only, a tip not found; masks or tips that the front end's evidence already rejects,
:attr:`LabelSettings.fit_refused`) are rows with ``accepted = False`` and a ``reason``;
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
from .cache import enable_compilation_cache
from .conventions import VIEWS
from .datasets import DatasetWriter, assign_session_ids, make_row, mesh_metadata, metadata, session_id_of
from .errors import AutolabelError, SessionError, SettingsError
from .fit import FitSettings, FrameTargets, result_name
from .init import InitSettings
from .losses import FitProblem
from .meshes import Mesh, MeshArrays, builtin
from .quality import QualitySettings, touch_reasons
from .rasterizer import Pose
from .scale import FingerScaleSettings, estimate_scale
from .segment import describe_segmenter
from .session import MaskSource, Session, open_session
from .smooth import SmoothSettings, smooth_rotations
from .targets import FramePrep, frame_targets, prepare_frame
from .tips import TipSettings
from .touches import TouchSummary, contact_point, summarize_touches, touch_errors
from .track import FittedFrames, SessionFits, fit_frames, judge_fits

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
    finger_scale : the size of each session's finger relative to the mesh, fixed or
        estimated (:mod:`autolabel.scale`).
    fit_refused : fit the frames that the front end's evidence already rejects
        (:func:`autolabel.quality.evidence_reasons`: masks that end in a spur or stop short,
        tips whose rays do not meet, ...). Off, such a frame is written rejected with those
        reasons and no fit (``result`` ``"not_fitted"``, NaN ``tip_fit``), still counting as a
        failed neighbour in the checks. On ``bench_raw``'s sessions (seeds 0, 11, 12, 13) that
        is 5–28 % of the finger frames and saves 12–40 % of the solver's steps, with the same
        frames accepted but 3 of 2,867 (2.7–3.3 mm off). On, its fit is written too, for
        replaying the checks with other thresholds.
    """

    fit: FitSettings = FitSettings()
    init: InitSettings = InitSettings()
    tips: TipSettings = TipSettings()
    quality: QualitySettings = QualitySettings()
    smooth: SmoothSettings = SmoothSettings()
    chunk: int = 32
    context: int = 6
    finger_scale: FingerScaleSettings = FingerScaleSettings()
    fit_refused: bool = False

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
    session_id = session_id or session_id_of(session)  # reads the session's files: once, not per row
    rows = []
    for i in range(len(preps))[own]:
        p = preps[i]
        base: dict[str, Any] = dict(
            session=session.name, session_id=session_id, frame=p.stem, index=first + i,
            hand=session.hand, digit=session.digit,
            label=p.label or session.digit, session_path=str(session.path), touch=touch[i],
            evidence=p.evidence.columns())
        if p.reason:
            rows.append(make_row(**base, reason=p.reason, tip_2d_rear=_finite_or_none(p.tips[0]),
                                 tip_2d_top=_finite_or_none(p.tips[1])))
            continue
        reasons = verdict.reasons[i]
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
        ``fit``, ``measure``, ``judge``, ``write`` and ``scale`` (the finger-scale steps);
        summed over the workers.
    touches : how the rows written agree with the sessions' touches, or None where no
        fitted row has a touch down.
    finger_scales : ``{session: finger_scale metadata}`` of the sessions labelled in this run:
        ``scale``, ``estimated``, and for an estimate its ``frames``, ``steps``, ``curvature``.
    failures : ``{session: error}`` for the sessions that could not be labelled (whole or
        in part) under ``RunSettings.continue_on_error``; those sessions stay unfinished in
        the dataset (resume them once their input is fixed).
    workers : the processes or actors that labelled (1: this process; 0: nothing was left to label).
    """

    out: Path
    frames: int
    accepted: int
    skipped_chunks: int
    seconds: float
    stage_seconds: Mapping[str, float] = field(default_factory=dict)
    touches: TouchSummary | None = None
    finger_scales: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    failures: Mapping[str, str] = field(default_factory=dict)
    workers: int = 1

    def scale_summary(self) -> str:
        """One line on the finger scales (``""`` where every session used the mesh as it is)."""
        parts = [f"{name} {entry['scale']:.3f}" + (f" (estimated from {entry['frames']} frames)"
                                                    if entry.get("estimated") else " (fixed)")
                 for name, entry in self.finger_scales.items() if entry.get("estimated") or entry["scale"] != 1.0]
        return "finger scale: " + ", ".join(parts) if parts else ""


@dataclass(frozen=True)
class LabelJob:
    """Everything a worker needs to label any chunk of a run; sent once to each worker.

    Attributes
    ----------
    sessions : the opened sessions (a chunk names its session by index).
    session_ids : each session's id in the dataset (:func:`~autolabel.datasets.assign_session_ids`).
    meshes : the phalanx of each digit, at scale 1.
    settings : what decides the labels.
    segmenter : for the sessions without masks (``None``: the built-in one).
    lanes : :attr:`RunSettings.lanes`.
    scales : ``{session index: finger_scale metadata}`` known before the run (a fixed scale,
        or the one stored with a resumed session's finished chunks); a session missing here
        has its scale estimated by the worker that starts it (:func:`~autolabel.scale.estimate_scale`).
    """

    sessions: tuple[Session, ...]
    session_ids: tuple[str, ...]
    meshes: Mapping[str, Mesh]
    settings: LabelSettings
    segmenter: Callable | None = None
    lanes: int = 1
    scales: Mapping[int, Mapping[str, Any]] = field(default_factory=dict)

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
    finger_scale : the session's ``finger_scale`` metadata, as the chunk was labelled with it.
    """

    session: int
    chunk: int
    rows: list[dict]
    refined: Mapping[str, Any]
    stage_seconds: Mapping[str, float]
    finger_scale: Mapping[str, Any] = field(default_factory=dict)


class ChunkLabeller:
    """Labels the chunks of a :class:`LabelJob` one at a time, as one worker does.

    Chunks are labelled as :func:`label_sessions` defines them: each with
    ``LabelSettings.context`` frames either side, its fits those of the session's runs
    (:class:`~autolabel.track.SessionFits`), so that a chunk's rows do not depend on which
    worker labels it, nor on what that worker labelled before. The fits of the session
    last labelled are kept for its next chunk (whose context overlaps them); call chunks
    of a session in order to reuse them. A session's finger scale is the one given (by
    :meth:`label` or the job), else estimated when the worker starts the session.
    """

    def __init__(self, job: LabelJob):
        self.job = job
        self.times = StageTimes()
        self._session: int | None = None
        self._fits: SessionFits | None = None
        self._mesh: Mesh | None = None
        self._scale: Mapping[str, Any] = {}

    def label(self, session: int, chunk: int, scale: Mapping[str, Any] | None = None) -> ChunkResult:
        """Label chunk ``chunk`` of the job's session ``session`` (``scale``: its finger scale, if known)."""
        job, before = self.job, dict(self.times.seconds)
        s, st = job.sessions[session], job.settings
        if self._fits is None or self._mesh is None or self._session != session:
            self._fits, self._mesh, self._session = None, None, None  # let the last session's go first
            source = MaskSource(s, job.segmenter)
            base = job.meshes[s.digit]
            known = scale if scale is not None else job.scales.get(session)
            if known is None:
                known = estimate_scale(s, source, base, st, job.lanes, self.times).to_json()
            factor = known["scale"]
            self._mesh = base if factor == 1.0 else base.scaled(factor)
            self._fits = SessionFits(s, source, self._mesh, st, job.lanes, self.times)
            self._session, self._scale = session, dict(known)
        n = len(s.stems)
        start, end = chunk * st.chunk, min((chunk + 1) * st.chunk, n)
        lo, hi = max(0, start - st.context), min(n, end + st.context)
        track = self._fits.frames(lo, hi)
        with self.times("judge"):
            rows, refined = judged_rows(s, track, lo, self._mesh, st, slice(start - lo, end - lo),
                                        job.session_ids[session])
        spent = {k: v - before.get(k, 0.0) for k, v in self.times.seconds.items()}
        return ChunkResult(session, chunk, rows, refined, spent, self._scale)


def label_sessions(
    sessions: Sequence, out, settings: LabelSettings = LabelSettings(), mesh: Mesh | None = None,
    hand: str | None = None, digit: str | None = None, resume: bool = False, segmenter: Callable | None = None,
    progress: bool = True, run: RunSettings = RunSettings(), session_ids: Sequence[str] | None = None,
    session_root=None,
) -> LabelReport:
    """Label every frame of ``sessions`` into the dataset directory ``out``.

    Chunks are labelled by ``run.jobs`` workers (this process, processes of this machine or
    Ray actors: :mod:`autolabel.parallel`) and written by this process alone, each as it
    arrives; the rows are the same whoever labels them. With ``jobs`` other than 1, a script
    that calls this must guard its own work with ``if __name__ == "__main__":`` (worker
    processes are spawned, and import the script).
    Compilations are cached on disk for the next process
    (:func:`~autolabel.cache.enable_compilation_cache`, unless JAX is configured with a cache).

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
    session_ids : one id per session (``--session-id``); default each session's
        :func:`~autolabel.datasets.session_id_of`, from its folder name and content. Rows, part files and resume
        know a session by its id, so two sessions that share a folder name do not collide.
    session_root : the folder that the dataset stores session paths relative to (``--root``);
        default the dataset folder. Readers can point it elsewhere (``load(..., root=)``).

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

    enable_compilation_cache()  # before the workers copy this process's JAX set-up
    t0 = time.perf_counter()
    times = StageTimes()
    failures: dict[str, str] = {}
    with times("open"):
        kept = _open_sessions(sessions, hand, digit, progress, failures if run.continue_on_error else None)
    opened = [s for _, s in kept]
    if session_ids is not None and len(session_ids) != len(sessions):
        raise SettingsError(f"{len(session_ids)} session id(s) given for {len(sessions)} session(s); give one per "
                            "session")
    ids = assign_session_ids(opened, None if session_ids is None else [session_ids[i] for i, _ in kept])
    if not opened:
        return LabelReport(Path(out), 0, 0, 0, time.perf_counter() - t0, dict(times.seconds), failures=failures)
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
    sids = tuple(ids[s.path] for s in opened)
    made_by = describe_segmenter(segmenter)
    try:
        stored = _resumed_metadata(sids, writer)
        _check_segmenter(opened, sids, stored, made_by, writer.root)
        scales_known = _known_scales(sids, stored, settings)
    except BaseException:
        writer.close()  # releases its locks: a resume with the right arguments may follow
        raise
    job = LabelJob(tuple(opened), sids, meshes, settings, segmenter, run.lanes, scales_known)
    accepted = frames = 0
    scales: dict[str, dict] = {}
    touched: list[dict] = []
    chunks = [(i, c) for i in range(len(opened)) for c in range(job.chunks(i))]
    pending = [(i, c) for i, c in chunks if not writer.is_done(sids[i], c)]
    done = sum(job.chunk_frames(i, c) for i, c in chunks) - sum(job.chunk_frames(i, c) for i, c in pending)
    bar = progress_bar(sum(len(s.stems) for s in opened), initial=done, desc="label", enabled=progress)
    logger.info("%s: %d sessions, %d of %d chunks to label", out, len(opened), len(pending), len(chunks))
    workers = 1
    try:
        with label_chunks(job, pending, run, failures) as labelled:
            workers = labelled.workers
            for result in labelled:
                s, sid = opened[result.session], sids[result.session]
                times.add(result.stage_seconds)
                scales[sid] = dict(result.finger_scale)
                with times("write"):
                    _write_chunk(writer, s, sid, result, made_by)
                frames += len(result.rows)
                accepted += sum(bool(r["accepted"]) for r in result.rows)
                touched += [r for r in result.rows if np.isfinite(r["touch_error_mm"])]
                bar.set_postfix_str(f"{s.name}: {accepted}/{frames} accepted", refresh=False)
                bar.update(job.chunk_frames(result.session, result.chunk))
        failed = {i for i, s in enumerate(opened) if s.name in failures}
        writer.finish([sid for i, sid in enumerate(sids) if i not in failed])
    finally:
        writer.close()
        bar.close()
    touches = summarize_touches(*(np.array([r[k] for r in touched], float).reshape(-1)
                                  for k in ("touch_error_mm", "touch_height_mm", "accepted"))) if touched else None
    return LabelReport(Path(out), frames, accepted, len(chunks) - len(pending), time.perf_counter() - t0,
                       dict(times.seconds), touches, scales, failures, workers)


def _open_sessions(sessions: Sequence, hand, digit, progress: bool,
                   failures: dict | None) -> list[tuple[int, Session]]:
    """Open (and preprocess) the sessions, each with its index in ``sessions``.

    With ``failures``, a session that cannot be used is recorded there and the others are opened.
    """
    opened = []
    for i, s in enumerate(sessions):
        if isinstance(s, Session):
            opened.append((i, s))
            continue
        bar = CountProgress(f"preprocess {Path(s).name}", progress)
        try:
            opened.append((i, open_session(s, hand, digit, progress=bar)))
        except AutolabelError as e:
            if failures is None:
                raise
            failures[Path(s).name] = str(e)
            logger.error("%s", e)
        finally:
            bar.close()
    return opened


def _resumed_metadata(sids: Sequence[str], writer: DatasetWriter) -> dict[str, dict[str, Any]]:
    """Return the stored metadata of each session that has finished chunks (its first part file's), by id."""
    started = {name for name, _ in writer.done_chunks()}
    return {sid: metadata(writer.root, session=sid) for sid in sids if sid in started}


def _known_scales(sids: Sequence[str], stored: Mapping[str, Mapping[str, Any]],
                  settings: LabelSettings) -> dict[int, dict[str, Any]]:
    """Return the finger scales known before labelling: fixed, or those of a resumed session's finished chunks.

    ``stored``: :func:`_resumed_metadata`. The sessions left out have theirs estimated (:class:`ChunkLabeller`).
    """
    fs = settings.finger_scale
    if not fs.estimate:
        return {i: {"scale": fs.scale, "estimated": False} for i in range(len(sids))}
    known = {}
    for i, sid in enumerate(sids):
        scale = stored.get(sid, {}).get("finger_scale", {}).get(sid)
        if scale is not None:
            known[i] = scale
    return known


def _check_segmenter(opened: Sequence[Session], sids: Sequence[str], stored: Mapping[str, Mapping[str, Any]],
                     made_by: Mapping[str, Any], root: Path) -> None:
    """Refuse to resume a segmented session with another segmenter than its written chunks' (``SettingsError``).

    Its masks, and so its labels, would then come from two segmenters. ``stored``:
    :func:`_resumed_metadata`. Chunks written before the dataset recorded its segmenter
    (2026-12-24) are not checked.
    """
    for session, sid in zip(opened, sids, strict=True):
        before = None if session.has_masks else stored.get(sid, {}).get("segmenter", {}).get(sid)
        if before is not None and before != dict(made_by):
            keys = (["kind"] if before.get("kind") != made_by.get("kind")
                    else sorted(k for k in {*before, *made_by} if before.get(k) != made_by.get(k)))
            raise SettingsError(
                f"{root}: session {session.name} was segmented by {before.get('kind', '?')} "
                f"({', '.join(f'{k} {before.get(k)!r}' for k in keys)}); this run's segmenter has "
                f"{', '.join(f'{k} {made_by.get(k)!r}' for k in keys)}. Resume with the same --segmenter and "
                "--refine-px, or label into a new dataset")


def _write_chunk(writer: DatasetWriter, session: Session, sid: str, result: ChunkResult,
                 made_by: Mapping[str, Any]) -> None:
    """Write a chunk's refined masks, then its part file (the one writer of the dataset)."""
    for row in result.rows:
        masks = result.refined.get(row["frame"])
        if masks:
            for j, v in enumerate(VIEWS):
                row[f"mask_{v}"] = writer.write_mask(sid, v, row["frame"], masks[j])
    writer.write_chunk(sid, result.chunk, result.rows, metadata={
        "rig": {sid: session.rig.to_json()}, "finger_scale": {sid: dict(result.finger_scale)},
        # Which IoU and evidence thresholds applied (QualitySettings.for_masks), for the report.
        "masks": {sid: "given" if session.has_masks else "segmented"},
        **({} if session.has_masks else {"segmenter": {sid: dict(made_by)}})})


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
