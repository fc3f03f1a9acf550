"""Settings round-trip through JSON and refuse what they do not know."""

from __future__ import annotations

import dataclasses
import json

import pytest

from autolabel.errors import SettingsError
from autolabel.fit import FitSettings, SolverSettings
from autolabel.label import LabelSettings
from autolabel.settings import from_dict, to_dict
from autolabel.tips import TipSettings


def test_every_default_group_round_trips_through_json():
    s = LabelSettings()
    back = LabelSettings.from_dict(json.loads(json.dumps(s.to_json())))
    assert back == s and hash(back) == hash(s)


def test_changed_settings_round_trip():
    s = dataclasses.replace(
        LabelSettings(), chunk=7,
        fit=dataclasses.replace(FitSettings(), solver=SolverSettings(method="gn", max_steps=9)),
        tips=TipSettings(theta_px={"rear": 30.0}, directions={("top", "*", "*"): "down"}),
    )
    back = from_dict(LabelSettings, json.loads(json.dumps(to_dict(s))))
    assert back == s
    assert back.fit.solver.method == "gn" and back.tips.theta_for("rear") == 30.0


def test_partial_dicts_take_defaults():
    s = LabelSettings.from_dict({"chunk": 8, "fit": {"solver": {"max_steps": 4}}})
    assert s.chunk == 8 and s.fit.solver.max_steps == 4 and s.fit.solver.method == "lm"
    assert s.quality == LabelSettings().quality


def test_unknown_keys_and_bad_values_name_the_field():
    with pytest.raises(SettingsError, match=r"LabelSettings\.fit\.solver: unknown setting 'mthod'"):
        LabelSettings.from_dict({"fit": {"solver": {"mthod": "gn"}}})
    with pytest.raises(SettingsError, match=r"LabelSettings\.chunk: expected int"):
        LabelSettings.from_dict({"chunk": "many"})
    with pytest.raises(SettingsError, match="solver method"):
        LabelSettings.from_dict({"fit": {"solver": {"method": "adam"}}})
    with pytest.raises(SettingsError, match="chunk must be at least 1"):
        LabelSettings.from_dict({"chunk": 0})


def test_fixed_length_tuples_round_trip():
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Colour:
        rgb: tuple[float, float, float] = (0.5, 0.25, 1.0)
        size: tuple[int, int] = (3, 4)

    assert from_dict(Colour, json.loads(json.dumps(to_dict(Colour((1.0, 2.0, 3.0), (5, 6)))))) == Colour(
        (1.0, 2.0, 3.0), (5, 6))
    with pytest.raises(SettingsError, match=r"Colour\.size\[1\]: expected int"):
        from_dict(Colour, {"size": [1, "x"]})
