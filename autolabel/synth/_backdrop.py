"""What lies behind the hand in a view: a flat grey, or a room, a wooden desk and the phone.

The phone's top face (bezel and screen) and the desk are planar textures seen through the
view's camera (:func:`~autolabel.synth.render_plane`); rays that meet neither see the room,
a wall with a window, coloured by direction. With the screen on, it shows app-like content
(:func:`screen_content`) that changes from frame to frame: a scrolling list of cards with
text-like bars, some of them skin-coloured, a moving button, a shifting gradient banner,
and a switch to another app every couple of seconds.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from ..rasterizer import Camera
from ._plane import _view_rays, render_plane
from ._rig import PHONE
from ._scene import SKIN_TONES, RawScene

__all__ = ["SCREEN_TEXTURE_PX", "backdrop", "screen_content", "static_backdrop"]

#: Supersampling of the backdrop's planes per axis.
_SS = 2
#: Texture resolution of the phone's face and of the desk (px per mm).
_FACE_PX_PER_MM = 4.0
_DESK_PX_PER_MM = 2.0
#: The desk texture's side (mm), centred under the phone.
_DESK_MM = 420.0
#: Frames an app stays on the screen before the next one opens.
_APP_FRAMES = 60
#: ``(w, h)`` of the screen content in the face texture's pixels.
SCREEN_TEXTURE_PX = (int(round(PHONE.screen_size_mm[0] * _FACE_PX_PER_MM)),
                     int(round(PHONE.screen_size_mm[1] * _FACE_PX_PER_MM)))


def _hsv(h: float, s: float, v: float) -> tuple[float, float, float]:
    """Convert a hue (in turns, wrapping), saturation and value in [0, 1] to RGB 0–255."""
    hsv = np.array([[[(h % 1.0) * 180.0, s * 255.0, v * 255.0]]]).round().astype(np.uint8)
    r, g, b = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0]
    return float(r), float(g), float(b)


def _card_colour(rng, dark: bool) -> tuple[float, float, float]:
    """Pick a card's colour: a third skin-like, a third saturated, a third the theme's neutral."""
    kind = rng.integers(3)
    if kind == 0:
        tone = np.array(list(SKIN_TONES.values()))[rng.integers(len(SKIN_TONES))]
        r, g, b = np.clip(tone + rng.normal(0, 8, 3), 0, 255)
        return float(r), float(g), float(b)
    if kind == 1:
        return _hsv(rng.random(), rng.uniform(0.5, 0.9), rng.uniform(0.6, 0.95))
    return _hsv(rng.random(), 0.08, 0.18 if dark else 0.96)


def _text_bars(img: np.ndarray, x0: int, y0: int, x1: int, y1: int, rng, colour) -> None:
    """Rows of word-like bars in the box ``(x0, y0)``–``(x1, y1)``."""
    y = y0 + 6
    while y + 5 < y1 - 4:
        x = x0 + 6
        end = x1 - 6 - int(rng.integers(0, (x1 - x0) // 3 + 1))
        while x < end:
            word = int(rng.integers(8, 34))
            cv2.rectangle(img, (x, y), (min(x + word, end), y + 4), colour, -1)
            x += word + 5
        y += 11


def screen_content(frame: int, seed: int, size: tuple[int, int] = SCREEN_TEXTURE_PX) -> np.ndarray:
    """Draw app-like screen content for ``frame``, deterministic in ``(frame, seed)``.

    Parameters
    ----------
    frame : the frame's index in the session.
    seed : the session's seed.
    size : ``(w, h)`` of the image in px (default the screen at 4 px/mm).

    Returns
    -------
    ``(h, w, 3)`` uint8 RGB
        The screen, upright (its row 0 is the phone's top edge).
    """
    w, h = size
    app, t = divmod(frame + seed % _APP_FRAMES, _APP_FRAMES)
    rng = np.random.default_rng([seed, app])
    dark = bool(rng.random() < 0.4)
    hue = rng.random()
    top = np.array(_hsv(hue, rng.uniform(0.1, 0.6), 0.25 if dark else 0.97), np.float32)
    bottom = np.array(_hsv(hue + rng.uniform(-0.15, 0.15), rng.uniform(0.1, 0.7), 0.12 if dark else 0.8), np.float32)
    ramp = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None, None]
    img = np.ascontiguousarray(np.broadcast_to(top + (bottom - top) * ramp, (h, w, 3)))
    ink = (235.0, 235.0, 235.0) if dark else (40.0, 40.0, 48.0)
    # The list scrolls by a steady speed (none in some apps) and wraps round.
    heights = rng.integers(h // 12, h // 4, 14)
    gap = 8
    period = int(heights.sum() + gap * len(heights))
    scroll = int(rng.choice([0.0, 2.0, 5.0, 9.0]) * t)
    header = h // 12
    y = header + gap - scroll % period
    for k in range(2 * len(heights)):
        hh = int(heights[k % len(heights)])
        if y > h:
            break
        if y + hh > header:
            card = np.random.default_rng([seed, app, k % len(heights)])
            colour = _card_colour(card, dark)
            cv2.rectangle(img, (8, y), (w - 9, y + hh), colour, -1)
            lum = 0.3 * colour[0] + 0.59 * colour[1] + 0.11 * colour[2]
            text = (30.0, 30.0, 36.0) if lum > 128 else (230.0, 230.0, 230.0)
            if hh > 60 and card.random() < 0.5:  # a thumbnail beside the text
                side = hh - 16
                thumb = _hsv(card.random(), 0.6, 0.8)
                cv2.rectangle(img, (16, y + 8), (16 + side, y + 8 + side), thumb, -1)
                cv2.circle(img, (16 + side // 2, y + 8 + side // 2), side // 3, _card_colour(card, not dark), -1)
                _text_bars(img, 24 + side, y, w - 9, y + hh, card, text)
            else:
                _text_bars(img, 8, y, w - 9, y + hh, card, text)
        y += hh + gap
    # A banner whose gradient slides, and a button that goes round and changes colour.
    if app % 2 == 0:
        x = np.linspace(0.0, 1.0, w, dtype=np.float32)
        phase = 0.5 + 0.5 * np.sin(2 * np.pi * (x[None, :, None] - 0.03 * t))
        c0, c1 = np.array(_hsv(hue + 0.5, 0.7, 0.9), np.float32), np.array(_hsv(hue + 0.1, 0.8, 0.6), np.float32)
        img[header: header + h // 6] = c0 + (c1 - c0) * phase
    # Round a circle at a steady speed (≈ 6 px a frame), so that some of the screen changes every frame.
    bx = int(w * (0.5 + 0.3 * np.cos(0.08 * t + app)))
    by = int(h * (0.55 + 0.15 * np.sin(0.08 * t + app)))
    cv2.circle(img, (bx, by), w // 9, _hsv(hue + 0.01 * t, 0.7, 0.95), -1)
    if app % 3 == 1:  # a keyboard over the lower third
        k0 = 2 * h // 3
        img[k0:] = (60.0, 62.0, 68.0) if dark else (205.0, 208.0, 214.0)
        kw, kh = w // 10, (h - k0) // 5
        for row in range(4):
            for col in range(10):
                x0, y0 = col * kw + 2, k0 + 8 + row * kh
                key = (90.0, 92.0, 98.0) if dark else (250.0, 250.0, 250.0)
                cv2.rectangle(img, (x0, y0), (x0 + kw - 4, y0 + kh - 6), key, -1)
    # The status bar: a clock that ticks.
    img[:header] = 0.5 * img[:header]
    for k in range(1 + t // 8 % 4):
        cv2.rectangle(img, (10 + 9 * k, header // 3), (16 + 9 * k, 2 * header // 3), ink, -1)
    return np.clip(img, 0, 255).astype(np.uint8)


def _face_texture(content: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Draw the phone's top face as RGBA; return it and its texture → phone-plane map ``A`` (3, 3)."""
    pw, ph = PHONE.body_mm
    s = 1.0 / _FACE_PX_PER_MM
    face = np.zeros((int(round(ph * _FACE_PX_PER_MM)), int(round(pw * _FACE_PX_PER_MM)), 4), np.uint8)
    face[...] = (20, 20, 24, 255)
    x0 = int(round((PHONE.screen_corners_mm[0, 0] + pw / 2) * _FACE_PX_PER_MM))
    y0 = int(round(-PHONE.screen_corners_mm[0, 1] * _FACE_PX_PER_MM))
    w, h = SCREEN_TEXTURE_PX
    if content is None:  # the screen off: near black with a faint reflection
        ramp = np.linspace(8.0, 26.0, w + h, dtype=np.float32)
        off = ramp[np.add.outer(np.arange(h), np.arange(w))]
        face[y0: y0 + h, x0: x0 + w, :3] = off[..., None].astype(np.uint8)
    else:
        face[y0: y0 + h, x0: x0 + w, :3] = content
    # Texture pixel (u, v) has its centre at x = −pw/2 + (u + ½) s, y = −(v + ½) s.
    A = np.array([[s, 0, -pw / 2 + 0.5 * s], [0, -s, -0.5 * s], [0, 0, 1.0]])
    return face, A


@functools.lru_cache(maxsize=4)
def _desk_texture(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Draw a wooden desk as RGBA; return it and its texture → plane map ``A`` (3, 3); planks run along y.

    Cached (read-only): every view, and every frame of a photoreal session, reuses it.
    """
    n = int(_DESK_MM * _DESK_PX_PER_MM)
    rng = np.random.default_rng([seed, 7])
    warp = cv2.resize(rng.normal(0, 1, (5, 9)).astype(np.float32), (n, n), interpolation=cv2.INTER_CUBIC)
    xx = np.arange(n, dtype=np.float32)[None, :]
    grain = 0.5 + 0.5 * np.sin(2 * np.pi * (xx + 40.0 * warp) / 26.0)
    fine = cv2.GaussianBlur(rng.normal(0, 1, (n, n)).astype(np.float32), (0, 0), 1.5)
    dark, light = np.array([112.0, 72.0, 42.0]), np.array([164.0, 114.0, 70.0])
    wood = dark + (light - dark) * np.clip(0.55 * grain ** 3 + 0.35 + 0.2 * fine + 0.1 * warp, 0, 1)[..., None]
    plank = int(150 * _DESK_PX_PER_MM)
    wood[:, ::plank] *= 0.55  # the seams between planks
    desk = np.concatenate([np.clip(wood, 0, 255), np.full((n, n, 1), 255.0)], -1).astype(np.uint8)
    s = 1.0 / _DESK_PX_PER_MM
    cx, cy = 0.0, -PHONE.body_mm[1] / 2
    A = np.array([[s, 0, cx - _DESK_MM / 2 + 0.5 * s], [0, -s, cy + _DESK_MM / 2 - 0.5 * s], [0, 0, 1.0]])
    desk.flags.writeable = A.flags.writeable = False
    return desk, A


def _plane_rgba(camera: Camera, texture: np.ndarray, A: np.ndarray, z_mm: float) -> np.ndarray:
    """Render the RGBA texture of the plane ``z = z_mm`` (phone frame) into the view, as float32 0–1 alpha."""
    R, t = np.asarray(camera.R, float), np.asarray(camera.t, float)
    # The plane's point (x, y) is the phone point (x, y, z_mm): R (x, y, 0) + (t + z_mm R e_z) in the camera.
    out = render_plane(texture, A, R, t + z_mm * R[:, 2], np.asarray(camera.K, float), np.asarray(camera.dist, float),
                       camera.image_size, _SS, border=(0, 0, 0, 0))
    return out.astype(np.float32)


def _room(camera: Camera) -> np.ndarray:
    """Colour the room seen by rays that miss the desk: a wall with a window, ``(h, w, 3)`` float32."""
    K, dist = np.asarray(camera.K, float), np.asarray(camera.dist, float)
    xy = _view_rays(K.tobytes(), dist.ravel().tobytes(), tuple(camera.image_size), _SS)
    d = np.concatenate([xy, np.ones(xy.shape[:2] + (1,))], -1) @ np.asarray(camera.R, float)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    azimuth = np.arctan2(d[..., 0], -d[..., 1])
    wall = np.array([172.0, 162.0, 148.0]) * (0.75 + 0.25 * np.clip(d[..., 2], 0, 1))[..., None]
    window = (np.abs(azimuth - 0.6) < 0.35) & (d[..., 2] > 0.25) & (d[..., 2] < 0.8)
    wall[window] = (228.0, 234.0, 240.0)
    wall[d[..., 2] < 0] *= 0.6  # the floor, far below the desk's edge
    return cv2.resize(wall.astype(np.float32), tuple(camera.image_size), interpolation=cv2.INTER_AREA)


def static_backdrop(camera: Camera, scene: RawScene, seed: int) -> np.ndarray:
    """Draw the parts of a view's backdrop that never change: ``(h, w, 3)`` float32 RGB.

    ``flat``: the grey. Otherwise the room and the desk, and for ``desk`` the phone with its
    screen off; for ``screen`` the phone is drawn each frame by :func:`backdrop`.
    """
    w, h = camera.image_size
    if scene.background == "flat":
        return np.full((h, w, 3), float(scene.flat_grey), np.float32)
    desk = _plane_rgba(camera, *_desk_texture(seed), -PHONE.thickness_mm)
    alpha = desk[..., 3:] / 255.0
    img = alpha * desk[..., :3] + (1 - alpha) * _room(camera)
    if scene.background == "desk":
        img = _over(img, _plane_rgba(camera, *_face_texture(None), 0.0))
    return img


def _over(img: np.ndarray, rgba: np.ndarray) -> np.ndarray:
    alpha = rgba[..., 3:] / 255.0
    return alpha * rgba[..., :3] + (1 - alpha) * img


def backdrop(camera: Camera, static: np.ndarray, scene: RawScene, frame: int, seed: int) -> np.ndarray:
    """Draw a view's backdrop at ``frame``: ``static`` (:func:`static_backdrop`), with the screen on if it is."""
    if scene.background != "screen":
        return static
    return _over(static, _plane_rgba(camera, *_face_texture(screen_content(frame, seed)), 0.0))
