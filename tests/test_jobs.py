"""Labelling with several workers (``--jobs``): real spawned processes, one writer, the rows of a serial run.

Two small synthetic sessions (two chunks each) are labelled once in this process and once by
two spawned workers; every row must agree. A worker killed in the middle of a run is
replaced and its chunk redone; a run resumed with other execution settings keeps the chunks
written before. The scheduling rules are checked on their own, without processes.
"""

from __future__ import annotations

import dataclasses
import types
import warnings
from collections import deque
from pathlib import Path

import numpy as np
import pytest

from autolabel import cli, synth
from autolabel.config import parse_config
from autolabel.datasets import load, metadata
from autolabel.label import LabelJob, LabelReport, LabelSettings, RunSettings, label_sessions
from autolabel.meshes import builtin
from autolabel.parallel import ChunkStream, _pieces, label_chunks, plan_workers
from autolabel.session import open_session

pytestmark = pytest.mark.slow  # labels whole sessions, in spawned processes

SETTINGS = LabelSettings(chunk=8)
FRAMES = (14, 12)  # finger frames per session, after one without the finger: two chunks each
TOTAL = sum(FRAMES) + len(FRAMES)


def _rows(path) -> dict[tuple[str, str], dict]:
    d = load(path)
    return {(d["session"][i], d["frame"][i]): {k: d[k][i] for k in ("tip", "rotation", "accepted", "reason")}
            for i in range(len(d["frame"]))}


def _same_rows(a, b) -> None:
    assert a.keys() == b.keys()
    for key in a:
        ra, rb = a[key], b[key]
        assert ra["accepted"] == rb["accepted"] and ra["reason"] == rb["reason"], key
        np.testing.assert_allclose(np.asarray(ra["tip"], float), np.asarray(rb["tip"], float), atol=1e-4,
                                   err_msg=str(key))
        np.testing.assert_allclose(np.asarray(ra["rotation"], float), np.asarray(rb["rotation"], float),
                                   atol=1e-5, err_msg=str(key))


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    root = tmp_path_factory.mktemp("jobs")
    return [synth.make_session(root / f"s{k}", "right", "index", "tap", n, rgb=True, no_finger_frames=1,
                               seed=k).path for k, n in enumerate(FRAMES, start=1)]


@pytest.fixture(scope="module")
def serial(sessions, tmp_path_factory):
    out = tmp_path_factory.mktemp("serial") / "serial.parquet"
    rep = label_sessions(sessions, out, SETTINGS, progress=False, run=RunSettings(jobs=1))
    assert rep.workers == 1 and rep.frames == TOTAL
    return out, rep


def test_two_workers_write_the_rows_of_a_serial_run(sessions, serial, tmp_path):
    out = tmp_path / "jobs.parquet"
    rep = label_sessions(sessions, out, SETTINGS, progress=False, run=RunSettings(jobs=2))
    assert rep.workers == 2
    assert (rep.frames, rep.accepted, rep.skipped_chunks) == (serial[1].frames, serial[1].accepted, 0)
    rows = _rows(out)
    assert len(rows) == TOTAL
    assert sum(bool(r["accepted"]) for r in rows.values()) > len(rows) // 2  # labels, not only rejections
    _same_rows(rows, _rows(serial[0]))
    # Both sessions are complete: reading warns of no unfinished run.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load(out)
    assert sorted(metadata(out)["rig"]) == sorted(metadata(serial[0])["rig"])
    # The worker's stage times come back to the report.
    assert rep.stage_seconds["fit"] > 0 and rep.stage_seconds["write"] > 0


