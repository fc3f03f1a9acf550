"""Matplotlib figures of a dataset's fits: one row's views, quality over time and overall, tips.

Figures are :class:`matplotlib.figure.Figure` objects, built without pyplot, so nothing here
needs a display or touches a notebook's backend. Accepted rows are drawn in
:data:`ACCEPTED_COLOUR`, rejected ones in :data:`REJECTED_COLOUR`.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle

from ..conventions import VIEWS
from ..rig import PhoneGeometry
from ._fits import Fits, _fmt, fitted_rows, frame_layers, row_caption, select_frames
from ._overlay import MASK_RGB, SILHOUETTE_RGB, TIP_EST_RGB, TIP_PROJ_RGB, crop_box, draw_layers

__all__ = [
    "ACCEPTED_COLOUR", "QUALITY_FIGURES", "REJECTED_COLOUR", "draw_phone", "fit_figure", "plot_histograms",
    "plot_timeline", "plot_trajectory",
]

ACCEPTED_COLOUR = "tab:blue"
REJECTED_COLOUR = "tab:red"
#: The per-row quality figures that :func:`plot_histograms` shows.
QUALITY_FIGURES = ("iou_rear", "iou_top", "tip_error_2d_rear", "tip_error_2d_top", "loss", "steps")


def _mpl(rgb) -> tuple[float, float, float]:
    """Convert an RGB ``uint8`` triple to matplotlib's [0, 1] floats."""
    r, g, b = (x / 255 for x in rgb)
    return r, g, b


def _legend_handles() -> list:
    return [
        Patch(color=_mpl(MASK_RGB), alpha=0.6, label="target mask"),
        Line2D([], [], color=_mpl(SILHOUETTE_RGB), label="fitted silhouette (0.5)"),
        Line2D([], [], color=_mpl(TIP_EST_RGB), marker="+", ls="", markersize=10, label="2D tip (detected)"),
        Line2D([], [], color=_mpl(TIP_PROJ_RGB), marker="o", ls="", label="3D tip projected"),
    ]


def fit_figure(fits: Fits, frame, scale: int = 2, truth_tip=None) -> Figure:
    """Draw one row's two views with the fit's layers: whole views above, crops around the finger below.

    Parameters
    ----------
    fits : Fits
        From :func:`~autolabel.report.load_fits`.
    frame : int, str or (str, str)
        Row number, ``(session, frame)``, ``"session/frame"`` or a frame stem
        (:func:`~autolabel.report.select_frames`; the first match).
    scale : int
        Upscaling of the whole views; the crops are drawn ``256 · scale`` px wide.
    truth_tip : ``(3,)`` array, optional
        The true tip (mm), printed beside the fitted one with the distance between them.

    Returns
    -------
    Figure
        Four image axes (rear, top; whole, zoomed), the row's caption as the title.
    """
    i = int(frame) if isinstance(frame, (int, np.integer)) else select_frames(fits.arrays, [frame])[0]
    row = fits.row(i)
    layers = frame_layers(fits, i)
    fig = Figure(figsize=(9, 9.5), layout="constrained")
    axes = fig.subplots(2, 2)
    for k, v in enumerate(VIEWS):
        axes[0, k].imshow(draw_layers(layers[v], scale))
        axes[0, k].set_title(v)
        box = crop_box(layers[v])
        axes[1, k].imshow(draw_layers(layers[v], box=box, size_px=256 * scale))
        axes[1, k].set_title(f"{v}, zoom: u {box[0]}–{box[0] + box[2]}, v {box[1]}–{box[1] + box[2]}", fontsize=8)
        for ax in axes[:, k]:
            ax.set_axis_off()
    title = "\n".join(row_caption(row))
    tip = row["tip"]
    if np.all(np.isfinite(tip)):
        title += f"\ntip ({tip[0]:.1f}, {tip[1]:.1f}, {tip[2]:.1f}) mm"
        if truth_tip is not None:
            title += (f"; truth ({truth_tip[0]:.1f}, {truth_tip[1]:.1f}, {truth_tip[2]:.1f}), "
                      f"error {np.linalg.norm(tip - truth_tip):.2f} mm")
    fig.suptitle(title, fontsize=9)
    fig.legend(handles=_legend_handles(), loc="outside lower center", ncol=4, fontsize=8, frameon=False)
    return fig


def _mark_rejected(ax, x, y, accepted) -> None:
    ax.plot(x[accepted], y[accepted], "o", ms=3, color=ACCEPTED_COLOUR, ls="")
    ax.plot(x[~accepted], y[~accepted], "x", ms=4, color=REJECTED_COLOUR, ls="")


