"""Shared helpers of the fit benchmarks: synthetic sessions → fit targets → errors.

The realistic path is the labelling's own front end: masks → :func:`autolabel.targets.prepare_frame`
(2D tips, refined masks, θ) → :func:`autolabel.targets.frame_targets` (targets, geometric
starts) → :func:`autolabel.fit.fit_sequence`; :func:`build_frames` does it for a synthetic
session (``source="detected"``), or hands ``frame_targets`` what a perfect front end would
find (``source="truth"``: the distal masks and the projected tip vertex), which isolates the
fitter from the tip detector.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from autolabel import fit
from autolabel.conventions import VIEWS
from autolabel.rig import Rig, load_rig
from autolabel.synth import truth_prep
from autolabel.targets import frame_targets, prepare_frame


def read_masks(session: Path, stem: str) -> dict[str, np.ndarray]:
    out = {}
    for v in VIEWS:
        m = cv2.imread(str(Path(session) / "masks" / v / f"{stem}.png"), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise FileNotFoundError(f"{session}/masks/{v}/{stem}.png")
        out[v] = m > 0
    return out


def build_frames(truth, rig: Rig, mesh, mesh_arrays, settings: fit.FitSettings, source: str = "detected"):
    """``(FrameTargets, ok (N,), 2D tip error (N, 2) px)`` of a synthetic session (module docstring)."""
    if source == "detected":
        preps = [prepare_frame(s, read_masks(truth.path, s), rig, truth.hand, truth.digit, mesh) for s in truth.stems]
    elif source == "truth":
        preps = [truth_prep(truth, i, rig, mesh, on_vertex=True) for i in range(len(truth.stems))]
    else:
        raise ValueError(f"source must be 'detected' or 'truth', got {source!r}")
    # As the labelling does: the start hypotheses are scored by the fit, where it needs them.
    frames = frame_targets(preps, rig, truth.hand, truth.digit, mesh_arrays, settings, score=False)
    ok = np.array([not p.reason for p in preps])
    err = np.linalg.norm(np.stack([p.tips for p in preps]) - truth.tip_2d, axis=-1)
    return frames, ok, err


def rotation_error_deg(R_est: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """Geodesic angle (degrees) between rotations ``(N, 3, 3)``."""
    rel = np.einsum("nji,njk->nik", np.asarray(R_est, np.float64), np.asarray(R_true, np.float64))
    c = (np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def pose_errors(pose, truth, mesh) -> tuple[np.ndarray, np.ndarray]:
    """Tip-vertex position error (mm) and full rotation error (deg) per frame."""
    R = np.asarray(pose.rotation, np.float64)
    t = np.asarray(pose.translation, np.float64)
    tip = np.einsum("nij,j->ni", R, np.asarray(mesh.tip, np.float64)) + t
    return np.linalg.norm(tip - truth.tip, axis=1), rotation_error_deg(R, truth.rotation)


def load_session_rig(truth) -> Rig:
    return load_rig(Path(truth.path) / "rig.json")
