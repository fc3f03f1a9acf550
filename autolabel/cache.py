"""The on-disk cache of XLA compilations that every entry point shares.

Labelling a session compiles its fit, targets and renderer once per session shape (about
6 s of a 32-frame session's 12 s on two CPU cores); a segmenter's training step and
inference compile too. JAX can keep the compiled executables on disk (its persistent
compilation cache), so that a new process — the next CLI run, a notebook's restarted
kernel, a spawned worker — loads them instead. :func:`enable_compilation_cache` turns that
cache on; the CLI, :func:`~autolabel.label.label_sessions` and
:func:`~autolabel.segment.train_segmenter` call it, so the Python API caches as the CLI
does. A cache that the caller has configured for JAX is kept as it is.

Where: ``$AUTOLABEL_CACHE``, else ``~/.cache/autolabel/jax``; ``AUTOLABEL_CACHE=off``
turns the cache off. Entries are keyed by the computation, the JAX and XLA versions and
the device, so a stale entry is never used, only left behind; but not by the cores the
compiling process could use, while XLA splits a CPU computation into as many parallel
tasks as its thread pool has threads. An executable compiled by a one-core worker
(``--jobs 2`` on two cores) and loaded by a process with two cores ran the fit 1.3× slower
(83.7 against 64.2 ms a frame, 64 noisy frames, 2026-12-24). So each core count has a
folder of its own in the cache: ``<cache>/<N>-cores``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

__all__ = ["default_cache_dir", "enable_compilation_cache", "folder_for_cores", "usable_cores"]

#: Values of ``AUTOLABEL_CACHE`` that turn the cache off.
OFF = ("off", "none", "0")
_PER_CORES = re.compile(r"^\d+-cores$")


def default_cache_dir() -> Path | None:
    """Return the cache folder that ``AUTOLABEL_CACHE`` names (default ``~/.cache/autolabel/jax``), or None if off."""
    value = os.environ.get("AUTOLABEL_CACHE", "")
    if value.strip().lower() in OFF:
        return None
    return Path(value).expanduser() if value else Path.home() / ".cache" / "autolabel" / "jax"


def usable_cores() -> int:
    """Return the cores this process may run on (its CPU affinity), which XLA sizes its thread pool by."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _per_cores(cache: str | os.PathLike, cores: int) -> Path:
    return Path(cache) / f"{cores}-cores"


def folder_for_cores(folder: str | os.PathLike, cores: int) -> Path:
    """Return the folder that a process with ``cores`` cores uses where another one uses ``folder``.

    One core count's part of autolabel's cache (``<cache>/<N>-cores``) becomes that of
    ``cores``; any other folder (one configured for JAX by the caller) is used as it is.
    """
    folder = Path(folder)
    return _per_cores(folder.parent, cores) if _PER_CORES.match(folder.name) else folder


def enable_compilation_cache(directory: str | os.PathLike | None = None, cores: int | None = None) -> Path | None:
    """Turn on JAX's persistent compilation cache in ``directory``; return the folder in use (None: off).

    Parameters
    ----------
    directory : the cache. ``None``: the folder JAX is already configured with, if any
        (``jax_compilation_cache_dir``, ``JAX_COMPILATION_CACHE_DIR``: used as it is), else
        :func:`default_cache_dir`.
    cores : the cores that this process's XLA compiles for (default :func:`usable_cores`):
        the entries go to ``<directory>/<cores>-cores``.

    Every compilation is then cached, however short (``jax_persistent_cache_min_compile_time_secs``
    0): a session's many sub-second compilations add up to seconds. It takes effect even
    where this process has compiled before, into another cache folder or none.
    """
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    configured = getattr(jax.config, "jax_compilation_cache_dir", None)
    if directory is None:
        if configured:
            return Path(configured)
        directory = default_cache_dir()
        if directory is None:
            return None
    folder = _per_cores(directory, cores or usable_cores())
    if configured != str(folder):
        jax.config.update("jax_compilation_cache_dir", str(folder))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        # A cache that JAX has opened keeps its folder until reset.
        compilation_cache.reset_cache()
    return folder
