"""Where a dataset's rows point: session folders relative to a base, masks relative to the dataset.

A row's ``session_path`` is stored relative to the dataset's *session root*: the dataset
folder itself (the default: a dataset moved together with its sessions still finds them),
or the folder given as ``session_root`` when it was written (``autolabel label --root``),
recorded in the metadata as ``session_root``. ``mask_rear``/``mask_top`` are relative to the
dataset folder (they live inside it). Stored paths use ``/`` on every system. A reader can
give another ``root`` for the sessions (:func:`autolabel.datasets.load`), which is how a
dataset moved to another machine is pointed at the sessions' new place; :func:`resolve_path`
makes the absolute paths that :func:`~autolabel.datasets.load` returns.
"""

from __future__ import annotations

import os
from pathlib import Path, PurePosixPath


def relative_path(path: str | os.PathLike, base: str | os.PathLike) -> str:
    """``path`` relative to ``base``, with ``/`` separators; absolute where no relative path exists.

    Parameters
    ----------
    path : an absolute folder or file (a relative one is taken as relative to the current
        directory).
    base : the folder it is stored relative to.

    Examples
    --------
    >>> relative_path("/data/sessions/s01", "/data/out/D.parquet")
    '../../sessions/s01'
    """
    path, base = os.path.abspath(path), os.path.abspath(base)
    try:
        rel = os.path.relpath(path, base)
    except ValueError:  # another drive on Windows
        return Path(path).as_posix()
    return Path(rel).as_posix()


def resolve_path(stored: str, base: str | os.PathLike) -> str:
    """Return the absolute, normalised path that a stored path names; ``""`` stays ``""``.

    An absolute ``stored`` path (what datasets of format 1 hold) is kept as it is.
    """
    if not stored:
        return ""
    if PurePosixPath(stored).is_absolute() or os.path.isabs(stored):
        return os.path.normpath(stored)
    return os.path.normpath(os.path.join(os.path.abspath(base), *PurePosixPath(stored).parts))
