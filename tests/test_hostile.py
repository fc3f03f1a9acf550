"""Hostile but fair input, table-driven: every case a clear one-line error or rejected rows.

Each case breaks one thing of a small valid session (rig.json, session.json, views, masks,
output paths, command-line flags) and runs the command line in-process. Expected: the exit
status (1: bad input, 2: usage), a fragment of the one error line (which also names the
file at fault), and no traceback — an exception other than the toolkit's would fail the
test. Frame-level cases must label every other frame: the broken frame is a rejected row
whose reason names the file.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from autolabel import synth
from autolabel.cli import main
from autolabel.datasets import load

pytestmark = pytest.mark.slow  # some cases label a session


def _json(path: Path, change) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def _garbage(path: Path) -> None:
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 300, dtype=np.uint8).tobytes())


def _swap_views(rig):
    rig["views"]["rear"], rig["views"]["top"] = rig["views"]["top"], rig["views"]["rear"]


def _flip(rig):
    rig["views"]["rear"]["R"] = (np.diag([1.0, 1.0, -1.0]) @ np.array(rig["views"]["rear"]["R"])).tolist()


# case: (how the session is broken, extra CLI arguments, expected status, fragments of the error line)
SESSION_CASES = {
    "rig.json missing": (lambda s: (s / "rig.json").unlink(), [], 1, ["rig.json", "not found"]),
    "rig.json binary": (lambda s: _garbage(s / "rig.json"), [], 1, ["rig.json", "not a UTF-8 text file"]),
    "rig.json not JSON": (lambda s: (s / "rig.json").write_text('{"views": {'), [], 1, ["rig.json", "not valid JSON"]),
    "rig.json a list": (lambda s: (s / "rig.json").write_text("[1, 2]"), [], 1, ["rig.json", "JSON object"]),
    "rig without top": (lambda s: _json(s / "rig.json", lambda r: r["views"].pop("top")), [], 1,
                        ["rig.json", "missing view 'top'"]),
    "rig K not 3x3": (lambda s: _json(s / "rig.json", lambda r: r["views"]["rear"].update(K=[1, 2])), [], 1,
                      ["views.rear.K"]),
    "rig R mirrored": (lambda s: _json(s / "rig.json", _flip), [], 1, ["views.rear.R", "det R"]),
    "rig views swapped": (lambda s: _json(s / "rig.json", _swap_views), [], 1, ["rig.json", "swapped"]),
    "session.json a list": (lambda s: (s / "session.json").write_text("[]"), [], 1, ["session.json", "JSON object"]),
    "session.json binary": (lambda s: _garbage(s / "session.json"), [], 1, ["session.json", "UTF-8"]),
    "fps not a number": (lambda s: _json(s / "session.json", lambda m: m.update(fps="fast")), [], 1,
                         ["session.json", "fps"]),
    "no_finger_frames a number": (lambda s: _json(s / "session.json", lambda m: m.update(no_finger_frames=5)), [], 1,
                                  ["session.json", "no_finger_frames"]),
    "no hand anywhere": (lambda s: _json(s / "session.json", lambda m: m.pop("hand")), [], 1, ["hand must be"]),
    "no views, no frames": (lambda s: shutil.rmtree(s / "views"), [], 1, ["missing view folder"]),
    "masks of one view": (lambda s: shutil.rmtree(s / "masks" / "top"), [], 1, ["masks", "top"]),
    "lanes 0": (lambda s: None, ["--lanes", "0"], 1, ["--lanes must be at least 1"]),
    "lanes negative": (lambda s: None, ["--lanes", "-2"], 1, ["--lanes must be at least 1"]),
    "chunk 0": (lambda s: None, ["--chunk", "0"], 1, ["--chunk must be at least 1"]),
    "mesh without tip vertex": (lambda s: None, ["--mesh", "m.ply"], 1, ["--tip-vertex"]),
    "mesh file missing": (lambda s: None, ["--mesh", "missing.ply", "--tip-vertex", "3"], 1, ["missing.ply"]),
    "hand not a hand": (lambda s: None, ["--hand", "middle"], 2, ["invalid choice"]),
    "unknown flag": (lambda s: None, ["--fast"], 2, ["unrecognized arguments"]),
}

# case: (how one frame is broken, its frame, fragments of its row's reason)
FRAME_CASES = {
    "mask unreadable": (lambda s: _garbage(s / "masks" / "rear" / "000003.png"), "000003", ["not a readable image"]),
    "view truncated": (lambda s: (s / "views" / "top" / "000004.png").write_bytes(
        (s / "views" / "top" / "000004.png").read_bytes()[:100]), "000004", ["not a readable image"]),
    "view of another size": (lambda s: cv2.imwrite(str(s / "views" / "rear" / "000005.png"),
                                                   np.zeros((90, 120, 3), np.uint8)), "000005", ["120×90"]),
}


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    return synth.make_session(tmp_path_factory.mktemp("hostile") / "s", "right", "index", "tap", 4, rgb=True,
                              no_finger_frames=2).path


@pytest.fixture
def session(pristine, tmp_path):
    copy = tmp_path / "s"
    shutil.copytree(pristine, copy)
    return copy


def _run(argv, capsys) -> tuple[int, str]:
    try:
        status = main([str(a) for a in argv])
    except SystemExit as e:  # argparse's usage errors
        status = int(e.code or 0)
    return status, capsys.readouterr().err


@pytest.mark.parametrize("case", list(SESSION_CASES))
def test_bad_session_input_is_one_clear_line(session, tmp_path, capsys, monkeypatch, case):
    breaks, extra, status, fragments = SESSION_CASES[case]
    breaks(session)
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out.parquet"
    got, err = _run(["label", session, "--out", out, "--quiet", *extra], capsys)
    lines = [line for line in err.splitlines() if line.strip()]
    assert got == status, err
    assert all(f in err for f in fragments), err
    if status == 1:
        assert len(lines) == 1 and lines[0].startswith("autolabel label: error:"), err
    assert not out.exists()  # a failed run leaves nothing


@pytest.mark.parametrize("case", list(FRAME_CASES))
def test_a_bad_frame_is_a_rejected_row(session, tmp_path, capsys, case):
    breaks, frame, fragments = FRAME_CASES[case]
    breaks(session)
    out = tmp_path / "out.parquet"
    got, err = _run(["label", session, "--out", out, "--quiet", "--chunk", "8"], capsys)
    assert got == 0, err
    d = load(out)
    assert list(d["frame"]) == [f"{i:06d}" for i in range(6)]
    reason = dict(zip(d["frame"], d["reason"], strict=True))
    assert frame in reason[frame] and all(f in reason[frame] for f in fragments), reason[frame]
    assert not d["accepted"][list(d["frame"]).index(frame)]
    fitted = [f for f in d["frame"][2:] if f != frame]
    assert all(np.isfinite(d["loss"][list(d["frame"]).index(f)]) for f in fitted), reason


@pytest.mark.parametrize("argv, status, fragments", [
    (["export", "{empty}"], 1, ["not an autolabel dataset"]),
    (["export", "{missing}"], 1, ["no such dataset"]),
    (["inspect", "{empty}", "--out", "{tmp}/report"], 1, ["not an autolabel dataset"]),
    (["label", "{pristine}", "--out", "{file}"], 1, ["exists and is not a directory"]),
    (["label", "{pristine}", "--out", "{full}"], 1, ["not empty", "--resume"]),
    (["label", "{pristine}", "--out", "{full}", "--resume"], 1, ["not an autolabel dataset"]),
])
def test_bad_paths_are_one_clear_line(pristine, tmp_path, capsys, argv, status, fragments):
    (tmp_path / "empty").mkdir()
    (tmp_path / "file").write_text("not a folder")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "notes.txt").write_text("someone else's")
    names = dict(empty=tmp_path / "empty", missing=tmp_path / "missing", tmp=tmp_path, pristine=pristine,
                 file=tmp_path / "file", full=tmp_path / "full")
    got, err = _run([a.format(**names) for a in argv], capsys)
    lines = [line for line in err.splitlines() if line.strip()]
    assert got == status and len(lines) == 1 and "error:" in lines[0], err
    assert all(f in err for f in fragments), err


def test_views_of_different_sizes_per_view_are_labelled(session, tmp_path, capsys):
    # The contract lets each view have its own size: here the top view at half resolution.
    def smaller_top(rig):
        top = rig["views"]["top"]
        top["image_size"] = [128, 128]
        K = np.array(top["K"])
        K[0, 0], K[1, 1] = K[0, 0] / 2, K[1, 1] / 2
        K[:2, 2] = (K[:2, 2] + 0.5) / 2 - 0.5  # pixel centres at integers: a half-size image's
        top["K"] = K.tolist()

    _json(session / "rig.json", smaller_top)
    for p in (session / "views" / "top").glob("*.png"):
        cv2.imwrite(str(p), cv2.resize(cv2.imread(str(p)), (128, 128), interpolation=cv2.INTER_AREA))
    for p in (session / "masks" / "top").glob("*.png"):
        small = cv2.resize(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), (128, 128), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(p), np.where(small > 127, 255, 0).astype(np.uint8))
    truth = synth.load_truth(session)
    got, err = _run(["label", session, "--out", tmp_path / "o.parquet", "--quiet", "--chunk", "8"], capsys)
    assert got == 0, err
    d = load(tmp_path / "o.parquet")
    assert list(d["frame"]) == list(truth.stems)
    fit = np.isfinite(d["loss"])
    assert fit.sum() == 4, list(d["reason"])
    err_mm = np.linalg.norm(d["tip"][fit] - truth.tip[fit], axis=1)
    assert np.median(err_mm) < 2.0, err_mm
