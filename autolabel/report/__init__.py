"""Looking at fits: overlays, contact sheets, quality plots, one static HTML page, the rig in 3D.

The entry point is :func:`inspect_dataset` (what ``autolabel inspect`` calls). It reads a
labelled dataset (DESIGN.md's output contract) and writes into ``out_dir``::

    index.html              one static page; every image is a relative link
    sheet_<group>.png       contact sheets: both views of each chosen frame
    timeline_<session>.png  loss, IoU (rear, top), steps and tip x, y, z over the frame index
    histograms.png          the quality figures, the acceptance thresholds as vertical lines
    trajectory.png          3D tips in the phone frame, top (x–y) and side (y–z) projections
    touches.png             where the sessions have touches: touch errors and heights at
                            contact, histograms and over the frame index

A contact-sheet cell shows, side by side, each view image of a row with four layers
(:func:`draw_fit_overlay`):

* the **target** mask (the refined distal-phalanx mask the fit was given): a green tint;
* the **fitted silhouette**, rendered by our own rasterizer
  (:func:`autolabel.rasterizer.render_silhouette`, windows tiled over the view) from the
  row's pose and the dataset's mesh, thresholded at 0.5: a magenta outline;
* the **estimated 2D tip** of the row (``tip_2d_<view>``, what tip detection found): a
  yellow cross;
* the **projected 3D tip** (the row's ``tip`` through the view's camera,
  :func:`autolabel.geometry.project_points`): a cyan dot.

A good fit has the magenta outline on the green tint's border and the cyan dot in the yellow
cross. Sheets show 256 px crops around the finger (:func:`crop_box`); :func:`fit_figure`
shows the whole views and the crops. Cameras come from the dataset's metadata (per session),
falling back on the session's ``rig.json``; the mesh from the metadata's ``mesh`` entry,
rebuilt by :func:`autolabel.meshes.builtin` when it is a built-in one (checked by its vertex
hash), else given by the caller. Without a mesh the silhouette layer is left out and the page
says so. The phone drawn under the tips is the rig's (:class:`autolabel.rig.PhoneGeometry`).

Figures are :class:`matplotlib.figure.Figure` objects, built without pyplot, so this package
works headless and leaves a notebook's backend alone. :func:`rig_figure` draws a calibrated
rig's virtual cameras and the mirrors they imply (:func:`mirror_planes`).
"""

from ._fits import (
    Fits,
    dataset_mesh,
    fitted_rows,
    fitted_silhouette,
    frame_layers,
    frame_overlays,
    load_fits,
    row_caption,
    select_frames,
    worst_frames,
)
from ._overlay import (
    MASK_RGB,
    SILHOUETTE_RGB,
    TIP_EST_RGB,
    TIP_PROJ_RGB,
    ViewLayers,
    contact_sheet,
    crop_box,
    draw_fit_overlay,
    draw_layers,
)
from ._page import inspect_dataset
from ._plots import draw_phone, fit_figure, plot_histograms, plot_timeline, plot_trajectory
from ._rig_figure import frustum_corners, mirror_planes, rig_figure
from ._touches import has_touches, plot_touches, touch_summary

__all__ = [
    "MASK_RGB", "SILHOUETTE_RGB", "TIP_EST_RGB", "TIP_PROJ_RGB", "Fits", "ViewLayers", "contact_sheet", "crop_box",
    "dataset_mesh", "draw_fit_overlay", "draw_layers", "draw_phone", "fit_figure", "fitted_rows", "fitted_silhouette",
    "frame_layers", "frame_overlays", "frustum_corners", "has_touches", "inspect_dataset", "load_fits",
    "mirror_planes", "plot_histograms", "plot_timeline", "plot_touches", "plot_trajectory", "rig_figure",
    "row_caption", "select_frames", "touch_summary", "worst_frames",
]
