"""autolabel.meshes: built-in phalanges, file loading and MANO import."""

from __future__ import annotations

import pickle
import sys
import types

import numpy as np
import pytest
import scipy.sparse
import trimesh

from autolabel.conventions import DIGITS
from autolabel.meshes import Mesh, MeshError, builtin, load_mano, load_mesh
from autolabel.meshes._builtin import _unit_mesh
from autolabel.meshes._mano import MANO_TIPS, nail_direction_by_flatness

# Anatomical ranges (mm) of the distal phalanx with its soft tissue: (length, width).
RANGES = {"thumb": ((22.0, 25.0), (18.0, 20.0)), "index": ((18.0, 21.0), (15.0, 17.0))}


def _trimesh(mesh: Mesh) -> trimesh.Trimesh:
    return trimesh.Trimesh(mesh.vertices.astype(float), mesh.faces, process=False)


def _rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


# --- built-in meshes -------------------------------------------------------------------


@pytest.mark.parametrize("digit", DIGITS)
def test_builtin_anatomical_size(digit):
    m = builtin(digit)
    (lo_len, hi_len), (lo_w, hi_w) = RANGES[digit]
    extent = m.vertices.max(0) - m.vertices.min(0)
    assert lo_len <= extent[0] <= hi_len
    assert m.length_mm == pytest.approx(extent[0], abs=1e-4)
    assert lo_w <= extent[2] <= hi_w  # width: z, across the nail
    assert 0.6 * extent[2] < extent[1] < extent[2]  # thinner (nail to pad) than wide
    assert m.vertices[:, 0].min() == pytest.approx(0.0, abs=1e-6)  # DIP end at the origin
    assert m.name == digit


@pytest.mark.parametrize("digit", DIGITS)
def test_builtin_closed_and_outward(digit):
    m = builtin(digit)
    assert m.vertices.dtype == np.float32 and m.faces.dtype == np.int32
    tm = _trimesh(m)
    assert tm.is_watertight
    assert tm.is_winding_consistent
    assert tm.volume > 0  # counter-clockwise seen from outside
    assert tm.euler_number == 2  # one sphere-like surface, no handles
    assert len(np.unique(m.faces)) == len(m.vertices)  # no unused vertex
    assert 250 <= len(m.faces) <= 450


@pytest.mark.parametrize("digit", DIGITS)
def test_builtin_tip_is_axis_apex(digit):
    m = builtin(digit)
    x = m.vertices[:, 0]
    assert np.argmax(x) == m.tip_index
    assert np.sum(x == x.max()) == 1
    np.testing.assert_allclose(m.tip, [m.length_mm, 0.0, 0.0], atol=1e-6)


@pytest.mark.parametrize("digit", DIGITS)
def test_builtin_shape_asymmetry_taper_and_round_tip(digit):
    m = builtin(digit)
    v, L = m.vertices, m.length_mm
    assert -v[:, 1].min() > 1.15 * v[:, 1].max()  # the pad (−y) is fuller than the nail side
    stations = np.unique(v[:, 0])  # every ring lies in one plane x = const
    half_width = np.array([np.abs(v[v[:, 0] == x, 2]).max() for x in stations])
    assert np.all(np.diff(half_width) < 0.15)  # never widening toward the tip (ring sampling)
    mid = np.argmin(np.abs(stations - 0.5 * L))
    assert half_width[mid] < 0.97 * half_width[0]  # a slightly tapered body
    # Rounded end: near the tip the radius shrinks like sqrt(distance), not linearly (cone).
    near = v[(v[:, 0] > L - 3.0) & (v[:, 0] < L)]
    radius = np.hypot(near[:, 1], near[:, 2])
    assert np.all(radius > 1.5 * np.sqrt(L - near[:, 0]))
    # The nail side is the flattest broad patch: the MANO nail rule finds +y here.
    r = _rotation(3)  # the rule does not depend on how the mesh is placed
    y = nail_direction_by_flatness(v.astype(float) @ r.T, m.faces, r[:, 0])
    assert y @ r[:, 1] > np.cos(np.radians(3.0))


