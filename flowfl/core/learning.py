"""The learning tier of Flow-FL: IDLE -> BARRIER -> LEARNING -> SHARING -> IDLE (paper IV-A).

Pure logic: it is driven one control step at a time with the step's radio packets and the
samples the recorder completed, and returns the stigmergy payloads to broadcast. Training is
handed to an injected `submit` (a thread in the robot process, inline in tests), so the control
loop never waits for it except where lockstep accounting says it must.

- IDLE: collect samples. With `quota` samples, mark ready (in the barrier stigmergy) for the
  round after the newest round whose quorum this replica holds -> BARRIER.
- BARRIER: wait until the replica holds quorum = round(q_F * K) ready robots for the round
  (Algorithm 1), and the previous round is complete here -> LEARNING. The robot is a learner
  of that round.
- LEARNING: FedAvg the newest weights in the stigmergy (those of round c's learners, weighted
  by their sample counts; round 1 starts from the common seeded weights), train one local epoch
  on the samples held (80/20 train/validation split), forget them. In lockstep mode the epoch
  is accounted `epoch_steps` control steps, so that a seeded run repeats exactly; in realtime
  mode the weights are shared as soon as training is done -> SHARING, writing weights, sample
  count and validation loss under `weights/{round}/{robot}`.
- SHARING: wait until the replica holds the weights of every learner of the round (or
  `share_timeout_steps` passed) -> IDLE. The round is then complete on this robot.

A robot that is not a learner of a round still follows it: it records when it saw the quorum
and when the round completed. Anti-entropy (robots move, so a flood can miss a robot that was
out of range): on meeting a new neighbour a robot re-broadcasts the ready list of the open
round, and every `ANNOUNCE_PERIOD` steps those of the last `RECENT_ROUNDS` complete rounds; a
robot missing a learner's weights of a recent round, or behind on a round, asks for the keys it
lacks (stigmergy `get`) every `QUERY_PERIOD` steps. A robot that marks itself ready late (it had
not heard the quorum) is still a learner of that round; its weights reach the others later.
"""

from __future__ import annotations

import enum
import hashlib
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from flowfl.config import LearningSection
from flowfl.core.barrier import (
    Barrier,
    barrier_key,
    barrier_prefix,
    parse_weights_key,
    quorum_for,
    weights_key,
    weights_prefix,
)
from flowfl.core.fedavg import aggregate
from flowfl.core.stigmergy import Stigmergy
from flowfl.errors import MessageError
from flowfl.wire import codec
from flowfl.wire.messages import LEARNER, OBSERVER, Packet, RobotId, RoundRecord, Sample, Step, View

log = logging.getLogger("flowfl.learning")

#: Steps between two rounds of queries for missing keys.
QUERY_PERIOD = 10
#: Steps between two re-broadcasts of the ready lists of the recent complete rounds.
ANNOUNCE_PERIOD = 50
#: How many complete rounds back a robot keeps repairing (ready lists, missing weights).
RECENT_ROUNDS = 3


class State(enum.Enum):
    IDLE = "IDLE"
    BARRIER = "BARRIER"
    LEARNING = "LEARNING"
    SHARING = "SHARING"


#: (base weights, samples, epoch seed) -> (trained weights, validation loss)
Train = Callable[[np.ndarray, list[Sample], int], tuple[np.ndarray, float]]


class Job(Protocol):
    def done(self) -> bool: ...
    def result(self) -> tuple[np.ndarray, float]: ...


Submit = Callable[[Callable[[], tuple[np.ndarray, float]]], Job]


class InlineJob:
    """A job run at once (tests, replays)."""

    def __init__(self, fn: Callable[[], tuple[np.ndarray, float]]) -> None:
        self._error: Exception | None = None
        try:
            self._result = fn()
        except Exception as exc:  # raised from result(), like a future's
            self._error = exc

    def done(self) -> bool:
        return True

    def result(self) -> tuple[np.ndarray, float]:
        if self._error is not None:
            raise self._error
        return self._result


