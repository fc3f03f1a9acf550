"""The errors autolabel raises for input it cannot use.

Every one derives from :class:`AutolabelError`, so a caller (the command line above all)
can tell bad input, which it reports in one line, from a bug, which it must not hide.
Each message names the file (and the field, row or frame) at fault. The base derives from
``ValueError`` so that code written against the older, per-module errors keeps working.

Failures of single frames are not errors: they are rows with ``accepted = False`` and a
``reason`` (DESIGN.md).
"""

from __future__ import annotations

__all__ = [
    "AutolabelError", "CalibrationError", "DatasetError", "ImageReadError", "MaskError", "MeshError", "ModelError",
    "PreprocessError", "RigError", "SessionError", "SettingsError",
]


class AutolabelError(ValueError):
    """Input that autolabel cannot use; the message names the file and what is wrong."""


class SettingsError(AutolabelError):
    """A settings value, file or command-line option that is not valid; names the field."""


class RigError(AutolabelError):
    """A ``rig.json`` that cannot be used; names the file and the field."""


class SessionError(AutolabelError):
    """A session folder that cannot be labelled; names the file at fault."""


class ImageReadError(AutolabelError):
    """A file that exists but cannot be decoded as an image; names the file."""


class MaskError(AutolabelError):
    """An external mask that cannot be used; names the file and the sizes."""


class PreprocessError(AutolabelError):
    """Preprocessing cannot start (a bad region of interest, no frames); names the file and view."""


class CalibrationError(AutolabelError):
    """Calibration images or results that cannot give a camera; names the view and why."""


class MeshError(AutolabelError):
    """A mesh file that cannot be used as a phalanx; names the file."""


class DatasetError(AutolabelError):
    """A dataset that cannot be written, read or resumed; names the path."""


class ModelError(AutolabelError):
    """A segmenter model file that cannot be used (missing, truncated, another format); names the file."""