@pytest.mark.parametrize("digit", DIGITS)
def test_builtin_triangles_uniform(digit):
    m = builtin(digit)
    tri = m.vertices.astype(float)[m.faces]
    edges = np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    inradius = area / (0.5 * edges.sum(1))
    aspect = edges.max(1) / (2.0 * np.sqrt(3.0) * inradius)  # 1 for an equilateral triangle
    assert aspect.max() < 1.6
    assert area.max() / area.min() < 2.5
    assert (m.faces == m.tip_index).any(axis=1).sum() <= 6  # no fan of slivers at the tip


def _faces_touching_tile(tri_px: np.ndarray, lo: np.ndarray, size: float) -> int:
    """Faces whose projected triangle ``(F, 3, 2)`` overlaps the square ``[lo, lo + size]²``.

    Separating-axis test: a triangle and a square are disjoint iff their projections are
    disjoint on one of the square's axes or one of the triangle's edge normals.
    """
    corners = lo + size * np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    sep = (tri_px[..., 0].max(1) < lo[0]) | (tri_px[..., 0].min(1) > lo[0] + size)
    sep |= (tri_px[..., 1].max(1) < lo[1]) | (tri_px[..., 1].min(1) > lo[1] + size)
    for i in range(3):
        e = tri_px[:, (i + 1) % 3] - tri_px[:, i]
        n = np.stack([-e[:, 1], e[:, 0]], axis=1)
        t = np.einsum("fk,fvk->fv", n, tri_px)
        c = n @ corners.T
        sep |= (t.max(1) < c.min(1)) | (t.min(1) > c.max(1))
    return int(np.sum(~sep))


def _apex_tile_count(vertices: np.ndarray, faces: np.ndarray, tip: np.ndarray) -> int:
    """Faces on the 8 × 8 px tile centred on the tip, seen end-on (along x) at 2 px/mm."""
    tri_px = 2.0 * (vertices[faces][..., [1, 2]] - tip[[1, 2]])
    return _faces_touching_tile(tri_px, np.array([-4.0, -4.0]), 8.0)


@pytest.mark.parametrize("digit", DIGITS)
def test_builtin_fingertip_end_on_does_not_crowd_a_tile(digit):
    # Seen end-on, every face of the mesh (front, back, the edge-on sides) projects inside
    # 12 px of the tile at the tip, so only the faces on the tile itself say whether the pole
    # is crowded. A pole fan of 32 slivers (control below) crowds it; ours must not.
    m = builtin(digit)
    assert _apex_tile_count(m.vertices.astype(float), m.faces, m.tip) <= 40
    fan = trimesh.creation.capsule(height=m.length_mm - 16.0, radius=8.0, count=[32, 32])
    tip = fan.vertices[np.argmax(fan.vertices[:, 2])]
    end_on = fan.vertices[:, [2, 0, 1]]  # capsule axis z → x
    assert _apex_tile_count(end_on, fan.faces, tip[[2, 0, 1]]) > 40


def test_builtin_scale_and_determinism():
    base = builtin("index")
    big = builtin("index", scale=1.1)
    np.testing.assert_allclose(big.vertices, 1.1 * base.vertices, rtol=1e-6)
    np.testing.assert_array_equal(big.faces, base.faces)
    assert big.length_mm == pytest.approx(1.1 * base.length_mm)
    assert big.tip_index == base.tip_index
    _unit_mesh.cache_clear()
    again = builtin("index")
    np.testing.assert_array_equal(again.vertices, base.vertices)
    np.testing.assert_array_equal(again.faces, base.faces)
    coarse = builtin("thumb", target_faces=120)
    assert abs(len(coarse.faces) - 120) <= 10 and _trimesh(coarse).is_watertight


def test_builtin_rejects_bad_arguments():
    with pytest.raises(ValueError, match="middle"):
        builtin("middle")
    with pytest.raises(ValueError, match="scale"):
        builtin("thumb", scale=0.0)


# --- load_mesh -------------------------------------------------------------------------


