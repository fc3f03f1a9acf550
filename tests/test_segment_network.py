"""The learned segmenter: the U-Net's segmenter, its model file, augmentation and training.

Ground truth is the synthetic session's masks, drawn by OpenCV polygon fill
(:func:`autolabel.synth.make_session`); the network never sees the held-out ones. Networks
and step counts are tiny so that each test takes seconds; ``benchmarks/bench_segmenter.py``
measures real figures.
"""

from __future__ import annotations

import dataclasses
import json
import zipfile

import cv2
import equinox as eqx
import jax
import numpy as np
import pytest

from autolabel import synth
from autolabel.errors import ModelError, SessionError, SettingsError
from autolabel.io import read_mask, write_png
from autolabel.segment import (
    MODEL_FORMAT,
    AugmentSettings,
    NetworkSegmenter,
    NetworkSettings,
    Sample,
    Segmenter,
    TrainSettings,
    UNet,
    augment,
    hysteresis_mask,
    load_samples,
    load_segmenter,
    mask_iou,
    read_model_header,
    refine_boundary,
    run_segmenter,
    save_segmenter,
    train_segmenter,
    write_session_masks,
)
from autolabel.segment._train import _screen_content, holdout_split
from autolabel.settings import from_dict, to_dict

N_FRAMES = 16
#: Big enough to learn the synthetic finger in 40 steps (~10 s on 2 cores), small enough to be quick.
SMALL = TrainSettings(network=NetworkSettings(64, (8, 16)), steps=40, batch=8, learning_rate=1e-2, warmup_steps=5,
                      holdout=0.25, holdout_run=4)
#: Only for properties that hold after any number of steps (determinism).
TINY = dataclasses.replace(SMALL, network=NetworkSettings(32, (4, 8)), steps=3, batch=4)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("segnet")
    return synth.make_session(root / "s", "right", "index", "tap", N_FRAMES, rgb=True, seed=0)


@pytest.fixture(scope="module")
def samples(session):
    return load_samples([session.path])


@pytest.fixture(scope="module")
def trained(samples):
    return train_segmenter(samples, SMALL, seed=0)


def _untrained(size=32, channels=(4, 8), views=("rear", "top"), batch=4, group_norm=0) -> NetworkSegmenter:
    net = UNet(3 + len(views), channels, group_norm, key=jax.random.PRNGKey(1))
    return NetworkSegmenter(net, NetworkSettings(size, channels, group_norm), views, batch=batch)


def _weights(model: NetworkSegmenter) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree.leaves(model.net)]


# ----------------------------------------------------------------------------- the segmenter


def test_segmenter_masks_have_the_views_shape_and_ignore_batch_padding():
    seg = _untrained(batch=4)
    rng = np.random.default_rng(0)
    views = rng.integers(0, 256, (5, 40, 56, 3), dtype=np.uint8)       # 5 = one batch of 4 + 1 padded
    assert isinstance(seg, Segmenter)
    masks = run_segmenter(seg, views, "top")
    assert masks.shape == (5, 40, 56) and masks.dtype == bool
    prob = seg.probabilities(views, "top")
    assert prob.shape == (5, 40, 56) and prob.dtype == np.float32
    assert 0 <= prob.min() and prob.max() <= 1
    expected = [refine_boundary(im, hysteresis_mask(p, seg.grow_above), seg.refine_px)
                for im, p in zip(views, prob, strict=True)]
    np.testing.assert_array_equal(seg(views, "top"), expected)
    # Each frame's answer is its own: alone, or in a batch padded with zeros, the same.
    np.testing.assert_allclose(seg.probabilities(views[4:5], "top")[0], prob[4], atol=1e-6)
    np.testing.assert_allclose(seg.probabilities(views[:1], "top")[0], prob[0], atol=1e-6)
    # The view channel matters: the same images read as the other view give other numbers.
    assert not np.allclose(seg.probabilities(views, "rear"), prob)


