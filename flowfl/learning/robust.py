"""Robust aggregation rules: built-in choices for `[learning] aggregate` besides FedAvg.

Each is an `flowfl.learning.plugins.AggregationRule`, registered by name in
`flowfl.config.AGGREGATE_RULES` like FedAvg, and held to the same contract (docs/plugins.md):
a pure function of the round's updates and base model, the same bits whatever order the updates
come in (they are put in a canonical order here, robot id then sample count then bytes, whatever
order they arrive in), float64 arithmetic, a flat float32 result. Pure numpy.

- "median": the coordinate-wise median of the updates' weights. Unweighted: a learner counts
  once whatever its sample count (a weighted median would let one learner that claims many
  samples pick every coordinate).
- "trimmed_mean": per coordinate, drop the `k = floor(trim * n)` smallest and the k largest of the
  n updates' values and average the rest, unweighted (`[learning] trim`, in [0, 0.5), so at
  least one value is left). With few updates k is 0 and the rule is the plain unweighted mean:
  at trim 0.2 a round needs 5 updates before one value is dropped at each end.
- "clip": centred clipping. Each learner's change to the base model, `w - base`, is scaled down
  to an L2 norm of at most tau, then the changes are averaged weighted by sample counts (as
  FedAvg) and added to the base. tau is `[learning] clip_norm` if > 0, else the median of the
  round's change norms (so at least half the learners are never clipped, and the radius follows
  how far honest learners move as training goes on).
- "balance": a filter by distance to the base model. An update is accepted if
  `||w - base|| <= balance_gamma * ||base||` (`[learning] balance_gamma`), and the round's model
  is FedAvg (`flowfl.learning.fedavg.fedavg`) of the accepted ones, bit for bit FedAvg when all
  pass. If none passes, the round's model is the base model: the round changes nothing. (Around
  a base of norm 0 only an update equal to it passes.)

The base model is the same in every Flow-FL replica and in the FL server, so clipping and
filtering against it keep replicas in agreement. A rule is called with `base=None` where the
caller does not hold it (the first round a rejoining Flow-FL replica adopts); "clip" and
"balance" then use the coordinate-wise median of the updates as their reference instead (it
needs no base and resists a minority of outliers): "clip" clips the changes to it and adds their
average back to it; "balance" accepts by distance to it and, if none passes, returns it.
"median" and "trimmed_mean" do not use the base.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from flowfl.config import LearningSection
from flowfl.learning.fedavg import WEIGHT_DTYPE, fedavg
from flowfl.learning.plugins import RoundUpdate

#: Default `[learning] trim`: the fraction of updates dropped at each end, per coordinate.
DEFAULT_TRIM = LearningSection.trim
#: Default `[learning] balance_gamma` (`LearningSection.balance_gamma` says why this value).
DEFAULT_BALANCE_GAMMA = LearningSection.balance_gamma


def _canonical(updates: Sequence[RoundUpdate]) -> list[RoundUpdate]:
    """The updates in an order that does not depend on the order they came in."""
    return sorted(updates, key=lambda u: (int(u.robot), int(u.n_samples), np.asarray(u.weights).tobytes()))


def _stack(updates: Sequence[RoundUpdate]) -> tuple[np.ndarray, np.ndarray]:
    """(n, size) float64 weights and (n,) int sample counts, in the canonical order."""
    if not updates:
        raise ValueError("an aggregation rule needs at least one update")
    ordered = _canonical(updates)
    w = np.stack([np.asarray(u.weights, dtype=np.float64) for u in ordered])
    return w, np.array([int(u.n_samples) for u in ordered], dtype=np.int64)


def _weighted_mean(rows: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Sum of count * row over the rows in their (canonical) order, over the total count."""
    acc = np.zeros(rows.shape[1], dtype=np.float64)
    for n, row in zip(counts, rows, strict=True):
        acc += int(n) * row
    return acc / int(counts.sum())


def median_rule(updates: Sequence[RoundUpdate], base: np.ndarray | None) -> np.ndarray:
    """The built-in rule "median": the coordinate-wise median of the weights, unweighted; base unused."""
    w, _ = _stack(updates)
    return np.median(w, axis=0).astype(WEIGHT_DTYPE)