@pytest.mark.parametrize("ext", ["ply", "obj", "stl", "glb"])
def test_load_round_trip(tmp_path, ext):
    m = builtin("thumb")
    path = tmp_path / f"thumb.{ext}"
    _trimesh(m).export(path)
    keeps_order = ext in ("ply", "obj")
    got = load_mesh(path, tip_index=m.tip_index if keeps_order else None)
    assert got.name == "thumb"
    assert len(got.vertices) == len(m.vertices) and len(got.faces) == len(m.faces)
    np.testing.assert_allclose(got.tip, m.tip, atol=1e-5)  # None: the principal-axis rule
    # Default length: extent along the long principal axis, a little off x (pad fuller).
    assert got.length_mm == pytest.approx(m.length_mm, abs=0.1)
    tm = _trimesh(got)
    assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0
    if keeps_order:
        np.testing.assert_allclose(got.vertices, m.vertices, atol=1e-5)


def test_load_explicit_length_and_name(tmp_path):
    path = tmp_path / "index.ply"
    _trimesh(builtin("index")).export(path)
    got = load_mesh(path, tip_index=0, length_mm=20.0, name="mine")
    assert (got.tip_index, got.length_mm, got.name) == (0, 20.0, "mine")


def test_load_repairs_winding(tmp_path):
    m = builtin("index")
    faces = m.faces.copy()
    faces[::3] = faces[::3, ::-1]  # a third of the faces turned inside out
    path = tmp_path / "mixed.ply"
    trimesh.Trimesh(m.vertices, faces, process=False).export(path)
    got = load_mesh(path, tip_index=m.tip_index)
    tm = _trimesh(got)
    assert tm.is_winding_consistent and tm.volume == pytest.approx(_trimesh(m).volume, rel=1e-4)
    path = tmp_path / "inverted.ply"
    trimesh.Trimesh(m.vertices, m.faces[:, ::-1], process=False).export(path)
    assert _trimesh(load_mesh(path, tip_index=m.tip_index)).volume > 0


def test_load_errors_name_the_file(tmp_path):
    missing = tmp_path / "nowhere.ply"
    with pytest.raises(MeshError, match="nowhere.ply.*no such file"):
        load_mesh(missing, tip_index=0)

    junk = tmp_path / "junk.ply"
    junk.write_bytes(b"\x00\x01 definitely not a mesh")
    with pytest.raises(MeshError, match="junk.ply"):
        load_mesh(junk, tip_index=0)

    empty = tmp_path / "points.obj"
    empty.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(MeshError, match="points.obj.*no triangles"):
        load_mesh(empty, tip_index=0)

    m = builtin("index")
    holed = tmp_path / "holed.ply"
    trimesh.Trimesh(m.vertices, m.faces[1:], process=False).export(holed)
    with pytest.raises(MeshError, match=r"holed.ply.*not watertight \(3 boundary edges"):
        load_mesh(holed, tip_index=0)

    good = tmp_path / "good.ply"
    _trimesh(m).export(good)
    n = len(m.vertices)
    with pytest.raises(MeshError, match=f"good.ply.*tip_index 9999 is out of range for {n}"):
        load_mesh(good, tip_index=9999)
    with pytest.raises(MeshError, match="good.ply.*out of range"):
        load_mesh(good, tip_index=-1)
    with pytest.raises(TypeError):
        load_mesh(good)  # tip_index is required; None must be asked for explicitly


# --- load_mano ---------------------------------------------------------------------------

_N_VERTS, _N_JOINTS = 778, 16
_RING, _STATIONS = 12, np.arange(0.0, 30.0, 2.5)  # tube vertices per ring, ring x (mm)


def _tube_section(phi: np.ndarray) -> np.ndarray:
    """(y, z) of a D-shaped section: flat nail side (+y), round pad side (−y)."""
    c, s = np.cos(phi), np.sin(phi)
    h, n = np.where(c >= 0, 5.0, 6.5), np.where(c >= 0, 5.0, 2.0)
    r = (np.abs(c / h) ** n + np.abs(s / 8.0) ** n) ** (-1.0 / n)
    return np.stack([r * c, r * s], axis=1)