def test_a_resume_with_other_execution_settings_keeps_the_chunks_written(sessions, serial, tmp_path):
    out = tmp_path / "resumed.parquet"
    first = label_sessions(sessions[:1], out, SETTINGS, progress=False, run=RunSettings(jobs=1))
    assert first.frames == FRAMES[0] + 1
    # Other execution settings never refuse a resume (and one session left needs one worker: this process).
    rep = label_sessions(sessions, out, SETTINGS, resume=True, progress=False,
                         run=RunSettings(jobs=2, threads=1, device="cpu", retries=0))
    assert rep.workers == 1
    assert rep.skipped_chunks == 2 and rep.frames == FRAMES[1] + 1
    _same_rows(_rows(out), _rows(serial[0]))
    # Nothing left to label: no worker is started.
    rep = label_sessions(sessions, out, SETTINGS, resume=True, progress=False, run=RunSettings(jobs=2))
    assert (rep.frames, rep.skipped_chunks, rep.workers) == (0, 4, 0)


def test_a_killed_worker_is_replaced_and_its_chunk_redone(sessions, serial):
    opened = [open_session(s) for s in sessions]
    job = LabelJob(tuple(opened), ("a", "b"), {"index": builtin("index")}, SETTINGS,
                   scales={0: {"scale": 1.0, "estimated": False}, 1: {"scale": 1.0, "estimated": False}})
    pending = [(i, c) for i in range(2) for c in range(job.chunks(i))]
    got = {}
    with label_chunks(job, pending, RunSettings(jobs=2, retries=1), {}) as stream:
        assert stream.workers == 2
        for result in stream:
            if not got:  # both workers have a chunk now (the next is sent before a result is handed out)
                procs = stream._pool.procs
                procs[min(procs)].kill()
            assert (result.session, result.chunk) not in got
            got[(result.session, result.chunk)] = result
    assert sorted(got) == sorted(pending)
    assert stream._pool._next == 3  # one worker was started in place of the killed one
    want = _rows(serial[0])
    for (i, _), result in got.items():
        for row in result.rows:
            w = want[(opened[i].name, row["frame"])]
            assert row["accepted"] == w["accepted"] and row["reason"] == w["reason"], row["frame"]
            np.testing.assert_allclose(np.asarray(row["tip"], float), np.asarray(w["tip"], float), atol=1e-4)


def test_with_no_replacements_left_a_lost_worker_stops_the_run(sessions, tmp_path):
    from autolabel.parallel import WorkerError

    opened = [open_session(s) for s in sessions]
    job = LabelJob(tuple(opened), ("a", "b"), {"index": builtin("index")}, SETTINGS,
                   scales={0: {"scale": 1.0, "estimated": False}, 1: {"scale": 1.0, "estimated": False}})
    pending = [(i, c) for i in range(2) for c in range(job.chunks(i))]
    with pytest.raises(WorkerError, match="resume the run"):
        with label_chunks(job, pending, RunSettings(jobs=2, retries=0), {}) as stream:
            for proc in stream._pool.procs.values():
                proc.kill()
                proc.join()  # dead before the first chunk is sent: the send finds a broken pipe
            for _ in stream:
                pass


# ----------------------------------------------------------------------------- scheduling


def _fake_job(frames: list[int], chunk: int = 8, restart_every: int = 16, scales=None):
    settings = dataclasses.replace(SETTINGS, chunk=chunk)
    settings = dataclasses.replace(settings, fit=dataclasses.replace(
        settings.fit, tracking=dataclasses.replace(settings.fit.tracking, restart_every=restart_every)))
    sessions = tuple(types.SimpleNamespace(stems=[f"{i:06d}" for i in range(n)]) for n in frames)
    return LabelJob(sessions, tuple(f"s{k}" for k in range(len(frames))), {}, settings,  # type: ignore[arg-type]
                    scales=scales if scales is not None else {k: {"scale": 1.0} for k in range(len(frames))})


def test_pending_chunks_make_pieces_of_consecutive_chunks_largest_first():
    pieces = _pieces([(0, 0), (0, 1), (1, 0), (1, 1), (1, 2), (0, 3)])
    assert [list(p) for p in pieces] == [[(1, 0), (1, 1), (1, 2)], [(0, 0), (0, 1)], [(0, 3)]]


