"""Procedural distal-phalanx meshes for the thumb and the index finger.

The surface is written analytically in the built-in mesh frame (origin at the centre of the
DIP-joint end, ``+x`` toward the tip, ``+y`` toward the nail, ``+z = x × y``). At station
``x`` the cross-section is a half superellipse on the nail side (flatter) joined to a half
ellipse on the pad side (fuller), both scaled by a slight taper and, over the last
``tip_radius`` millimetres, by an elliptical rounding that closes the surface on a single
apex vertex at ``(length, 0, 0)``: the tip. The DIP end is a flat cap.

It is meshed by rings: one ring per step of arclength along the mean meridian, each ring
holding as many vertices as its perimeter needs for edges of one target length, spaced at
equal arclength around the section. Neighbouring rings are zipped by the shorter diagonal.
Triangles therefore have nearly one size over the whole surface, and the poles (cap centre,
apex) carry five or six triangles, never a fan of slivers: the tiled rasterizer evaluates a
limited number of faces per tile, and a pole fan of thin triangles would crowd one tile.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache

import numpy as np

from ..conventions import DIGITS
from ._mesh import Mesh

# Faces of a built-in mesh (the design asks for 250-450). The low end: the tiled rasterizer
# gives each 4 x 4 px tile a fixed face budget, and a tile sees every face within ~6.1 px of
# its centre, through all depth layers; at ~2 px/mm that budget is the tight constraint.
DEFAULT_FACES = 260
_MIN_RING = 5  # vertices of the smallest ring: 5 triangles around each pole


@dataclass(frozen=True)
class PhalanxShape:
    """Analytic shape of a distal phalanx (all lengths in mm).

    Attributes
    ----------
    length : DIP-joint end to tip along ``+x``.
    half_width : half the ``z`` extent at the DIP end (the widest station).
    dorsal : axis to nail surface (``+y``) at the DIP end.
    palmar : axis to pad surface (``−y``) at the DIP end; larger than ``dorsal``.
    tip_radius : length of the rounded end; the surface closes over the last
        ``tip_radius`` mm as ``sqrt(1 − ((x − x0) / tip_radius)²)``.
    taper : fractional narrowing of every radius from the DIP end to the tip.
    pulp : fractional extra pad depth of the pulp, a bump centred at 60 % of the length.
    nail_exponent : superellipse exponent of the nail half of the section (2 is an
        ellipse, as the pad half is; larger is flatter).
    """

    length: float
    half_width: float
    dorsal: float
    palmar: float
    tip_radius: float
    taper: float = 0.10
    pulp: float = 0.10
    nail_exponent: float = 2.6


# Adult distal phalanges including soft tissue (nail fold to pad): thumb 22-25 mm long and
# 18-20 mm wide, index 18-21 mm long and 15-17 mm wide; about 0.75 as thick as wide.
SHAPES = {
    "thumb": PhalanxShape(length=23.5, half_width=9.5, dorsal=6.0, palmar=7.6, tip_radius=9.0),
    "index": PhalanxShape(length=19.5, half_width=8.0, dorsal=5.0, palmar=6.4, tip_radius=7.5),
}


def _envelope(shape: PhalanxShape, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Half width, nail height and pad depth (mm) at stations ``x`` (mm), each ``x.shape``."""
    t = np.clip(x / shape.length, 0.0, 1.0)
    x0 = shape.length - shape.tip_radius
    u = np.clip((x - x0) / shape.tip_radius, 0.0, 1.0)
    common = (1.0 - shape.taper * t) * np.sqrt(1.0 - u * u)
    pulp = 1.0 + shape.pulp * np.exp(-(((t - 0.6) / 0.25) ** 2))
    return shape.half_width * common, shape.dorsal * common, shape.palmar * common * pulp


