"""A distal-phalanx mesh cut from the user's own MANO model (``MANO_RIGHT.pkl``, never shipped).

The official pickles were written by Python 2 and hold chumpy objects. They are read here
without chumpy and without running any code from the file: a restricted unpickler rebuilds
numpy arrays and a few builtins, and turns every other class it meets (``chumpy.ch.Ch``,
scipy sparse matrices, ...) into an inert stand-in that keeps its pickled state. A chumpy
``Ch`` pickles its ``__dict__``, whose ``"x"`` entry is the ndarray we want.

Keys used: ``v_template`` (778, 3) metres, ``f`` (1538, 3), ``weights`` (778, 16).
MANO joint order: 0 wrist, 1-3 index, 4-6 middle, 7-9 little, 10-12 ring, 13-15 thumb; the
distal phalanx of a digit is skinned mostly to its last joint (index 3, thumb 15).

The cut and the frame, in order:

1. **Segment**: the faces whose three vertices all have that joint as their dominant
   (largest) skinning weight, keeping the edge-connected piece that holds the tip vertex.
   Faces at a vertex where the cut's boundary pinches (a bow-tie, more than two boundary
   edges at one vertex) are dropped until the boundary is a set of simple loops.
2. **Cap**: each boundary loop is closed by a fan around its centroid, wound to match.
3. **Frame** (the built-in convention): origin at the centroid of the longest boundary
   loop (the DIP cut), ``+x`` toward the tip vertex, ``+y`` toward the nail, ``+z = x × y``.
   The nail side is found as the flattest broad patch of skin: ``+y`` is the unit vector
   ``u ⊥ x`` maximising ``Σ_f area_f · max(0, n_f · u)^8`` over the phalanx's own faces
   (not the caps). The pad is rounder, so its normals spread over more directions; a
   finger being wider than thick, the sides are rounder still. Pass ``nail_direction``
   where this is wrong for a model.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import trimesh

from ._load import MeshError, boundary_edge_counts
from ._mesh import Mesh

MANO_JOINTS = {"thumb": 15, "index": 3}
"""Joint whose skinning weight dominates each digit's distal phalanx."""

MANO_TIPS = {"thumb": 744, "index": 320}
"""Fingertip vertices of the MANO template (the smplx / OpenPose convention)."""

_FLATNESS_POWER = 8  # higher: the flattest patch wins more sharply over rounder ones

# Globals the unpickler may really load: enough for numpy arrays and the builtins that
# Python 2 pickles name. (module, name); Python 2 spellings included.
_ALLOWED = {
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "scalar"),
    ("copy_reg", "_reconstructor"), ("copyreg", "_reconstructor"),
    ("_codecs", "encode"),  # how Python 3 writes bytes at protocols < 3
    ("__builtin__", "object"), ("builtins", "object"),
    ("__builtin__", "set"), ("builtins", "set"),
    ("__builtin__", "frozenset"), ("builtins", "frozenset"),
}


class _StandIn:
    """Inert replacement for a class the unpickler does not load (chumpy, scipy, ...).

    Accepts any constructor arguments and any state; keeps both for inspection.
    """

    origin = "?"  # "module.name" of the class it replaces; set per subclass

    def __new__(cls, *args, **kwargs):
        return super().__new__(cls)

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs, self.state = args, kwargs, None

    def __setstate__(self, state):
        self.state = state


class _Unpickler(pickle.Unpickler):
    """Rebuilds numpy arrays; every other global becomes a :class:`_StandIn` subclass."""

    def __init__(self, file):
        super().__init__(file, encoding="latin1")  # Python 2 str holds ndarray bytes
        self._stand_ins: dict[tuple[str, str], type] = {}

    def find_class(self, module: str, name: str):
        if (module, name) in _ALLOWED:
            if module.startswith("numpy.core.") and hasattr(np, "_core"):
                module = "numpy._core." + module[len("numpy.core."):]  # numpy 2 spelling
            return super().find_class(module, name)
        key = (module, name)
        if key not in self._stand_ins:
            self._stand_ins[key] = type(name, (_StandIn,), {"origin": f"{module}.{name}"})
        return self._stand_ins[key]


