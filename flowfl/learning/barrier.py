"""Data-driven barrier on the virtual stigmergy (paper Section IV-A, Algorithm 1).

A robot that has collected its *quota* of samples marks itself ready for a round. Following
Buzz's barrier idiom, each robot writes its own key `barrier/{round}/{robot}` (value `READY`), so
barrier writes never conflict and the ready list of a round is the set of such keys a replica
holds; flooding them is Algorithm 1's `on_barrier_update`. A round is *reached* on a robot when
its replica holds at least `quorum` ready robots.

- Learners: every robot that marked ready for a round is a learner of that round (a robot that
  marks ready late, before it heard the quorum was reached, still learns in that round).
- Current round: a robot knows the swarm's current round as the highest round whose barrier
  holds a quorum in its replica (0 before the first round). Non-learners learn of the round
  advancing this way, from the flooded barrier keys; a robot that reaches its quota marks ready
  for `next_round` = current round + 1. Rounds are numbered from 1.

Every stigmergy key flowfl uses (barrier, model weights, and the drop lists of learners given
up on, `flowfl.learning.stigmergy_board`) is built and parsed here.

The barrier is read every control step (has the round started, which round is current), so it
caches each round's ready list and the known rounds against the replica's change stamps
(`Stigmergy.changed`, `Stigmergy.layout`): a read costs O(1) until a key under the round's prefix
changes, and the ready list is then recomputed from that round's keys only.
"""

from __future__ import annotations

import functools
from decimal import ROUND_HALF_UP, Decimal

from flowfl.learning.stigmergy import Stigmergy
from flowfl.wire.messages import RobotId

__all__ = [
    "BARRIER",
    "DROP",
    "NO_ROUND",
    "READY",
    "WEIGHTS",
    "Barrier",
    "barrier_key",
    "barrier_prefix",
    "decode_drop",
    "drop_key",
    "drop_prefix",
    "encode_drop",
    "parse_barrier_key",
    "parse_drop_key",
    "parse_weights_key",
    "quorum_for",
    "round_of_key",
    "weights_key",
    "weights_prefix",
]

BARRIER = "barrier"
WEIGHTS = "weights"
DROP = "drop"
READY = b"1"
"""Value of a barrier key: the writer is ready for that round."""
NO_ROUND = 0
"""The current round before any quorum was reached."""


# -- keys -----------------------------------------------------------------------------------


def _check(round: int, robot: RobotId | None = None) -> None:
    if isinstance(round, bool) or not isinstance(round, int) or round < 1:
        raise ValueError(f"rounds are ints >= 1, got {round!r}")
    if robot is not None and (isinstance(robot, bool) or not isinstance(robot, int) or robot < 0):
        raise ValueError(f"robot ids are ints >= 0, got {robot!r}")


def _made(kind: str, round: int, robot: RobotId | None = None) -> str:
    """The key "kind/round/robot" (robot None: the prefix "kind/round/"); ValueError unless round
    is an int >= 1 and robot an int >= 0. Plain ints take the cached path: keys are made at every step."""
    if type(round) is int and round >= 1 and (robot is None or (type(robot) is int and robot >= 0)):
        return _key(kind, round, robot)
    _check(round, robot)
    return _key(kind, int(round), None if robot is None else int(robot))


@functools.lru_cache(maxsize=1 << 14)
def _key(kind: str, round: int, robot: RobotId | None) -> str:
    return f"{kind}/{round}/" if robot is None else f"{kind}/{round}/{robot}"


def barrier_prefix(round: int) -> str:
    """Return the prefix of the barrier keys of `round`."""
    return _made(BARRIER, round)


def barrier_key(round: int, robot: RobotId) -> str:
    """Return the key `robot` writes to mark itself ready for `round`."""
    return _made(BARRIER, round, robot)


def weights_prefix(round: int) -> str:
    """Return the prefix of the weight keys learners write at the end of `round`."""
    return _made(WEIGHTS, round)


def weights_key(round: int, robot: RobotId) -> str:
    """Return the key under which learner `robot` shares its weights of `round`."""
    return _made(WEIGHTS, round, robot)


