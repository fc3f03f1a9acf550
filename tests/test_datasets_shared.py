"""Datasets shared by several writers, read as one, merged, moved, and read by trainers' tools.

Writer-level tests use the synthetic rows and sessions of ``test_datasets`` (no fitting), in
real processes (``subprocess``) that write at the same time; the end-to-end test at the end
labels two sessions of one folder name with two ``autolabel label`` processes at once.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq
import pytest
from test_datasets import META, SIZE, _rows, _session

from autolabel.datasets import (
    EVIDENCE_COLUMNS,
    FORMAT,
    DatasetError,
    DatasetWarning,
    DatasetWriter,
    FrameDataset,
    assign_session_ids,
    dataset_mesh_arrays,
    default_session_id,
    export_parquet,
    iter_batches,
    load,
    merge_datasets,
    mesh_metadata,
    metadata,
    read_table,
)
from autolabel.datasets._writer import LOCKS_DIR, MASKS_DIR, SESSIONS_DIR, part_name
from autolabel.errors import AutolabelError
from autolabel.io import parse_temporary, temporary_path

CHUNKS, PER_CHUNK = 6, 4


def _temporaries(root: Path) -> list[Path]:
    return [p for p in root.rglob(".*") if parse_temporary(p.name)]


def _seed(session: str) -> int:
    return sum(map(ord, session))


def _expected(session: str) -> list[dict]:
    return _rows(session, 0, CHUNKS * PER_CHUNK, seed=_seed(session))


# -- several processes writing one dataset ------------------------------------------------------
_WRITER = textwrap.dedent("""
    import os, signal, sys, time
    from pathlib import Path
    sys.path.insert(0, {tests!r})
    from test_datasets import META, _rows
    from autolabel.datasets import DatasetWriter
    from autolabel.datasets._writer import part_name
    from autolabel.io import temporary_path

    root, session, kill_at, pause_at = Path({root!r}), {session!r}, {kill_at!r}, {pause_at!r}
    rows = _rows(session, 0, {n_rows}, seed={seed})
    start = root.parent / "start"
    while not start.exists():  # every writer begins at once
        time.sleep(0.005)
    w = DatasetWriter(root, META, resume=True, sessions=[session])
    for chunk in range({chunks}):
        if w.is_done(session, chunk):
            continue
        if chunk in (kill_at, pause_at):
            # A part being written: its temporary file is on disk, not yet renamed.
            tmp = temporary_path(root / part_name(session, chunk))
            tmp.write_bytes(b"PAR1 half a part")
            if chunk == kill_at:
                os.kill(os.getpid(), signal.SIGKILL)
            (root.parent / f"paused-{{session}}").touch()
            while not (root.parent / f"go-{{session}}").exists():
                time.sleep(0.01)
            tmp.unlink()
        w.write_chunk(session, chunk, rows[{per} * chunk:{per} * (chunk + 1)])
        time.sleep(0.01)  # let the other writers interleave
    w.finish()
