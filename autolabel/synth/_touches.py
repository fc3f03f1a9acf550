"""A synthetic session's touch log: the frames in which the distal pad rests on the screen."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io import atomic_write_bytes
from ..meshes import Mesh
from ..rig import PhoneGeometry
from ..touches import contact_point

__all__ = ["touch_truth", "write_touches"]

#: A posed mesh whose lowest point is this close to the screen (mm) touches it:
#: :func:`~autolabel.synth.pose_from_state` puts a finger that would go through on it exactly.
_ON_SCREEN_MM = 1e-6


def touch_truth(mesh: Mesh, rotation: np.ndarray, translation: np.ndarray,
                present: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return the true contact points ``(N, 3)`` mm and the frames that touch ``(N,)``.

    Contacts are :func:`autolabel.touches.contact_point` of the posed mesh. Frames without a
    finger (``present`` False) have NaN contacts and do not touch.
    """
    contact = np.full((len(present), 3), np.nan)
    for i in np.flatnonzero(present):
        contact[i] = contact_point(np.asarray(mesh.vertices, np.float64) @ rotation[i].T + translation[i])
    touching = np.asarray(present, bool) & (np.abs(np.nan_to_num(contact[:, 2], nan=np.inf)) <= _ON_SCREEN_MM)
    return contact, touching


def write_touches(path: Path, contact: np.ndarray, touching: np.ndarray, phone: PhoneGeometry, fps: float) -> None:
    """Write ``touches.csv`` as the phone logs it, frame ``k`` at ``k / fps`` s, pointer 0.

    ``down`` at a stroke's first frame, ``move`` at each next one, ``up`` (where it was last)
    at the first frame off the screen.
    """
    xy = phone.phone_to_screen(contact)
    lines = ["time_s,x_px,y_px,action,pointer"]
    for k in range(len(touching)):
        before = k > 0 and touching[k - 1]
        if touching[k] or before:
            action = ("move" if before else "down") if touching[k] else "up"
            x, y = xy[k] if touching[k] else xy[k - 1]
            lines.append(f"{k / fps:.6f},{x:.3f},{y:.3f},{action},0")
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())
