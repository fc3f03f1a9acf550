"""Run configuration files: every setting of a labelling run in one TOML file.

A configuration has two tables. ``[label]`` holds :class:`~autolabel.label.LabelSettings`,
what decides the labels (stored in the dataset, fingerprinted for ``--resume``), its groups
as sub-tables (``[label.fit.solver]``, ``[label.quality]``, ...); ``[run]`` holds
:class:`~autolabel.label.RunSettings`, how the run executes (workers, lanes, device, Ray),
which never changes a label and never blocks a resume. Every key is optional: a missing
one keeps its default (or the value it had, see :func:`merge`), and a misspelt one is an
error that names the file and the key path.

``autolabel label --print-config`` writes a complete file, every setting with its default
and a line on what it does::

    autolabel label --print-config > run.toml       # edit, then
    autolabel label s01 s02 --out labels.parquet --config run.toml

TOML has no null: a setting whose value is ``None`` is written as a comment, and left out
it keeps its default (``None`` for every such setting today).

Examples
--------
>>> from autolabel.label import LabelSettings, RunSettings
>>> text = config_toml(LabelSettings(), RunSettings())
>>> parse_config(text) == (LabelSettings(), RunSettings())
True
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import textwrap
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from .errors import SettingsError
from .settings import from_dict, to_dict

__all__ = ["config_toml", "dataset_settings", "load_config", "merge", "parse_config", "resolve"]

TABLES = ("label", "run")


def merge(base: Mapping[str, Any], changes: Mapping[str, Any]) -> dict[str, Any]:
    """Return ``base`` with the keys of ``changes`` replaced, tables merged key by key (lists replaced whole)."""
    out = dict(base)
    for key, value in changes.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def parse_config(text: str, label=None, run=None, where: str = "<config>"):
    """Read the settings of the TOML ``text`` of a run configuration, over ``label`` and ``run``.

    Parameters
    ----------
    text : the configuration (module docstring).
    label, run : the settings its keys change (default the defaults).
    where : the configuration's name in error messages (its path).

    Returns
    -------
    (LabelSettings, RunSettings)

    Raises
    ------
    SettingsError
        naming ``where`` and the key: not TOML, a table other than ``[label]`` and ``[run]``,
        a key that is no setting, a value of the wrong type or one the settings refuse.
    """
    from .label import LabelSettings, RunSettings

    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SettingsError(f"{where}: not a valid TOML file: {e}") from None
    unknown = sorted(set(data) - set(TABLES))
    if unknown:
        raise SettingsError(f"{where}: unknown table or key {unknown[0]!r} (a configuration has [label] and [run])")
    out = []
    for name, cls, base in (("label", LabelSettings, label), ("run", RunSettings, run)):
        table = data.get(name, {})
        if not isinstance(table, Mapping):
            raise SettingsError(f"{where}: {name} must be a table ([{name}]), got {table!r}")
        base = base if base is not None else cls()
        out.append(from_dict(cls, merge(to_dict(base), table), f"{where}: [{name}]") if table else base)
    return out[0], out[1]


def load_config(path: str | os.PathLike, label=None, run=None):
    """Read a run configuration file (:func:`parse_config`); ``SettingsError`` naming it if it cannot be used."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SettingsError(f"{path}: configuration file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SettingsError(f"{path}: cannot read the configuration ({e})") from None
    return parse_config(text, label, run, str(path))


def dataset_settings(path: str | os.PathLike):
    """Return the :class:`~autolabel.label.LabelSettings` a dataset was labelled with (its stored ``settings``).

    Raises
    ------
    SettingsError
        naming the dataset when it holds no settings, or settings this version cannot use
        (the key is named).
    """
    from .datasets import metadata
    from .label import LabelSettings

    path = Path(path)
    if not path.exists():
        raise SettingsError(f"{path}: dataset not found (--settings-from)")
    stored = metadata(path).get("settings")
    if not isinstance(stored, Mapping):
        raise SettingsError(f"{path}: holds no stored settings (not a dataset written by autolabel label?)")
    return from_dict(LabelSettings, stored, f"{path}: settings")