""")


def _writer(root: Path, session: str, kill_at=None, pause_at=None) -> subprocess.Popen:
    code = _WRITER.format(tests=str(Path(__file__).parent), root=str(root), session=session, kill_at=kill_at,
                          pause_at=pause_at, n_rows=CHUNKS * PER_CHUNK, seed=_seed(session), chunks=CHUNKS,
                          per=PER_CHUNK)
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait(procs, timeout=120):
    for p in procs:
        p.wait(timeout=timeout)
    return [p.returncode for p in procs]


def _until(path: Path, proc: subprocess.Popen, timeout=60):
    deadline = time.monotonic() + timeout
    while not path.exists():
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        assert time.monotonic() < deadline, f"{path} did not appear"
        time.sleep(0.01)


def test_writers_of_different_sessions_lose_nothing_and_resume(tmp_path):
    root = tmp_path / "D.parquet"
    # a is killed while writing its chunk 3; b pauses in the middle of its chunk 2 (alive, its
    # temporary file on disk); c writes everything. All three start at once.
    a, b, c = _writer(root, "a", kill_at=3), _writer(root, "b", pause_at=2), _writer(root, "c")
    (tmp_path / "start").touch()
    _until(tmp_path / "paused-b", b)
    assert _wait([a, c]) == [-signal.SIGKILL, 0], c.stderr.read() if c.stderr else ""

    # Every writer's whole chunks are there, for us and for plain pyarrow; b's in-flight
    # temporary file too (a's may be gone: a writer of this host that starts after a died
    # removes the files of a dead process).
    with pytest.warns(DatasetWarning, match="session.*a.*b.*has not finished"):
        got = load(root)
    counts = {s: int((got["session_id"] == s).sum()) for s in "abc"}
    assert counts == {"a": 3 * PER_CHUNK, "b": 2 * PER_CHUNK, "c": CHUNKS * PER_CHUNK}
    assert pq.read_table(root).num_rows == len(got["frame"])
    temps = {parse_temporary(p.name).final for p in _temporaries(root)}
    assert part_name("b", 2) in temps and temps <= {part_name("a", 3), part_name("b", 2)}

    # b is alive: no one else may write it, and resuming a must leave b's files alone.
    with pytest.raises(DatasetError, match=r"session 'b' is being written by another process \(\S+ \d+\)"):
        DatasetWriter(root, META, resume=True, sessions=["b"])
    resumed_a = _writer(root, "a")  # resumes only a (its start file exists already)
    assert _wait([resumed_a]) == [0], resumed_a.stderr.read() if resumed_a.stderr else ""
    assert {parse_temporary(p.name).final for p in _temporaries(root)} == {part_name("b", 2)}

    (tmp_path / "go-b").touch()
    assert _wait([b]) == [0], b.stderr.read() if b.stderr else ""
    # Both resumed once more at the same time: nothing left to do, nothing doubled.
    again = [_writer(root, "a"), _writer(root, "b")]
    assert _wait(again) == [0, 0]

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # every session finished
        got = load(root)
    keys = list(zip(got["session_id"].tolist(), got["index"].tolist(), strict=True))
    assert len(keys) == len(set(keys)) == 3 * CHUNKS * PER_CHUNK  # every row exactly once
    for s in "abc":
        mine = got["session_id"] == s
        np.testing.assert_array_equal(got["tip"][mine], np.stack([r["tip"] for r in _expected(s)]))
    assert pq.read_table(root).num_rows == pads.dataset(str(root), format="parquet").count_rows() == len(keys)
    assert not _temporaries(root)
    manifest = json.loads((root / "_manifest.json").read_text())
    assert manifest["format"] == FORMAT and len(manifest["runs"]) == 3 + 1 + 2


def test_one_session_one_writer(tmp_path):
    root = tmp_path / "D.parquet"
    first = DatasetWriter(root, META, sessions=["s01"])
    first.write_chunk("s01", 0, _rows("s01", 0, 4))
    with pytest.raises(DatasetError, match="'s01' is being written by another process"):
        DatasetWriter(root, META, resume=True, sessions=["s01"])
    other = DatasetWriter(root, META, resume=True)  # another session beside it is fine
    with pytest.raises(DatasetError, match="being written"):
        other.is_done("s01", 0)  # claimed on first use
    other.write_chunk("s02", 0, _rows("s02", 0, 4))
    other.finish()
    first.finish()
    with DatasetWriter(root, META, resume=True, sessions=["s01"]) as w:  # released by close
        assert w.done_chunks() == {("s01", 0)}
    assert sorted(set(load(root)["session_id"])) == ["s01", "s02"]


def test_joining_writers_must_agree(tmp_path):
    root = tmp_path / "D.parquet"
    DatasetWriter(root, {**META, "rig": {"s01": {"views": 1}}}, sessions=["s01"]).finish()
    # Metadata add up (another session's rig); a different value for one key is refused.
    DatasetWriter(root, {**META, "rig": {"s02": {"views": 2}}}, resume=True).finish()
    assert metadata(root)["rig"] == {"s01": {"views": 1}, "s02": {"views": 2}}
    with pytest.raises(DatasetError, match=r"metadata differs at rig\.s01\.views"):
        DatasetWriter(root, {**META, "rig": {"s01": {"views": 3}}}, resume=True)
    with pytest.raises(DatasetError, match="session paths are relative to the dataset folder, not"):
        DatasetWriter(root, META, resume=True, session_root=tmp_path)


def test_a_writer_that_wrote_nothing_keeps_what_another_wrote(tmp_path):
    root = tmp_path / "D.parquet"
    creator = DatasetWriter(root, META, sessions=["s01"])
    joiner = DatasetWriter(root, META, resume=True, sessions=["s02"])
    joiner.write_chunk("s02", 0, _rows("s02", 0, 4))
    creator.close()  # an input error before its first chunk
    joiner.finish()
    with pytest.warns(DatasetWarning, match="session.* s01 has not finished"):  # the creator's run did not
        assert load(root)["session_id"].tolist() == ["s02"] * 4


def test_a_session_folder_under_a_new_id_is_refused(tmp_path):
    folder = _session(tmp_path, "s01", 4)
    info = {"session": "s01", "session_path": str(folder), "hand": "right", "digit": "index"}
    root = tmp_path / "D.parquet"
    DatasetWriter(root, META, sessions={"s01-aaaa": info}).finish()
    with pytest.raises(DatasetError, match="'s01-aaaa', but this run calls it 's01-bbbb'"):
        DatasetWriter(root, META, resume=True, sessions={"s01-bbbb": info})
    # The same folder labelled as another digit is another session.
    DatasetWriter(root, META, resume=True, sessions={"s01-cccc": {**info, "digit": "thumb"}}).finish()


# -- session ids -------------------------------------------------------------------------------------
def test_default_session_id_is_stable_and_tells_sessions_apart(tmp_path):
    a = _session(tmp_path / "here", "s01", 3)
    copy = tmp_path / "there" / "s01"
    shutil.copytree(a, copy)
    stems = ["000000", "000001", "000002"]
    sid = default_session_id(a, stems, "right", "index")
    assert sid.startswith("s01-") and len(sid) == len("s01-") + 8
    assert default_session_id(copy, stems, "right", "index") == sid  # the same capture, moved
    rig = json.loads((copy / "rig.json").read_text())
    (copy / "rig.json").write_text(json.dumps(rig, indent=4))  # reformatted, same content
    assert default_session_id(copy, stems, "right", "index") == sid
    other = _session(tmp_path / "elsewhere", "s01", 3, size=SIZE + 8)  # same name, another rig
    assert default_session_id(other, stems, "right", "index") != sid
    # Same name, same rig, same frame stems: another capture all the same (what the camera saw).
    again = _session(tmp_path / "again", "s01", 3, seed=7)
    assert default_session_id(again, stems, "right", "index") != sid
    assert default_session_id(a, stems[:2], "right", "index") != sid
    assert default_session_id(a, stems, "left", "index") != sid
    (copy / "session.json").write_text(json.dumps({"fps": 60}))
    assert default_session_id(copy, stems, "right", "index") != sid

    class S:
        def __init__(self, path):
            self.path, self.stems, self.hand, self.digit = Path(path), stems, "right", "index"

    ids = assign_session_ids([S(a), S(other)])
    assert len(set(ids.values())) == 2 and all(v.startswith("s01-") for v in ids.values())
    with pytest.raises(AutolabelError, match="same session id"):
        assign_session_ids([S(a), S(tmp_path / "here" / "s01")])
    with pytest.raises(AutolabelError, match="1 session id"):
        assign_session_ids([S(a), S(other)], ["x"])
    with pytest.raises(AutolabelError, match="path separator"):
        assign_session_ids([S(a)], ["a/b"])
    assert assign_session_ids([S(a)], ["day1-s01"]) == {Path(a): "day1-s01"}


# -- paths relative to a root ------------------------------------------------------------------------
def _sid_rows(session_id: str, folder: Path, n: int = 4, seed: int = 0) -> list[dict]:
    """Rows of session (folder name) ``folder.name`` under the id ``session_id``."""
    return [{**r, "session_id": session_id} for r in _rows(folder.name, 0, n, folder=folder, seed=seed)]


def _dataset(root: Path, folder: Path, session_id="s01", n=4, session_root=None, masks=True) -> Path:
    rows = _sid_rows(session_id, folder, n)
    with DatasetWriter(root, META, session_root=session_root) as w:
        if masks:
            mask = np.zeros((SIZE, SIZE), bool)
            mask[2:9, 4:8] = True
            for r in rows:
                r["mask_top"] = w.write_mask(session_id, "top", r["frame"], mask)
        w.write_chunk(session_id, 0, rows)
    return root


def _rear(folder: Path, frame: str) -> np.ndarray:
    return cv2.imread(str(folder / "views" / "rear" / f"{frame}.png"))[..., ::-1]


def test_a_dataset_moved_with_its_sessions_finds_the_images(tmp_path):
    work = tmp_path / "work"
    folder = _session(work / "captures", "s01", 4)
    _dataset(work / "out" / "D.parquet", folder)
    stored = pq.read_table(work / "out" / "D.parquet").column("session_path").to_pylist()
    assert set(stored) == {"../../captures/s01"}  # relative, in the files themselves
    shutil.move(work, tmp_path / "moved")
    moved = tmp_path / "moved"
    d = load(moved / "out" / "D.parquet")
    assert set(d["session_path"]) == {str(moved / "captures" / "s01")}
    assert Path(d["mask_top"][0]).is_file()
    sample = FrameDataset(moved / "out" / "D.parquet", accepted_only=False)[1]
    np.testing.assert_array_equal(sample["images"][0], _rear(moved / "captures" / "s01", sample["frame"]))
    assert sample["has_mask"].tolist() == [False, True]


def test_a_root_given_when_writing_is_remapped_when_reading(tmp_path):
    sessions = tmp_path / "nas" / "sessions"
    folder = _session(sessions, "s01", 4)
    root = _dataset(tmp_path / "D.parquet", folder, session_root=sessions)
    assert set(pq.read_table(root).column("session_path").to_pylist()) == {"s01"}
    assert metadata(root)["session_root"] == str(sessions)
    # The dataset goes to another machine, the sessions to another place.
    shutil.move(root, tmp_path / "laptop" / "D.parquet")
    shutil.move(sessions, tmp_path / "laptop" / "sessions")
    new_root, new_sessions = tmp_path / "laptop" / "D.parquet", tmp_path / "laptop" / "sessions"
    with pytest.raises(DatasetError, match=str(sessions / "s01")):
        next(iter_batches(new_root, 2, accepted_only=False, with_images=True))
    batch = next(iter_batches(new_root, 2, accepted_only=False, with_images=True, root=new_sessions))
    np.testing.assert_array_equal(batch["images"][0, 0], _rear(new_sessions / "s01", batch["frame"][0]))
    assert set(load(new_root, root=new_sessions)["session_path"]) == {str(new_sessions / "s01")}


# -- several datasets as one, merges -------------------------------------------------------------------
def _two(tmp_path) -> tuple[Path, Path, Path, Path]:
    """A: session s01-aaaa (of folder x/s01); B: s01-bbbb (of y/s01) and a copy of A's session."""
    fa, fb = _session(tmp_path / "x", "s01", 4, seed=1), _session(tmp_path / "y", "s01", 4, seed=2)
    a = _dataset(tmp_path / "A.parquet", fa, "s01-aaaa")
    b = tmp_path / "B.parquet"
    with DatasetWriter(b, META) as w:
        w.write_chunk("s01-bbbb", 0, _sid_rows("s01-bbbb", fb, seed=5))
        shutil.copytree(a / MASKS_DIR / "s01-aaaa", b / MASKS_DIR / "s01-aaaa")
        rows = [{**r, "mask_top": f"{MASKS_DIR}/s01-aaaa/top/{r['frame']}.png"} for r in _sid_rows("s01-aaaa", fa)]
        w.write_chunk("s01-aaaa", 0, rows)
    return a, b, fa, fb


