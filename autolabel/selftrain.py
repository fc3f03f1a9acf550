"""Self-training: a segmenter taught by the session's own good labels, so few or no masks are needed.

One round: label the sessions with the segmenter at hand (the built-in one, or a trained
model); keep the frames whose labels passed every check with high silhouette agreement in
both views; make pseudo-masks from them — the fitted mesh's silhouette where the finger was
fitted (the distal phalanx, cut out by the tip's disc), the segmenter's own mask elsewhere
(the rest of the finger, which the fit does not explain); train a segmenter on those
pseudo-masks, beside any true masks given. A round that starts from a network fine-tunes it
rather than training anew: trained from scratch on its pseudo-masks, a model learns the
fits' own mistakes unchecked (``benchmarks/bench_raw.py``'s figures). The next round
labels with it. Every step is seeded: the same sessions and settings give the same model.
"""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .conventions import VIEWS
from .datasets import load
from .datasets._reader import dataset_root, read_mask
from .errors import SessionError, SettingsError
from .label import LabelSettings, RunSettings, label_sessions
from .meshes import builtin
from .report import fitted_silhouette
from .segment import NetworkSegmenter, Sample, TrainSettings, train_segmenter
from .session import MaskSource, open_session

__all__ = ["RoundReport", "SelfTrainSettings", "pseudo_masks", "self_train"]


@dataclass(frozen=True)
class SelfTrainSettings:
    """How self-training chooses its pseudo-masks and trains on them.

    Attributes
    ----------
    rounds : label, choose, train: this many times.
    min_iou : a frame becomes a pseudo-mask only where its fitted silhouette agrees with the
        refined mask at least this well in both views (beyond being accepted).
    max_frames : at most this many frames per session (evenly spread), bounding training time.
    train : the training of a round without a network to start from (the built-in
        segmenter's round): from random weights.
    tune : the training of a round that starts from a network (a given model, or the last
        round's): its weights fine-tuned, its architecture kept (``tune.network`` is not
        used). Half the steps at a third of the rate. On ``bench_raw``'s 16 sessions, from
        its 50-mask model (which accepted 2 labels more than 5 mm off): trained anew on the
        round's pseudo-masks, 35; fine-tuned on them, 6 (5 with the model's 50 masks beside).
    """

    rounds: int = 1
    min_iou: float = 0.75
    max_frames: int = 350
    train: TrainSettings = TrainSettings()
    tune: TrainSettings = TrainSettings(steps=300, learning_rate=3e-3)

    def __post_init__(self):
        if self.rounds < 1 or self.max_frames < 1:
            raise SettingsError(f"rounds and max_frames must be at least 1, got {self.rounds} and {self.max_frames}")
        if not 0.0 <= self.min_iou <= 1.0:
            raise SettingsError(f"min_iou must be in [0, 1], got {self.min_iou}")


@dataclass(frozen=True)
class RoundReport:
    """One round of :func:`self_train`.

    Attributes
    ----------
    dataset : the round's labelled dataset.
    accepted, frames : its accepted frames, of all.
    samples, masks : the pseudo-masks and the true masks it trained on.
    fine_tuned : whether it fine-tuned a network (else trained one from random weights).
    holdout_iou : the training's hold-out IoU.
    seconds : the round's wall time.
    """

    dataset: Path
    accepted: int
    frames: int
    samples: int
    masks: int
    fine_tuned: bool
    holdout_iou: float
    seconds: float