def digest(weights: np.ndarray) -> str:
    """Short content hash of a weight vector (to compare models across replicas)."""
    return hashlib.sha256(np.ascontiguousarray(weights, dtype=np.float32).tobytes()).hexdigest()[:16]


@dataclass
class _Round:
    """What this robot knows of one round."""

    role: str = OBSERVER
    step_ready: Step = -1
    step_quorum_seen: Step = -1
    step_shared: Step = -1
    step_done: Step = -1
    n_samples: int = 0
    val_loss: float = float("nan")


@dataclass(frozen=True)
class LearningStats:
    """A snapshot for logs and the viewer."""

    state: str
    round: int
    """The round this robot is in (BARRIER..SHARING) or will mark ready for next (IDLE)."""
    completed: int
    samples: int
    quota: int
    quorum: int
    ready_seen: int
    """Size of the ready list of `round` in this replica."""
    rejected_updates: int
    bytes_sent: int
    bytes_received: int


@dataclass
class _Counters:
    rejected_updates: int = 0
    malformed: int = 0
    bytes_sent: int = 0
    bytes_received: int = 0
    reported_sent: int = 0
    reported_received: int = 0
    rejected: dict[str, int] = field(default_factory=dict)


class FlowFLTier:
    """One robot's learning tier with its own virtual-stigmergy replica."""

    TAG = codec.TAG_VS

    def __init__(self, robot: RobotId, k: int, cfg: LearningSection, train: Train, submit: Submit,
                 initial_weights: np.ndarray, lockstep: bool = True) -> None:
        self.robot = robot
        self.k = k
        self.cfg = cfg
        self.quorum = quorum_for(cfg.q_f, k)
        self.train = train
        self.submit = submit
        self.lockstep = lockstep
        self.size = int(initial_weights.size)
        self.initial = np.asarray(initial_weights, dtype=np.float32)
        self.vs = Stigmergy(robot)
        self.barrier = Barrier(self.vs)
        self.state = State.IDLE
        self.round = 1  # the round being worked on, or the next one to mark ready for
        self.completed = 0
        self.samples: list[Sample] = []
        self.rounds: dict[int, _Round] = {}
        self.global_weights = self.initial  # the newest aggregate this robot computed
        self._job: Job | None = None
        self._due: Step = -1
        self._neighbours: frozenset[int] = frozenset()
        self._records: list[RoundRecord] = []
        self.counters = _Counters()

    # ---------------------------------------------------------------- per step

    def on_step(self, view: View, inbox: list[Packet], new_samples: list[Sample]) -> list[bytes]:
        step = view.step
        seen: set[bytes] = set()
        for p in inbox:
            self.counters.bytes_received += len(p.payload)
            if p.payload in seen:
                continue  # the same entry from another neighbour: receiving it again is a no-op
            seen.add(p.payload)
            try:
                msg = codec.decode_vs(p.payload)
            except MessageError as exc:
                self.counters.malformed += 1
                log.warning("dropped a malformed stigmergy payload from robot %d: %s", p.sender, exc)
                continue
            self.vs.receive(msg)
        self.samples.extend(new_samples)
        neighbours = frozenset(n.id for n in view.neighbours)
        if neighbours - self._neighbours:
            self.vs.announce(barrier_prefix(self.completed + 1))
        if step % ANNOUNCE_PERIOD == 0:
            for r in range(max(1, self.completed - RECENT_ROUNDS + 1), self.completed + 1):
                self.vs.announce(barrier_prefix(r))
        self._neighbours = neighbours
        self._advance_completed(step)
        self._advance_state(step)
        if step % QUERY_PERIOD == 0:
            self._ask_for_missing()
        out = [codec.encode_vs(m) for m in self.vs.outgoing()]
        self.counters.bytes_sent += sum(len(b) for b in out)
        return out

    def _info(self, r: int) -> _Round:
        return self.rounds.setdefault(r, _Round())

    def _advance_completed(self, step: Step) -> None:
        """Mark rounds complete in order: quorum reached and every learner's weights held."""
        while True:
            r = self.completed + 1
            ready = self.barrier.ready(r)
            if len(ready) < self.quorum:
                return
            info = self._info(r)
            if info.step_quorum_seen < 0:
                info.step_quorum_seen = step
                log.info("round %d: quorum seen at step %d (%d ready)", r, step, len(ready))
            held = {j for j in ready if self.vs.peek(weights_key(r, j)) is not None}
            timed_out = step - info.step_quorum_seen >= self.cfg.share_timeout_steps
            if held < ready and not timed_out:
                return
            if held < ready:
                log.warning("round %d: gave up waiting for the weights of %s", r, sorted(ready - held))
            self.completed = r
            info.step_done = step
            if info.role == OBSERVER:
                self._emit(r)

    def _advance_state(self, step: Step) -> None:
        if self.state is State.IDLE:
            if len(self.samples) >= self.cfg.quota:
                # The round after the newest one this replica saw reach its quorum: a robot that
                # knows a round has started does not join it late.
                self.round = self.barrier.next_round(self.quorum)
                self.barrier.mark_ready(self.round)
                info = self._info(self.round)
                info.role, info.step_ready = LEARNER, step
                self._transition(State.BARRIER, step, f"{len(self.samples)} samples")
        if self.state is State.BARRIER:
            r = self.round
            # Learning also waits for the previous round to be complete here, so that the
            # aggregate is over all of its learners' weights.
            reached = self.barrier.reached(r, self.quorum)
            info = self._info(r)
            if reached and info.step_quorum_seen < 0:
                info.step_quorum_seen = step
            if reached and self.completed >= r - 1:
                base = self._aggregate(r - 1) if r > 1 else self.initial
                batch, self.samples = self.samples, []
                info.n_samples = len(batch)
                seed = r
                self._job = self.submit(lambda: self.train(base, batch, seed))
                self._due = step + self.cfg.epoch_steps
                self._transition(State.LEARNING, step, f"{len(batch)} samples, quorum {self.quorum}")
        if self.state is State.LEARNING:
            assert self._job is not None
            if (self.lockstep and step >= self._due) or (not self.lockstep and self._job.done()):
                r = self.round
                info = self._info(r)
                try:
                    weights, val_loss = self._job.result()  # lockstep: waits here if training is slower
                except Exception as exc:  # a failed epoch must not take the robot down
                    log.error("round %d: local training failed (%s): sharing an empty update", r, exc)
                    weights, val_loss, info.n_samples = self.global_weights, float("nan"), 0
                self._job = None
                info.val_loss, info.step_shared = float(val_loss), step
                self.vs.put(weights_key(r, self.robot), codec.encode_update(info.n_samples, val_loss, weights))
                self._transition(State.SHARING, step, f"val_loss {val_loss:.5f}")
        if self.state is State.SHARING and self.completed >= self.round:
            self._emit(self.round)
            self._transition(State.IDLE, step, f"round {self.round} complete")
            self.round = self.completed + 1

    def _transition(self, to: State, step: Step, why: str) -> None:
        log.info("round %d: %s -> %s at step %d (%s)", self.round, self.state.value, to.value, step, why)
        self.state = to

    def _ask_for_missing(self) -> None:
        """Query the keys this replica lacks: learners' weights, ready lists of rounds it is behind on."""
        r = self.completed + 1
        for q in range(max(1, r - RECENT_ROUNDS), r + 1):
            ready_q = self.barrier.ready(q)
            if len(ready_q) >= self.quorum:
                for j in sorted(ready_q):
                    if self.vs.peek(weights_key(q, j)) is None:
                        self.vs.get(weights_key(q, j))
        ready = self.barrier.ready(r)
        rounds = self.barrier.known_rounds()
        if rounds and rounds[-1] > r:
            for j in range(self.k):
                if j not in ready:
                    self.vs.get(barrier_key(r, j))

    # ---------------------------------------------------------------- FedAvg over the stigmergy

    def updates(self, r: int) -> dict[RobotId, tuple[np.ndarray, int, float]]:
        """The decodable updates of round r in this replica: robot -> (weights, n, val_loss)."""
        out = {}
        for key, entry in self.vs.items(weights_prefix(r)).items():
            parsed = parse_weights_key(key)
            if parsed is None:
                continue
            try:
                n, loss, w = codec.decode_update(entry.value)
            except MessageError as exc:
                self._reject(f"undecodable update of robot {parsed[1]}: {exc}")
                continue
            out[parsed[1]] = (w, n, loss)
        return out

    def aggregate_round(self, r: int) -> np.ndarray | None:
        """FedAvg of round r's valid updates in this replica (None if there is none)."""
        ups = self.updates(r)
        res = aggregate({j: (w, n) for j, (w, n, _) in ups.items()}, self.size)
        for j, reason in res.rejected.items():
            self._reject(f"update of robot {j} in round {r}: {reason}")
        return res.weights

    def _aggregate(self, r: int) -> np.ndarray:
        w = self.aggregate_round(r)
        if w is None:
            log.warning("round %d: no valid weights to aggregate, keeping the last global model", r)
            return self.global_weights
        self.global_weights = w
        return w

    def _reject(self, reason: str) -> None:
        self.counters.rejected_updates += 1
        n = self.counters.rejected.get(reason, 0) + 1
        self.counters.rejected[reason] = n
        if n == 1:
            log.warning("rejected %s", reason)

    # ---------------------------------------------------------------- outputs

    def _emit(self, r: int) -> None:
        i = self._info(r)
        c = self.counters
        self._records.append(RoundRecord(
            r, self.robot, i.role, i.step_ready, i.step_quorum_seen, i.step_shared, i.step_done,
            i.n_samples, i.val_loss, c.bytes_sent - c.reported_sent, c.bytes_received - c.reported_received))
        rec = self._records[-1]
        log.info("round %d done as %s: ready %d, quorum seen %d, shared %d, done %d, %d samples, "
                 "val_loss %s, stigmergy bytes sent %d received %d", r, rec.role, rec.step_ready,
                 rec.step_quorum_seen, rec.step_shared, rec.step_done, rec.n_samples,
                 f"{rec.val_loss:.5f}" if rec.val_loss == rec.val_loss else "-", rec.bytes_sent, rec.bytes_received)
        c.reported_sent, c.reported_received = c.bytes_sent, c.bytes_received

    def take_records(self) -> list[RoundRecord]:
        out, self._records = self._records, []
        return out

    def final_model(self) -> tuple[int, np.ndarray]:
        """(round, weights) of the newest complete round in this replica (0, initial) before any."""
        for r in range(self.completed, 0, -1):
            w = self.aggregate_round(r)
            if w is not None:
                return r, w
        return 0, self.initial

    def stats(self) -> LearningStats:
        c = self.counters
        return LearningStats(self.state.value, self.round, self.completed, len(self.samples), self.cfg.quota,
                             self.quorum, len(self.barrier.ready(self.round)), c.rejected_updates,
                             c.bytes_sent, c.bytes_received)

    def summary(self) -> dict:
        """Everything a test or report compares across robots, from this replica's final state."""
        rounds = {}
        for r, ready in self.barrier.rounds().items():
            w = self.aggregate_round(r) if r <= self.completed else None
            rounds[str(r)] = {"ready": sorted(ready), "complete": r <= self.completed,
                              "aggregate": digest(w) if w is not None else None}
        final_round, final = self.final_model()
        return {"state": self.state.value, "completed": self.completed, "quorum": self.quorum,
                "rounds": rounds, "final_round": final_round, "final_digest": digest(final),
                "rejected_updates": self.counters.rejected_updates, "malformed": self.counters.malformed,
                "stigmergy": self.vs.stats().__dict__}