def test_workers_are_planned_for_the_pieces_there_are():
    job = _fake_job([14, 12])
    pending = [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert plan_workers(job, pending, 8) == 2  # two short sessions: two workers at most
    assert plan_workers(job, pending, 1) == 1
    long = _fake_job([128])  # 16 chunks of 8, worth splitting in 4 (2 × restart_every frames each)
    assert plan_workers(long, [(0, c) for c in range(16)], 8) == 4


def _stream(job, pieces) -> ChunkStream:
    stream = object.__new__(ChunkStream)
    stream.job, stream.pieces, stream.scales = job, pieces, dict(job.scales)
    return stream


def test_an_idle_worker_takes_the_back_half_of_a_long_session_once_its_scale_is_known():
    job = _fake_job([128])
    current = {0: deque((0, c) for c in range(1, 16)), 1: deque()}
    stream = _stream(job, [])
    back = stream._next_piece(current)
    assert list(back) == [(0, c) for c in range(9, 16)] and list(current[0]) == [(0, c) for c in range(1, 9)]
    # While its scale is being estimated by the first worker, the session is not shared.
    unknown = _fake_job([128], scales={})
    current = {0: deque((0, c) for c in range(1, 16)), 1: deque()}
    assert not _stream(unknown, [])._next_piece(current) and len(current[0]) == 15
    # Too short to be worth a second worker's start.
    current = {0: deque([(0, 1), (0, 2), (0, 3)]), 1: deque()}
    assert not _stream(job, [])._next_piece(current)


def test_cli_jobs_and_config_reach_the_run(sessions, tmp_path, monkeypatch, capsys):
    seen = {}

    def fake_label_sessions(sessions, out, settings, **kw):
        seen.update(kw, settings=settings)
        return LabelReport(Path(out), 0, 0, 0, 0.0, workers=2)

    from autolabel import label

    monkeypatch.setattr(label, "label_sessions", fake_label_sessions)
    config = tmp_path / "run.toml"
    config.write_text("[label]\nchunk = 8\n[label.finger_scale]\nestimate = true\n[run]\nlanes = 2\n")
    assert cli.main(["label", str(sessions[0]), "--out", str(tmp_path / "o.parquet"), "--config", str(config),
                     "--jobs", "2", "--finger-scale", "1.1", "-q"]) == 0
    assert seen["run"] == RunSettings(jobs=2, lanes=2)
    s = seen["settings"]
    assert s.chunk == 8 and s.finger_scale.scale == 1.1 and not s.finger_scale.estimate  # a number fixes it
    assert "on 2 workers" in capsys.readouterr().out


def test_cli_settings_from_a_labelled_dataset(serial, tmp_path, capsys):
    assert cli.main(["label", "--print-config", "--settings-from", str(serial[0]), "--jobs", "3"]) == 0
    label, run = parse_config(capsys.readouterr().out)
    assert label == SETTINGS and run.jobs == 3


def test_continue_on_error_labels_the_other_sessions(sessions, serial, tmp_path, capsys):
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "rig.json").write_text("{not json")
    out = tmp_path / "partial.parquet"
    argv = ["label", str(broken), str(sessions[0]), "--out", str(out), "--chunk", "8", "--jobs", "1", "-q",
            "--session-id", "bad", "--session-id", "good"]
    assert cli.main([*argv, "--continue-on-error"]) == 1  # a session failed: status 1 once the others are done
    err = capsys.readouterr().err
    assert "1 of 2 sessions failed (broken)" in err and "rig.json" in err
    d = load(out)
    assert set(d["session_id"]) == {"good"} and len(d["frame"]) == FRAMES[0] + 1
    want = {k: v for k, v in _rows(serial[0]).items() if k[0] == "s1"}
    _same_rows(_rows(out), want)
    # Without the option the first bad session stops the run, naming its file.
    assert cli.main([*argv[:-4], "--out", str(tmp_path / "stopped.parquet")]) == 1
    assert "broken" in capsys.readouterr().err and not (tmp_path / "stopped.parquet").exists()
