"""End to end: lockstep under faults, with real router, world and robot processes.

A silent robot (a faked liveliness token nobody answers for), a frozen one (SIGSTOP), a killed
and restarted one, a dead router: the world steps on, every exit is reported with its code.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time

import numpy as np

from flowfl import rundir
from flowfl.errors import MessageError
from flowfl.wire import codec, keys
from flowfl.wire.messages import Command, View
from tests.e2e.test_backbone import cfg_text, wait_for_step
from tests.helpers import ROOT, flowfl, free_port, open_bus


def connect(ep: str):
    from flowfl.wire.transport import ZenohBus

    t_end = time.monotonic() + 30
    while True:
        try:
            return ZenohBus(connect=ep)
        except Exception:
            assert time.monotonic() < t_end, "no router"
            time.sleep(0.2)


class StepWatch:
    """Follows the world's status: the newest step it reported."""

    def __init__(self, ep: str, run: str, run_dir=None) -> None:
        self.step = -1
        self.bus = open_bus(ep, run_dir, "observer", 60)  # as the run's observer (access control)
        self.bus.subscribe(keys.world_status(run), self._on)

    def _on(self, _k: str, payload: bytes) -> None:
        try:
            self.step = max(self.step, int(codec.decode_status(payload)["step"]))
        except (MessageError, KeyError, TypeError, ValueError):
            pass

    def wait(self, step: int, timeout: float = 120) -> int:
        t_end = time.monotonic() + timeout
        while self.step < step:
            assert time.monotonic() < t_end, f"the world did not reach step {step} (at {self.step})"
            time.sleep(0.05)
        return self.step

    def close(self) -> None:
        self.bus.close()


def test_a_silent_robot_is_suspended_and_taken_back_and_a_bad_step_poisons_nobody(run_factory):
    """Robot 3 is a faked liveliness token that stays silent until step ~400 (a hung robot with its
    session up), then answers: it is suspended once, after [clock] suspend_after_s, and taken back
    once; robot 1 gets a forged view of step 10^9 and answers every real view anyway."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    # Without access control: the test plays a hung robot 3 and forges a world's view to robot 1.
    run = run_factory(cfg_text("silent", 4, 1500, extra="[clock]\nsuspend_after_s = 1.0\n"), "silent",
                      "--listen", ep, "--agents", "0-2", "--set", "zenoh.auth=false")
    fake = connect(ep)
    answering = threading.Event()

    def on_view(_k: str, payload: bytes) -> None:
        try:
            v = codec.decode_view(payload)
        except MessageError:
            return
        if v.step >= 400 and not v.stop:
            answering.set()
        if answering.is_set() and not v.stop:
            fake.put(keys.up("silent", 3), codec.encode_command(Command(v.step, 3)))

    try:
        fake.subscribe(keys.down("silent", 3), on_view)
        fake.declare_alive(keys.robot_alive("silent", 3))
        wait_for_step(ep, "silent", 100)
        fake.put(keys.down("silent", 1), codec.encode_view(View(10**9, 1, (0.0, 0.0, 0.0))))
        run.check()
    finally:
        fake.close()
    world = json.loads((run.out / "world.json").read_text())
    assert world["steps"] == 1500
    f = world["faults"]
    assert f["suspensions"] == 1 and f["resumptions"] == 1, f
    (s_step, s_robot, s_what), (r_step, r_robot, r_what) = f["events"]
    assert (s_robot, s_what, r_robot, r_what) == (3, "suspended", 3, "resumed")
    # Waited for at the first step only; back as soon as its answer to a view of step >= 400
    # reaches the world. The world does not wait for a suspended robot, so how many steps that
    # answer takes depends on the machine's load (10 on a quiet one, 47 seen beside a sweep).
    assert s_step == 0 and 400 <= r_step <= 600, f
    assert 380 <= f["suspended_steps"] <= r_step + 10, f
    assert world["missed_answers"] == 1
    robot1 = json.loads((run.out / "agents" / "robot-1.json").read_text())
    assert robot1["dropped"].get("view step out of the run") == 1
    assert robot1["views"] == 1500 and robot1["last_step"] == 1499
    _, poses = rundir.read_poses(run.out / rundir.POSES)
    assert np.allclose(poses[5:400, 3], poses[5, 3], atol=1e-6), "a suspended robot stands still"


def test_a_frozen_robot_costs_little_and_rejoins_and_a_killed_one_restarts(run_factory):
    """`flowfl kill --signal STOP --for 6`: the world keeps stepping while robot 2 is frozen, and
    robot 2 answers again after SIGCONT; `flowfl kill 1 --restart-after 1`: the launcher reports
    the kill with its code, restarts robot 1, and the world counts it live again."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    run = run_factory(cfg_text("freeze", 4, 100000), "freeze", "--listen", ep)
    watch = StepWatch(ep, "freeze", run.out)
    try:
        run.processes(timeout=60)
        watch.wait(200)
        res = subprocess.run(flowfl("kill", str(run.out), "2", "--signal", "STOP", "--for", "6"),
                             capture_output=True, text=True, cwd=ROOT, timeout=60)
        assert res.returncode == 0, res.stderr
        frozen_at, t_frozen = watch.step, time.monotonic()
        time.sleep(5.0)
        during = watch.step - frozen_at
        assert during >= 50, f"the world stepped {during} steps in 5 s while robot 2 was frozen"
        res = subprocess.run(flowfl("kill", str(run.out), "1", "--restart-after", "1"),
                             capture_output=True, text=True, cwd=ROOT, timeout=60)
        assert res.returncode == 0, res.stderr
        while time.monotonic() < t_frozen + 12:
            time.sleep(0.2)
        back = watch.step
        watch.wait(back + 300)
    finally:
        watch.close()
    os.kill(run.proc.pid, signal.SIGINT)  # stop the long run here
    assert run.wait(90) == 130, run.output()
    out = run.output()
    assert "robot 1 was killed by signal 9" in out, out
    assert "robot 1 restarted as pid" in out, out
    world = json.loads((run.out / "world.json").read_text())
    events = [(r, e) for _s, r, e in world["membership"] if r in (1, 2)]
    assert events[:2] == [(1, "up"), (2, "up")] or sorted(events[:2]) == [(1, "up"), (2, "up")]
    assert (2, "down") in events and events.index((2, "down")) < len(events) - 1, events
    assert events.count((1, "up")) == 2 and events.count((2, "up")) == 2, events
    assert sorted(world["live_at_end"]) == [0, 1, 2, 3]
    faults = json.loads((run.out / "faults.json").read_text())
    kinds = [(e["event"], e["robot"]) for e in faults["events"]]
    assert ("exit", 1) in kinds and ("restarted", 1) in kinds and ("wake", 2) in kinds, kinds
    assert [e["code"] for e in faults["events"] if e["event"] == "exit" and e["robot"] == 1][0] == -9
    for rid in (1, 2):  # both answered to the end (the restarted robot wrote its own summary)
        a = json.loads((run.out / "agents" / f"robot-{rid}.json").read_text())
        assert a["last_step"] >= world["steps"] - 5, (rid, a["last_step"], world["steps"])
    log2 = (run.out / "logs" / "robot-2.log").read_text()
    assert "the world is gone" not in log2, log2