def test_several_datasets_read_as_one(tmp_path):
    a, b, fa, fb = _two(tmp_path)
    both = load([a, b])
    assert len(both["frame"]) == 8  # A's session is in B too, with the same rows: counted once
    assert sorted(set(both["session_id"])) == ["s01-aaaa", "s01-bbbb"] and set(both["session"]) == {"s01"}
    frames = FrameDataset([a, b], accepted_only=False)
    assert len(frames) == 8
    i = int(np.flatnonzero(frames.arrays["session_id"] == "s01-bbbb")[0])
    np.testing.assert_array_equal(frames[i]["images"][0], _rear(fb, frames[i]["frame"]))
    batches = list(iter_batches([a, b], 3, accepted_only=False, with_images=True))
    assert sum(len(x["frame"]) for x in batches) == 8 and batches[0]["has_mask"][:, 1].all()
    # Another labelling of a session under the same id is an error that says where.
    c = tmp_path / "C.parquet"
    with DatasetWriter(c, META) as w:
        w.write_chunk("s01-aaaa", 0, _sid_rows("s01-aaaa", fa, seed=9))
    with pytest.raises(DatasetError, match=rf"session 's01-aaaa' is in {a} and in {c} with different rows"):
        load([a, c])


def test_merge_takes_every_session_once(tmp_path):
    a, b, fa, fb = _two(tmp_path)
    out = tmp_path / "M.parquet"
    rep = merge_datasets([a, b], out)
    assert (rep.sessions, rep.rows, rep.duplicate_chunks, rep.incomplete) == (2, 8, 1, ())
    merged = load(out)
    expected = load([a, b])
    for key in ("session_id", "frame", "tip", "rotation", "session_path", "accepted"):
        np.testing.assert_array_equal(merged[key], expected[key])
    # Masks copied into the merged dataset; plain readers see rows only.
    assert all(Path(p).is_relative_to(out / MASKS_DIR) for p in merged["mask_top"] if p)
    assert Path(merged["mask_top"][0]).read_bytes() == (a / MASKS_DIR / "s01-aaaa" / "top" / "000000.png").read_bytes()
    assert pads.dataset(str(out), format="parquet").count_rows() == 8
    pd = pytest.importorskip("pandas")
    assert len(pd.read_parquet(out)) == 8
    assert metadata(out)["settings"] == META["settings"]

    c = tmp_path / "C.parquet"
    with DatasetWriter(c, META) as w:
        w.write_chunk("s01-aaaa", 0, _sid_rows("s01-aaaa", fa, seed=9))
    with pytest.raises(DatasetError, match=rf"session 's01-aaaa' is in {a} and in {c} with different rows in chunk 0"):
        merge_datasets([a, c], tmp_path / "N.parquet")
    assert not (tmp_path / "N.parquet").exists()
    d = tmp_path / "D.parquet"
    DatasetWriter(d, {**META, "settings": {**META["settings"], "chunk": 8}}, sessions=["z"]).finish()
    with pytest.raises(DatasetError, match=r"different settings \(at chunk\)"):
        merge_datasets([a, d], tmp_path / "N.parquet")