def test_hysteresis_keeps_weak_pixels_only_where_they_touch_strong_ones():
    # A strong blob, a weak ramp on from it (a fingertip the network doubts), and a weak island apart.
    prob = np.zeros((20, 30), np.float32)
    prob[5:10, 2:8] = 0.9
    prob[5:10, 8:14] = np.linspace(0.45, 0.15, 6)
    prob[14:18, 20:26] = 0.4
    grown = hysteresis_mask(prob, 0.2)
    expected = np.zeros_like(grown)
    expected[5:10, 2:13] = True                     # the ramp down to 0.21; its last column (0.15) stays out
    np.testing.assert_array_equal(grown, expected)
    np.testing.assert_array_equal(hysteresis_mask(prob, 0.5), prob > 0.5)
    assert not hysteresis_mask(np.full((4, 4), 0.4, np.float32), 0.1).any()     # nothing strong to grow from


def test_segmenter_grows_its_masks_by_hysteresis():
    # A known probability map in place of the network's: a strong finger whose tip the network doubts.
    prob = np.zeros((3, 40, 56), np.float32)
    prob[:, 10:30, 5:25] = 0.9
    prob[:, 15:25, 25:35] = 0.35

    class Doubting(NetworkSegmenter):
        def probabilities(self, views, view):
            return prob[: len(views)]

    base = _untrained(batch=4)
    views = np.zeros((3, 40, 56, 3), np.uint8)
    grown = Doubting(base.net, base.settings, base.views, refine_px=0, grow_above=0.3)(views, "rear")
    plain = Doubting(base.net, base.settings, base.views, refine_px=0, grow_above=0.5)(views, "rear")
    np.testing.assert_array_equal(plain, prob > 0.5)
    np.testing.assert_array_equal(grown, prob > 0.3)
    assert NetworkSegmenter.grow_above == 0.3


def test_unknown_view_is_a_model_error():
    seg = _untrained(views=("rear",))
    with pytest.raises(ModelError, match="'top'"):
        seg(np.zeros((1, 32, 32, 3), np.uint8), "top")


def test_network_settings_are_checked():
    with pytest.raises(SettingsError, match="multiple of 4"):
        NetworkSettings(30, (4, 8, 16))
    with pytest.raises(SettingsError, match="channels"):
        NetworkSettings(32, (4,))
    with pytest.raises(SettingsError, match="group_norm"):
        NetworkSettings(32, (4, 6), group_norm=4)


def test_group_norm_makes_the_logits_blind_to_a_convolution_s_scale():
    # Normalised after each convolution, the network's output does not change when one convolution's
    # weights and bias are scaled (up to GroupNorm's eps); without the normalisation it does.
    x = jax.random.uniform(jax.random.PRNGKey(2), (5, 32, 32))
    for group_norm, changes in ((4, False), (0, True)):
        net = UNet(5, (4, 8), group_norm, key=jax.random.PRNGKey(1))
        scaled = eqx.tree_at(lambda n: (n.down[0].first.weight, n.down[0].first.bias), net,
                             (3.0 * net.down[0].first.weight, 3.0 * net.down[0].first.bias + 0.5))
        a, b = np.asarray(net(x)), np.asarray(scaled(x))
        assert np.abs(a).max() > 0.1
        if changes:
            assert np.abs(a - b).max() > 1e-2
        else:
            np.testing.assert_allclose(a, b, atol=1e-3)


# ----------------------------------------------------------------------------- model files


def test_save_load_round_trip_gives_identical_predictions(trained, samples, tmp_path):
    model, report = trained
    path = save_segmenter(model, tmp_path / "seg.npz")
    loaded = load_segmenter(path)
    images = np.stack([s.image for s in samples[:6] if s.view == "rear"])
    np.testing.assert_array_equal(loaded.probabilities(images, "rear"), model.probabilities(images, "rear"))
    for a, b in zip(_weights(loaded), _weights(model), strict=True):
        np.testing.assert_array_equal(a, b)
    header = read_model_header(path)
    assert header["format"] == MODEL_FORMAT
    assert header["architecture"] == {"input_size": 64, "channels": [8, 16], "group_norm": 0}
    assert header["views"] == ["rear", "top"]
    assert header["training"]["n_masks"] == report.n_train and header["training"]["seed"] == 0
    assert from_dict(TrainSettings, header["training"]["settings"]) == SMALL
    assert header["training"]["holdout_iou"] == pytest.approx(report.holdout_iou)
    assert len(header["weights"]["sha256"]) == 64
    assert header["weights"]["parameters"] == sum(w.size for w in _weights(model))
    # Plain NumPy reads it without pickle.
    with np.load(path, allow_pickle=False) as z:
        assert json.loads(str(z["header"]))["format"] == MODEL_FORMAT


