"""Virtual stigmergy: the swarm's gossip-based shared memory (paper Section IV-A, "Shared memory").

A replica of a (key -> value) tuple space on each robot, after Pinciroli et al., "Buzz: a
programming language for robot swarms" (virtual stigmergy). Keys are `str`, values opaque
`bytes`. Every entry carries a per-key Lamport timestamp and the id of the robot that wrote it.

The replica is a state-based CRDT: `merge` is the join of a total order on entries (higher
timestamp wins; equal timestamps are a *conflict* settled by a rule, by default the higher writer
id). A replica only ever moves up that order, so replicas that exchange messages converge to the
join of everything written, whatever the order, delays or duplicates of delivery.

Protocol (all messages are broadcast to radio neighbours; the caller moves them):

- `put(key, value)` stamps the entry (local timestamp + 1) and queues a `Put`.
- `get(key)` answers from the local replica at once and queues a `Query` carrying the local
  entry (or none), so that neighbours holding newer data answer with a `Put`.
- `receive(msg)`: a newer entry replaces the local one and is re-broadcast (`Put`); an older
  entry, or a `Query` without entry, is answered with the local entry (`Put`); an equal entry
  is dropped. Malformed messages are counted in `stats().rejects` and dropped; with a `validate`
  hook, a well-formed message whose entry (or queried key) it refuses is counted by reason in
  `invalid()` and dropped before any merge, so it is never stored nor re-broadcast.
- `outgoing()` drains the queue, which keeps one message per key (the newest).

Flooding only happens when something changes or someone asks. A robot that meets new
neighbours (or comes back with an old state) calls `announce()` to push what it holds; the
neighbours answer what they hold newer.

Pruning (`forget`, `prune`) is local: it does not propagate, and a forgotten key comes back if a
neighbour sends it again.

Readers that derive something from the entries under a parent (the barrier's ready list of a
round) cache it against `changed(parent)`, a stamp that moves whenever an entry under that parent
is stored or dropped, and against `layout()`, which moves whenever a parent appears or vanishes.
"""

from __future__ import annotations

from bisect import bisect_left, insort
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

from flowfl.wire.messages import Entry, Put, Query, RobotId, StigmergyMessage

Message = StigmergyMessage

__all__ = [
    "ConflictHook",
    "ConflictLostHook",
    "ConflictRule",
    "Entry",
    "Message",
    "Put",
    "Query",
    "Sign",
    "Stigmergy",
    "StigmergyStats",
    "Validate",
    "higher_writer",
    "merge",
]



ConflictRule = Callable[[Entry, Entry], Entry]
"""Pick the winner of two different entries with equal timestamps; must return one of them."""

ConflictHook = Callable[[str, Entry, Entry], Entry]
"""`on_conflict(key, local, remote) -> winner`, a `ConflictRule` that also sees the key."""

ConflictLostHook = Callable[[str, Entry, Entry], None]
"""`on_conflict_lost(key, lost, winner)`: this robot's own write lost a conflict."""

Sign = Callable[[str, Entry], bytes]
"""`sign(key, entry)` -> the writer's signature of an entry this replica writes (`flowfl.wire.signing`)."""

Validate = Callable[[str, Entry | None], str | None]
"""`validate(key, entry)` -> why a received entry (None: a query without one) is refused, or None.

It must depend on the key and entry only, so that every replica refuses the same entries."""


def higher_writer(a: Entry, b: Entry) -> Entry:
    """Settle a conflict: the higher writer id wins, then (same writer) the greater value."""
    return a if (a.writer, a.value) >= (b.writer, b.value) else b


def merge(a: Entry | None, b: Entry | None, rule: ConflictRule = higher_writer) -> Entry | None:
    """Join two entries of one key: the higher timestamp wins, `rule` settles equal timestamps.

    `merge` is idempotent, commutative and associative as long as `rule` picks its winner by a
    total order on entries (same winner whatever the argument order), as `higher_writer` does.
    """
    if a is None:
        return b
    if b is None or a == b:
        return a
    if a.timestamp != b.timestamp:
        return a if a.timestamp > b.timestamp else b
    winner = rule(a, b)
    if winner != a and winner != b:
        raise ValueError(f"conflict rule returned {winner!r}, neither of {a!r} and {b!r}")
    return winner


