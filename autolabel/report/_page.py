"""The inspection page of a dataset: contact sheets, plots and one static ``index.html``."""

from __future__ import annotations

import html
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ..conventions import VIEWS
from ..datasets._writer import safe_name
from ..io import write_png
from ..meshes import Mesh
from ._fits import Fits, _fmt, fitted_rows, frame_overlays, load_fits, row_caption, select_frames, worst_frames
from ._overlay import MASK_RGB, SILHOUETTE_RGB, TIP_PROJ_RGB, contact_sheet
from ._plots import QUALITY_FIGURES, plot_histograms, plot_timeline, plot_trajectory
from ._touches import has_touches, plot_touches, touch_summary

__all__ = ["inspect_dataset"]

_TABLE_COLUMNS = ("session", "frame", "index", "accepted", "loss", "steps", "iou_rear", "iou_top",
                  "tip_error_2d_rear", "tip_error_2d_top", "reason")

_CSS = """body{font-family:sans-serif;margin:1.5em;max-width:1400px}img{max-width:100%;border:1px solid #ccc}
table{border-collapse:collapse;font-size:12px;margin:.5em 0}td,th{border:1px solid #ccc;padding:2px 6px}
tr.rej td{background:#fde8e8}.legend span{display:inline-block;margin-right:1.5em}.note{color:#a33}"""

#: Figures are written at this resolution (dots per inch).
_DPI = 90


def _hex(rgb) -> str:
    r, g, b = rgb
    return f"#{r:02x}{g:02x}{b:02x}"


def _rows_table(arrays: Mapping[str, np.ndarray], rows: Sequence[int]) -> str:
    """Tabulate ``rows`` (:data:`_TABLE_COLUMNS`), rejected rows shaded."""
    head = "".join(f"<th>{html.escape(c)}</th>" for c in _TABLE_COLUMNS)
    body = []
    for i in rows:
        cells = []
        for c in _TABLE_COLUMNS:
            v = arrays[c][i]
            if c == "loss":
                text = _fmt(v, ".1f")
            elif isinstance(v, (np.floating, float)):
                text = _fmt(v)
            else:
                text = str(v)
            cells.append(f"<td>{html.escape(text)}</td>")
        cls = "" if bool(arrays["accepted"][i]) else ' class="rej"'
        body.append(f"<tr{cls}>{''.join(cells)}</tr>")
    return f"<table><tr>{head}</tr>{''.join(body)}</table>"


def _median(values: np.ndarray) -> str:
    values = np.asarray(values, float)
    finite = values[np.isfinite(values)]
    return _fmt(np.median(finite) if len(finite) else np.nan)


def _summary_table(arrays: Mapping[str, np.ndarray], sessions: Sequence[str], min_iou: Mapping[str, object]) -> str:
    """Tabulate each session's row counts, the IoU threshold applied and median quality figures of its fitted rows."""
    head = ("<tr><th>session</th><th>min IoU</th><th>rows</th><th>fitted</th><th>accepted</th>"
            "<th>median IoU rear/top</th><th>median tip err rear/top (px)</th><th>median loss</th>"
            "<th>median steps</th></tr>")
    body = []
    fitted_all = fitted_rows(arrays)
    for s in sessions:
        m = arrays["session"] == s
        f = m & fitted_all
        med = {name: _median(arrays[name][f]) for name in QUALITY_FIGURES}
        body.append(
            f"<tr><td>{html.escape(s)}</td><td>{min_iou[s]}</td><td>{int(m.sum())}</td><td>{int(f.sum())}</td>"
            f"<td>{int((m & arrays['accepted']).sum())}</td><td>{med['iou_rear']} / {med['iou_top']}</td>"
            f"<td>{med['tip_error_2d_rear']} / {med['tip_error_2d_top']}</td><td>{med['loss']}</td>"
            f"<td>{med['steps']}</td></tr>"
        )
    return f"<table>{head}{''.join(body)}</table>"


def _legend(zoom: bool) -> str:
    """Say what a sheet's layers, cells and captions show."""
    return (
        "<p class='legend'>"
        f"<span style='color:{_hex(MASK_RGB)}'>■ target (refined) mask</span>"
        f"<span style='color:{_hex(SILHOUETTE_RGB)}'>▭ fitted silhouette, 0.5 level (our rasterizer)</span>"
        # A darker yellow than the cross's, legible on white.
        "<span style='color:#b8a000'>✚ detected 2D tip</span>"
        f"<span style='color:{_hex(TIP_PROJ_RGB)}'>● projected 3D tip</span>"
        + ("  Each cell: rear | top, cropped around the finger" if zoom else "  Each cell: rear | top")
        + "; caption: session/frame #index, loss, steps, IoU rear/top, tip error rear/top, reason.</p>"
    )