def plot_timeline(arrays: Mapping[str, np.ndarray], session: str, quality: Mapping | None = None) -> Figure:
    """Plot loss, IoU (rear, top), steps and tip (x, y, z) over the frame index of one session.

    Accepted rows are dots, rejected ones crosses, rows never fitted grey bands; the minimum
    IoU is a dotted line. The tip panel draws the labels as lines and each frame's own fit
    (``tip_fit``, before temporal smoothing) as faint dots.

    Parameters
    ----------
    arrays : mapping of arrays
        Dataset arrays (:attr:`~autolabel.report.Fits.arrays`).
    session : str
        The session to plot.
    quality : mapping, optional
        The acceptance thresholds (:attr:`~autolabel.report.Fits.quality`); ``min_iou`` is drawn.

    Returns
    -------
    Figure
        Four panels sharing the frame axis.
    """
    quality = quality or {}
    sel = arrays["session"] == session
    order = np.argsort(arrays["index"][sel])
    idx = arrays["index"][sel][order]

    def get(name: str) -> np.ndarray:
        return arrays[name][sel][order]

    acc = get("accepted")
    fig = Figure(figsize=(9, 9), layout="constrained")
    axes = fig.subplots(4, 1, sharex=True)
    loss = get("loss")
    axes[0].plot(idx, loss, "-", color="0.7", lw=1)
    _mark_rejected(axes[0], idx, loss, acc)
    if np.any(np.isfinite(loss) & (loss > 0)):
        axes[0].set_yscale("log")
    axes[0].set_ylabel("loss")
    for name, style in (("iou_rear", "-"), ("iou_top", "--")):
        axes[1].plot(idx, get(name), style, lw=1, label=name.split("_")[1])
    if "min_iou" in quality:
        axes[1].axhline(quality["min_iou"], color=REJECTED_COLOUR, ls=":", lw=1, label=f"min {quality['min_iou']}")
    axes[1].set_ylabel("IoU")
    axes[1].legend(fontsize=8, loc="lower left")
    steps = get("steps").astype(float)
    axes[2].bar(idx, steps, color=np.where(acc, ACCEPTED_COLOUR, REJECTED_COLOUR), width=0.8)
    axes[2].set_ylabel("steps")
    tip = get("tip")
    raw = get("tip_fit") if "tip_fit" in arrays else tip
    for c, name in enumerate("xyz"):
        (line,) = axes[3].plot(idx, tip[:, c], "-", lw=1, label=name)
        # Each frame's own fit, where temporal smoothing moved the label away from it.
        axes[3].plot(idx, raw[:, c], ".", ms=3, alpha=0.5, color=line.get_color())
        axes[3].plot(idx[~acc], tip[~acc, c], "x", ms=4, color=REJECTED_COLOUR)
    axes[3].set_ylabel("tip (mm): label, · fit")
    axes[3].set_xlabel("frame index")
    axes[3].legend(fontsize=8, ncol=3, loc="best")
    unfitted = idx[~fitted_rows({"loss": loss, "tip": tip})]
    for ax in axes:
        ax.grid(alpha=0.3)
        for k in unfitted:
            ax.axvspan(k - 0.5, k + 0.5, color="0.88", lw=0, zorder=0)
    fig.suptitle(f"session {session}: {int(acc.sum())}/{len(acc)} accepted (red x = rejected, grey = not fitted)",
                 fontsize=10)
    return fig


def plot_histograms(
    arrays: Mapping[str, np.ndarray], quality: Mapping | None = None, max_steps: int | None = None,
) -> Figure:
    """Plot histograms of the quality figures (:data:`QUALITY_FIGURES`) of the fitted rows.

    Accepted and rejected rows are stacked; thresholds are vertical lines.

    Parameters
    ----------
    arrays : mapping of arrays
        Dataset arrays.
    quality : mapping, optional
        The acceptance thresholds: ``min_iou`` is drawn on the IoUs, ``max_tip_error_px`` on
        the 2D tip errors.
    max_steps : int, optional
        The solver's step limit over all stages, drawn on the steps.

    Returns
    -------
    Figure
        One panel per quality figure.
    """
    quality = quality or {}
    fitted = fitted_rows(arrays)
    acc = arrays["accepted"]
    fig = Figure(figsize=(11, 6.5), layout="constrained")
    axes = fig.subplots(2, 3).ravel()
    thresholds = {
        "iou_rear": quality.get("min_iou"), "iou_top": quality.get("min_iou"),
        "tip_error_2d_rear": quality.get("max_tip_error_px"), "tip_error_2d_top": quality.get("max_tip_error_px"),
        "steps": max_steps,
    }
    for ax, name in zip(axes, QUALITY_FIGURES, strict=True):
        x = arrays[name][fitted].astype(float)
        a = acc[fitted]
        ok = np.isfinite(x)
        th = thresholds.get(name)
        if ok.any():
            lo, hi = np.min(x[ok]), np.max(x[ok])
            if th is not None:
                lo, hi = min(lo, th), max(hi, th)
            bins = np.linspace(lo, hi if hi > lo else lo + 1, 21)
            ax.hist([x[ok & a], x[ok & ~a]], bins=bins, stacked=True, color=[ACCEPTED_COLOUR, REJECTED_COLOUR],
                    label=["accepted", "rejected"])
        if th is not None:
            ax.axvline(th, color="k", ls="--", lw=1.2, label=f"threshold {th:g}")
        ax.set_title(f"{name} (median {_fmt(np.nanmedian(x) if ok.any() else np.nan)})", fontsize=9)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.suptitle(f"quality of {int(fitted.sum())} fitted rows", fontsize=10)
    return fig


