"""Shared helpers of the fit benchmarks: synthetic sessions → fit targets → errors.

The realistic path is ``masks → autolabel.tips.detect_tips → refined masks + 2D tips →
losses.prepare_view → fit.geometric_init → fit.fit_sequence``; :func:`build_frames` does
it for a synthetic session (``source="detected"``), or builds the targets from the
session's ground truth instead (``source="truth"``: the distal masks and the projected tip
vertex), which isolates the fitter from the tip detector.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np

from autolabel import fit, losses, tips
from autolabel.rig import Rig, load_rig

VIEWS = ("rear", "top")
DEFAULT_AXIS = np.array([0.0, 1.0, 0.0])  # fingers point up the screen when the views say nothing
FALLBACK_THETA_PX = 40.0


@dataclass
class Targets:
    """What a fit needs for one session, before the initial poses are scored."""

    views: losses.ViewTargets  # (N, 2, ...)
    tips_uv: np.ndarray  # (N, 2, 2) px, NaN where not found
    axes_uv: np.ndarray  # (N, 2, 2) unit, NaN where not found
    ok: np.ndarray  # (N,) both views found a tip
    tip_px_error: np.ndarray  # (N, 2) px, detected tip vs projected tip vertex


def read_masks(session: Path, stem: str) -> dict[str, np.ndarray]:
    out = {}
    for v in VIEWS:
        m = cv2.imread(str(Path(session) / "masks" / v / f"{stem}.png"), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise FileNotFoundError(f"{session}/masks/{v}/{stem}.png")
        out[v] = m > 0
    return out


def build_targets(
    truth, rig: Rig, mesh, loss_settings: losses.LossSettings, sigma: float, window: int,
    source: str = "detected",
) -> Targets:
    """Per-frame targets of a synthetic session (see the module docstring for ``source``)."""
    n = len(truth.stems)
    tips_uv = np.full((n, 2, 2), np.nan)
    axes_uv = np.full((n, 2, 2), np.nan)
    ok = np.zeros(n, bool)
    views = []
    for i, stem in enumerate(truth.stems):
        if source == "detected":
            res, _ = tips.detect_tips(read_masks(truth.path, stem), rig, truth.hand, truth.digit, mesh.length_mm)
            refined = [res[v].refined for v in VIEWS]
            full = [res[v].mask for v in VIEWS]
            found = [res[v].tip_uv if res[v].ok else None for v in VIEWS]
            theta = [res[v].theta_px if res[v].ok else FALLBACK_THETA_PX for v in VIEWS]
            axes = [res[v].axis_uv for v in VIEWS]
            on_vertex = [res[v].on_vertex for v in VIEWS]
        elif source == "truth":
            refined = [truth.distal_mask[i, j] for j in range(2)]
            full = [None, None]  # the distal masks are exact: nothing is uncertain
            on_vertex = [True, True]  # the projected tip vertex itself
            found = [truth.tip_2d[i, j] if truth.present[i] else None for j in range(2)]
            theta = [tips.default_theta(rig[v], mesh.length_mm, tip_mm=truth.tip[i]) if truth.present[i]
                     else FALLBACK_THETA_PX for v in VIEWS]
            axes = []
            for j in range(2):
                c, a = tips.principal_axis(refined[j])
                if found[j] is not None and np.all(np.isfinite(a)) and a @ (found[j] - c) < 0:
                    a = -a
                axes.append(a)
        else:
            raise ValueError(f"source must be 'detected' or 'truth', got {source!r}")
        per_view = []
        for j in range(2):
            if found[j] is not None:
                tips_uv[i, j] = found[j]
                axes_uv[i, j] = axes[j]
            per_view.append(losses.prepare_view(refined[j], found[j], theta[j], window, loss_settings, sigma,
                                                full_mask=full[j], tip_on_vertex=on_vertex[j]))
        ok[i] = all(f is not None for f in found) and np.all(np.isfinite(axes_uv[i]))
        views.append(fit.stack(per_view))
    err = np.linalg.norm(tips_uv - truth.tip_2d, axis=-1)
    return Targets(fit.stack(views), tips_uv, axes_uv, ok, err)


def init_frames(targets: Targets, rig: Rig, mesh_arrays, settings: fit.FitSettings) -> fit.FrameTargets:
    """Geometric initial poses and the :class:`autolabel.fit.FrameTargets` of a session."""
    cams = rig.stacked(VIEWS)
    init, init_loss = fit.geometric_init(
        mesh_arrays, [rig[v] for v in VIEWS], cams, targets.views, np.nan_to_num(targets.tips_uv),
        np.nan_to_num(targets.axes_uv), targets.ok, DEFAULT_AXIS, settings, return_loss=True,
    )
    return fit.FrameTargets(targets.views, init, jnp.asarray(targets.ok), init_loss)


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