def resolve(config: str | os.PathLike | None = None, settings_from: str | os.PathLike | None = None,
            label_changes: Mapping[str, Any] | None = None, run_changes: Mapping[str, Any] | None = None,
            run=None, where: str = "command line"):
    """Put together the settings of a run, each source over the one before.

    Parameters
    ----------
    config : a run configuration file (:func:`load_config`).
    settings_from : a dataset whose stored label settings replace the defaults
        (:func:`dataset_settings`); the configuration and the changes then apply over them.
    label_changes, run_changes : the last word (a command line's options), as nested
        dictionaries of :class:`~autolabel.label.LabelSettings` and
        :class:`~autolabel.label.RunSettings` fields.
    run : the run settings to start from (default ``RunSettings()``).
    where : the changes' name in error messages.

    Returns
    -------
    (LabelSettings, RunSettings)
    """
    from .label import LabelSettings, RunSettings

    label = dataset_settings(settings_from) if settings_from is not None else LabelSettings()
    run = run if run is not None else RunSettings()
    if config is not None:
        label, run = load_config(config, label, run)
    if label_changes:
        label = from_dict(LabelSettings, merge(to_dict(label), label_changes), f"{where}: label settings")
    if run_changes:
        run = from_dict(RunSettings, merge(to_dict(run), run_changes), f"{where}: run settings")
    return label, run


# ----------------------------------------------------------------------------- writing


def config_toml(label, run) -> str:
    """Write a complete run configuration: every setting of ``label`` and ``run``, with a line on what it does."""
    lines = ["# autolabel run configuration: autolabel label SESSION... --out DATASET --config THIS.toml",
             "# [label]: what decides the labels (stored in the dataset; --resume needs them unchanged).",
             "# [run]: how the run executes (never changes a label, never blocks a resume)."]
    for name, settings in (("label", label), ("run", run)):
        _table(settings, [name], lines)
    return "\n".join(lines) + "\n"


def _table(settings, path: list[str], lines: list[str]) -> None:
    notes = _field_notes(type(settings))
    fields = [f for f in dataclasses.fields(settings) if f.init]
    groups = [f for f in fields if dataclasses.is_dataclass(getattr(settings, f.name))]
    lines += ["", f"[{'.'.join(path)}]"]
    doc = (type(settings).__doc__ or "").strip().splitlines()
    if doc:
        lines.append(f"# {doc[0]}")
    for f in fields:
        if f in groups:
            continue
        value = to_dict(getattr(settings, f.name))
        if f.name in notes:
            lines += [f"# {line}" for line in textwrap.wrap(notes[f.name], 96)]
        lines.append(f"# {f.name}: none (leave out)" if value is None else f"{f.name} = {_toml_value(value)}")
    for f in groups:
        _table(getattr(settings, f.name), [*path, f.name], lines)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)  # JSON's escapes are TOML's
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise SettingsError(f"cannot write {value!r} in a TOML configuration")


_FIELD = re.compile(r"^(\w+(?:, \w+)*) : (.*)$")


def _field_notes(cls) -> dict[str, str]:
    """Each field's entry in the class docstring's ``Attributes`` section, as one line of text."""
    lines = (cls.__doc__ or "").splitlines()
    notes: dict[str, str] = {}
    inside, indent, names = False, None, []
    for i, line in enumerate(lines):
        text = line.strip()
        if text and i + 1 < len(lines) and set(lines[i + 1].strip()) == {"-"}:
            inside, names = text == "Attributes", []  # a section header
            continue
        if not inside or set(text) == {"-"}:
            continue
        m = _FIELD.match(text)
        if m and indent in (None, len(line) - len(line.lstrip())):
            indent = len(line) - len(line.lstrip())
            names = m.group(1).split(", ")
            for name in names:
                notes[name] = m.group(2)
        elif text:
            for name in names:
                notes[name] += " " + text
    return notes
