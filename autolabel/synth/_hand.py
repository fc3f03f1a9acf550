"""The rest of the hand: the palm and the other fingers, skin in the views but not the labelled finger.

For an index finger they belong to the hand that moves it: the palm beyond the knuckle
and the middle, ring and little fingers curled beside the index, all carried with its
pose. For a thumb they belong to the hand that holds the phone: the palm against the
phone's edge on the thumb's side and the other fingertips curling round the opposite
edge, fixed to the phone. Everything is clipped to ``z ≥ 0``, so nothing shows through the
screen.
"""

from __future__ import annotations

import functools

import numpy as np
import trimesh

from ._finger import _bend, _chain, _segment_mesh
from ._rig import PHONE

__all__ = ["hand_parts"]

#: The other fingers of an index hand, from the index outward: knuckle offset beside the
#: index (mm) and segment lengths (proximal, middle, distal) and radius (mm).
_OTHER_FINGERS = ((19.0, (42.0, 27.0, 21.0), 8.5), (36.0, (39.0, 25.0, 20.0), 8.0), (51.0, (32.0, 20.0, 18.0), 7.0))
#: The palm: centre behind the knuckle in the knuckle's frame and half-axes (mm).
_PALM_CENTRE = np.array([-42.0, -6.0, 22.0])
_PALM_AXES = np.array([45.0, 15.0, 38.0])


@functools.lru_cache(maxsize=1)
def _sphere() -> tuple[np.ndarray, np.ndarray]:
    sphere = trimesh.creation.icosphere(subdivisions=2)
    return np.asarray(sphere.vertices), np.asarray(sphere.faces)


def _ellipsoid(centre, axes, R) -> tuple[np.ndarray, np.ndarray]:
    vertices, faces = _sphere()
    return (vertices * axes) @ R.T + centre, faces


def _curled(start, R, lengths, radius, curl) -> list[tuple[np.ndarray, np.ndarray]]:
    """Capsules of a finger from its knuckle ``start``, curling by ``curl`` rad at each joint."""
    parts = []
    for length in lengths:
        R = R @ _bend(curl)
        end = start + R @ np.array([length, 0.0, 0.0])
        vertices, faces = _segment_mesh(length, radius)  # along its −x: from the end back to the start
        parts.append((vertices @ R.T + end, faces))
        start = end
    return parts


def hand_parts(
    hand: str, digit: str, flexion: float, R, t, palm: bool, others: int, curl_deg: float, finger_scale: float = 1.0,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Build the palm and other fingers in the phone frame, for a finger posed by ``(R, t)``.

    Parameters
    ----------
    hand, digit : whose finger is labelled.
    flexion : its joints' flexion (rad), as in :func:`~autolabel.synth.finger_parts`.
    R, t : ``(3, 3)``, ``(3,)`` its pose, distal mesh → phone (mm).
    palm : include the palm.
    others : how many other fingers (0–3).
    curl_deg : the index hand's other fingers' flexion at each joint (degrees).
    finger_scale : the labelled finger's size (:func:`~autolabel.synth.finger_parts`): an
        index hand's palm and other fingers sit at its knuckle.

    Returns
    -------
    list of ``(vertices (n, 3) mm, faces (m, 3))``
        Phone-frame meshes, ``z ≥ 0``.
    """
    side = 1.0 if hand == "right" else -1.0
    parts = []
    if digit == "index":
        _, (Rk, knuckle) = _chain(digit, flexion, finger_scale)
        if palm:
            parts.append(_ellipsoid(knuckle + Rk @ (_PALM_CENTRE * [1, 1, side]), _PALM_AXES, Rk))
        for offset, lengths, radius in _OTHER_FINGERS[:others]:
            start = knuckle + Rk @ np.array([-4.0, -3.0, side * offset])
            parts += _curled(start, Rk, lengths, radius, np.radians(curl_deg))
        parts = [(v @ np.asarray(R, float).T + t, f) for v, f in parts]
    else:
        # The holding hand (a left hand holds the phone at its −x edge): the palm beside the
        # phone's lower half, the fingertips over the opposite edge.
        grip = -1.0 if hand == "left" else 1.0
        half_w = PHONE.body_mm[0] / 2
        if palm:
            parts.append(_ellipsoid(np.array([grip * (half_w + 14.0), -112.0, 4.0]), np.array([20.0, 42.0, 16.0]),
                                    np.eye(3)))
        for k in range(others):
            y = -70.0 - 19.0 * k
            tip = np.array([-grip * (half_w - 3.0), y, 4.0])
            # The capsule runs along its −x: out over the edge and down from the fingertip.
            x = np.array([grip * np.cos(np.radians(30.0)), 0.0, np.sin(np.radians(30.0))])
            Rf = np.column_stack([x, [0.0, 1.0, 0.0], np.cross(x, [0.0, 1.0, 0.0])])
            vertices, faces = _segment_mesh(20.0, 7.5)
            parts.append((vertices @ Rf.T + tip, faces))
    return [(np.column_stack([v[:, :2], np.maximum(v[:, 2], 0.0)]), f) for v, f in parts]
