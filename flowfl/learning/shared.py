"""Pure results that the replicas of one process share: a round's aggregate and its judgement.

Every replica computes a round's model (`flowfl.learning.fedavg.aggregate` under the run's rule)
and judges its updates (`flowfl.learning.reputation.judge`) from the entries it holds and the
round's base model. Both are pure functions of those inputs, and the inputs are read-only arrays:
an update's weights come from `flowfl.wire.codec.decode_update`, which hands the same object to
every replica of a process that decoded the same payload, and a base model is itself an
aggregate. So a one-process replay, where all K replicas hold the same entries, computes each
round once instead of K times, and a robot process computes it once for its checks, its
aggregate and its report.

`Shared` keys a result by the identity of its inputs and keeps them alive with it, so an id is
never reused while its entry lives, and a hit is checked to be the same objects. A replica whose
inputs are other objects with equal contents misses and computes the same answer itself.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Sequence
from typing import TypeVar

T = TypeVar("T")

#: Results kept per kind (a few rounds of K replicas at once).
SIZE = 64


def rule_key(rule: object) -> Hashable:
    """A key equal for two instances of the same rule with the same parameters (a replay gives
    each replica its own `functools.partial`); the rule object itself if its parameters do not hash."""
    fn = getattr(rule, "func", rule)
    key = (fn, getattr(rule, "args", ()), tuple(sorted((getattr(rule, "keywords", None) or {}).items())))
    try:
        hash(key)
    except TypeError:
        return rule
    return key


class Shared:
    """A small table of pure results keyed by (a tag, the identities of the input objects)."""

    def __init__(self, size: int = SIZE) -> None:
        self.size = size
        self._table: dict[Hashable, tuple[tuple[object, ...], object]] = {}
        self.hits = 0
        self.misses = 0

    def get(self, tag: Hashable, inputs: Sequence[object], compute: Callable[[], T]) -> T:
        """`compute()`, or the result it gave for the same `tag` and the same `inputs` objects."""
        objs = tuple(inputs)
        key = (tag, tuple(map(id, objs)))
        hit = self._table.get(key)
        if hit is not None and all(a is b for a, b in zip(hit[0], objs, strict=True)):
            self.hits += 1
            return hit[1]  # type: ignore[return-value]
        self.misses += 1
        value = compute()
        self._table[key] = (objs, value)
        while len(self._table) > self.size:
            del self._table[next(iter(self._table))]
        return value


AGGREGATES = Shared()
"""Round models of this process (`StigmergyBoard._aggregate`)."""
VERDICTS = Shared()
"""Round judgements of this process (`StigmergyBoard._verdicts`)."""
