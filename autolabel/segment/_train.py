"""Training the U-Net segmenter on a few hundred masks: samples, augmentation, loss, Adam.

:func:`load_samples` reads ``(image, mask, view)`` triples from session folders that have
masks for some or all frames; :func:`train_segmenter` holds out contiguous runs of frames
for a validation IoU, trains on the rest with Adam (optax) on augmented batches and
returns a :class:`~autolabel.segment.NetworkSegmenter` and a :class:`TrainReport`.

Augmentation (:func:`augment`, NumPy/OpenCV, seeded) imitates what differs between a
few annotated frames and the rest of a capture: app content on the screen behind the finger
(colourful rectangles and gradients pasted where the mask is 0), other skin tones,
lighting and white balance, defocus, sensor noise, video compression, and small changes
of the hand's place and size. Everything is deterministic: the same samples, settings and
seed give bit-identical weights.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float, UInt8

from ..cache import enable_compilation_cache
from ..conventions import VIEWS
from ..errors import MaskError, ModelError, SessionError, SettingsError
from ..io import list_images, read_rgb
from ..settings import to_dict
from ._masks import load_masks
from ._network import NetworkSegmenter, NetworkSettings, UNet, forward

__all__ = [
    "AugmentSettings", "Sample", "TrainReport", "TrainSettings", "augment", "holdout_split", "load_samples",
    "mask_iou", "segmentation_loss", "train_segmenter",
]

#: Skin tones (sRGB) the finger is re-toned toward: very light to very dark (after the
#: Fitzpatrick / Monk scales' swatches), so a model trained on one person sees them all.
SKIN_TONES = np.array([
    [246, 221, 200], [234, 192, 160], [224, 172, 140], [198, 134, 96], [160, 104, 70], [115, 72, 48], [74, 48, 34],
], np.float32)


@dataclass(frozen=True)
class AugmentSettings:
    """How strongly :func:`augment` varies a training sample; 0 switches a step off.

    Attributes
    ----------
    flip : probability of a left–right flip (a left hand looks much like a mirrored right one).
    shift : largest shift, as a fraction of the image side.
    scale : largest zoom in or out, relative (log-uniform in ``[1/(1+s), 1+s]``).
    rotate_deg : largest rotation.
    brightness : gain drawn in ``[1 - b, 1 + b]``.
    contrast : contrast about the mean grey drawn in ``[1 - c, 1 + c]``.
    saturation : saturation gain drawn in ``[1 - s, 1 + s]``.
    hue_deg : largest shift of the whole image's hue (white balance).
    skin_tone : probability of re-toning the finger toward one of :data:`SKIN_TONES`.
    blur_px : largest Gaussian blur sigma (px of the view), applied to a third of the samples.
    noise : largest sensor-noise sigma, grey levels.
    jpeg : probability of JPEG re-compression, at a quality drawn in ``jpeg_quality``.
    jpeg_quality : ``(lowest, highest)`` JPEG quality.
    screen : probability of pasting screen content where the mask is 0.
    screen_shapes : at most this many rectangles or gradients pasted.
    """

    flip: float = 0.5
    shift: float = 0.08
    scale: float = 0.15
    rotate_deg: float = 15.0
    brightness: float = 0.25
    contrast: float = 0.25
    saturation: float = 0.3
    hue_deg: float = 8.0
    skin_tone: float = 0.5
    blur_px: float = 1.2
    noise: float = 6.0
    jpeg: float = 0.5
    jpeg_quality: tuple[int, ...] = (30, 95)  # not tuple[int, int]: from_dict mis-reads fixed-length tuples
    screen: float = 0.6
    screen_shapes: int = 6

    def __post_init__(self):
        for name in ("flip", "skin_tone", "jpeg", "screen"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise SettingsError(f"AugmentSettings.{name}: a probability in [0, 1], got {getattr(self, name)}")
        if len(self.jpeg_quality) != 2 or not 1 <= self.jpeg_quality[0] <= self.jpeg_quality[1] <= 100:
            raise SettingsError(f"AugmentSettings.jpeg_quality: need 1 <= lowest <= highest <= 100, got "
                                f"{self.jpeg_quality}")

    @classmethod
    def off(cls) -> AugmentSettings:
        """No augmentation at all (each sample only resized)."""
        return cls(flip=0, shift=0, scale=0, rotate_deg=0, brightness=0, contrast=0, saturation=0, hue_deg=0,
                   skin_tone=0, blur_px=0, noise=0, jpeg=0, screen=0)


@dataclass(frozen=True)
class TrainSettings:
    """Everything that decides a trained segmenter (stored in its model file).

    Attributes
    ----------
    network : the architecture.
    augment : the augmentation.
    steps : optimiser steps.
    batch : samples per step.
    learning_rate : Adam's peak rate; it warms up linearly over ``warmup_steps`` (Adam's
        first moments are noisy) and decays to 5 % on a cosine, so that a short run settles.
    warmup_steps : see ``learning_rate``.
    clip_norm : largest global gradient norm (a batch of unlucky augmentations cannot
        throw the weights far).
    dice_weight : weight of the soft-Dice term beside the per-pixel cross-entropy
        (:func:`segmentation_loss`).
    holdout : fraction of frames held out for the validation IoU (0: none).
    holdout_run : frames held out in one contiguous run: neighbouring frames are near
        copies, and holding out single frames would measure recall of the training set.
    """

    network: NetworkSettings = NetworkSettings()
    augment: AugmentSettings = AugmentSettings()
    steps: int = 600
    batch: int = 16
    learning_rate: float = 1e-2
    warmup_steps: int = 30
    clip_norm: float = 1.0
    dice_weight: float = 1.0
    holdout: float = 0.15
    holdout_run: int = 8

    def __post_init__(self):
        for name in ("steps", "batch", "holdout_run"):
            if getattr(self, name) < 1:
                raise SettingsError(f"TrainSettings.{name}: must be at least 1, got {getattr(self, name)}")
        if not 0.0 <= self.holdout < 1.0:
            raise SettingsError(f"TrainSettings.holdout: a fraction in [0, 1), got {self.holdout}")
        if not self.learning_rate > 0:
            raise SettingsError(f"TrainSettings.learning_rate: must be positive, got {self.learning_rate}")


@dataclass(frozen=True, eq=False)
class Sample:
    """One training example.

    Attributes
    ----------
    image : ``(H, W, 3)`` ``uint8`` RGB view image.
    mask : ``(H, W)`` bool, finger.
    view : its view name.
    session, stem : where it comes from (the hold-out split keeps a frame's views together).
    """

    image: np.ndarray = field(repr=False)
    mask: np.ndarray = field(repr=False)
    view: str
    session: str = ""
    stem: str = ""


@dataclass(frozen=True)
class TrainReport:
    """What :func:`train_segmenter` did.

    Attributes
    ----------
    n_train, n_holdout : masks trained on and held out.
    holdout_iou : mean IoU of the trained segmenter's masks against the held-out masks that
        hold a finger; NaN without one. Empty masks are counted apart: a pair of empty masks
        would count 1 and hide how well the fingers are segmented.
    holdout_iou_by_view : the same per view.
    holdout_empty : held-out masks without a finger (no-finger frames, a finger out of view).
    holdout_empty_marked : how many of those the segmenter marked finger pixels in.
    losses : the training loss of every step.
    seconds : wall time of the training loop and the hold-out evaluation.
    """

    n_train: int
    n_holdout: int
    holdout_iou: float
    holdout_iou_by_view: dict[str, float]
    holdout_empty: int
    holdout_empty_marked: int
    losses: tuple[float, ...]
    seconds: float


def load_samples(sessions: Sequence[str | os.PathLike], views: Sequence[str] = VIEWS,
                 max_masks: int | None = None) -> list[Sample]:
    """Read the masked frames of session folders as training samples.

    Parameters
    ----------
    sessions : session folders with ``views/<view>/<stem>.png`` and masks for some or all
        frames (``masks/<view>/<stem>.png`` or ``masks.npz``, :func:`~autolabel.segment.load_masks`).
    views : the views to read.
    max_masks : keep at most this many masks, evenly spaced over all of them in (session,
        frame, view) order (a spread of the capture, not its first minute).

    Returns
    -------
    :class:`Sample` list in that order.

    Raises
    ------
    SessionError, MaskError
        Naming the file: no masks at all, a mask without its view image, a mask whose size
        differs from its view's, two sessions of the same folder name.
    """
    if max_masks is not None and max_masks < 1:
        raise SettingsError(f"max_masks must be at least 1, got {max_masks}")
    names = [Path(p).name for p in sessions]
    if len(set(names)) != len(names):
        raise SessionError(f"two sessions share a folder name (frames are told apart by it): {names}")
    keys, masks, images = [], {}, {}
    for session in map(Path, sessions):
        if not session.is_dir():
            raise SessionError(f"{session}: session folder not found")
        for v in views:
            files = list_images(session / "views" / v)
            for stem, mask in load_masks(session, v).items():
                if stem not in files:
                    raise SessionError(f"{session}: mask {v}/{stem} has no view image in {session / 'views' / v}")
                keys.append((str(session), stem, v))
                masks[keys[-1]], images[keys[-1]] = mask, files[stem]
    if not keys:
        raise SessionError(f"no masks to train on in {', '.join(map(str, sessions))} (masks/<view>/<stem>.png)")
    keys.sort()
    if max_masks is not None and max_masks < len(keys):
        keys = [keys[i] for i in np.unique(np.linspace(0, len(keys) - 1, max_masks).round().astype(int))]
    out = []
    for key in keys:
        image = read_rgb(images[key])
        if image.shape[:2] != masks[key].shape:
            raise MaskError(f"{key[0]}: mask {key[2]}/{key[1]} is {masks[key].shape[1]}×{masks[key].shape[0]}, "
                            f"its view image {images[key]} is {image.shape[1]}×{image.shape[0]} (w×h)")
        out.append(Sample(image, masks[key], key[2], Path(key[0]).name, key[1]))
    return out


def holdout_split(samples: Sequence[Sample], fraction: float, run: int) -> tuple[np.ndarray, np.ndarray]:
    """Split samples into training and held-out ones (indices).

    Frames (a session's stem, all its views) are held out in contiguous runs of about
    ``run`` frames, spaced evenly over the frames in order, until ``fraction`` of them is
    held out (at least one frame and one run when ``fraction > 0``, at least one frame left
    for training).

    Returns
    -------
    ``(train, holdout)`` sorted ``int`` index arrays into ``samples``.
    """
    frames = sorted({(s.session, s.stem) for s in samples})
    held: set[tuple[str, str]] = set()
    if fraction > 0 and len(frames) > 1:
        n_hold = min(len(frames) - 1, max(1, round(fraction * len(frames))))
        n_runs = math.ceil(n_hold / run)
        length = math.ceil(n_hold / n_runs)
        for k in range(n_runs):
            start = min(len(frames) - length, max(0, round((k + 0.5) * len(frames) / n_runs - length / 2)))
            held.update(frames[start:start + length])
        held = set(sorted(held)[:n_hold])
    hold = np.array([i for i, s in enumerate(samples) if (s.session, s.stem) in held], int)
    train = np.array([i for i, s in enumerate(samples) if (s.session, s.stem) not in held], int)
    return train, hold


# ----------------------------------------------------------------------------- augmentation


def _screen_content(image: np.ndarray, mask: np.ndarray, n_max: int, rng: np.random.Generator) -> np.ndarray:
    """Paste 1…``n_max`` random rectangles (solid or a linear gradient) where ``mask`` is 0."""
    h, w = mask.shape
    out = image.copy()
    for _ in range(int(rng.integers(1, n_max + 1))):
        rw, rh = (int(f * n) + 1 for f, n in zip(rng.uniform(0.1, 0.5, 2), (w, h), strict=True))
        x0, y0 = int(rng.integers(0, w - rw + 1)), int(rng.integers(0, h - rh + 1))
        a, b = rng.uniform(0, 255, (2, 3)).astype(np.float32)
        if rng.random() < 0.5:
            b = a
        angle = rng.uniform(0, 2 * math.pi)
        yy, xx = np.mgrid[0:rh, 0:rw].astype(np.float32)
        ramp = math.cos(angle) * xx / rw + math.sin(angle) * yy / rh
        ramp = ((ramp - ramp.min()) / max(float(np.ptp(ramp)), 1e-6))[..., None]
        alpha = np.float32(rng.uniform(0.7, 1.0))
        window = out[y0:y0 + rh, x0:x0 + rw]
        blend = (1 - alpha) * window + alpha * (a + (b - a) * ramp)
        out[y0:y0 + rh, x0:x0 + rw] = np.where(mask[y0:y0 + rh, x0:x0 + rw, None], window, blend)
    return out


def _retone(image: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Move the finger's mean colour toward a random skin tone, feathered at the mask's edge."""
    mean = image[mask].mean(axis=0) + 1.0
    tone = SKIN_TONES[rng.integers(len(SKIN_TONES))] * np.float32(rng.uniform(0.8, 1.15))
    gain = np.clip(tone / mean, 0.25, 4.0) ** np.float32(rng.uniform(0.5, 1.0))
    alpha = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 1.0)[..., None]
    return image * (1 + alpha * (gain - 1))


def _colour(image: np.ndarray, s: AugmentSettings, rng: np.random.Generator) -> np.ndarray:
    """Brightness, contrast, saturation and hue jitter of a float RGB image in 0…255."""
    gain, contrast, sat = 1 + rng.uniform(-1, 1, 3) * (s.brightness, s.contrast, s.saturation)
    hue = rng.uniform(-1, 1) * s.hue_deg
    image = image * np.float32(gain)
    image = (image - image.mean()) * np.float32(contrast) + image.mean()
    if sat != 1 or hue != 0:
        hsv = cv2.cvtColor(np.clip(image, 0, 255) / np.float32(255), cv2.COLOR_RGB2HSV)
        hsv[..., 0] = (hsv[..., 0] + np.float32(hue)) % 360
        hsv[..., 1] = np.clip(hsv[..., 1] * np.float32(sat), 0, 1)
        image = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB) * np.float32(255)
    return image