def test_merge_keeps_an_unfinished_session_unfinished(tmp_path):
    folder = _session(tmp_path, "s01", 8)
    a = tmp_path / "A.parquet"
    w = DatasetWriter(a, META, sessions=["s01"])
    w.write_chunk("s01", 0, _rows("s01", 0, 4, folder=folder))
    w.close()  # interrupted
    rep = merge_datasets([a], tmp_path / "M.parquet")
    assert rep.incomplete == ("s01",)
    with pytest.warns(DatasetWarning, match="s01"):
        assert len(load(tmp_path / "M.parquet")["frame"]) == 4
    with DatasetWriter(tmp_path / "M.parquet", META, resume=True, sessions=["s01"]) as w:  # and resumable
        assert w.done_chunks() == {("s01", 0)}
        w.write_chunk("s01", 1, _rows("s01", 4, 4, folder=folder))
    assert load(tmp_path / "M.parquet")["index"].tolist() == list(range(8))


def _as_format_1(root: Path) -> None:
    """Rewrite a dataset as the previous format wrote it: no session_id, absolute paths, one manifest."""
    chunks = []
    for part in sorted(root.glob("part-*.parquet")):
        table = pq.read_table(part)
        meta = dict(table.schema.metadata)
        chunk = json.loads(meta[b"autolabel.chunk"])
        meta[b"autolabel.chunk"] = json.dumps({"session": chunk["session"], "chunk": chunk["chunk"]}).encode()
        absolute = [str((root / p).resolve()) if p else "" for p in table.column("session_path").to_pylist()]
        table = table.drop_columns(["session_id"]).set_column(
            table.schema.get_field_index("session_path") - 1, "session_path", pa.array(absolute))
        masks = [p.replace(MASKS_DIR, "_masks") for p in table.column("mask_top").to_pylist()]
        table = table.set_column(table.schema.get_field_index("mask_top"), "mask_top", pa.array(masks))
        pq.write_table(table.replace_schema_metadata(meta), part)
        chunks.append({"session": chunk["session"], "chunk": chunk["chunk"], "file": part.name,
                       "rows": table.num_rows})
    (root / MASKS_DIR).rename(root / "_masks")
    manifest = json.loads((root / "_manifest.json").read_text())
    for name in (SESSIONS_DIR, LOCKS_DIR):
        shutil.rmtree(root / name)
    (root / "_manifest.json").write_text(json.dumps({
        "format": "autolabel.dataset/1", "settings_fingerprint": manifest["settings_fingerprint"],
        "settings": manifest["settings"], "metadata": manifest["metadata"], "complete": True, "chunks": chunks}))


