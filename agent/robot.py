"""A robot's logic between the world's views and its commands (no I/O): `Robot` and its tiers.

Tiers (paper Section IV-A): the application tier runs the behaviour's controller and the
recorder that turns neighbour observations into training samples; radio tiers (the beacon
probe here; the learning tier with its stigmergy replica in Flow-FL mode) read the packets
delivered each step and return what to broadcast.

The world's step is the robot's only clock. A view is answered when its step is in the run
(0..run.steps) and differs from the last one answered; a view behind the last one is the world
re-syncing the robot (after a bad step number, or a restart), taken and counted, never a reason
to drop every later view. A robot that falls behind (frozen, hung, back from a lost lease)
answers only the newest view it has and counts the ones it skipped (`newest_view`).

`Robot` is the participant `agent.main` runs in the lockstep loop of `agent.participant`.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Protocol

from agent.controllers import make_controller
from agent.participant import MAIN_PARTS
from agent.recorder import Recorder
from flowfl.config import Config
from flowfl.errors import MessageError
from flowfl.log import Drops
from flowfl.wire import codec
from flowfl.wire.messages import Command, Heard, Sample, View

log = logging.getLogger("flowfl.agent")

__all__ = ["MAIN_PARTS", "AgentStats", "Beacon", "RadioTier", "Robot", "make_learning_tier", "make_train",
           "newest_view"]


class RadioTier(Protocol):
    """A tier that reads radio packets and broadcasts; called once per step, in step order."""

    def on_step(self, view: View, heard: list[Heard], new_samples: list[Sample]) -> list[bytes]: ...


class Beacon:
    """Connectivity probe: broadcast (id, step) every `period` steps; count what is heard."""

    TAG = codec.TAG_BEACON

    def __init__(self, robot: int, period: int) -> None:
        self.robot = robot
        self.period = period
        self.heard: Counter[int] = Counter()

    def on_step(self, view: View, heard: list[Heard], new_samples: list[Sample]) -> list[bytes]:
        for h in heard:
            self.heard.update(h.senders)
        if self.period and view.step % self.period == 0:
            return [codec.encode_beacon(self.robot, view.step)]
        return []


@dataclass
class AgentStats:
    """What a robot counts over its run (its summary in RUN_DIR/agents/)."""

    views: int = 0
    commands: int = 0
    resent: int = 0
    resyncs: int = 0
    """Views behind the last one answered, taken as the world's clock (a re-sync)."""
    skipped: int = 0
    """Views not answered because a newer one was already queued (the robot had fallen behind)."""
    samples: int = 0
    packets_in: int = 0
    packets_out: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    heard_from: dict[int, int] = field(default_factory=dict)
    main_cpu_s: dict[str, float] = field(default_factory=lambda: dict.fromkeys(MAIN_PARTS, 0.0))
    """CPU seconds of the robot's main thread by part of its loop (`MAIN_PARTS`), for `flowfl bench`."""
    signing: dict[str, float] = field(default_factory=lambda: {"signed": 0, "verified": 0, "cpu_s": 0.0})
    """Signatures made and checked by this robot and their thread CPU seconds (`TimedKeyring`), for `flowfl bench`."""


class TimedKeyring:
    """A `flowfl.wire.signing.Keyring` that counts its signatures and checks and the thread CPU
    time they take into `AgentStats.signing` (what signed entries cost a live robot)."""

    def __init__(self, keyring, stats: dict) -> None:
        self._k, self._stats, self.public, self.run_id, self.robot = keyring, stats, keyring.public, \
            keyring.run_id, keyring.robot

    def _timed(self, what: str, fn, *args):
        t = time.thread_time()
        try:
            return fn(*args)
        finally:
            self._stats[what] += 1
            self._stats["cpu_s"] += time.thread_time() - t

    def sign(self, *args) -> bytes:
        return self._timed("signed", self._k.sign, *args)

    def verify(self, *args) -> bool:
        return self._timed("verified", self._k.verify, *args)

    def sign_update(self, *args) -> bytes:
        return self._timed("signed", self._k.sign_update, *args)

    def verify_update(self, *args) -> bool:
        return self._timed("verified", self._k.verify_update, *args)

    def verifier(self):
        return self._k.verifier()