def inspect_dataset(
    dataset,
    out_dir,
    frames: Sequence | None = None,
    worst: int = 12,
    session: str | None = None,
    mesh: Mesh | Mapping[str, Mesh] | None = None,
    zoom: bool = True,
    cols: int = 3,
) -> Path:
    """Write contact sheets, quality plots and ``index.html`` for a labelled dataset.

    The files are those listed in :mod:`autolabel.report`; existing files of the same names
    in ``out_dir`` are replaced.

    Parameters
    ----------
    dataset : str or Path
        Dataset directory or parquet file.
    out_dir : str or Path
        Output folder, created if missing.
    frames : sequence, optional
        Frames to show: ``(session, frame)`` pairs, ``"session/frame"`` or frame stems
        (:func:`~autolabel.report.select_frames`), on one sheet. Default: the ``worst``
        frames of each group of :func:`~autolabel.report.worst_frames` (highest loss,
        lowest IoU, rejected), a sheet per group.
    worst : int
        How many frames per group when ``frames`` is None.
    session : str, optional
        Inspect only this session's rows.
    mesh : Mesh or mapping, optional
        The phalanx mesh (or ``{digit: Mesh}``) when the dataset's is not a built-in one.
    zoom : bool
        Sheets show 256 px crops around the finger (:func:`~autolabel.report.crop_box`);
        False shows the whole views.
    cols : int
        Cells per sheet row.

    Returns
    -------
    Path
        ``out_dir/index.html``.

    Examples
    --------
    >>> page = inspect_dataset("out/DATASET.parquet", "out/inspect")   # doctest: +SKIP
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fits = load_fits(dataset, mesh, session)
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>autolabel inspect: "
             f"{html.escape(str(fits.path.name))}</title><style>{_CSS}</style></head><body>",
             f"<h1>Fits of {html.escape(str(fits.path))}</h1>"]
    if len(fits) == 0:
        parts.append("<p>The dataset has no rows.</p>")
    else:
        parts += _body(fits, out, frames, worst, zoom, cols)
    parts.append("</body></html>")
    page = out / "index.html"
    page.write_text("\n".join(parts), encoding="utf-8")
    return page


def _body(fits: Fits, out: Path, frames: Sequence | None, worst: int, zoom: bool, cols: int) -> list[str]:
    """Write the sheets and plots of a non-empty dataset into ``out``; return the page's body."""
    a = fits.arrays
    groups = {"selected": select_frames(a, frames)} if frames is not None else worst_frames(a, worst)
    # Rendered once per row, whatever groups it is in.
    drawn: dict[int, dict[str, np.ndarray]] = {}
    sheets = []
    for name, rows in groups.items():
        cells = []
        for i in rows:
            if i not in drawn:
                drawn[i] = frame_overlays(fits, i, zoom=zoom)
            cells.append(([drawn[i][v] for v in VIEWS], row_caption(fits.row(i)), bool(a["accepted"][i])))
        file = f"sheet_{safe_name(name.replace(' ', '_'))}.png"
        write_png(out / file, contact_sheet(cells, cols))
        sheets.append((name, file, rows))

    max_steps = None
    fit_settings = fits.meta.get("settings", {}).get("fit", {})
    if "max_steps" in fit_settings:
        # Each stage may take max_steps; a second one runs unless beta_final is None.
        stages = 1 if fit_settings.get("beta_final", 0.0) is None else 2
        max_steps = int(fit_settings["max_steps"]) * stages
    plots = []
    for s in fits.sessions:
        file = f"timeline_{safe_name(s)}.png"
        plot_timeline(a, s, fits.quality_for(s)).savefig(out / file, dpi=_DPI)
        plots.append((f"session {s} over time", file))
    # The histograms share one threshold line: the sessions' own where their masks all came from one source.
    applied = {s: fits.quality_for(s) for s in fits.sessions}
    one_source = len({fits.segmented(s) is True for s in fits.sessions}) == 1
    hist = plot_histograms(a, applied[fits.sessions[0]] if one_source else fits.quality, max_steps)
    hist.savefig(out / "histograms.png", dpi=_DPI)
    plots.append(("quality figures", "histograms.png"))
    plot_trajectory(a, fits.phone).savefig(out / "trajectory.png", dpi=_DPI)
    plots.append(("tip trajectory", "trajectory.png"))
    if has_touches(a):
        plot_touches(a, fits.quality).savefig(out / "touches.png", dpi=_DPI)
        plots.append(("touches: labels against the phone's touch log", "touches.png"))

    q = fits.quality
    parts = [
        f"<p>{len(fits)} rows, {int(fitted_rows(a).sum())} fitted, {int(a['accepted'].sum())} accepted. Thresholds: "
        f"IoU ≥ {q.get('min_iou', '?')} ({q.get('min_iou_segmented', q.get('min_iou', '?'))} on masks autolabel "
        f"segmented), 2D tip error ≤ {q.get('max_tip_error_px', '?')} px, "
        f"jump ≤ {q.get('max_jump_mm', '?')} mm/frame at 30 fps. "
        f"Version {html.escape(str(fits.meta.get('version', '?')))}.</p>",
        _summary_table(a, fits.sessions, {s: applied[s].get("min_iou", "?") for s in fits.sessions}),
        _legend(zoom),
    ]
    scales = {s: fits.finger_scale(s) for s in fits.sessions}
    if any(v != 1.0 for v in scales.values()):
        parts.append("<p>Finger scale (the mesh's size the poses refer to): "
                     + ", ".join(f"{html.escape(s)} {v:.3f}" for s, v in scales.items()) + ".</p>")
    if has_touches(a):
        parts.append(f"<p>{html.escape(touch_summary(a).line())}.</p>")
    parts += [f"<p class='note'>{html.escape(t)}</p>" for t in dict.fromkeys(fits.notes)]
    for name, file, rows in sheets:
        parts += [f"<h2>{html.escape(name)} ({len(rows)})</h2>",
                  f"<a href='{file}'><img src='{file}' alt='{html.escape(name)}'></a>", _rows_table(a, rows)]
    for title, file in plots:
        parts += [f"<h2>{html.escape(title)}</h2>", f"<img src='{file}' alt='{html.escape(title)}'>"]
    return parts