def _rewrite(src, dst, header_edit=None, weights_edit=None):
    with np.load(src, allow_pickle=False) as z:
        members = {k: z[k] for k in z.files}
    header = json.loads(str(members["header"]))
    if header_edit:
        header_edit(header)
    if weights_edit:
        weights_edit(members)
    members["header"] = np.array(json.dumps(header))
    np.savez(dst, **members)
    return dst


def _bump_weight(members):
    name = next(k for k in members if k.startswith("weights/"))
    members[name] = members[name] + 1e-3


def _drop_weight(members):
    del members[next(k for k in members if k.startswith("weights/"))]


@pytest.mark.parametrize("case, message", [
    ("missing", "not found"),
    ("text", "not a readable segmenter model file"),
    ("png", "not a readable segmenter model file"),
    ("truncated", "not a readable segmenter model file"),
    ("no header", "no 'header'"),
    ("other version", "another version of the segmenter model format"),
    ("other format", "not a segmenter model format"),
    ("bad architecture", "architecture"),
    ("edited weights", "SHA-256"),
    ("missing weight", "missing"),
    ("misshapen weights", "has shape"),
])
def test_bad_model_files_are_named_errors(case, message, tmp_path):
    good = save_segmenter(_untrained(), tmp_path / "good.npz")
    path = tmp_path / f"{case.replace(' ', '_')}.npz"
    if case == "text":
        path.write_text("these are not weights\n")
    elif case == "png":
        write_png(path, np.zeros((8, 8), bool))
    elif case == "truncated":
        data = good.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif case == "no header":
        np.savez(path, x=np.zeros(3))
    elif case == "other version":
        _rewrite(good, path, lambda h: h.update(format="autolabel.segmenter/2"))
    elif case == "other format":
        _rewrite(good, path, lambda h: h.update(format="autolabel.rig/2"))
    elif case == "bad architecture":
        _rewrite(good, path, lambda h: h["architecture"].update(depth=3))
    elif case == "edited weights":
        _rewrite(good, path, weights_edit=_bump_weight)
    elif case == "missing weight":
        _rewrite(good, path, weights_edit=_drop_weight)
    elif case == "misshapen weights":
        _rewrite(good, path, lambda h: h["architecture"].update(channels=[4, 12]))
    with pytest.raises(ModelError, match=message) as info:
        load_segmenter(path)
    assert str(path) in str(info.value)


def test_a_model_file_from_before_group_norm_loads_without_it(tmp_path):
    plain = _untrained(group_norm=0)
    path = _rewrite(save_segmenter(plain, tmp_path / "new.npz"), tmp_path / "old.npz",
                    lambda h: h["architecture"].pop("group_norm"))
    loaded = load_segmenter(path)
    assert loaded.settings.group_norm == 0
    images = np.random.default_rng(0).integers(0, 256, (2, 40, 40, 3), dtype=np.uint8)
    np.testing.assert_array_equal(loaded.probabilities(images, "top"), plain.probabilities(images, "top"))
    # A normalised network's file whose header lost the setting: its weights no longer match the hash.
    path = _rewrite(save_segmenter(_untrained(group_norm=4), tmp_path / "gn.npz"), tmp_path / "gn_old.npz",
                    lambda h: h["architecture"].pop("group_norm"))
    with pytest.raises(ModelError, match="SHA-256"):
        load_segmenter(path)
    normed = _untrained(group_norm=4)
    loaded = load_segmenter(save_segmenter(normed, tmp_path / "gn2.npz"))
    assert loaded.settings.group_norm == 4
    np.testing.assert_array_equal(loaded.probabilities(images, "top"), normed.probabilities(images, "top"))