class Robot:
    """The robot's logic between views and commands (no I/O: `handle` maps a view to a command)."""

    def __init__(self, rid: int, cfg: Config, keyring=None) -> None:
        self.rid = rid
        self.cfg = cfg
        self.controller = make_controller(
            cfg.run.behavior, rid, cfg.run.seed, cfg.robot.max_speed or None, cfg.arena.size or None
        )
        self.recorder = Recorder(rid, cfg.robot.sample_length)
        self.beacon = Beacon(rid, cfg.radio.beacon_period)
        self.tiers: list[tuple[str | None, RadioTier]] = [(codec.TAG_BEACON, self.beacon)]
        self._pool = None
        self.learning = None
        if cfg.learning.mode != "none":
            from concurrent.futures import ThreadPoolExecutor

            # Training runs beside the control loop: torch releases the GIL in its kernels.
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"learner-{rid}")
        self.stats = AgentStats()
        if self._pool is not None:
            timed = TimedKeyring(keyring, self.stats.signing) if keyring is not None else None
            self.learning = make_learning_tier(rid, cfg, self._pool.submit, timed)
        self.drops = Drops(log)
        self.last_step = -1
        self.last_command: bytes | None = None
        self.view = None
        self._to_show = None
        if cfg.viewer.mode != "none" and cfg.viewer.grpc_url and self.learning is not None:
            from flowfl.viewer.robot import RobotView

            self.view = RobotView(rid, cfg)

    #: Queued views are decoded together and only the newest is answered (`newest_view`).
    takes_newest = True

    def decode(self, payloads: list[bytes]) -> View | None:
        """The view to take among the queued `payloads` (a stop view first), or None."""
        return newest_view(self, payloads)

    def refusal(self, view: View) -> tuple[str, str] | None:
        """Why `view` is not one for this robot to take (a drop reason and its detail), or None."""
        if view.robot != self.rid:
            return "view for another robot", f"robot {view.robot}"
        if not 0 <= view.step <= self.cfg.run.steps:
            return "view step out of the run", f"step {view.step} not in 0..{self.cfg.run.steps}"
        return None

    def handle(self, view: View) -> bytes | None:
        """The encoded command answering `view`, or None if the view is dropped."""
        why = self.refusal(view)
        if why is not None:
            self.drops.drop(*why)
            return None
        if view.step == self.last_step:
            self.stats.resent += 1
            return self.last_command  # the world re-sent a view we answered: answer again
        if view.step < self.last_step:  # the world's step is the clock: follow it back (the recorder cuts its tracks)
            self.stats.resyncs += 1
            log.warning("robot %d: view of step %d after step %d: re-syncing to the world's clock",
                        self.rid, view.step, self.last_step)
        self.stats.views += 1
        wheels = self.controller.step(view)
        samples = self.recorder.observe(view.step, view.pose, view.neighbours,
                                        view.sensors if self.cfg.run.record_context else None)
        self.stats.samples += len(samples)
        inbox = view.inbox
        self.stats.packets_in += inbox.n
        self.stats.bytes_in += inbox.nbytes()
        by_tag: dict[str | None, list[Heard]] = {}
        for h in inbox.groups:  # one per payload: a flooded payload arrives from many neighbours
            by_tag.setdefault(codec.payload_tag(h.payload), []).append(h)
        out: list[bytes] = []
        for tag, tier in self.tiers:
            out.extend(tier.on_step(view, by_tag.pop(tag, []), samples))
        uplink: tuple[bytes, ...] = ()
        if self.learning is not None:  # stigmergy packets (Flow-FL); FL reads the view's downlink
            sent = self.learning.on_step(view, by_tag.pop(codec.TAG_VS, []), samples)
            out.extend(sent.radio)
            uplink = sent.uplink
        for tag, unread in by_tag.items():
            self.drops.drop("radio payload nobody reads", f"tag {tag!r}, {sum(len(h.senders) for h in unread)} packets")
        self.stats.packets_out += len(out)
        self.stats.bytes_out += sum(len(b) for b in out)
        records = tuple(self.learning.take_records()) if self.learning is not None else ()
        if self.view is not None:  # logged by `after_answer`, once the command is on its way
            self._to_show = (view.step, records, samples)
        state = self.learning.state.value if self.learning is not None else ""
        cmd = Command(view.step, self.rid, (float(wheels[0]), float(wheels[1])), tuple(out), tuple(samples),
                      records, state, uplink=uplink)
        self.last_step = view.step
        self.last_command = codec.encode_command(cmd)
        self.stats.commands += 1
        return self.last_command

    def after_answer(self) -> None:
        """Work that is not on the lockstep path: logging to the viewer."""
        if self.view is not None and self._to_show is not None:
            step, records, samples = self._to_show
            self._to_show = None
            self.view.on_step(step, self.learning, records, samples)

    def summary(self) -> dict:
        self.stats.heard_from = dict(sorted(self.beacon.heard.items()))
        out = {"robot": self.rid, "last_step": self.last_step, **self.stats.__dict__,
               "dropped": self.drops.as_dict(), "recorder": str(self.recorder.stats())}
        if self.learning is not None:
            out["learning"] = self.learning.summary()
        return out

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
        if self.view is not None:
            self.view.close()


def make_train(rid: int, cfg: Config):
    """The learner's local epoch (`flowfl.learning.training`): 80/20 split, one epoch from `base`."""
    from flowfl.learning import training

    return training.make_train(rid, cfg)


def make_learning_tier(rid: int, cfg: Config, submit, keyring=None):
    """The learning tier of the configured mode; `submit` runs a training job off the loop (`keyring`: `make_tier`)."""
    from agent.tiers import make_tier
    from flowfl.learning import model

    lc = cfg.learning
    return make_tier(rid, cfg, make_train(rid, cfg), submit, model.initial_weights(lc.seed, lc.hidden, kind=lc.model),
                     keyring)


def newest_view(robot: Robot, payloads: list[bytes]) -> View | None:
    """Decode the queued views; return a stop view if any, else the newest one (the others are skipped).

    A view that is malformed, for another robot or of a step outside the run is dropped and
    counted here, whether it came alone or queued with good ones (a stop view too: a stop for
    another robot does not end this one)."""
    mine = []
    for payload in payloads:
        try:
            v = codec.decode_view(payload)
        except MessageError as exc:
            robot.drops.drop("malformed view", str(exc))
            continue
        why = robot.refusal(v)
        if why is None:
            mine.append(v)
        else:
            robot.drops.drop(*why)
    for v in mine:
        if v.stop:
            return v
    if not mine:
        return None
    newest = mine[-1]
    robot.stats.skipped += len({v.step for v in mine} - {newest.step, robot.last_step})
    return newest