def _as_array(value, key: str, path: Path) -> np.ndarray:
    """Return the ndarray behind a pickled value: an ndarray, or a chumpy ``Ch`` holding ``x``."""
    if isinstance(value, _StandIn):
        state = value.state[0] if isinstance(value.state, tuple) else value.state
        if isinstance(state, dict) and "x" in state:
            return _as_array(state["x"], key, path)
        raise MeshError(f"{path}: {key!r} is a {value.origin} without an array 'x' in its "
                        "pickled state; this loader reads plain chumpy Ch values only")
    try:
        return np.asarray(value)
    except Exception as err:
        raise MeshError(f"{path}: {key!r} is not an array ({type(value).__name__})") from err


def read_mano_pickle(pkl_path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read the arrays of a MANO model pickle, without chumpy and without running its code.

    Parameters
    ----------
    pkl_path : ``MANO_RIGHT.pkl`` / ``MANO_LEFT.pkl`` (or any pickle of the same layout).

    Returns
    -------
    ``{"v_template": (V, 3) float64 metres, "f": (F, 3) int64, "weights": (V, J) float64}``,
    plus ``"kintree_table"`` (2, J) int64 where the file has it.

    Raises
    ------
    MeshError
        The file is missing, not a pickle of a dict, or lacks a key.
    """
    path = Path(pkl_path)
    if not path.is_file():
        raise MeshError(f"{path}: no such file")
    try:
        with open(path, "rb") as fh:
            data = _Unpickler(fh).load()
    except Exception as err:  # UnpicklingError, EOFError, ValueError, ...: all unreadable
        reason = f"{type(err).__name__}: {err}"
        raise MeshError(f"{path}: not a readable MANO pickle ({reason})") from err
    if not isinstance(data, dict):
        raise MeshError(f"{path}: expected a pickled dict, found {type(data).__name__}")
    missing = [k for k in ("v_template", "f", "weights") if k not in data]
    if missing:
        raise MeshError(f"{path}: not a MANO model, missing {', '.join(missing)}")
    out = {
        "v_template": _as_array(data["v_template"], "v_template", path).astype(np.float64),
        "f": _as_array(data["f"], "f", path).astype(np.int64),
        "weights": _as_array(data["weights"], "weights", path).astype(np.float64),
    }
    if "kintree_table" in data:
        tree = _as_array(data["kintree_table"], "kintree_table", path)
        out["kintree_table"] = tree.astype(np.int64)
    v, f, w = out["v_template"], out["f"], out["weights"]
    shapes_ok = v.ndim == 2 and v.shape[1] == 3 and f.ndim == 2 and f.shape[1] == 3
    if not (shapes_ok and w.ndim == 2 and len(w) == len(v)):
        raise MeshError(f"{path}: unexpected shapes v_template {v.shape}, f {f.shape}, "
                        f"weights {w.shape}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise MeshError(f"{path}: faces index vertices outside [0, {len(v)})")
    return out


def _boundary_edges(faces: np.ndarray) -> np.ndarray:
    """Directed edges ``(E, 2)`` used by exactly one face, in that face's winding."""
    directed = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    _, inverse, uses = np.unique(np.sort(directed, axis=1), axis=0,
                                 return_inverse=True, return_counts=True)
    return directed[uses[inverse.ravel()] == 1]


def _segment(faces: np.ndarray, dominant: np.ndarray, tip: int, n_verts: int) -> np.ndarray:
    """Select the faces ``(F', 3)`` of the digit's distal phalanx (rule 1 of the module docstring)."""
    keep: np.ndarray = np.asarray(dominant[faces].all(axis=1))
    while True:
        idx = np.nonzero(keep)[0]
        if not (faces[idx] == tip).any():
            return faces[:0]
        sub = trimesh.Trimesh(np.zeros((n_verts, 3)), faces[idx], process=False)
        pieces = trimesh.graph.connected_components(sub.face_adjacency, nodes=np.arange(len(idx)))
        piece = next(p for p in pieces if (faces[idx[p]] == tip).any())
        keep[:] = False
        keep[idx[piece]] = True
        boundary = _boundary_edges(faces[keep])
        pinched = np.nonzero(np.bincount(boundary.ravel(), minlength=n_verts) > 2)[0]
        if len(pinched) == 0:
            return faces[keep]
        keep &= ~np.isin(faces, pinched).any(axis=1)


def _loops(boundary: np.ndarray) -> list[np.ndarray]:
    """Trace the boundary loops (vertex ids in edge order) of directed edges with one successor each."""
    successor = dict(zip(boundary[:, 0].tolist(), boundary[:, 1].tolist(), strict=True))
    loops, seen = [], set()
    for start in successor:
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen:
            seen.add(v)
            loop.append(v)
            v = successor[v]
        loops.append(np.array(loop))
    return loops


def _cap(
    vertices: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Close every boundary loop with a fan around its centroid.

    A boundary edge ``a → b`` runs one way in its face; the cap face ``(b, a, centroid)``
    runs it the other way, as a consistent winding requires.

    Returns
    -------
    (vertices, faces, loops) : ``(V + L, 3)`` and ``(F + E, 3)``, with ``L`` loops of ``E``
        edges.
    """
    loops = _loops(_boundary_edges(faces))
    new_verts, new_faces = [vertices], [faces]
    for k, loop in enumerate(loops):
        centre = len(vertices) + k
        new_verts.append(vertices[loop].mean(axis=0, keepdims=True))
        new_faces.append(np.stack([np.roll(loop, -1), loop, np.full(len(loop), centre)], axis=1))
    return np.concatenate(new_verts), np.concatenate(new_faces), loops


def nail_direction_by_flatness(
    vertices: np.ndarray, faces: np.ndarray, axis: np.ndarray
) -> np.ndarray:
    """Find the unit ``u ⊥ axis`` that the flattest broad patch of the surface faces.

    ``u`` maximises ``Σ_f area_f · max(0, n_f · u)^8`` over the directions ``⊥ axis``
    (rule 3 of the module docstring): the best of 720, then polished to the maximum.

    Parameters
    ----------
    vertices : ``(V, 3)`` positions.
    faces : ``(F, 3)`` outward-wound faces of the phalanx skin (caps excluded).
    axis : ``(3,)`` unit phalanx axis.

    Returns
    -------
    ``(3,)`` unit vector.
    """
    tri = vertices[faces]
    area_normal = 0.5 * np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(area_normal, axis=1)
    normal = area_normal / np.maximum(area, 1e-12)[:, None]
    e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    theta = np.linspace(0.0, 2.0 * np.pi, 720, endpoint=False)
    candidates = np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2  # (720, 3)
    score = (np.maximum(0.0, normal @ candidates.T) ** _FLATNESS_POWER * area[:, None]).sum(axis=0)
    u = candidates[int(np.argmax(score))]
    # Polish the grid's best to the exact maximum: there the score's gradient, the weighted
    # sum of normals Σ a (n·u)^(p−1) n, is parallel to u: a fixed point, reached in a few steps.
    for _ in range(20):
        g = (area * np.maximum(0.0, normal @ u) ** (_FLATNESS_POWER - 1)) @ normal
        g -= (g @ axis) * axis
        u = g / np.linalg.norm(g)
    return u


def phalanx_frame(
    vertices: np.ndarray, skin_faces: np.ndarray, origin: np.ndarray, tip: np.ndarray,
    nail_direction: np.ndarray | None = None,
) -> np.ndarray:
    """Compute the rotation ``(3, 3)`` whose rows are the built-in frame's ``x, y, z`` axes.

    Parameters
    ----------
    vertices : ``(V, 3)`` positions.
    skin_faces : ``(F, 3)`` outward faces of the phalanx skin (no caps), for the nail rule.
    origin : ``(3,)`` DIP cut centre.
    tip : ``(3,)`` tip vertex position.
    nail_direction : ``(3,)`` direction toward the nail in the same coordinates; default
        :func:`nail_direction_by_flatness`.

    Returns
    -------
    R : ``(3, 3)`` with ``R @ (p − origin)`` the point in the phalanx frame; ``det R = +1``.

    Raises
    ------
    MeshError
        ``nail_direction`` is parallel to the phalanx axis.
    """
    x = tip - origin
    x = x / np.linalg.norm(x)
    if nail_direction is None:
        y = nail_direction_by_flatness(vertices, skin_faces, x)
    else:
        y = np.asarray(nail_direction, float)
    y = y - (y @ x) * x
    if np.linalg.norm(y) < 1e-9:
        raise MeshError("nail_direction is parallel to the phalanx axis")
    y = y / np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)])


def load_mano(
    pkl_path: str | os.PathLike,
    digit: str,
    tip_vertex: int | None = None,
    *,
    nail_direction: np.ndarray | None = None,
) -> Mesh:
    """Cut the distal phalanx of ``digit`` from a MANO model, closed, in the built-in frame.

    Parameters
    ----------
    pkl_path : the user's ``MANO_RIGHT.pkl`` or ``MANO_LEFT.pkl``; chumpy is not needed.
    digit : ``"thumb"`` (joint 15) or ``"index"`` (joint 3).
    tip_vertex : template vertex of the fingertip; default :data:`MANO_TIPS` (thumb 744,
        index 320).
    nail_direction : ``(3,)`` direction toward the nail in template coordinates, to
        override the flatness rule (module docstring, rule 3).

    Returns
    -------
    Mesh
        Closed and outward-wound, in mm: origin at the DIP cut centre, ``+x`` toward the
        tip, ``+y`` toward the nail; ``length_mm`` is the cut-centre-to-tip distance and
        ``tip_index`` the tip vertex in the new numbering.

    Raises
    ------
    ValueError
        ``digit`` is neither ``"thumb"`` nor ``"index"``.
    MeshError
        Unreadable file, unknown layout, a tip vertex outside the digit's phalanx, or a cut
        that cannot be closed.
    """
    if digit not in MANO_JOINTS:
        raise ValueError(f"digit must be one of {tuple(MANO_JOINTS)}, got {digit!r}")
    path = Path(pkl_path)
    model = read_mano_pickle(path)
    verts_mm = model["v_template"] * 1000.0
    faces, weights = model["f"], model["weights"]
    joint = MANO_JOINTS[digit]
    tip = MANO_TIPS[digit] if tip_vertex is None else int(tip_vertex)
    if weights.ndim != 2 or weights.shape[1] <= joint:
        raise MeshError(f"{path}: weights {weights.shape} have no joint {joint}")
    if not 0 <= tip < len(verts_mm):
        raise MeshError(f"{path}: tip vertex {tip} is out of range for {len(verts_mm)} vertices")
    dominant = np.argmax(weights, axis=1) == joint
    if not dominant[tip]:
        raise MeshError(f"{path}: tip vertex {tip} is not skinned mostly to joint {joint} "
                        f"({digit} distal phalanx); pass tip_vertex")

    skin = _segment(faces, dominant, tip, len(verts_mm))
    if len(skin) == 0:
        raise MeshError(f"{path}: no face of joint {joint} ({digit}) touches tip vertex {tip}")
    used = np.unique(skin)
    renumber = np.full(len(verts_mm), -1)
    renumber[used] = np.arange(len(used))
    vertices, skin = verts_mm[used], renumber[skin]
    vertices, faces_closed, loops = _cap(vertices, skin)
    holes, non_manifold = boundary_edge_counts(faces_closed)
    if not loops or holes or non_manifold:
        raise MeshError(f"{path}: the {digit} cut did not close ({len(loops)} loops, {holes} "
                        f"boundary edges, {non_manifold} non-manifold edges left)")
    closed = trimesh.Trimesh(vertices, faces_closed, process=False)
    if not closed.is_winding_consistent or closed.volume <= 0:
        # MANO is wound outward; a negative volume would mean a mirrored file: flip it all.
        if closed.is_winding_consistent:
            faces_closed, skin = faces_closed[:, ::-1], skin[:, ::-1]
        else:
            raise MeshError(f"{path}: the {digit} cut has inconsistent winding")

    tip_new = int(renumber[tip])
    origin = vertices[len(used) + int(np.argmax([len(loop) for loop in loops]))]
    rotation = phalanx_frame(vertices, skin, origin, vertices[tip_new], nail_direction)
    local = (vertices - origin) @ rotation.T
    return Mesh(local.astype(np.float32), faces_closed.astype(np.int32), tip_new,
                float(local[tip_new, 0]), f"mano-{digit}")