def test_a_truncated_file_is_refused_at_any_length(tmp_path):
    data = save_segmenter(_untrained(), tmp_path / "good.npz").read_bytes()
    path = tmp_path / "cut.npz"
    for cut in (0, 100, len(data) - 200, len(data) - 1):
        path.write_bytes(data[:cut])
        with pytest.raises(ModelError, match=str(path)):
            load_segmenter(path)
    assert zipfile.is_zipfile(tmp_path / "good.npz")


# ----------------------------------------------------------------------------- augmentation


def _blobs(size=96, seed=0):
    """Draw bright blobs on a dark ground: an image whose mask is its own thresholded red channel."""
    rng = np.random.default_rng(seed)
    image = np.full((size, size, 3), 30, np.uint8)
    for _ in range(4):
        centre = tuple(int(c) for c in rng.integers(10, size - 10, 2))
        axes = tuple(int(a) for a in rng.integers(4, 16, 2))
        cv2.ellipse(image, centre, axes, float(rng.uniform(0, 180)), 0, 360, (230, 200, 170), -1)
    image[:, : size // 6] = (230, 200, 170)      # one blob touches the border, as a finger does
    return image, image[..., 0] > 127


def test_geometric_augmentation_moves_image_and_mask_together():
    image, mask = _blobs()
    settings = dataclasses.replace(AugmentSettings.off(), flip=0.5, shift=0.15, scale=0.3, rotate_deg=30)
    plain = cv2.resize(mask.astype(np.float32), (64, 64), interpolation=cv2.INTER_AREA) > 0.5
    moved = []
    for seed in range(8):
        out, target = augment(image, mask, 64, settings, np.random.default_rng(seed))
        assert out.shape == (64, 64, 3) and out.dtype == np.uint8
        assert target.shape == (64, 64) and target.dtype == np.float32
        assert mask_iou(out[..., 0] > 127, target > 0.5) > 0.95
        moved.append(mask_iou(target > 0.5, plain))
    assert min(moved) < 0.8  # the transforms did move things (else the check above is empty)


def test_full_augmentation_is_seeded_and_keeps_the_finger_where_the_mask_is(samples):
    sample = next(s for s in samples if s.mask.sum() > 500)
    a = augment(sample.image, sample.mask, 64, AugmentSettings(), np.random.default_rng(3))
    b = augment(sample.image, sample.mask, 64, AugmentSettings(), np.random.default_rng(3))
    c = augment(sample.image, sample.mask, 64, AugmentSettings(), np.random.default_rng(4))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])
    # Screen content goes behind the finger only: pixels of the mask are untouched.
    img = sample.image.astype(np.float32)
    pasted = _screen_content(img, sample.mask, 6, np.random.default_rng(0))
    np.testing.assert_array_equal(pasted[sample.mask], img[sample.mask])
    assert np.any(pasted[~sample.mask] != img[~sample.mask])


# ----------------------------------------------------------------------------- training


def test_train_settings_round_trip_and_are_checked():
    s = dataclasses.replace(SMALL, augment=dataclasses.replace(AugmentSettings(), jpeg_quality=(50, 90)))
    assert from_dict(TrainSettings, to_dict(s)) == s
    assert from_dict(TrainSettings, json.loads(json.dumps(to_dict(s)))) == s
    with pytest.raises(SettingsError, match="steps"):
        TrainSettings(steps=0)
    with pytest.raises(SettingsError, match="jpeg_quality"):
        AugmentSettings(jpeg_quality=(90, 50))
    with pytest.raises(SettingsError, match="rotate"):
        from_dict(TrainSettings, {"augment": {"rotate": 3}})


def test_training_is_deterministic(samples):
    a, ra = train_segmenter(samples, TINY, seed=5)
    b, rb = train_segmenter(samples, TINY, seed=5)
    c, _ = train_segmenter(samples, TINY, seed=6)
    for x, y in zip(_weights(a), _weights(b), strict=True):
        np.testing.assert_array_equal(x, y)
    assert ra.losses == rb.losses and len(ra.losses) == TINY.steps
    assert any(not np.array_equal(x, y) for x, y in zip(_weights(a), _weights(c), strict=True))