def test_format_1_reads_refuses_to_resume_and_merges_into_format_2(tmp_path):
    folder = _session(tmp_path / "captures", "s01", 4)
    old = _dataset(tmp_path / "old.parquet", folder)
    _as_format_1(old)
    d = load(old)
    assert d["session_id"].tolist() == ["s01"] * 4 and set(d["session_path"]) == {str(folder.resolve())}
    assert Path(d["mask_top"][0]).is_file()
    with pytest.raises(DatasetError, match=r"format 'autolabel.dataset/1'.*autolabel merge"):
        DatasetWriter(old, META, resume=True)
    new = tmp_path / "new.parquet"
    merge_datasets([old], new)
    assert set(pq.read_table(new).column("session_path").to_pylist()) == {"../captures/s01"}
    np.testing.assert_array_equal(load(new)["tip"], d["tip"])
    assert (new / MASKS_DIR / "s01" / "top" / "000000.png").is_file()


def test_a_dataset_from_before_the_evidence_columns_reads_them_as_nan_and_merges(tmp_path):
    folder, other = _session(tmp_path / "captures", "s01", 4), _session(tmp_path / "captures", "s02", 4)
    old = _dataset(tmp_path / "old.parquet", folder)
    for part in old.glob("part-*.parquet"):  # as a writer before the evidence columns wrote it
        table = pq.read_table(part)
        pq.write_table(table.drop_columns(list(EVIDENCE_COLUMNS)).replace_schema_metadata(table.schema.metadata), part)
    assert not set(EVIDENCE_COLUMNS) & set(pq.read_table(next(old.glob("part-*.parquet"))).column_names)
    d = load(old)
    assert all(np.isnan(d[c]).all() and d[c].shape == (4,) for c in EVIDENCE_COLUMNS)
    assert np.isnan(read_table(old, columns=["ray_gap_mm"]).column("ray_gap_mm").to_numpy()).all()
    new = _dataset(tmp_path / "new.parquet", other, session_id="s02")
    both = load([old, new])  # the older one beside one with the columns
    assert sorted(set(both["session_id"])) == ["s01", "s02"] and np.isnan(both["skin_rear"]).all()
    merged = tmp_path / "merged.parquet"
    merge_datasets([old, new], merged)
    assert set(EVIDENCE_COLUMNS) <= set(pq.read_table(next(merged.glob("part-*.parquet"))).column_names)
    np.testing.assert_array_equal(load(merged)["tip"], both["tip"])


