"""End to end: real router, world and robot processes over Zenoh on loopback."""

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
from flowfl.procs.pids import pid_alive
from flowfl.wire import codec, keys
from tests.helpers import ROOT, flowfl, free_port, open_bus

RANGE = 2.0


def cfg_text(name: str, robots: int, steps: int, seed: int = 3, extra: str = "", behavior: str = "avoidance") -> str:
    return f"""
[run]
name = "{name}"
behavior = "{behavior}"
robots = {robots}
steps = {steps}
seed = {seed}

[radio]
beacon_period = 1
{extra}
"""


def brute_pairs(xy: np.ndarray, live=None) -> set[tuple[int, int]]:
    k = len(xy)
    return {
        (i, j) for i in range(k) for j in range(k)
        if i != j and np.hypot(*(xy[i] - xy[j])) <= RANGE and (live is None or (i in live and j in live))
    }


def to_frame(pose: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Arena-frame points `xy` expressed in the frame `pose` (x, y, theta)."""
    d = xy - pose[:2]
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def test_run_directory_contract(run_factory):
    run = run_factory(cfg_text("contract", 5, 400), "contract")
    run.check()
    out = run.out
    cfg = rundir.read_run_toml(out / rundir.RUN_TOML)
    assert cfg["run"]["robots"] == 5 and cfg["run"]["steps"] == 400

    steps, poses = rundir.read_poses(out / rundir.POSES)
    assert poses.shape == (400, 5, 3)
    assert list(steps) == list(range(400))

    # The comm graph is exactly the set of pairs within 2 m in the ground truth, at every step.
    graph = rundir.read_comm_graph(out / rundir.COMM_GRAPH)
    in_range_somewhere = 0
    for t in range(400):
        got = {tuple(p) for p in graph.get(t, np.empty((0, 2), int)).tolist()}
        assert got == brute_pairs(poses[t, :, :2]), f"step {t}"
        in_range_somewhere += len(got)
    assert in_range_somewhere > 0

    # Samples: 100 contiguous steps of one neighbour, which was in range all along, in the
    # observer's frame at the sample's start (up to the sensing noise, sd 0.01 m).
    samples = rundir.read_trajectories(out / rundir.TRAJECTORIES)
    assert samples, "a 400-step run of 5 robots in 4 m x 4 m records samples"
    text = (out / rundir.TRAJECTORIES).read_text()
    assert text.count("\n\n") == len(samples)
    for s in samples:
        assert s.xy.shape == (100, 2) and s.observer != s.neighbour
        ts = range(s.start, s.start + 100)
        assert all((s.observer, s.neighbour) in {tuple(p) for p in graph[t].tolist()} for t in ts)
        truth = to_frame(poses[s.start, s.observer], poses[s.start:s.start + 100, s.neighbour, :2])
        err = np.abs(s.xy - truth)
        assert err.max() < 0.06, f"sample {s.observer}->{s.neighbour}@{s.start}: max error {err.max():.3f} m"
        assert 0.003 < err.std() < 0.02  # the noise is really there, and is about 0.01 m
    first_row = text.splitlines()[0].split()
    assert len(first_row) == 6 and first_row[5] == "0"

    # `flowfl dataset stats` reads the same run.
    res = subprocess.run(flowfl("dataset", "stats", str(out)), capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert res.returncode == 0, res.stderr
    row = [line for line in res.stdout.splitlines() if line.startswith("avoidance")][0].split()
    assert int(row[1]) == 5 and int(row[2]) == len(samples)

    world = json.loads((out / "world.json").read_text())
    assert world["steps"] == 400 and world["samples"] == len(samples) and world["dropped"] == {}

    # A normal end is quiet: no robot takes the end of the run for the loss of its world.
    for rid in range(5):
        text = (out / "logs" / f"robot-{rid}.log").read_text()
        assert "the world is gone" not in text, f"robot {rid}:\n{text}"


def test_lockstep_runs_with_the_same_seed_are_identical(run_factory):
    text = cfg_text("det", 4, 300, seed=11)
    a, b = run_factory(text, "a"), run_factory(text, "b")
    a.check()
    b.check()
    c = run_factory(cfg_text("det", 4, 300, seed=12), "c")
    c.check()
    for name in (rundir.TRAJECTORIES, rundir.POSES, rundir.COMM_GRAPH):
        assert (a.out / name).read_bytes() == (b.out / name).read_bytes(), name
    assert (a.out / rundir.TRAJECTORIES).stat().st_size > 0
    assert (a.out / rundir.POSES).read_bytes() != (c.out / rundir.POSES).read_bytes()


class Tap:
    """A passive Zenoh client that records every view the world sends (who got which packets)."""

    def __init__(self, endpoint: str, run: str) -> None:
        self.views: dict[tuple[int, int], list[int]] = {}
        self.lock = threading.Lock()
        self.bus = open_bus(endpoint)  # the run has no access control: a tap is what the ACL forbids
        self.bus.subscribe(keys.all_down(run), self.on_view)

    def on_view(self, key: str, payload: bytes) -> None:
        try:
            v = codec.decode_view(payload)
        except MessageError:
            return
        with self.lock:
            self.views[(v.step, v.robot)] = [p.sender for p in v.inbox]

    def close(self) -> None:
        self.bus.close()


def test_radio_reaches_exactly_the_robots_in_range(run_factory, tmp_path):
    # Three robots together in the middle of a 20 m arena, one alone in a corner, 9 m away.
    placement = "[[0.0, 0.0, 0.0], [0.6, 0.0, 1.5], [0.0, 0.7, 3.0], [8.0, 8.0, 0.0]]"
    text = cfg_text("radio", 4, 300, extra=f"\n[arena]\nsize = 20.0\nboxes = 0\ncylinders = 0\nplacement = {placement}\n")
    port = free_port()
    run = run_factory(text, "radio", "--listen", f"tcp/127.0.0.1:{port}", "--set", "zenoh.auth=false")
    tap = Tap(f"tcp/127.0.0.1:{port}", "radio")
    try:
        run.check()
    finally:
        tap.close()
    lonely = json.loads((run.out / "agents" / "robot-3.json").read_text())
    assert lonely["views"] == 300
    assert lonely["packets_in"] == 0 and lonely["heard_from"] == {}
    for rid in (0, 1, 2):
        heard = json.loads((run.out / "agents" / f"robot-{rid}.json").read_text())["heard_from"]
        assert set(map(int, heard)) == {0, 1, 2} - {rid}
    # Every packet a robot got at step t was broadcast at t-1 by a robot in range at t-1.
    graph = rundir.read_comm_graph(run.out / rundir.COMM_GRAPH)
    checked = 0
    for (step, robot), senders in tap.views.items():
        pairs = {tuple(p) for p in graph.get(step - 1, np.empty((0, 2), int)).tolist()}
        for s in senders:
            assert (s, robot) in pairs, f"robot {robot} got a packet of {s} at step {step} out of range"
            checked += 1
        if robot == 3:
            assert senders == []
    assert checked > 500


def wait_for_step(endpoint: str, run: str, step: int, timeout: float = 90, run_dir=None) -> int:
    """Block until the world's status says it reached `step`; return the step seen (as the run's
    observer when `run_dir` has credentials)."""
    seen = []
    t_end = time.monotonic() + timeout
    bus = open_bus(endpoint, run_dir, "observer", timeout)
    try:
        bus.subscribe(keys.world_status(run), lambda _k, b: seen.append(codec.decode_status(b)["step"]))
        while not seen or seen[-1] < step:
            assert time.monotonic() < t_end, f"the world did not reach step {step}"
            time.sleep(0.05)
    finally:
        bus.close()
    return seen[-1]


def test_sigkill_of_a_robot_does_not_stop_the_world(run_factory):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    run = run_factory(cfg_text("kill", 4, 1500, extra="[clock]\ndeadline_s = 2.0\n"), "kill", "--listen", ep)
    info = run.processes(timeout=60)
    assert info.get("robots"), "the launcher writes the robots' pids"
    victim = int(info["robots"]["2"])
    # Wait until the world is stepping, then kill robot 2 hard.
    wait_for_step(ep, "kill", 200, run_dir=run.out)
    os.kill(victim, signal.SIGKILL)
    run.check()
    world = json.loads((run.out / "world.json").read_text())
    assert world["steps"] == 1500
    downs = [e for e in world["membership"] if e[2] == "down"]
    assert [e[1] for e in downs] == [2]
    t_dead = downs[0][0]
    assert 0 < t_dead < 1400
    _, poses = rundir.read_poses(run.out / rundir.POSES)
    after = poses[t_dead + 5:, 2]
    assert np.allclose(after, after[0], atol=1e-3), "a dead robot stops moving"
    for rid in (0, 1, 3):
        assert np.abs(poses[-1, rid, :2] - poses[t_dead, rid, :2]).sum() > 0.05, f"robot {rid} kept moving"
    graph = rundir.read_comm_graph(run.out / rundir.COMM_GRAPH)
    assert all(2 not in g for t, g in graph.items() if t > t_dead)


def test_garbage_on_every_key_is_dropped_and_counted(run_factory):
    # Without access control anyone may put anywhere; with it, only robot 1 on its up and the world
    # on downs and status (tests/test_access_e2e.py): the decoders must hold either way.
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    run = run_factory(cfg_text("garbage", 3, 1000), "garbage", "--listen", ep, "--set", "zenoh.auth=false")
    wait_for_step(ep, "garbage", 20)
    bus = open_bus(ep)
    try:
        from flowfl.wire.messages import Command

        # A well-formed command from a robot id the run does not have, on that robot's key.
        bus.put(keys.up("garbage", 99), codec.encode_command(Command(step=1, robot=99)))
        junk = [b"", b"\xc1\xc1", b"\x93\x01\x02\x03", codec.encode_beacon(1, 1), codec.encode_status({"a": 1})]
        for _ in range(3):
            for j in junk:
                bus.put(keys.up("garbage", 1), j)
                bus.put(keys.down("garbage", 1), j)
                bus.put(keys.world_status("garbage"), j)
            time.sleep(0.2)
    finally:
        bus.close()
    run.check()
    world = json.loads((run.out / "world.json").read_text())
    robot = json.loads((run.out / "agents" / "robot-1.json").read_text())
    assert world["steps"] == 1000
    assert world["dropped"].get("malformed command", 0) >= 10
    assert world["dropped"].get("robot id out of range", 0) == 1
    assert robot["dropped"].get("malformed view", 0) >= 10
    assert robot["views"] == 1000


def test_a_robot_joins_from_elsewhere_with_connect(run_factory, tmp_path):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    run = run_factory(cfg_text("remote", 3, 400), "remote", "--listen", ep, "--agents", "0-1")
    run.processes(timeout=60)
    remote = subprocess.Popen(flowfl("agent", "--connect", ep, "--id", "2", "--out", str(tmp_path / "remote"),
                                     "--credentials", str(run.out / "credentials" / "robot-2.json")),
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        run.check()
        out, _ = remote.communicate(timeout=60)
    finally:
        if remote.poll() is None:
            remote.kill()
    assert remote.returncode == 0, out
    summary = json.loads((tmp_path / "remote" / "agents" / "robot-2.json").read_text())
    assert summary["views"] == 400
    world = json.loads((run.out / "world.json").read_text())
    assert world["live_at_end"] == [0, 1, 2] and world["missed_answers"] == 0


def test_agent_without_router_fails_fast_with_a_clear_message():
    port = free_port()
    t0 = time.monotonic()
    res = subprocess.run(flowfl("agent", "--connect", f"tcp/127.0.0.1:{port}", "--id", "0"),
                         capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert res.returncode != 0
    assert time.monotonic() - t0 < 15
    assert f"tcp/127.0.0.1:{port}" in res.stderr and "router" in res.stderr


def test_bad_config_is_one_line_naming_the_field(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[radio]\nloss = 2.0\n")
    res = subprocess.run(flowfl("up", str(bad), "--out", str(tmp_path / "o")), capture_output=True,
                         text=True, cwd=ROOT, timeout=60)
    assert res.returncode == 2
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "[radio] loss" in lines[0] and str(bad) in lines[0]


def test_realtime_mode_runs_at_a_speed_factor(run_factory):
    run = run_factory(cfg_text("rt", 3, 200, extra="[clock]\nmode = \"realtime\"\nspeed = 20.0\n"), "rt")
    run.check()
    world = json.loads((run.out / "world.json").read_text())
    assert world["steps"] == 200
    steps, poses = rundir.read_poses(run.out / rundir.POSES)
    assert poses.shape == (200, 3, 3)
    graph = rundir.read_comm_graph(run.out / rundir.COMM_GRAPH)
    for t in range(200):
        got = {tuple(p) for p in graph.get(t, np.empty((0, 2), int)).tolist()}
        assert got == brute_pairs(poses[t, :, :2])
    moved = np.abs(poses[-1, :, :2] - poses[0, :, :2]).sum()
    assert moved > 0.05, "robots drive in realtime mode too"


def test_ctrl_c_stops_every_process_and_keeps_the_files(run_factory):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    run = run_factory(cfg_text("stop", 3, 20000), "stop", "--listen", ep)
    wait_for_step(ep, "stop", 100, run_dir=run.out)
    info = run.processes()
    os.kill(run.proc.pid, signal.SIGINT)
    code = run.wait(60)
    assert code == 130, run.output()
    pids = [info["router"], info["world"], info["template"], *info["robots"].values()]
    t_end = time.monotonic() + 10
    while time.monotonic() < t_end and any(pid_alive(int(p)) for p in pids):
        time.sleep(0.1)
    assert not [p for p in pids if pid_alive(int(p))], "every process of the run has exited"
    world = json.loads((run.out / "world.json").read_text())
    assert 100 <= world["steps"] < 20000
    steps, _ = rundir.read_poses(run.out / rundir.POSES)
    assert len(steps) == world["steps"]
    for rid in range(3):
        assert (run.out / "agents" / f"robot-{rid}.json").exists()



class BeaconTap(Tap):
    """Records, per delivered beacon, (receiver step, sender, step it was broadcast)."""

    def __init__(self, endpoint: str, run: str) -> None:
        self.beacons: list[tuple[int, int, int, int]] = []
        super().__init__(endpoint, run)

    def on_view(self, key: str, payload: bytes) -> None:
        try:
            v = codec.decode_view(payload)
        except MessageError:
            return
        with self.lock:
            for p in v.inbox:
                sender, sent = codec.decode_beacon(p.payload)
                self.beacons.append((v.step, v.robot, sender, sent))


def test_radio_loss_and_delay_are_applied_by_the_world(run_factory):
    placement = "[[0.0, 0.0, 0.0], [0.5, 0.0, 1.5], [0.0, 0.5, 3.0]]"
    extra = ("loss = 0.5\ndelay_steps = 3\n"
             f"\n[arena]\nsize = 20.0\nboxes = 0\ncylinders = 0\nplacement = {placement}\n")
    port = free_port()
    run = run_factory(cfg_text("lossy", 3, 400, extra=extra), "lossy", "--listen", f"tcp/127.0.0.1:{port}",
                      "--set", "zenoh.auth=false")  # the tap reads every down
    tap = BeaconTap(f"tcp/127.0.0.1:{port}", "lossy")
    try:
        run.check()
    finally:
        tap.close()
    radio = json.loads((run.out / "world.json").read_text())["radio"]["total"]
    assert radio["sent"] > 1000
    assert 0.4 < radio["lost"] / radio["sent"] < 0.6, radio
    assert tap.beacons
    for step, receiver, sender, sent in tap.beacons:
        assert step == sent + 1 + 3, f"beacon of {sender} sent at {sent} reached {receiver} at {step}"
        assert sender != receiver


def test_a_run_tells_the_sweep_that_started_it_its_step(run_factory, tmp_path, monkeypatch):
    """`flowfl up` run as a sweep's step (a recording) writes its step to the status file the
    sweep gave it, even with --no-progress: the sweep's line shows it, and its stall watch tells a
    long recording from a hung one."""
    from flowfl.experiments import status

    path = tmp_path / "record.status.json"
    monkeypatch.setenv(status.STATUS_ENV, str(path))
    run = run_factory(cfg_text("told", 4, 300), "told")
    run.check()
    st = status.read(path)
    assert st is not None, "no status written"
    assert (st.kind, st.done, st.total, st.final, st.rounds) == ("run", 300, 300, True, None)
