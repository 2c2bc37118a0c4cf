"""Data-driven round scheduling (paper Section IV-A, Fig. 3), shared by Flow-FL and FL.

The learning tier of one robot: IDLE -> BARRIER -> LEARNING -> SHARING -> IDLE. Where the
round's shared state lives is a `Board`: the virtual stigmergy replica of the robot
(`flowfl.learning.stigmergy_board`, serverless Flow-FL) or the server at the far end of an infrastructure
link (`flowfl.learning.server_board`, FL). The scheduler itself is pure logic, driven one control
step at a time with the step's packets and the samples the recorder completed. Training is
handed to an injected `submit` (a thread in the robot process, inline in tests and replay), so
the control loop never waits for it except where lockstep accounting says it must.

- IDLE: collect samples (only those that start before the run's test period, see
  `flowfl.learning.timesplit`). With `quota` of them, mark ready for the board's next round
  -> BARRIER.
- BARRIER: wait until the board says this robot's round has started (Flow-FL: the replica holds
  quorum = round(q_F * K) ready robots; FL: the server picked this robot) and the previous round
  is complete here -> LEARNING; the robot is a learner of that round.
- LEARNING: start from the round's base model (Flow-FL: FedAvg of the previous round's updates
  in the replica, round 1 from the common seeded weights; FL: the global model the server sent),
  train one local epoch on the samples held (`flowfl.learning.training`), forget them (or keep the
  newest `keep_samples` of them for later rounds, besides the next quota). In lockstep
  mode the epoch is accounted `epoch_steps` control steps, so that a seeded run repeats exactly;
  in realtime mode the update is shared as soon as training is done -> SHARING.
- SHARING: put the update (weights, sample count, validation loss) on the board; wait until the
  round is complete here -> IDLE. An update the other replicas would refuse (non-finite weights,
  weights above `max_weight`) is not shared: the learner abstains (its base model, 0 samples).

Faults. Flow-FL: a round whose learners have not all shared `member_timeout_steps`
after this robot saw its quorum drops the missing ones (`StigmergyBoard.give_up`, the rule is in
`flowfl.learning.stigmergy_board`). FL: the server closes such a round; a robot gives up waiting for the
server's DONE after `share_timeout_steps`. Rejoin: a tier whose first step is later than the
member timeout (a restarted process) or that sees a gap in the steps longer than it (a frozen
process) rejoins: it empties its replica, asks its neighbours for their newest complete round
(SYNCING, `flowfl.learning.stigmergy_board`), adopts that round and its model without replaying the rounds
before it (no records for the rounds it missed) and only then marks itself ready again.

A robot that is not a learner of a round still follows it: it records when it saw the round
start and when it completed (one `RoundRecord` per round and robot, as rounds.csv holds).
"""

from __future__ import annotations

import enum
import hashlib
import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from flowfl.config import LearningSection
from flowfl.learning.attacks import Attack
from flowfl.wire.messages import LEARNER, OBSERVER, Heard, RobotId, RoundRecord, Sample, Step, View

log = logging.getLogger("flowfl.learning")


class State(enum.Enum):
    SYNCING = "SYNCING"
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


def member_timeout(cfg: LearningSection, k: int) -> int:
    """Steps after its quorum after which a round drops its silent learners (`member_timeout_steps`, 0: auto)."""
    if cfg.member_timeout_steps > 0:
        return cfg.member_timeout_steps
    return 4 * cfg.epoch_steps + 4 * max(k - 1, 0) + 20


#: A rejoining Flow-FL robot that has not found a complete round after this many member timeouts
#: goes on without one (it then follows the rounds from what its replica receives).
SYNC_PATIENCE = 5


@dataclass(frozen=True)
class Update:
    """A learner's contribution to a round: its new weights, sample count n_k and validation loss."""

    weights: np.ndarray
    n_samples: int
    val_loss: float


@dataclass(frozen=True)
class Outgoing:
    """What a board sends this step: radio broadcasts (range-limited) and uplink payloads (server)."""

    radio: tuple[bytes, ...] = ()
    uplink: tuple[bytes, ...] = ()


