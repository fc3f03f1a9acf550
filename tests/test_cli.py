"""The ``autolabel`` command line, run as a user runs it: in a subprocess.

Labelling runs share the persistent XLA compilation cache of the test suite (see
``conftest.py``) through ``AUTOLABEL_CACHE``, so each new process mostly traces rather than
compiles. One session of 8 frames in chunks of 4 serves every labelling test.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from autolabel import synth
from autolabel.datasets import load, read_table
from autolabel.rig import load_rig

pytestmark = pytest.mark.slow  # labels or fits whole sessions

REPO = Path(__file__).resolve().parents[1]
# The same cache directory as conftest.py ("" there: the CLI's own default).
_CACHE = os.environ.get("JAX_COMPILATION_CACHE_DIR", str(REPO / ".jax_cache"))
CHUNK = 4
N_FRAMES, N_EMPTY = 6, 2
SUBCOMMANDS = ("label", "segment", "demo", "synth", "preprocess", "calibrate", "export", "inspect")


def _env() -> dict:
    env = dict(os.environ)
    if _CACHE:
        env["AUTOLABEL_CACHE"] = _CACHE
    return env


def autolabel(*args, timeout=600, **kw) -> subprocess.CompletedProcess:
    """Run ``python -m autolabel.cli ARGS`` and capture its output."""
    return subprocess.run([sys.executable, "-m", "autolabel.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, env=_env(), cwd=kw.pop("cwd", None), **kw)


def _ok(proc: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert proc.returncode == 0, f"exit {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    return proc


def _error_line(proc: subprocess.CompletedProcess) -> str:
    """Return the single error line of a failed command (exit status 1: bad input; no traceback)."""
    assert proc.returncode == 1, f"exit {proc.returncode}\nstderr:\n{proc.stderr}"
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("autolabel ") and "error:" in lines[0], lines[0]
    return lines[0]


def _committed(out: Path) -> set[str]:
    """Part files the dataset's session manifests list as finished (empty while there are none)."""
    files = set()
    for path in (out / "__sessions").glob("*.json"):
        try:
            files |= {entry["file"] for entry in json.loads(path.read_text()).get("chunks", [])}
        except (FileNotFoundError, json.JSONDecodeError):
            pass
    return files


