"""Synthetic sessions of preprocessed views and masks, with their ground truth."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..conventions import VIEWS
from ..io import write_png
from ..meshes import Mesh, builtin
from ..rig import Rig, save_rig
from ._draw import background, draw_mask, draw_rgb, project_cv
from ._finger import FPS, finger_parts, pose_from_state, trajectory
from ._mask_noise import MaskNoise, corrupt_mask, gross_failure
from ._rig import paper_rig
from ._touches import touch_truth, write_touches

__all__ = ["SessionTruth", "load_truth", "make_session", "truth_prep"]


@dataclass(frozen=True)
class SessionTruth:
    """Ground truth of a synthetic session (also saved as ``truth.npz``).

    ``present[i]`` is False for the "no finger" frames; their poses are NaN. Raw sessions
    (:func:`~autolabel.synth.make_raw_session`) also have the masks a perfect segmenter
    would give, and the frames in which the finger shows in neither view; for
    :func:`make_session` these are ``None`` (its ``masks/`` are the full masks, before noise).

    Attributes
    ----------
    full_mask : ``(N, 2, H, W)`` bool, or None
        The labelled finger's visible pixels per frame and view: all its segments, less
        what the rest of the hand hides.
    distractor_mask : ``(N, 2, H, W)`` bool, or None
        The visible pixels of the rest of the hand (palm, other fingers): skin that is not
        the labelled finger.
    no_finger : ``(N,)`` bool, or None
        Frames in which no pixel of the labelled finger shows in either view: the frames
        without a hand, and any in which the finger has left both views.
    contact : ``(N, 3)`` mm, or None
        The distal phalanx's contact point with the screen plane
        (:func:`autolabel.touches.contact_point` of the true pose), NaN without a finger.
    touching : ``(N,)`` bool, or None
        Frames in which the pad rests on the screen: those of ``touches.csv``. None for
        truth files written before touches were.
    """

    path: Path
    stems: tuple[str, ...]
    hand: str
    digit: str
    rotation: np.ndarray  # (N, 3, 3) mesh → phone
    translation: np.ndarray  # (N, 3) mm
    tip: np.ndarray  # (N, 3) mm, phone frame
    tip_2d: np.ndarray  # (N, 2, 2) px, views (rear, top)
    present: np.ndarray  # (N,) bool
    distal_mask: np.ndarray = field(repr=False)  # (N, 2, H, W) bool
    full_mask: np.ndarray | None = field(default=None, repr=False)
    distractor_mask: np.ndarray | None = field(default=None, repr=False)
    no_finger: np.ndarray | None = None
    contact: np.ndarray | None = None
    touching: np.ndarray | None = None


def truth_prep(truth: SessionTruth, i: int, rig: Rig, mesh: Mesh, on_vertex: bool = False):
    """Return what a perfect front end would find on frame ``i``: a :class:`~autolabel.targets.FramePrep`.

    The true distal-phalanx masks as the refined masks, the projected tip vertex as each
    view's 2D tip (``on_vertex`` marks it as such for the fit), the phalanx's image direction
    from the mask's principal axis, θ from the true tip's depth. It isolates the fitter from
    the tip detector in tests and benchmarks.
    """
    from ..targets import FramePrep
    from ..tips import default_theta, principal_axis

    stem = truth.stems[i]
    if not truth.present[i]:
        return FramePrep(stem, reason="no finger", label="no_finger")
    prep = FramePrep(stem, label=truth.digit)
    reference = rig.phone.screen_centre_mm
    for j, v in enumerate(VIEWS):
        m, tip = truth.distal_mask[i, j], truth.tip_2d[i, j]
        c, a = principal_axis(m)
        prep.tips[j], prep.axes[j] = tip, a if a @ (tip - c) >= 0 else -a
        prep.theta[j] = default_theta(rig[v], mesh.length_mm, tip_mm=truth.tip[i], reference_mm=reference)
        prep.on_vertex[j] = on_vertex
        prep.refined.append(m)
    return prep


def make_session(
    out_dir: str | os.PathLike,
    hand: str = "right",
    digit: str = "index",
    motion: str = "tap",
    n_frames: int = 48,
    noise: MaskNoise | None = None,
    seed: int = 0,
    rgb: bool = True,
    no_finger_frames: int = 0,
    mesh: Mesh | None = None,
    view_size: int = 256,
    finger_scale: float = 1.0,
) -> SessionTruth:
    """Write a synthetic session folder (DESIGN.md's input contract) and return its truth.

    Writes ``rig.json``, ``session.json``, ``masks/{rear,top}/NNNNNN.png`` (the whole visible
    finger, optionally corrupted by ``noise``), ``views/{rear,top}/NNNNNN.png`` when ``rgb``,
    ``touches.csv`` (the frames in which the pad rests on the screen: :func:`write_touches`;
    only a header where it never does) and ``truth.npz``. The first ``no_finger_frames``
    frames show no finger. ``finger_scale`` is the user's finger size relative to the
    built-in one: the distal mesh (``mesh`` or the built-in) and the proximal segments are
    scaled by it (a ``mesh`` of another size alone keeps the built-in segments).
    """
    out = Path(out_dir)
    rig = paper_rig(view_size)
    mesh = mesh if mesh is not None else builtin(digit)
    mesh = mesh.scaled(finger_scale)
    rng = np.random.default_rng(seed + 1000)
    states = trajectory(hand, digit, motion, n_frames, seed)
    views = VIEWS
    for sub in ("masks", "views") if rgb else ("masks",):
        for v in views:
            (out / sub / v).mkdir(parents=True, exist_ok=True)
    save_rig(rig, out / "rig.json")
    stems = tuple(f"{i:06d}" for i in range(no_finger_frames + n_frames))
    (out / "session.json").write_text(json.dumps({
        "hand": hand, "digit": digit, "fps": FPS, "synthetic": True, "motion": motion,
        "no_finger_frames": list(stems[:no_finger_frames]),
    }, indent=1))
    bgs = {v: background(rig[v], seed=7 + i) for i, v in enumerate(views)}
    n = len(stems)
    h, w = rig["rear"].image_size[1], rig["rear"].image_size[0]
    rot = np.full((n, 3, 3), np.nan)
    trans = np.full((n, 3), np.nan)
    tip = np.full((n, 3), np.nan)
    tip_2d = np.full((n, 2, 2), np.nan)
    distal = np.zeros((n, 2, h, w), bool)
    present = np.zeros(n, bool)
    for i, stem in enumerate(stems):
        if i < no_finger_frames:
            parts, R, t = [], np.eye(3), np.zeros(3)
        else:
            st = states[i - no_finger_frames]
            R, t = pose_from_state(mesh, st)
            parts = finger_parts(mesh, digit, st.flexion, finger_scale)
            rot[i], trans[i], tip[i], present[i] = R, t, R @ mesh.tip + t, True
        for j, v in enumerate(views):
            cam = rig[v]
            full = draw_mask(cam, parts, R, t) if parts else np.zeros((h, w), bool)
            if parts:
                distal[i, j] = draw_mask(cam, parts[:1], R, t)
                tip_2d[i, j] = project_cv(cam, tip[i][None])[0][0]
            shown = corrupt_mask(full, noise, rng) if noise is not None else full
            if noise is not None and noise.failures > 0 and parts and rng.random() < noise.failures:
                shown = gross_failure(shown, distal[i, j], rng)
            write_png(out / "masks" / v / f"{stem}.png", shown.astype(np.uint8) * 255)
            if rgb:
                view = draw_rgb(cam, parts, R, t, bgs[v], rng) if parts else bgs[v]
                write_png(out / "views" / v / f"{stem}.png", view)
    contact, touching = touch_truth(mesh, rot, trans, present)
    write_touches(out / "touches.csv", contact, touching, rig.phone, FPS)
    np.savez_compressed(
        out / "truth.npz", stems=np.array(stems), rotation=rot, translation=trans, tip=tip,
        tip_2d=tip_2d, present=present, distal_mask=distal, hand=hand, digit=digit, contact=contact,
        touching=touching,
    )
    return SessionTruth(out, stems, hand, digit, rot, trans, tip, tip_2d, present, distal, contact=contact,
                        touching=touching)


def load_truth(session_dir: str | os.PathLike) -> SessionTruth:
    """Read ``truth.npz`` written by :func:`make_session` or :func:`~autolabel.synth.make_raw_session`."""
    p = Path(session_dir)
    z = np.load(p / "truth.npz", allow_pickle=False)
    raw = {k: z[k] for k in ("full_mask", "distractor_mask", "no_finger", "contact", "touching") if k in z.files}
    return SessionTruth(
        p, tuple(str(s) for s in z["stems"]), str(z["hand"]), str(z["digit"]), z["rotation"],
        z["translation"], z["tip"], z["tip_2d"], z["present"], z["distal_mask"], **raw,
    )
