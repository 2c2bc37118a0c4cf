"""Reputation: what one robot has seen of every other robot's updates, and who it suspects.

Whatever the aggregation rule, each complete round's updates are looked at once, against the
round's base model `b` (the model every learner of the round started from) and against each other.
An update `w_j` with change `d_j = w_j - b` is flagged

- "far" when `||d_j||` is more than `FAR` times the median change norm of the round (a scaled or
  noisy update: honest learners with similar sample counts move by similar amounts);
- "against" when `d_j` points away from the round's consensus, the coordinate-wise median of
  the changes: `d_j . median(d) < 0` (a sign flip, inner-product manipulation, poisoned data);
- "inflated" when its sample count is more than `INFLATED` times the median count of the round
  (learners train on about their quota; the bound every replica applies is far higher);
- "rejected" when the run's aggregation rule left it out (`balance`), and "clipped" when the rule
  scaled its change down (`clip`; `flowfl.learning.robust.treatment`). Clipping is counted but
  does not flag: with the median change norm as radius, half of the honest updates are clipped.

A round needs `MIN_UPDATES` updates and a base model to be judged (a median of two says nothing).
A robot is *suspect* when at least `SUSPECT_ROUNDS` of its updates and at least half of its
judged ones were flagged, or when the learners its drop entries named that shared their update
anyway (`flowfl.learning.stigmergy_board.StigmergyBoard.drops_contradicted`) number at least
`SUSPECT_DROPS` and `DROP_RATE` per complete round: an honest robot drops a learner only after the
member timeout, and a late update then contradicts it now and then (3 or 4 times in 280 rounds
of avoidance-15), a robot that drops live learners does it every round.

"A little is enough" (ALIE) is built to stay within the honest spread, so it is seldom flagged:
reputation names the robots whose updates stand out, it is not a proof of honesty. Verdicts are
a function of the round's updates and base model, so every replica holding the same round judges
it alike; they never feed back into the model (the aggregation rule decides what counts).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from flowfl.wire.messages import RobotId

FAR = 3.0
INFLATED = 3.0
MIN_UPDATES = 3
SUSPECT_ROUNDS = 2
SUSPECT_DROPS = 3
DROP_RATE = 0.1
FLAGS = ("far", "against", "inflated", "rejected", "clipped")
#: The flags that count against a robot (`Tally.flagged`, `suspect`).
FLAGGING = ("far", "against", "inflated", "rejected")


def judge(updates: Mapping[RobotId, tuple[np.ndarray, int]], base: np.ndarray | None,
          treated: Mapping[RobotId, str] | None = None) -> dict[RobotId, tuple[str, ...]]:
    """Flags of each update of one round (module docstring); {} when the round cannot be judged.
    `treated`: what the aggregation rule did to each update ("rejected", "clipped")."""
    ids = sorted(j for j, (_, n) in updates.items() if n > 0)
    if base is None or len(ids) < MIN_UPDATES:
        return {}
    b = np.asarray(base, dtype=np.float64)
    changes = np.stack([np.asarray(updates[j][0], dtype=np.float64) - b for j in ids])
    norms = np.sqrt((changes * changes).sum(axis=1))
    counts = np.array([updates[j][1] for j in ids], dtype=np.float64)
    med_norm, med_count = float(np.median(norms)), float(np.median(counts))
    consensus = np.median(changes, axis=0)
    out: dict[RobotId, tuple[str, ...]] = {}
    for i, j in enumerate(ids):
        flags = []
        if med_norm > 0 and norms[i] > FAR * med_norm:
            flags.append("far")
        if float(changes[i] @ consensus) < 0:
            flags.append("against")
        if med_count > 0 and counts[i] > INFLATED * med_count:
            flags.append("inflated")
        if treated and j in treated:
            flags.append(treated[j])
        out[j] = tuple(flags)
    return out


@dataclass
class Tally:
    """One robot's view of the others: per writer, judged updates and flags."""

    judged: dict[RobotId, int] = field(default_factory=dict)
    flagged: dict[RobotId, int] = field(default_factory=dict)
    flags: dict[RobotId, dict[str, int]] = field(default_factory=dict)

    def add(self, verdicts: Mapping[RobotId, tuple[str, ...]]) -> None:
        for j, fl in verdicts.items():
            self.judged[j] = self.judged.get(j, 0) + 1
            if any(f in FLAGGING for f in fl):
                self.flagged[j] = self.flagged.get(j, 0) + 1
            if fl:
                per = self.flags.setdefault(j, {})
                for f in fl:
                    per[f] = per.get(f, 0) + 1

    def merged(self, other: Tally) -> Tally:
        out = Tally()
        for t in (self, other):
            for j, n in t.judged.items():
                out.judged[j] = out.judged.get(j, 0) + n
            for j, n in t.flagged.items():
                out.flagged[j] = out.flagged.get(j, 0) + n
            for j, per in t.flags.items():
                dst = out.flags.setdefault(j, {})
                for f, n in per.items():
                    dst[f] = dst.get(f, 0) + n
        return out


def suspect(judged: int, flagged: int, drops_contradicted: int = 0, rounds: int = 0) -> bool:
    """Whether a robot with these counts is suspect, `rounds` rounds complete (module docstring)."""
    return ((flagged >= SUSPECT_ROUNDS and 2 * flagged >= judged)
            or drops_contradicted >= max(SUSPECT_DROPS, DROP_RATE * rounds))


def report(tally: Tally, drops_contradicted: Mapping[str, int] | None = None, rounds: int = 0) -> dict:
    """The robot json's `reputation` after `rounds` complete rounds: per writer (str id) its counts
    and verdict, plus `suspects`."""
    drops = {int(w): int(n) for w, n in (drops_contradicted or {}).items()}
    writers = sorted(set(tally.judged) | set(drops))
    robots = {}
    suspects = []
    for j in writers:
        judged, flagged, dropped = tally.judged.get(j, 0), tally.flagged.get(j, 0), drops.get(j, 0)
        is_suspect = suspect(judged, flagged, dropped, rounds)
        robots[str(j)] = {"judged": judged, "flagged": flagged,
                          **{f: tally.flags.get(j, {}).get(f, 0) for f in FLAGS},
                          "drops_contradicted": dropped, "suspect": is_suspect}
        if is_suspect:
            suspects.append(j)
    return {"robots": robots, "suspects": suspects}
