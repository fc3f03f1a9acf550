"""rig.json round trip and validation errors that name the file and the field."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from autolabel.rasterizer import project
from autolabel.rig import SCHEMA, Rig, RigError, load_rig, rig_from_json, save_rig

from conftest import EYE_MM, TARGET_MM, make_spec


def _rig():
    rear = make_spec(EYE_MM)
    top = make_spec(TARGET_MM + np.array([0.0, -20.0, 140.0]), up=(0.0, 1.0, 0.0), focal=300.0)
    rois = {"rear": np.array([[10.0, 20], [300, 25], [310, 280], [5, 270]]), "top": None}
    return Rig({"rear": rear.camera(), "top": top.camera()}, rois)


def _json():
    return _rig().to_json()


def _write(tmp_path, data, name="rig.json"):
    p = tmp_path / name
    p.write_text(data if isinstance(data, str) else json.dumps(data))
    return p


def test_save_load_roundtrip(tmp_path):
    rig = _rig()
    path = tmp_path / "rig.json"
    save_rig(rig, path)
    assert json.loads(path.read_text())["schema"] == SCHEMA
    assert not list(tmp_path.glob("*.tmp"))
    back = load_rig(path)
    assert back.views == ("rear", "top")
    for v in ("rear", "top"):
        a, b = rig[v], back[v]
        assert b.image_size == a.image_size
        for f in ("K", "dist", "R", "t"):
            np.testing.assert_allclose(np.asarray(getattr(b, f)), np.asarray(getattr(a, f)), rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(back.rois["rear"], rig.rois["rear"])
    assert back.rois["top"] is None
    # Same cameras, same pixels.
    pts = jnp.asarray(TARGET_MM + np.random.default_rng(0).normal(size=(5, 3)) * 5, jnp.float32)
    np.testing.assert_allclose(
        np.asarray(project(back["rear"], pts)[0]), np.asarray(project(rig["rear"], pts)[0]), atol=1e-4
    )
    # Saving again overwrites in place.
    save_rig(back, path)
    assert load_rig(path).views == ("rear", "top")


def test_four_coefficient_dist_and_optional_fields(tmp_path):
    data = _json()
    data["views"]["top"]["dist"] = [0.1, 0.0, 0.0, 0.0]
    del data["views"]["rear"]["dist"]
    del data["views"]["rear"]["roi"]
    rig = load_rig(_write(tmp_path, data))
    np.testing.assert_allclose(np.asarray(rig["top"].dist), [0.1, 0, 0, 0, 0])
    np.testing.assert_allclose(np.asarray(rig["rear"].dist), 0.0)
    assert rig.rois["rear"] is None


def test_stacked_cameras():
    rig = _rig()
    st = rig.stacked()
    assert st.K.shape == (2, 3, 3) and st.t.shape == (2, 3) and st.image_size == rig["rear"].image_size
    np.testing.assert_allclose(np.asarray(st.R[1]), np.asarray(rig["top"].R))


def _mutate(path, value):
    data = _json()
    node = data
    for key in path[:-1]:
        node = node[key]
    if value is KeyError:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return data


_reflect = np.diag([1.0, 1.0, -1.0])

CASES = {
    "missing_view": (("views", "top"), KeyError, ["'top'", "view"]),
    "K_not_3x3": (("views", "rear", "K"), [[300, 0, 128], [0, 300, 128]], ["views.rear.K", "(3, 3)"]),
    "K_not_intrinsic": (("views", "top", "K"), [[300, 0, 128], [0, 300, 128], [0, 1, 1]], ["views.top.K"]),
    "R_not_rotation": (("views", "rear", "R"), (np.eye(3) * 1.2).tolist(), ["views.rear.R", "not a rotation"]),
    "R_reflection": (("views", "top", "R"), (_reflect @ make_spec(EYE_MM).R).tolist(), ["views.top.R", "det"]),
    "missing_t": (("views", "rear", "t"), KeyError, ["views.rear", "'t'"]),
    "t_wrong_shape": (("views", "top", "t"), [1.0, 2.0], ["views.top.t"]),
    "missing_K": (("views", "top", "K"), KeyError, ["views.top", "'K'"]),
    "bad_image_size": (("views", "rear", "image_size"), [256, -1], ["views.rear.image_size"]),
    "bad_dist": (("views", "rear", "dist"), [0.1, 0.2, 0.3], ["views.rear.dist"]),
    "dist_not_numbers": (("views", "top", "dist"), ["k1", 0, 0, 0, 0], ["views.top.dist"]),
    "bad_roi": (("views", "rear", "roi"), [[0, 0], [1, 1]], ["views.rear.roi"]),
    "non_finite": (("views", "rear", "t"), [0.0, float("nan"), 1.0], ["views.rear.t"]),
    "wrong_schema": (("schema",), "autolabel.rig/99", ["schema"]),
    "no_views": (("views",), KeyError, ["views"]),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_errors_name_file_and_field(tmp_path, case):
    path, value, needles = CASES[case]
    p = _write(tmp_path, _mutate(path, value), name=f"{case}_rig.json")
    with pytest.raises(RigError) as err:
        load_rig(p)
    msg = str(err.value)
    assert str(p) in msg, msg
    for needle in needles:
        assert needle in msg, (needle, msg)


def test_det_minus_one_message_is_specific(tmp_path):
    R = _reflect @ make_spec(EYE_MM).R
    assert np.isclose(np.linalg.det(R), -1.0)
    p = _write(tmp_path, _mutate(("views", "rear", "R"), R.tolist()))
    with pytest.raises(RigError, match=r"det R = -1") as err:
        load_rig(p)
    assert "views.rear.R" in str(err.value) and str(p) in str(err.value)


def test_bad_json(tmp_path):
    p = _write(tmp_path, '{"schema": "autolabel.rig/1", "views": {', name="broken.json")
    with pytest.raises(RigError) as err:
        load_rig(p)
    assert str(p) in str(err.value) and "JSON" in str(err.value)


def test_top_level_not_an_object(tmp_path):
    p = _write(tmp_path, "[1, 2, 3]")
    with pytest.raises(RigError, match="top level") as err:
        load_rig(p)
    assert str(p) in str(err.value)


def test_missing_file(tmp_path):
    p = tmp_path / "nowhere" / "rig.json"
    with pytest.raises(RigError) as err:
        load_rig(p)
    assert str(p) in str(err.value) and "not found" in str(err.value)


def test_rig_error_is_value_error_and_source_named():
    with pytest.raises(ValueError) as err:
        rig_from_json(_mutate(("views", "rear", "t"), KeyError), source="sessions/s1/rig.json")
    assert "sessions/s1/rig.json" in str(err.value) and "'t'" in str(err.value)


def test_required_views_can_be_relaxed(tmp_path):
    data = _mutate(("views", "top"), KeyError)
    rig = load_rig(_write(tmp_path, data), required=("rear",))
    assert rig.views == ("rear",)