def _synthetic_mano(index_tip: int = MANO_TIPS["index"]):
    """Build a MANO-layout model: a 30 mm finger tube, rounded at the end.

    It is skinned to joint 3 from x = 15 mm on; the rest of the 778 vertices are unused.
    Returns (model dict in metres, tube frame rotation R0 (template = R0 @ tube + t0), ring
    vertex ids (stations, ring)).
    """
    phi = 2 * np.pi * np.arange(_RING) / _RING
    scale = np.ones(len(_STATIONS))
    scale[-3:] = [0.8, 0.55, 0.3]  # the rounded end
    tube = [np.column_stack([np.full(_RING, x), _tube_section(phi) * k])
            for x, k in zip(_STATIONS, scale, strict=True)]
    tube = np.concatenate(tube + [[[_STATIONS[-1] + 2.0, 0.0, 0.0]]])  # apex last
    ids = np.concatenate([400 + np.arange(len(tube) - 1), [index_tip]])  # apex at 320
    rings = ids[:-1].reshape(len(_STATIONS), _RING)
    faces = []
    for a, b in zip(rings[:-1], rings[1:], strict=True):  # outward: (∂phi, ∂x) with phi from +y to +z
        for j in range(_RING):
            k = (j + 1) % _RING
            faces += [(a[j], a[k], b[k]), (a[j], b[k], b[j])]
    faces += [(rings[-1][j], rings[-1][(j + 1) % _RING], index_tip) for j in range(_RING)]
    r0, t0 = _rotation(7), np.array([40.0, -10.0, 5.0])
    verts = np.zeros((_N_VERTS, 3))
    verts[ids] = tube @ r0.T + t0
    weights = np.zeros((_N_VERTS, _N_JOINTS))
    weights[:, 0] = 1.0
    weights[ids] = 0.0
    distal = tube[:, 0] >= 15.0
    weights[ids[distal], 3] = 0.9
    weights[ids[distal], 2] = 0.1
    weights[ids[~distal], 2] = 1.0
    model = {
        "v_template": verts / 1000.0, "f": np.asarray(faces, np.uint32), "weights": weights,
        "kintree_table": np.array([[2**32 - 1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14],
                                   np.arange(16)], np.int64),
        "J_regressor": scipy.sparse.csc_matrix(np.eye(_N_JOINTS, _N_VERTS)),
        "bs_style": "lbs",
    }
    return model, r0, rings


def _fake_chumpy_pickle(model: dict, protocol: int, monkeypatch) -> bytes:
    """Pickle ``model`` with v_template and weights as ``chumpy.ch.Ch`` objects.

    As the official files hold them, from a stand-in chumpy that exists only while pickling.
    """
    package, module = types.ModuleType("chumpy"), types.ModuleType("chumpy.ch")

    class Ch:  # chumpy pickles its __dict__: the array under "x" plus bookkeeping
        def __init__(self, x):
            self.x = np.asarray(x, np.float64)
            self._dirty_vars = set()
            self._depends_on_deps = {}

        def __getstate__(self):
            return dict(self.__dict__)

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    module.Ch, package.ch = Ch, module
    wrapped = dict(model, v_template=Ch(model["v_template"]), weights=Ch(model["weights"]))
    with monkeypatch.context() as mp:
        mp.setitem(sys.modules, "chumpy", package)
        mp.setitem(sys.modules, "chumpy.ch", module)
        data = pickle.dumps(wrapped, protocol=protocol)
    # Python 2 / numpy 1 wrote numpy.core; the file must read either way.
    return data.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")


