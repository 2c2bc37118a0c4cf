"""The world process: physics, sensing, the radio and the clock of one run.

Each control step the world (1) computes every live robot's `View` (pose, neighbours within the
sensing range in its frame with noise, controller sensors, and the radio packets delivered to it)
and publishes it on that robot's own key; (2) collects every live robot's `Command` (lockstep:
until all answered or the deadline; realtime: until the next tick); (3) hands each broadcast to
the radio, which delivers it to exactly the robots in communication range at this step, one hop
per step; (4) writes ground truth, the communication graph and the robots' samples; (5) steps
the physics. Robots are noticed dead through their liveliness tokens; a dead robot stops.

Lockstep under faults: the only clock is the world's step. A live robot that has not answered
its view within `[clock] suspend_after_s` wall seconds is suspended from the step barrier
(logged once, counted): the world no longer waits for it, its body stops, and it keeps getting
its views; the first answer to a current view takes it back. So no robot, alive or dead, silent
or hung, holds the others for longer than that. A world whose Zenoh session has had no router
for `[clock] router_lost_s` stops and exits with code 3 (`ExitCode.ROUTER_LOST`).

What a step computes (physics, pairs, views, radio, membership, suspensions) is the pure
`world.step.StepCore`; `World` is its Zenoh node: it collects the commands, publishes the views,
and writes the run's files on writer threads.
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import signal
import threading
import time
from pathlib import Path

import numpy as np

from flowfl import rundir
from flowfl.config import Config
from flowfl.errors import ExitCode, FlowflError, MessageError, RunDirError
from flowfl.log import Drops
from flowfl.wire import codec, keys
from flowfl.wire.messages import Command, Frame
from flowfl.wire.transport import Bus
from world import faults
from world.server_relay import SERVER, ServerRelay
from world.step import Links, StepCore

log = logging.getLogger("flowfl.world")

#: Lockstep: re-send a robot's view if it has not answered after this long (a subscription
#: that was still propagating through the router when the view was first sent).
RESEND_AFTER_S = 0.5
STATUS_PERIOD_S = 0.5
#: Steps between two copies of the arena in the viewer frames (lights and food move; a viewer
#: feed that starts late still gets the arena).
FRAME_GEOMETRY_EVERY = 10


class RouterLost(FlowflError):
    """The Zenoh session has had no router for longer than `[clock] router_lost_s`."""


class RouterCheck:
    """Tells when a session has been without a router for longer than `limit_s` (time injected)."""

    def __init__(self, connected, limit_s: float, clock) -> None:
        self.connected = connected
        self.limit_s = limit_s
        self.clock = clock
        self.since: float | None = None

    def lost(self) -> bool:
        """True once the session has had no router for `limit_s`; False while it has one."""
        if self.connected():
            self.since = None
            return False
        now = self.clock()
        if self.since is None:
            self.since = now
            log.warning("the Zenoh router is unreachable: waiting up to %.1f s for it", self.limit_s)
        return now - self.since >= self.limit_s


class Background:
    """Runs a writer's `write` on a thread of its own: formatting thousands of trajectory rows
    per step would otherwise sit on the lockstep path while the world could wait for robots.

    A write that fails (a full disk) stops the thread; the error is raised again on the world's own
    thread at its next `write`, `flush` or exit, so the run stops instead of dropping rows unseen."""

    def __init__(self, writer) -> None:
        self.writer = writer
        self.error: Exception | None = None
        self._q: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._run, name=f"writer-{writer.path.name}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            while (item := self._q.get()) is not None:
                if item is FLUSH:
                    self.writer.flush()
                else:
                    self.writer.write(item)
        except Exception as exc:  # noqa: BLE001 - handed to the world's thread, which stops the run
            self.error = exc

    def _raise(self) -> None:
        if self.error is not None:
            raise self.error

    def write(self, item) -> None:
        self._raise()
        self._q.put(item)

    def flush(self) -> None:
        self._raise()
        self._q.put(FLUSH)

    def __enter__(self) -> Background:
        return self

    def __exit__(self, *exc) -> None:
        self._q.put(None)
        self._thread.join()
        try:
            self.writer.close()
        finally:
            self._raise()


FLUSH = object()


class _NoWriter:
    """Stands for a file the run does not write (context.bin without `[run] record_context`)."""

    def write(self, *item) -> None:
        pass

    def flush(self) -> None:
        pass

    def __enter__(self) -> _NoWriter:
        return self

    def __exit__(self, *exc) -> None:
        pass


class StepTimes:
    """Wall and CPU time of the world's step loop by phase (`lap` closes the phase begun last)."""

    def __init__(self, wall=time.perf_counter, cpu=time.thread_time) -> None:
        self._wall, self._cpu = wall, cpu
        self.totals: dict[str, list[float]] = {}
        self._w = self._c = 0.0

    def start(self) -> None:
        self._w, self._c = self._wall(), self._cpu()

    def lap(self, phase: str) -> None:
        w, c = self._wall(), self._cpu()
        tot = self.totals.setdefault(phase, [0.0, 0.0])
        tot[0] += w - self._w
        tot[1] += c - self._c
        self._w, self._c = w, c

    def as_dict(self) -> dict[str, dict[str, float]]:
        return {phase: {"wall": round(w, 6), "cpu": round(c, 6)} for phase, (w, c) in self.totals.items()}


