"""Raw synthetic sessions: what the phone's camera records, with the truth a front end should find.

Each frame is drawn view by view: the backdrop (:mod:`._backdrop`), the hand's soft
shadow, then the labelled finger and the rest of the hand (:func:`~autolabel.synth.hand_parts`)
painted far to near with shading, averaged over the exposure for motion blur. The views
are composed into the raw frame (:func:`~autolabel.synth.compose_raw_frame`), read by the
sensor and stored as JPEG or PNG. The ground truth comes from OpenCV polygon fill of the
projected triangles at each view's own resolution (:func:`~autolabel.synth.draw_labels`),
never from :mod:`autolabel.rasterizer`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np

from ..conventions import VIEWS
from ..io import atomic_write_bytes, write_png
from ..meshes import Mesh, builtin
from ..rasterizer import Camera
from ..rig import Rig, save_rig
from ..settings import to_dict
from ._backdrop import backdrop, static_backdrop
from ._draw import draw_labels, draw_mask, draw_shadow, paint_meshes, project_cv
from ._finger import FPS, FingerState, blend_states, finger_parts, pose_from_state, timeline
from ._hand import hand_parts
from ._photoreal import PhotorealSettings, render_view
from ._raw import RawLayout, compose_raw_frame, encode_frame, raw_layout, sensor, surround
from ._rig import paper_rig
from ._scene import SCENES, RawScene
from ._session import SessionTruth
from ._touches import touch_truth, write_touches

__all__ = ["make_raw_session"]

#: Supersampling of the painted hand per axis (antialiasing).
_SS = 2
#: Exposure samples averaged for motion blur.
_BLUR_SAMPLES = 5
#: Labels of :func:`draw_labels`: the labelled finger, the rest of the hand.
_FINGER, _OTHER = 0, 1


def _hand(mesh: Mesh, hand: str, digit: str, state: FingerState, scene: RawScene, scale: float):
    """Pose the finger's parts (the proximal segments sized by ``scale``) and the rest of the hand (phone frame)."""
    R, t = pose_from_state(mesh, state)
    finger = [(v @ R.T + t, f) for v, f in finger_parts(mesh, digit, state.flexion, scale)]
    rest = hand_parts(hand, digit, state.flexion, R, t, scene.hand_blob, scene.other_fingers, scene.other_curl_deg,
                      scale)
    return R, t, finger, rest


def _exposure(states: list[FingerState | None], i: int, blur: float) -> list[FingerState]:
    """List the finger's states over frame ``i``'s exposure, centred on the frame's time."""
    state = states[i]
    assert state is not None
    if blur <= 0:
        return [state]
    out = []
    for k in range(_BLUR_SAMPLES):
        s = blur * (k / (_BLUR_SAMPLES - 1) - 0.5)
        other = states[i - 1] if s < 0 and i > 0 else states[i + 1] if s > 0 and i + 1 < len(states) else None
        out.append(state if other is None else blend_states(state, other, abs(s)))
    return out


def _paint_view(camera: Camera, bg: np.ndarray, meshes_over_time, scene: RawScene) -> np.ndarray:
    """Paint the hand over ``bg`` at each exposure sample and average: ``(h, w, 3)`` float32."""
    w, h = camera.image_size
    big = cv2.resize(bg, (w * _SS, h * _SS), interpolation=cv2.INTER_NEAREST)
    total = np.zeros_like(big)
    skin = np.asarray(scene.skin_rgb, float)
    for meshes in meshes_over_time:
        canvas = big.copy()
        paint_meshes(camera, [(v, f, skin) for v, f in meshes], canvas, _SS, scene.ambient, scene.specular)
        total += canvas
    return cv2.resize(total / len(meshes_over_time), (w, h), interpolation=cv2.INTER_AREA)