@pytest.mark.parametrize("protocol", [0, 2])
def test_load_mano_without_chumpy(tmp_path, monkeypatch, protocol):
    model, r0, rings = _synthetic_mano()
    path = tmp_path / "MANO_RIGHT.pkl"
    path.write_bytes(_fake_chumpy_pickle(model, protocol, monkeypatch))
    assert b"chumpy.ch" in path.read_bytes()
    assert "chumpy" not in sys.modules and "chumpy.ch" not in sys.modules

    m = load_mano(path, "index")
    assert "chumpy" not in sys.modules
    tm = _trimesh(m)
    assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0
    # Distal part: stations x >= 15 mm (6 rings of 12) + apex + one cap centre.
    assert len(m.vertices) == 6 * _RING + 2
    assert len(m.faces) == 5 * 2 * _RING + _RING + _RING
    # Frame: the cut (ring at x = 15 mm) centre at the origin, tip on +x at the far end.
    assert m.length_mm == pytest.approx(29.5 - 15.0, abs=0.3)  # the cut centre sits off-axis
    np.testing.assert_allclose(m.tip, [m.length_mm, 0.0, 0.0], atol=1e-4)
    assert np.argmax(m.vertices[:, 0]) == m.tip_index
    np.testing.assert_allclose(m.vertices[:, 0].min(), 0.0, atol=0.3)
    # +y toward the nail: the flat side's mid vertex (phi = 0) up, the pad's (phi = π) down.
    used = np.unique(np.append(rings[6:], MANO_TIPS["index"]))  # kept, in template order
    nail = int(np.searchsorted(used, rings[8][0]))
    pad = int(np.searchsorted(used, rings[8][_RING // 2]))
    assert m.vertices[nail, 1] > 4.0 and abs(m.vertices[nail, 2]) < 0.5
    assert m.vertices[pad, 1] < -5.0 and abs(m.vertices[pad, 2]) < 0.5
    # Units: mm, rigidly moved (tube cross-section 16 mm wide).
    assert m.vertices[:, 2].max() - m.vertices[:, 2].min() == pytest.approx(16.0, abs=0.3)


@pytest.mark.parametrize("drop", [[(8, 3)], [(6, 0), (8, 0)]], ids=["hole", "pinch"])
def test_load_mano_closes_ragged_cuts(tmp_path, monkeypatch, drop):
    # Vertices skinned to the middle phalanx inside the distal one: a hole (a second boundary
    # loop to cap), or a hole touching the cut at one vertex (a bow-tie boundary).
    model, _, rings = _synthetic_mano()
    for station, j in drop:
        model["weights"][rings[station][j]] = np.eye(_N_JOINTS)[2]
    path = tmp_path / "MANO_RIGHT.pkl"
    path.write_bytes(_fake_chumpy_pickle(model, 2, monkeypatch))
    m = load_mano(path, "index")
    tm = _trimesh(m)
    assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0
    np.testing.assert_allclose(m.tip, [m.length_mm, 0.0, 0.0], atol=1e-4)
    assert 12.0 < m.length_mm < 15.0  # origin still at the DIP cut (x = 15 mm, tip 29.5 mm)


def test_load_mano_nail_direction_override_and_errors(tmp_path, monkeypatch):
    model, r0, _ = _synthetic_mano()
    path = tmp_path / "MANO_LEFT.pkl"
    path.write_bytes(_fake_chumpy_pickle(model, 2, monkeypatch))
    default = load_mano(path, "index")
    flipped = load_mano(path, "index", nail_direction=-(r0 @ [0.0, 1.0, 0.0]))
    np.testing.assert_allclose(flipped.vertices[:, 1], -default.vertices[:, 1], atol=1e-4)
    assert _trimesh(flipped).volume > 0  # still right-handed: z flips with y

    with pytest.raises(MeshError, match="MANO_LEFT.pkl.*tip vertex 5 is not skinned"):
        load_mano(path, "index", tip_vertex=5)
    with pytest.raises(MeshError, match="MANO_LEFT.pkl.*tip vertex 744 is not skinned"):
        load_mano(path, "thumb")  # nothing of joint 15 in the synthetic hand
    with pytest.raises(MeshError, match="nothing.pkl.*no such file"):
        load_mano(tmp_path / "nothing.pkl", "index")
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(b"not a pickle")
    with pytest.raises(MeshError, match="bad.pkl.*not a readable MANO pickle"):
        load_mano(bad, "index")
    partial = tmp_path / "partial.pkl"
    partial.write_bytes(pickle.dumps({"f": model["f"]}, protocol=2))
    with pytest.raises(MeshError, match="partial.pkl.*missing v_template, weights"):
        load_mano(partial, "index")


def test_load_mano_runs_no_code_from_the_pickle(tmp_path):
    class Boom:  # a pickle that would call os.system if the unpickler imported freely
        def __reduce__(self):
            import os
            return (os.system, ("echo pwned > /dev/null",))

    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"v_template": Boom(), "f": 0, "weights": 0}, protocol=2))
    with pytest.raises(MeshError, match="evil.pkl.*'v_template' is a (posix|os|nt).system"):
        load_mano(path, "index")