class World:
    """One run's world, driven step by step; the process shell in `main` owns the I/O."""

    def __init__(self, cfg: Config, bus: Bus, out: Path, stop: threading.Event, clock=time.monotonic) -> None:
        self.cfg = cfg
        self.bus = bus
        self.out = out
        self.stop = stop
        self.clock = clock
        r = cfg.run
        self.k = r.robots
        self.run = r.name
        self.drops = Drops(log)
        self.times = StepTimes()
        self.core = StepCore(cfg, self.drops)
        self.sim, self.radio = self.core.sim, self.core.radio
        self.members, self.susp = self.core.members, self.core.susp
        self.wheels, self.applied, self.states = self.core.wheels, self.core.applied, self.core.states
        self.fault_steps = {e.step for e in faults.schedule(cfg.faults, r.robots, r.steps, r.seed)}
        self.router = RouterCheck(getattr(bus, "connected", lambda: True), cfg.clock.router_lost_s, clock)
        self.inq: queue.SimpleQueue = queue.SimpleQueue()  # C: no Python-level lock per wait
        self.step = 0
        self.steps_done = 0
        self.samples_written = 0
        self.rounds_seen = 0  # highest learning round any robot reported complete
        self.late_commands = 0
        self.showing = cfg.viewer.mode != "none" and bool(cfg.viewer.grpc_url)  # frames for the viewer feed
        self._frame_rounds: list = []  # round records not yet sent to the viewer feed
        self.missed = 0  # robot-steps that passed without the robot's answer (lockstep)
        self.t_start = 0.0
        self.relay = (ServerRelay(self.run, self.k, cfg.learning.server_latency_steps, self.drops)
                      if cfg.learning.mode == "fl" else None)

    # ---------------------------------------------------------------- transport glue

    def _on_up(self, key: str, payload: bytes) -> None:
        self.inq.put(("up", key, payload))

    def _on_alive(self, key: str, alive: bool) -> None:
        self.inq.put(("alive", key, alive))

    def connect(self) -> None:
        b, run = self.bus, self.run
        b.subscribe(keys.all_up(run), self._on_up)
        b.watch_alive(keys.all_robot_alive(run), self._on_alive)
        if self.relay is not None:
            self.relay.connect(b, self.inq.put)
        toml = rundir.dumps_toml(self.cfg.to_dict()).encode()
        b.serve(keys.config(run), lambda _key: toml)
        self.pubs = [b.publisher(keys.down(run, i)) for i in range(self.k)]
        self.status_pub = b.publisher(keys.world_status(run))
        self.frame_pub = b.publisher(keys.world_frame(run), drop=True)
        b.declare_alive(keys.world_alive(run))

    # ---------------------------------------------------------------- inputs

    def _handle(self, item, pending: set[int], commands: dict[int, list[Command]]) -> None:
        kind, key, value = item
        if self.relay is not None and kind.startswith("server"):
            if self.relay.handle(kind, value, self.step):
                pending.discard(SERVER)
            return
        try:
            rid = keys.robot_of(key)
        except ValueError:
            self.drops.drop("bad key", key)
            return
        if not 0 <= rid < self.k:
            self.drops.drop("robot id out of range", key)
            return
        if kind == "alive":
            self.members.update(rid, value, self.step)
            self.susp.forget(rid)  # gone, or a new process: either way not waited for as a suspect
            if not value:
                pending.discard(rid)
            return
        try:
            cmd = codec.decode_command(value)
        except MessageError as exc:
            self.drops.drop("malformed command", f"{key}: {exc}")
            return
        if cmd.robot != rid:
            self.drops.drop("command robot id does not match its key", key)
            return
        if cmd.step > self.step:
            self.drops.drop("command for a future step", f"{key}: step {cmd.step} > {self.step}")
            return
        queued = commands.setdefault(rid, [])
        if cmd.step <= self.applied.get(rid, -1) or any(c.step == cmd.step for c in queued):
            return  # a re-sent answer already taken: each command is applied exactly once
        if cmd.step < self.step:
            self.late_commands += 1  # applied now (its samples and records are kept), but not an answer
        else:
            pending.discard(rid)
            self.susp.resume(rid, self.step)
        queued.append(cmd)

    def wait_for_robots(self) -> None:
        """Start when all K robots (and the FL server) are up, or at the startup timeout with those that are."""
        t_end = self.clock() + self.cfg.clock.startup_timeout_s
        last_log = 0.0
        while not self.stop.is_set() and (len(self.members.live) < self.k
                                          or (self.relay is not None and not self.relay.live)):
            now = self.clock()
            if now >= t_end:
                if self.relay is not None and not self.relay.live:
                    log.warning("startup timeout: the FL server is not up; robots get no downlink")
                log.warning("startup timeout: starting with %d of %d robots (missing: %s)",
                            len(self.members.live), self.k,
                            sorted(set(range(self.k)) - self.members.live))
                break
            if now - last_log > 5:
                log.info("waiting for robots: %d of %d up", len(self.members.live), self.k)
                last_log = now
            self._publish_status(now)
            try:
                item = self.inq.get(timeout=0.1)
            except queue.Empty:
                continue
            self._handle(item, set(), {})
            if self.router.lost():
                raise RouterLost(f"no Zenoh router for {self.cfg.clock.router_lost_s:.1f} s while waiting for robots")
        log.info("%d of %d robots up", len(self.members.live), self.k)

    # ---------------------------------------------------------------- one step

    def _views(self, step: int, links: Links, stop: bool = False) -> dict[int, bytes]:
        down = self.relay.downlinks(step, self.members.live) if self.relay is not None and not stop else {}
        return self.core.views(step, links, down, stop)

    def _collect(self, views: dict[int, bytes], tick_end: float | None) -> dict[int, list[Command]]:
        """Gather this step's commands: lockstep until all live answered, realtime until the tick."""
        commands: dict[int, list[Command]] = {}
        pending = set(views) - self.susp.suspended  # a suspended robot gets its view, is not waited for
        lockstep = tick_end is None
        now = self.clock()
        robots_by = now + self.cfg.clock.suspend_after_s if lockstep else tick_end
        deadline = max(robots_by, now + self.cfg.clock.deadline_s) if lockstep and SERVER in pending else robots_by
        resend = now + RESEND_AFTER_S
        while not self.stop.is_set():
            if lockstep and not pending:
                break
            now = self.clock()
            if lockstep and now >= robots_by and pending - {SERVER}:
                late = (pending - {SERVER}) & self.members.live
                self.missed += len(late)
                self.susp.suspend(late, self.step, self.cfg.clock.suspend_after_s)
                pending &= {SERVER}
                continue
            if now >= deadline:
                break
            if lockstep and now >= resend:
                for i in sorted(pending):
                    if i == SERVER:
                        self.relay.resend()
                    else:
                        self.pubs[i].put(views[i])
                resend = now + RESEND_AFTER_S
            try:
                wake = min(deadline, resend, robots_by if pending - {SERVER} else deadline) if lockstep else deadline
                item = self.inq.get(timeout=max(0.0, wake - now))
            except queue.Empty:
                continue
            self._handle(item, pending, commands)
        # Whatever else already arrived (late answers, token changes) is handled now, not lost.
        while True:
            try:
                self._handle(self.inq.get_nowait(), pending, commands)
            except queue.Empty:
                break
        if lockstep and SERVER in pending and self.relay is not None and self.relay.live:
            self.relay.missed += 1
            log.warning("step %d: no answer from the FL server within %.1f s: stepping without it",
                        self.step, self.cfg.clock.deadline_s)
        return commands

    def _apply(self, step: int, commands: dict[int, list[Command]], links: Links, traj, rounds) -> None:
        done = self.core.apply(step, commands, links, self.relay)
        for sample in done.samples:
            for w in traj:  # trajectories.dat and context.bin
                w.write(sample)
        self.samples_written += len(done.samples)
        for r in done.rounds:
            rounds.write(r)
            self.rounds_seen = max(self.rounds_seen, r.round)
        if self.showing:
            self._frame_rounds.extend(done.rounds)

    def _publish_frame(self, step: int, poses: np.ndarray, pairs: np.ndarray) -> None:
        """Hand the viewer feed what it shows of this step (lossy; Rerun work is the feed's)."""
        v = self.cfg.viewer
        if step % v.world_every and not self._frame_rounds:
            return
        geometry = self.sim.geometry() if step % FRAME_GEOMETRY_EVERY == 0 else None
        frame = Frame(step, poses, pairs, tuple(sorted(self.members.live)),
                      tuple(self.states.get(i, "") for i in range(self.k)), tuple(self._frame_rounds), geometry)
        self._frame_rounds.clear()
        self.frame_pub.put(codec.encode_frame(frame))

    def _publish_status(self, now: float, final: bool = False) -> None:
        wall = max(now - self.t_start, 1e-9) if self.t_start else 0.0
        status = {
            "step": self.step, "steps": self.cfg.run.steps, "sim_time": self.step / 10.0,
            "wall": wall, "steps_per_s": (self.step / wall) if wall else 0.0,
            "live": len(self.members.live), "k": self.k, "samples": self.samples_written,
            "suspended": len(self.susp.suspended & self.members.live),
            "final": final,
        }
        if self.cfg.learning.mode != "none":
            status["rounds"] = self.rounds_seen
        self.status_pub.put(codec.encode_status(status))

    def run_loop(self) -> None:
        cfg = self.cfg
        lockstep = cfg.clock.mode == "lockstep"
        tick = 0.1 / cfg.clock.speed
        next_status = 0.0
        with Background(rundir.TrajectoryWriter(self.out / rundir.TRAJECTORIES)) as samples, \
                (Background(rundir.ContextWriter(self.out / rundir.CONTEXT)) if cfg.run.record_context
                 else _NoWriter()) as contexts, \
                rundir.CommGraphWriter(self.out / rundir.COMM_GRAPH) as graph, \
                rundir.PoseWriter(self.out / rundir.POSES) as posef, \
                (rundir.ReadingsWriter(self.out / rundir.READINGS, cfg.run.robots) if cfg.run.record_context
                 else _NoWriter()) as readings, \
                rundir.RoundsWriter(self.out / rundir.ROUNDS) as rounds:
            self.t_start = self.clock()
            for step in range(cfg.run.steps):
                if self.stop.is_set():
                    log.info("stopped at step %d", step)
                    break
                self.step = step
                if self.router.lost():
                    raise RouterLost(f"no Zenoh router for {cfg.clock.router_lost_s:.1f} s at step {step}")
                while self.router.since is not None and not self.stop.is_set():
                    self.stop.wait(0.1)  # no router: nobody hears this world; do not step alone
                    if self.router.lost():
                        raise RouterLost(f"no Zenoh router for {cfg.clock.router_lost_s:.1f} s at step {step}")
                t = self.times
                t.start()
                links = self.core.links(step)
                poses, pairs = links.poses, links.radio
                t.lap("links")
                views = self._views(step, links)
                t.lap("views")
                for i, payload in views.items():
                    self.pubs[i].put(payload)
                if self.relay is not None and self.relay.view(step) is not None:
                    views[SERVER] = b""  # waited for like a robot (its view lives in the relay)
                t.lap("publish")
                tick_end = None if lockstep else self.t_start + (step + 1) * tick
                commands = self._collect(views, tick_end)
                t.lap("collect")
                self._apply(step, commands, links, (samples, contexts), rounds)
                t.lap("apply")
                posef.write(step, poses)
                if cfg.run.record_context:
                    readings.write(step, *self.core.last_readings)
                graph.write(step, pairs)
                if self.showing:
                    self._publish_frame(step, poses, pairs)
                t.lap("write")
                self.core.advance()
                t.lap("physics")
                self.steps_done = step + 1
                now = self.clock()
                if step in self.fault_steps:
                    self._publish_status(now)  # the launcher applies a planned fault at this step
                if now >= next_status:
                    self._publish_status(now)
                    for f in (samples, contexts, graph, posef, readings, rounds):
                        f.flush()  # a crash of the world loses at most this period's rows
                    next_status = now + STATUS_PERIOD_S
        self.step = self.steps_done
        self.finish()

    def finish(self, summary: bool = True) -> None:
        """Tell every live robot the run is over, publish a final status, write the summary (with
        `summary`; a run whose files could not be written gets none, so nothing takes it for whole)."""
        for i, payload in self._views(self.step, self.core.links(self.step, partition=False), stop=True).items():
            self.pubs[i].put(payload)
        if self.relay is not None:
            self.relay.view(self.step, stop=True)
        now = self.clock()
        self._publish_status(now, final=True)
        wall = now - self.t_start
        if not summary:
            return
        written = rundir.WorldSummary(
            steps=self.steps_done, wall_s=wall, steps_per_s=self.steps_done / wall if wall > 0 else 0.0,
            samples=self.samples_written, rounds=self.rounds_seen, live_at_end=tuple(sorted(self.members.live)),
            membership=tuple(tuple(e) for e in self.members.events), late_commands=self.late_commands,
            missed_answers=self.missed, dropped=self.drops.as_dict(),
            radio=dataclasses.asdict(self.radio.stats()),
            link=self.relay.summary() if self.relay is not None else {},
            faults={**self.susp.summary(), "partition_steps": self.core.partition_steps},
            step_time_s=self.times.as_dict(),
        )
        rundir.write_world(self.out / rundir.WORLD_JSON, written)

        log.info("done: %d steps in %.1f s (%.1f steps/s), %d samples, dropped %s",
                 self.steps_done, wall, written.steps_per_s, self.samples_written, written.dropped or "nothing")


