"""Dataset contract: schema round trip, crash safety and resume, third-party readers, exports, mixup."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import autolabel
from autolabel.datasets import (
    CLASS_NAMES,
    SCHEMA,
    DatasetError,
    DatasetWarning,
    DatasetWriter,
    FrameDataset,
    export_npz,
    export_parquet,
    iter_batches,
    load,
    make_row,
    metadata,
    mixup,
    mixup_pairs,
    read_table,
)
from autolabel.datasets._schema import IMAGE_STRUCT, rows_to_table
from autolabel.datasets._writer import SESSIONS_DIR, part_name

SIZE = 24  # view images are SIZE x SIZE px
META = {
    "rig": {"schema": "autolabel.rig/1", "views": {"rear": {"image_size": [SIZE, SIZE]}}},
    "mesh": {"name": "index", "tip_index": 7, "length_mm": 24.0, "n_faces": 96, "sha1": "ab" * 20},
    "settings": {"chunk": 4, "sigma": 1.0, "tips": {"theta_px": 12}},
}


def _rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    return q * np.sign(np.linalg.det(q))


def _session(tmp_path: Path, name: str, n_frames: int, size: int = SIZE, seed: int = 0) -> Path:
    """Write a session folder with rig.json and random RGB view images."""
    rng = np.random.default_rng(seed)
    folder = tmp_path / name
    for view in ("rear", "top"):
        (folder / "views" / view).mkdir(parents=True)
        for i in range(n_frames):
            image = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
            cv2.imwrite(str(folder / "views" / view / f"{i:06d}.png"), image[..., ::-1])
    rig = {"views": {v: {"image_size": [size, size]} for v in ("rear", "top")}}
    (folder / "rig.json").write_text(json.dumps(rig))
    return folder


def _rows(session: str, start: int, n: int, hand="right", digit="index", folder: Path | None = None, seed=0):
    rng = np.random.default_rng(seed + start)
    rows = []
    for i in range(start, start + n):
        if i % 5 == 4:  # a frame without a finger: NaN pose, still a training sample
            rows.append(make_row(session=session, frame=f"{i:06d}", index=i, hand=hand, digit=digit,
                                 label="no_finger", accepted=True, result="",
                                 session_path=str(folder or "")))
            continue
        accepted = i % 7 != 3
        rows.append(make_row(
            session=session, frame=f"{i:06d}", index=i, hand=hand, digit=digit,
            rotation=_rotation(rng), translation=rng.normal(size=3) * 20, tip=rng.normal(size=3) * 20,
            tip_2d_rear=rng.uniform(0, SIZE, 2), tip_2d_top=[np.nan, np.nan] if i == 2 else rng.uniform(0, SIZE, 2),
            iou_rear=rng.uniform(), iou_top=rng.uniform(), loss=rng.uniform(), steps=int(rng.integers(1, 30)),
            tip_error_2d_rear=rng.uniform(), tip_error_2d_top=rng.uniform(),
            accepted=accepted, reason="" if accepted else "iou_rear below 0.5", result="successful",
            session_path=str(folder or ""),
        ))
    return rows


# -- schema and round trip ---------------------------------------------------------------------
def test_round_trip_values_and_types(tmp_path):
    rows = _rows("s01", 0, 10)
    with DatasetWriter(tmp_path / "D.parquet", META) as w:
        w.write_chunk("s01", 1, rows[5:])  # out of order on purpose: load sorts
        w.write_chunk("s01", 0, rows[:5])
    got = load(tmp_path / "D.parquet")
    assert len(got["frame"]) == 10
    np.testing.assert_array_equal(got["index"], np.arange(10))
    expect_rot = np.stack([r["rotation"] for r in rows]).reshape(10, 3, 3)
    np.testing.assert_array_equal(got["rotation"], expect_rot)
    assert got["rotation"].dtype == np.float32 and got["rotation"].shape == (10, 3, 3)
    np.testing.assert_array_equal(got["tip_2d"][:, 0], np.stack([r["tip_2d_rear"] for r in rows]))
    np.testing.assert_array_equal(got["tip_2d"][:, 1], np.stack([r["tip_2d_top"] for r in rows]))
    assert np.isnan(got["tip_2d"][2, 1]).all() and np.isnan(got["tip"][4]).all()
    np.testing.assert_array_equal(got["accepted"], [r["accepted"] for r in rows])
    assert got["frame"].dtype.kind == "U" and got["reason"].dtype.kind == "U"
    assert list(got["reason"]) == [r["reason"] for r in rows]
    np.testing.assert_array_equal(got["class"], [CLASS_NAMES.index(r["label"]) for r in rows])
    np.testing.assert_array_equal(got["steps"], [r["steps"] for r in rows])
    assert got["index"].dtype == np.int64 and got["steps"].dtype == np.int32

    table = read_table(tmp_path / "D.parquet")
    for field in SCHEMA:
        assert table.schema.field(field.name).type == field.type, field.name
    meta = metadata(tmp_path / "D.parquet")
    assert meta["settings"] == META["settings"] and meta["mesh"] == META["mesh"] and meta["rig"] == META["rig"]
    assert meta["version"] == autolabel.__version__
    # Every part file carries the metadata itself.
    for part in (tmp_path / "D.parquet").glob("part-*.parquet"):
        file_meta = pq.read_schema(part).metadata
        assert json.loads(file_meta[b"autolabel.mesh"]) == META["mesh"]
        assert file_meta[b"autolabel.version"].decode() == autolabel.__version__


def test_rows_are_validated():
    row = _rows("s01", 0, 1)[0]
    del row["tip"]
    with pytest.raises(DatasetError, match="row 0: missing column.*'tip'"):
        rows_to_table([row], {})
    with pytest.raises(DatasetError, match="reason must be empty exactly when accepted"):
        make_row(session="s", frame="0", index=0, hand="left", digit="thumb", accepted=False)
    with pytest.raises(DatasetError, match="hand"):
        make_row(session="s", frame="0", index=0, hand="up", digit="thumb", accepted=True)
    with pytest.raises(DatasetError, match="expected 9 numbers"):
        make_row(session="s", frame="0", index=0, hand="left", digit="thumb", accepted=True, rotation=np.eye(2))


# -- crash safety, refusal, resume ----------------------------------------------------------------
_CHILD = textwrap.dedent("""
    import os, signal, sys, json
    import pyarrow.parquet as pq
    sys.path.insert(0, {tests!r})
    from test_datasets import META, _rows
    from autolabel.datasets import DatasetWriter

    real = pq.write_table
    def dying(table, where, **kw):
        # Chunk 2: leave a half-written temporary file, then die as under kill -9.
        if "000002" in str(where):
            real(table, where, **kw)
            with open(where, "r+b") as f:
                f.truncate(os.path.getsize(where) // 2)
            os.kill(os.getpid(), signal.SIGKILL)
        return real(table, where, **kw)
    pq.write_table = dying

    w = DatasetWriter({root!r}, META)
    for chunk in range(4):
        w.write_chunk("s01", chunk, _rows("s01", 4 * chunk, 4))
""")


def test_killed_run_leaves_whole_chunks_and_resumes(tmp_path):
    root = tmp_path / "D.parquet"
    code = _CHILD.format(tests=str(Path(__file__).parent), root=str(root))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    leftovers = [p.name for p in root.iterdir() if p.name.startswith(".")]
    assert len(leftovers) == 1 and "000002" in leftovers[0]  # the half-written temporary file

    # Readers see exactly the two finished chunks, ours and plain pyarrow alike; ours say
    # that the run did not finish.
    with pytest.warns(DatasetWarning, match="has not finished"):
        assert sorted(load(root)["index"].tolist()) == list(range(8))
    assert pq.read_table(root).num_rows == 8

    with pytest.raises(DatasetError, match=str(root)):
        DatasetWriter(root, META)
    changed = {**META, "settings": {**META["settings"], "tips": {"theta_px": 10}}}
    with pytest.raises(DatasetError, match=r"settings differ .*tips\.theta_px"):
        DatasetWriter(root, changed, resume=True)

    # A part renamed into place just before the kill, with the manifest not yet updated.
    orphan = root / part_name("s01", 9)
    shutil.copy(root / part_name("s01", 0), orphan)

    with DatasetWriter(root, META, resume=True, sessions=["s01"]) as w:
        assert w.done_chunks() == {("s01", 0), ("s01", 1)}
        assert not orphan.exists()
        assert not any(p.name.startswith(".") and "tmp" in p.name for p in root.iterdir())
        written = [c for c in range(4) if not w.is_done("s01", c)]
        for chunk in written:
            w.write_chunk("s01", chunk, _rows("s01", 4 * chunk, 4))
    assert written == [2, 3]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # finished now: no warning
        got = load(root)
    assert got["index"].tolist() == list(range(16))  # every chunk once
    manifest = json.loads((root / SESSIONS_DIR / "s01.json").read_text())
    assert len(manifest["chunks"]) == 4 and manifest["complete"]


def test_resume_recomputes_a_truncated_part(tmp_path):
    root = tmp_path / "D.parquet"
    with DatasetWriter(root, META) as w:
        for chunk in range(3):
            w.write_chunk("s01", chunk, _rows("s01", 4 * chunk, 4))
    part = root / part_name("s01", 1)
    part.write_bytes(part.read_bytes()[:200])  # a disk that lost the file's end
    with DatasetWriter(root, META, resume=True, sessions=["s01"]) as w:
        assert w.done_chunks() == {("s01", 0), ("s01", 2)}
        w.write_chunk("s01", 1, _rows("s01", 4, 4))
    assert load(root)["index"].tolist() == list(range(12))


def test_a_run_that_writes_nothing_leaves_nothing(tmp_path):
    root = tmp_path / "D.parquet"
    with pytest.raises(RuntimeError):
        with DatasetWriter(root, META):
            raise RuntimeError("an input error before the first chunk")
    assert not root.exists()
    # What a kill during the very first manifest write leaves: a folder of temporary files.
    root.mkdir()
    (root / "._manifest.json.tmp-host-123-abcdef12").write_text("{")
    with DatasetWriter(root, META) as w:
        w.write_chunk("s01", 0, _rows("s01", 0, 4))
    assert load(root)["index"].tolist() == [0, 1, 2, 3]


def test_a_folder_that_is_no_dataset_is_named(tmp_path):
    folder = tmp_path / "empty"
    folder.mkdir()
    with pytest.raises(DatasetError, match=f"{folder}: not an autolabel dataset"):
        load(folder)
    with pytest.raises(DatasetError, match="not an autolabel dataset"):
        export_npz(folder, tmp_path / "out.npz")


def test_refuses_non_empty_output_without_resume(tmp_path):
    root = tmp_path / "D.parquet"
    root.mkdir()
    (root / "notes.txt").write_text("someone else's")
    with pytest.raises(DatasetError, match=f"{root}.*not empty"):
        DatasetWriter(root, META)
    with pytest.raises(DatasetError, match="not an autolabel dataset"):
        DatasetWriter(root, META, resume=True)
    mesh_changed = {**META, "mesh": {**META["mesh"], "sha1": "cd" * 20}}
    DatasetWriter(tmp_path / "E.parquet", META).finish()
    with pytest.raises(DatasetError, match=r"metadata differs at mesh\.sha1"):
        DatasetWriter(tmp_path / "E.parquet", mesh_changed, resume=True)


# -- third-party readers ---------------------------------------------------------------------------
def _small_dataset(tmp_path, masks=True, n=6) -> tuple[Path, Path]:
    folder = _session(tmp_path, "s01", n)
    root = tmp_path / "D.parquet"
    rows = _rows("s01", 0, n, folder=folder)
    with DatasetWriter(root, META) as w:
        if masks:
            mask = np.zeros((SIZE, SIZE), bool)
            mask[5:12, 3:9] = True
            rows[0]["mask_rear"] = w.write_mask("s01", "rear", rows[0]["frame"], mask)
        w.write_chunk("s01", 0, rows[:3])
        w.write_chunk("s01", 1, rows[3:])
    return root, folder


def test_pyarrow_pandas_polars_read_directory(tmp_path):
    pd = pytest.importorskip("pandas")
    pl = pytest.importorskip("polars")
    root, _ = _small_dataset(tmp_path)  # the _masks folder must not confuse them
    expect = load(root)

    table = pq.read_table(root).sort_by("index")
    assert table.schema.field("rotation").type == pa.list_(pa.float32(), 9)
    np.testing.assert_array_equal(np.stack(table.column("rotation").to_numpy(zero_copy_only=False)),
                                  expect["rotation"].reshape(-1, 9))

    df = pd.read_parquet(root).sort_values("index")
    np.testing.assert_array_equal(np.stack(df["rotation"].to_numpy()), expect["rotation"].reshape(-1, 9))
    assert len(df) == 6 and list(df["frame"]) == list(expect["frame"])

    pdf = pl.read_parquet(str(root) + "/*.parquet").sort("index")
    assert pdf.schema["rotation"] == pl.Array(pl.Float32, 9)
    assert pdf.schema["tip_2d_top"] == pl.Array(pl.Float32, 2)
    np.testing.assert_array_equal(pdf["translation"].to_numpy(), expect["translation"])


def test_iter_batches_shuffles_filters_and_loads_images(tmp_path):
    root, folder = _small_dataset(tmp_path)
    accepted = load(root, accepted_only=True)
    batches = list(iter_batches(root, 2, shuffle=True, seed=3, with_images=True))
    frames = np.concatenate([b["frame"] for b in batches])
    assert sorted(frames.tolist()) == sorted(accepted["frame"].tolist()) and len(frames) == 5
    assert frames.tolist() != sorted(frames.tolist()) or len(frames) < 3
    b = batches[0]
    assert b["images"].shape == (2, 2, SIZE, SIZE, 3) and b["images"].dtype == np.uint8
    rear = cv2.imread(str(folder / "views" / "rear" / f"{b['frame'][0]}.png"))[..., ::-1]
    np.testing.assert_array_equal(b["images"][0, 0], rear)


def test_frame_dataset_is_a_picklable_sequence_of_samples(tmp_path):
    import multiprocessing
    import pickle

    root, folder = _small_dataset(tmp_path)
    accepted = load(root, accepted_only=True)
    frames = FrameDataset(root)
    assert len(frames) == len(accepted["frame"]) == 5
    s = frames[1]
    assert s["frame"] == accepted["frame"][1] and s["tip"].shape == (3,) and s["images"].shape == (2, SIZE, SIZE, 3)
    rear = cv2.imread(str(folder / "views" / "rear" / f"{s['frame']}.png"))[..., ::-1]
    np.testing.assert_array_equal(s["images"][0], rear)
    np.testing.assert_array_equal(frames[-1]["tip"], accepted["tip"][-1])
    with pytest.raises(IndexError):
        frames[5]
    small = FrameDataset(root, image_size=SIZE // 2)
    np.testing.assert_allclose(small[1]["tip_2d"], (accepted["tip_2d"][1] + 0.5) / 2 - 0.5, atol=1e-5)
    # Workers get it by pickling, as a DataLoader's do (spawned, as JAX requires).
    with multiprocessing.get_context("spawn").Pool(2) as pool:
        got = pool.map(_frame_of, [(pickle.dumps(frames), i) for i in range(len(frames))])
    assert got == accepted["frame"].tolist()


def _frame_of(job):
    import pickle

    frames, i = pickle.loads(job[0]), job[1]
    return str(frames[i]["frame"])


# -- exports ---------------------------------------------------------------------------------------
def test_export_npz_layout_and_no_pickle(tmp_path):
    root, folder = _small_dataset(tmp_path)
    out = export_npz(root, tmp_path / "d.npz")
    with np.load(out, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}  # loading every member proves no object arrays
    n = 6
    assert arrays["images"].shape == (n, 2, SIZE, SIZE, 3) and arrays["images"].dtype == np.uint8
    assert arrays["masks"].shape == (n, 2, SIZE, SIZE) and arrays["masks"].dtype == np.uint8
    assert arrays["rotation"].shape == (n, 3, 3) and arrays["rotation"].dtype == np.float32
    assert arrays["translation"].shape == (n, 3) and arrays["tip"].shape == (n, 3)
    assert arrays["tip_2d"].shape == (n, 2, 2)
    assert arrays["class"].dtype == np.int64 and list(arrays["class_names"]) == list(CLASS_NAMES)
    assert arrays["accepted"].dtype == bool
    assert arrays["frame"].dtype.kind == "U" and arrays["session"].dtype.kind == "U"
    assert all(v.dtype != object for v in arrays.values())
    top = cv2.imread(str(folder / "views" / "top" / "000003.png"))[..., ::-1]
    np.testing.assert_array_equal(arrays["images"][3, 1], top)
    # Refined mask where written, zeros elsewhere.
    assert arrays["has_mask"].tolist()[0] == [True, False] and not arrays["has_mask"][1:].any()
    assert arrays["masks"][0, 0, 5:12, 3:9].all() and arrays["masks"][0, 0].sum() == 7 * 6
    assert not arrays["masks"][:, 1].any()
    assert json.loads(str(arrays["metadata"]))["mesh"] == META["mesh"]

    small = export_npz(root, tmp_path / "s.npz", image_size=12)
    with np.load(small, allow_pickle=False) as data:
        assert data["images"].shape == (n, 2, 12, 12, 3)
        # Pixel centres: u' = (u + 0.5) * s - 0.5.
        np.testing.assert_allclose(data["tip_2d"], (arrays["tip_2d"] + 0.5) * 0.5 - 0.5, rtol=1e-6)


def test_export_errors_name_the_file(tmp_path):
    root, folder = _small_dataset(tmp_path, masks=False)
    missing = folder / "views" / "top" / "000004.png"
    missing.unlink()
    with pytest.raises(DatasetError, match=str(missing)):
        export_npz(root, tmp_path / "d.npz")
    with pytest.raises(DatasetError, match=str(missing)):
        export_parquet(root, tmp_path / "d.parquet", images="path")
    assert not (tmp_path / "d.npz").exists() and not list(tmp_path.glob(".d.*"))
    wrong = folder / "views" / "rear" / "000001.png"
    cv2.imwrite(str(wrong), np.zeros((SIZE, SIZE + 2, 3), np.uint8))
    with pytest.raises(DatasetError, match=f"{wrong}.*26x24 px, expected 24x24"):
        export_parquet(root, tmp_path / "d.parquet", images="embed")


def test_export_parquet_hugging_face_image_layout(tmp_path):
    root, folder = _small_dataset(tmp_path)
    out = export_parquet(root, tmp_path / "d.parquet", images="embed")
    table = pq.read_table(out)
    for column in ("image_rear", "image_top", "mask_rear_image", "mask_top_image"):
        assert table.schema.field(column).type == pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    assert IMAGE_STRUCT == table.schema.field("image_rear").type
    hf = json.loads(table.schema.metadata[b"huggingface"])
    assert hf["info"]["features"]["image_top"] == {"_type": "Image"}
    assert json.loads(table.schema.metadata[b"autolabel.settings"]) == META["settings"]
    table = table.sort_by("index")
    first = table.column("image_top")[0].as_py()
    decoded = cv2.imdecode(np.frombuffer(first["bytes"], np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(decoded, cv2.imread(str(folder / "views" / "top" / "000000.png")))
    assert table.column("mask_rear_image")[0].as_py()["bytes"] is not None
    assert table.column("mask_rear_image").null_count == 5  # one refined mask in the dataset
    assert len(load(out)["frame"]) == 6  # an export is a dataset too

    by_path = pq.read_table(export_parquet(root, tmp_path / "p.parquet", images="path")).sort_by("index")
    entry = by_path.column("image_rear")[2].as_py()
    assert entry["bytes"] is None and Path(entry["path"]).is_absolute()
    assert Path(entry["path"]) == folder / "views" / "rear" / "000002.png"
    assert "image_rear" not in pq.read_schema(export_parquet(root, tmp_path / "n.parquet", images="none")).names


def test_export_parquet_loads_in_hugging_face_datasets(tmp_path):
    datasets = pytest.importorskip("datasets")  # optional; not a dependency
    root, _ = _small_dataset(tmp_path)
    ds = datasets.Dataset.from_parquet(str(export_parquet(root, tmp_path / "d.parquet")))
    assert isinstance(ds.features["image_rear"], datasets.Image)
    assert np.asarray(ds[0]["image_rear"]).shape == (SIZE, SIZE, 3)


# -- mixup ------------------------------------------------------------------------------------------
def _sample(rng, label, hand, fill_mask):
    mask = np.zeros((2, 8, 8), np.uint8)
    mask[:, fill_mask] = 1
    nan = label == "no_finger"
    return {
        "images": rng.integers(0, 256, (2, 8, 8, 3), dtype=np.uint8), "masks": mask,
        "label": label, "hand": hand,
        "rotation": np.full((3, 3), np.nan) if nan else _rotation(rng),
        "translation": np.full(3, np.nan) if nan else rng.normal(size=3),
        "tip": np.full(3, np.nan) if nan else rng.normal(size=3),
        "tip_2d": np.full((2, 2), np.nan) if nan else rng.uniform(0, 8, (2, 2)),
    }


def test_mixup_blends_ors_masks_and_merges_labels():
    rng = np.random.default_rng(0)
    a = _sample(rng, "thumb", "left", slice(0, 3))
    b = _sample(rng, "index", "right", slice(2, 6))
    gammas = []
    for _ in range(200):
        m = mixup(a, b, rng)
        gammas.append(m["gamma"])
    assert 0.3 <= min(gammas) and max(gammas) <= 0.7 and max(gammas) - min(gammas) > 0.3
    g = m["gamma"]
    np.testing.assert_allclose(m["images"], g * a["images"] + (1 - g) * b["images"].astype(np.float32), rtol=1e-6)
    np.testing.assert_array_equal(m["masks"], (a["masks"] + b["masks"]) > 0)
    assert m["masks"][:, :6].all() and not m["masks"][:, 6:].any()
    np.testing.assert_array_equal(m["class"], [0, 1, 1])
    assert m["present"].tolist() == [True, True] and m["digit"].tolist() == ["thumb", "index"]
    np.testing.assert_allclose(m["rotation"][0], a["rotation"], rtol=1e-6)  # left slot
    np.testing.assert_allclose(m["tip"][1], b["tip"], rtol=1e-6)  # right slot

    empty = _sample(rng, "no_finger", "left", slice(0, 0))
    m = mixup(empty, b, rng, gamma_range=(0.5, 0.5))
    assert m["gamma"] == 0.5 and m["class"].tolist() == [0, 0, 1]
    assert m["present"].tolist() == [False, True] and np.isnan(m["tip"][0]).all()
    with pytest.raises(ValueError, match="same|both"):
        mixup(a, _sample(rng, "index", "left", slice(0, 1)), rng)


def test_mixup_pairs_are_complementary():
    rng = np.random.default_rng(1)
    n = 400
    hands = rng.choice(["left", "right"], n)
    labels = rng.choice(["thumb", "index", "no_finger"], n)
    accepted = rng.uniform(size=n) > 0.1
    partner = mixup_pairs({"label": labels, "hand": hands, "accepted": accepted}, rng)
    src = np.flatnonzero(partner >= 0)
    assert len(src) == accepted.sum()  # every accepted source found a partner here
    p = partner[src]
    assert accepted[p].all() and (labels[p] != "no_finger").all()
    finger = labels[src] != "no_finger"
    assert (hands[src][finger] != hands[p][finger]).all()
    assert (labels[src][finger] != labels[p][finger]).all()
    assert len(np.unique(p)) > 50  # random, not one fixed partner

    both = mixup_pairs({"label": labels, "hand": hands}, rng, same_digit=True)
    f = labels != "no_finger"
    assert (hands[f] != hands[both[f]]).all() and (labels[f] == labels[both[f]]).any()
    # Only right thumbs: no complement for them, no-finger rows still pair.
    lone = mixup_pairs({"label": np.array(["thumb", "thumb", "no_finger"]),
                        "hand": np.array(["right", "right", "left"])}, rng)
    assert lone[:2].tolist() == [-1, -1] and lone[2] in (0, 1)