@dataclass(frozen=True)
class StigmergyStats:
    """What a replica has done so far (for the viewer and tests)."""

    entries: int
    """Keys held in the local replica."""
    queued: int
    """Messages waiting in the outgoing queue."""
    puts: int
    """Local `put` calls."""
    gets: int
    """Local `get` calls."""
    received: int
    """Well-formed messages received."""
    sent: int
    """Messages drained by `outgoing`."""
    conflicts: int
    """Received entries with the local timestamp but a different writer or value."""
    rejects: int
    """Malformed messages dropped by `receive`."""
    invalid: int = 0
    """Well-formed messages refused by the `validate` hook (by reason: `Stigmergy.invalid`)."""


def _is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _well_formed(msg: object) -> bool:
    """Tell whether `msg` is a `Put` or `Query` whose fields have the right types and ranges."""
    if type(msg) is Put:
        value_ok = isinstance(msg.value, bytes)
    elif type(msg) is Query:
        if msg.value is None:
            return isinstance(msg.key, str)
        value_ok = isinstance(msg.value, bytes)
    else:
        return False
    if not isinstance(msg.sig, bytes):
        return False
    return (
        isinstance(msg.key, str)
        and value_ok
        and _is_int(msg.timestamp)
        and msg.timestamp >= 1
        and _is_int(msg.writer)
    )


