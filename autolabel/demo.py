"""The built-in demo: a synthetic session labelled end to end and checked against its truth."""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import synth
from .datasets import load
from .label import LabelSettings, label_sessions
from .report import inspect_dataset


@dataclass(frozen=True)
class DemoReport:
    """Paths written and the accuracy of the labels against the synthetic ground truth."""

    session: Path
    dataset: Path
    overlay: Path | None
    report: Path | None
    frames: int
    accepted: int
    tip_error_mm: np.ndarray  # accepted frames
    rotation_error_deg: np.ndarray
    axis_error_deg: np.ndarray
    seconds: float

    def summary(self) -> str:
        """Return the report as lines of text: paths, frame counts, errors and time."""
        e, r = self.tip_error_mm, self.rotation_error_deg
        lines = [
            f"session   {self.session}",
            f"dataset   {self.dataset}",
            f"overlay   {self.overlay}" if self.overlay else "overlay   (not written)",
            f"report    {self.report}" if self.report else "",
            f"frames    {self.frames} ({self.accepted} accepted)",
        ]
        if len(e):
            lines += [
                f"tip error vs ground truth (accepted): median {np.median(e):.2f} mm, "
                f"p95 {np.percentile(e, 95):.2f} mm, max {e.max():.2f} mm",
                f"axis error (accepted): median {np.median(self.axis_error_deg):.2f}°, "
                f"p95 {np.percentile(self.axis_error_deg, 95):.2f}° (the phalanx direction)",
                f"rotation error (accepted): median {np.median(r):.2f}°, p95 {np.percentile(r, 95):.2f}° "
                "(includes roll about the axis, which silhouettes barely show)",
            ]
        lines.append(f"time      {self.seconds:.1f} s")
        return "\n".join(line for line in lines if line)


def rotation_error_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Compute the geodesic angle between rotation stacks ``(N, 3, 3)``, in degrees."""
    c = (np.trace(np.einsum("nji,njk->nik", Ra, Rb), axis1=1, axis2=2) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def run_demo(
    out_dir="autolabel-demo",
    n_frames: int = 48,
    hand: str = "right",
    digit: str = "index",
    noise: bool = True,
    settings: LabelSettings = LabelSettings(),
    progress: bool = True,
) -> DemoReport:
    """Synthesise a session, label it, draw a few fits and compare with the ground truth.

    Writes ``OUT/session/`` (the synthetic capture, DESIGN.md's input contract),
    ``OUT/demo.parquet/`` (the dataset), ``OUT/overlay.png`` and ``OUT/inspect/index.html``.
    An existing ``OUT`` is replaced.
    """
    t0 = time.perf_counter()
    out = Path(out_dir)
    for sub in ("session", "demo.parquet", "inspect"):
        shutil.rmtree(out / sub, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    truth = synth.make_session(
        out / "session", hand, digit, "tap", n_frames, noise=synth.MaskNoise() if noise else None,
        no_finger_frames=2, rgb=True,
    )
    dataset = out / "demo.parquet"
    rep = label_sessions([truth.path], dataset, settings, progress=progress)
    d = load(dataset)
    order = {s: i for i, s in enumerate(truth.stems)}
    idx = np.array([order[f] for f in d["frame"]])
    acc = d["accepted"].astype(bool)
    tip_err = np.linalg.norm(d["tip"][acc] - truth.tip[idx[acc]], axis=1)
    rot_err = rotation_error_deg(d["rotation"][acc].astype(np.float64), truth.rotation[idx[acc]])
    cos = np.sum(d["rotation"][acc][:, :, 0] * truth.rotation[idx[acc]][:, :, 0], axis=1)
    axis_err = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    overlay = None
    report = inspect_dataset(dataset, out / "inspect", worst=6)
    sheets = sorted((out / "inspect").glob("*sheet*.png"))
    if sheets:
        overlay = out / "overlay.png"
        shutil.copyfile(sheets[0], overlay)
    return DemoReport(truth.path, dataset, overlay, report, rep.frames, rep.accepted, tip_err, rot_err, axis_err,
                      time.perf_counter() - t0)
