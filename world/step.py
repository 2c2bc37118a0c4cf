"""The world's step as pure logic: physics, pairs in range, views, the radio and who takes part.

`StepCore` holds everything one control step of the world computes and nothing it does on the
network: no bus, no clock, no threads. The Zenoh node (`world.main.World`) feeds it the commands
it collected and publishes the views it returns; tests drive it by hand, step by step. One step:

1. `links(step)`: the robots' poses, this step's sensing pairs and radio links (computed once per
   step, for everything that needs them: views, radio, writers, viewer), with a partition applied
   to the radio while `[faults]` splits the arena;
2. `views(step, links, downlinks)`: every live robot's encoded `View` (pose, neighbours in its
   frame with noise, sensors, the packets the radio delivers to it now, grouped by payload);
3. `apply(step, commands, links, relay)`: the commands' wheels and broadcasts (the radio carries
   them to the robots in range at this step), the learning states, and what to write (samples,
   round records); dead and suspended robots stand still;
4. `advance()`: the physics step.

Membership (`Membership`: liveliness tokens) and suspensions (`Suspensions`: robots the lockstep
barrier no longer waits for) are kept here too, since both decide who moves and who gets a view.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from flowfl.config import Config
from flowfl.log import Drops
from flowfl.wire import codec
from flowfl.wire.messages import Command, RoundRecord, Sample
from world import faults
from world.radio import Radio
from world.sim import ArenaParams, Sim, neighbour_views

log = logging.getLogger("flowfl.world")


@dataclass
class Suspensions:
    """Robots suspended from the step barrier for not answering in time, and the counts."""

    suspended: set[int] = field(default_factory=set)
    suspensions: int = 0
    resumptions: int = 0
    suspended_steps: int = 0
    events: list[tuple[int, int, str]] = field(default_factory=list)  # (step, robot, "suspended"/"resumed")

    def suspend(self, robots, step: int, after_s: float) -> None:
        """Suspend `robots` (they missed this step's answer by `after_s`)."""
        for r in sorted(robots):
            if r not in self.suspended:
                self.suspended.add(r)
                self.suspensions += 1
                self.events.append((step, r, "suspended"))
                log.warning("step %d: robot %d did not answer within %.1f s: suspended from the step "
                            "barrier (it stops; the world steps on without it)", step, r, after_s)

    def resume(self, robot: int, step: int) -> None:
        """Take `robot` back: it answered a current view."""
        if robot in self.suspended:
            self.suspended.discard(robot)
            self.resumptions += 1
            self.events.append((step, robot, "resumed"))
            log.info("step %d: robot %d answered again: back in the step barrier", step, robot)

    def forget(self, robot: int) -> None:
        """Drop `robot` (its process is gone: a new one starts unsuspended)."""
        self.suspended.discard(robot)

    def summary(self) -> dict:
        return {"suspensions": self.suspensions, "resumptions": self.resumptions,
                "suspended_steps": self.suspended_steps, "suspended_at_end": sorted(self.suspended),
                "events": [list(e) for e in self.events]}


@dataclass
class Membership:
    """Which robots have a live process (liveliness tokens), and when each change happened."""

    k: int
    live: set[int] = field(default_factory=set)
    events: list[tuple[int, int, str]] = field(default_factory=list)  # (step, robot, "up"/"down")

    def update(self, robot: int, alive: bool, step: int) -> bool:
        """Apply a token change; True if membership changed."""
        if not 0 <= robot < self.k:
            return False
        if alive and robot not in self.live:
            self.live.add(robot)
            self.events.append((step, robot, "up"))
            log.info("robot %d is up (step %d)", robot, step)
            return True
        if not alive and robot in self.live:
            self.live.discard(robot)
            self.events.append((step, robot, "down"))
            log.warning("robot %d is gone (step %d): it stops moving", robot, step)
            return True
        return False


def arena_params(cfg: Config) -> ArenaParams:
    a = cfg.arena
    return ArenaParams(
        size_m=a.size or None,
        n_boxes=None if a.boxes < 0 else a.boxes,
        n_cylinders=None if a.cylinders < 0 else a.cylinders,
        n_food=None if a.food < 0 else a.food,
        placement=tuple(tuple(float(x) for x in p) for p in a.placement) or None,
        box_placement=tuple(tuple(float(x) for x in b) for b in a.box_placement) or None,
        cylinder_placement=tuple(tuple(float(x) for x in c) for c in a.cylinder_placement) or None,
    )


@dataclass(frozen=True)
class Links:
    """One step's poses and pairs in range, computed once and read by everything of the step."""

    poses: np.ndarray
    """(K, 3) x, y, theta of every robot."""
    sense: np.ndarray
    """Sensing pairs (i, j) in range and in sight, sorted."""
    radio: np.ndarray
    """Radio links of live robots, sorted by sender (the sensing pairs when the ranges are equal)."""


@dataclass
class Applied:
    """What the commands of one step gave the world to write."""

    samples: list[Sample] = field(default_factory=list)
    rounds: list[RoundRecord] = field(default_factory=list)


class StepCore:
    """The world of one run, one step at a time, without I/O (module docstring)."""

    def __init__(self, cfg: Config, drops: Drops | None = None) -> None:
        self.cfg = cfg
        r = cfg.run
        self.k = r.robots
        self.drops = drops if drops is not None else Drops(log)
        self.sim = Sim(r.behavior, r.robots, r.seed, arena_params(cfg),
                       line_of_sight=cfg.sensing.line_of_sight, robots_block=cfg.sensing.robots_block)
        self.noise_rng = np.random.default_rng([r.seed, 1])
        self.radio = Radio(
            radius=cfg.radio.range, loss=cfg.radio.loss, delay_steps=cfg.radio.delay_steps,
            rng=np.random.default_rng([r.seed, 2]), max_payload=cfg.radio.max_payload,
            bandwidth=cfg.radio.bandwidth, queue_bytes=cfg.radio.queue_bytes,
            classify=lambda payload: codec.payload_tag(payload) or "unknown",
        )
        self.members = Membership(self.k)
        self.susp = Suspensions()
        self.partition_steps = 0
        self.wheels = np.zeros((self.k, 2))
        self.applied: dict[int, int] = {}  # robot -> step of the last command applied
        self.states: dict[int, str] = {}  # robot -> learning-tier state it last reported
        #: The proximity and light readings of the last step `views` made (readings.bin).
        self.last_readings: tuple[np.ndarray, np.ndarray] | None = None

    def links(self, step: int, partition: bool = True) -> Links:
        """This step's poses, sensing pairs and radio links (`partition`: apply `[faults]`'s split first)."""
        poses = self.sim.poses()
        if partition:
            self._partition(step, poses)
        sense = self.sim.pairs(self.cfg.sensing.range, poses)
        live = np.zeros(self.k, dtype=bool)
        live[list(self.members.live)] = True
        if self.cfg.radio.range == self.cfg.sensing.range:  # one range-and-bearing medium, as in ARGoS
            return Links(poses, sense, sense[live[sense[:, 0]] & live[sense[:, 1]]])
        return Links(poses, sense, self.sim.pairs(self.cfg.radio.range, poses, live))

    def views(self, step: int, links: Links, downlinks: dict | None = None, stop: bool = False) -> dict[int, bytes]:
        """Every live robot's encoded view of this step, by robot id in ascending order."""
        self.last_readings = self.sim.readings()
        sensors = self.sim.sensors(self.last_readings)
        noise = self.noise_rng.normal(0.0, self.cfg.sensing.noise, (len(links.sense), 2))
        seen = neighbour_views(links.poses, links.sense, noise)
        inbox = self.radio.deliver_grouped(step)
        down = downlinks or {}
        pose_list = links.poses.tolist()
        return {i: codec.encode_view_parts(step, i, pose_list[i], seen.get(i, []), sensors[i], (), stop,
                                           down.get(i, ()), grouped=inbox.get(i, ()))
                for i in sorted(self.members.live)}

    def apply(self, step: int, commands: dict[int, list[Command]], links: Links, relay=None) -> Applied:
        """Apply this step's commands (each robot's in step order); return what they ask to write."""
        out = Applied()
        pairs = links.radio
        for i in sorted(commands):
            for cmd in sorted(commands[i], key=lambda c: c.step):
                self.applied[i] = cmd.step
                self.wheels[i] = cmd.wheels
                if cmd.state:
                    self.states[i] = cmd.state
                self.radio.send(step, i, cmd.broadcast, pairs)
                if relay is not None:
                    relay.send_up(step, i, cmd.uplink)
                elif cmd.uplink:
                    self.drops.drop("uplink without an FL server", f"robot {i}")
                out.samples.extend(cmd.samples)
                out.rounds.extend(cmd.rounds)
        self.radio.tick(step, pairs)
        if relay is not None:
            relay.apply(step)
        dead = np.ones(self.k, dtype=bool)
        dead[list(self.members.live - self.susp.suspended)] = False
        self.wheels[dead] = 0.0  # dead and suspended robots stand still
        self.susp.suspended_steps += len(self.susp.suspended & self.members.live)
        return out

    def advance(self) -> None:
        """Step the physics with the wheels the commands set."""
        self.sim.step(self.wheels)

    def _partition(self, step: int, poses: np.ndarray) -> None:
        """Cut the radio links across the arena's midline while `[faults]` says the arena is split."""
        if faults.partitioned(self.cfg.faults, step):
            if self.radio.blocked is None:
                log.warning("step %d: the arena is partitioned in two (radio links across x = 0 cut)", step)
            x = poses[:, 0].copy()
            self.radio.blocked = lambda a, b: faults.across(x, a, b)
            self.partition_steps += 1
        elif self.radio.blocked is not None:
            self.radio.blocked = None
            log.info("step %d: the partition is over", step)
