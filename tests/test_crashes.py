"""``kill -9`` at chosen moments of a labelling run, then ``--resume``: nothing lost or doubled.

A child process runs ``autolabel label`` with one function patched to SIGKILL the process at
the moment under test (fault injection from outside: the package has no test hooks). The
resumed dataset must read with pyarrow and ours, and equal an uninterrupted run's rows.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from autolabel import synth
from autolabel.cli import main
from autolabel.conventions import VIEWS
from autolabel.datasets import load
from autolabel.preprocess import view_homography

pytestmark = pytest.mark.slow  # labels whole sessions, several times

CHUNK = 4
FRAME_W, FRAME_H = 640, 360
ROIS = {"rear": [[20.0, 40.0], [300.0, 40.0], [300.0, 320.0], [20.0, 320.0]],
        "top": [[620.0, 40.0], [340.0, 40.0], [340.0, 320.0], [620.0, 320.0]]}  # mirrored: un-mirrored by the order

# Each moment: the function patched in the child, and the code it runs before the kill.
MOMENTS = {
    "first manifest write": ("autolabel.datasets._writer", "atomic_write_bytes", """
        def patched(path, data, durable=False):
            if Path(path).name == "_manifest.json":
                tmp = temporary_path(path)
                tmp.write_bytes(data[: len(data) // 2])  # half of it, never renamed
                os.kill(os.getpid(), signal.SIGKILL)
            return original(path, data, durable)
    """),
    "preprocessing, mid-frame": ("autolabel.preprocess", "write_png", """
        calls = [0]
        def patched(path, image, *args, **kwargs):
            calls[0] += 1
            if calls[0] == 7:  # frame 3's rear view written, its top view not
                os.kill(os.getpid(), signal.SIGKILL)
            return original(path, image, *args, **kwargs)
    """),
    "a part being written": ("autolabel.datasets._writer", "_atomic_write_table", """
        calls = [0]
        def patched(table, path, durable=True):
            calls[0] += 1
            if calls[0] == 2:
                temporary_path(path).write_bytes(b"PAR1 half a part")
                os.kill(os.getpid(), signal.SIGKILL)
            return original(table, path, durable)
    """),
    "a part written, its manifest entry not": ("autolabel.datasets._writer",
                                               "DatasetWriter._write_session_manifest", """
        calls = [0]
        def patched(self, session):
            calls[0] += 1
            if calls[0] == 3:  # 1: the session's empty manifest, 2: chunk 0, 3: chunk 1 (its part is in place)
                os.kill(os.getpid(), signal.SIGKILL)
            return original(self, session)
    """),
}

_CHILD = """
import os, signal, sys
from pathlib import Path
import importlib
from autolabel.io import temporary_path
module_name, attr = {module!r}, {attr!r}
module = importlib.import_module(module_name)
owner, name = (getattr(module, attr.split(".")[0]), attr.split(".")[1]) if "." in attr else (module, attr)
original = getattr(owner, name)
{patch}
setattr(owner, name, patched)
from autolabel.cli import main
sys.exit(main({argv!r}))
"""


def _raw_session(root: Path) -> Path:
    """A synthetic session given as raw frames (views composed into a frame by their ROIs)."""
    truth = synth.make_session(root / "raw", "right", "index", "tap", 8, rgb=True, no_finger_frames=2)
    s = truth.path
    rig = json.loads((s / "rig.json").read_text())
    for v in VIEWS:
        rig["views"][v]["roi"] = ROIS[v]
    (s / "rig.json").write_text(json.dumps(rig))
    (s / "frames").mkdir()
    for stem in truth.stems:
        frame = np.zeros((FRAME_H, FRAME_W, 3), np.uint8)
        for v in VIEWS:
            img = cv2.imread(str(s / "views" / v / f"{stem}.png"))
            h, w = img.shape[:2]
            Hinv = np.linalg.inv(view_homography(ROIS[v], (w, h)))
            warped = cv2.warpPerspective(img, Hinv, (FRAME_W, FRAME_H), flags=cv2.INTER_LINEAR)
            cover = cv2.warpPerspective(np.full((h, w), 255, np.uint8), Hinv, (FRAME_W, FRAME_H)) > 127
            frame[cover] = warped[cover]
        assert cv2.imwrite(str(s / "frames" / f"{stem}.png"), frame)
    shutil.rmtree(s / "views")
    return s


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    return _raw_session(tmp_path_factory.mktemp("crash"))


@pytest.fixture(scope="module")
def reference(raw, tmp_path_factory):
    """The uninterrupted run's rows (on a copy of the session, preprocessed by that run)."""
    copy = tmp_path_factory.mktemp("ref") / "raw"
    shutil.copytree(raw, copy)
    out = copy.parent / "ref.parquet"
    assert main(["label", str(copy), "--out", str(out), "--chunk", str(CHUNK), "--quiet"]) == 0
    return load(out)


def _in_dataset(paths) -> list[str]:
    """Mask paths (absolute, as load gives them) from the dataset folder down."""
    return [p[p.index("/__masks/"):] if p else "" for p in map(str, paths)]


def _same_rows(a: dict, b: dict) -> None:
    assert list(a["frame"]) == list(b["frame"])
    for key in a:
        if key in ("session_path",):
            continue
        if key.startswith("mask_"):  # in each run's own dataset folder
            assert _in_dataset(a[key]) == _in_dataset(b[key]), key
            continue
        x, y = np.asarray(a[key]), np.asarray(b[key])
        if x.dtype.kind == "f":
            np.testing.assert_array_equal(x, y, err_msg=key)  # bit for bit, NaNs where NaNs
        else:
            assert (x == y).all(), key


@pytest.mark.parametrize("moment", list(MOMENTS))
def test_killed_then_resumed_equals_an_uninterrupted_run(raw, reference, tmp_path, moment):
    session = tmp_path / "raw"
    shutil.copytree(raw, session)
    out = tmp_path / "crash.parquet"
    argv = ["label", str(session), "--out", str(out), "--chunk", str(CHUNK), "--quiet"]
    module, attr, patch = MOMENTS[moment]
    code = _CHILD.format(module=module, attr=attr, patch=textwrap.dedent(patch), argv=argv)
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    # Whatever the kill left reads, or is absent; then --resume completes it.
    if out.exists() and any(out.glob("part-*.parquet")):
        pq.read_table(out)
    assert main([*argv, "--resume"]) == 0
    got = load(out)
    _same_rows(got, reference)
    assert pq.read_table(out).num_rows == len(reference["frame"])
    assert not [p for p in out.rglob(".*.tmp-*")]
    for v in VIEWS:  # preprocessing completed every frame
        assert sorted(p.stem for p in (session / "views" / v).glob("*.png")) == sorted(p.stem for p in
                                                                                        (session / "frames").iterdir())
