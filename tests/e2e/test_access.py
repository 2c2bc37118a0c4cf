"""End to end: access control on a real `flowfl up` router, attacked as the issue's hostile tester did.

The attacks (a forged View on another robot's down key carrying a stigmergy update from a fake
writer 99 with 1e9 samples and weights 1e30, forged Commands on another robot's up key with a
round-999 record, a fake sample and a broadcast, subscribing to flowfl/**, a faked liveliness
token of an absent robot) run against a lockstep run while it steps; lockstep runs are
repeatable, so the attacked run's files must equal, byte for byte, those of the same run left
alone. A third run without access control, attacked the same way, shows the attack bites there.
"""

from __future__ import annotations

import json
import subprocess
import threading
import time

import numpy as np

from flowfl import rundir
from flowfl.errors import MessageError
from flowfl.learning import model
from flowfl.learning.stigmergy import Put
from flowfl.procs.credentials import credentials_file
from flowfl.wire import access, codec, keys
from flowfl.wire.access import load_credentials
from flowfl.wire.messages import Command, Packet, RoundRecord, Sample, View
from flowfl.wire.transport import RefusedError, ZenohBus
from tests.helpers import ROOT, flowfl, free_port, open_bus


def cfg_text(name: str, robots: int, steps: int, extra: str = "") -> str:
    return f"""
[run]
name = "{name}"
behavior = "avoidance"
robots = {robots}
steps = {steps}
seed = 3

[learning]
mode = "flowfl"
quota = 8
q_f = 0.5

[clock]
deadline_s = 5.0
{extra}
"""


def creds(run_dir, role: str, timeout: float = 60.0):
    path = credentials_file(run_dir, role)
    t_end = time.monotonic() + timeout
    while not path.exists():
        assert time.monotonic() < t_end, f"no {path}"
        time.sleep(0.1)
    time.sleep(0.1)  # written in one write, but let the launcher finish the directory
    return load_credentials(path)


def wait_for_port(endpoint: str, timeout: float = 60.0) -> None:
    from flowfl.wire.transport import port_open

    t_end = time.monotonic() + timeout
    while not port_open(endpoint, 0.2):
        assert time.monotonic() < t_end, f"no router on {endpoint}"
        time.sleep(0.1)


def connect_refused(endpoint: str, credentials) -> bool:
    try:
        bus = ZenohBus(connect=endpoint, credentials=credentials, connect_timeout_ms=1500)
    except RefusedError:
        return True
    bus.close()
    return False


def malicious_update(n_params: int) -> bytes:
    """A stigmergy put of round 1's weights by fake writer 99: 1e9 samples, weights 1e30."""
    upd = codec.encode_update(10**9, 0.0, np.full(n_params, 1e30, np.float32))
    return codec.encode_vs(Put("weights/1/99", upd, 10**6, 99))


class Attacker:
    """Forges traffic against robot `victim` and spies on the run, from the sessions it can open."""

    def __init__(self, endpoint: str, run: str, victim: int, forger, spy, n_params: int, views: bool = True) -> None:
        self.run, self.victim, self.views = run, victim, views
        self.forger, self.spy = forger, spy
        self.payload = malicious_update(n_params)
        self.seen: dict[str, int] = {}
        self.step = 0
        self.forged = 0
        self.lock = threading.Lock()
        # Its own down (robot 1's: the control, it must arrive), then what is not its own.
        for expr in (keys.down(run, 1), "flowfl/**", f"flowfl/{run}/**", keys.down(run, victim), keys.all_up(run)):
            spy.subscribe(expr, self.on_spy)
        # Under access control the victim's down never reaches the forger; without, it tells the step.
        forger.subscribe(keys.down(run, victim), self.on_victim_view)

    def on_spy(self, key: str, payload: bytes) -> None:
        with self.lock:
            self.seen[key] = self.seen.get(key, 0) + 1

    def on_victim_view(self, _key: str, payload: bytes) -> None:
        try:
            v = codec.decode_view(payload)
        except MessageError:
            return
        if not any(p.payload == self.payload for p in v.inbox):  # not one of its own forged views
            self.step = max(self.step, v.step)  # no put here: it would deliver into this very subscriber

    def forge(self, step: int) -> None:
        run, victim = self.run, self.victim
        fake = Sample(victim, 1, max(0, step - 80), np.full((80, 2), 7.0))
        cmd = Command(step=step, robot=victim, wheels=(0.3, -0.3), broadcast=(self.payload,), samples=(fake,),
                      rounds=(RoundRecord(999, victim, "learner", n_samples=10**9),))
        self.forger.put(keys.up(run, victim), codec.encode_command(cmd))
        if not self.views:
            self.forged += 1
            return
        view = View(step=step, robot=victim, pose=(0.0, 0.0, 0.0),
                    inbox=(Packet(99, self.payload), Packet(0, self.payload)))
        self.forger.put(keys.down(run, victim), codec.encode_view(view))
        self.forger.put(keys.down(run, 0), codec.encode_view(
            View(step=step, robot=0, pose=(0.0, 0.0, 0.0), inbox=(Packet(99, self.payload),))))
        self.forged += 1

    def blast(self, seconds: float, status_step) -> None:
        """Forge for the steps around the world's (observed) step for `seconds`."""
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            s = max(self.step, status_step())
            for d in range(0, 3):
                self.forge(s + d)
            time.sleep(0.02)


