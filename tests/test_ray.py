"""Labelling on a Ray cluster (``--ray``): a local cluster started here, actors as the workers, this process writing.

Skipped where Ray is not installed (the ``[ray]`` extra). Two small synthetic sessions are
labelled by two actors and must give the rows of a serial run; an actor killed in the middle
of a run is replaced and its chunk redone.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import pytest

import autolabel
from autolabel.label import LabelJob, RunSettings, label_sessions
from autolabel.meshes import builtin
from autolabel.parallel import label_chunks
from autolabel.session import open_session

from test_jobs import SETTINGS, TOTAL, _rows, _same_rows, serial, sessions  # noqa: F401 - fixtures

ray = pytest.importorskip("ray")

pytestmark = pytest.mark.slow  # labels whole sessions on a Ray cluster


@pytest.fixture(scope="module")
def cluster():
    """A local Ray instance of 2 CPUs whose workers import this checkout's autolabel."""
    here = str(Path(autolabel.__file__).resolve().parents[1])
    path = os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH")) if p)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)  # fork + exec of Ray's processes
        ray.init(num_cpus=2, include_dashboard=False, runtime_env={"env_vars": {"PYTHONPATH": path}},
                 logging_level="ERROR")
    yield
    ray.shutdown()


def test_two_actors_write_the_rows_of_a_serial_run(cluster, sessions, serial, tmp_path):  # noqa: F811
    out = tmp_path / "ray.parquet"
    rep = label_sessions(sessions, out, SETTINGS, progress=False, run=RunSettings(jobs=2, backend="ray"))
    assert rep.workers == 2 and rep.frames == TOTAL
    _same_rows(_rows(out), _rows(serial[0]))
    assert ray.is_initialized()  # a cluster the caller started is left running


def test_a_killed_actor_is_replaced_and_its_chunk_redone(cluster, sessions, serial):  # noqa: F811
    opened = [open_session(s) for s in sessions]
    fixed = {"scale": 1.0, "estimated": False}
    job = LabelJob(tuple(opened), ("a", "b"), {"index": builtin("index")}, SETTINGS, scales={0: fixed, 1: fixed})
    pending = [(i, c) for i in range(2) for c in range(job.chunks(i))]
    got = {}
    with label_chunks(job, pending, RunSettings(jobs=2, backend="ray", retries=1), {}) as stream:
        for result in stream:
            if not got:  # both actors have a chunk now
                actors = stream._pool.actors
                ray.kill(actors[min(actors)], no_restart=True)
            got[(result.session, result.chunk)] = result
    assert sorted(got) == sorted(pending)
    assert stream._pool._next == 3  # one actor started in place of the killed one
    want = _rows(serial[0])
    for (i, _), result in got.items():
        for row in result.rows:
            w = want[(opened[i].name, row["frame"])]
            assert row["accepted"] == w["accepted"] and row["reason"] == w["reason"], row["frame"]
