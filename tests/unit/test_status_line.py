"""Live status lines fit the terminal: whole fields dropped by rank, never a line that wraps;
and `--log-level`'s names in any case."""

from __future__ import annotations

import io
import logging
from types import SimpleNamespace

import pytest

from flowfl import log as flog
from flowfl.bench import cli as bench_cli
from flowfl.experiments import centralized, replay
from flowfl.procs.progress import Progress

#: A launcher status late in a long K = 60 run: every field present, numbers at their widest.
STATUS = {"step": 41234, "steps": 50000, "sim_time": 4123.4, "steps_per_s": 27.3, "live": 58, "k": 60,
          "suspended": 2, "samples": 12345, "rounds": 123}
WIDTHS = (60, 80, 120)
#: What `centralized.format_progress` reads of an epoch's result.
EPOCH = SimpleNamespace(train_loss=0.0123456, val_loss=0.0234567)


def test_fit_fields_drops_the_highest_rank_first_and_keeps_the_order():
    fields = [("aaaa", 0), ("bbbb", 3), ("cccc", 1), ("dddd", 3), ("eeee", 2)]
    assert flog.fit_fields(fields) == "aaaa  bbbb  cccc  dddd  eeee"
    assert flog.fit_fields(fields, 28) == "aaaa  bbbb  cccc  dddd  eeee"
    assert flog.fit_fields(fields, 27) == "aaaa  bbbb  cccc  eeee"  # of equal ranks the later goes
    assert flog.fit_fields(fields, 21) == "aaaa  cccc  eeee"
    assert flog.fit_fields(fields, 15) == "aaaa  cccc"
    assert flog.fit_fields(fields, 9) == "aaaa"
    assert flog.fit_fields(fields, 3) == "aaa"  # only the last field left is ever cut
    assert flog.fit_fields([("", 0), ("x", 1)], 10) == "x"  # empty fields take no separator


@pytest.mark.parametrize("width", WIDTHS)
def test_the_launchers_line_fits_and_drops_whole_fields(width):
    full = Progress.format(STATUS)
    assert len(full) > 100  # the line that wrapped on an 80-column terminal
    line = Progress.format(STATUS, width)
    assert len(line) <= width
    fields = [text for text, _ in Progress.fields(STATUS)]
    kept = line.split("  ")
    assert set(kept) <= set(fields), line  # no field cut
    assert kept == [f for f in fields if f in kept]  # in their order
    assert kept[0] == "step 41234/50000" and "ETA 00:05:21" in kept  # the step and the ETA stay
    if width >= len(full):
        assert line == full
    else:
        assert "sim 4123.4 s" not in kept  # the least important goes first
    if width >= 80:
        assert "robots 58/60 (2 suspended)" in kept and "rounds 123" in kept


def test_the_launchers_line_on_a_terminal_is_fitted_and_cleared(monkeypatch):
    class Tty(io.StringIO):
        def isatty(self):
            return True

    monkeypatch.setenv("COLUMNS", "80")
    out = Tty()
    p = Progress(out)
    p.update(STATUS)
    p.close()
    text = out.getvalue()
    assert text.startswith("\r") and text.endswith("\x1b[K\n")
    assert text[1:-4] == Progress.format(STATUS, 79)  # one column free: the cursor never wraps


def test_off_a_terminal_the_whole_line_is_written(monkeypatch):
    monkeypatch.setenv("COLUMNS", "40")
    out = io.StringIO()
    Progress(out).update(dict(STATUS, final=True))
    assert out.getvalue() == Progress.format(STATUS) + "\n"


@pytest.mark.parametrize("width", WIDTHS)
def test_replay_bench_and_centralized_lines_fit(width):
    lines = {
        "replay": (replay.Progress.format(41234, 50000, 123, 1530.0, "replay"),
                   replay.Progress.format(41234, 50000, 123, 1530.0, "replay", width)),
        "bench": (bench_cli.format_progress(60, STATUS), bench_cli.format_progress(60, STATUS, width)),
        "centralized": (centralized.format_progress(812, 1000, EPOCH, 12345.0),
                        centralized.format_progress(812, 1000, EPOCH, 12345.0,
                                                    width)),
    }
    for name, (full, line) in lines.items():
        assert len(line) <= width, (name, line)
        assert set(line.split("  ")) <= set(full.split("  ")), (name, line)
        assert line.split("  ")[0] == full.split("  ")[0]
        if width >= len(full):
            assert line == full
    assert "ETA" in lines["replay"][1] and "ETA" in lines["centralized"][1]
    assert "robots 58/60" in lines["bench"][1]


def test_status_width_reads_columns_and_falls_back_to_80(monkeypatch):
    monkeypatch.setenv("COLUMNS", "120")
    assert flog.status_width(io.StringIO()) == 119
    monkeypatch.delenv("COLUMNS")
    assert flog.status_width(io.StringIO()) == 79  # no terminal behind the stream: 80 columns
    monkeypatch.setenv("COLUMNS", "junk")
    assert flog.status_width(io.StringIO()) == 79


@pytest.mark.parametrize("text, name", [("debug", "DEBUG"), ("Info", "INFO"), (" WARNING ", "WARNING"),
                                        ("error", "ERROR")])
def test_level_names_in_any_case(text, name):
    assert flog.level_name(text) == name


@pytest.mark.parametrize("text", ["verbose", "critical", "10", ""])
def test_an_unknown_level_names_the_ones_there_are(text):
    with pytest.raises(ValueError, match="use debug, info, warning, error"):
        flog.level_name(text)


@pytest.fixture
def flowfl_logger():
    """The flowfl logger, put back as it was after the test configures it with `flog.setup`."""
    logger = logging.getLogger(flog.LOGGER)
    saved = logger.handlers[:], logger.level, logger.propagate
    yield logger
    logger.handlers[:], logger.level, logger.propagate = saved


def test_setup_takes_a_lowercase_level(flowfl_logger):
    """`flog.setup(role, "debug")` was `ValueError: Unknown level: 'debug'`."""
    out = io.StringIO()
    logger = flog.setup("t", "debug", out)
    assert logger is flowfl_logger and logger.level == logging.DEBUG
    logger.getChild("x").debug("hello")
    assert " t DEBUG hello" in out.getvalue()


def test_a_log_record_prints_above_the_status_line(flowfl_logger):
    """A record logged while a status line is drawn clears the line, prints, and draws it again
    under itself (it used to start after the line's last character)."""
    out = io.StringIO()
    try:
        logger = flog.setup("t", "INFO", out)
        flog.show_status(out, "step 1/9")
        logger.info("robot 3 exited")
        flog.show_status(out, "step 2/9")
        flog.end_status(out)
        logger.info("done")
        text = out.getvalue()
        assert text.startswith("\rstep 1/9\x1b[K\r\x1b[K")  # the line cleared before the record
        _before, rest = text.split(" t INFO robot 3 exited\n")
        assert rest.startswith("\rstep 1/9\x1b[K\rstep 2/9\x1b[K\n")  # drawn again, then left
        assert rest.endswith(" t INFO done\n") and "\x1b[K" not in rest.split("\n", 1)[1]
    finally:
        flog.end_status(out)