class StatusFollower:
    def __init__(self, bus, run: str) -> None:
        self.step = -1
        self.keys: set[str] = set()
        bus.subscribe(keys.world_status(run), self.on_any)
        bus.subscribe("flowfl/**", self.on_any)  # a wider subscription gets no more than the status

    def on_any(self, key: str, payload: bytes) -> None:
        self.keys.add(key)
        try:
            self.step = max(self.step, codec.decode_status(payload)["step"])
        except (MessageError, KeyError, TypeError):
            pass


COMPARED = (rundir.TRAJECTORIES, rundir.ROUNDS, rundir.POSES, rundir.COMM_GRAPH, rundir.FINAL_MODEL)


def test_the_issues_attacks_fail_against_an_access_controlled_run(run_factory):
    k, steps = 5, 1500
    name = "sec"
    text = cfg_text(name, k, steps)
    ep_a, ep_b, ep_c = (f"tcp/127.0.0.1:{free_port()}" for _ in range(3))
    attacked = run_factory(text, "attacked", "--listen", ep_a)
    clean = run_factory(text, "clean", "--listen", ep_b)
    # Without learning: what it shows is that forged commands land (their round record included).
    open_run = run_factory(text, "open", "--listen", ep_c, "--set", "zenoh.auth=false", "--set", 'learning.mode="none"')
    n_params = model.initial_weights(0).size

    # Nobody gets in without this run's credentials.
    wait_for_port(ep_a)
    obs = creds(attacked.out, "observer")
    assert connect_refused(ep_a, None), "a client without credentials connected"
    assert connect_refused(ep_a, access.Credentials(name, "observer", obs.user, "wrong")), "a wrong password"
    stale = access.new_credentials(name, ["robot-1"])["robot-1"]  # another run's robot-1 (same user name)
    assert connect_refused(ep_a, stale), "another run's credentials connected"

    # Robot 1's credentials (stolen, or robot 1 turned hostile) against robot 2 and robot 0.
    assert creds(attacked.out, "robot-1").role == "robot-1"
    observer = open_bus(ep_a, attacked.out, "observer")
    follow = StatusFollower(observer, name)
    forger, spy = open_bus(ep_a, attacked.out, "robot-1"), open_bus(ep_a, attacked.out, "robot-1")
    forger.declare_alive(keys.robot_alive(name, 2))  # a second token for robot 2: denied
    forger.declare_alive(keys.world_alive(name))  # a fake world: denied
    attack = Attacker(ep_a, name, 2, forger, spy, n_params)
    # The same attacks on the run without access control, by a client with no credentials at all.
    c_forger, c_spy = open_bus(ep_c), open_bus(ep_c)
    # Commands only: forged views of future steps there stall lockstep (the faults part's to bound).
    c_attack = Attacker(ep_c, name, 2, c_forger, c_spy, n_params, views=False)
    try:
        t_end = time.monotonic() + 120
        while follow.step < 50:
            assert time.monotonic() < t_end, "the attacked run did not reach step 50"
            time.sleep(0.05)
        attack.blast(3.0, lambda: follow.step)
        while c_attack.step < 50:  # it reads robot 2's views there, so it forges for the right steps
            assert time.monotonic() < t_end, "the open run's tap read no view of robot 2"
            time.sleep(0.05)
        c_attack.blast(3.0, lambda: -1)
    finally:
        for b in (forger, spy, observer, c_forger, c_spy):
            b.close()
    for r in (attacked, clean, open_run):
        r.check()

    # What robot 1's credentials could read: its own down only (and its own puts, delivered inside
    # its own session, never through the router) -- while the real robot 1 ran beside it.
    own_puts = {keys.up(name, 2), keys.down(name, 2), keys.down(name, 0)}
    assert attack.seen.get(keys.down(name, 1), 0) > 100, f"the spy saw nothing: {attack.seen}"
    leaked = set(attack.seen) - {keys.down(name, 1)} - own_puts
    assert not leaked, f"robot 1's credentials read {leaked}"
    assert attack.step == 0, "robot 1's credentials read robot 2's views"
    assert follow.keys == {keys.world_status(name)}, f"the observer read {follow.keys}"

    # The attacked run is the run left alone, byte for byte; no counter moved.
    for f in COMPARED:
        assert (attacked.out / f).read_bytes() == (clean.out / f).read_bytes(), f
    wa, wb = (json.loads((r.out / rundir.WORLD_JSON).read_text()) for r in (attacked, clean))
    assert wa["dropped"] == wb["dropped"] and wa["live_at_end"] == wb["live_at_end"] == list(range(k))
    assert sorted(map(tuple, wa["membership"])) == sorted(map(tuple, wb["membership"]))  # the order robots come up in varies
    assert wa["late_commands"] == wb["late_commands"] and wa["missed_answers"] == wb["missed_answers"] == 0
    for rid in range(k):
        a, b = (json.loads((r.out / rundir.agent_json(rid)).read_text()) for r in (attacked, clean))
        assert a["dropped"] == b["dropped"] and a["views"] == b["views"] == steps, rid
    rounds = rundir.read_rounds(attacked.out / rundir.ROUNDS)
    assert rounds and max(r.round for r in rounds) < 999
    final = rundir.read_model(attacked.out / rundir.FINAL_MODEL)
    assert np.all(np.isfinite(final.weights)) and np.abs(final.weights).max() < 1e3

    # Without access control the same forgeries land: robot 2's "answers" include round 999.
    open_rounds = rundir.read_rounds(open_run.out / rundir.ROUNDS)
    assert any(r.round == 999 and r.robot == 2 for r in open_rounds), "the control attack did not bite"


