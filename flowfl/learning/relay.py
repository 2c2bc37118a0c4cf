"""What a Flow-FL board remembers to relay cheaply: payloads it took in, and the pruned relay's decision.

Two helpers of `flowfl.learning.stigmergy_board`, pure and per replica:

- `KnownPayloads`: a flood brings the same payload from every neighbour, step after step. A
  received `Put` or `Bundle` whose every entry the replica now holds is remembered (payload ->
  its (key, entry) pairs, the oldest forgotten past a byte budget); heard again while the replica
  still holds each entry, it is taken in again without being decoded or checked, which changes
  nothing but the replica's counters (`Stigmergy.receive_known`).
- `PrunedRelay` (`[learning] relay = "pruned"`, the board's "Pruned relay"): one step's neighbour
  lists, keyed by the radio's sender, and the new weights held back; a held entry is re-broadcast
  only if one of this robot's neighbours was a neighbour of none of the robots it came from.
"""

from __future__ import annotations

from collections.abc import Iterable

from flowfl.learning.stigmergy import Entry, Put, Stigmergy
from flowfl.wire.messages import RobotId

#: Bytes of received payloads a board remembers, to skip decoding the ones it holds.
KNOWN_BYTES = 2 * 1024 * 1024

Held = tuple[tuple[str, Entry], ...]
"""The (key, entry) pairs of a remembered payload, entries as the replica holds them."""


class KnownPayloads:
    """Received payloads whose every entry the replica took in, oldest first, within `max_bytes`."""

    def __init__(self, max_bytes: int = KNOWN_BYTES) -> None:
        self.max_bytes = max_bytes
        self._held: dict[bytes, Held] = {}
        self._bytes = 0

    def __len__(self) -> int:
        return len(self._held)

    def take_again(self, payload: bytes, vs: Stigmergy) -> bool:
        """Take a remembered payload in again if `vs` still holds each of its entries; False: decode it."""
        held = self._held.get(payload)
        if held is None:
            return False
        if len(held) == 1:
            return vs.receive_known(*held[0])
        if not all(vs.peek(k) == e for k, e in held):
            return False
        for k, e in held:  # each taken again: a no-op but for the counters
            vs.receive_known(k, e)
        return True

    def remember(self, payload: bytes, vs: Stigmergy, puts: Iterable[Put]) -> None:
        """Remember `payload` (carrying `puts`) if `vs` now holds every one of their entries."""
        if payload in self._held:
            return
        pairs = []
        for put in puts:
            held = vs.peek(put.key)
            if held is None or held.timestamp != put.timestamp or held.writer != put.writer or held.value != put.value:
                return  # refused, or older than what is held: decoded and answered again next time
            pairs.append((put.key, held))
        self._held[payload] = tuple(pairs)
        self._bytes += len(payload)
        while self._bytes > self.max_bytes:
            oldest = next(iter(self._held))
            del self._held[oldest]
            self._bytes -= len(oldest)


class PrunedRelay:
    """One step of the pruned relay: the neighbour lists heard and the new weights held back."""

    def __init__(self) -> None:
        self.lists: dict[RobotId, frozenset[RobotId]] = {}
        """Sender -> its neighbours, as its list of this step says."""
        self.held_back: list[tuple[str, tuple[RobotId, ...]]] = []
        """(key, senders) of the new weights not re-broadcast yet."""

    def hear(self, senders: tuple[RobotId, ...], neighbours: tuple[RobotId, ...]) -> None:
        """A `NeighbourList` came from `senders` (the radio says who sent it)."""
        ids = frozenset(neighbours)
        for sender in senders:
            self.lists[sender] = ids

    def hold(self, key: str, senders: tuple[RobotId, ...]) -> None:
        """New weights under `key` came from `senders`: decide at the step's end."""
        self.held_back.append((key, senders))

    def to_forward(self, neighbours: frozenset[RobotId]) -> tuple[list[str], int]:
        """(keys to re-broadcast, how many held entries every neighbour already heard)."""
        out = [key for key, senders in self.held_back if not covered(neighbours, senders, self.lists)]
        return out, len(self.held_back) - len(out)


def covered(neighbours: frozenset[RobotId], senders: tuple[RobotId, ...],
            lists: dict[RobotId, frozenset[RobotId]]) -> bool:
    """Whether every one of `neighbours` heard one of `senders` (by the senders' neighbour lists)."""
    reached: set[RobotId] = set(senders)
    for s in senders:
        ids = lists.get(s)
        if ids is None:
            return False
        reached |= ids
    return neighbours <= reached