def _sha(path: Path) -> str:
    return hashlib.sha1(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    return synth.make_session(root / "s01", "right", "index", "tap", N_FRAMES, rgb=True, no_finger_frames=N_EMPTY)


@pytest.fixture(scope="module")
def labelled(session, tmp_path_factory):
    """``autolabel label SESSION --out D --chunk 4``, uninterrupted."""
    out = tmp_path_factory.mktemp("cli-out") / "full.parquet"
    proc = _ok(autolabel("label", session.path, "--out", out, "--chunk", CHUNK, "--quiet"))
    return out, proc


# ----------------------------------------------------------------------------- label


def test_label_writes_one_row_per_frame(session, labelled):
    out, proc = labelled
    n = N_FRAMES + N_EMPTY
    assert f"{n} frames labelled" in proc.stdout and str(out) in proc.stdout
    assert proc.stderr.strip() == ""  # --quiet
    d = load(out)
    assert list(d["frame"]) == list(session.stems)
    assert len(list(out.glob("part-*.parquet"))) == n // CHUNK
    acc = d["accepted"].astype(bool)
    assert list(d["reason"][:N_EMPTY]) == ["no finger"] * N_EMPTY
    assert acc.sum() >= N_FRAMES - 1
    err = np.linalg.norm(d["tip"][acc] - session.tip[acc], axis=1)
    assert np.median(err) < 1.0, err
    assert read_table(out).schema.metadata[b"autolabel.settings"].count(b'"chunk":4') >= 1


def _run_and_kill_after_first_chunk(cmd: list[str], out: Path, tmp_path: Path) -> bool:
    """Run ``cmd`` and SIGKILL it once a chunk is committed; False if it finished first."""
    with open(tmp_path / "stdout", "w") as so, open(tmp_path / "stderr", "w") as se:
        proc = subprocess.Popen(cmd, stdout=so, stderr=se, env=_env(), preexec_fn=lambda: os.nice(10))
        try:
            # Kill as soon as the first chunk is done: its part file is in place and the
            # manifest lists it. (A part renamed into place a moment before its manifest
            # entry is recomputed on resume; tests/test_datasets.py covers that window.)
            deadline = time.monotonic() + 400
            while not (list(out.glob("part-*.parquet")) and _committed(out)):
                if proc.poll() is not None:
                    assert proc.returncode == 0, (tmp_path / "stderr").read_text()
                    return False
                assert time.monotonic() < deadline, "no part file appeared"
                time.sleep(0.005)
            os.kill(proc.pid, signal.SIGKILL)
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
    return proc.returncode == -signal.SIGKILL


def test_killed_run_keeps_whole_chunks_and_resumes(session, labelled, tmp_path):
    full_out, _ = labelled
    full = load(full_out)
    out = tmp_path / "crash.parquet"
    cmd = [sys.executable, "-m", "autolabel.cli", "label", str(session.path), "--out", str(out),
           "--chunk", str(CHUNK), "--quiet"]
    # The kill has to land between the first chunk's commit and the last one's; on a loaded
    # machine the last chunk can be done before this process sees the first, so the child runs
    # niced and a run that finished first is retried (the output is removed; nothing is judged).
    for _attempt in range(3):
        shutil.rmtree(out, ignore_errors=True)
        if _run_and_kill_after_first_chunk(cmd, out, tmp_path):
            break
    else:
        raise AssertionError(f"the run finished before the kill, 3 times: {(tmp_path / 'stderr').read_text()}")

    # Whatever was on disk at the kill reads as whole chunks, in plain pyarrow and ours.
    parts = sorted(out.glob("part-*.parquet"))
    committed = _committed(out)
    assert committed and committed <= {p.name for p in parts}
    table = pq.read_table(out)
    assert 0 < table.num_rows < N_FRAMES + N_EMPTY
    assert table.num_rows % CHUNK == 0 and table.num_rows == CHUNK * len(parts)
    partial = load(out)
    assert len(partial["frame"]) == table.num_rows
    assert list(partial["frame"]) == list(session.stems[: table.num_rows])
    np.testing.assert_allclose(partial["tip"], full["tip"][: table.num_rows], atol=1e-4)
    # (inode, mtime): a part rewritten with the same bytes still counts as redone.
    kept = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns, _sha(p)) for p in parts if p.name in committed}

    # Without --resume the half-written output is refused; with it, the run finishes.
    line = _error_line(autolabel("label", session.path, "--out", out, "--chunk", CHUNK, "--quiet"))
    assert str(out) in line and "--resume" in line
    proc = _ok(autolabel("label", session.path, "--out", out, "--chunk", CHUNK, "--quiet", "--resume"))
    assert f"{len(committed)} chunks done before" in proc.stdout
    now = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns, _sha(p)) for p in parts if p.name in committed}
    assert now == kept  # finished chunks are kept as they were, not redone

    d = load(out)
    assert pq.read_table(out).num_rows == N_FRAMES + N_EMPTY
    assert list(d["frame"]) == list(session.stems)  # every frame exactly once, in order
    assert len(set(d["frame"])) == len(d["frame"])
    for name in ("accepted", "reason", "label", "index"):
        np.testing.assert_array_equal(d[name], full[name], err_msg=name)
    for name in ("tip", "rotation", "translation", "tip_2d"):
        np.testing.assert_allclose(d[name], full[name], atol=1e-4, err_msg=name)  # NaN == NaN


# ----------------------------------------------------------------------------- errors


def test_missing_rig_json_exits_1(session, tmp_path):
    bare = tmp_path / "bare"
    (bare / "views" / "rear").mkdir(parents=True)
    (bare / "views" / "top").mkdir(parents=True)
    line = _error_line(autolabel("label", bare, "--out", tmp_path / "o.parquet"))
    assert str(bare / "rig.json") in line
    assert not (tmp_path / "o.parquet").exists()


def test_existing_output_without_resume_exits_1(session, labelled):
    out, _ = labelled
    before = {p.name: _sha(p) for p in out.iterdir() if p.is_file()}
    line = _error_line(autolabel("label", session.path, "--out", out, "--chunk", CHUNK))
    assert str(out) in line
    assert {p.name: _sha(p) for p in out.iterdir() if p.is_file()} == before


def test_mesh_without_tip_vertex_exits_1(session, tmp_path):
    mesh = tmp_path / "phalanx.ply"
    line = _error_line(autolabel("label", session.path, "--out", tmp_path / "o.parquet", "--mesh", mesh))
    assert str(mesh) in line and "--tip-vertex" in line
    assert not (tmp_path / "o.parquet").exists()


def test_chunk_must_be_positive(session, tmp_path):
    line = _error_line(autolabel("label", session.path, "--out", tmp_path / "o.parquet", "--chunk", 0))
    assert "--chunk" in line
    assert not (tmp_path / "o.parquet").exists()


def test_bad_usage_exits_2():
    proc = autolabel("label")  # no session, no --out: a usage error, not bad input
    assert proc.returncode == 2 and "usage" in proc.stderr


