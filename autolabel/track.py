"""A session's frames fitted run by run: front end, targets, starts, fits and their measures.

Warm starts run through ``TrackingSettings.restart_every`` consecutive frames and then
start afresh (:func:`autolabel.fit.fit_sequence`). Here the runs are aligned to the
session's frame index — run ``r`` holds frames ``[r R, (r + 1) R)`` — so a frame's fit
depends on its run alone: never on where a chunk of the dataset starts, nor on whether the
run was resumed. :class:`SessionFits` fits each run once, when a chunk first needs it,
and keeps it while later chunks (whose context frames overlap it) still do. Every run is
padded to ``R`` frames (and groups of ``lanes`` runs), so one session shape compiles once.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._progress import StageTimes
from .conventions import VIEWS
from .fit import fit_sequence, result_name
from .meshes import Mesh, MeshArrays
from .quality import FrontEvidence, TrackJudgement, evidence_reasons, judge_track, measure_fits
from .session import MaskSource, Session
from .targets import FramePrep, frame_targets, prepare_frame

__all__ = ["FittedFrames", "SessionFits", "fit_frames", "judge_fits"]

# One compiled call instead of a dozen eager ones per chunk.
_rotations = jax.jit(lambda pose: pose.rotation)


@dataclass
class FittedFrames:
    """The front end's findings and the fits of consecutive frames ``(N,)``, as NumPy arrays.

    Attributes
    ----------
    preps : what the front end found per frame (:class:`~autolabel.targets.FramePrep`).
    rotation : ``(N, 3, 3)`` fitted rotations, mesh → phone.
    tip : ``(N, 3)`` fitted tip vertex, phone frame (mm).
    loss, steps, result, usable : per frame, as :class:`~autolabel.fit.FitOutput`.
    iou, tip_uv : ``(N, V)`` the silhouettes' IoU with the targets, ``(N, V, 2)`` the
        projected tips (:func:`autolabel.quality.measure_fits`).
    """

    preps: list[FramePrep]
    rotation: np.ndarray
    tip: np.ndarray
    loss: np.ndarray
    steps: np.ndarray
    result: np.ndarray
    usable: np.ndarray
    iou: np.ndarray
    tip_uv: np.ndarray

    def __len__(self) -> int:
        return len(self.preps)

    def __getitem__(self, index: slice) -> FittedFrames:
        """Select the frames ``index`` (a slice)."""
        return FittedFrames(self.preps[index], *(getattr(self, f)[index] for f in _ARRAYS))

    @staticmethod
    def concat(parts: Sequence[FittedFrames]) -> FittedFrames:
        """Join the frames of ``parts``, one after the other."""
        preps = [p for part in parts for p in part.preps]
        return FittedFrames(preps, *(np.concatenate([getattr(part, f) for part in parts]) for f in _ARRAYS))


_ARRAYS = ("rotation", "tip", "loss", "steps", "result", "usable", "iou", "tip_uv")


def _images_of(images, stem: str) -> dict[str, np.ndarray] | None:
    if images is None:
        return None
    return {v: images[v][stem] for v in images if stem in images[v]}


def _padding(n: int) -> list[FramePrep]:
    return [FramePrep(f"padding-{k}", reason="padding") for k in range(n)]


def fit_frames(
    session: Session, stems: Sequence[str], masks: Mapping[str, Mapping[str, np.ndarray]], mesh: Mesh, settings,
    problems: Mapping[str, str] | None = None, lanes: int = 1, run_length: int | None = None,
    times: StageTimes | None = None, images: Mapping[str, Mapping[str, np.ndarray]] | None = None,
) -> FittedFrames:
    """Front end, targets, starts, fits and measures of consecutive ``stems``, as one track.

    Parameters
    ----------
    session, stems : the frames; warm starts restart every ``restart_every`` frames from
        ``stems[0]``.
    masks : ``{view: {stem: (H, W) bool}}``.
    mesh : the phalanx.
    settings : :class:`~autolabel.label.LabelSettings`.
    problems : ``{stem: reason}`` for frames whose input cannot be used: not fitted.
    lanes : runs solved side by side (execution only).
    run_length : pad the frames to a whole number of runs of this length (default
        ``restart_every``), so that calls of fewer frames reuse one compilation.
    times : where the stages' seconds are added (``tips``, ``targets``, ``fit``, ``measure``).
    images : ``{view: {stem: (H, W, 3)}}`` view images, for the front end's skin check.
    """
    times = times or StageTimes()
    rig, fs, problems = session.rig, settings.fit, problems or {}
    arrays = MeshArrays.from_mesh(mesh)
    with times("tips"):
        preps: list[FramePrep] = []
        for s in stems:
            if s in problems:
                preps.append(FramePrep(s, reason=problems[s], label=session.digit))
                continue
            # Follow the finger from the frame before, where it was found in both views.
            last = preps[-1] if preps and not preps[-1].reason else None
            hints = None if last is None else dict(zip(VIEWS, last.tips, strict=True))
            preps.append(prepare_frame(s, {v: masks[v][s] for v in VIEWS}, rig, session.hand, session.digit, mesh,
                                       settings.tips, _images_of(images, s), hints))
            if session.touches is not None:
                preps[-1].touch_mm = session.touches.at(s)
    n = len(preps)
    per_call = (run_length or fs.tracking.restart_every) * lanes
    padded = preps + _padding(-n % per_call)
    with times("targets"):  # the start hypotheses are scored in the fit, where needed
        frames = jax.block_until_ready(frame_targets(padded, rig, session.hand, session.digit, arrays, fs,
                                                     settings.init, score=False))
        refused = np.zeros(len(padded), bool)
        if not settings.fit_refused:
            quality = settings.quality.for_masks(segmented=not session.has_masks)
            refused = np.array([not p.reason and bool(evidence_reasons(p.evidence, quality)) for p in padded])
            frames = eqx.tree_at(lambda f: f.valid, frames, frames.valid & jnp.asarray(~refused))
    cams = rig.stacked(VIEWS)
    with times("fit"):
        out = jax.block_until_ready(fit_sequence(arrays, cams, frames, fs, lanes=lanes, run_length=run_length))
    with times("measure"):
        iou, tip_uv = measure_fits(out.pose, arrays, cams, frames.views, fs.silhouette)
        R = np.asarray(_rotations(out.pose), np.float64)
        tip = R @ np.asarray(mesh.tip, np.float64) + np.asarray(out.pose.translation, np.float64)
        # A refused frame keeps its start pose: no fit to show, judge or smooth.
        nan = np.where(refused, np.nan, 1.0)
        iou, tip_uv = np.asarray(iou, np.float64) * nan[:, None], np.asarray(tip_uv, np.float64) * nan[:, None, None]
        got = FittedFrames(padded, R * nan[:, None, None], tip * nan[:, None], np.asarray(out.loss) * nan,
                           np.asarray(out.steps), np.asarray(out.result), np.asarray(out.usable), iou, tip_uv)
    return got[:n]


def judge_fits(session: Session, track: FittedFrames, settings) -> tuple[TrackJudgement, np.ndarray, np.ndarray]:
    """Judge a fitted track (:func:`autolabel.quality.judge_track`) with ``settings.quality`` and ``.smooth``.

    The IoU threshold is the one for the session's masks
    (:meth:`~autolabel.quality.QualitySettings.for_masks`: stricter where autolabel segmented the frames).

    Returns
    -------
    (verdict, fitted, tip_error_px) : the judgement, ``(N,)`` the frames up for a fit (a
        finger in both views; refused ones included), ``(N, V)`` the projected tips' distances
        from the detected 2D tips.
    """
    preps = track.preps
    tips_2d = np.stack([p.tips for p in preps])
    fitted = np.array([not p.reason for p in preps])
    failures = ["" if track.usable[i] else result_name(track.result[i]) for i in range(len(preps))]
    tip_err = np.linalg.norm(track.tip_uv - tips_2d, axis=-1)
    quality = settings.quality.for_masks(segmented=not session.has_masks)
    tips = np.where(np.isfinite(track.loss)[:, None], track.tip, np.nan)
    verdict = judge_track(tips, fitted, failures, track.iou, tip_err, quality, settings.smooth,
                          session.fps, evidence=FrontEvidence.stack([p.evidence for p in preps]),
                          front_failed=np.array([p.front_failed for p in preps]))
    return verdict, fitted, tip_err


class SessionFits:
    """The fits of one session's frames, run by run, each run fitted once (module docstring).

    Parameters
    ----------
    session : the session.
    source : where its masks come from.
    mesh : the phalanx.
    settings : :class:`~autolabel.label.LabelSettings`.
    lanes : runs solved side by side (execution only).
    times : where the stages' seconds are added (``masks`` and :func:`fit_frames`' stages).
    """

    def __init__(self, session: Session, source: MaskSource, mesh: Mesh, settings, lanes: int = 1,
                 times: StageTimes | None = None):
        self.session, self.source, self.mesh, self.settings, self.lanes = session, source, mesh, settings, lanes
        self.times = times or StageTimes()
        self.run_length = settings.fit.tracking.restart_every
        self._runs: dict[int, FittedFrames] = {}

    def frames(self, lo: int, hi: int) -> FittedFrames:
        """Return the fitted frames ``[lo, hi)`` of the session (fitting the runs that hold them, as needed)."""
        R, n = self.run_length, len(self.session.stems)
        wanted = range(lo // R, (hi - 1) // R + 1)
        missing = [r for r in wanted if r not in self._runs]
        for k in range(0, len(missing), self.lanes):
            group = missing[k : k + self.lanes]
            stems_of = {r: self.session.stems[r * R : min(n, (r + 1) * R)] for r in group}
            with self.times("masks"):
                stems = [s for r in group for s in stems_of[r]]
                inputs = self.source.read(stems)
            self._runs.update(zip(group, self._fit_lanes(group, stems_of, inputs), strict=True))
        for r in [r for r in self._runs if r < wanted[0]]:  # later chunks start later
            del self._runs[r]
        track = FittedFrames.concat([self._runs[r] for r in wanted])
        return track[lo - wanted[0] * R : hi - wanted[0] * R]

    def _fit_lanes(self, group, stems_of, inputs) -> list[FittedFrames]:
        """Fit a group of runs in one call, each run in its own lane (runs padded to full length)."""
        R = self.run_length
        stems, sizes = [], []
        for r in group:
            stems += list(stems_of[r]) + [f"padding-{r}-{k}" for k in range(R - len(stems_of[r]))]
            sizes.append(len(stems_of[r]))
        problems = {**inputs.problems, **{s: "padding" for s in stems if s.startswith("padding-")}}
        got = fit_frames(self.session, stems, inputs.masks, self.mesh, self.settings, problems, self.lanes, R,
                         self.times, inputs.images)
        return [got[k * R : k * R + sizes[k]] for k in range(len(group))]
