"""The finger: a distal phalanx plus the proximal segments a segmenter sees, and its motion."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import trimesh

from ..meshes import Mesh
from ._rig import PHONE

__all__ = [
    "FINGERS", "FPS", "FingerShape", "FingerState", "blend_states", "finger_parts", "pose_from_state", "timeline",
    "trajectory",
]

#: Frames per second of every synthetic trajectory.
FPS = 30


@dataclass(frozen=True)
class FingerShape:
    """Segments proximal to the distal phalanx: lengths and radii in mm."""

    lengths_mm: tuple[float, float]
    radii_mm: tuple[float, float]


FINGERS = {
    "index": FingerShape((24.0, 40.0), (8.0, 9.0)),
    "thumb": FingerShape((31.0, 40.0), (9.5, 11.0)),
}


@functools.lru_cache(maxsize=64)
def _segment_mesh(length: float, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Build a capsule from the origin along −x, in the segment's own frame: ``(vertices, faces)``, read-only.

    Cached: building one through trimesh costs more than drawing it.
    """
    cap = trimesh.creation.capsule(height=length, radius=radius, count=[12, 12])
    cap.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    cap.apply_translation([-length / 2.0, 0.0, 0.0])
    vertices, faces = np.array(cap.vertices), np.array(cap.faces)
    vertices.flags.writeable = faces.flags.writeable = False
    return vertices, faces


def _bend(angle: float) -> np.ndarray:
    """Rotation about the mesh z axis that folds −x toward the pad (−y)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, s, 0], [-s, c, 0], [0, 0, 1.0]])


def finger_parts(mesh: Mesh, digit: str, flexion: float, scale: float = 1.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Pose the distal mesh and the two proximal segments, all in the distal mesh frame.

    ``flexion`` (rad) bends each joint toward the pad; ``scale`` sizes the proximal segments
    (:data:`FINGERS`), as a finger of another size has them. Returns ``[(vertices, faces),
    ...]`` with the distal phalanx first.
    """
    parts = [(np.asarray(mesh.vertices, float), np.asarray(mesh.faces))]
    segments, _ = _chain(digit, flexion, scale)
    for R, origin, length, radius in segments:
        vertices, faces = _segment_mesh(length, radius)
        parts.append((vertices @ R.T + origin, faces))
    return parts


def _chain(digit: str, flexion: float, scale: float = 1.0):
    """Lay out the proximal segments (:data:`FINGERS`, times ``scale``) in the distal mesh frame.

    Returns ``([(R, origin, length_mm, radius_mm), ...], (R, origin))``: each segment's
    frame (it runs from ``origin`` along ``R``'s −x), then the frame at the chain's end,
    the knuckle.
    """
    shape = FINGERS[digit]
    segments = []
    origin, R = np.zeros(3), np.eye(3)
    for length, radius in zip(shape.lengths_mm, shape.radii_mm, strict=True):
        length, radius = length * scale, radius * scale
        R = R @ _bend(flexion)
        segments.append((R, origin, length, radius))
        origin = origin + R @ np.array([-length, 0.0, 0.0])
    return segments, (R, origin)


@dataclass(frozen=True)
class FingerState:
    """One frame's pose: tip position (mm), axis direction, roll and flexion (rad)."""

    tip: np.ndarray
    axis: np.ndarray
    roll: float
    flexion: float