def trimmed_count(n: int, trim: float) -> int:
    """Values dropped at each end of n per coordinate: floor(trim * n), at least 0, leaving at least one."""
    return max(0, min(math.floor(trim * n), (n - 1) // 2))


def trimmed_mean_rule(updates: Sequence[RoundUpdate], base: np.ndarray | None, *,
                      trim: float = DEFAULT_TRIM) -> np.ndarray:
    """The built-in rule "trimmed_mean": per coordinate, the unweighted mean of the values left
    after dropping `trimmed_count(n, trim)` at each end; base unused."""
    w, _ = _stack(updates)
    k = trimmed_count(len(w), trim)
    kept = np.sort(w, axis=0)[k: len(w) - k]
    acc = np.zeros(w.shape[1], dtype=np.float64)
    for row in kept:  # sorted per coordinate: the same values in the same order whatever came first
        acc += row
    return (acc / len(kept)).astype(WEIGHT_DTYPE)


def _reference(w: np.ndarray, base: np.ndarray | None) -> np.ndarray:
    """The base model in float64, or without one the coordinate-wise median of the updates."""
    return np.median(w, axis=0) if base is None else np.asarray(base, dtype=np.float64)


def _norm(v: np.ndarray) -> float:
    """L2 norm, the sum of squares exactly rounded (`math.fsum`): the same bits on every machine,
    whatever the array's memory alignment (a BLAS dot product need not be)."""
    return math.sqrt(math.fsum((v * v).tolist()))


def _norms(rows: np.ndarray) -> np.ndarray:
    return np.array([_norm(r) for r in rows], dtype=np.float64)


def _clip_radius(w: np.ndarray, base: np.ndarray | None, clip_norm: float):
    """"clip"'s reference, the changes to it, their norms and the radius tau (`clip_rule`)."""
    ref = _reference(w, base)
    changes = w - ref
    norms = _norms(changes)
    return ref, changes, norms, float(clip_norm) if clip_norm > 0 else float(np.median(norms))


def clip_rule(updates: Sequence[RoundUpdate], base: np.ndarray | None, *, clip_norm: float = 0.0) -> np.ndarray:
    """The built-in rule "clip": FedAvg of the changes to the base, each clipped to an L2 norm of
    tau (`clip_norm` if > 0, else the median change norm), added to the base (module docstring)."""
    w, counts = _stack(updates)
    ref, changes, norms, tau = _clip_radius(w, base, clip_norm)
    scale = np.ones(len(norms))
    over = norms > tau
    scale[over] = tau / norms[over]
    return (ref + _weighted_mean(changes * scale[:, None], counts)).astype(WEIGHT_DTYPE)


def balance_accepted(updates: Sequence[RoundUpdate], base: np.ndarray | None,
                     gamma: float = DEFAULT_BALANCE_GAMMA) -> list[RoundUpdate]:
    """The updates "balance" accepts, `||w - ref|| <= gamma * ||ref||`, in the canonical order."""
    ordered = _canonical(updates)
    w, _ = _stack(ordered)
    ref = _reference(w, base)
    bound = gamma * _norm(ref)
    return [u for u, d in zip(ordered, _norms(w - ref), strict=True) if d <= bound]


def balance_rule(updates: Sequence[RoundUpdate], base: np.ndarray | None, *,
                 balance_gamma: float = DEFAULT_BALANCE_GAMMA) -> np.ndarray:
    """The built-in rule "balance": FedAvg of the updates within `balance_gamma * ||base||` of the
    base; the base itself if none is (module docstring)."""
    accepted = balance_accepted(updates, base, balance_gamma)
    if not accepted:
        return _reference(_stack(updates)[0], base).astype(WEIGHT_DTYPE)
    return fedavg([(u.weights, u.n_samples) for u in accepted])


def treatment(rule, updates: Sequence[RoundUpdate], base: np.ndarray | None) -> dict[int, str]:
    """What `rule` (as `flowfl.learning.plugins.aggregation_rule` gives it, parameters bound) does
    to each update of a round beyond averaging it, by robot: "clipped" (clip: its change was scaled
    down to the radius) or "rejected" (balance: left out). {} for the other rules and plug-ins,
    and for a round without updates. For the robots' reputation; the model never depends on it."""
    if not updates:
        return {}
    fn, kw = getattr(rule, "func", rule), dict(getattr(rule, "keywords", None) or {})
    if fn is clip_rule:
        _, _, norms, tau = _clip_radius(_stack(updates)[0], base, float(kw.get("clip_norm", 0.0)))
        ordered = _canonical(updates)
        return {int(u.robot): "clipped" for u, n in zip(ordered, norms, strict=True) if n > tau}
    if fn is balance_rule:
        kept = {int(u.robot) for u in balance_accepted(updates, base, kw.get("balance_gamma", DEFAULT_BALANCE_GAMMA))}
        return {int(u.robot): "rejected" for u in updates if int(u.robot) not in kept}
    return {}


def round_updates(ups: dict) -> tuple[RoundUpdate, ...]:
    """robot -> (weights, sample count) as the rules see a round: positive counts, by robot id."""
    return tuple(RoundUpdate(j, w, n) for j, (w, n) in sorted(ups.items()) if n > 0)
