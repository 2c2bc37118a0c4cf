"""The Flow-FL board: rounds' shared state in one robot's virtual-stigmergy replica (Section IV-A).

The ready list of round r is the set of barrier keys `barrier/{r}/{robot}` the replica holds
(Algorithm 1); learners share `weights/{r}/{robot}` (weights, sample count, validation loss).
A round has started here when the replica holds quorum = round(q_F * K) ready robots; it is
complete when the replica holds the weights of every robot of its ready list. The base model of
round r is the FedAvg of round r-1's valid updates in the replica.

Anti-entropy (robots move, so a flood can miss a robot that was out of range): on meeting a new
neighbour a robot re-broadcasts the ready list of the open round, and every `ANNOUNCE_PERIOD`
steps those of the last `RECENT_ROUNDS` complete rounds; a robot missing a learner's weights of
a recent round, or behind on a round, asks for the keys it lacks (stigmergy `get`) every
`QUERY_PERIOD` steps.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np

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
from flowfl.core.scheduling import Outgoing, Update, digest
from flowfl.core.stigmergy import Put, Query, Stigmergy
from flowfl.errors import MessageError
from flowfl.wire import codec
from flowfl.wire.messages import Packet, RobotId, Step, View

log = logging.getLogger("flowfl.learning")

#: Steps between two rounds of queries for missing keys.
QUERY_PERIOD = 10
#: Steps between two re-broadcasts of the ready lists of the recent complete rounds.
ANNOUNCE_PERIOD = 50
#: How many complete rounds back a robot keeps repairing (ready lists, missing weights).
RECENT_ROUNDS = 3


class StigmergyBoard:
    """A robot's Flow-FL board over its own virtual-stigmergy replica."""

    TAG = codec.TAG_VS

    def __init__(self, robot: RobotId, k: int, q_f: float, size: int) -> None:
        self.robot = robot
        self.k = k
        self.quorum = quorum_for(q_f, k)
        self.size = size
        self.vs = Stigmergy(robot)
        self.barrier = Barrier(self.vs)
        self._neighbours: frozenset[int] = frozenset()
        self._neighbour_views: tuple = ()
        """The `view.neighbours` that `_neighbours` was read from (a replay passes the same one)."""
        self._complete: tuple[int, int, int, bool] = (0, -1, -1, False)
        """(round, barrier stamp, weights stamp, complete) of the last `complete` answer."""
        self.decode: Callable[[bytes], Put | Query] = codec.decode_vs
        """Payload -> message; a replay shares one cached decoder among all K boards."""
        self.malformed = 0
        self.rejected_updates = 0
        self.rejections: dict[str, int] = {}

    # ---------------------------------------------------------------- radio

    def receive(self, step: Step, view: View, inbox: list[Packet], completed: int) -> None:
        if inbox:
            seen: set[bytes] = set()
            for p in inbox:
                if p.payload in seen:
                    continue  # the same entry from another neighbour: receiving it again is a no-op
                seen.add(p.payload)
                try:
                    msg = self.decode(p.payload)
                except MessageError as exc:
                    self.malformed += 1
                    log.warning("dropped a malformed stigmergy payload from robot %d: %s", p.sender, exc)
                    continue
                self.vs.receive(msg)
        if view.neighbours is self._neighbour_views:
            neighbours = self._neighbours
        else:
            neighbours = frozenset(n.id for n in view.neighbours)
            self._neighbour_views = view.neighbours
        if neighbours - self._neighbours:
            self.vs.announce(barrier_prefix(completed + 1))
        if step % ANNOUNCE_PERIOD == 0:
            for r in range(max(1, completed - RECENT_ROUNDS + 1), completed + 1):
                self.vs.announce(barrier_prefix(r))
        self._neighbours = neighbours

    def outgoing(self, step: Step, completed: int) -> Outgoing:
        if step % QUERY_PERIOD == 0:
            self._ask_for_missing(completed)
        return Outgoing(radio=tuple(codec.encode_vs(m) for m in self.vs.outgoing()))

    def _ask_for_missing(self, completed: int) -> None:
        """Query the keys this replica lacks: learners' weights, ready lists of rounds it is behind on."""
        r = completed + 1
        for q in range(max(1, r - RECENT_ROUNDS), r + 1):
            ready_q = self.barrier.ready(q)
            if len(ready_q) >= self.quorum:
                for j in sorted(ready_q):
                    if self.vs.peek(weights_key(q, j)) is None:
                        self.vs.get(weights_key(q, j))
        if self.barrier.last_known_round() > r:
            ready = self.barrier.ready(r)
            for j in range(self.k):
                if j not in ready:
                    self.vs.get(barrier_key(r, j))

    # ---------------------------------------------------------------- the board

    def next_round(self) -> int:
        # The round after the newest one this replica saw reach its quorum: a robot that knows a
        # round has started does not join it late.
        return self.barrier.next_round(self.quorum)

    def mark_ready(self, r: int, n_samples: int) -> None:
        self.barrier.mark_ready(r)

    def ready(self, r: int) -> frozenset[RobotId]:
        return self.barrier.ready(r)

    def started(self, r: int) -> bool:
        return self.barrier.reached(r, self.quorum)

    def learning_round(self, marked: int) -> int | None:
        # Every robot of a round's ready list is a learner of it, late markers included.
        return marked if self.started(marked) else None

    def base_model(self, r: int) -> np.ndarray | None:
        return self.aggregate_round(r - 1)

    def put_update(self, r: int, update: Update) -> None:
        self.vs.put(weights_key(r, self.robot),
                    codec.encode_update(update.n_samples, update.val_loss, update.weights))

    def complete(self, r: int) -> bool:
        ready = self.barrier.ready(r)
        wprefix = weights_prefix(r)
        stamps = (self.vs.changed(barrier_prefix(r)), self.vs.changed(wprefix))
        last = self._complete
        if last[0] == r and last[1:3] == stamps:
            return last[3]
        held = self.vs.keys_under(wprefix)
        done = all(weights_key(r, j) in held for j in ready)
        self._complete = (r, *stamps, done)
        return done

    def updates(self, r: int) -> dict[RobotId, Update]:
        """The decodable updates of round r in this replica (validity is checked by `aggregate`)."""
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
            out[parsed[1]] = Update(w, n, loss)
        return out

    def aggregate_round(self, r: int) -> np.ndarray | None:
        """FedAvg of round r's valid updates in this replica (None if there is none)."""
        if r < 1:
            return None
        ups = self.updates(r)
        res = aggregate({j: (u.weights, u.n_samples) for j, u in ups.items()}, self.size)
        for j, reason in res.rejected.items():
            self._reject(f"update of robot {j} in round {r}: {reason}")
        return res.weights

    def _reject(self, reason: str) -> None:
        self.rejected_updates += 1
        n = self.rejections.get(reason, 0) + 1
        self.rejections[reason] = n
        if n == 1:
            log.warning("rejected %s", reason)

    def rejected(self) -> int:
        return self.rejected_updates

    def summary(self, completed: int) -> dict:
        rounds = {}
        for r, ready in self.barrier.rounds().items():
            w = self.aggregate_round(r) if r <= completed else None
            rounds[str(r)] = {"ready": sorted(ready), "complete": r <= completed,
                              "aggregate": digest(w) if w is not None else None}
        return {"rounds": rounds, "rejected_updates": self.rejected_updates, "malformed": self.malformed,
                "stigmergy": self.vs.stats().__dict__}