def _section(shape: PhalanxShape, x: np.ndarray | float, phi: np.ndarray) -> np.ndarray:
    """Surface points ``(..., 3)`` at stations ``x`` and section angles ``phi`` (broadcast).

    ``phi`` is measured in the ``y``–``z`` plane from ``+y`` (nail) toward ``+z``; the point is
    ``(x, r cos phi, r sin phi)`` with ``r`` the polar radius of the superellipse
    ``|y / h|^n + |z / w|^n = 1`` whose ``h`` and ``n`` are the nail or pad ones.
    """
    x, phi = np.broadcast_arrays(np.asarray(x, float), np.asarray(phi, float))
    w, hd, hp = _envelope(shape, x)
    c, s = np.cos(phi), np.sin(phi)
    nail = c >= 0.0
    h = np.where(nail, hd, hp)
    n = np.where(nail, shape.nail_exponent, 2.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = (np.abs(c / h) ** n + np.abs(s / w) ** n) ** (-1.0 / n)
    r = np.where(w > 0.0, r, 0.0)  # the apex station has a zero-size section
    return np.stack([x, r * c, r * s], axis=-1)


def _meridian(shape: PhalanxShape) -> tuple[np.ndarray, np.ndarray]:
    """Dense stations ``x`` (mm) and the arclength ``s`` (mm) of the mean meridian over them.

    The mean meridian is ``(x, mean_phi r(x, phi))``. Stations crowd toward the tip, where
    the radius falls like a square root and a uniform grid would under-sample it.
    """
    x0 = shape.length - shape.tip_radius
    body = np.linspace(0.0, x0, 400, endpoint=False)
    cap = x0 + shape.tip_radius * np.sin(np.linspace(0.0, 0.5 * np.pi, 400))
    x = np.concatenate([body, cap])
    phi = np.linspace(0.0, 2.0 * np.pi, 128, endpoint=False)
    pts = _section(shape, x[:, None], phi[None, :])
    r_mean = np.hypot(pts[..., 1], pts[..., 2]).mean(axis=1)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(r_mean)))])
    return x, s


def _ring(curve, n: int, offset: float) -> np.ndarray:
    """Place ``n`` points at equal arclength around a closed section curve.

    Parameters
    ----------
    curve : ``phi -> (..., 3)`` points of the section.
    n : number of points.
    offset : where the first point sits, in steps (0.5 staggers neighbouring rings).

    Returns
    -------
    ``(n, 3)`` points in increasing ``phi`` (from ``+y`` toward ``+z``), within ``[0, 2π)``.
    """
    dense_phi = np.linspace(0.0, 2.0 * np.pi, 721)
    dense = curve(dense_phi)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    targets = (np.arange(n) + offset) / n * arc[-1]
    phi = np.interp(targets, arc, dense_phi)
    return curve(phi)


def _perimeter(curve) -> float:
    """Perimeter (mm) of a closed section curve ``phi -> (..., 3)``."""
    pts = curve(np.linspace(0.0, 2.0 * np.pi, 721))
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())


def _zip(a: np.ndarray, b: np.ndarray, verts: np.ndarray) -> list[tuple[int, int, int]]:
    """Triangulate the band between two rings by the shorter diagonal.

    Parameters
    ----------
    a : vertex ids of the ring nearer the DIP end, in increasing ``phi``.
    b : vertex ids of the ring nearer the tip, in increasing ``phi``.
    verts : ``(V, 3)`` positions.

    Returns
    -------
    ``len(a) + len(b)`` triangles, counter-clockwise seen from outside: with ``s`` toward
    the tip and ``phi`` from ``+y`` to ``+z``, ``∂phi × ∂s`` points outward.
    """
    na, nb = len(a), len(b)
    i = j = 0
    tris = []
    while i < na or j < nb:
        advance_a = j == nb or (
            i < na
            and np.linalg.norm(verts[a[(i + 1) % na]] - verts[b[j % nb]])
            <= np.linalg.norm(verts[a[i % na]] - verts[b[(j + 1) % nb]])
        )
        if advance_a:
            tris.append((a[i % na], a[(i + 1) % na], b[j % nb]))
            i += 1
        else:
            tris.append((a[i % na], b[(j + 1) % nb], b[j % nb]))
            j += 1
    return tris