class Stigmergy:
    """One robot's replica of the virtual stigmergy.

    `on_conflict(key, local, remote)` replaces the default rule (`higher_writer`); like any
    rule it must pick the same winner whatever the argument order, or replicas may diverge.
    `on_conflict_lost(key, lost, winner)` fires when an entry this robot wrote is replaced in
    its own replica by a conflict winner: at most once per own write.
    `validate(key, entry)` refuses received entries before they are merged (`Validate`).
    `sign(key, entry)` signs every entry `put` writes (`Sign`; None: entries are unsigned);
    received entries keep the signature they came with, and are forwarded with it.
    `entries` restores a replica from an earlier `snapshot()`.
    """

    def __init__(
        self,
        robot: RobotId,
        *,
        on_conflict: ConflictHook | None = None,
        on_conflict_lost: ConflictLostHook | None = None,
        validate: Validate | None = None,
        entries: Mapping[str, Entry] | None = None,
        sign: Sign | None = None,
    ) -> None:
        self.robot = robot
        self._sign = sign
        self._validate = validate
        self._invalid: dict[str, int] = {}
        self._on_conflict = on_conflict
        self._on_conflict_lost = on_conflict_lost
        self._entries: dict[str, Entry] = {}
        # Keys grouped by their parent ("barrier/3/" for "barrier/3/7"): prefix reads in
        # O(keys under it), not O(all keys) — a replica holds thousands after a long run.
        self._by_parent: dict[str, set[str]] = {}
        # Change stamps (one counter for the replica): the last change under each parent, and
        # the last time a parent appeared or vanished; `_sorted_parents` holds them in order.
        self._stamp = 0
        self._changed: dict[str, int] = {}
        self._layout = 0
        self._sorted_parents: list[str] = []
        for key, entry in (entries or {}).items():
            self._store(key, entry)
        self._queue: dict[str, Message] = {}
        self._puts = self._gets = self._received = self._sent = 0
        self._conflicts = self._rejects = 0

    # -- local operations -------------------------------------------------------------------

    def put(self, key: str, value: bytes) -> Entry:
        """Write `value` under `key` with the next local timestamp and queue its broadcast."""
        if not isinstance(key, str) or not isinstance(value, bytes):
            raise TypeError("stigmergy keys are str and values bytes")
        local = self._entries.get(key)
        entry = Entry(value, 1 if local is None else local.timestamp + 1, self.robot)
        if self._sign is not None:
            entry = Entry(entry.value, entry.timestamp, entry.writer, self._sign(key, entry))
        self._store(key, entry)
        self._puts += 1
        self._queue_put(key, entry)
        return entry

    def get(self, key: str) -> Entry | None:
        """Return the local entry for `key` (or None) and queue a query to the neighbours."""
        local = self._entries.get(key)
        self._gets += 1
        if local is None:
            self._queue[key] = Query(key)
        else:
            self._queue[key] = Query(key, local.value, local.timestamp, local.writer, local.sig)
        return local

    def peek(self, key: str) -> Entry | None:
        """Return the local entry for `key` (or None) without asking the neighbours."""
        return self._entries.get(key)

    def announce(self, prefix: str = "") -> int:
        """Queue a `Put` of every local entry under `prefix` (e.g. on meeting new neighbours)."""
        keys = self._keys(prefix)
        entries = self._entries
        for key in keys:
            self._queue_put(key, entries[key])
        return len(keys)

    # -- network ----------------------------------------------------------------------------

    def receive(self, msg: object, relay: bool = True) -> bool:
        """Handle a message from a neighbour; return whether the local replica changed.

        `relay` False: a newer entry is stored but not re-broadcast (the caller decides later,
        `forward`); everything else is as with True."""
        if not _well_formed(msg):
            self._rejects += 1
            return False
        assert isinstance(msg, Put | Query)
        key, remote = msg.key, msg.entry
        local = self._entries.get(key)
        if remote is not None and remote == local:
            # Exactly the entry held (a writer hearing its own entry back, a relay's echo): it was
            # checked when it came in, and merging it changes nothing, so it is not checked again.
            self._received += 1
            return False
        if self._validate is not None:
            why = self._validate(key, remote)
            if why is not None:
                self._invalid[why] = self._invalid.get(why, 0) + 1
                return False
        self._received += 1
        if remote is None:  # a query from a robot that holds nothing
            if local is not None:
                self._queue_put(key, local)
            return False
        if remote == local:
            return False
        conflict = local is not None and local.timestamp == remote.timestamp
        if conflict:
            self._conflicts += 1
        winner = merge(local, remote, self._rule(key))
        if winner == local:  # the sender is behind: answer with what we hold
            assert local is not None
            self._queue_put(key, local)
            return False
        assert winner is not None
        self._store(key, winner)
        if relay:
            self._queue_put(key, winner)
        if conflict and local is not None and local.writer == self.robot and self._on_conflict_lost:
            self._on_conflict_lost(key, local, winner)
        return True

    def receive_known(self, key: str, entry: Entry) -> bool:
        """Take a `Put` of `entry` under `key` again, if the replica holds exactly that entry.

        A received `Put` equal to the local entry changes nothing and answers nothing (see
        `receive`); a caller that remembers an entry it already took in (a flood brings the same
        one from every neighbour) skips decoding and validating it again. Return False, doing
        nothing, when the local entry is another one: the caller then uses `receive`.
        """
        local = self._entries.get(key)
        if local is None or (local is not entry and local != entry):
            return False
        self._received += 1
        return True

    def receive_same(self, key: str, value: bytes, timestamp: int, writer: RobotId) -> bool:
        """`receive_known` for the fields of a decoded `Put` (the codec checked their types),
        without making its `Entry`: a bundle re-broadcast brings a dozen entries mostly held."""
        local = self._entries.get(key)
        if local is None or local.timestamp != timestamp or local.writer != writer or local.value != value:
            return False
        self._received += 1
        return True

    def forward(self, key: str) -> bool:
        """Queue the re-broadcast of the entry held under `key` (one `receive` stored with relay False)."""
        local = self._entries.get(key)
        if local is None:
            return False
        self._queue_put(key, local)
        return True

    def outgoing(self) -> list[Message]:
        """Drain the outgoing queue: one message per key, ordered by key."""
        messages = [self._queue[k] for k in sorted(self._queue)]
        self._queue.clear()
        self._sent += len(messages)
        return messages

    # -- reading and pruning ----------------------------------------------------------------

    def snapshot(self) -> dict[str, Entry]:
        """Return a copy of the local replica, ordered by key."""
        return {k: self._entries[k] for k in sorted(self._entries)}

    def items(self, prefix: str = "") -> dict[str, Entry]:
        """Return the local entries whose key starts with `prefix`, ordered by key."""
        entries = self._entries
        return {k: entries[k] for k in sorted(self._keys(prefix))}

    def parents(self, prefix: str = "") -> list[str]:
        """The parents ("a/b/" of "a/b/c") of local keys that start with `prefix`, sorted."""
        ordered = self._parents_sorted()
        out = []
        for i in range(bisect_left(ordered, prefix), len(ordered)):
            parent = ordered[i]
            if not parent.startswith(prefix):
                break
            out.append(parent)
        return out

    def keys_under(self, parent: str) -> frozenset[str] | set[str]:
        """The local keys whose parent is exactly `parent` ("a/b/"), unordered; do not modify."""
        return self._by_parent.get(parent, _NO_KEYS)

    def changed(self, parent: str) -> int:
        """A stamp of the entries under `parent`: it moves whenever one is stored or dropped.

        Equal stamps at two reads mean no entry whose parent is `parent` changed in between.
        """
        return self._changed.get(parent, 0)

    def layout(self) -> int:
        """A stamp of the set of parents: it moves whenever a parent appears or vanishes."""
        return self._layout

    def _keys(self, prefix: str) -> list[str]:
        """The local keys that start with `prefix`, unordered (through the parent index)."""
        if not prefix or prefix.endswith("/"):
            by_parent = self._by_parent
            return [k for parent in self.parents(prefix) for k in by_parent[parent]]
        return [k for k in self._entries if k.startswith(prefix)]

    def _parents_sorted(self) -> list[str]:
        return self._sorted_parents  # kept sorted as parents appear and vanish

    def _store(self, key: str, entry: Entry) -> None:
        parent = _parent(key)
        self._stamp += 1
        if key not in self._entries:
            siblings = self._by_parent.get(parent)
            if siblings is None:
                self._by_parent[parent] = siblings = set()
                self._layout = self._stamp
                insort(self._sorted_parents, parent)
            siblings.add(key)
        self._entries[key] = entry
        self._changed[parent] = self._stamp

    def forget(self, predicate: Callable[[str], bool]) -> int:
        """Drop the local entries (and queued messages) whose key satisfies `predicate`.

        Local only: neighbours keep their copies, and a forgotten key comes back if one of them
        sends it again. Return the number of entries dropped.
        """
        dropped = [k for k in self._entries if predicate(k)]
        self._drop(dropped)
        for key in [k for k in self._queue if predicate(k)]:
            del self._queue[key]
        return len(dropped)

    def _drop(self, keys: Iterable[str]) -> None:
        for key in keys:
            del self._entries[key]
            parent = _parent(key)
            siblings = self._by_parent[parent]
            siblings.discard(key)
            self._stamp += 1
            self._changed[parent] = self._stamp
            if not siblings:
                del self._by_parent[parent]
                del self._changed[parent]  # `changed` answers 0 for it, as before it existed
                self._layout = self._stamp
                ordered = self._sorted_parents
                del ordered[bisect_left(ordered, parent)]

    def prune(self, prefixes: str | Iterable[str]) -> int:
        """Forget, locally, every key starting with one of `prefixes`; return how many.

        Prefixes that end with "/" are found through the parent index (the keys under the
        parents that start with them), not by a look at every key."""
        starts = (prefixes,) if isinstance(prefixes, str) else tuple(prefixes)
        if not all(p.endswith("/") for p in starts):
            return self.forget(lambda key: key.startswith(starts))
        dropped = list(dict.fromkeys(k for p in starts for k in self._keys(p)))
        self._drop(dropped)
        for key in [k for k in self._queue if k.startswith(starts)]:
            del self._queue[key]
        return len(dropped)

    def stats(self) -> StigmergyStats:
        """Return a frozen snapshot of the counters."""
        return StigmergyStats(
            entries=len(self._entries),
            queued=len(self._queue),
            puts=self._puts,
            gets=self._gets,
            received=self._received,
            sent=self._sent,
            conflicts=self._conflicts,
            rejects=self._rejects,
            invalid=sum(self._invalid.values()),
        )

    def invalid(self) -> dict[str, int]:
        """Received messages refused by the `validate` hook, by reason (sorted)."""
        return dict(sorted(self._invalid.items()))

    # -- internals --------------------------------------------------------------------------

    def _queue_put(self, key: str, entry: Entry) -> None:
        self._queue[key] = Put(key, entry.value, entry.timestamp, entry.writer, entry.sig)

    def _rule(self, key: str) -> ConflictRule:
        hook = self._on_conflict
        if hook is None:
            return higher_writer
        return lambda local, remote: hook(key, local, remote)


_NO_KEYS: frozenset[str] = frozenset()


def _parent(key: str) -> str:
    """"a/b/c" -> "a/b/"; a key without "/" has the parent ""."""
    cut = key.rfind("/")
    return key[: cut + 1]
