"""Geometric initialisation: start poses from the views' tips and directions (``autolabel.init``)."""

from __future__ import annotations

import numpy as np
import pytest

from autolabel import synth
from autolabel.init import InitSettings
from autolabel.meshes import MeshArrays, builtin
from autolabel.rig import load_rig
from autolabel.targets import frame_targets


def _axis_errors_deg(frames, truth) -> np.ndarray:
    """Angle between each start's phalanx axis (the mesh's ``+x``) and the true one."""
    start = np.asarray(frames.init.rotation)[:, :, 0]
    true = truth.rotation[:, :, 0]
    return np.degrees(np.arccos(np.clip(np.sum(start * true, axis=1), -1.0, 1.0)))


@pytest.fixture(scope="module")
def right_thumb(tmp_path_factory):
    truth = synth.make_session(tmp_path_factory.mktemp("init") / "rt", "right", "thumb", "tap", 6, rgb=False)
    rig = load_rig(truth.path / "rig.json")
    mesh = builtin("thumb")
    return truth, rig, mesh, MeshArrays.from_mesh(mesh)


@pytest.mark.parametrize("turn_deg", [0.0, 60.0])
def test_a_wrong_view_direction_is_outscored_by_the_typical_axis(right_thumb, turn_deg):
    # Perfect masks and tips (the truth's), the rear view's image direction turned: the axis
    # the two views then give is tens of degrees off. The hypothesis along the right thumb's
    # typical axis fits the silhouettes better and starts ~20° off (measured 18-23°; the
    # turned axis's hypotheses alone: 73-80°). With the true direction nothing changes (3-5°).
    truth, rig, mesh, arrays = right_thumb
    c, s = np.cos(np.radians(turn_deg)), np.sin(np.radians(turn_deg))
    preps = []
    for i in range(len(truth.stems)):
        prep = synth.truth_prep(truth, i, rig, mesh)
        prep.axes = prep.axes.copy()
        prep.axes[0] = np.array([[c, -s], [s, c]]) @ prep.axes[0]
        preps.append(prep)
    views_only = frame_targets(preps, rig, "right", "thumb", arrays, init=InitSettings(typical_axis=False))
    both = frame_targets(preps, rig, "right", "thumb", arrays)
    err_views, err_both = _axis_errors_deg(views_only, truth), _axis_errors_deg(both, truth)
    # The start is the hypothesis of least loss: never worse for having more to choose from.
    assert np.all(np.asarray(both.init_loss) <= np.asarray(views_only.init_loss) + 1e-3)
    if turn_deg == 0.0:
        np.testing.assert_allclose(err_both, err_views, atol=1e-3)
        assert err_both.max() < 8.0, err_both
    else:
        assert err_views.min() > 60.0 and err_both.max() < 30.0, (err_views, err_both)