def test_the_initial_logits_follow_the_input(samples):
    # He-normal convolutions keep the signal through the U-Net's depth; with equinox's
    # default init the logits varied by ~0.001 and training on plain raw views stalled
    # at the prior (held-out IoU 0.00 after 600 steps, 0.94 after 100 with this init).
    from autolabel.segment._network import PRIOR_LOGIT, forward, resize_views

    net = UNet(5, NetworkSettings().channels, key=jax.random.PRNGKey(0))
    images = resize_views(np.stack([s.image for s in samples[:4]]), NetworkSettings().input_size)
    logits = np.asarray(forward(net, images, np.tile(np.float32([[1, 0]]), (4, 1))))
    assert logits.std() > 0.02
    assert np.median(logits) == pytest.approx(PRIOR_LOGIT, abs=1.0)


def test_training_beats_trivial_predictors_on_held_out_frames(trained, samples):
    model, report = trained
    train, hold = holdout_split(samples, SMALL.holdout, SMALL.holdout_run)
    assert report.n_train == len(train) and report.n_holdout == len(hold) > 0
    assert set(report.holdout_iou_by_view) == {"rear", "top"}
    # The trivial answers: no finger anywhere (IoU 0 on every frame with a finger), or all finger.
    truth = [samples[i].mask for i in hold]
    assert all(m.any() for m in truth)
    everything = np.mean([mask_iou(np.ones_like(m), m) for m in truth])
    assert everything < 0.15
    # Measured 0.87 (40 steps); a wrong loss, misaligned targets or a broken pipeline stay near 0.
    assert report.holdout_iou > 0.6, report
    again = np.mean([mask_iou(model(samples[i].image[None], samples[i].view)[0], samples[i].mask) for i in hold])
    assert again == pytest.approx(report.holdout_iou)
    assert report.losses[-1] < 0.6 * report.losses[0]


def test_holdout_iou_leaves_empty_masks_out_and_counts_them(samples):
    # Empty the masks of two held-out frames: as a pair of empty masks their IoU would be 1.
    _, hold = holdout_split(samples, TINY.holdout, TINY.holdout_run)
    emptied = {samples[i].stem for i in hold[:1]} | {samples[i].stem for i in hold[-1:]}
    data = [dataclasses.replace(s, mask=np.zeros_like(s.mask)) if s.stem in emptied else s for s in samples]
    model, report = train_segmenter(data, TINY, seed=0)
    empty = [i for i in hold if not data[i].mask.any()]
    finger = [i for i in hold if data[i].mask.any()]
    assert report.holdout_empty == len(empty) == 4 and len(finger) > 0
    masks = {i: model(data[i].image[None], data[i].view)[0] for i in hold}
    assert report.holdout_iou == pytest.approx(np.mean([mask_iou(masks[i], data[i].mask) for i in finger]))
    assert report.holdout_empty_marked == sum(bool(masks[i].any()) for i in empty)
    assert model.training["holdout_empty"] == 4


def test_fine_tuning_starts_from_the_given_model(trained, samples, tmp_path):
    model, report = trained
    tune = dataclasses.replace(SMALL, steps=3, learning_rate=1e-3, warmup_steps=1)
    tuned, tuned_report = train_segmenter(samples, tune, seed=1, start=model)
    fresh, fresh_report = train_segmenter(samples, tune, seed=1)
    # It segments as the model it started from did.
    options = dict(batch=2, refine_px=0, grow_above=0.5)
    kept, _ = train_segmenter(samples, dataclasses.replace(tune, steps=1), seed=1,
                              start=dataclasses.replace(model, **options))
    assert {k: getattr(kept, k) for k in options} == options
    assert (fresh.refine_px, fresh.grow_above) == (NetworkSegmenter.refine_px, NetworkSegmenter.grow_above)
    # Its first loss is about where the given model's training ended, far below a fresh start's.
    assert tuned_report.losses[0] < 0.7 * fresh_report.losses[0]
    assert tuned_report.holdout_iou > 0.6 > fresh_report.holdout_iou
    assert tuned.training["fine_tuned_from"]["seed"] == model.training["seed"] == 0
    assert fresh.training["fine_tuned_from"] is None
    save_segmenter(tuned, tmp_path / "tuned.npz")
    assert load_segmenter(tmp_path / "tuned.npz").training["fine_tuned_from"] == tuned.training["fine_tuned_from"]
    with pytest.raises(ModelError, match="fine-tune"):
        train_segmenter(samples, dataclasses.replace(tune, network=NetworkSettings(64, (4, 8))), start=model)


