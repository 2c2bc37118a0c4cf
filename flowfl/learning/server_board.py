"""The FL board: a robot's view of the rounds run by the FL server (mode fl).

The robot side of `flowfl.learning.fl_server`, behind the scheduler's `Board` interface. It talks
only over the infrastructure link the world relays (`Command.uplink`, `View.downlink`):

- mark ready: queue a READY(robot, round asked for, sample count) uplink. The robot sends it
  once; the server keeps it in its FIFO until a round takes it.
- round started: a START(r, learners, weights) arrived (this robot is a learner of r), or the
  robot learns from DONE(r) (an observer) or from a START of a later round that r is over.
- base model of round r: the weights of START(r).
- put update: queue an UPDATE(robot, r, n_samples, val_loss, weights) uplink.
- round complete: DONE(r) arrived, or START of a later round did (the server runs one round at a
  time, so that round is over).

Signed updates (`[learning] sign_entries`, `keyring`): every UPDATE carries the robot's signature
(`Keyring.sign_update`), which the server checks before it accepts the update.

A robot never sees the other learners' updates: `updates` is empty and the aggregate of round r
known here is the base model of the next round this robot learnt in (the server writes the run's
final model).
"""

from __future__ import annotations

import logging

import numpy as np

from flowfl.errors import MessageError
from flowfl.learning.fl_server import server_quorum
from flowfl.learning.scheduling import Outgoing, Update, digest
from flowfl.learning.update_check import DEFAULT_MAX_WEIGHT, check_update
from flowfl.wire import codec
from flowfl.wire.messages import FlDone, FlReady, FlStart, FlUpdate, Heard, RobotId, Step, View
from flowfl.wire.signing import Keyring

log = logging.getLogger("flowfl.learning")


class ServerBoard:
    """One robot's FL board: READY / UPDATE up, START / DONE down."""

    drops_learners = False
    """The server drops silent learners (its member timeout); a robot only waits for DONE."""
    ready_waits_for_sync = False
    """A rejoining robot may mark ready at once: the server holds the rounds."""

    def __init__(self, robot: RobotId, k: int, q_f: float, size: int,
                 max_weight: float = DEFAULT_MAX_WEIGHT, keyring: Keyring | None = None, compress: str = "none",
                 max_samples: int | None = None) -> None:
        if keyring is not None and (keyring.robot != robot or len(keyring.public) != k):
            raise ValueError(f"robot {robot} of {k} was given the keyring of robot {keyring.robot} "
                             f"of {len(keyring.public)}")
        self.keyring = keyring
        """Signing (`[learning] sign_entries`): this robot's key; None: updates go unsigned."""
        self.compress = compress
        """How this robot's updates travel (`[learning] compress`)."""
        self.robot = robot
        self.k = k
        self.quorum = server_quorum(q_f, k)
        self.size = size
        self.max_weight = float(max_weight)
        self.max_samples = max_samples
        """The largest sample count the server accepts (`entry_checks.Limits.max_samples`); None: unbounded."""
        self.syncing = False
        self._fresh()

    def reset(self) -> None:
        """Forget what the server said (a rejoining robot); counters are kept."""
        self._fresh()

    def _fresh(self) -> None:
        self.starts: dict[int, FlStart] = {}
        """START messages this robot received (it is a learner of those rounds)."""
        self.learners: dict[int, frozenset[RobotId]] = {}
        """Learners of every round this robot heard of (START or DONE)."""
        self.done: set[int] = set()
        self.max_done = 0
        self.max_started = 0
        self._uplink: list[bytes] = []
        if not hasattr(self, "malformed"):
            self.malformed = 0
            self.unexpected = 0

    # ---------------------------------------------------------------- link

    def receive(self, step: Step, view: View, heard: list[Heard], completed: int) -> None:
        for payload in view.downlink:
            try:
                msg = codec.decode_fl(payload)
            except MessageError as exc:
                self.malformed += 1
                log.warning("dropped a malformed downlink payload: %s", exc)
                continue
            if isinstance(msg, FlStart):
                if self.robot not in msg.learners or msg.weights.size != self.size:
                    self.unexpected += 1
                    log.warning("dropped START of round %d: not for this robot or %d weights (expected %d)",
                                msg.round, msg.weights.size, self.size)
                    continue
                self.starts[msg.round] = msg
                self.learners[msg.round] = frozenset(msg.learners)
                self.max_started = max(self.max_started, msg.round)
            elif isinstance(msg, FlDone):
                self.done.add(msg.round)
                self.learners[msg.round] = frozenset(msg.learners)
                self.max_done = max(self.max_done, msg.round)
            else:
                self.unexpected += 1
                log.warning("dropped a robot message on the downlink: %s", type(msg).__name__)

    def outgoing(self, step: Step, completed: int) -> Outgoing:
        out, self._uplink = tuple(self._uplink), []
        return Outgoing(uplink=out)

    # ---------------------------------------------------------------- the board

    def next_round(self) -> int:
        return max(self.max_done, self.max_started) + 1

    def mark_ready(self, r: int, n_samples: int) -> None:
        self._uplink.append(codec.encode_fl(FlReady(self.robot, r, n_samples)))

    def ready(self, r: int) -> frozenset[RobotId]:
        return self.learners.get(r, frozenset())

    def started(self, r: int) -> bool:
        return r in self.starts or self.complete(r)

    def learning_round(self, marked: int) -> int | None:
        # A START that comes after its round closed (a slow link) still makes this robot learn
        # that round: its late update is rejected by the server and counted, and it re-queues.
        mine = [r for r in self.starts if r >= marked]
        return min(mine) if mine else None

    def base_model(self, r: int) -> np.ndarray | None:
        s = self.starts.get(r)
        return None if s is None else s.weights

    def put_update(self, r: int, update: Update) -> None:
        n, w = int(update.n_samples), np.asarray(update.weights, np.float32)
        packed = None
        if self.compress != "none":  # sign what the server will decode
            packed = codec.encode_weights(w, self.compress)
            w = codec.decode_weights(packed, "own update")
        sig = self.keyring.sign_update(r, n, w) if self.keyring is not None else None
        self._uplink.append(codec.encode_fl(FlUpdate(self.robot, r, n, float(update.val_loss), w, sig, packed)))

    def updates(self, r: int) -> dict[RobotId, Update]:
        return {}

    def refuses(self, update: Update) -> str | None:
        """Why the server would refuse this robot's own update as it decodes it (0 samples: an abstention)."""
        return check_update(codec.roundtrip_weights(update.weights, self.compress), update.n_samples, self.size,
                            self.max_weight, self.max_samples, abstention=True)

    def missing(self, r: int) -> frozenset[RobotId]:
        return frozenset()

    def give_up(self, r: int, missing: frozenset[RobotId]) -> None:
        """The server drops learners; nothing to do here."""

    def newest_complete_round(self) -> int:
        return max(self.max_done, self.max_started - 1)

    def complete(self, r: int) -> bool:
        return r in self.done or r < self.max_started or r <= self.max_done

    def aggregate_round(self, r: int) -> np.ndarray | None:
        return self.base_model(r + 1)

    def rejected(self) -> int:
        return 0

    def summary(self, completed: int) -> dict:
        rounds = {str(r): {"learners": sorted(ls), "learner": self.robot in ls, "complete": self.complete(r),
                           "base": digest(self.starts[r].weights) if r in self.starts else None}
                  for r, ls in sorted(self.learners.items())}
        return {"rounds": rounds, "malformed": self.malformed, "unexpected": self.unexpected}
