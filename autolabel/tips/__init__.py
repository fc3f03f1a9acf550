"""2D fingertip detection and distal-phalanx refinement on segmentation masks (paper 3.2.2).

The paper's heuristic, per view, and what we add to it:

1. **Clean** the mask: keep one 8-connected component (the largest, or the one holding or
   nearest a hint) and fill its small holes. Other large components become a warning.
2. **Fit** a polynomial curve to the mask pixels by least squares. Two curves are possible,
   ``v = f(u)`` and ``u = f(v)``; the one along the finger is chosen by the aspect ratio of
   the bounding box of the mask's contour: wider than tall gives ``v = f(u)``, else
   ``u = f(v)``. The box is the axis-aligned one (the mask's pixel extent), not
   ``cv2.minAreaRect``: the two curves are functions of the image axes, so the question is
   which image axis the finger spans more of.
3. **Intersect** the curve with the contour: the curve is sampled densely over the box and
   every point where it enters or leaves the mask is a candidate (at least two are needed).
4. **Pick** the tip among the candidates by a per-(view, hand, digit) direction rule
   (:attr:`TipSettings.directions`): the extreme candidate toward ``"left"``, ``"right"``,
   ``"up"`` (smaller ``v``), ``"down"`` or a diagonal such as ``"down-right"``. Candidates on
   the image border (where the finger enters the view) are passed over while others remain.
5. **Refit** (ours; ``TipSettings.local_refits``, 0 gives the paper's single fit). The curve
   of step 2 follows the whole finger, and where the distal phalanx bends away from the
   proximal segments it leaves the contour off the tip (by a median 12 px in the synthetic
   rear view of a left thumb). So the fit is repeated on the part that the cut of step 6
   keeps, the distal phalanx, in the frame of that part's principal axis (an axis-aligned
   regression of a short, fat blob is biased toward the horizontal or vertical), signed away
   from the *stump* where the disc cuts the finger. The tip moves to the curve's exit from
   the mask; this repeats until it moves less than ¼ px.
6. **Cut** the mask by a disc of radius θ around the tip and keep the connected component of
   ``mask ∧ disc`` that touches the tip: the distal phalanx (paper Fig. 3b). θ is per view; by
   default it is the image length of the phalanx at the tip's depth (:func:`default_theta`),
   with the depth from the two views' tips triangulated (:func:`detect_tips`) or, from one
   view, a typical one (the screen centre of ``rig.phone``, :data:`SCREEN_REF_Z_MM` above it).
7. **Vertex** (ours, two views; :func:`correct_vertices`). Steps 1–6 find a point of the
   *contour*. The mesh's tip vertex (DESIGN.md: the point of the distal phalanx farthest
   along its axis) projects onto the contour only when the phalanx is seen side-on; when its
   axis points toward the camera the vertex projects inside the silhouette, by about
   r·(1 − sin α)·f/Z for a tip cap of radius r whose axis makes an angle α with the line of
   sight (5–7 px for the synthetic right thumb in the rear view). :func:`detect_tips`
   therefore takes the phalanx's 3D axis from the two views' image directions, moves the
   tips of the views where the vertex is predicted at least ``TipSettings.vertex_min_px``
   inside by that offset, triangulates again and uses the projection of that point as those
   views' tip, cutting again around it with a radius that reaches the projected DIP end. In
   the rear view the middle phalanx projects right behind the distal one, so there the
   direction is read from chord midpoints near the tip (:func:`chord_axis`) rather than from
   the disc's principal axis.

Coordinates follow :mod:`autolabel.conventions`: ``(u, v) = (column, row)`` in pixels, pixel
centres at integers, so the mask pixel ``[v, u]`` covers ``[u − ½, u + ½] × [v − ½, v + ½]``
and a contour point lies on those pixel edges. Two-view geometry (triangulation, depths,
the 3D axis) is :mod:`autolabel.geometry`'s; views are ordered as ``Rig.views`` orders them.
Nothing here raises on a bad mask: a failure is a :class:`TipResult` with a ``reason``.

Examples
--------
>>> import numpy as np
>>> m = np.zeros((40, 60), bool); m[15:25, 5:50] = True
>>> r = detect_tip(m, "rear", "left", "thumb", theta_px=20.0)
>>> r.ok, np.round(r.tip_uv, 2).tolist()
(True, [4.5, 19.5])
"""

from ._curves import (
    Curve,
    chord_axis,
    clean_mask,
    curve_crossings,
    disc_cut,
    extreme_point,
    fit_curve,
    principal_axis,
    without_broad_parts,
)
from ._detect import SCREEN_REF_Z_MM, TipResult, default_theta, detect_tip, detect_tips
from ._rules import DEFAULT_DIRECTIONS, DIRECTION_UV, TipSettings, direction_vector
from ._vertex import correct_vertices, rim_theta, vertex_offset

__all__ = [
    "DEFAULT_DIRECTIONS", "DIRECTION_UV", "SCREEN_REF_Z_MM", "Curve", "TipResult", "TipSettings", "chord_axis",
    "clean_mask", "correct_vertices", "curve_crossings", "default_theta", "detect_tip", "detect_tips",
    "direction_vector", "disc_cut", "extreme_point", "fit_curve", "principal_axis", "rim_theta", "vertex_offset",
    "without_broad_parts",
]
