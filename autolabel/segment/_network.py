"""A small U-Net that segments the finger, the :class:`~autolabel.segment.Segmenter` around it, and its file.

The paper fine-tunes BASNet on a few hundred hand-drawn masks. Here a U-Net (Ronneberger et
al., MICCAI 2015) of about 120 thousand parameters plays that part, small enough to train
on two CPU cores in minutes: per level two 3 × 3 convolutions with ReLU (group-normalised
where ``NetworkSettings.group_norm`` asks), then 2 × 2 max pooling; back up by bilinear 2×
upsampling, concatenation with the encoder's features of that scale and two such
convolutions; a 1 × 1 convolution gives one logit per pixel.

Input: a view image ``(H, W, 3)`` ``uint8`` RGB resized to ``input_size²`` with
``cv2.INTER_AREA`` (the same resize in training and inference), scaled to about unit range,
plus one constant one-hot channel per view the model knows: one set of weights serves both
mirrors and can still learn what differs between them (background, scale, lighting).
Output: logits ``(input_size, input_size)``, upsampled bilinearly to ``(H, W)``; finger
where the probability exceeds 0.5, grown into the connected pixels above 0.3
(``NetworkSegmenter.grow_above``), its boundary then snapped to the full-resolution view
(:func:`~autolabel.segment.refine_boundary`, ``NetworkSegmenter.refine_px``).

A model file (:func:`save_segmenter`, format :data:`MODEL_FORMAT`) is one ``.npz`` that
plain NumPy reads without pickle: ``header``, a JSON text (format, architecture, views,
the training record, the weights' SHA-256), and one ``weights/<name>`` float32 array per
parameter.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, UInt8

from ..conventions import VIEWS
from ..errors import ModelError, SessionError, SettingsError
from ..io import atomic_write_bytes, list_images, read_rgb_stack, write_png
from ..settings import from_dict, to_dict
from ._masks import MASKS_DIR, MASKS_NPZ
from ._refine import refine_boundary

__all__ = [
    "MODEL_FORMAT", "PRIOR_LOGIT", "NetworkSegmenter", "NetworkSettings", "UNet", "forward", "hysteresis_mask",
    "load_segmenter", "read_model_header", "resize_views", "save_segmenter", "weights_sha256", "write_session_masks",
]

#: The ``format`` of the model files this version writes and reads.
MODEL_FORMAT = "autolabel.segmenter/1"
#: Initial logit of every pixel: log-odds of a 5 % finger share of the view.
PRIOR_LOGIT = -2.944


@dataclass(frozen=True)
class NetworkSettings:
    """The U-Net's architecture.

    Attributes
    ----------
    input_size : side (px) of the square the views are resized to. 128 keeps a finger that
        is 25–40 px wide in a 256² view about 15 px wide: enough for its outline, at a
        quarter of the pixels.
    channels : feature channels per level, finest first; ``len(channels) - 1`` poolings.
        ``(8, 16, 32, 64)`` has 122 k parameters and a receptive field of about 96 px at
        ``input_size``, most of the view. ``(8, 16, 32)`` (30 k parameters, ~44 px) trains
        as fast, but on raw sessions its masks stopped short of the tip over skin-toned app
        content more often, and the fit followed them (``benchmarks/bench_raw.py``).
    group_norm : channels per group of a group normalisation after every 3 × 3 convolution
        (Wu and He, ECCV 2018), before its ReLU; 0: none. The network then fits its training
        masks more closely: on the photoreal scene (100 masks, 600 steps) hold-out IoU
        0.757 → 0.867 with 4, the test sessions' mask IoU 0.55–0.79 → 0.66–0.84 and 0 → 18
        of 72 finger frames accepted (1 label > 5 mm); but on the flat, desk and cluttered
        scenes of ``bench_raw.py --seed 0`` (50 masks) hold-out IoU 0.907 → 0.925 while the
        test sessions' desk and cluttered masks got worse (desk thumbs 0.91 / 0.83 → 0.78 /
        0.79) and 0 → 5 labels > 5 mm were accepted (6 with the first level left
        unnormalised). So it is off by default: for scenes that a plain network underfits,
        with masks enough of them.
    """

    input_size: int = 128
    channels: tuple[int, ...] = (8, 16, 32, 64)
    group_norm: int = 0

    def __post_init__(self):
        if len(self.channels) < 2 or any(c < 1 for c in self.channels):
            raise SettingsError(f"NetworkSettings.channels: need at least two positive counts, got {self.channels}")
        if self.group_norm < 0 or (self.group_norm and any(c % self.group_norm for c in self.channels)):
            raise SettingsError(f"NetworkSettings.group_norm: 0, or a divisor of every channel count "
                                f"{self.channels}, got {self.group_norm}")
        step = 2 ** (len(self.channels) - 1)
        if self.input_size < 2 * step or self.input_size % step:
            raise SettingsError(f"NetworkSettings.input_size: must be a multiple of {step} (one per pooling) "
                                f"and at least {2 * step}, got {self.input_size}")


def _he_conv(c_in: int, c_out: int, key: jax.Array) -> eqx.nn.Conv2d:
    """Make a 3 × 3 convolution initialised for a ReLU after it (He et al., 2015): ``N(0, 2 / fan_in)``, bias 0.

    Equinox's default (uniform in ``±1/sqrt(fan_in)``) shrinks the signal about 2.4× per
    convolution and ReLU: through this U-Net the logits then vary by ~0.1 % of the input's
    contrast, and on views with a plain background training stalled at the prior.
    """
    conv = eqx.nn.Conv2d(c_in, c_out, 3, padding=1, key=key)
    weight = jax.random.normal(key, conv.weight.shape) * jnp.sqrt(2.0 / (c_in * 9))
    return eqx.tree_at(lambda c: (c.weight, c.bias), conv, (weight, jnp.zeros((c_out, 1, 1))))


class _Block(eqx.Module):
    """Two 3 × 3 convolutions, each with group normalisation (``group_norm`` channels a group; 0: none) and ReLU.

    ``(c_in, h, w) -> (c_out, h, w)``.
    """

    first: eqx.nn.Conv2d
    second: eqx.nn.Conv2d
    norms: tuple[eqx.nn.GroupNorm, ...] | None

    def __init__(self, c_in: int, c_out: int, group_norm: int, *, key: jax.Array):
        k1, k2 = jax.random.split(key)
        self.first = _he_conv(c_in, c_out, k1)
        self.second = _he_conv(c_out, c_out, k2)
        self.norms = tuple(eqx.nn.GroupNorm(c_out // group_norm, c_out) for _ in range(2)) if group_norm else None

    def __call__(self, x: Float[Array, "c h w"]) -> Float[Array, "d h w"]:
        for k, conv in enumerate((self.first, self.second)):
            x = conv(x)
            x = jax.nn.relu(x if self.norms is None else self.norms[k](x))
        return x


class UNet(eqx.Module):
    """The U-Net of the module docstring, on one image.

    Parameters
    ----------
    in_channels : 3 colour channels plus one per view.
    channels : :attr:`NetworkSettings.channels`.
    group_norm : :attr:`NetworkSettings.group_norm`.
    key : PRNG key of the initial weights (He-normal convolutions, :func:`_he_conv`).
    """

    down: tuple[_Block, ...]
    bottom: _Block
    up: tuple[_Block, ...]
    head: eqx.nn.Conv2d

    def __init__(self, in_channels: int, channels: Sequence[int], group_norm: int = NetworkSettings.group_norm, *,
                 key: jax.Array):
        c, g = tuple(int(x) for x in channels), int(group_norm)
        keys = jax.random.split(key, 2 * len(c))
        self.down = tuple(_Block(a, b, g, key=k) for a, b, k in zip((in_channels, *c[:-2]), c[:-1], keys, strict=False))
        self.bottom = _Block(c[-2], c[-1], g, key=keys[len(c) - 1])
        self.up = tuple(_Block(c[i + 1] + c[i], c[i], g, key=keys[len(c) + i]) for i in range(len(c) - 1))
        head = eqx.nn.Conv2d(c[0], 1, 1, key=keys[-1])
        # Start at the finger's prior instead of 0.5 everywhere (as RetinaNet does, Lin et al.
        # 2017): the finger covers a few per cent of a view, and the first steps then learn
        # shapes rather than the class balance.
        self.head = eqx.tree_at(lambda conv: conv.bias, head, jnp.full((1, 1, 1), PRIOR_LOGIT))

    def __call__(self, x: Float[Array, "c s s"]) -> Float[Array, "s s"]:
        """Logits ``(s, s)`` of one input ``(in_channels, s, s)``."""
        skips = []
        for block in self.down:
            x = block(x)
            skips.append(x)
            x = eqx.nn.MaxPool2d(2, 2)(x)
        x = self.bottom(x)
        for block, skip in zip(reversed(self.up), reversed(skips), strict=True):
            x = jax.image.resize(x, (x.shape[0], *skip.shape[1:]), "bilinear")
            x = block(jnp.concatenate([x, skip], axis=0))
        return self.head(x)[0]


def forward(net: UNet, images: UInt8[Array, "b s s 3"], views: Float[Array, "b v"]) -> Float[Array, "b s s"]:
    """Logits of a batch of resized views (what training differentiates and inference runs).

    Parameters
    ----------
    net : the network.
    images : ``(B, S, S, 3)`` ``uint8`` RGB at the network's input size.
    views : ``(B, V)`` one-hot view of each image (the model's view order).

    Returns
    -------
    ``(B, S, S)`` float32 logits.
    """
    # Centre and scale to about unit range, so the first layer's default init fits the data.
    x = (images.astype(jnp.float32) - 127.5) / 64.0
    planes = jnp.broadcast_to(views[:, None, None, :], (*x.shape[:3], views.shape[-1]))
    x = jnp.concatenate([x, planes.astype(jnp.float32)], axis=-1).transpose(0, 3, 1, 2)
    return jax.vmap(net)(x)


@eqx.filter_jit
def _probabilities(net: UNet, images: UInt8[Array, "b s s 3"], views: Float[Array, "b v"],
                   out_hw: tuple[int, int]) -> Float[Array, "b h w"]:
    logits = forward(net, images, views)
    return jax.nn.sigmoid(jax.image.resize(logits, (logits.shape[0], *out_hw), "bilinear"))


def resize_views(images: np.ndarray, size: int) -> np.ndarray:
    """Resize ``(N, H, W, 3)`` ``uint8`` views to ``(N, size, size, 3)`` (``cv2.INTER_AREA``, as in training)."""
    out = np.empty((len(images), size, size, 3), np.uint8)
    for i, image in enumerate(images):
        out[i] = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)
    return out


@dataclass(frozen=True, eq=False)
class NetworkSegmenter:
    """A trained :class:`UNet` as a :class:`~autolabel.segment.Segmenter`.

    ``segmenter(views (N, H, W, 3) uint8, view) -> (N, H, W) bool``: the probability
    thresholded at 0.5 and grown by hysteresis (``grow_above``), its boundary moved by at most
    ``refine_px`` onto the view's own edge (:func:`~autolabel.segment.refine_boundary`); which
    region is the finger is the pipeline's call.
    Inference is jitted on batches of ``batch`` frames (the last one padded), so a session
    compiles once per view size.

    Attributes
    ----------
    net : the network.
    settings : its architecture.
    views : the view names it knows, in the order of its one-hot channels.
    training : the record of how it was trained (JSON types; the model file's
        ``training``): settings, seed, numbers of masks, sessions, hold-out IoU.
    batch : frames per compiled inference call.
    refine_px : how far the boundary may move to the view's edges (px at the view's size; 0: the
        thresholded probability as it is). The default 3 took the labels of raw synthetic
        sessions from 1.25–3.2 mm to 0.3–1.2 mm median on flat and desk scenes
        (``benchmarks/bench_raw.py``).
    grow_above : pixels whose probability exceeds this join the mask where they connect to
        one above 0.5 (hysteresis, :func:`hysteresis_mask`), before the refinement; 0.5: the
        plain threshold. A network trained on few masks doubts the parts of the finger that
        look least like its examples (a shaded rim, a tip over a table of its colour) and
        gives them 0.2–0.5, not 0; its masks then stop short, and the 2D tip with them. On
        16 raw synthetic sessions (``benchmarks/bench_raw.py --seed 14``, a network trained
        on 50 masks) 0.3 took the accepted labels more than 5 mm off from 3 to 0 (a top mask
        short of a fingertip over the screen, a rear one missing a thumb's shaded side) and
        p95 2.33 → 2.02 mm, 389 → 392 accepted; on the sessions of seed 0, 432 → 443
        accepted, 0 → 0 more than 5 mm off, median 0.57 → 0.56 mm, p95 1.73 → 1.80. Lower
        lets in what only resembles the finger: 0.1 grew a thumb's rear masks down onto the
        knuckles past its tip (seed 14: 7 labels more than 5 mm off), 0.2 one label on seed 0.
    """

    net: UNet
    settings: NetworkSettings
    views: tuple[str, ...]
    training: Mapping[str, Any] = field(default_factory=dict)
    batch: int = 8
    refine_px: int = 3
    grow_above: float = 0.3

    def view_code(self, view: str, n: int) -> np.ndarray:
        """``(n, V)`` one-hot rows of ``view``; :class:`~autolabel.errors.ModelError` for a view it does not know."""
        if view not in self.views:
            raise ModelError(f"segmenter model knows the views {list(self.views)}, not {view!r}")
        return np.broadcast_to(np.eye(len(self.views), dtype=np.float32)[self.views.index(view)], (n, len(self.views)))

    def probabilities(self, views: np.ndarray, view: str) -> np.ndarray:
        """Finger probability per pixel.

        Parameters
        ----------
        views : ``(N, H, W, 3)`` ``uint8`` RGB view images.
        view : their view name.

        Returns
        -------
        ``(N, H, W)`` float32 in [0, 1].
        """
        views = np.asarray(views)
        if views.ndim != 4 or views.shape[-1] != 3 or views.dtype != np.uint8:
            raise ValueError(f"views must be (N, H, W, 3) uint8, got {views.shape} {views.dtype}")
        n, h, w = views.shape[:3]
        code = self.view_code(view, self.batch)
        small = resize_views(views, self.settings.input_size)
        out = np.empty((n, h, w), np.float32)
        for start in range(0, n, self.batch):
            part = small[start:start + self.batch]
            padded = np.zeros((self.batch, *small.shape[1:]), np.uint8)
            padded[: len(part)] = part
            prob = _probabilities(self.net, jnp.asarray(padded), jnp.asarray(code), (h, w))
            out[start:start + len(part)] = np.asarray(prob)[: len(part)]
        return out

    def __call__(self, views: np.ndarray, view: str) -> np.ndarray:
        """``(N, H, W)`` bool masks of ``(N, H, W, 3)`` uint8 views: p > 0.5 grown to ``grow_above``, refined."""
        return np.stack([refine_boundary(image, hysteresis_mask(p, self.grow_above), self.refine_px)
                         for image, p in zip(views, self.probabilities(views, view), strict=True)])


def hysteresis_mask(probability: np.ndarray, low: float, high: float = 0.5) -> np.ndarray:
    """Return ``(H, W)`` bool: the pixels above ``high``, and those above ``low`` 8-connected to them.

    ``probability`` is ``(H, W)``; with ``low >= high`` the plain ``probability > high``.
    """
    strong = probability > high
    if low >= high or not strong.any():
        return strong
    n, labels = cv2.connectedComponents((probability > low).astype(np.uint8), connectivity=8)
    regions = np.asarray(labels, np.intp)
    keep = np.zeros(n, bool)
    keep[regions[strong]] = True  # never region 0 (at or below ``low``): strong pixels lie above it
    return keep[regions]


# ----------------------------------------------------------------------------- model files


def _named_weights(net: UNet) -> list[tuple[str, np.ndarray]]:
    leaves, _ = jax.tree_util.tree_flatten_with_path(net)
    return [(jax.tree_util.keystr(path, simple=True, separator="/"), np.asarray(leaf, np.float32))
            for path, leaf in leaves]


def weights_sha256(net: UNet) -> str:
    """SHA-256 (hex) of the weights: each parameter's name, shape and little-endian float32 bytes, in order."""
    h = hashlib.sha256()
    for name, array in _named_weights(net):
        h.update(f"{name}:{array.shape}\n".encode())
        h.update(np.ascontiguousarray(array, "<f4").tobytes())
    return h.hexdigest()


def save_segmenter(model: NetworkSegmenter, path: str | os.PathLike) -> Path:
    """Write a model file (module docstring), atomically.

    Parameters
    ----------
    model : the segmenter.
    path : the file to write (conventionally ``.npz``); its folder is created.

    Returns
    -------
    The path written.
    """
    from .. import __version__

    weights = _named_weights(model.net)
    header = {
        "format": MODEL_FORMAT,
        "architecture": to_dict(model.settings),
        "views": list(model.views),
        "training": to_dict(dict(model.training)),
        "weights": {"sha256": weights_sha256(model.net), "parameters": int(sum(a.size for _, a in weights))},
        "autolabel_version": __version__,
    }
    members: dict[str, Any] = {"header": np.array(json.dumps(header, indent=1))}
    members.update({f"weights/{n}": a for n, a in weights})
    buffer = io.BytesIO()
    np.savez(buffer, **members)
    path = Path(path)
    atomic_write_bytes(path, buffer.getvalue())
    return path


def _read_archive(path: Path) -> tuple[dict, dict[str, np.ndarray]]:
    """Read the header and the arrays of a model file; :class:`ModelError` for anything that is not one."""
    if not path.is_file():
        raise ModelError(f"{path}: segmenter model file not found")
    try:
        with np.load(path, allow_pickle=False) as data:
            if not hasattr(data, "files"):
                raise ModelError(f"{path}: not a segmenter model file (a single array, not an npz archive)")
            if "header" not in data.files:
                raise ModelError(f"{path}: not a segmenter model file (no 'header' in the archive)")
            text = data["header"]
            arrays = {name: data[name] for name in data.files if name != "header"}
    except ModelError:
        raise
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as e:
        raise ModelError(f"{path}: not a readable segmenter model file ({type(e).__name__}: {e})") from None
    if text.ndim != 0 or text.dtype.kind != "U":
        raise ModelError(f"{path}: 'header' is not a text (got {text.dtype} {text.shape})")
    try:
        header = json.loads(str(text))
    except json.JSONDecodeError as e:
        raise ModelError(f"{path}: 'header' is not valid JSON ({e})") from None
    if not isinstance(header, dict):
        raise ModelError(f"{path}: 'header' is not a JSON object")
    return header, arrays


def read_model_header(path: str | os.PathLike) -> dict:
    """Read the JSON header of a model file, its format checked.

    Raises
    ------
    ModelError
        Naming the file: missing, not an npz archive, truncated, no header, or another
        format or version than :data:`MODEL_FORMAT`.
    """
    path = Path(path)
    header, _ = _read_archive(path)
    _check_format(path, header)
    return header


def _check_format(path: Path, header: dict) -> None:
    fmt = header.get("format")
    if fmt != MODEL_FORMAT:
        kind = "another version of the" if str(fmt).startswith("autolabel.segmenter/") else "not a"
        raise ModelError(f"{path}: {kind} segmenter model format (format {fmt!r}; this autolabel reads "
                         f"{MODEL_FORMAT!r})")


def load_segmenter(path: str | os.PathLike, batch: int = 8, refine_px: int = 3,
                   grow_above: float = NetworkSegmenter.grow_above) -> NetworkSegmenter:
    """Read a model file written by :func:`save_segmenter`.

    Parameters
    ----------
    path : the model file.
    batch : frames per compiled inference call (:attr:`NetworkSegmenter.batch`).
    refine_px : :attr:`NetworkSegmenter.refine_px`.
    grow_above : :attr:`NetworkSegmenter.grow_above`.

    Returns
    -------
    :class:`NetworkSegmenter`.

    Raises
    ------
    ModelError
        Naming the file and what is wrong: missing, not an npz archive, truncated, no
        header, another format or version, a bad architecture, missing or misshapen
        weights, or weights that do not match the header's hash.
    """
    path = Path(path)
    header, arrays = _read_archive(path)
    _check_format(path, header)
    try:
        settings = from_dict(NetworkSettings, header.get("architecture", {}), f"{path}: architecture")
    except SettingsError as e:
        raise ModelError(str(e)) from None
    views = header.get("views")
    if not isinstance(views, list) or not views or not all(isinstance(v, str) for v in views):
        raise ModelError(f"{path}: 'views' must be a non-empty list of view names, got {views!r}")
    training = header.get("training", {})
    if not isinstance(training, dict):
        raise ModelError(f"{path}: 'training' must be a JSON object, got {type(training).__name__}")
    shapes = eqx.filter_eval_shape(UNet, 3 + len(views), settings.channels, settings.group_norm,
                                   key=jax.random.PRNGKey(0))
    paths, treedef = jax.tree_util.tree_flatten_with_path(shapes)
    leaves = []
    for key_path, spec in paths:
        name = "weights/" + jax.tree_util.keystr(key_path, simple=True, separator="/")
        if name not in arrays:
            raise ModelError(f"{path}: weight {name!r} missing (the architecture {to_dict(settings)} needs it)")
        if arrays[name].shape != spec.shape:
            raise ModelError(f"{path}: weight {name!r} has shape {arrays[name].shape}, the architecture needs "
                             f"{spec.shape}")
        leaves.append(jnp.asarray(arrays[name], jnp.float32))
    net = jax.tree_util.tree_unflatten(treedef, leaves)
    want = header.get("weights", {}).get("sha256") if isinstance(header.get("weights"), dict) else None
    if want != weights_sha256(net):
        raise ModelError(f"{path}: the weights do not match the header's SHA-256 (corrupt or edited file)")
    return NetworkSegmenter(net, settings, tuple(views), training, batch, refine_px, grow_above)


# ----------------------------------------------------------------------------- sessions


def write_session_masks(segmenter, session_dir: str | os.PathLike, views: Sequence[str] = VIEWS,
                        force: bool = False, chunk: int = 32) -> dict[str, int]:
    """Segment every frame of a session and write ``SESSION/masks/<view>/<stem>.png``.

    Parameters
    ----------
    segmenter : any :class:`~autolabel.segment.Segmenter` (a :class:`NetworkSegmenter`).
    session_dir : the session folder, with ``views/<view>/`` images.
    views : the views to segment.
    force : overwrite masks already there (else they are an error, before anything is written).
    chunk : frames read and segmented at a time (bounds memory).

    Returns
    -------
    ``{view: masks written}``.

    Raises
    ------
    SessionError
        Naming the folder: no view images, masks already there without ``force``, or a
        ``masks.npz`` (the session would have two sources of masks).
    ModelError
        When a :class:`NetworkSegmenter` does not know one of ``views``.

    All of these are raised before any mask is written.
    """
    from . import run_segmenter

    session = Path(session_dir)
    if isinstance(segmenter, NetworkSegmenter):
        for v in views:
            segmenter.view_code(v, 1)
    if (session / MASKS_NPZ).is_file():
        raise SessionError(f"{session / MASKS_NPZ}: the session has masks already; move it away to write "
                           f"{MASKS_DIR}/ instead (a session keeps one source of masks)")
    files = {v: list_images(session / "views" / v) for v in views}
    for v in views:
        if not files[v]:
            raise SessionError(f"{session / 'views' / v}: no view images to segment")
        existing = list_images(session / MASKS_DIR / v)
        if existing and not force:
            raise SessionError(f"{session / MASKS_DIR / v}: {len(existing)} masks exist already (use --force to "
                               "overwrite them)")
    written = {}
    for v in views:
        stems = list(files[v])
        for start in range(0, len(stems), chunk):
            part = stems[start:start + chunk]
            images = read_rgb_stack(files[v][s] for s in part)
            for stem, mask in zip(part, run_segmenter(segmenter, images, v), strict=True):
                write_png(session / MASKS_DIR / v / f"{stem}.png", mask)
        written[v] = len(stems)
    return written

