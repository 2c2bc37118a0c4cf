"""Fault injection: the schedule of a run's faults, drawn from its `[faults]` section and seed.

The launcher executes the process faults (kill a robot, freeze it with SIGSTOP and wake it with
SIGCONT, restart a killed one) when the world's status reaches their step; the world applies the
radio partition itself (it owns the radio). Which robots and which steps are a pure function of
the configuration and `run.seed`, so two runs with one seed plan the same faults (the step a
process fault lands on follows the world's status, published every half second: it is logged).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowfl.config import FaultsSection
from flowfl.wire.messages import RobotId, Step

#: Seed stream of the fault schedule (other streams: 1 sensing noise, 2 radio loss).
SEED_STREAM = 9
KILL = "kill"
FREEZE = "freeze"


@dataclass(frozen=True)
class FaultEvent:
    """One planned process fault."""

    step: Step
    """World step at which it is applied (or the first status past it)."""
    action: str
    """KILL (SIGKILL) or FREEZE (SIGSTOP, then SIGCONT)."""
    robot: RobotId
    seconds: float
    """FREEZE: wall seconds until SIGCONT; KILL: restart this long after the exit (< 0: never)."""
    wake_step: Step = -1
    """FREEZE: the world step at which SIGCONT is sent instead (< 0: after `seconds`)."""


def _steps(given: tuple, n: int, rng: np.random.Generator, lo: int, hi: int) -> list[int]:
    if given:
        return [int(given[i % len(given)]) for i in range(n)]
    return [int(x) for x in rng.integers(lo, max(hi, lo + 1), size=n)]


def schedule(f: FaultsSection, robots: int, steps: int, seed: int) -> list[FaultEvent]:
    """Return the run's process faults, ordered by (step, robot)."""
    rng = np.random.default_rng([seed, SEED_STREAM])
    lo, hi = int(f.window[0] * steps), int(f.window[1] * steps)
    victims = [int(r) for r in dict.fromkeys(f.kill)]
    spare = [r for r in range(robots) if r not in victims and r not in set(f.freeze)]
    extra = min(len(spare), round(f.kill_fraction * robots))
    if extra:
        victims += sorted(int(r) for r in rng.choice(spare, size=extra, replace=False))
    frozen = [int(r) for r in dict.fromkeys(f.freeze)]
    events = [FaultEvent(s, KILL, r, f.restart_after_s if not f.restart or r in f.restart else -1.0)
              for r, s in zip(victims, _steps(f.kill_at, len(victims), rng, lo, hi), strict=True)]
    events += [FaultEvent(s, FREEZE, r, f.freeze_for_s, s + f.freeze_for_steps if f.freeze_for_steps > 0 else -1)
               for r, s in zip(frozen, _steps(f.freeze_at, len(frozen), rng, lo, hi), strict=True)]
    return sorted(events, key=lambda e: (e.step, e.robot, e.action))


def partitioned(f: FaultsSection, step: Step) -> bool:
    """Whether the arena is cut in two at `step`."""
    return f.partition_at >= 0 and f.partition_at <= step < f.partition_at + f.partition_steps


def across(x: np.ndarray, sender: RobotId, receiver: RobotId, midline: float = 0.0) -> bool:
    """Whether a link crosses the partition line x = `midline` (robots' x coordinates `x`)."""
    return bool((x[sender] < midline) != (x[receiver] < midline))
