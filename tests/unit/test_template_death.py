"""The launcher notices a robot template that exits before forking its robots."""

from __future__ import annotations

import threading
from pathlib import Path
from types import SimpleNamespace

from flowfl.procs.launch import Launch


class _Tpl:
    def __init__(self, lines: list[str], code: int) -> None:
        self.stdout = iter(lines)
        self.code = code

    def wait(self) -> int:
        return self.code


def _launch(agents: list[int]) -> SimpleNamespace:
    return SimpleNamespace(agents=agents, robot_pids={}, robot_exits={}, _exited_at={}, done=[], _t0=0.0, step=0,
                           _spawned=threading.Event(), _stopping=False, template_died=False, logs=Path("logs"),
                           cfg=SimpleNamespace(run=SimpleNamespace(steps=100)), write_processes=lambda: None,
                           _record=lambda *a, **k: None)


def test_a_template_that_dies_before_forking_every_robot_stops_the_run(caplog) -> None:
    fake = _launch([0, 1, 2])
    Launch._read_template(fake, _Tpl(["pid 0 100\n"], 1))
    assert fake.template_died and fake._spawned.is_set()
    assert "before forking robot(s) 1, 2" in caplog.text and "template.log" in caplog.text


def test_a_template_that_forked_every_robot_or_was_stopped_is_not_a_failure() -> None:
    done = _launch([0, 1])
    Launch._read_template(done, _Tpl(["pid 0 100\n", "pid 1 101\n"], 0))
    assert not done.template_died
    stopped = _launch([0, 1])
    stopped._stopping = True
    Launch._read_template(stopped, _Tpl([], -15))
    assert not stopped.template_died
