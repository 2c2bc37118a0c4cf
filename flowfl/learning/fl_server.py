"""The FL server's logic: data-driven rounds and FedAvg with a server (paper Section V, "FL").

The server is the baseline Flow-FL is compared with: it starts a round as soon as
ceil(q_F * K) robots have their quota of samples (`docs/scenarios.md`, "Learning as the
authors ran it"), sends the global model to those learners, and
averages their updates with the same FedAvg as Flow-FL (`flowfl.learning.fedavg.aggregate`), or the
same plug-in rule (`[learning] aggregate`), whose base model is the server's current global model.

Pure logic, driven one step at a time with the uplink payloads that reached the server at that
step (robots' `FlReady` / `FlUpdate`); it returns the payloads to send (`FlStart`, `FlDone`).

- Ready queue: a robot's READY puts it at the end of a FIFO of ready robots (once: a robot
  already queued, or a learner of the open round that has not answered, is not queued twice).
  A robot that is not picked for a round stays in the FIFO, in its place, and is told nothing
  until a round takes it: it does not re-send READY.
- Rounds, one at a time: when no round is open and the FIFO holds at least the quorum, round
  r opens with the first `quorum` robots of the FIFO as learners; each gets START(r, learners,
  global weights).
- Updates: an UPDATE from a learner of the open round for that round is checked
  (`flowfl.learning.update_check.check_update`, the check every Flow-FL replica applies: size,
  dtype, a positive count of at most `max_samples`, NaN, magnitude above `max_weight`; a count of
  0, an abstention, carries no weight and is refused); anything else (wrong round, late,
  not a learner, a second update, a sender id that does not match) is rejected and counted per
  reason, logged once per reason. A learner's update that fails the checks still counts as its
  answer (it will not send another).
- Signed updates (`[learning] sign_entries`, `keyring`): an update whose signature is not its
  robot's over (run id, round, robot, SHA-256 of its sample count and weights;
  `flowfl.wire.signing`) is rejected as "update with a bad signature" before anything else, and
  is not an answer: whoever forged it, the learner's own update is still awaited and taken.
- Close: when every learner answered, or `timeout` steps after the START (the run's member
  timeout, `scheduling.member_timeout`: a dead learner is dropped after a few epochs), the server
  averages the valid updates (none valid: the global model stays), sends DONE(r, learners) to
  every robot, and a next round may open in the same step (after the DONE).

Under faults: a learner that died costs its round one member timeout; it is not queued again
unless it sends a new READY, so a dead robot that was waiting in the FIFO is picked once, costs
that round one timeout, and is gone. A robot that restarts sends READY again and is queued.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from decimal import ROUND_CEILING, Decimal

import numpy as np

from flowfl.errors import MessageError
from flowfl.learning.fedavg import aggregate, fedavg_rule, federated_loss
from flowfl.learning.plugins import AggregationRule
from flowfl.learning.reputation import Tally, judge, report
from flowfl.learning.robust import round_updates, treatment
from flowfl.learning.update_check import DEFAULT_MAX_WEIGHT, check_update
from flowfl.wire import codec
from flowfl.wire.messages import (
    Addressed,
    FlDone,
    FlReady,
    FlStart,
    FlUpdate,
    Packet,
    RobotId,
    Step,
)
from flowfl.wire.signing import Keyring

log = logging.getLogger("flowfl.server")

#: server.json `rejected` reason of an update that is not signed by the robot it names.
BAD_UPDATE_SIGNATURE = "update with a bad signature"


def server_quorum(q_f: float, k: int) -> int:
    """Return the server's quorum: max(1, ceil(q_F * K)).

    Flow-FL's barrier uses round(q_F * K) (`barrier.quorum_for`); the server variant uses the
    ceiling. The product is taken in decimal on `q_f`'s shortest repr, so that 0.2 * 15 gives 3
    (in binary floating point it is 3.0000000000000004, whose ceiling is 4).
    """
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"the swarm size K is an int >= 1, got {k!r}")
    if not 0.0 <= q_f <= 1.0:
        raise ValueError(f"the quorum fraction q_F is in [0, 1], got {q_f!r}")
    product = Decimal(repr(float(q_f))) * k
    return max(1, int(product.to_integral_value(rounding=ROUND_CEILING)))


@dataclass(frozen=True)
class ReadyEntry:
    """One READY the server queued: when it arrived, from whom, the round asked for, its count."""

    step: Step
    robot: RobotId
    round: int
    n_samples: int


@dataclass
class ServerRound:
    """The server's account of one round (server.json `rounds`)."""

    round: int
    learners: tuple[RobotId, ...]
    step_start: Step
    step_done: Step = -1
    answered: list[RobotId] = field(default_factory=list)
    """Learners whose update for the round arrived, in arrival order (valid or not)."""
    used: tuple[RobotId, ...] = ()
    """Learners whose updates were averaged."""
    n_samples: dict[RobotId, int] = field(default_factory=dict)
    val_loss: dict[RobotId, float] = field(default_factory=dict)
    timed_out: bool = False
    total_samples: int = 0
    federated_loss: float = float("nan")
    aggregated: bool = False
    """False if no update was valid (the global model stayed)."""

    def as_dict(self) -> dict:
        loss = self.federated_loss
        return {"round": self.round, "learners": list(self.learners), "step_start": self.step_start,
                "step_done": self.step_done, "answered": list(self.answered), "used": list(self.used),
                "n_samples": {str(k): v for k, v in sorted(self.n_samples.items())},
                "val_loss": {str(k): (v if math.isfinite(v) else None) for k, v in sorted(self.val_loss.items())},
                "timed_out": self.timed_out, "total_samples": self.total_samples,
                "federated_loss": loss if math.isfinite(loss) else None, "aggregated": self.aggregated}


