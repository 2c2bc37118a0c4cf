"""Model aggregation: FedAvg (McMahan et al., 2017), as the paper uses it (Section IV-A).

The new global weights are the average of the learners' flat weight vectors, each weighted by the
number of samples n_k it trained on; the federated loss is the same weighted mean of the
learners' losses (Eq. 2). Pure numpy: the server and every Flow-FL learner call the same code.

A learner never averages what it cannot trust: `aggregate` checks each update first
(`flowfl.learning.update_check.check_update`: size, dtype, finite, magnitude, a positive and
bounded sample count) and counts the rejects with a reason instead of raising.
`aggregate` then applies the run's aggregation rule (`[learning] aggregate`, an
`flowfl.learning.plugins.AggregationRule`); FedAvg is the built-in "fedavg", `fedavg_rule`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from numbers import Integral, Real
from types import MappingProxyType

import numpy as np

from flowfl.learning.plugins import AggregationRule, RoundUpdate
from flowfl.learning.update_check import BAD_SHAPE, DEFAULT_MAX_WEIGHT, WEIGHT_DTYPE, check_update
from flowfl.wire.messages import RobotId


def fedavg(updates: Sequence[tuple[np.ndarray, int]]) -> np.ndarray:
    """Average flat weight vectors weighted by sample counts (float64 sums, float32 result).

    The updates are summed in a canonical order (by count, then by bytes), so the result is
    bit-identical whatever order they arrived in: every robot holding the same set of updates
    computes the same global weights. Raise ValueError on no update, mismatched shapes, a
    negative count or a zero total; `aggregate` is the checked entry point.
    """
    if not updates:
        raise ValueError("fedavg needs at least one update")
    shape = np.shape(updates[0][0])
    arrays: list[tuple[int, bytes, np.ndarray]] = []
    for weights, n in updates:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != shape:
            raise ValueError(f"update of shape {w.shape} does not match {shape}")
        if n < 0:
            raise ValueError(f"negative sample count {n}")
        arrays.append((int(n), w.tobytes(), w))
    total = sum(n for n, _, _ in arrays)
    if total <= 0:
        raise ValueError("the sample counts sum to zero")
    arrays.sort(key=lambda t: (t[0], t[1]))
    acc = np.zeros(shape, dtype=np.float64)
    for n, _, w in arrays:
        acc += n * w
    return (acc / total).astype(WEIGHT_DTYPE)


def fedavg_rule(updates: Sequence[RoundUpdate], base: np.ndarray | None) -> np.ndarray:
    """The built-in aggregation rule "fedavg": `fedavg` of the updates; the base model is unused."""
    return fedavg([(u.weights, u.n_samples) for u in updates])


def check_aggregate(weights: object, size: int) -> str | None:
    """Return why an aggregation rule's result breaks its contract, or None if it is sound.

    The result is held to an update's weight checks (`check_update`: a flat float32 vector of
    `size`, finite), not to `max_weight`: a rule may move the model past the bound of its inputs
    (centred clipping adds the changes to the base), and the next round's updates are checked.
    """
    why = check_update(weights, 1, size, max_weight=math.inf)
    if why is None:
        return None
    if why != BAD_SHAPE:
        return "it returned NaN or infinite values"
    if not isinstance(weights, np.ndarray):
        return f"it returned a {type(weights).__name__}, not a numpy array"
    if weights.dtype != WEIGHT_DTYPE:
        return f"it returned dtype {weights.dtype}, expected {WEIGHT_DTYPE}"
    return f"it returned shape {weights.shape}, expected ({size},) (the size of the updates)"


@dataclass(frozen=True)
class AggregateResult:
    """What a learner made of the updates it held."""

    weights: np.ndarray | None
    """The averaged flat weights, or None if no update was valid."""
    used: tuple[RobotId, ...]
    """Ids of the updates averaged, sorted."""
    rejected: Mapping[RobotId, str] = field(default_factory=lambda: MappingProxyType({}))
    """Id -> reason, for every update left out (read-only)."""
    total_samples: int = 0
    """Sum of the sample counts of the used updates."""


def aggregate(
    updates: Mapping[RobotId, tuple[np.ndarray, int]], expected_size: int, max_weight: float = DEFAULT_MAX_WEIGHT,
    rule: AggregationRule = fedavg_rule, base: np.ndarray | None = None, max_samples: int | None = None,
) -> AggregateResult:
    """Check each robot's update (`check_update`, a positive count of at most `max_samples`; None:
    unbounded) and aggregate the sound ones with `rule` (FedAvg by default).

    Never raise on a bad update. `base` is the round's base model, passed to `rule`. A result
    that breaks the rule's contract (`check_aggregate`) raises ValueError: the rule is broken,
    and `flowfl.learning.plugin_checks` refuses one that breaks it on its probe before a run.
    """
    good: list[tuple[RobotId, np.ndarray, int]] = []
    rejected: dict[RobotId, str] = {}
    for robot in sorted(updates):
        try:
            weights, n_samples = updates[robot]
        except (TypeError, ValueError):
            rejected[robot] = "update is not a (weights, sample count) pair"
            continue
        reason = check_update(weights, n_samples, expected_size, max_weight, max_samples)
        if reason is None:
            good.append((robot, weights, int(n_samples)))
        else:
            rejected[robot] = reason
    weights = None
    if good:
        weights = rule(tuple(RoundUpdate(robot, w, n) for robot, w, n in good), base)
        why = check_aggregate(weights, expected_size)
        if why is not None:
            raise ValueError(f"the aggregation rule {getattr(rule, '__qualname__', rule)} broke its contract: {why}")
    return AggregateResult(
        weights=weights,
        used=tuple(robot for robot, _, _ in good),
        rejected=MappingProxyType(rejected),
        total_samples=sum(n for _, _, n in good),
    )


def federated_loss(losses: Sequence[tuple[float, int]]) -> float:
    """Return the paper's Eq. 2: sum_k (n_k / n) * L_k over (loss L_k, sample count n_k) pairs.

    Pairs with n_k = 0 carry no weight and are skipped even if their loss is NaN (a learner
    without validation samples). Return NaN if no pair has a positive count; raise ValueError on
    a negative count.
    """
    total = 0
    terms: list[float] = []
    for loss, n in losses:
        if not isinstance(loss, Real) or isinstance(n, bool) or not isinstance(n, Integral):
            raise ValueError(f"expected (float loss, int count), got ({loss!r}, {n!r})")
        if n < 0:
            raise ValueError(f"negative sample count {n}")
        if n > 0:
            total += int(n)
            terms.append(int(n) * float(loss))
    if total == 0:
        return float("nan")
    return math.fsum(terms) / total