class Board(Protocol):
    """Where the rounds' shared state lives, as one robot knows it.

    The four operations of the paper's shared memory ("mark ready", "ready robots of round r",
    "put my update", "updates of round r"), plus what the scheduler asks of them: has round r
    started, which round does a robot that marked ready learn in, what does it start from, and
    is round r complete.
    """

    quorum: int

    def receive(self, step: Step, view: View, heard: list[Heard], completed: int) -> None:
        """Take in what this step brought (radio payloads, each once with its senders, or the downlink)."""

    def outgoing(self, step: Step, completed: int) -> Outgoing:
        """What to send at the end of this step."""

    def next_round(self) -> int:
        """The round a robot that reaches its quota now marks itself ready for."""

    def mark_ready(self, r: int, n_samples: int) -> None:
        """Mark this robot ready for round r."""

    def ready(self, r: int) -> frozenset[RobotId]:
        """The robots known here to be ready for (Flow-FL) or learners of (FL) round r."""

    def started(self, r: int) -> bool:
        """Whether round r has started, as known here (its quorum reached)."""

    def learning_round(self, marked: int) -> int | None:
        """The round this robot, ready since it marked `marked`, learns in, once it started."""

    def base_model(self, r: int) -> np.ndarray | None:
        """The weights the learners of round r start from (None: keep the last global model)."""

    def put_update(self, r: int, update: Update) -> None:
        """Share this robot's update of round r."""

    def updates(self, r: int) -> dict[RobotId, Update]:
        """The valid updates of round r known here."""

    def complete(self, r: int) -> bool:
        """Whether every learner's update of round r is in, as known here."""

    def aggregate_round(self, r: int) -> np.ndarray | None:
        """The aggregate of round r known here (None if there is none)."""

    def rejected(self) -> int:
        """How many updates (and, Flow-FL, received entries) this board refused."""

    def refuses(self, update: Update) -> str | None:
        """Why the others would refuse this robot's own update, or None."""

    def missing(self, r: int) -> frozenset[RobotId]:
        """The learners of round r whose update is not known here (and not dropped)."""

    def give_up(self, r: int, missing: frozenset[RobotId]) -> None:
        """Drop `missing` from round r (Flow-FL; FL: the server decides)."""

    def newest_complete_round(self) -> int:
        """The newest round complete here (0: none); a rejoining robot adopts it."""

    def reset(self) -> None:
        """Forget the rounds' state (a rejoining robot starts from an empty replica)."""

    def summary(self, completed: int) -> dict:
        """What a test or report compares across robots."""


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
    """Size of the ready list of `round` as known here."""
    rejected_updates: int
    bytes_sent: int
    bytes_received: int
    refused: int = 0
    """Received stigmergy entries refused before merging (forged or absurd)."""
    dropped: int = 0
    """Learners this robot gave up waiting for (member timeout)."""
    suspects: tuple[RobotId, ...] = ()
    """Robots whose updates or drops this robot's replica finds suspect (`flowfl.learning.reputation`)."""