def pose_from_state(mesh: Mesh, state: FingerState) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` mesh → phone for a finger whose tip vertex is at ``state.tip``."""
    x = state.axis / np.linalg.norm(state.axis)
    up = np.array([0.0, 0.0, 1.0])
    y = up - (up @ x) * x
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    c, s = np.cos(state.roll), np.sin(state.roll)
    y, z = c * y + s * z, -s * y + c * z
    R = np.stack([x, y, z], axis=1)
    t = state.tip - R @ np.asarray(mesh.tip, float)
    # Nothing goes through the screen: lift the whole finger until its lowest point is on it.
    lowest = (mesh.vertices @ R.T + t)[:, 2].min()
    if lowest < 0.0:
        t = t + [0.0, 0.0, -lowest]
    return R, t


def _smooth(rng, n: int, scale: float, period_frames: float) -> np.ndarray:
    """Draw a smooth random signal: a few sinusoids, amplitude ~``scale``."""
    k = np.arange(n)
    out = np.zeros(n)
    for _ in range(3):
        f = rng.uniform(0.5, 1.5) / period_frames
        out += rng.normal() * np.sin(2 * np.pi * f * k + rng.uniform(0, 2 * np.pi))
    return scale * out / np.sqrt(3)


def trajectory(hand: str, digit: str, motion: str, n_frames: int, seed: int = 0) -> list[FingerState]:
    """Fingertip states at 30 fps for tapping, pressing (taps that reach the screen), hovering or dragging.

    Thumbs reach in from their hand's side (a left thumb points to +x and up the screen);
    index fingers come from below and point up the screen and down at it.
    """
    if hand not in ("left", "right") or digit not in ("thumb", "index"):
        raise ValueError(f"hand must be left/right and digit thumb/index, got {hand}/{digit}")
    rng = np.random.default_rng(seed)
    k = np.arange(n_frames)
    side = 1.0 if hand == "left" else -1.0
    if digit == "thumb":
        yaw0 = np.pi / 2 - side * np.radians(rng.uniform(40, 60))
        pitch0, roll0 = np.radians(-15.0), side * np.radians(35.0)
        x0 = -side * 6.0
    else:
        yaw0 = np.pi / 2 + side * np.radians(rng.uniform(0, 15))
        pitch0, roll0 = np.radians(-45.0), 0.0
        x0 = 0.0
    # Tip positions over the screen.
    cx = x0 + 12.0 * np.sin(2 * np.pi * k / rng.uniform(70, 110) + rng.uniform(0, 6))
    cy = PHONE.screen_centre_mm[1] + 24.0 * np.sin(2 * np.pi * k / rng.uniform(90, 140) + rng.uniform(0, 6))
    if motion in ("tap", "press"):
        phase = (k % 24) / 24.0
        lift = np.clip(np.abs(np.cos(np.pi * phase)) * 1.3 - 0.3, 0.0, None)
        # A tap's tip comes down to 4 mm, where an index pad stays ~3 mm above the screen; a
        # press aims 3 mm below it, so the pad comes to rest on the screen (pose_from_state).
        z = 4.0 + 16.0 * lift if motion == "tap" else -3.0 + 23.0 * lift
        # One target per tap; the finger moves on to the next while it is lifted.
        hold = k // 24 + np.clip((phase - 0.7) / 0.3, 0.0, 1.0)
        hold = np.floor(hold) + 0.5 - 0.5 * np.cos(np.pi * (hold - np.floor(hold)))
        cx = x0 + 12.0 * np.sin(1.7 * hold)
        cy = PHONE.screen_centre_mm[1] + 22.0 * np.cos(1.1 * hold)
    elif motion == "hover":
        z = 18.0 + 8.0 * np.sin(2 * np.pi * k / 80.0)
    elif motion == "drag":
        z = np.full(n_frames, 4.0)
    else:
        raise ValueError(f"motion must be tap, press, hover or drag, got {motion!r}")
    yaw = yaw0 + _smooth(rng, n_frames, np.radians(8), 60)
    pitch = pitch0 + _smooth(rng, n_frames, np.radians(8), 50)
    roll = roll0 + _smooth(rng, n_frames, np.radians(10), 70)
    flex = np.radians(25.0) + _smooth(rng, n_frames, np.radians(8), 60)
    states = []
    for i in range(n_frames):
        axis = np.array([np.cos(pitch[i]) * np.cos(yaw[i]), np.cos(pitch[i]) * np.sin(yaw[i]), np.sin(pitch[i])])
        states.append(FingerState(np.array([cx[i], cy[i], z[i]]), axis, float(roll[i]), float(flex[i])))
    return states


#: How far (mm) and which way a finger that leaves the views withdraws: toward the user and up.
_LEAVE_MM = np.array([0.0, -170.0, 45.0])


def timeline(
    hand: str, digit: str, motion: str, n_frames: int, seed: int = 0, leading: int = 0, middle: int = 0,
    trailing: int = 0, dwell: int = 0, leave: int = 0,
) -> list[FingerState | None]:
    """Fingertip states of a whole session: :func:`trajectory` with the hand away, a dwell and an exit.

    The frames are ``leading`` without a hand, the first half of the finger's frames,
    ``middle`` without a hand, the second half, then ``trailing`` without a hand. In the
    first half the finger dwells for ``dwell`` frames at the lowest point of its motion (a
    long press in ``tap``), with the motion resuming where it stopped; in the middle of the
    second half it withdraws along ``(0, −170, 45)`` mm and back in ``leave`` frames
    (a raised cosine), which takes it out of the top view across the view's lower edge.

    Parameters
    ----------
    hand, digit, motion, seed : as for :func:`trajectory`.
    n_frames : frames of the session, all told.
    leading, middle, trailing, dwell, leave : frame counts.

    Returns
    -------
    list of :class:`FingerState` or ``None``
        One per frame; ``None`` where no hand is in view.

    Raises
    ------
    ValueError
        When the counts do not fit: the dwell must fit in the first half and the exit in
        the second.
    """
    shown = n_frames - leading - middle - trailing
    first = (shown + 1) // 2
    if shown < 1 or dwell > first or leave > shown - first:
        raise ValueError(f"{n_frames} frames cannot hold {leading} + {middle} + {trailing} without a hand, "
                         f"a dwell of {dwell} in the first half and an exit of {leave} in the second")
    base = trajectory(hand, digit, motion, shown - max(dwell - 1, 0), seed)
    order = list(range(len(base)))
    if dwell:
        start = int(np.argmin([s.tip[2] for s in base[: first - dwell + 1]]))
        order = order[:start] + [start] * dwell + order[start + 1:]
    states = [base[k] for k in order]
    lift = (shown - first - leave) // 2 + first
    for k in range(leave):
        away = 0.5 - 0.5 * np.cos(2 * np.pi * (k + 1) / (leave + 1))
        s = states[lift + k]
        states[lift + k] = FingerState(s.tip + away * _LEAVE_MM, s.axis, s.roll, s.flexion)
    return [None] * leading + states[:first] + [None] * middle + states[first:] + [None] * trailing


def blend_states(a: FingerState, b: FingerState, w: float) -> FingerState:
    """Interpolate the state a fraction ``w`` of the way from ``a`` to ``b`` (the axis is renormalised by the pose)."""
    return FingerState(a.tip + w * (b.tip - a.tip), a.axis + w * (b.axis - a.axis), a.roll + w * (b.roll - a.roll),
                       a.flexion + w * (b.flexion - a.flexion))