@dataclass(frozen=True)
class ServerStats:
    """A snapshot for logs and the world's progress line."""

    completed: int
    open_round: int
    """The round waiting for updates, 0 if none."""
    queued: int
    rejected: int


class FLServer:
    """The FL server's rounds: ready FIFO, learners, START / UPDATE / DONE, FedAvg."""

    def __init__(self, k: int, q_f: float, initial_weights: np.ndarray, share_timeout_steps: int,
                 max_weight: float = DEFAULT_MAX_WEIGHT, rule: AggregationRule = fedavg_rule,
                 keyring: Keyring | None = None, max_samples: int | None = None) -> None:
        if share_timeout_steps < 1:
            raise ValueError(f"share_timeout_steps is >= 1, got {share_timeout_steps!r}")
        self.rule = rule
        """The aggregation rule (`[learning] aggregate`)."""
        if keyring is not None and len(keyring.public) != k:
            raise ValueError(f"the server of {k} robots was given the public keys of {len(keyring.public)}")
        self.keyring = keyring
        """Signed updates (`[learning] sign_entries`): every robot's public key; None: unsigned."""
        self.max_weight = float(max_weight)
        self.max_samples = max_samples
        """The largest sample count an update may claim (`entry_checks.Limits.max_samples`, the bound
        every Flow-FL replica applies); None: unbounded."""
        self.k = k
        self.quorum = server_quorum(q_f, k)
        if self.quorum > k:
            raise ValueError(f"quorum {self.quorum} exceeds K = {k}")
        self.timeout = share_timeout_steps
        self.initial = np.asarray(initial_weights, dtype=np.float32).reshape(-1)
        self.size = int(self.initial.size)
        self.global_weights = self.initial
        self.global_round = 0
        """The round whose aggregate `global_weights` is (0: the initial weights)."""
        self.queue: list[RobotId] = []
        self.ready_log: list[ReadyEntry] = []
        self.rounds: list[ServerRound] = []
        self.open: ServerRound | None = None
        self._updates: dict[RobotId, FlUpdate] = {}
        self.rejected: dict[str, int] = {}
        self.ignored: dict[str, int] = {}
        self.tally = Tally()
        """What the server has seen of each robot's updates (`flowfl.learning.reputation`)."""

    @property
    def completed(self) -> int:
        return len(self.rounds) - (self.open is not None)

    # ---------------------------------------------------------------- per step

    def on_step(self, step: Step, packets: Sequence[Packet]) -> list[Addressed]:
        """Take this step's uplink payloads; return the payloads to send, in order."""
        for p in packets:
            try:
                msg = codec.decode_fl(p.payload)
            except MessageError as exc:
                self._reject("malformed payload", f"from robot {p.sender}: {exc}")
                continue
            if isinstance(msg, FlReady):
                self._on_ready(step, p.sender, msg)
            elif isinstance(msg, FlUpdate):
                self._on_update(step, p.sender, msg)
            else:
                self._reject("a server message sent to the server", f"{type(msg).__name__} from robot {p.sender}")
        out: list[Addressed] = []
        r = self.open
        if r is not None and (len(r.answered) == len(r.learners) or step - r.step_start >= self.timeout):
            out.extend(self._close(step))
        if self.open is None and len(self.queue) >= self.quorum:
            out.extend(self._start(step))
        return out

    def _on_ready(self, step: Step, sender: RobotId, msg: FlReady) -> None:
        if msg.robot != sender or not 0 <= sender < self.k:
            self._reject("ready whose robot id does not match its sender", f"robot {msg.robot} from {sender}")
            return
        r = self.open
        if sender in self.queue or (r is not None and sender in r.learners and sender not in r.answered):
            self._ignore("ready from a robot already waiting", f"robot {sender} at step {step}")
            return
        self.queue.append(sender)
        self.ready_log.append(ReadyEntry(step, sender, msg.round, msg.n_samples))

    def _on_update(self, step: Step, sender: RobotId, msg: FlUpdate) -> None:
        r = self.open
        if msg.robot != sender:
            self._reject("update whose robot id does not match its sender", f"robot {msg.robot} from {sender}")
            return
        if self.keyring is not None and not self.keyring.verify_update(msg.robot, msg.round, msg.n_samples,
                                                                       msg.weights, msg.sig):
            self._reject(BAD_UPDATE_SIGNATURE, f"robot {sender}, round {msg.round}")
            return
        if r is None or msg.round != r.round:
            if msg.round <= self.completed:
                self._reject("late update (its round is closed)", f"robot {sender}, round {msg.round}")
            else:
                self._reject("update for a round that is not open", f"robot {sender}, round {msg.round}")
            return
        if sender not in r.learners:
            self._reject("update from a robot that is not a learner of the round", f"robot {sender}, round {r.round}")
            return
        if sender in r.answered:
            self._reject("second update from a learner", f"robot {sender}, round {r.round}")
            return
        r.answered.append(sender)
        reason = self._check(msg)
        if reason is not None:
            self._reject(f"invalid update: {reason}", f"robot {sender}, round {r.round}, {msg.n_samples} samples, "
                         f"weights of shape {np.shape(msg.weights)}")
            return
        self._updates[sender] = msg

    def _check(self, msg: FlUpdate) -> str | None:
        """Why an update must not be averaged (`check_update`), or None."""
        return check_update(msg.weights, msg.n_samples, self.size, self.max_weight, self.max_samples)

    def _start(self, step: Step) -> list[Addressed]:
        learners = tuple(self.queue[: self.quorum])
        del self.queue[: self.quorum]
        r = ServerRound(len(self.rounds) + 1, learners, step)
        self.rounds.append(r)
        self.open = r
        self._updates = {}
        log.info("round %d: started at step %d with learners %s (%d still queued)", r.round, step,
                 list(learners), len(self.queue))
        payload = codec.encode_fl(FlStart(r.round, learners, self.global_weights))
        return [Addressed(j, payload) for j in learners]

    def _close(self, step: Step) -> list[Addressed]:
        r = self.open
        assert r is not None
        r.step_done = step
        r.timed_out = len(r.answered) < len(r.learners)
        ups = self._updates
        valid = {j: (u.weights, int(u.n_samples)) for j, u in ups.items() if self._check(u) is None}
        self.tally.add(judge(valid, self.global_weights,
                             treatment(self.rule, round_updates(valid), self.global_weights)))
        res = aggregate({j: (u.weights, u.n_samples) for j, u in ups.items()}, self.size, self.max_weight,
                        rule=self.rule, base=self.global_weights,  # the round's learners started from it
                        max_samples=self.max_samples)
        for j, why in res.rejected.items():  # validated on arrival: a second line of defence
            self._reject(f"invalid update: {why}", f"robot {j}, round {r.round}")
        r.used, r.total_samples = res.used, res.total_samples
        r.n_samples = {j: int(ups[j].n_samples) for j in res.used}
        r.val_loss = {j: float(ups[j].val_loss) for j in res.used}
        r.federated_loss = federated_loss([(float(ups[j].val_loss), int(ups[j].n_samples)) for j in res.used])
        if res.weights is not None:
            self.global_weights, self.global_round, r.aggregated = res.weights, r.round, True
        else:
            log.warning("round %d: no valid update: the global model stays that of round %d", r.round, self.global_round)
        if r.timed_out:
            log.warning("round %d: timed out at step %d without the updates of %s", r.round, step,
                        sorted(set(r.learners) - set(r.answered)))
        log.info("round %d: aggregated %d updates (%d samples) at step %d, federated loss %s", r.round,
                 len(res.used), res.total_samples, step,
                 f"{r.federated_loss:.5f}" if math.isfinite(r.federated_loss) else "-")
        self.open = None
        self._updates = {}
        payload = codec.encode_fl(FlDone(r.round, r.learners))
        return [Addressed(j, payload) for j in range(self.k)]

    # ---------------------------------------------------------------- accounting

    def _reject(self, reason: str, detail: str) -> None:
        n = self.rejected[reason] = self.rejected.get(reason, 0) + 1
        if n == 1:
            log.warning("rejected %s (%s)", reason, detail)

    def _ignore(self, reason: str, detail: str) -> None:
        n = self.ignored[reason] = self.ignored.get(reason, 0) + 1
        if n == 1:
            log.warning("ignored %s (%s)", reason, detail)

    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def stats(self) -> ServerStats:
        return ServerStats(self.completed, self.open.round if self.open else 0, len(self.queue), self.rejected_total())

    def final_model(self) -> tuple[int, np.ndarray]:
        """(round, weights) of the newest aggregate; (0, initial weights) before any."""
        return self.global_round, self.global_weights

    def summary(self) -> dict:
        """server.json: the quorum, the READY order, every round, the rejects."""
        return {"k": self.k, "quorum": self.quorum, "completed": self.completed,
                "open_round": self.open.round if self.open else 0, "final_round": self.global_round,
                "ready_order": [e.__dict__ for e in self.ready_log], "still_queued": list(self.queue),
                "rounds": [r.as_dict() for r in self.rounds], "rejected": dict(sorted(self.rejected.items())),
                "rejected_total": self.rejected_total(), "ignored": dict(sorted(self.ignored.items())),
                "reputation": report(self.tally)}
