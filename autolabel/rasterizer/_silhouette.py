"""Soft silhouettes (SoftRas semantics) rendered into a fixed-size window of a view.

For pixel ``p`` and projected triangle ``j``::

    D_j(p) = sigmoid(δ_j(p) · d_j(p)² / σ),   δ = +1 inside the triangle, −1 outside,
    A(p)   = 1 − Π_j (1 − D_j(p)),

with ``d`` the distance from ``p`` to the triangle's boundary and ``σ`` in px² (Liu et al.,
"Soft Rasterizer", ICCV 2019; PyTorch3D's ``sigmoid_alpha_blend``). Both windings count, as
with ``cull_backfaces=False``. The product is evaluated as ``−expm1(−Σ_j softplus(δ d²/σ))``,
since ``log(1 − sigmoid(x)) = −softplus(x)``: no underflow, no ``log(0)``, no ``sqrt``.

A *window* is an ``S × S`` block of view pixels whose top-left pixel centre sits at
``origin = (u0, v0)``; window pixel ``[i, j]`` is view pixel ``(u0 + j, v0 + i)``. Cost
scales with ``S²``, not with the image.

The fast path (:func:`soft_silhouette`) splits the window into ``tile × tile`` tiles and lets
each tile see only the ``faces_per_tile`` faces nearest its centre by signed distance
(deepest inside first; found by bisecting a distance threshold, not by sorting). A face
farther than ``cull_margin`` from every pixel of a tile changes ``A`` there by less than
``exp(−cull_tail)`` (< 1e-8 by default), and once one face contains a whole tile by more
than the margin, ``A = 1`` there whatever the others do. The result then equals the dense
reference (:func:`soft_silhouette_reference`) unless an unsaturated tile has more than
``faces_per_tile`` faces in reach (:func:`tile_overflow`).

Only the ``contour_tiles`` tiles nearest the silhouette's contour are evaluated. A tile
left out is set to 1 when its centre lies inside a face, else 0: a centre deeper than ``r``
inside a face, or farther than ``r`` from every face, makes that off by less than
``exp(−(r − ρ)² / σ)`` per face in reach (``ρ`` the tile's half diagonal). Beyond
``r = ρ + cull_margin`` the tiles left out are the empty and saturated ones, whose
derivatives are 0 too; :func:`tile_overflow` counts the tiles within that reach of the
contour that had no place.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ._camera import Camera, project

__all__ = [
    "SilhouetteSettings", "render_silhouette", "soft_silhouette", "soft_silhouette_reference", "tile_overflow",
    "window_origin",
]

_EPS = 1e-12  # guards |e|² of a zero-length edge


@dataclass(frozen=True)
class SilhouetteSettings:
    """How a soft silhouette is rendered.

    Attributes
    ----------
    sigma : SoftRas sharpness σ in px². 1.0 blurs the edge over about ±2 px (PyTorch3D's
        default 1e-4 in NDC is 1.6 px² at 256 px).
    window : side ``S`` of the rendered window in px; must be a multiple of ``tile``.
    tile : side of the culling tiles in px.
    contour_tiles : tiles evaluated per window, those nearest the contour (static); the
        others are set to 1 inside the silhouette and 0 outside. With the default window
        and the built-in phalanges, 100 (median) to 146 of the 256 tiles are within reach
        of the contour at the starting poses of ``bench_fit.py``'s sessions, so the
        default 160 leaves out only empty and saturated tiles there. With the same values,
        the two-view Jacobian cost 1.1× (``lax.map``) to 1.7× (``vmap``) less than with
        every tile in ``bench_rasterizer.py``, and the fit stage of ``autolabel label``
        1.15–1.35× less. ``window² / tile²`` (:attr:`tiles`) evaluates every tile.
    faces_per_tile : faces each tile evaluates (static, for fixed shapes under jit); the
        Jacobian's cost grows with it. With the defaults and the built-in 260-face phalanges
        at σ = 0.5–1, the fast path differs from the dense reference by at most 7e-5 at
        2.5 px/mm, by 2e-4 at 2 px/mm on ``bench_rasterizer``'s frames and by 4e-3 at 2 px/mm
        end-on, the most crowded case (48 faces: 6e-6, 3e-4; 32 faces: 1.5e-2 at 2.5 px/mm).
        40 rather than 48 made the two-view Jacobian 1.2× cheaper and moved no fit of
        ``bench_fit.py`` (tip and rotation errors the same to 0.001 mm and 0.01°).
    cull_tail : a face is skipped for a tile when its contribution there is below
        ``exp(−cull_tail)``; the margin is ``sqrt(cull_tail · σ)`` px.
    z_near_mm : faces with a vertex nearer the camera plane than this are dropped.
    """

    sigma: float = 1.0
    window: int = 64
    tile: int = 4
    contour_tiles: int = 160
    faces_per_tile: int = 40
    cull_tail: float = 16.0
    z_near_mm: float = 1.0

    def __post_init__(self):
        if self.window % self.tile:
            raise ValueError(f"window ({self.window}) must be a multiple of tile ({self.tile})")
        if self.sigma <= 0:
            raise ValueError(f"sigma must be positive, got {self.sigma}")
        if self.contour_tiles < 1 or self.faces_per_tile < 1:
            raise ValueError(f"contour_tiles and faces_per_tile must be positive, got {self.contour_tiles}, "
                             f"{self.faces_per_tile}")

    @property
    def cull_margin(self) -> float:
        """Distance (px) beyond which a face changes ``A`` by less than ``exp(−cull_tail)``."""
        return math.sqrt(self.cull_tail * self.sigma)

    @property
    def tiles(self) -> int:
        """Tiles in the window, ``(window / tile)²``."""
        return (self.window // self.tile) ** 2


def _closest_edge(px, py, tri):
    """Signed squared distance ``δ d²`` from points to triangles, and its derivatives.

    ``px, py`` and the corner coordinates ``tri[..., k, c]`` broadcast against each other,
    e.g. points ``(P, 1)`` against faces ``(1, K)`` give ``(P, K)``. Coordinates are kept as
    separate arrays: XLA on CPU vectorises that several times better than a trailing axis
    of size 2.

    Returns ``(δ d², grads)`` with ``grads`` the six arrays ``∂(δ d²)/∂corner`` (x, y per
    corner). Only the nearest edge moves ``d²``: with ``r`` the offset from its closest point
    and ``t`` the position along it, ``∂d²/∂a = −2(1 − t) r`` and ``∂d²/∂b = −2 t r``. A
    caller that uses only the distance pays nothing for the derivatives (XLA drops them).
    """
    corners = [(tri[..., k, 0], tri[..., k, 1]) for k in range(3)]
    edges, cross = [], []
    for k in range(3):
        (ox, oy), (nx, ny) = corners[k], corners[(k + 1) % 3]
        ex, ey = nx - ox, ny - oy
        qx, qy = px - ox, py - oy
        inv = 1.0 / jnp.maximum(ex * ex + ey * ey, _EPS)
        t = jnp.clip((qx * ex + qy * ey) * inv, 0.0, 1.0)
        rx, ry = qx - t * ex, qy - t * ey
        edges.append((rx * rx + ry * ry, k, t, rx, ry))
        cross.append(ex * qy - ey * qx)
    d2, k, t, rx, ry = edges[0]
    k = jnp.zeros(d2.shape, jnp.int32)
    for edge in edges[1:]:
        closer = edge[0] < d2
        d2, k, t, rx, ry = (jnp.where(closer, new, old) for new, old in zip(edge, (d2, k, t, rx, ry), strict=True))
    c0, c1, c2 = cross
    inside = ((c0 > 0) & (c1 > 0) & (c2 > 0)) | ((c0 < 0) & (c1 < 0) & (c2 < 0))
    sign = jnp.where(inside, 1.0, -1.0)
    grads = []
    for corner in range(3):
        # Corner `corner` is the start of edge `corner` and the end of edge `corner - 1`.
        w = jnp.where(k == corner, -(1.0 - t), 0.0) + jnp.where(k == (corner - 1) % 3, -t, 0.0)
        grads += [2.0 * sign * w * rx, 2.0 * sign * w * ry]
    return sign * d2, grads


def _signed_d2(px, py, tri):
    """``δ d²`` alone (:func:`_closest_edge` without the derivatives)."""
    return _closest_edge(px, py, tri)[0]


def _window_pixels(size: int, dtype) -> tuple[Float[Array, "S S"], Float[Array, "S S"]]:
    """Window pixel centres as ``(u, v)`` grids; ``[i, j]`` is column ``j``, row ``i``."""
    r = jnp.arange(size, dtype=dtype)
    u, v = jnp.meshgrid(r, r, indexing="xy")
    return u, v


def _face_vertices(verts_uv, faces, depth, origin, z_near):
    """Triangles ``(F, 3, 2)`` in window coordinates and which faces are in front of the camera.

    Dropped faces are moved far off so that their (possibly ~1e30 px, behind a distorting
    camera) coordinates never reach the arithmetic, where 0 · inf would poison gradients.
    """
    tri = verts_uv[faces] - origin
    if depth is None:
        return tri, jnp.ones(faces.shape[0], bool)
    valid = jnp.all(depth[faces] > z_near, axis=-1)
    return jnp.where(valid[:, None, None], tri, jnp.asarray(-1e6, tri.dtype)), valid


def soft_silhouette_reference(
    verts_uv: Float[Array, "V 2"],
    faces: Int[Array, "F 3"],
    origin: Float[Array, " 2"],
    settings: SilhouetteSettings = SilhouetteSettings(),
    depth: Float[Array, " V"] | None = None,
    scale: Float[Array, ""] | float = 1.0,
) -> Float[Array, "S S"]:
    """Render the dense SoftRas silhouette: every pixel against every face, literally ``1 − Π(1 − D)``.

    The plain formula, in view pixels, for checking the fast path; memory ``S² × F``.
    """
    tri, valid = _face_vertices(verts_uv, faces, depth, origin, settings.z_near_mm)
    u, v = _window_pixels(settings.window, verts_uv.dtype)
    sd2 = _signed_d2(scale * u.reshape(-1, 1), scale * v.reshape(-1, 1), tri[None])
    D = jax.nn.sigmoid(sd2 / settings.sigma)
    D = jnp.where(valid[None, :], D, 0.0)
    A = 1.0 - jnp.prod(1.0 - D, axis=-1)
    return A.reshape(settings.window, settings.window)


def _tile_keys(tri, valid, settings: SilhouetteSettings):
    """Signed distance (px, negative inside) from each tile centre to each face: ``(T, F)``.

    Also returns the radius beyond which a face cannot touch the tile's pixels within the
    cull margin, and the depth beyond which a face covering the centre saturates the tile.
    """
    t, n = settings.tile, settings.window // settings.tile
    c = jnp.arange(n, dtype=tri.dtype) * t + (t - 1) / 2.0
    cu, cv = jnp.meshgrid(c, c, indexing="xy")
    sd2 = _signed_d2(cu.reshape(-1, 1), cv.reshape(-1, 1), tri[None])
    signed = -jnp.sign(sd2) * jnp.sqrt(jnp.abs(sd2))
    signed = jnp.where(valid[None], signed, jnp.inf)
    reach = (t - 1) / math.sqrt(2.0) + settings.cull_margin
    return signed, reach


def _tile_selection(tri, valid, settings: SilhouetteSettings):
    """Choose the tiles ``(M,)`` to evaluate, their faces ``(M, K)`` and whether each face can matter there.

    Also returns ``(T,)`` True for the tiles whose centre is inside the silhouette (the value
    of a tile left out). Tiles are ranked by the distance of their centre from the contour
    (a lower bound inside: the depth in the deepest face), nearest first. Faces are ranked by
    signed distance from the tile centre, deepest-inside first: a face that contains the
    whole tile by more than the margin already makes ``A = 1`` there, so what is dropped
    when a tile is crowded is always behind such faces or far away.
    """
    signed, reach = _tile_keys(tri, valid, settings)
    depth = jnp.min(signed, axis=1)  # < 0: inside a face by that much
    if settings.contour_tiles >= settings.tiles:
        tiles = jnp.arange(settings.tiles)
    else:
        tiles = jax.lax.top_k(-jnp.abs(depth), settings.contour_tiles)[1]
    idx, near = _nearest_faces(signed[tiles], min(settings.faces_per_tile, tri.shape[0]), reach)
    return tiles, idx, near, depth < 0


_BISECTIONS = 12  # the K-th distance to ~(tile depth + reach) / 4096 px


def _nearest_faces(signed: Float[Array, "M F"], k: int, reach: float) -> tuple[Int[Array, "M K"], Array]:
    """Pick up to ``k`` faces per row within ``reach``, the nearest (lowest ``signed``) where more are.

    The set of ``jax.lax.top_k(-signed, k)`` within reach, but found by bisecting each row's
    threshold on ``signed`` and taking the faces at or below it in index order: on a CPU
    ``top_k`` of 40 among 260 faces cost 2.3 ms a two-view frame, 70 % of the silhouette.
    Ties at the ``k``-th distance (a fan of faces around the vertex nearest the centre), and
    faces within ``2⁻¹²`` of the bisected span of it, are taken in index order.
    Returns the face indices ``(M, k)`` and whether each slot holds a face.
    """
    crowded = jnp.sum(signed <= reach, axis=-1) > k
    lo, hi = jnp.min(signed, axis=-1), jnp.full(signed.shape[:1], reach, signed.dtype)

    def halve(_, bounds):  # keeps count(signed <= lo) <= k < count(signed <= hi)
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        fits = jnp.sum(signed <= mid[:, None], axis=-1) <= k
        return jnp.where(fits, mid, lo), jnp.where(fits, hi, mid)

    lo, hi = jax.lax.fori_loop(0, _BISECTIONS, halve, (lo, hi))
    below = signed <= jnp.where(crowded, lo, reach)[:, None]
    band = crowded[:, None] & (signed > lo[:, None]) & (signed <= hi[:, None])  # the k-th and its neighbours
    room = k - jnp.sum(below, axis=-1, keepdims=True, dtype=jnp.int32)
    chosen = below | (band & (jnp.cumsum(band, axis=-1, dtype=jnp.int32) <= room))
    count = jnp.cumsum(chosen, axis=-1, dtype=jnp.int32)
    slots = jnp.arange(1, k + 1, dtype=jnp.int32)
    idx = jax.vmap(lambda c: jnp.searchsorted(c, slots, side="left", method="scan"))(count)
    return jnp.minimum(idx, signed.shape[-1] - 1), slots[None] <= count[:, -1:]


def tile_overflow(
    verts_uv: Float[Array, "V 2"],
    faces: Int[Array, "F 3"],
    origin: Float[Array, " 2"],
    settings: SilhouetteSettings = SilhouetteSettings(),
    depth: Float[Array, " V"] | None = None,
    scale: Float[Array, ""] | float = 1.0,
) -> Int[Array, ""]:
    """Count what the fast path leaves out within reach (0: it is exact to ~1e-8).

    The larger of the faces that the most crowded unsaturated tile drops and the tiles
    within reach of the contour beyond ``contour_tiles``. A tile is saturated when one face
    contains all its pixels by more than the margin.
    """
    tri, valid = _face_vertices(verts_uv, faces, depth, origin, settings.z_near_mm)
    tri = tri / scale
    signed, reach = _tile_keys(jax.lax.stop_gradient(tri), valid, settings)
    relevant = jnp.sum(signed <= reach, axis=1)
    depth = jnp.min(signed, axis=1)
    faces_dropped = jnp.max(jnp.where(depth < -reach, 0, jnp.maximum(0, relevant - settings.faces_per_tile)))
    near_contour = jnp.sum(jnp.abs(depth) <= reach)
    return jnp.maximum(faces_dropped, near_contour - settings.contour_tiles)


def _tile_pixels(settings: SilhouetteSettings, dtype):
    """Pixel centres of a tile relative to its top-left pixel: ``(1, t², 1)`` each for u and v."""
    lu, lv = _window_pixels(settings.tile, dtype)
    return lu.reshape(1, -1, 1), lv.reshape(1, -1, 1)


def _tile_corners(tiles, settings: SilhouetteSettings, dtype):
    """Window coordinates ``(M, 2)`` of the top-left pixel of each tile in ``tiles (M,)``."""
    n = settings.window // settings.tile
    return settings.tile * jnp.stack([tiles % n, tiles // n], axis=-1).astype(dtype)


@partial(jax.custom_jvp, nondiff_argnums=(3,))
def _tiled_coverage(sel, near, inv_sigma, settings: SilhouetteSettings):
    """Compute ``A`` per pixel ``(M, t²)`` of tiles from their faces ``sel (M, K, 3, 2)`` in tile coordinates."""
    pu, pv = _tile_pixels(settings, sel.dtype)
    sd2 = _signed_d2(pu, pv, sel[:, None])
    terms = jnp.where(near[:, None, :], jax.nn.softplus(sd2 * inv_sigma), 0.0)
    return -jnp.expm1(-jnp.sum(terms, axis=-1))


@_tiled_coverage.defjvp
def _tiled_coverage_jvp(settings, primals, tangents):
    # dA/dx_j = (1 − A) · sigmoid(x_j) with x_j = δd²_j / σ. The per-pair coefficients
    # depend on the primal only, so under jacfwd's 6 tangents they are computed once and
    # contracted with each tangent by one small matmul per tile.
    sel, near, inv_sigma = primals
    sel_dot, _, inv_sigma_dot = tangents
    pu, pv = _tile_pixels(settings, sel.dtype)
    sd2, grads = _closest_edge(pu, pv, sel[:, None])
    x = sd2 * inv_sigma
    terms = jnp.where(near[:, None, :], jax.nn.softplus(x), 0.0)
    A = -jnp.expm1(-jnp.sum(terms, axis=-1))
    weight = jnp.where(near[:, None, :], jax.nn.sigmoid(x), 0.0)
    coef = jnp.stack([weight * g for g in grads], axis=-1)  # (T, t², K, 6)
    dsel = sel_dot.reshape(sel.shape[:2] + (6,))
    dx = inv_sigma * jnp.einsum("tpkc,tkc->tp", coef, dsel)
    dx = dx + inv_sigma_dot * jnp.sum(weight * sd2, axis=-1)
    return A, (1.0 - A) * dx


def soft_silhouette(
    verts_uv: Float[Array, "V 2"],
    faces: Int[Array, "F 3"],
    origin: Float[Array, " 2"],
    settings: SilhouetteSettings = SilhouetteSettings(),
    depth: Float[Array, " V"] | None = None,
    scale: Float[Array, ""] | float = 1.0,
) -> Float[Array, "S S"]:
    """Render the soft silhouette of projected triangles in the window at ``origin`` (fast, tiled).

    Parameters
    ----------
    verts_uv : ``(V, 2)`` projected vertices in view pixels.
    faces : ``(F, 3)`` vertex indices per triangle (either winding).
    origin : ``(2,)`` view-pixel position ``(u0, v0)`` of window pixel ``[0, 0]``.
    settings : σ, window and culling (:class:`SilhouetteSettings`).
    depth : optional ``(V,)`` camera depth per vertex (mm); faces touching
        ``z < z_near_mm`` are dropped.
    scale : window pixel pitch in view pixels (``>= 1``): window pixel ``[i, j]`` samples
        view pixel ``origin + scale · (j, i)``, so a large silhouette fits the same
        window. σ stays in view px².

    Returns
    -------
    A : ``(S, S)`` in ``[0, 1]``. Differentiable in ``verts_uv``, ``origin`` and
        ``scale``; jit- and vmap-friendly (all shapes static).
    """
    t, n = settings.tile, settings.window // settings.tile
    tri, valid = _face_vertices(verts_uv, faces, depth, origin, settings.z_near_mm)
    tri = tri / scale
    # The cull margin stays the scale-1 one: conservative for scale >= 1.
    tiles, idx, near, inside = _tile_selection(jax.lax.stop_gradient(tri), valid, settings)  # (M,), (M, K)
    inv_sigma = jnp.asarray(scale, tri.dtype) ** 2 / settings.sigma
    # Each tile's faces in the tile's own coordinates: the pixel grid is then one constant.
    corners = _tile_corners(tiles, settings, tri.dtype)[:, None, None, :]
    A = _tiled_coverage(tri[idx] - corners, near, inv_sigma, settings)  # (M, t²)
    if tiles.shape[0] < n * n:
        # Placed by a gather from each tile's rank, not by a scatter of A: under jacfwd the
        # scatter of the 6 tangents costs more on a CPU than the tiles it saves.
        m = tiles.shape[0]
        rank = jnp.full(n * n, m, jnp.int32).at[tiles].set(jnp.arange(m, dtype=jnp.int32))  # m: left out
        A = jnp.where((rank < m)[:, None], A[jnp.minimum(rank, m - 1)], inside.astype(A.dtype)[:, None])  # (T, t²)
    return A.reshape(n, n, t, t).transpose(0, 2, 1, 3).reshape(settings.window, settings.window)


def render_silhouette(
    camera: Camera,
    vertices: Float[Array, "V 3"],
    faces: Int[Array, "F 3"],
    origin: Float[Array, " 2"],
    settings: SilhouetteSettings = SilhouetteSettings(),
    scale: Float[Array, ""] | float = 1.0,
) -> Float[Array, "S S"]:
    """Project world-frame ``vertices`` through ``camera`` and render the window at ``origin``."""
    uv, depth = project(camera, vertices)
    return soft_silhouette(uv, faces, origin, settings, depth, scale)


def window_origin(
    center_uv: Float[Array, " 2"], settings: SilhouetteSettings, scale: float = 1.0
) -> Float[Array, " 2"]:
    """Return the integer window origin that centres the window on ``center_uv`` (view pixels)."""
    return jnp.round(center_uv - scale * (settings.window - 1) / 2.0)