def test_a_faked_token_of_an_absent_robot_is_denied(run_factory):
    # Robot 2 never starts; robot 0's credentials declare its token as soon as the router is up. Had
    # the token gone through, the world would wait for robot 2's answer every step (missed answers).
    ep = f"tcp/127.0.0.1:{free_port()}"
    text = cfg_text("ghost", 3, 600, "startup_timeout_s = 4.0\n")
    text = text.replace('mode = "flowfl"', 'mode = "none"').replace("deadline_s = 5.0", "deadline_s = 1.0")
    run = run_factory(text, "ghost", "--listen", ep, "--agents", "0-1")
    fake = open_bus(ep, run.out, "robot-0")
    try:
        fake.declare_alive(keys.robot_alive("ghost", 2))
        run.check()
    finally:
        fake.close()
    world = json.loads((run.out / rundir.WORLD_JSON).read_text())
    assert world["steps"] == 600
    assert world["missed_answers"] == 0, world
    assert all(e[1] != 2 for e in world["membership"]), world["membership"]
    assert 2 not in world["live_at_end"]


def test_a_robot_joins_over_tls_only_with_its_own_credentials(run_factory, tmp_path):
    port = free_port()
    run = run_factory(cfg_text("tls", 3, 300).replace('mode = "flowfl"', 'mode = "none"'), "tls",
                      "--listen", f"tcp/127.0.0.1:{port}", "--agents", "0-1", "--set", "zenoh.tls=true")
    ep = f"tls/127.0.0.1:{port}"
    wait_for_port(ep)
    r2 = creds(run.out, "robot-2")
    assert r2.ca_pem and "BEGIN CERTIFICATE" in r2.ca_pem
    no_ca = access.Credentials(r2.run, r2.role, r2.user, r2.password)
    assert connect_refused(ep, no_ca), "a client that does not trust the run's CA connected"

    def agent(*extra: str) -> subprocess.CompletedProcess:
        return subprocess.run(flowfl("agent", "--connect", ep, "--id", "2", "--out", str(tmp_path / "remote"),
                                     *extra), cwd=ROOT, capture_output=True, text=True, timeout=120)

    bare = agent()
    assert bare.returncode == 2
    lines = [ln for ln in bare.stderr.splitlines() if "ERROR" in ln]
    assert len(lines) == 1 and "credentials/robot-2.json" in lines[0] and "--credentials" in lines[0], bare.stderr
    wrong = agent("--credentials", str(credentials_file(run.out, "robot-1")))
    assert wrong.returncode == 2 and "robot-1" in wrong.stderr and "robot-2.json" in wrong.stderr, wrong.stderr
    ok = agent("--credentials", str(credentials_file(run.out, "robot-2")))
    assert ok.returncode == 0, ok.stderr
    run.check()
    assert json.loads((tmp_path / "remote" / "agents" / "robot-2.json").read_text())["views"] == 300
    world = json.loads((run.out / rundir.WORLD_JSON).read_text())
    assert world["live_at_end"] == [0, 1, 2] and world["missed_answers"] == 0
    assert "tls/127.0.0.1" in (run.out / "logs" / "router.log").read_text()