def _truth_masks(camera: Camera, finger, rest) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Draw the truth masks ``(h, w)`` bool: the finger's visible pixels, its distal phalanx's, the rest of the hand's.

    ``finger`` and ``rest`` are phone-frame meshes, the distal phalanx first. The distal
    mask is, as :func:`make_session`'s, the whole distal phalanx (also where the finger's
    own segments hide it), less what the rest of the hand hides.
    """
    labels = draw_labels(camera, [(v, f, _FINGER) for v, f in finger] + [(v, f, _OTHER) for v, f in rest])
    other = labels == _OTHER
    distal = draw_mask(camera, finger[:1], np.eye(3), np.zeros(3)) & ~other
    return labels == _FINGER, distal, other


def make_raw_session(
    out_dir: str | os.PathLike,
    hand: str = "right",
    digit: str = "index",
    motion: str = "tap",
    n_frames: int = 48,
    scene: RawScene = SCENES["cluttered"],
    seed: int = 0,
    mesh: Mesh | None = None,
    view_size: int = 256,
    layout: RawLayout | None = None,
    rendered: bool = False,
    photoreal: PhotorealSettings | None = None,
    finger_scale: float = 1.0,
) -> SessionTruth:
    """Write a raw synthetic session, as users have them, and return its ground truth.

    The session's input is ``frames/<stem>.jpg`` (``.png`` when ``scene.jpeg_quality`` is
    ``None``): the phone camera's raw frame holding both mirror views (:func:`raw_layout`),
    with ``rig.json`` giving each view's ``roi``, so that
    :func:`~autolabel.preprocess.preprocess_session` (or
    :func:`~autolabel.session.open_session`) cuts the views out. There are no ``views/`` and
    no ``masks/``: the front end must find the finger.

    Also written: ``session.json`` (hand, digit, fps, and ``no_finger_frames`` when
    ``scene.list_no_finger``), ``touches.csv`` (as :func:`make_session` writes it) and
    ``truth.npz``, which holds what :func:`make_session`'s does
    plus ``full_mask``, ``distractor_mask``, ``no_finger`` (see :class:`SessionTruth`) and
    ``scene`` (the :class:`RawScene` as JSON). The same arguments give the same bytes.

    Parameters
    ----------
    out_dir : the session folder (created).
    hand, digit, motion : as for :func:`trajectory`.
    n_frames : frames in the session, the scene's no-hand frames included.
    scene : backdrop, skin, distractors, timing and sensor (:data:`SCENES` has presets).
    seed : seeds the motion, the screen's content, the desk and the sensor noise.
    mesh : the distal phalanx (default :func:`~autolabel.meshes.builtin` ``(digit)``).
    view_size : side of the square views in px (the rig is :func:`paper_rig` ``(view_size)``).
    layout : where the views lie in the raw frame (default :func:`raw_layout` ``(view_size)``).
    rendered : also write each view as drawn, before composition, noise and compression,
        to ``rendered/<view>/<stem>.png`` (outside the input contract: for checking
        preprocessing and for benchmarks).
    photoreal : path trace the views with Mitsuba 3 (:mod:`autolabel.synth._photoreal`,
        the optional extra ``photoreal``) instead of painting them; the truth is the same.
    finger_scale : the user's finger size relative to the built-in one: the distal mesh
        (``mesh`` or the built-in) and the proximal segments are scaled by it.

    Returns
    -------
    SessionTruth
        With ``full_mask``, ``distractor_mask`` and ``no_finger`` set.

    Raises
    ------
    ValueError
        When ``n_frames`` cannot hold the scene's frame counts (:func:`timeline`).
    AutolabelError
        With ``photoreal`` when Mitsuba is not installed.

    Examples
    --------
    >>> import dataclasses
    >>> from autolabel.synth import SCENES, SKIN_TONES, make_raw_session
    >>> scene = dataclasses.replace(SCENES["cluttered"], skin_rgb=SKIN_TONES["dark"])
    >>> truth = make_raw_session("SESSION", "right", "index", "tap", 60, scene)  # doctest: +SKIP
    """
    out = Path(out_dir)
    mesh = mesh if mesh is not None else builtin(digit)
    mesh = mesh.scaled(finger_scale)
    layout = layout or raw_layout(view_size)
    base = paper_rig(view_size)
    rig = Rig(base.cameras, {v: layout.rois[v] for v in VIEWS}, base.phone)
    states = timeline(hand, digit, motion, n_frames, seed, scene.leading_empty, scene.middle_empty,
                      scene.trailing_empty, scene.dwell_frames, scene.leave_frames)
    stems = tuple(f"{i:06d}" for i in range(n_frames))
    (out / "frames").mkdir(parents=True, exist_ok=True)
    save_rig(rig, out / "rig.json")
    meta = {"hand": hand, "digit": digit, "fps": FPS, "synthetic": True, "motion": motion}
    if scene.list_no_finger:
        meta["no_finger_frames"] = [s for s, st in zip(stems, states, strict=True) if st is None]
    (out / "session.json").write_text(json.dumps(meta, indent=1))

    statics = {v: static_backdrop(rig[v], scene, seed) for v in VIEWS} if photoreal is None else {}
    around = surround(layout, scene)
    noise = np.random.default_rng([seed, 3])
    w, h = view_size, view_size
    n = n_frames
    rot, trans, tip = np.full((n, 3, 3), np.nan), np.full((n, 3), np.nan), np.full((n, 3), np.nan)
    tip_2d = np.full((n, 2, 2), np.nan)
    distal, full, other = (np.zeros((n, 2, h, w), bool) for _ in range(3))
    present = np.array([st is not None for st in states])
    for i, stem in enumerate(stems):
        state = states[i]
        if state is None:
            over_time, finger, rest = [[]], [], []
        else:
            R, t, finger, rest = _hand(mesh, hand, digit, state, scene, finger_scale)
            rot[i], trans[i], tip[i] = R, t, R @ mesh.tip + t
            posed = (_hand(mesh, hand, digit, s, scene, finger_scale) for s in _exposure(states, i, scene.motion_blur))
            over_time = [parts + others for _, _, parts, others in posed]
        views = {}
        for v in VIEWS:
            cam = rig[v]
            if photoreal is not None:
                views[v] = render_view(cam, over_time, scene, i, seed, photoreal)
                continue
            bg = backdrop(cam, statics[v], scene, i, seed)
            if finger and scene.shadow > 0:
                bg = bg * (1.0 - scene.shadow * draw_shadow(cam, finger + rest))[..., None]
            views[v] = _paint_view(cam, bg, over_time, scene) if finger else bg
        if state is not None:
            for j, v in enumerate(VIEWS):
                full[i, j], distal[i, j], other[i, j] = _truth_masks(rig[v], finger, rest)
                tip_2d[i, j] = project_cv(rig[v], tip[i][None])[0][0]
        raw = sensor(compose_raw_frame(views, layout, around), scene.noise_sigma, noise)
        data, suffix = encode_frame(raw, scene.jpeg_quality)
        atomic_write_bytes(out / "frames" / f"{stem}{suffix}", data)
        if rendered:
            for v in VIEWS:
                write_png(out / "rendered" / v / f"{stem}.png", np.clip(np.round(views[v]), 0, 255).astype(np.uint8))
    no_finger = np.asarray(~full.any(axis=(1, 2, 3)))
    contact, touching = touch_truth(mesh, rot, trans, present)
    write_touches(out / "touches.csv", contact, touching, rig.phone, FPS)
    np.savez_compressed(
        out / "truth.npz", stems=np.array(stems), rotation=rot, translation=trans, tip=tip, tip_2d=tip_2d,
        present=present, distal_mask=distal, hand=hand, digit=digit, full_mask=full, distractor_mask=other,
        no_finger=no_finger, scene=json.dumps(to_dict(scene)), contact=contact, touching=touching,
    )
    return SessionTruth(out, stems, hand, digit, rot, trans, tip, tip_2d, present, distal, full, other, no_finger,
                        contact, touching)
