"""Run configuration files (``--config``, ``--print-config``, ``--settings-from``) and run settings.

No labelling here: settings are checked as values, the CLI is called in this process for
what does not label, and a dataset's stored settings come from a dataset written directly.
"""

from __future__ import annotations

import dataclasses
import tomllib

import pytest

from autolabel import cli
from autolabel.config import config_toml, dataset_settings, load_config, parse_config, resolve
from autolabel.datasets import DatasetWriter
from autolabel.errors import AutolabelError, SettingsError
from autolabel.fit import FitSettings, SolverSettings
from autolabel.label import LabelSettings, RunSettings

CHANGED = LabelSettings(chunk=8, context=3, fit=FitSettings(solver=SolverSettings(method="gn", max_steps=9)))


def test_printed_defaults_read_back_as_the_defaults():
    text = config_toml(LabelSettings(), RunSettings())
    assert parse_config(text) == (LabelSettings(), RunSettings())
    data = tomllib.loads(text)
    assert set(data) == {"label", "run"}
    assert data["label"]["fit"]["solver"]["method"] == "lm" and data["run"]["lanes"] == 1
    # Every setting is there, each with a comment on what it does.
    assert "beta_vertex: none" in text  # None cannot be written in TOML
    assert "# frames per dataset chunk" in text


def test_changed_settings_round_trip():
    run = RunSettings(jobs=3, threads=2, device="cpu", backend="ray", address="ray://head:10001", retries=0,
                      continue_on_error=True)
    assert parse_config(config_toml(CHANGED, run)) == (CHANGED, run)


def test_a_partial_file_changes_only_its_keys(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text('[label]\nchunk = 16\n[label.fit.solver]\nmax_steps = 7\n[run]\njobs = 2\n')
    label, run = load_config(path)
    assert label.chunk == 16 and label.fit.solver.max_steps == 7
    assert label.fit.solver.method == "lm" and label.context == LabelSettings().context
    assert run == RunSettings(jobs=2)
    # Over other settings, what the file leaves out keeps their values.
    label, _ = load_config(path, CHANGED)
    assert label.chunk == 16 and label.fit.solver == SolverSettings(method="gn", max_steps=7)


@pytest.mark.parametrize("text, words", [
    ("[label.fit.solver]\nmethd = 'gn'\n", ["[label].fit.solver", "'methd'", "method"]),
    ("[label]\nchunk = 'x'\n", ["[label].chunk", "expected int"]),
    ("[label]\nchunk = 0\n", ["[label]", "chunk must be at least 1"]),
    ("[run]\njobs = 0\n", ["[run]", "jobs must be at least 1"]),
    ("[run]\ndevice = 'tpu'\n", ["[run]", "device"]),
    ("[labels]\nchunk = 4\n", ["'labels'", "[label] and [run]"]),
    ("chunk = 4\n", ["'chunk'"]),
    ("[label\n", ["not a valid TOML file"]),
])
def test_a_bad_file_is_an_error_naming_it_and_the_key(tmp_path, text, words):
    path = tmp_path / "run.toml"
    path.write_text(text)
    with pytest.raises(SettingsError) as e:
        load_config(path)
    message = str(e.value)
    assert message.startswith(str(path)), message
    for word in words:
        assert word in message, message


def test_a_missing_file_is_named(tmp_path):
    with pytest.raises(SettingsError, match="run.toml: configuration file not found"):
        load_config(tmp_path / "run.toml")


def _dataset(path, settings: LabelSettings):
    """A dataset (one empty chunk) that stores ``settings``, as a labelling run stores them."""
    with DatasetWriter(path, {"settings": settings.to_json()}) as w:
        w.write_chunk("s01", 0, [])
    return path


def test_settings_from_a_dataset(tmp_path):
    data = _dataset(tmp_path / "d.parquet", CHANGED)
    assert dataset_settings(data) == CHANGED
    with pytest.raises(SettingsError, match="dataset not found"):
        dataset_settings(tmp_path / "missing.parquet")
    (tmp_path / "empty").mkdir()
    with pytest.raises(AutolabelError, match="empty: not an autolabel dataset"):
        dataset_settings(tmp_path / "empty")
    with DatasetWriter(tmp_path / "bare.parquet", {"rig": {}}) as w:
        w.write_chunk("s01", 0, [])
    with pytest.raises(SettingsError, match="bare.parquet: holds no stored settings"):
        dataset_settings(tmp_path / "bare.parquet")


def test_each_source_overrides_the_one_before(tmp_path):
    data = _dataset(tmp_path / "d.parquet", CHANGED)
    path = tmp_path / "run.toml"
    path.write_text("[label]\ncontext = 5\n[run]\nlanes = 4\n")
    label, run = resolve(path, data, {"fit": {"solver": {"max_steps": 11}}}, {"jobs": 2}, RunSettings(jobs=None))
    # the dataset's settings, then the file's context, then the command line's steps
    assert label == dataclasses.replace(CHANGED, context=5,
                                        fit=FitSettings(solver=SolverSettings(method="gn", max_steps=11)))
    assert run == RunSettings(lanes=4, jobs=2)
    assert resolve(run=RunSettings(jobs=None)) == (LabelSettings(), RunSettings(jobs=None))


def test_run_settings_refuse_bad_values():
    for bad in (dict(jobs=0), dict(lanes=0), dict(threads=0), dict(retries=-1), dict(device="tpu"),
                dict(backend="dask")):
        with pytest.raises(SettingsError):
            RunSettings(**bad)


# ----------------------------------------------------------------------------- the command line


def test_print_config_writes_the_effective_settings(tmp_path, capsys):
    path = tmp_path / "run.toml"
    path.write_text("[label]\ncontext = 5\n")
    assert cli.main(["label", "--print-config", "--config", str(path), "--chunk", "8", "--solver", "gn",
                     "--jobs", "2", "--ray", "auto", "--continue-on-error"]) == 0
    text = capsys.readouterr().out
    label, run = parse_config(text)
    assert (label.chunk, label.context, label.fit.solver.method) == (8, 5, "gn")
    assert label.fit.solver.max_steps == SolverSettings().max_steps  # --solver changes the method only
    assert run == RunSettings(jobs=2, backend="ray", address="auto", continue_on_error=True)
    # The defaults, as the command line has them: a worker per core (jobs left out).
    assert cli.main(["label", "--print-config"]) == 0
    label, run = parse_config(capsys.readouterr().out, run=RunSettings(jobs=None))
    assert label == LabelSettings() and run == RunSettings(jobs=None)


def test_config_errors_exit_1_naming_the_file(tmp_path, capsys):
    path = tmp_path / "run.toml"
    path.write_text("[label.fit]\nsolvr = 1\n")
    assert cli.main(["label", "s01", "--out", str(tmp_path / "o.parquet"), "--config", str(path)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(path) in err[0] and "'solvr'" in err[0], err
    assert cli.main(["label", "s01", "--out", str(tmp_path / "o.parquet"), "--settings-from",
                     str(tmp_path / "nothing.parquet")]) == 1
    assert "nothing.parquet: dataset not found" in capsys.readouterr().err
    assert not (tmp_path / "o.parquet").exists()
