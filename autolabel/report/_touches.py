"""The touches section of a dataset's page: how its labels agree with the phone's touch log."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from matplotlib.figure import Figure

from ..touches import TouchSummary, summarize_touches
from ._fits import fitted_rows
from ._plots import ACCEPTED_COLOUR, REJECTED_COLOUR

__all__ = ["has_touches", "plot_touches", "touch_summary"]


def _touched(arrays: Mapping[str, np.ndarray]) -> np.ndarray:
    """``(N,)`` fitted rows with a touch error (a touch down at their frame)."""
    if "touch_error_mm" not in arrays:
        return np.zeros(len(arrays["loss"]), bool)
    return fitted_rows(arrays) & np.isfinite(arrays["touch_error_mm"])


def has_touches(arrays: Mapping[str, np.ndarray]) -> bool:
    """Whether any fitted row of the dataset has a touch down (older datasets have no touch columns)."""
    return bool(_touched(arrays).any())


def touch_summary(arrays: Mapping[str, np.ndarray]) -> TouchSummary:
    """Summarize the touch errors and heights of the fitted rows with a touch down (:func:`has_touches`)."""
    m = _touched(arrays)
    return summarize_touches(arrays["touch_error_mm"][m], arrays["touch_height_mm"][m], arrays["accepted"][m])


def plot_touches(arrays: Mapping[str, np.ndarray], quality: Mapping | None = None) -> Figure:
    """Plot the labels' touch errors and heights at contact: histograms, and both over the frame index.

    Parameters
    ----------
    arrays : mapping of arrays
        Dataset arrays with the touch columns (:func:`has_touches`).
    quality : mapping, optional
        The acceptance thresholds: ``max_touch_error_mm`` and ``max_touch_height_mm`` are drawn.

    Returns
    -------
    Figure
        Histograms of the touch error (in the screen's plane) and of the contact point's height
        above the screen, accepted and rejected rows stacked; then each session's errors and
        heights over its frame index (dots accepted, crosses rejected).
    """
    quality = quality or {}
    m = _touched(arrays)
    acc = arrays["accepted"][m]
    fig = Figure(figsize=(11, 7), layout="constrained")
    grid = fig.subplots(2, 2)
    axes, over_time = grid[0], grid[1]
    for k, (name, label, th) in enumerate((
        ("touch_error_mm", "touch error (mm, in the screen's plane)", quality.get("max_touch_error_mm")),
        ("touch_height_mm", "height above the screen at contact (mm)", quality.get("max_touch_height_mm")),
    )):
        x = arrays[name][m].astype(float)
        lo, hi = float(x.min()), float(x.max())
        if th is not None:
            lo, hi = min(lo, -th if k else 0.0), max(hi, th)
        bins = np.linspace(lo, hi if hi > lo else lo + 1, 21)
        axes[k].hist([x[acc], x[~acc]], bins=bins, stacked=True, color=[ACCEPTED_COLOUR, REJECTED_COLOUR],
                     label=["accepted", "rejected"])
        for t in ((th,) if not k else (-th, th)) if th is not None else ():
            axes[k].axvline(t, color="k", ls="--", lw=1.2)
        axes[k].set_title(f"{label}, median {np.median(x):.2f}", fontsize=9)
        axes[k].legend(fontsize=7)
        ax = over_time[k]
        for s in dict.fromkeys(arrays["session"][m].tolist()):
            sel = arrays["session"][m] == s
            idx = arrays["index"][m][sel]
            order = np.argsort(idx)
            ax.plot(idx[order], x[sel][order], "-", lw=0.6, color="0.6")
            ok = acc[sel]
            ax.plot(idx[ok], x[sel][ok], "o", ms=3, color=ACCEPTED_COLOUR)
            ax.plot(idx[~ok], x[sel][~ok], "x", ms=4, color=REJECTED_COLOUR)
        ax.axhline(0.0, color="0.3", lw=0.8)
        ax.set_xlabel("frame index")
        ax.set_ylabel(label.split(" (")[0] + " (mm)")
        for a in (axes[k], ax):
            a.grid(alpha=0.3)
    fig.suptitle(f"labels against the phone's touches: {int(m.sum())} fitted frames with a touch down", fontsize=10)
    return fig
