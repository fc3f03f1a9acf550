"""Progress bars and console logging: rates that leave out earlier runs' work, warnings as log records."""

from __future__ import annotations

import io
import logging
import time
import warnings

import pytest

from autolabel._progress import CountProgress, LineProgress, console_logging, progress_bar


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_terminal_gets_a_tqdm_bar_that_starts_at_the_work_done_before():
    from tqdm import tqdm

    stream = _Terminal()
    bar = progress_bar(100, initial=90, desc="label", stream=stream)
    assert isinstance(bar, tqdm)
    time.sleep(0.05)
    bar.update(2)
    info = bar.format_dict
    bar.close()
    assert info["n"] == 92 and info["initial"] == 90 and info["total"] == 100
    # tqdm's rate counts the frames of update() only: ~2 frames in ~0.05 s, not 92.
    meter = tqdm.format_meter(**{**info, "rate": None})
    assert "92/100" in meter and "label" in meter
    rate = (info["n"] - info["initial"]) / info["elapsed"]
    assert rate < 80, rate


def test_elsewhere_a_line_now_and_then_with_the_rate_of_this_run():
    stream = io.StringIO()
    bar = progress_bar(100, initial=90, desc="label", stream=stream, every_s=3600)
    assert isinstance(bar, LineProgress)
    time.sleep(0.1)
    bar.update(5)
    assert stream.getvalue() == ""  # not yet: one line per every_s
    assert 5 / 0.3 < bar.rate < 5 / 0.1 + 1  # 5 frames in ~0.1 s; the 90 done before do not count
    bar.set_postfix_str("s01: 3/5 accepted")
    bar.update(5)  # done: shown
    bar.close()  # nothing new: not shown again
    lines = stream.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].startswith("label: 100/100 frames") and "s01: 3/5 accepted" in lines[0]
    assert not progress_bar(10, stream=_Terminal(), enabled=False).n  # a bar that shows nothing
    assert _Terminal().getvalue() == ""


def test_count_progress_follows_a_done_total_callback():
    stream = io.StringIO()
    bar = CountProgress("preprocess s01")
    bar.bar = LineProgress(4, desc="preprocess s01", stream=stream, every_s=3600)
    for done in range(1, 5):
        bar(done, 4)
    bar.close()
    assert stream.getvalue().startswith("preprocess s01: 4/4 frames")


def test_warnings_become_log_records_without_source_lines():
    from autolabel.preprocess import FrameError

    stream = io.StringIO()
    with console_logging("info", stream):
        warnings.warn(FrameError("s01/frames/000003.png", "000003", "unreadable"), stacklevel=1)
        warnings.warn("a foreign warning", DeprecationWarning, stacklevel=1)
        logging.getLogger("autolabel.label").info("labelling 2 sessions")
        logging.getLogger("autolabel.label").debug("not shown")
        logging.getLogger("somelib").info("not shown either")
    lines = stream.getvalue().splitlines()
    assert lines[0] == "autolabel warning: s01/frames/000003.png: frame 000003: unreadable"
    assert lines[1].startswith("autolabel warning: DeprecationWarning: a foreign warning (")
    assert lines[2] == "autolabel: labelling 2 sessions"
    assert len(lines) == 3
    # Everything is as it was after the block.
    assert warnings.showwarning.__module__ == "warnings"
    assert logging.getLogger("autolabel").level == logging.NOTSET


def test_an_unknown_level_is_refused():
    with pytest.raises(ValueError), console_logging("loud"):
        pass