def pseudo_masks(dataset, segmenter: Callable | None = None, settings: SelfTrainSettings = SelfTrainSettings(),
                 sessions: Sequence | None = None) -> list[Sample]:
    """Pseudo-masks of a labelled dataset's good frames (module docstring), as training samples.

    Parameters
    ----------
    dataset : a dataset written by :func:`autolabel.label.label_sessions`.
    segmenter : the segmenter that labelled it (its masks fill in the rest of the finger);
        None: the built-in one.
    settings : which frames are taken.
    sessions : the session folders (default: those the dataset names).
    """
    d = load(dataset, accepted_only=True)
    root = dataset_root(dataset)
    good = (d["iou_rear"] >= settings.min_iou) & (d["iou_top"] >= settings.min_iou)
    folders = {Path(str(p)).name: Path(str(p)) for p in d["session_path"]}
    for s in sessions or []:
        folders[Path(s).name] = Path(s)
    samples: list[Sample] = []
    for name, folder in sorted(folders.items()):
        rows = np.flatnonzero(good & (d["session"] == name))
        if len(rows) > settings.max_frames:
            rows = rows[np.linspace(0, len(rows) - 1, settings.max_frames).round().astype(int)]
        if not len(rows):
            continue
        session = open_session(folder, preprocess=False)
        mesh = builtin(session.digit)
        stems = [str(d["frame"][i]) for i in rows]
        inputs = MaskSource(session, segmenter).read(stems)
        for i, stem in zip(rows, stems, strict=True):
            R, t = d["rotation"][i].astype(np.float64), d["translation"][i].astype(np.float64)
            for v in VIEWS:
                if stem in inputs.problems or stem not in inputs.images[v]:
                    continue
                fitted = fitted_silhouette(session.rig[v], mesh, R, t) >= 0.5
                refined = read_mask(root / str(d[f"mask_{v}"][i])).astype(bool)
                rest = inputs.masks[v][stem] & ~refined  # the finger beyond the tip's disc
                samples.append(Sample(inputs.images[v][stem], fitted | rest, v, name, stem))
    return samples


def self_train(
    sessions: Sequence, work_dir, segmenter: Callable | None = None, settings: SelfTrainSettings = SelfTrainSettings(),
    label_settings: LabelSettings = LabelSettings(), run: RunSettings = RunSettings(), seed: int = 0,
    progress: bool = False, masks: Sequence[Sample] = (),
) -> tuple[NetworkSegmenter, list[RoundReport]]:
    """Train a segmenter on the sessions' own good labels, ``settings.rounds`` times (module docstring).

    Parameters
    ----------
    sessions : session folders without ``masks/`` (a session with masks is labelled with them).
    work_dir : where each round's dataset goes (``round<k>.parquet``; replaced).
    segmenter : the first round's segmenter (default the built-in one). A
        :class:`~autolabel.segment.NetworkSegmenter` is fine-tuned (``settings.tune``).
    settings, label_settings, run : self-training, labelling, and execution settings.
    seed : seeds the training (round ``k`` trains with ``seed + k``).
    progress : print the labelling's progress.
    masks : true masks trained on in every round beside the pseudo-masks
        (:func:`~autolabel.segment.load_samples`); for a given model, those it learned from.
        They anchor the training: on ``bench_raw``'s sessions, labels more than 5 mm off
        accepted went from 35 to 20 trained anew with them, and from 6 to 5 fine-tuned.

    Returns
    -------
    (segmenter, rounds) : the last round's segmenter and a report per round.

    Raises
    ------
    SessionError
        when a round has no frame good enough to learn from.
    """
    import time

    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    reports: list[RoundReport] = []
    current = segmenter
    for k in range(settings.rounds):
        t0 = time.perf_counter()
        out = work / f"round{k}.parquet"
        shutil.rmtree(out, ignore_errors=True)
        rep = label_sessions(sessions, out, label_settings, segmenter=current, progress=progress, run=run)
        samples = pseudo_masks(out, current, settings, sessions)
        if not samples:
            raise SessionError(f"{out}: round {k} accepted no frame good enough to learn from "
                               f"(IoU ≥ {settings.min_iou} in both views): give some masks to start from")
        start = current if isinstance(current, NetworkSegmenter) else None
        train = settings.train if start is None else dataclasses.replace(settings.tune, network=start.settings)
        model, report = train_segmenter([*samples, *masks], train, seed + k, start=start)
        reports.append(RoundReport(out, rep.accepted, rep.frames, len(samples), len(masks), start is not None,
                                   report.holdout_iou, time.perf_counter() - t0))
        current = model
    assert isinstance(current, NetworkSegmenter)
    return current, reports