# -- trainers' tools -------------------------------------------------------------------------------------
def _datasets_offline(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    return pytest.importorskip("datasets")


def test_hugging_face_load_dataset_reads_the_folder_and_the_shards(tmp_path, monkeypatch):
    hf = _datasets_offline(monkeypatch)
    folder = _session(tmp_path, "s01", 6)
    root = tmp_path / "D.parquet"
    rows = _rows("s01", 0, 6, folder=folder)
    with DatasetWriter(root, META) as w:
        mask = np.zeros((SIZE, SIZE), bool)
        mask[5:12, 3:9] = True
        for r in rows:
            r["mask_rear"] = w.write_mask("s01", "rear", r["frame"], mask)
            r["mask_top"] = w.write_mask("s01", "top", r["frame"], mask)
        w.write_chunk("s01", 0, rows)
    # Twelve mask PNGs against one part: the folder is still read as the rows, not as images.
    table = hf.load_dataset(str(root), split="train", cache_dir=str(tmp_path / "hf"))
    assert table.num_rows == 6 and "session_id" in table.column_names and "image" not in table.column_names
    control = tmp_path / "control.parquet"  # what the old "_masks" name did
    shutil.copytree(root, control)
    (control / MASKS_DIR).rename(control / "_masks")
    assert "image" in hf.load_dataset(str(control), split="train", cache_dir=str(tmp_path / "hf")).column_names

    shards = export_parquet(root, tmp_path / "hf-export", accepted_only=True, image_size=SIZE // 2,
                            max_rows_per_file=2)
    accepted = load(root, accepted_only=True)
    assert len(list(shards.glob("data-*-of-*.parquet"))) == -(-len(accepted["frame"]) // 2)
    train = hf.load_dataset(str(shards), split="train", cache_dir=str(tmp_path / "hf"))
    assert isinstance(train.features["image_top"], hf.Image) and train.num_rows == len(accepted["frame"])
    train = train.sort("index")
    assert np.asarray(train[0]["image_top"]).shape == (SIZE // 2, SIZE // 2, 3)
    np.testing.assert_allclose(np.array(train["tip_2d_rear"], np.float32),
                               (accepted["tip_2d_rear"] + 0.5) * 0.5 - 0.5, rtol=1e-6)
    assert np.array(train["image_scale_top"]).tolist() == [[0.5, 0.5]] * train.num_rows
    big = cv2.imread(str(folder / "views" / "top" / f"{train[0]['frame']}.png"))[..., ::-1]
    small = cv2.resize(big, (SIZE // 2, SIZE // 2), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(np.asarray(train[0]["image_top"]), small)
    assert np.asarray(train[0]["mask_rear_image"]).sum() > 0
    # The export is a dataset itself (paths relative to its folder).
    assert len(load(shards)["frame"]) == len(accepted["frame"])
    with pytest.raises(DatasetError, match="not an empty folder"):
        export_parquet(root, shards, max_rows_per_file=2)


def test_a_custom_mesh_round_trips_through_the_dataset(tmp_path):
    rng = np.random.default_rng(4)

    class Custom:  # any object with the Mesh attributes
        vertices = rng.normal(size=(40, 3)).astype(np.float32) * 7
        faces = rng.integers(0, 40, (60, 3)).astype(np.int32)
        tip_index, length_mm, name = 17, 23.5, "scan-of-my-finger"

    folder = _session(tmp_path, "s01", 4)
    meta = {**META, "mesh": {"index": mesh_metadata(Custom)}}
    root = tmp_path / "D.parquet"
    with DatasetWriter(root, meta) as w:
        w.write_chunk("s01", 0, _rows("s01", 0, 4, folder=folder))
    for where in (root, merge_datasets([root], tmp_path / "M.parquet").out):
        vertices, faces, tip = dataset_mesh_arrays(metadata(where)["mesh"]["index"])
        np.testing.assert_array_equal(vertices, Custom.vertices)  # bit for bit
        np.testing.assert_array_equal(faces, Custom.faces)
        assert tip == 17 and vertices.dtype == np.float32
    broken = json.loads(json.dumps(mesh_metadata(Custom)))
    broken["vertices"][0][0] += 1.0
    with pytest.raises(DatasetError, match="do not match their sha1"):
        dataset_mesh_arrays(broken)


def test_read_table_columns_and_empty_dataset(tmp_path):
    root = tmp_path / "D.parquet"
    DatasetWriter(root, META, sessions=["s01"]).finish()  # finished, no chunk
    assert read_table(root).num_rows == 0 and "session_id" in read_table(root).column_names
    assert read_table(root, columns=["tip"]).column_names == ["tip"]
    assert temporary_path(root / "x").name.startswith(".x.tmp-")
    assert parse_temporary(temporary_path(root / "x").name).pid == os.getpid()


# -- end to end: two `autolabel label` processes, one dataset ------------------------------------------
_CACHE = os.environ.get("JAX_COMPILATION_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".jax_cache"))
E2E_FRAMES, E2E_CHUNK = 5, 4  # + 1 frame without a finger: two chunks per session


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "autolabel.cli", *map(str, args)]


def _env() -> dict:
    return {**os.environ, "JAX_PLATFORMS": "cpu", **({"AUTOLABEL_CACHE": _CACHE} if _CACHE else {})}


def _committed(out: Path, session_id: str) -> bool:
    """Whether the session's manifest lists a finished chunk."""
    try:
        return bool(json.loads((out / SESSIONS_DIR / f"{session_id}.json").read_text()).get("chunks"))
    except (OSError, json.JSONDecodeError):
        return False


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    """Two sessions named s01 (day1/, day2/), labelled at once with a custom mesh into one dataset.

    day1's process is killed after its first chunk; then both are resumed at once.
    """
    from autolabel import synth
    from autolabel.meshes import builtin

    work = tmp_path_factory.mktemp("shared") / "work"
    truths = [synth.make_session(work / day / "s01", "right", "index", "tap", E2E_FRAMES, rgb=True,
                                 no_finger_frames=1, seed=seed) for day, seed in (("day1", 1), ("day2", 2))]
    sessions = [t.path for t in truths]
    first_id = default_session_id(sessions[0], truths[0].stems, "right", "index")
    trimesh = pytest.importorskip("trimesh")
    custom = builtin("index").scaled(1.04)
    mesh_file = work / "finger.ply"
    trimesh.Trimesh(custom.vertices, custom.faces, process=False).export(mesh_file)
    out = work / "D.parquet"

    def label(session):
        return _cli("label", session, "--out", out, "--chunk", E2E_CHUNK, "--quiet", "--resume",
                    "--mesh", mesh_file, "--tip-vertex", custom.tip_index)

    logs = [open(work / f"log{i}", "w") for i in range(2)]
    first = subprocess.Popen(label(sessions[0]), stdout=logs[0], stderr=subprocess.STDOUT, env=_env())
    second = subprocess.Popen(label(sessions[1]), stdout=logs[1], stderr=subprocess.STDOUT, env=_env())
    try:
        deadline = time.monotonic() + 500
        while not _committed(out, first_id):
            assert first.poll() is None, (work / "log0").read_text()
            assert time.monotonic() < deadline, "no chunk was committed"
            time.sleep(0.02)
        first.kill()
        first.wait()
        assert second.wait(timeout=500) == 0, (work / "log1").read_text()
    finally:
        for p in (first, second):
            if p.poll() is None:
                p.kill()
        for f in logs:
            f.close()
    resumed = [subprocess.Popen(label(s), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_env())
               for s in sessions]
    outputs = [p.communicate(timeout=600)[0] for p in resumed]
    assert [p.returncode for p in resumed] == [0, 0], outputs
    return work, out, sessions, mesh_file, custom, outputs


@pytest.mark.slow
def test_two_label_processes_write_one_dataset(shared):
    work, out, sessions, _, _, outputs = shared
    d = load(out)  # no warning: both sessions finished
    ids = sorted(set(d["session_id"]))
    assert len(ids) == 2 and all(i.startswith("s01-") for i in ids) and set(d["session"]) == {"s01"}
    for sid in ids:
        mine = d["session_id"] == sid
        assert d["frame"][mine].tolist() == sorted(d["frame"][mine].tolist())
        assert d["index"][mine].tolist() == list(range(E2E_FRAMES + 1))  # every frame exactly once
    assert {str(Path(p).parent.name) for p in d["session_path"]} == {"day1", "day2"}
    assert pq.read_table(out).num_rows == 2 * (E2E_FRAMES + 1)
    assert any("0 frames labelled" in o for o in outputs)  # day2 had nothing left to do
    assert not _temporaries(out)


@pytest.mark.slow
def test_the_custom_mesh_round_trips_and_another_is_refused(shared, tmp_path):
    from autolabel.meshes import load_mesh

    work, out, _, mesh_file, custom, _ = shared
    vertices, faces, tip = dataset_mesh_arrays(metadata(out)["mesh"]["index"])
    loaded = load_mesh(mesh_file, custom.tip_index)
    np.testing.assert_array_equal(vertices, loaded.vertices)
    np.testing.assert_array_equal(faces, loaded.faces)
    assert tip == loaded.tip_index
    np.testing.assert_allclose(vertices, custom.vertices, atol=1e-5)
    # A third session labelled with the built-in mesh would make the dataset's poses mean two things.
    from autolabel import synth

    other = synth.make_session(tmp_path / "s02", "right", "index", "tap", 2, rgb=True, no_finger_frames=0).path
    proc = subprocess.run(_cli("label", other, "--out", out, "--chunk", E2E_CHUNK, "--quiet", "--resume"),
                          capture_output=True, text=True, env=_env(), timeout=600)
    assert proc.returncode == 1 and "metadata differs at mesh.index" in proc.stderr, proc.stderr


@pytest.mark.slow
def test_inspect_draws_the_dataset_mesh_and_takes_mesh_for_older_datasets(shared, tmp_path):
    work, out, _, mesh_file, custom, _ = shared
    proc = subprocess.run(_cli("inspect", out, "--out", tmp_path / "a", "--worst", 1), capture_output=True,
                          text=True, env=_env(), timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "pass mesh=" not in (tmp_path / "a" / "index.html").read_text()
    # A dataset that names its mesh without storing it (as datasets did before); beside the
    # original, so that its relative session paths lead to the same sessions.
    old = work / f"old-{tmp_path.name}.parquet"
    shutil.copytree(out, old)
    manifest = json.loads((old / "_manifest.json").read_text())
    meshes = json.loads(manifest["metadata"]["autolabel.mesh"])
    for entry in meshes.values():
        entry.pop("vertices"), entry.pop("faces")
    manifest["metadata"]["autolabel.mesh"] = json.dumps(meshes)
    (old / "_manifest.json").write_text(json.dumps(manifest))
    proc = subprocess.run(_cli("inspect", old, "--out", tmp_path / "b", "--worst", 1), capture_output=True,
                          text=True, env=_env(), timeout=600)
    assert proc.returncode == 0 and "pass mesh=" in (tmp_path / "b" / "index.html").read_text()
    proc = subprocess.run(_cli("inspect", old, "--out", tmp_path / "c", "--worst", 1, "--mesh", mesh_file,
                               "--tip-vertex", custom.tip_index), capture_output=True, text=True, env=_env(),
                          timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "pass mesh=" not in (tmp_path / "c" / "index.html").read_text()
    shutil.rmtree(old)


@pytest.mark.slow
def test_the_moved_labelled_dataset_loads_images_and_hugging_face_reads_it(shared, tmp_path, monkeypatch):
    work, out, sessions, _, _, _ = shared
    moved = tmp_path / "moved"
    shutil.copytree(work, moved)  # a copy: the module's other tests keep the original
    shutil.rmtree(work / "day1")  # and the original sessions are gone from where they were
    try:
        frames = FrameDataset(moved / "D.parquet", accepted_only=False)
        i = int(np.flatnonzero(frames.arrays["session_path"] == str(moved / "day1" / "s01"))[1])
        np.testing.assert_array_equal(frames[i]["images"][0], _rear(moved / "day1" / "s01", frames[i]["frame"]))
    finally:
        shutil.copytree(moved / "day1", work / "day1")
    hf = _datasets_offline(monkeypatch)
    table = hf.load_dataset(str(moved / "D.parquet"), split="train", cache_dir=str(tmp_path / "hf"))
    assert table.num_rows == len(frames.arrays["frame"]) and "image" not in table.column_names


def test_merge_and_export_on_the_command_line(tmp_path, capsys):
    from autolabel.cli import main

    a, b, fa, _ = _two(tmp_path)
    out = tmp_path / "M.parquet"
    assert main(["merge", str(a), str(b), "--out", str(out)]) == 0
    assert "2 sessions, 8 rows written (1 chunks found twice" in capsys.readouterr().out
    c = tmp_path / "C.parquet"
    with DatasetWriter(c, META) as w:
        w.write_chunk("s01-aaaa", 0, _sid_rows("s01-aaaa", fa, seed=9))
    assert main(["merge", str(a), str(c), "--out", str(tmp_path / "N.parquet")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "autolabel merge: error: session 's01-aaaa' is in" in err[0]

    shards = tmp_path / "shards"
    assert main(["export", str(out), "--format", "parquet", "--accepted-only", "--image-size", "12",
                 "--max-rows-per-file", "3", "--out", str(shards)]) == 0
    got = load(shards)
    assert len(got["frame"]) == int(load(out)["accepted"].sum()) and got["accepted"].all()
    assert pq.read_table(sorted(shards.glob("*.parquet"))[0]).column("image_scale_rear")[0].as_py() == [0.5, 0.5]
    assert main(["export", str(a), str(b), "--format", "npz", "--out", str(tmp_path / "both.npz")]) == 0
    with np.load(tmp_path / "both.npz", allow_pickle=False) as data:
        assert data["images"].shape == (8, 2, SIZE, SIZE, 3)
    assert main(["export", str(out), "--format", "npz", "--max-rows-per-file", "3"]) == 1