def _affine(size: int, s: AugmentSettings, rng: np.random.Generator) -> np.ndarray:
    """Draw a random ``(2, 3)`` similarity about the image centre (shift, zoom, rotation, flip)."""
    c = (size - 1) / 2
    zoom = math.exp(rng.uniform(-1, 1) * math.log1p(s.scale))
    m = cv2.getRotationMatrix2D((c, c), rng.uniform(-1, 1) * s.rotate_deg, zoom)
    m[:, 2] += rng.uniform(-1, 1, 2) * s.shift * size
    if rng.random() < s.flip:
        m = np.array([[-1, 0, size - 1], [0, 1, 0]], float) @ np.vstack([m, [0, 0, 1]])
    return m


def augment(image: np.ndarray, mask: np.ndarray, size: int, settings: AugmentSettings,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One augmented, resized training sample.

    At the view's resolution, where a camera makes them: screen content where the mask is
    0, a skin re-tone, colour jitter, blur, sensor noise, JPEG. Then both image and mask
    are resized to ``size`` (``cv2.INTER_AREA``, as at inference; the mask becomes the
    fraction of finger per pixel) and warped by the same random similarity (edges
    replicated, so a finger entering at the border stays whole).

    Parameters
    ----------
    image : ``(H, W, 3)`` ``uint8`` RGB.
    mask : ``(H, W)`` bool.
    size : the network's input size.
    settings : the strengths.
    rng : the random generator (the only source of randomness).

    Returns
    -------
    ``(image (size, size, 3) uint8, target (size, size) float32 in [0, 1])``.
    """
    s = settings
    img = image.astype(np.float32)
    if rng.random() < s.screen:
        img = _screen_content(img, mask, s.screen_shapes, rng)
    if mask.any() and rng.random() < s.skin_tone:
        img = _retone(img, mask, rng)
    img = _colour(img, s, rng)
    if s.blur_px > 0 and rng.random() < 1 / 3:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.0) * s.blur_px)
    if s.noise > 0:
        img = img + np.float32(rng.uniform(0, s.noise)) * rng.standard_normal(img.shape, np.float32)
    img = np.clip(img, 0, 255).round().astype(np.uint8)
    if rng.random() < s.jpeg:
        quality = int(rng.integers(s.jpeg_quality[0], s.jpeg_quality[1] + 1))
        _, data = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
        img = cv2.cvtColor(np.asarray(cv2.imdecode(data, cv2.IMREAD_COLOR)), cv2.COLOR_BGR2RGB)
    img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
    target = cv2.resize(mask.astype(np.float32), (size, size), interpolation=cv2.INTER_AREA)
    m = _affine(size, s, rng)
    img = cv2.warpAffine(img, m, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    target = cv2.warpAffine(target, m, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.ascontiguousarray(img), np.clip(target, 0, 1)


# ----------------------------------------------------------------------------- loss and step


def segmentation_loss(logits: Float[Array, "b s s"], target: Float[Array, "b s s"],
                      dice_weight: float | Float[Array, ""]) -> Float[Array, ""]:
    """Mean per-pixel binary cross-entropy plus ``dice_weight`` × the mean soft-Dice loss.

    The finger covers a few per cent of a view, so cross-entropy alone is dominated by easy
    background pixels and first learns to predict none; soft Dice, ``1 − (2 Σ p t + 1) /
    (Σ p + Σ t + 1)`` per image (Milletari et al., V-Net, 2016), weighs the finger as a
    whole whatever its size and tracks the IoU that counts, while cross-entropy keeps the
    probabilities calibrated (0.5 is the threshold) and gives every pixel a gradient. The
    +1 makes an empty mask's best answer an empty prediction.
    """
    bce = optax.sigmoid_binary_cross_entropy(logits, target).mean()
    p = jax.nn.sigmoid(logits)
    inter = jnp.sum(p * target, axis=(1, 2))
    dice = 1 - (2 * inter + 1) / (jnp.sum(p, axis=(1, 2)) + jnp.sum(target, axis=(1, 2)) + 1)
    return bce + dice_weight * dice.mean()


def _optimiser(clip_norm: float) -> optax.GradientTransformation:
    # Adam's direction only; the rate is applied in the step, so that one compiled step
    # serves every schedule and every run in a process.
    return optax.chain(optax.clip_by_global_norm(clip_norm), optax.scale_by_adam())


@eqx.filter_jit
def _train_step(net: UNet, opt_state, images: UInt8[Array, "b s s 3"], views: Float[Array, "b v"],
                target: Float[Array, "b s s"], rate: Float[Array, ""], dice_weight: Float[Array, ""],
                clip_norm: float):
    def loss_fn(model):
        return segmentation_loss(forward(model, images, views), target, dice_weight)

    loss, grads = eqx.filter_value_and_grad(loss_fn)(net)
    updates, opt_state = _optimiser(clip_norm).update(grads, opt_state, eqx.filter(net, eqx.is_array))
    net = eqx.apply_updates(net, jax.tree.map(lambda u: -rate * u, updates))
    return net, opt_state, loss


def _rate(step: int, s: TrainSettings) -> float:
    warm = min(1.0, (step + 1) / max(1, s.warmup_steps))
    cosine = 0.5 * (1 + math.cos(math.pi * step / max(1, s.steps - 1)))
    return s.learning_rate * warm * (0.05 + 0.95 * cosine)


def mask_iou(pred: np.ndarray, truth: np.ndarray) -> float:
    """IoU of two ``(H, W)`` masks; 1 when both are empty."""
    pred, truth = np.asarray(pred, bool), np.asarray(truth, bool)
    union = np.count_nonzero(pred | truth)
    return 1.0 if union == 0 else np.count_nonzero(pred & truth) / union


def train_segmenter(
    samples: Sequence[Sample], settings: TrainSettings = TrainSettings(), seed: int = 0, progress: bool = False,
    start: NetworkSegmenter | None = None,
) -> tuple[NetworkSegmenter, TrainReport]:
    """Train a U-Net segmenter on masked view images.

    Minimises :func:`segmentation_loss` with Adam (optax; warm-up and cosine decay,
    :class:`TrainSettings`) on batches drawn with replacement from the training samples and
    augmented (:func:`augment`); then measures the IoU on the held-out frames
    (:func:`holdout_split`) at the views' own resolution. The compiled step is cached on disk
    for the next process (:func:`~autolabel.cache.enable_compilation_cache`).

    Parameters
    ----------
    samples : the training data (:func:`load_samples`).
    settings : what decides the model.
    seed : the initial weights' PRNG key (unless ``start``) and the augmentation's generator
        (per step, ``numpy.random.default_rng([seed, step])``): the same samples, settings and
        seed give bit-identical weights.
    progress : print the loss now and then to stderr.
    start : a trained segmenter to fine-tune: its weights are the start instead of random
        ones. Its architecture must be ``settings.network`` and it must know the samples' views;
        the model returned keeps its ``batch``, ``refine_px`` and ``grow_above``.

    Returns
    -------
    ``(segmenter, report)``; the segmenter's ``training`` record holds the settings, seed,
    numbers of masks, sessions and hold-out IoU, and the start's own record where it was fine-tuned.
    """
    if not samples:
        raise SessionError("no samples to train a segmenter on")
    enable_compilation_cache()
    views = tuple(v for v in VIEWS if any(s.view == v for s in samples))
    views += tuple(sorted({s.view for s in samples} - set(views)))
    if start is not None:
        if start.settings != settings.network or not set(views) <= set(start.views):
            raise ModelError(f"cannot fine-tune a {start.settings} network knowing the views {list(start.views)} "
                             f"as a {settings.network} one on the views {list(views)}")
        views = start.views
    train, hold = holdout_split(samples, settings.holdout, settings.holdout_run)
    size = settings.network.input_size
    net = start.net if start is not None else UNet(3 + len(views), settings.network.channels,
                                                    settings.network.group_norm, key=jax.random.PRNGKey(seed))
    opt_state = _optimiser(settings.clip_norm).init(eqx.filter(net, eqx.is_array))
    eye = np.eye(len(views), dtype=np.float32)
    dice_weight = jnp.float32(settings.dice_weight)
    t0 = time.perf_counter()
    losses = []
    for step in range(settings.steps):
        rng = np.random.default_rng([seed, step])
        pick = train[rng.integers(0, len(train), settings.batch)]
        pairs = [augment(samples[i].image, samples[i].mask, size, settings.augment, rng) for i in pick]
        images, target = (np.stack(a) for a in zip(*pairs, strict=True))
        code = eye[[views.index(samples[i].view) for i in pick]]
        net, opt_state, loss = _train_step(net, opt_state, jnp.asarray(images), jnp.asarray(code), jnp.asarray(target),
                                           jnp.float32(_rate(step, settings)), dice_weight, settings.clip_norm)
        losses.append(loss)
        if progress and (step + 1) % max(1, settings.steps // 10) == 0:
            print(f"step {step + 1}/{settings.steps}  loss {float(loss):.4f}  {time.perf_counter() - t0:.0f} s",
                  file=sys.stderr, flush=True)
    # A fine-tuned model segments as its start did (batch, refine_px, grow_above); the hold-out IoU is of those masks.
    model = (NetworkSegmenter(net, settings.network, views) if start is None
             else dataclasses.replace(start, net=net, settings=settings.network, views=views))
    predicted = _holdout_masks(model, samples, hold)
    finger = {i: mask_iou(m, samples[i].mask) for i, m in predicted.items() if samples[i].mask.any()}
    marked = sum(bool(m.any()) for i, m in predicted.items() if i not in finger)
    by_view = {v: float(np.mean([x for i, x in finger.items() if samples[i].view == v]))
               for v in views if any(samples[i].view == v for i in finger)}
    n_hold, n_empty = len(hold), len(predicted) - len(finger)
    iou = float(np.mean(list(finger.values()))) if finger else float("nan")
    seconds = time.perf_counter() - t0
    record = {
        "settings": to_dict(settings), "seed": int(seed), "n_masks": len(train), "n_holdout_masks": n_hold,
        "sessions": sorted({s.session for s in samples}), "holdout_iou": iou if finger else None,
        "holdout_iou_by_view": by_view, "holdout_empty": n_empty, "holdout_empty_marked": marked,
        "seconds": round(seconds, 1), "fine_tuned_from": None if start is None else dict(start.training),
    }
    report = TrainReport(len(train), n_hold, iou, by_view, n_empty, marked, tuple(float(x) for x in losses), seconds)
    return dataclasses.replace(model, training=record), report


def _holdout_masks(model: NetworkSegmenter, samples: Sequence[Sample], hold: np.ndarray) -> dict[int, np.ndarray]:
    """``{sample index: mask}`` of the model, segmented in stacks of one view and size."""
    groups: dict[tuple, list[int]] = {}
    for i in hold:
        groups.setdefault((samples[i].view, samples[i].image.shape), []).append(int(i))
    out = {}
    for (view, _), idx in groups.items():
        masks = model(np.stack([samples[i].image for i in idx]), view)
        out.update(zip(idx, masks, strict=True))
    return out