class RoundScheduler:
    """One robot's learning tier: Fig. 3's state machine over a `Board`."""

    def __init__(self, robot: RobotId, cfg: LearningSection, board: Board, train: Train, submit: Submit,
                 initial_weights: np.ndarray, lockstep: bool = True, test_start: Step | None = None,
                 attack: Attack | None = None) -> None:
        self.robot = robot
        self.attack = attack
        """`[attack]`: what this robot does as an insider (`flowfl.learning.attacks`); None: honest."""
        self.cfg = cfg
        self.board = board
        self.quorum = board.quorum
        self.train = train
        self.submit = submit
        self.lockstep = lockstep
        self.test_start = test_start
        """Samples that start at or after this step are test samples: never trained on."""
        self.initial = np.asarray(initial_weights, dtype=np.float32)
        self.state = State.IDLE
        self.round = 1  # the round being worked on, or the next one to mark ready for
        self.completed = 0
        self.samples: list[Sample] = []
        self.kept: list[Sample] = []
        """Samples trained on before and kept for later rounds (`[learning] keep_samples`), oldest first."""
        self.withheld = 0
        """Test-period samples seen and not kept."""
        self.rounds: dict[int, _Round] = {}
        self.global_weights = self.initial  # the newest base model this robot started from
        self._job: Job | None = None
        self._due: Step = -1
        self._records: list[RoundRecord] = []
        self.bytes_sent = 0
        self.bytes_received = 0
        self._reported_sent = 0
        self._reported_received = 0
        self.timeout = member_timeout(cfg, getattr(board, "k", 1))
        """Steps after a round's quorum after which its silent learners are dropped (Flow-FL)."""
        self.given_up = 0
        self.rejoins = 0
        self.abstained = 0
        self._last_step: Step | None = None
        self.syncing = False
        """Rejoining: waiting to adopt a complete round (Flow-FL: in state SYNCING)."""
        self._sync_since: Step = -1
        self.caught_up: list[tuple[Step, int]] = []
        """(step, round) of every rejoin's adoption of a complete round."""

    # ---------------------------------------------------------------- per step

    def on_step(self, view: View, heard: list[Heard], new_samples: list[Sample]) -> Outgoing:
        step = view.step
        last, self._last_step = self._last_step, step
        if last is None and step > self.timeout:
            self.rejoin(step, f"started at step {step}")
        elif last is not None and step - last > self.timeout:
            self.rejoin(step, f"{step - last} steps since the last one")
        self.bytes_received += (sum(len(h.payload) * len(h.senders) for h in heard)
                                + sum(len(b) for b in view.downlink))
        self.board.receive(step, view, heard, self.completed)
        far_behind = getattr(self.board, "far_behind", None)
        if not self.syncing and far_behind is not None and far_behind(self.completed):
            self.rejoin(step, f"round {self.completed + 1} is too far behind the rounds its neighbours hold")
        if self.attack is not None:
            new_samples = self.attack.poison(step, new_samples)
        if self.test_start is None:
            self.samples.extend(new_samples)
        else:
            for s in new_samples:
                if s.start < self.test_start:
                    self.samples.append(s)
                else:
                    self.withheld += 1
        if self.syncing:
            self._advance_sync(step)
        if not self.syncing:
            self._advance_completed(step)
        self._advance_state(step)
        if self.attack is not None and not self.syncing and self.attack.active(step):
            self._attack_protocol(step)
        out = self.board.outgoing(step, self.completed)
        self.bytes_sent += sum(len(b) for b in out.radio) + sum(len(b) for b in out.uplink)
        return out

    def rejoin(self, step: Step, why: str) -> None:
        """Come back with an empty replica: drop the round in progress and sync (SYNCING)."""
        self.rejoins += 1
        log.warning("rejoining at step %d (%s): emptying the replica, asking for the newest complete round",
                    step, why)
        self.board.reset()
        self._job = None
        for r in [r for r in self.rounds if r > self.completed]:
            del self.rounds[r]  # rounds in progress: this robot's part in them is lost
        self.round = self.completed + 1
        self._sync_since = step
        self.syncing = self.board.syncing = True
        if self.board.ready_waits_for_sync:
            self._transition(State.SYNCING, step, why)
        else:  # FL: the server holds the rounds; the robot may mark ready while it waits to hear one
            self._transition(State.IDLE, step, why)

    def _advance_sync(self, step: Step) -> None:
        """SYNCING: adopt the newest complete round the replica holds, once it holds one."""
        found = self.board.newest_complete_round()
        waited = step - self._sync_since
        if found >= max(1, self.completed):
            base = self.board.aggregate_round(found)
            if base is not None:
                self.global_weights = base
            log.info("rejoined at round %d after %d steps (rounds %d..%d skipped)", found, waited,
                     self.completed + 1, found)
            self.completed = max(self.completed, found)
            self.caught_up.append((step, found))
        elif not self.board.ready_waits_for_sync:
            return  # FL: the robot may mark ready meanwhile; the server's next message settles it
        elif (waited >= self.timeout and self.board.next_round() <= 1) or waited >= SYNC_PATIENCE * self.timeout:
            log.warning("rejoin: no complete round after %d steps: following the rounds from here", waited)
        else:
            return
        self.syncing = self.board.syncing = False
        if self.state is State.SYNCING:
            self.round = self.completed + 1
            self._transition(State.IDLE, step, f"synced at round {self.completed}")

    def _info(self, r: int) -> _Round:
        return self.rounds.setdefault(r, _Round())

    def _advance_completed(self, step: Step) -> None:
        """Mark rounds complete in order: started and every learner's update in (or timed out)."""
        while True:
            r = self.completed + 1
            if not self.board.started(r):
                return
            info = self._info(r)
            if info.step_quorum_seen < 0:
                info.step_quorum_seen = step
                log.info("round %d: quorum seen at step %d (%d ready)", r, step, len(self.board.ready(r)))
            if self.board.drops_learners:
                if step - info.step_quorum_seen >= self.timeout and not self.board.complete(r):
                    missing = self.board.missing(r)
                    log.warning("round %d: no update from %s %d steps after the quorum: dropping them", r,
                                sorted(missing), step - info.step_quorum_seen)
                    self.given_up += len(missing)
                    self.board.give_up(r, missing)
                timed_out = False
            else:
                timed_out = step - info.step_quorum_seen >= self.cfg.share_timeout_steps
            done = self.board.complete(r)
            if not done and not timed_out:
                return
            if not done:
                held = set(self.board.updates(r))
                log.warning("round %d: gave up waiting for the updates of %s", r,
                            sorted(self.board.ready(r) - held))
            self.completed = r
            info.step_done = step
            if info.role == OBSERVER:
                self._emit(r)

    def _advance_state(self, step: Step) -> None:
        if self.state is State.IDLE:
            if len(self.samples) >= self.cfg.quota:
                self.round = self.board.next_round()
                self.board.mark_ready(self.round, len(self.samples))
                info = self._info(self.round)
                info.role, info.step_ready = LEARNER, step
                self._transition(State.BARRIER, step, f"{len(self.samples)} samples")
        if self.state is State.BARRIER:
            r = self.board.learning_round(self.round)
            if r is not None and r != self.round:  # the board put this robot in a later round
                skipped = self._info(self.round)  # (FL: the server's quorum filled without it)
                moved = self._info(r)
                moved.role, moved.step_ready = LEARNER, skipped.step_ready
                skipped.role, skipped.step_ready = OBSERVER, -1  # it followed that round as an observer
                if self.completed >= self.round:  # completed while this robot waited: account for it now
                    self._emit(self.round)
                self.round = r
            if r is not None:
                info = self._info(r)
                if info.step_quorum_seen < 0:
                    info.step_quorum_seen = step
            # Learning also waits for the previous round to be complete here, so that the
            # base model is the aggregate over all of its learners' updates.
            if r is not None and self.completed >= r - 1:
                info = self._info(r)
                base = self.board.base_model(r) if r > 1 else None
                if base is None and r > 1:
                    log.warning("round %d: no valid weights to start from, keeping the last global model", r)
                if base is None:
                    base = self.global_weights if r > 1 else self.initial
                self.global_weights = base
                batch, self.samples = self.kept + self.samples, []
                keep = self.cfg.keep_samples
                self.kept = batch[-keep:] if keep > 0 else []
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
                n_samples = info.n_samples
                if self.attack is not None:
                    weights, n_samples = self._tamper(step, r, weights, n_samples)
                update = Update(np.asarray(weights, np.float32), n_samples, float(val_loss))
                why = self.board.refuses(update)
                if why is not None:  # the others would refuse it: abstain, so that the round completes
                    log.error("round %d: local training gave an update the swarm refuses (%s): abstaining", r, why)
                    self.abstained += 1
                    update = Update(self.global_weights, 0, float("nan"))
                info.val_loss, info.step_shared = update.val_loss, step
                self.board.put_update(r, update)
                self._transition(State.SHARING, step, f"val_loss {val_loss:.5f}")
        if self.state is State.SHARING and self.completed >= self.round:
            self._emit(self.round)
            self._transition(State.IDLE, step, f"round {self.round} complete")
            self.round = self.completed + 1

    def _tamper(self, step: Step, r: int, weights: np.ndarray, n_samples: int) -> tuple[np.ndarray, int]:
        """An attacker's (weights, count) for round r instead of its honest ones (`flowfl.learning.attacks`)."""
        assert self.attack is not None
        previous: dict[RobotId, tuple[np.ndarray, int]] = {}
        previous_base = None
        if self.attack.kind in ("alie", "ipm") and r > 1:
            previous = {j: (u.weights, u.n_samples) for j, u in self.board.updates(r - 1).items()}
            previous_base = self.initial if r == 2 else self.board.base_model(r - 1)
        return self.attack.tamper(step, r, self.global_weights, weights, n_samples, previous, previous_base)

    def _attack_protocol(self, step: Step) -> None:
        """An attacker's writes to the virtual stigmergy this step (drop_live, flood, replay_old)."""
        assert self.attack is not None
        kind, board = self.attack.kind, self.board
        if kind == "drop_live":
            r = self.completed + 1
            if board.started(r):
                missing = board.missing(r) - {self.robot}
                if missing:
                    self.attack.acts["learners_dropped"] = self.attack.acts.get("learners_dropped", 0) + len(missing)
                    board.give_up(r, missing)
        elif kind == "flood" and hasattr(board, "restamp"):
            self.attack.acts["entries_rewritten"] = (self.attack.acts.get("entries_rewritten", 0)
                                                     + board.restamp(self.round, self.completed))
        elif kind == "replay_old" and hasattr(board, "rebroadcast_old"):
            sent = board.rebroadcast_old(step, self.completed)
            if sent:
                self.attack.acts["old_entries_rebroadcast"] = self.attack.acts.get("old_entries_rebroadcast", 0) + sent

    def _transition(self, to: State, step: Step, why: str) -> None:
        log.info("round %d: %s -> %s at step %d (%s)", self.round, self.state.value, to.value, step, why)
        self.state = to

    # ---------------------------------------------------------------- outputs

    def _emit(self, r: int) -> None:
        i = self._info(r)
        sent = self.bytes_sent - self._reported_sent
        received = self.bytes_received - self._reported_received
        self._records.append(RoundRecord(
            r, self.robot, i.role, i.step_ready, i.step_quorum_seen, i.step_shared, i.step_done,
            i.n_samples, i.val_loss, sent, received))
        rec = self._records[-1]
        log.info("round %d done as %s: ready %d, quorum seen %d, shared %d, done %d, %d samples, "
                 "val_loss %s, bytes sent %d received %d", r, rec.role, rec.step_ready,
                 rec.step_quorum_seen, rec.step_shared, rec.step_done, rec.n_samples,
                 f"{rec.val_loss:.5f}" if rec.val_loss == rec.val_loss else "-", rec.bytes_sent, rec.bytes_received)
        self._reported_sent, self._reported_received = self.bytes_sent, self.bytes_received

    def take_records(self) -> list[RoundRecord]:
        out, self._records = self._records, []
        return out

    def final_model(self) -> tuple[int, np.ndarray]:
        """(round, weights) of the newest complete round known here; (0, initial) before any."""
        for r in range(self.completed, 0, -1):
            w = self.board.aggregate_round(r)
            if w is not None:
                return r, w
        return 0, self.initial

    def stats(self) -> LearningStats:
        refused = getattr(self.board, "refused", None)
        suspects = getattr(self.board, "suspects", None)
        return LearningStats(self.state.value, self.round, self.completed, len(self.samples), self.cfg.quota,
                             self.quorum, len(self.board.ready(self.round)), self.board.rejected(),
                             self.bytes_sent, self.bytes_received,
                             refused=sum(refused().values()) if refused is not None else 0, dropped=self.given_up,
                             suspects=suspects(self.completed) if suspects is not None else ())

    def waiting(self) -> dict:
        """Why this robot has not completed the next round: what it knows of it."""
        r = self.completed + 1
        return {"round": r, "syncing": self.syncing, "started": self.board.started(r),
                "ready_seen": len(self.board.ready(r)), "quorum": self.quorum,
                "missing_updates": sorted(self.board.missing(r)) if self.board.started(r) else []}

    def summary(self) -> dict:
        """Everything a test or report compares across robots, from this robot's final state."""
        final_round, final = self.final_model()
        return {"state": self.state.value, "completed": self.completed, "quorum": self.quorum,
                "final_round": final_round, "final_digest": digest(final), "withheld_test_samples": self.withheld,
                "member_timeout_steps": self.timeout, "learners_dropped": self.given_up, "rejoins": self.rejoins,
                "caught_up": [list(c) for c in self.caught_up], "abstained": self.abstained,
                "waiting": self.waiting(),
                **({"attack": self.attack.summary()} if self.attack is not None else {}),
                **self.board.summary(self.completed)}
