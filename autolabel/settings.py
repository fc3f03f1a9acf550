"""Settings as frozen dataclasses, to and from JSON-compatible dictionaries.

Every group of settings in autolabel (:class:`~autolabel.label.LabelSettings` and the
groups it holds) is a frozen dataclass of numbers, strings, tuples and nested groups.
:func:`to_dict` writes one as plain JSON types; :func:`from_dict` rebuilds it, checking
each key against the dataclass's fields, so that ``from_dict(cls, to_dict(s)) == s`` and a
misspelt key in a run configuration is an error that names it rather than a silent default.

Examples
--------
>>> from autolabel.label import LabelSettings
>>> s = LabelSettings()
>>> from_dict(LabelSettings, to_dict(s)) == s
True
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

import numpy as np

from .errors import SettingsError

__all__ = ["from_dict", "to_dict"]

T = TypeVar("T")


def to_dict(settings: Any) -> Any:
    """Convert ``settings`` (a dataclass, possibly nested) to JSON types: dicts, lists, numbers, strings."""
    if dataclasses.is_dataclass(settings) and not isinstance(settings, type):
        return {f.name: to_dict(getattr(settings, f.name)) for f in dataclasses.fields(settings)}
    if isinstance(settings, Mapping):
        return {str(k): to_dict(v) for k, v in settings.items()}
    if isinstance(settings, (list, tuple)):
        return [to_dict(v) for v in settings]
    if isinstance(settings, (np.floating, np.integer, np.bool_)):
        return settings.item()
    return settings


def _convert(value: Any, hint: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint) and isinstance(hint, type):
        if isinstance(value, hint):
            return value
        return from_dict(hint, value, where)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        for arg in args:
            if arg is not type(None):
                return _convert(value, arg, where)
    if origin is tuple or hint is tuple:
        if not isinstance(value, (list, tuple)):
            raise SettingsError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if args and len(args) == len(value):
            return tuple(_convert(v, a, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
        return tuple(_freeze(v) for v in value)
    if hint is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if hint is int and isinstance(value, float) and value.is_integer():
        return int(value)
    if hint in (int, float, str, bool) and not isinstance(value, hint):
        raise SettingsError(f"{where}: expected {hint.__name__}, got {value!r}")
    return _freeze(value)


def _freeze(value: Any) -> Any:
    """Turn lists (from JSON) into tuples, so that frozen settings stay hashable."""
    if isinstance(value, list):
        return tuple(_freeze(v) for v in value)
    return value


def from_dict(cls: type[T], data: Mapping[str, Any], where: str | None = None) -> T:
    """Build the settings dataclass ``cls`` from a dictionary such as :func:`to_dict` writes.

    Parameters
    ----------
    cls : a (frozen) dataclass type; nested dataclass fields are built recursively.
    data : field values by name; missing fields take their defaults.
    where : the name of ``data`` in error messages (default the class name).

    Returns
    -------
    An instance of ``cls``.

    Raises
    ------
    SettingsError
        Naming the key when ``data`` has a key that is not a field of ``cls``, or a value of
        the wrong type, or one the dataclass itself refuses.
    """
    where = where or cls.__name__
    if not isinstance(data, Mapping):
        raise SettingsError(f"{where}: expected a table of settings, got {data!r}")
    if not (dataclasses.is_dataclass(cls) and isinstance(cls, type)):
        raise TypeError(f"{cls!r} is not a dataclass")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise SettingsError(f"{where}: unknown setting {unknown[0]!r} (known: {', '.join(sorted(fields))})")
    hints = typing.get_type_hints(cls)
    kwargs = {name: _convert(value, hints.get(name, Any), f"{where}.{name}") for name, value in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:  # SettingsError included: say where
        raise SettingsError(f"{where}: {e}") from None
