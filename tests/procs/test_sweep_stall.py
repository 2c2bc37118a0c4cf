"""A hung step is killed, not waited for: real step processes under the sweep's runner and under
`flowfl robustness`'s cell runner. A step that writes neither its log nor its status file for the
stall time is killed and counted as failed (what needs it is not run, the rest is); a step that
goes on writing is left alone however long it runs."""

from __future__ import annotations

import io
import re
import sys
import time

import pytest

from flowfl.errors import FlowflError
from flowfl.experiments import robustness, status
from flowfl.experiments.executors import LocalExecutor
from flowfl.experiments.plan import Plan, Step
from flowfl.experiments.runner import Runner, stall_s

#: Hangs: sleeps far past any stall time, writing nothing.
HANG = "import time; time.sleep(600)"
#: Alive: a status every 0.2 s for `argv[2]` s (longer than the stall time), then its file.
ALIVE = """
import sys, time
from flowfl.experiments import status
p = status.Publisher.from_env("replay")
t = time.monotonic()
i = 0
while time.monotonic() - t < float(sys.argv[2]):
    i += 1
    p.publish(i, 10_000, rounds=0, final=True)  # final: written at once, not once a second
    time.sleep(0.2)
open(sys.argv[1], "w").write("done")
"""
#: Writes a log line every 0.2 s and no status (a command that tells no progress), then its file.
CHATTY = """
import sys, time
t = time.monotonic()
while time.monotonic() - t < float(sys.argv[2]):
    print("working", file=sys.stderr, flush=True)
    time.sleep(0.2)
open(sys.argv[1], "w").write("done")
"""


def _runner(tmp, steps: list[Step], stall: float | None) -> tuple[Runner, io.StringIO]:
    plan = Plan(out=tmp / "cells", datasets=tmp / "datasets", settings=((0.2, 20),), models=("paper",))
    stream = io.StringIO()
    runner = Runner(plan, stream=stream, poll_s=0.1, executor=LocalExecutor(3), stall_s=stall)
    runner.steps = lambda: steps  # type: ignore[method-assign]
    return runner, stream


def test_a_step_that_writes_nothing_is_killed_and_what_needs_it_is_not_run(tmp_path) -> None:
    hung, after, alive, chatty = (tmp_path / f"{n}.txt" for n in ("hung", "after", "alive", "chatty"))
    steps = [Step("hung", [hung], [sys.executable, "-c", HANG]),
             Step("after", [after], [sys.executable, "-c", "open(__import__('sys').argv[1], 'w')", str(after)],
                  ("hung",)),
             Step("alive", [alive], [sys.executable, "-c", ALIVE, str(alive), "4"]),
             Step("chatty", [chatty], [sys.executable, "-c", CHATTY, str(chatty), "4"])]
    runner, stream = _runner(tmp_path, steps, stall=1.5)
    t = time.monotonic()
    code = runner.run()
    took = time.monotonic() - t
    out = stream.getvalue()
    assert code == 1, out
    assert took < 60, f"the hung step was waited for: {took:.0f} s"  # it sleeps 600 s
    assert alive.read_text() == "done" and chatty.read_text() == "done", out  # 4 s each, past the 1.5 s stall
    assert not after.exists()
    assert re.search(r"sweep: FAILED hung: no output for \d+ s \(its log and status file unchanged\): killed as hung",
                     out), out
    assert "failed: after: not run: hung failed" in out, out
    assert "3 steps run, 0 already done, 2 failed" in out, out


def test_no_stall_time_waits_for_a_quiet_step(tmp_path) -> None:
    done = tmp_path / "quiet.txt"
    quiet = f"import time; time.sleep(2.5); open({str(done)!r}, 'w').write('done')"
    runner, stream = _runner(tmp_path, [Step("quiet", [done], [sys.executable, "-c", quiet])], stall=None)
    assert runner.run() == 0, stream.getvalue()
    assert done.read_text() == "done"


def test_a_hung_command_of_a_robustness_cell_is_killed_naming_its_log(tmp_path) -> None:
    log = tmp_path / "cell.log"
    t = time.monotonic()
    with pytest.raises(FlowflError, match=r"killed as hung; see .*cell\.log"):
        robustness._check([sys.executable, "-c", HANG, "a", "b", "c"], log, stall_s=1.5)
    assert time.monotonic() - t < 60
    alive = tmp_path / "alive.txt"
    robustness._check([sys.executable, "-c", ALIVE, str(alive), "3"], tmp_path / "alive.log", stall_s=1.5)
    assert alive.read_text() == "done"
    assert not (tmp_path / "alive.status.json").exists()  # its status file is cleared after it


def test_quiet_time_is_since_the_newest_sign_of_life(tmp_path) -> None:
    log, st = tmp_path / "a.log", tmp_path / "a.status.json"
    assert status.quiet_s([log, st], started=100.0, now=130.0) == 30.0  # neither exists yet: since the start
    log.write_text("x")
    m = log.stat().st_mtime
    assert status.quiet_s([log, st], started=m - 50, now=m + 7) == pytest.approx(7.0)
    assert status.quiet_s([log, st], started=m + 5, now=m + 7) == pytest.approx(2.0)  # a file from before the start


def test_stall_minutes() -> None:
    assert stall_s(30) == 1800.0 and stall_s(0.5) == 30.0
    assert stall_s(0) is None
    for bad in (-1.0, float("nan")):
        with pytest.raises(FlowflError, match="--stall-minutes"):
            stall_s(bad)
