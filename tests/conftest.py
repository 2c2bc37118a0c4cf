"""Shared helpers for the end-to-end tests (real `flowfl` processes on loopback), and the check
that no test leaves a process behind.

Leak check: every process a test starts inherits FLOWFL_TEST_SESSION=<pytest's pid>, set here
before any test runs. After each test (and its function fixtures), any process of the session
that was not there before the test is given `LEAK_GRACE_S` to end; what is still running then
is reported by command line, killed, and the test errors at teardown. At the end of the session
the same holds for everything (processes of module or session fixtures). A process is the
session's if /proc/PID/environ (the environment it was started with) carries the session's
marker or it descends from pytest; the other processes of the machine (the long experiment
jobs run `flowfl.cli replay/sweep/up` too) carry neither and are never touched.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
from pathlib import Path

import pytest

from tests.helpers import Run, start_run, write_config
from tests.leaks import (
    SESSION_VAR,
    describe,
    kill_all,
    left_behind,
    read_procs,
    session_processes,
)

TESTS = Path(__file__).resolve().parent
#: The test tiers, one folder each; a test is marked with its folder's name.
TIERS = ("unit", "procs", "e2e")
ME = os.getpid()
SESSION = str(ME)
os.environ[SESSION_VAR] = SESSION  # before any test: every child, grandchild, daemon inherits it
# A suite started in the background of a non-interactive shell (`cmd &`) inherits SIGINT
# ignored, and so would every process it starts: the tests that stop a process with Ctrl-C
# (SIGINT) would find it ignored. Restore the default, which children inherit.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


def pytest_collection_modifyitems(config, items):
    """Mark every test with its tier, the folder it is in (`-m unit`, `-m "not e2e"`)."""
    for item in items:
        parts = Path(str(item.fspath)).resolve().relative_to(TESTS).parts
        if len(parts) > 1 and parts[0] in TIERS:
            item.add_marker(getattr(pytest.mark, parts[0]))


@pytest.fixture(autouse=True)
def no_process_left_behind(request):
    """Fail the test (at teardown) if a process it started outlives it and its fixtures."""
    before = {p.key for p in session_processes(read_procs(), SESSION, ME)}
    yield
    left = left_behind(before)
    if left:
        kill_all(left)
        pytest.fail(f"{request.node.nodeid} left {len(left)} process(es) running (killed now):\n"
                    f"{describe(left)}", pytrace=False)


def pytest_sessionfinish(session, exitstatus):
    """At the end: any process of the session still running is reported, killed, and fails the run."""
    left = left_behind(set())
    if not left:
        return
    kill_all(left)
    tr = session.config.pluginmanager.get_plugin("terminalreporter")
    text = f"the test session left {len(left)} process(es) running (killed now):\n{describe(left)}"
    if tr is not None:
        tr.write_sep("=", "processes left behind", red=True)
        tr.write_line(text)
    else:
        sys.stderr.write(text + "\n")
    if session.exitstatus == pytest.ExitCode.OK:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


@pytest.fixture(autouse=True)
def flowfl_logger_restored():
    """Give the `flowfl` logger back as it was: a test that calls `cli.main` in this process sets
    it up on the stderr pytest captured for that test, which is closed once the test ends (later
    records would each print a logging error)."""
    logger = logging.getLogger("flowfl")
    saved = (logger.handlers[:], logger.level, logger.propagate)
    yield
    logger.handlers[:], logger.level, logger.propagate = saved[0], saved[1], saved[2]


@pytest.fixture
def run_factory(tmp_path):
    runs: list[Run] = []

    def make(config_text: str, name: str = "run", *args: str) -> Run:
        cfg = write_config(tmp_path / f"{name}.toml", config_text)
        r = start_run(cfg, tmp_path / name, *args)
        runs.append(r)
        return r

    yield make
    for r in runs:
        if r.proc.poll() is None:
            r.kill()