def draw_phone(ax, plane: str = "xy", phone: PhoneGeometry = PhoneGeometry()) -> None:
    """Draw the phone's outline in a 2D projection of the phone frame.

    Parameters
    ----------
    ax : matplotlib Axes
        Where to draw.
    plane : {"xy", "yz"}
        ``"xy"``: seen from the front (body, screen, front camera); ``"yz"``: seen from the
        side (the body's section, ``z`` from ``−thickness_mm`` to 0, the screen, and the top
        mirror at ``z = top_mirror_z_mm``).
    phone : PhoneGeometry
        The phone; default the paper's.
    """
    pw, ph = phone.body_mm
    screen = phone.screen_corners_mm
    (sx0, sy0, _), (sx1, sy1, _) = screen.min(0), screen.max(0)
    if plane == "xy":
        ax.add_patch(Rectangle((-pw / 2, -ph), pw, ph, fill=False, ec="0.2", lw=1.5, label="phone"))
        ax.add_patch(Rectangle((sx0, sy0), sx1 - sx0, sy1 - sy0, fc="0.9", ec="0.5", lw=1, label="screen"))
        ax.plot(*phone.front_camera_mm[:2], "ks", ms=4, label="front camera")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
    elif plane == "yz":
        d = phone.thickness_mm
        ax.add_patch(Rectangle((-ph, -d), ph, d, fc="0.85", ec="0.2", lw=1.5, label="phone"))
        ax.plot([sy0, sy1], [0, 0], "-", color="0.5", lw=3, label="screen")
        z = phone.top_mirror_z_mm
        ax.axhline(z, color="0.6", ls=":", lw=1, label=f"top mirror z = {z:g}")
        ax.set_xlabel("y (mm)")
        ax.set_ylabel("z (mm)")
    else:
        raise ValueError(f"plane must be 'xy' or 'yz', got {plane!r}")
    ax.set_aspect("equal")


def plot_trajectory(arrays: Mapping[str, np.ndarray], phone: PhoneGeometry = PhoneGeometry()) -> Figure:
    """Plot the fitted tips in the phone frame, seen from the front (x–y) and the side (y–z).

    Parameters
    ----------
    arrays : mapping of arrays
        Dataset arrays; each session's accepted tips are joined in frame order.
    phone : PhoneGeometry
        The phone drawn under the tips (:func:`draw_phone`); default the paper's.

    Returns
    -------
    Figure
        Two panels, the phone's outline in each.
    """
    fitted = fitted_rows(arrays)
    acc = arrays["accepted"] & fitted
    rej = ~arrays["accepted"] & fitted
    tip = arrays["tip"]
    fig = Figure(figsize=(11, 6), layout="constrained")
    ax_xy, ax_yz = fig.subplots(1, 2, width_ratios=[1, 1.6])
    draw_phone(ax_xy, "xy", phone)
    draw_phone(ax_yz, "yz", phone)
    for s in dict.fromkeys(arrays["session"].tolist()):
        m = acc & (arrays["session"] == s)
        order = np.argsort(arrays["index"][m])
        ax_xy.plot(tip[m][order, 0], tip[m][order, 1], "-", lw=0.6, color="0.6")
        ax_yz.plot(tip[m][order, 1], tip[m][order, 2], "-", lw=0.6, color="0.6")
    for sel, colour, mk, label in ((acc, ACCEPTED_COLOUR, "o", "accepted"), (rej, REJECTED_COLOUR, "x", "rejected")):
        ax_xy.plot(tip[sel, 0], tip[sel, 1], mk, ms=3.5, color=colour, ls="", label=f"{label} ({int(sel.sum())})")
        ax_yz.plot(tip[sel, 1], tip[sel, 2], mk, ms=3.5, color=colour, ls="", label=label)
    pw, ph = phone.body_mm
    ax_xy.set_xlim(-pw / 2 - 10, pw / 2 + 10)
    ax_xy.set_ylim(-ph - 10, 10)
    ax_yz.set_xlim(-ph - 10, 10)
    zmax = max(phone.top_mirror_z_mm + 5, float(np.nanmax(tip[fitted, 2])) + 5 if fitted.any() else 0)
    ax_yz.set_ylim(-phone.thickness_mm - 5, zmax)
    ax_xy.set_title("top (x–y)")
    ax_yz.set_title("side (y–z)")
    ax_xy.legend(fontsize=7, loc="lower left")
    ax_yz.legend(fontsize=7, loc="upper left")
    for ax in (ax_xy, ax_yz):
        ax.grid(alpha=0.3)
    fig.suptitle("fingertip trajectory, phone frame", fontsize=10)
    return fig