def drop_prefix(round: int) -> str:
    """Return the prefix of the drop keys of `round` (learners given up on, `flowfl.learning.stigmergy_board`)."""
    return _made(DROP, round)


def drop_key(round: int, robot: RobotId) -> str:
    """Return the key under which `robot` lists the learners of `round` it gave up waiting for."""
    return _made(DROP, round, robot)


def encode_drop(robots: frozenset[RobotId] | set[RobotId]) -> bytes:
    """The value of a drop key: the dropped robot ids, ascending, comma-separated ASCII."""
    if not robots:
        raise ValueError("a drop entry names at least one robot")
    return ",".join(str(r) for r in sorted(robots)).encode("ascii")


def decode_drop(value: bytes) -> frozenset[RobotId] | None:
    """Parse a drop value (canonical form only: ascending, no repeats); None if it is not one."""
    if not isinstance(value, bytes) or not value or len(value) > 1 << 16:
        return None
    try:
        parts = value.decode("ascii").split(",")
    except UnicodeDecodeError:
        return None
    ids = [_parse_natural(p) for p in parts]
    if any(i is None for i in ids) or ids != sorted(set(ids)):
        return None
    return frozenset(ids)  # type: ignore[arg-type]


def _parse_natural(text: str) -> int | None:
    """Parse a canonical decimal natural number ("0", "12"; not "012", "+1", " 1")."""
    if not text.isascii() or not text.isdigit() or (len(text) > 1 and text[0] == "0"):
        return None
    return int(text)


def _parse(key: str, kind: str) -> tuple[int, RobotId] | None:
    if not isinstance(key, str):
        return None
    parsed = _split(key)
    if parsed is None or parsed[0] != kind:
        return None
    return parsed[1]


@functools.lru_cache(maxsize=1 << 14)
def _split(key: str) -> tuple[str, tuple[int, RobotId]] | None:
    """(kind, (round, robot)) of a key "kind/round/robot", or None; parsed once per key (a
    replica parses the keys it holds and hears at every step)."""
    parts = key.split("/")
    if len(parts) != 3:
        return None
    round, robot = _parse_natural(parts[1]), _parse_natural(parts[2])
    if round is None or robot is None or round < 1:
        return None
    return parts[0], (round, robot)


def parse_barrier_key(key: str) -> tuple[int, RobotId] | None:
    """Return (round, robot) of a barrier key, or None if `key` is not one."""
    return _parse(key, BARRIER)


def parse_weights_key(key: str) -> tuple[int, RobotId] | None:
    """Return (round, robot) of a weights key, or None if `key` is not one."""
    return _parse(key, WEIGHTS)


def parse_drop_key(key: str) -> tuple[int, RobotId] | None:
    """Return (round, robot) of a drop key, or None if `key` is not one."""
    return _parse(key, DROP)


def round_of_key(key: str) -> int | None:
    """Return the round of a barrier, weights or drop key, or None for any other key."""
    parsed = parse_barrier_key(key) or parse_weights_key(key) or parse_drop_key(key)
    return None if parsed is None else parsed[0]


# -- quorum ---------------------------------------------------------------------------------


def quorum_for(q_f: float, k: int) -> int:
    """Return the quorum: max(1, round(q_F * K)), rounding halves up (not Python's banker's).

    The product is taken in decimal on `q_f`'s shortest repr, so that 0.29 * 50 gives 15 (in
    binary floating point the product is 14.4999...).
    """
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"the swarm size K is an int >= 1, got {k!r}")
    if not 0.0 <= q_f <= 1.0:
        raise ValueError(f"the quorum fraction q_F is in [0, 1], got {q_f!r}")
    product = Decimal(repr(float(q_f))) * k
    return max(1, int(product.quantize(Decimal(1), rounding=ROUND_HALF_UP)))


# -- barrier --------------------------------------------------------------------------------


