"""autolabel: 3D fingertip pose labels from two-mirror phone footage by differentiable rendering.

The names a user needs are here; each lives in the module of its stage (DESIGN.md's data
flow), and the conventions (units, frames, cameras) are stated once in
:mod:`autolabel.conventions`::

    import autolabel as al
    report = al.label_sessions(["session01"], "out/labels.parquet", al.LabelSettings())
    labels = al.load("out/labels.parquet")        # dict of numpy arrays

The package imports its parts on first use, so ``import autolabel.datasets`` (what a
trainer needs) does not load JAX.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

#: Public name → the module that defines it.
_EXPORTS = {
    "AutolabelError": "errors",
    "Camera": "rasterizer",
    "FitSettings": "fit",
    "LabelSettings": "label",
    "Mesh": "meshes",
    "PhoneGeometry": "rig",
    "Pose": "rasterizer",
    "QualitySettings": "quality",
    "Rig": "rig",
    "RunSettings": "label",
    "Session": "session",
    "TipSettings": "tips",
    "builtin": "meshes",
    "enable_compilation_cache": "cache",
    "iter_batches": "datasets",
    "label_sessions": "label",
    "load": "datasets",
    "load_mesh": "meshes",
    "load_rig": "rig",
    "make_session": "synth",
    "open_session": "session",
}

__all__ = [
    "AutolabelError", "Camera", "FitSettings", "LabelSettings", "Mesh", "PhoneGeometry", "Pose", "QualitySettings",
    "Rig", "RunSettings", "Session", "TipSettings", "__version__", "builtin", "enable_compilation_cache",
    "iter_batches", "label_sessions", "load", "load_mesh", "load_rig", "make_session", "open_session",
]

if TYPE_CHECKING:
    from .cache import enable_compilation_cache
    from .datasets import iter_batches, load
    from .errors import AutolabelError
    from .fit import FitSettings
    from .label import LabelSettings, RunSettings, label_sessions
    from .meshes import Mesh, builtin, load_mesh
    from .quality import QualitySettings
    from .rasterizer import Camera, Pose
    from .rig import PhoneGeometry, Rig, load_rig
    from .session import Session, open_session
    from .synth import make_session
    from .tips import TipSettings


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'autolabel' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
