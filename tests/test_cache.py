"""The on-disk compilation cache (autolabel.cache), in fresh interpreters: JAX decides once per process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# Compiles one function before the cache is turned on (so JAX has already decided it has
# none), then another after; prints what it saw as JSON.
_SCRIPT = r"""
import json, os, sys
import jax, jax.numpy as jnp
from jax import monitoring
from autolabel.cache import default_cache_dir, enable_compilation_cache

events = []
monitoring.register_event_listener(lambda name, **kw: events.append(name))
if len(sys.argv) > 3:  # fewer cores, as a worker has
    os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[: int(sys.argv[3])])
if sys.argv[1] == "early":
    jax.jit(lambda x: x - 1.0)(jnp.ones(3)).block_until_ready()
where = enable_compilation_cache(None if sys.argv[2] == "-" else sys.argv[2])
jax.jit(lambda x: jnp.sin(x) * 3.0 + x ** 2)(jnp.ones(7)).block_until_ready()
print(json.dumps({"dir": None if where is None else str(where), "cores": len(os.sched_getaffinity(0)),
                  "default": None if default_cache_dir() is None else str(default_cache_dir()),
                  "hits": events.count("/jax/compilation_cache/cache_hits")}))
"""


def _run(tmp_path: Path, *args: str, **env: str) -> dict:
    environ = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "AUTOLABEL_CACHE")}
    environ.update(JAX_PLATFORMS="cpu", HOME=str(tmp_path / "home"), PYTHONPATH=str(REPO), **env)
    proc = subprocess.run([sys.executable, "-c", _SCRIPT, *args], capture_output=True, text=True, env=environ,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _entries(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if p.is_file()] if folder.is_dir() else []


def test_cache_turned_on_after_a_compilation_is_written_then_read_by_the_next_process(tmp_path):
    cache = tmp_path / "cache"
    first = _run(tmp_path, "early", str(cache))
    assert first["dir"] == str(cache / f"{first['cores']}-cores") and first["hits"] == 0
    assert _entries(cache), "nothing was written to the cache"
    second = _run(tmp_path, "late", str(cache))
    assert second["hits"] >= 1


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs two cores to give a process fewer")
def test_a_process_with_fewer_cores_neither_reads_nor_writes_the_others_entries(tmp_path):
    # XLA compiles for its thread pool's size, which the cache's keys do not hold.
    cache = tmp_path / "cache"
    many = _run(tmp_path, "late", str(cache))
    one = _run(tmp_path, "late", str(cache), "1")
    assert one["cores"] == 1 and one["dir"] == str(cache / "1-cores") and one["hits"] == 0
    assert many["dir"] == str(cache / f"{many['cores']}-cores") != one["dir"]
    assert _entries(cache / "1-cores") and _entries(Path(many["dir"]))
    assert _run(tmp_path, "late", str(cache), "1")["hits"] >= 1


def test_another_folder_given_after_a_cached_compilation_is_used(tmp_path):
    before, after = tmp_path / "before", tmp_path / "after"
    got = _run(tmp_path, "early", str(after), JAX_COMPILATION_CACHE_DIR=str(before),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    assert got["dir"] == str(after / f"{got['cores']}-cores")
    # JAX had opened the first folder for the first compilation; the second goes to the new one.
    assert _entries(before) and _entries(after)


def test_default_folder_comes_from_the_environment(tmp_path):
    got = _run(tmp_path, "late", "-")
    assert got["default"] == str(tmp_path / "home" / ".cache" / "autolabel" / "jax")
    assert got["dir"] == str(Path(got["default"]) / f"{got['cores']}-cores")
    assert _entries(Path(got["dir"]))
    mine = tmp_path / "mine"
    assert _run(tmp_path, "late", "-", AUTOLABEL_CACHE=str(mine))["dir"] == str(mine / f"{got['cores']}-cores")
    off = _run(tmp_path, "late", "-", AUTOLABEL_CACHE="off")
    assert off["dir"] is None and off["default"] is None


@pytest.mark.parametrize("autolabel_cache", ["", "off"])
def test_a_cache_jax_is_configured_with_is_kept(tmp_path, autolabel_cache):
    theirs = tmp_path / "theirs"
    got = _run(tmp_path, "early", "-", JAX_COMPILATION_CACHE_DIR=str(theirs), AUTOLABEL_CACHE=autolabel_cache,
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    assert got["dir"] == str(theirs)
    assert _entries(theirs)
    assert not (tmp_path / "home" / ".cache").exists()


_WORKER = r"""
import json, sys
import jax
from autolabel.parallel import WorkerSetup, set_up_worker
set_up_worker(WorkerSetup(threads=1, cache_dir=sys.argv[1]))
print(json.dumps({"dir": jax.config.jax_compilation_cache_dir}))
"""


@pytest.mark.parametrize("given, expected", [("cache/2-cores", "cache/1-cores"), ("theirs", "theirs")])
def test_a_worker_uses_its_own_core_counts_folder_of_autolabels_cache(tmp_path, given, expected):
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "AUTOLABEL_CACHE")}
    env.update(JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-c", _WORKER, str(tmp_path / given)], capture_output=True, text=True,
                          env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads(proc.stdout.strip().splitlines()[-1])["dir"] == str(tmp_path / expected)