class Barrier:
    """Algorithm 1's barrier, read from and written to one robot's stigmergy replica."""

    def __init__(self, stigmergy: Stigmergy) -> None:
        self.stigmergy = stigmergy
        # round -> (its prefix, `changed` stamp of the prefix, ready robots at that stamp)
        self._ready: dict[int, tuple[str, int, frozenset[RobotId]]] = {}
        # (`layout` stamp, known rounds ascending at that stamp)
        self._known: tuple[int, tuple[int, ...]] = (-1, ())
        self._parsed: dict[str, int | None] = {}
        """Barrier parent -> its round (None: not a round's), parsed once."""

    @property
    def robot(self) -> RobotId:
        """Return the id of the robot owning the replica."""
        return self.stigmergy.robot

    def mark_ready(self, round: int) -> bool:
        """Mark this robot ready for `round` (Algorithm 1's barrier_ready); False if it was."""
        key = barrier_key(round, self.robot)
        local = self.stigmergy.peek(key)
        if local is not None and local.value == READY and local.writer == self.robot:
            return False
        self.stigmergy.put(key, READY)
        return True

    def ready(self, round: int) -> frozenset[RobotId]:
        """Return the robots the local replica holds as ready for `round` (the learners)."""
        cached = self._ready.get(round) if type(round) is int else None
        if cached is not None:
            prefix, stamp, robots = cached
            if self.stigmergy.changed(prefix) == stamp:
                return robots
        else:
            prefix = barrier_prefix(round)
        vs = self.stigmergy
        stamp = vs.changed(prefix)
        found = set()
        for key in vs.keys_under(prefix):
            parsed = parse_barrier_key(key)
            if parsed is not None:
                entry = vs.peek(key)
                if entry is not None and entry.value == READY:
                    found.add(parsed[1])
        robots = frozenset(found)
        self._ready[round] = (prefix, stamp, robots)
        return robots

    def reached(self, round: int, quorum: int) -> bool:
        """Tell whether the local replica holds at least `quorum` robots ready for `round`."""
        return len(self.ready(round)) >= quorum

    def rounds(self) -> dict[int, frozenset[RobotId]]:
        """Return every round the local replica holds barrier keys for, with its ready robots."""
        found: dict[int, set[RobotId]] = {}
        for key, entry in self.stigmergy.items(f"{BARRIER}/").items():
            parsed = parse_barrier_key(key)
            if parsed is not None and entry.value == READY:
                found.setdefault(parsed[0], set()).add(parsed[1])
        return {r: frozenset(found[r]) for r in sorted(found)}

    def known_rounds(self) -> list[int]:
        """The rounds the local replica holds barrier keys for, ascending (cheap: no entry read)."""
        return list(self._known_rounds())

    def last_known_round(self) -> int:
        """The highest round the local replica holds barrier keys for, or NO_ROUND."""
        rounds = self._known_rounds()
        return rounds[-1] if rounds else NO_ROUND

    def _known_rounds(self) -> tuple[int, ...]:
        layout = self.stigmergy.layout()
        if self._known[0] != layout:
            out = []
            parsed_of = self._parsed
            for parent in self.stigmergy.parents(f"{BARRIER}/"):
                r = parsed_of.get(parent, -1)
                if r == -1:  # a parent seen for the first time: parse it once
                    parsed = parse_barrier_key(parent + "0")
                    parsed_of[parent] = r = parsed[0] if parsed is not None else None
                if r is not None:
                    out.append(r)
            self._known = (layout, tuple(sorted(out)))
        return self._known[1]

    def current_round(self, quorum: int) -> int:
        """Return the highest round whose quorum the local replica holds, or NO_ROUND."""
        for r in reversed(self._known_rounds()):
            if len(self.ready(r)) >= quorum:
                return r
        return NO_ROUND

    def next_round(self, quorum: int) -> int:
        """Return the round a robot that reaches its quota now marks itself ready for."""
        return self.current_round(quorum) + 1

    def prune_before(self, round: int) -> int:
        """Forget, locally, the barrier and weight keys of rounds before `round`.

        Keep `round` at most the current round, or the current round is lost with its keys.
        """
        for r in [r for r in self._ready if r < round]:
            del self._ready[r]
        return self.stigmergy.forget(lambda key: _older(key, round))


def _older(key: str, round: int) -> bool:
    r = round_of_key(key)
    return r is not None and r < round