def _mesh_shape(shape: PhalanxShape, edge_mm: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Mesh the analytic surface with edges of about ``edge_mm``.

    Returns
    -------
    (vertices, faces, apex) : ``(V, 3)`` mm, ``(F, 3)``, and the apex's vertex index.
    """
    step = edge_mm * math.sqrt(3.0) / 2.0  # row height of equilateral triangles
    xs, s = _meridian(shape)
    rim = lambda phi: _section(shape, 0.0, phi)  # noqa: E731
    mean_rim = _perimeter(rim) / (2.0 * np.pi)

    # Ring curves from the cap centre to the apex: flat-cap rings are scaled copies of the
    # rim; side rings sit at equal steps of meridian arclength.
    curves = []
    n_cap = max(1, round(mean_rim / step))
    for k in range(1, n_cap):
        curves.append(lambda phi, f=k / n_cap: rim(phi) * np.array([1.0, f, f]))
    n_side = max(2, round(s[-1] / step))
    for k in range(0, n_side):
        x = float(np.interp(s[-1] * k / n_side, s, xs))
        curves.append(lambda phi, x=x: _section(shape, x, phi))

    verts = [np.zeros((1, 3))]  # cap centre: the frame origin
    rings = [np.array([0])]
    count = 1
    for k, curve in enumerate(curves):
        n = max(_MIN_RING, round(_perimeter(curve) / edge_mm))
        pts = _ring(curve, n, offset=0.5 * (k % 2))  # stagger: rows of near-equilateral triangles
        verts.append(pts)
        rings.append(np.arange(count, count + n))
        count += n
    verts.append(np.array([[shape.length, 0.0, 0.0]]))  # apex: the tip vertex, on the axis
    apex = count
    verts = np.concatenate(verts)

    faces = []
    first = rings[1]
    faces += [(0, first[(j + 1) % len(first)], first[j]) for j in range(len(first))]
    for a, b in zip(rings[1:-1], rings[2:], strict=True):
        faces += _zip(a, b, verts)
    last = rings[-1]
    faces += [(last[i], last[(i + 1) % len(last)], apex) for i in range(len(last))]
    return verts, np.asarray(faces), apex


@cache
def _unit_mesh(digit: str, target_faces: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Build the scale-1 mesh of a digit, its edge length solved for about ``target_faces``."""
    shape = SHAPES[digit]
    edge = 2.5
    for _ in range(2):  # face count ∝ 1 / edge²: two corrections land within a few faces
        _, faces, _ = _mesh_shape(shape, edge)
        edge *= math.sqrt(len(faces) / target_faces)
    verts, faces, apex = _mesh_shape(shape, edge)
    verts.setflags(write=False)
    faces.setflags(write=False)
    return verts, faces, apex


def builtin(digit: str, scale: float = 1.0, *, target_faces: int = DEFAULT_FACES) -> Mesh:
    """Build the built-in distal-phalanx mesh of ``digit``.

    Parameters
    ----------
    digit : ``"thumb"`` (23.5 mm long, 18.8 mm wide, 13.9 mm thick at 260 faces) or
        ``"index"`` (19.5 mm, 15.8 mm, 11.6 mm).
    scale : uniform size factor about the frame origin (the DIP-joint end centre).
    target_faces : approximate face count (within a few faces). Fewer, larger faces
        crowd the rasterizer's tiles less when the finger covers few pixels.

    Returns
    -------
    Mesh
        Closed and outward-wound, of about ``target_faces`` faces in the built-in frame
        (origin at the DIP-joint end centre, ``+x`` toward the tip, ``+y`` toward the
        nail); ``tip_index`` is the apex ``(length_mm, 0, 0)``, the vertex farthest along
        ``+x``.

    Examples
    --------
    >>> m = builtin("index")
    >>> m.tip.tolist(), m.length_mm
    ([19.5, 0.0, 0.0], 19.5)
    """
    if digit not in SHAPES:
        raise ValueError(f"digit must be one of {DIGITS}, got {digit!r}")
    if not (scale > 0 and math.isfinite(scale)):
        raise ValueError(f"scale must be a positive finite number, got {scale!r}")
    if not 60 <= target_faces <= 20000:
        raise ValueError(f"target_faces must be in [60, 20000], got {target_faces!r}")
    verts, faces, apex = _unit_mesh(digit, int(target_faces))
    mesh = Mesh(verts.astype(np.float32), faces.astype(np.int32), int(apex),
                float(SHAPES[digit].length), digit)
    return mesh if scale == 1.0 else mesh.scaled(scale)