def test_holdout_keeps_a_frames_views_together_in_contiguous_runs(samples):
    train, hold = holdout_split(samples, 0.25, 4)
    held = sorted({samples[i].stem for i in hold})
    assert len(held) == 4 and len(hold) == 8                        # 25 % of 16 frames, both views
    assert [int(s) for s in held] == list(range(int(held[0]), int(held[0]) + 4))
    assert not {samples[i].stem for i in train} & set(held)
    assert len(train) + len(hold) == len(samples)
    none, empty = holdout_split(samples, 0.0, 4)
    assert len(none) == len(samples) and len(empty) == 0


# ----------------------------------------------------------------------------- session folders


def test_load_samples_reads_masked_frames_and_spreads_max_masks(session, tmp_path):
    all_ = load_samples([session.path])
    assert len(all_) == 2 * N_FRAMES
    s = all_[0]
    assert s.image.shape == (256, 256, 3) and s.image.dtype == np.uint8 and s.mask.dtype == bool
    np.testing.assert_array_equal(s.mask, read_mask(session.path / "masks" / s.view / f"{s.stem}.png"))
    some = load_samples([session.path], max_masks=5)
    assert len(some) == 5
    assert some[0].stem == all_[0].stem and some[-1].stem == all_[-1].stem  # spread, not the first five
    with pytest.raises(SessionError, match="no masks"):
        load_samples([session.path / "views"])
    bad = tmp_path / "bad"
    (bad / "views" / "rear").mkdir(parents=True)
    write_png(bad / "masks" / "rear" / "000007.png", np.ones((8, 8), bool))
    with pytest.raises(SessionError, match="000007"):
        load_samples([bad], views=("rear",))


def test_write_session_masks_writes_every_frame_and_refuses_to_overwrite(session, tmp_path):
    target = tmp_path / "bare"
    for v in ("rear", "top"):
        (target / "views" / v).mkdir(parents=True)
        for stem in session.stems[:3]:
            name = f"views/{v}/{stem}.png"
            (target / name).write_bytes((session.path / name).read_bytes())

    def half(views, view):
        masks = np.zeros(views.shape[:3], bool)
        masks[:, :, : views.shape[2] // 2] = view == "rear"
        return masks

    assert write_session_masks(half, target) == {"rear": 3, "top": 3}
    for v in ("rear", "top"):
        for stem in session.stems[:3]:
            mask = read_mask(target / "masks" / v / f"{stem}.png")
            assert mask.shape == (256, 256) and mask[:, :128].all() == (v == "rear") and not mask[:, 128:].any()
    with pytest.raises(SessionError, match="--force"):
        write_session_masks(lambda views, view: ~half(views, view), target)
    write_session_masks(lambda views, view: ~half(views, view), target, force=True)
    assert read_mask(target / "masks" / "top" / f"{session.stems[0]}.png").all()
    # A model that lacks a view is refused before anything is written.
    with pytest.raises(ModelError, match="'top'"):
        write_session_masks(_untrained(views=("rear",)), target, force=True)


def test_training_accepts_samples_of_one_view():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (48, 48, 3), dtype=np.uint8)
    mask = np.zeros((48, 48), bool)
    mask[10:30, 20:28] = True
    samples = [Sample(image, mask, "top", "x", f"{i:03d}") for i in range(3)]
    model, report = train_segmenter(samples, dataclasses.replace(TINY, holdout=0.0), seed=0)
    assert model.views == ("top",) and report.n_holdout == 0 and np.isnan(report.holdout_iou)
    assert model(image[None], "top").shape == (1, 48, 48)
