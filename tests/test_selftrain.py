"""Self-training: pseudo-masks from a session's own good labels, and the round that trains on them.

Ground truth is the raw synthetic session's full-finger masks (OpenCV polygon fill,
:func:`autolabel.synth.make_raw_session`), which the pipeline never sees. The network and
its step count are tiny; ``benchmarks/bench_raw.py`` measures what a round buys.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from autolabel import synth
from autolabel.cli import main
from autolabel.conventions import VIEWS
from autolabel.datasets import load
from autolabel.errors import SessionError, SettingsError
from autolabel.label import label_sessions
from autolabel.segment import (
    NetworkSegmenter,
    NetworkSettings,
    TrainSettings,
    load_segmenter,
    mask_iou,
    train_segmenter,
)
from autolabel.selftrain import SelfTrainSettings, pseudo_masks, self_train

pytestmark = pytest.mark.slow

TINY = TrainSettings(network=NetworkSettings(32, (4, 8)), steps=3, batch=4, holdout=0.25, holdout_run=2)
SCENE = dataclasses.replace(synth.SCENES["flat"], leading_empty=2, leave_frames=0, dwell_frames=0)


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    root = tmp_path_factory.mktemp("selftrain")
    truth = synth.make_raw_session(root / "s", "right", "index", "tap", 12, SCENE, seed=3, view_size=128)
    out = root / "round.parquet"
    label_sessions([truth.path], out)
    return truth, out


def test_pseudo_masks_are_the_finger(labelled):
    """Pseudo-masks come from accepted frames only, keep both views together, and match the true finger."""
    truth, out = labelled
    d = load(out)
    samples = pseudo_masks(out)
    assert samples, "a clean flat session gives good frames"
    taken = {s.stem for s in samples}
    accepted = set(d["frame"][d["accepted"].astype(bool)])
    assert taken <= accepted
    assert not any(truth.no_finger[truth.stems.index(s)] for s in taken)
    for stem in taken:
        assert sorted(s.view for s in samples if s.stem == stem) == sorted(VIEWS)
    ious = [mask_iou(s.mask, truth.full_mask[truth.stems.index(s.stem), VIEWS.index(s.view)]) for s in samples]
    assert np.median(ious) >= 0.85, ious
    # A stricter silhouette agreement takes fewer frames; an impossible one takes none.
    assert len(pseudo_masks(out, settings=SelfTrainSettings(min_iou=0.9))) <= len(samples)
    assert pseudo_masks(out, settings=SelfTrainSettings(min_iou=1.0)) == []


def test_self_train_round(labelled, tmp_path):
    """A round labels, takes the good frames and trains; one that finds none says so and names its dataset."""
    truth, _ = labelled
    model, rounds = self_train([truth.path], tmp_path / "work", settings=SelfTrainSettings(train=TINY))
    assert isinstance(model, NetworkSegmenter) and len(rounds) == 1
    r = rounds[0]
    assert r.dataset == tmp_path / "work" / "round0.parquet" and r.dataset.exists()
    assert 0 < r.accepted <= r.frames == len(truth.stems) and not r.fine_tuned and r.masks == 0
    assert r.samples == len(pseudo_masks(r.dataset))
    with pytest.raises(SessionError, match="round0.parquet"):
        self_train([truth.path], tmp_path / "none", settings=SelfTrainSettings(min_iou=1.0, train=TINY))


def test_a_round_from_a_model_fine_tunes_it_beside_the_true_masks(labelled, tmp_path):
    truth, out = labelled
    masks = pseudo_masks(out)  # stand-ins for true masks: the round must count and train on them
    # Trained long enough that its masks give labels to learn from (at 40 steps, on 20 pseudo-masks,
    # the views' tips did not meet on any frame).
    small = TrainSettings(network=NetworkSettings(64, (8, 16)), steps=60, batch=8, warmup_steps=5, holdout=0)
    start, _ = train_segmenter(masks, small, seed=0)
    tune = dataclasses.replace(SelfTrainSettings().tune, steps=2, batch=4)
    model, rounds = self_train([truth.path], tmp_path / "work", start, SelfTrainSettings(tune=tune), masks=masks)
    r = rounds[0]
    assert r.fine_tuned and r.masks == len(masks) and r.samples > 0
    assert model.settings == start.settings  # the start's architecture, not tune.network's
    assert model.training["fine_tuned_from"] == start.training
    assert model.training["n_masks"] + model.training["n_holdout_masks"] == r.samples + r.masks
    assert model.training["settings"]["steps"] == 2


def test_self_train_command(labelled, tmp_path, capsys):
    truth, _ = labelled
    model = tmp_path / "model.npz"
    masked = synth.make_session(tmp_path / "masked", "right", "index", "tap", 4, rgb=True, seed=0)
    argv = ["segment", "self-train", str(truth.path), "--out", str(model), "--steps", "2", "--quiet",
            "--masks", str(masked.path), "--max-masks", "6", "--group-norm", "4"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert model.exists() and "round 0:" in out and "trained on" in out and "pseudo-masks and 6 true masks" in out
    assert load_segmenter(model).settings.group_norm == 4
    assert (tmp_path / "model-rounds" / "round0.parquet").exists()
    assert main(argv) == 1 and "exists already" in capsys.readouterr().err  # no silent overwrite
    with pytest.raises(SettingsError, match="min_iou"):
        SelfTrainSettings(min_iou=1.5)
