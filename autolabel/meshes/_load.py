"""Phalanx meshes from any file trimesh reads (PLY, OBJ, STL, GLB, ...).

The file's coordinates are kept as they are and taken to be millimetres in the mesh frame;
the loader only checks the mesh, repairs its winding where it can, and finds the tip.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import trimesh

from ..errors import MeshError
from ._mesh import Mesh


def boundary_edge_counts(faces: np.ndarray) -> tuple[int, int]:
    """Count the edges used by one face (holes) and by more than two faces (non-manifold).

    Parameters
    ----------
    faces : ``(F, 3)`` vertex indices.

    Returns
    -------
    (boundary, non_manifold) : edge counts; both are 0 for a closed 2-manifold.
    """
    edges = np.sort(np.asarray(faces)[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, uses = np.unique(edges, axis=0, return_counts=True)
    return int(np.sum(uses == 1)), int(np.sum(uses > 2))


def principal_tip(vertices: np.ndarray, faces: np.ndarray) -> tuple[int, float]:
    """Find the tip vertex and the length of a closed mesh by its long principal axis.

    The axis is the principal axis of inertia of the solid with the smallest moment (its
    long axis), through the solid's centre of mass. The tip is the vertex farthest from the
    centre of mass along that axis, either way: a phalanx is fuller at the joint end, so
    its centre of mass sits nearer the joint and the tip end reaches farther.

    Parameters
    ----------
    vertices : ``(V, 3)`` positions (mm).
    faces : ``(F, 3)`` outward-wound faces of a closed mesh.

    Returns
    -------
    (tip_index, length_mm) : the length being the extent along the axis.
    """
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    moments, axes = trimesh.inertia.principal_axis(mesh.moment_inertia)
    axis = axes[int(np.argmin(moments))]
    along = (np.asarray(vertices, float) - mesh.center_mass) @ axis
    tip = int(np.argmax(np.abs(along)))
    return tip, float(along.max() - along.min())


def _read(path: Path) -> trimesh.Trimesh:
    """Read every triangle in the file as one mesh, vertices in file order (``process=False``)."""
    try:
        # force="mesh" concatenates a scene's geometry with its transforms applied (GLB).
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as err:  # trimesh raises many kinds; all mean "unreadable" here
        raise MeshError(f"{path}: trimesh could not read it ({type(err).__name__}: {err})") from err
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise MeshError(f"{path}: the file holds no triangles (empty mesh)")
    return loaded


def _orient(mesh: trimesh.Trimesh, path: Path) -> None:
    """Make the winding consistent and outward, in place, or raise :class:`MeshError`."""
    if not mesh.is_winding_consistent or mesh.volume <= 0:
        trimesh.repair.fix_normals(mesh, multibody=True)
    if not mesh.is_winding_consistent:
        raise MeshError(f"{path}: inconsistent face winding that trimesh could not repair "
                        "(is the surface orientable?)")
    if not mesh.volume > 0:
        raise MeshError(f"{path}: the mesh encloses no volume ({mesh.volume:.3g} mm³)")


def load_mesh(
    path: str | os.PathLike,
    tip_index: int | None,
    length_mm: float | None = None,
    name: str | None = None,
) -> Mesh:
    """Load a closed phalanx mesh from a file, in the file's own coordinates (taken as mm).

    Parameters
    ----------
    path : any mesh file trimesh reads; a scene (GLB, glTF) is concatenated into one mesh.
    tip_index : index of the tip vertex in the file's vertex list as read with
        ``trimesh.load(path, process=False)``. Required; pass ``None`` explicitly to
        pick it by :func:`principal_tip` (the vertex farthest along the long principal
        axis from the centre of mass), e.g. for a triangle-soup STL.
    length_mm : phalanx length; default the extent along that long principal axis.
    name : label of the mesh; default the file's stem.

    Returns
    -------
    Mesh
        With outward, consistent winding. Duplicate vertices are merged (STL stores every
        triangle apart), so vertex indices may differ from the file's; ``tip_index``
        follows the tip vertex through the merge.

    Raises
    ------
    MeshError
        The file is missing or unreadable, holds no triangles, is not closed (the message
        counts boundary edges), cannot be wound consistently, or ``tip_index`` is out of
        range.

    Examples
    --------
    >>> import trimesh
    >>> _ = trimesh.creation.box((30.0, 10.0, 8.0)).export("/tmp/block.ply")
    >>> load_mesh("/tmp/block.ply", tip_index=None).length_mm
    30.0
    """
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: no such file")
    mesh = _read(path)
    n_verts = len(mesh.vertices)
    valid = isinstance(tip_index, (int, np.integer)) and 0 <= tip_index < n_verts
    if tip_index is not None and not valid:
        raise MeshError(f"{path}: tip_index {tip_index!r} is out of range for {n_verts} vertices")
    tip_point = None if tip_index is None else np.array(mesh.vertices[tip_index], float)

    # Welding shared positions is what makes a triangle soup (STL) closed; it renumbers.
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    mesh.remove_unreferenced_vertices()
    holes, non_manifold = boundary_edge_counts(mesh.faces)
    if holes or non_manifold:
        raise MeshError(
            f"{path}: the mesh is not watertight ({holes} boundary edges, {non_manifold} edges "
            "shared by more than two faces); close it first, e.g. with trimesh.repair.fill_holes"
        )
    _orient(mesh, path)

    vertices = np.asarray(mesh.vertices, float)
    faces = np.asarray(mesh.faces)
    axis_tip, axis_length = principal_tip(vertices, faces)
    if tip_point is None:
        tip = axis_tip
    else:
        tip = int(np.argmin(np.linalg.norm(vertices - tip_point, axis=1)))
    return Mesh(
        vertices.astype(np.float32),
        faces.astype(np.int32),
        tip,
        float(axis_length if length_mm is None else length_mm),
        path.stem if name is None else name,
    )