def main(cfg: Config, out: Path, connect: str, credentials=None) -> int:
    """Run the world of `cfg` against the router at `connect`, writing into `out` (`credentials`: the world's)."""
    from flowfl.errors import TransportError
    from flowfl.wire.transport import ZenohBus

    stop = threading.Event()

    def on_signal(signum, _frame) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    out.mkdir(parents=True, exist_ok=True)
    try:
        with ZenohBus(connect=connect, lease_ms=cfg.zenoh.lease_ms, credentials=credentials) as bus:
            world = World(cfg, bus, out, stop)
            world.connect()
            try:
                world.wait_for_robots()
                world.run_loop()
            except RouterLost as exc:
                log.error("the Zenoh router at %s is gone (%s): stopping; the run directory holds every "
                          "step up to %d", connect, exc, world.steps_done)
                world.step = world.steps_done
                world.finish()
                return ExitCode.ROUTER_LOST
            except RunDirError as exc:  # a full disk: stop the run (and its robots) rather than lose rows
                log.error("%s: the run stops at step %d", exc, world.steps_done)
                world.step = world.steps_done
                world.finish(summary=False)
                return ExitCode.FAILED
    except TransportError as exc:
        log.error("%s", exc)
        return ExitCode.BAD_INPUT
    return ExitCode.OK
