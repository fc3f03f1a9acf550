"""Opening session folders: session.json is validated field by field, errors name the file."""

from __future__ import annotations

import json
import shutil

import pytest

from autolabel import synth
from autolabel.errors import AutolabelError, RigError, SessionError
from autolabel.session import open_session


@pytest.fixture
def session(tmp_path):
    return synth.make_session(tmp_path / "s", "left", "thumb", "tap", 2, rgb=True, no_finger_frames=1).path


def test_session_json_fields_are_read(session):
    s = open_session(session)
    assert (s.hand, s.digit, s.fps, s.no_finger_frames) == ("left", "thumb", 30.0, ("000000",))
    assert s.stems == ("000000", "000001", "000002") and s.has_masks


@pytest.mark.parametrize("content, fragment", [
    (b"\xff\xfe binary", "not a UTF-8 text file"),
    (b"[1, 2]", "expected a JSON object, got list"),
    (b'{"hand": "middle"}', "hand must be one of"),
    (b'{"fps": "fast"}', "fps must be a positive number, got 'fast'"),
    (b'{"fps": 0}', "fps must be a positive number"),
    (b'{"no_finger_frames": 5}', "no_finger_frames must be a list of frame stems"),
    (b'{"hand": "left", "digit": "thumb",', "not valid JSON"),
])
def test_bad_session_json_names_the_file_and_field(session, content, fragment):
    (session / "session.json").write_bytes(content)
    with pytest.raises(SessionError) as e:
        open_session(session, hand="left", digit="thumb")
    assert str(session / "session.json") in str(e.value) and fragment in str(e.value)
    assert isinstance(e.value, AutolabelError)


def test_swapped_views_in_the_rig_are_refused(session):
    rig = json.loads((session / "rig.json").read_text())
    rig["views"]["rear"], rig["views"]["top"] = rig["views"]["top"], rig["views"]["rear"]
    (session / "rig.json").write_text(json.dumps(rig))
    with pytest.raises(RigError) as e:
        open_session(session)
    assert str(session / "rig.json") in str(e.value) and "swapped" in str(e.value)


def test_masks_of_one_view_only_are_refused(session):
    shutil.rmtree(session / "masks" / "top")
    with pytest.raises(SessionError) as e:
        open_session(session)
    assert str(session / "masks") in str(e.value) and "top" in str(e.value)


def test_a_missing_view_is_a_bad_frame_not_a_bad_session(session):
    (session / "views" / "top" / "000001.png").unlink()
    s = open_session(session)
    assert s.stems == ("000000", "000001", "000002")
    assert "000001" in s.bad_frames and "view missing" in s.bad_frames["000001"]
