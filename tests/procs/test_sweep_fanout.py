"""The sweep's runner fans steps out: real step processes, several at once, each after what it
needs; a failed step's dependents are not run; one slot keeps the plan's order.

Concurrency is shown without timing: step A waits for a file that only step B writes, so A ends
only if B ran while A was running."""

from __future__ import annotations

import io
import sys

from flowfl.experiments.executors import LocalExecutor
from flowfl.experiments.plan import Plan, Step
from flowfl.experiments.runner import Runner

#: argv: the file to write at the end, a file to wait for (or "-"), files that must exist at the start.
STEP = """
import pathlib, sys, time
out, wait, *needs = sys.argv[1:]
log = pathlib.Path(out).with_suffix(".order")
for n in needs:
    assert pathlib.Path(n).exists(), f"started before {n} was done"
t = time.monotonic()
while wait != "-" and not pathlib.Path(wait).exists():
    assert time.monotonic() - t < 60, f"{wait} never appeared: not run at the same time"
    time.sleep(0.05)
pathlib.Path(out).write_text("done")
"""


def step(tmp, name: str, wait: str = "-", needs: tuple[str, ...] = (), fail: bool = False) -> Step:
    out = tmp / f"{name}.txt"
    code = "import sys; sys.exit(4)" if fail else STEP
    return Step(name, [out], [sys.executable, "-c", code, str(out), str(tmp / f"{wait}.txt") if wait != "-" else "-",
                              *(str(tmp / f"{n}.txt") for n in needs)], needs)


def run(tmp, steps: list[Step], slots: int) -> tuple[int, str, Runner]:
    plan = Plan(out=tmp / "cells", datasets=tmp / "datasets", settings=((0.2, 20),), models=("paper",))
    stream = io.StringIO()
    runner = Runner(plan, stream=stream, poll_s=0.1, executor=LocalExecutor(slots))
    runner.steps = lambda: steps  # type: ignore[method-assign]
    return runner.run(), stream.getvalue(), runner


def test_independent_steps_run_at_once_and_a_step_waits_for_what_it_needs(tmp_path) -> None:
    # a ends only once d ran, and d can start only when b has freed a slot: a ran beside b, then beside d.
    steps = [step(tmp_path, "a", wait="d"), step(tmp_path, "b"), step(tmp_path, "c", needs=("a", "b")),
             step(tmp_path, "d")]
    code, out, runner = run(tmp_path, steps, slots=2)
    assert code == 0, out
    assert "4 steps run, 0 already done, 0 failed" in out
    assert all((tmp_path / f"{n}.txt").read_text() == "done" for n in "abcd")
    starts = [line.split("] ")[1].split()[0] for line in out.splitlines() if line.startswith("sweep [") and "(elapsed" in line]
    assert starts == ["a", "b", "d", "c"], out  # c, before d in the plan, waited for a
    again, out2, _ = run(tmp_path, steps, slots=2)
    assert again == 0 and "0 steps run, 4 already done" in out2


def test_one_slot_runs_the_plan_in_order(tmp_path) -> None:
    steps = [step(tmp_path, "a"), step(tmp_path, "b", needs=("a",)), step(tmp_path, "c"), step(tmp_path, "d", needs=("c",))]
    code, out, _ = run(tmp_path, steps, slots=1)
    assert code == 0, out
    starts = [line.split("] ")[1].split()[0] for line in out.splitlines() if line.startswith("sweep [") and "(elapsed" in line]
    assert starts == ["a", "b", "c", "d"]


def test_a_failed_step_blocks_what_needs_it_and_nothing_else(tmp_path) -> None:
    steps = [step(tmp_path, "a", fail=True), step(tmp_path, "b", needs=("a",)), step(tmp_path, "c"),
             step(tmp_path, "e", needs=("b",))]
    code, out, runner = run(tmp_path, steps, slots=2)
    assert code == 1
    assert (tmp_path / "c.txt").exists() and not (tmp_path / "b.txt").exists() and not (tmp_path / "e.txt").exists()
    assert "sweep: FAILED a: " in out
    assert "failed: b: not run: a failed" in out and "failed: e: not run: b failed" in out, out
    assert "2 steps run, 0 already done, 3 failed" in out, out