def test_faults_section_kills_restarts_freezes_and_partitions(run_factory):
    extra = """
[faults]
kill = [1]
kill_at = [150]
restart_after_s = 0.5
freeze = [3]
freeze_at = [250]
freeze_for_s = 3.0
partition_at = 50
partition_steps = 300
"""
    ep = f"tcp/127.0.0.1:{free_port()}"
    run = run_factory(cfg_text("planned", 4, 1800, extra=extra), "planned", "--listen", ep)
    run.check(300)
    faults = json.loads((run.out / "faults.json").read_text())
    assert [(p["action"], p["robot"], p["step"]) for p in faults["planned"]] == [("kill", 1, 150), ("freeze", 3, 250)]
    kinds = [(e["event"], e["robot"]) for e in faults["events"]]
    for k in (("kill", 1), ("exit", 1), ("restarted", 1), ("freeze", 3), ("wake", 3)):
        assert k in kinds, kinds
    kill = next(e for e in faults["events"] if e["event"] == "kill")
    assert 150 <= kill["step"] < 400, kill  # the launcher follows the status, every half second
    world = json.loads((run.out / "world.json").read_text())
    assert world["steps"] == 1800 and sorted(world["live_at_end"]) == [0, 1, 2, 3]
    assert world["faults"]["partition_steps"] == 300
    assert world["radio"]["total"]["blocked"] > 0
    assert "robot 1 was killed by signal 9" in run.output()


def test_a_dead_router_stops_the_run_with_its_own_exit_code(run_factory):
    ep = f"tcp/127.0.0.1:{free_port()}"
    run = run_factory(cfg_text("norouter", 3, 50000), "norouter", "--listen", ep)
    info = run.processes(timeout=60)
    wait_for_step(ep, "norouter", 150, run_dir=run.out)
    os.kill(int(info["router"]), signal.SIGKILL)
    code = run.wait(120)
    out = run.output()
    assert code == 3, out
    assert "the Zenoh router died" in out, out
    for rid in range(3):
        assert f"robot {rid} exited with code 3" in out, out
    world_log = (run.out / "logs" / "world.log").read_text()
    assert "the Zenoh router at" in world_log and "is gone" in world_log, world_log
    # The files are valid up to their last complete record.
    world = rundir.read_world(run.out / rundir.WORLD_JSON)
    steps, poses = rundir.read_poses(run.out / rundir.POSES)
    assert 150 <= world.steps < 50000 and len(steps) == world.steps
    assert list(steps) == list(range(world.steps))
    rundir.read_comm_graph(run.out / rundir.COMM_GRAPH)
    rundir.read_trajectories(run.out / rundir.TRAJECTORIES)