def test_a_bug_is_not_reported_as_bad_input(monkeypatch):
    # A ValueError from deep inside (a JAX shape error, say) is a bug: it keeps its traceback
    # instead of becoming a one-line "bad input" message.
    from autolabel import cli, preprocess

    def broken(*args, **kwargs):
        raise ValueError("Incompatible shapes for broadcasting: (3,) and (4,)")

    monkeypatch.setattr(preprocess, "preprocess_session", broken)
    with pytest.raises(ValueError, match="Incompatible shapes"):
        cli.main(["preprocess", "somewhere"])


# ----------------------------------------------------------------------------- segment


@pytest.fixture(scope="module")
def segmenter_model(session, tmp_path_factory):
    """``autolabel segment train SESSION --out MODEL``: 2 steps on 8 masks (a wiring check, not a model)."""
    model = tmp_path_factory.mktemp("segment") / "finger.npz"
    proc = _ok(autolabel("segment", "train", session.path, "--out", model, "--steps", 2, "--max-masks", 8,
                         "--group-norm", 4, "--quiet"))
    return model, proc


def _bare_copy(session, root: Path) -> Path:
    """Copy the session without its masks: rig, session.json and views only."""
    import shutil

    bare = root / "bare"
    for name in ("rig.json", "session.json"):
        (bare / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(session.path / name, bare / name)
    shutil.copytree(session.path / "views", bare / "views")
    return bare


def test_segment_train_writes_a_model_and_reports_held_out_iou(segmenter_model):
    from autolabel.segment import MODEL_FORMAT, read_model_header

    model, proc = segmenter_model
    m = re.search(r"trained on (\d+) masks in ([0-9.]+) s; held-out IoU ([0-9.]+) over (\d+) masks with a finger "
                  r"\(.*\); (\d+) of (\d+) empty ones marked", proc.stdout)
    assert m and str(model) in proc.stdout, proc.stdout
    assert int(m.group(1)) + int(m.group(4)) + int(m.group(6)) == 8 and int(m.group(5)) <= int(m.group(6))
    header = read_model_header(model)
    assert header["format"] == MODEL_FORMAT and header["views"] == ["rear", "top"]
    assert header["architecture"]["group_norm"] == 4
    assert header["training"]["n_masks"] == int(m.group(1)) and header["training"]["settings"]["steps"] == 2
    # An existing --out is refused before training.
    line = _error_line(autolabel("segment", "train", model.parent, "--out", model, "--steps", 2))
    assert str(model) in line and "--force" in line


def test_segment_train_without_masks_exits_1(session, tmp_path):
    bare = _bare_copy(session, tmp_path)
    line = _error_line(autolabel("segment", "train", bare, "--out", tmp_path / "m.npz", "--steps", 2))
    assert "no masks" in line and str(bare) in line
    assert not (tmp_path / "m.npz").exists()
    line = _error_line(autolabel("segment", "train", session.path, "--out", tmp_path / "m.npz", "--steps", 0))
    assert "steps" in line


def test_segment_apply_writes_every_frames_masks_once(session, segmenter_model, tmp_path):
    model, _ = segmenter_model
    bare = _bare_copy(session, tmp_path)
    proc = _ok(autolabel("segment", "apply", model, bare))
    n = N_FRAMES + N_EMPTY
    assert f"wrote {2 * n} masks" in proc.stdout, proc.stdout
    for v in ("rear", "top"):
        files = sorted((bare / "masks" / v).glob("*.png"))
        assert [p.stem for p in files] == list(session.stems)
        assert cv2.imread(str(files[0]), cv2.IMREAD_GRAYSCALE).shape == (256, 256)
    before = {p: _sha(p) for p in (bare / "masks").rglob("*.png")}
    line = _error_line(autolabel("segment", "apply", model, bare))
    assert str(bare / "masks" / "rear") in line and "--force" in line
    assert {p: _sha(p) for p in (bare / "masks").rglob("*.png")} == before
    _ok(autolabel("segment", "apply", model, bare, "--force"))


def test_segment_apply_and_label_refuse_a_file_that_is_no_model(session, tmp_path):
    bogus = tmp_path / "weights.npz"
    bogus.write_text("not a model")
    bare = _bare_copy(session, tmp_path)
    line = _error_line(autolabel("segment", "apply", bogus, bare))
    assert str(bogus) in line and not (bare / "masks").exists()
    out = tmp_path / "o.parquet"
    line = _error_line(autolabel("label", bare, "--out", out, "--segmenter", tmp_path / "missing.npz"))
    assert str(tmp_path / "missing.npz") in line and not out.exists()
    line = _error_line(autolabel("label", bare, "--out", out, "--segmenter", bogus))
    assert str(bogus) in line and not out.exists()


def test_label_passes_the_loaded_segmenter(session, tmp_path, monkeypatch):
    import jax

    from autolabel import cli, label
    from autolabel.segment import BackgroundSkinSegmenter, NetworkSegmenter, NetworkSettings, UNet, save_segmenter

    net = UNet(5, (4, 8), key=jax.random.PRNGKey(0))
    path = save_segmenter(NetworkSegmenter(net, NetworkSettings(32, (4, 8)), ("rear", "top")), tmp_path / "m.npz")
    seen = {}

    def fake_label_sessions(sessions, out, settings, **kw):
        seen.update(kw, sessions=sessions)
        return label.LabelReport(Path(out), 0, 0, 0, 0.0)

    monkeypatch.setattr(label, "label_sessions", fake_label_sessions)
    monkeypatch.setenv("AUTOLABEL_CACHE", _CACHE or str(tmp_path / "cache"))
    assert cli.main(["label", str(session.path), "--out", str(tmp_path / "o.parquet"), "--segmenter", str(path),
                     "--quiet"]) == 0
    seg = seen["segmenter"]
    assert isinstance(seg, NetworkSegmenter) and seg.views == ("rear", "top") and seg.refine_px == 3
    assert seg.grow_above == 0.3
    assert seg(np.zeros((1, 256, 256, 3), np.uint8), "top").shape == (1, 256, 256)
    assert cli.main(["label", str(session.path), "--out", str(tmp_path / "o.parquet"), "--segmenter", str(path),
                     "--refine-px", "0", "--grow-above", "0.5", "--quiet"]) == 0
    assert seen["segmenter"].refine_px == 0 and seen["segmenter"].grow_above == 0.5
    # Without a model, the built-in segmenter, whose outlines grow by --refine-px.
    assert cli.main(["label", str(session.path), "--out", str(tmp_path / "o.parquet"), "--quiet"]) == 0
    assert seen["segmenter"] == BackgroundSkinSegmenter()
    assert cli.main(["label", str(session.path), "--out", str(tmp_path / "o.parquet"), "--refine-px", "0",
                     "--quiet"]) == 0
    assert seen["segmenter"] == BackgroundSkinSegmenter(refine_px=0)


def test_label_passes_the_touch_and_finger_scale_settings(session, tmp_path, monkeypatch, capsys):
    from autolabel import cli, label
    from autolabel.touches import TouchSummary

    seen = {}

    def fake_label_sessions(sessions, out, settings, **kw):
        seen["settings"] = settings
        return label.LabelReport(Path(out), 3, 2, 0, 0.0, touches=TouchSummary(3, 2, 1.5, 2.5, 0.1, 0.3),
                                 finger_scales={"s01-1": {"scale": 1.1, "estimated": False}})

    monkeypatch.setattr(label, "label_sessions", fake_label_sessions)
    monkeypatch.setenv("AUTOLABEL_CACHE", _CACHE or str(tmp_path / "cache"))
    base = ["label", str(session.path), "--out", str(tmp_path / "o.parquet"), "--quiet"]
    assert cli.main(base + ["--finger-scale", "estimate", "--touch-weight", "0.5", "--max-touch-error", "4"]) == 0
    s = seen["settings"]
    assert s.finger_scale.estimate and s.fit.loss.touch_per_mm2 == 0.5 and s.quality.max_touch_error_mm == 4.0
    out = capsys.readouterr().out
    assert "touch error median 1.50 mm" in out and "finger scale: s01-1 1.100 (fixed)" in out
    assert cli.main(base + ["--finger-scale", "1.1"]) == 0
    s = seen["settings"]
    assert not s.finger_scale.estimate and s.finger_scale.scale == 1.1 and s.fit.loss.touch_per_mm2 == 0.0
    assert cli.main(base + ["--finger-scale", "big"]) == 1
    assert "--finger-scale" in capsys.readouterr().err
    assert cli.main(base + ["--finger-scale", "5"]) == 1  # outside FingerScaleSettings.bounds
    assert "finger scale 5.0" in capsys.readouterr().err


# ----------------------------------------------------------------------------- help


@pytest.mark.parametrize("command", SUBCOMMANDS)
def test_help_says_what_is_read_and_written(command):
    proc = _ok(autolabel(command, "--help"))
    text = " ".join(proc.stdout.split())
    assert re.search(r"\bwrites\b", text, re.I), text
    if command not in ("demo", "synth"):
        assert re.search(r"\breads\b", text, re.I), text
    if command == "label":
        assert "--chunk" in text and "--resume" in text


def test_top_level_help_lists_every_command():
    script = Path(sys.executable).parent / "autolabel"
    cmd = [str(script)] if script.is_file() else [sys.executable, "-m", "autolabel.cli"]
    proc = _ok(subprocess.run(cmd + ["--help"], capture_output=True, text=True, timeout=120, env=_env()))
    for command in SUBCOMMANDS:
        assert command in proc.stdout


# ----------------------------------------------------------------------------- other commands


def test_synth_writes_a_session_with_truth(tmp_path):
    out = tmp_path / "syn"
    proc = _ok(autolabel("synth", out, "--frames", 4))
    assert str(out) in proc.stdout
    z = np.load(out / "truth.npz", allow_pickle=False)
    stems = [str(s) for s in z["stems"]]
    assert len(stems) == 4 + 2  # two no-finger frames by default
    assert z["tip"].shape == (6, 3) and list(z["present"]) == [False, False] + [True] * 4
    assert np.isfinite(z["tip"][2:]).all()
    for sub in ("views", "masks"):
        for v in ("rear", "top"):
            assert sorted(p.stem for p in (out / sub / v).glob("*.png")) == stems
    rig = load_rig(out / "rig.json")
    assert tuple(rig["rear"].image_size) == (256, 256)


def test_export_npz_loads_without_pickle(session, labelled, tmp_path):
    out, _ = labelled
    npz = tmp_path / "train.npz"
    proc = _ok(autolabel("export", out, "--format", "npz", "--out", npz))
    assert str(npz) in proc.stdout
    z = np.load(npz, allow_pickle=False)
    n = N_FRAMES + N_EMPTY
    assert z["images"].shape == (n, 2, 256, 256, 3) and z["images"].dtype == np.uint8
    assert z["masks"].shape == (n, 2, 256, 256)
    assert z["rotation"].shape == (n, 3, 3) and z["tip"].shape == (n, 3)
    d = load(out)
    np.testing.assert_array_equal(z["tip"], d["tip"])
    assert [str(f) for f in z["frame"]] == list(d["frame"])
    # The images are the session's views, RGB, rear then top.
    for i, stem in enumerate(d["frame"]):
        for j, v in enumerate(("rear", "top")):
            want = cv2.cvtColor(cv2.imread(str(session.path / "views" / v / f"{stem}.png")), cv2.COLOR_BGR2RGB)
            np.testing.assert_array_equal(z["images"][i, j], want)
    # Refined masks of the fitted rows, none for the empty frames.
    assert not z["has_mask"][:N_EMPTY].any() and z["has_mask"][N_EMPTY:].all()
    for i in range(N_EMPTY, n):
        for j, v in enumerate(("rear", "top")):
            ref = cv2.imread(str(out / str(d[f"mask_{v}"][i])), cv2.IMREAD_GRAYSCALE) > 0
            np.testing.assert_array_equal(z["masks"][i, j] > 0, ref)
    names = [str(c) for c in z["class_names"]]
    assert [names[c] for c in z["class"]] == list(d["label"])


def test_inspect_writes_index_html(labelled, tmp_path):
    out, _ = labelled
    page_dir = tmp_path / "inspect"
    proc = _ok(autolabel("inspect", out, "--out", page_dir))
    index = page_dir / "index.html"
    assert index.is_file() and str(index) in proc.stdout
    html = index.read_text()
    images = re.findall(r"<img[^>]*src=['\"]([^'\"]+)['\"]", html)
    assert images, html[:500]
    for src in images:
        if not src.startswith("data:"):
            assert cv2.imread(str(page_dir / src)) is not None, src


def test_demo(tmp_path):
    out = tmp_path / "demo"
    proc = _ok(autolabel("demo", "--out", out, "--frames", 8, "--quiet"))
    # The demo's masks are noisy (segmenter-like errors): ~2.5 mm median over 8 frames here;
    # a broken pipeline is off by tens of mm or accepts nothing.
    m = re.search(r"tip error.*?median ([0-9.]+) mm", proc.stdout)
    assert m, proc.stdout
    assert float(m.group(1)) < 4.0, proc.stdout
    m = re.search(r"frames\s+(\d+) \((\d+) accepted\)", proc.stdout)
    assert m and int(m.group(1)) == 10 and int(m.group(2)) >= 6, proc.stdout
    assert (out / "demo.parquet").is_dir()
    assert pq.read_table(out / "demo.parquet").num_rows == 8 + 2
    overlay = cv2.imread(str(out / "overlay.png"))
    assert overlay is not None and overlay.size > 0
    assert (out / "inspect" / "index.html").is_file()
