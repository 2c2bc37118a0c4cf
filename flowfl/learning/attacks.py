"""Insiders (`[attack]`): robots with valid credentials that follow the protocol and lie.

An attacker is an ordinary robot process (or replayed robot) whose learning tier is given an
`Attack`: it records, marks ready, trains and shares like every other robot, signs what it writes
with its own key, and changes one thing, from `[attack] start_step` on:

What it shares (the model attacks; `w` is its honestly trained weights, `b` the round's base model,
`d = w - b` its honest change):

- "scale" (model replacement): `b + scale * d`; at scale = K its change alone moves a FedAvg round
  as far as all K honest learners would.
- "sign_flip": `b - d`, the change turned against the descent direction.
- "noise": `b + N(0, noise_std^2)` per weight (the attack the issue that asked for this measured:
  0.5 per weight made the model 25% worse), drawn from (seed, run seed, robot, round).
- "alie" ("a little is enough", Baruch et al., NeurIPS 2019): `b + mu - z * sigma`, with mu and sigma
  the per-coordinate mean and standard deviation of the honest changes. The attacker knows what
  its replica holds: the updates of the previous round (every Flow-FL replica holds them), less
  the attackers'; with fewer than two of them (the first round; FL, where a robot sees no other
  update) its own change stands in, mu = d and sigma = |d|. z defaults to Baruch et al.'s z_max:
  s = floor(K / 2 + 1) - m for m attackers, z = Phi^-1((K - s) / K), the largest shift that a
  majority of honest coordinates still sits beyond.
- "ipm" (inner-product manipulation, Xie et al., UAI 2019): `b - ipm_epsilon * mu`, mu as for alie.
- "inflate": its honest weights with the largest sample count the swarm accepts
  (`flowfl.learning.entry_checks.Limits.max_samples`), so FedAvg weighs it above everyone.
- "replay_old": the update it shared `replay_lag` rounds before (its oldest kept one before that),
  re-signed for the new round: a stale model; and, Flow-FL, every `ANNOUNCE_PERIOD` steps it
  re-broadcasts the entries it holds of one old round (cycling through the kept rounds), all
  validly signed by their writers.

What it trains on (the data attacks; the recording is untouched, only the tier's copy changes):

- "poison_shift": the predicted part of each sample (steps `POISON_FROM` on) moved `shift` metres
  sideways (+y in the observer's frame);
- "poison_reverse": each sample's steps in reverse order (the neighbour seen walking backwards).

What it writes to the virtual stigmergy (Flow-FL):

- "drop_live": as soon as it sees a round's quorum, and at every step of the round after, a drop
  entry (signed, its own) naming every learner of the round whose update it does not hold yet:
  every round then completes without waiting for its learners (the bound on what a signed but
  lying drop can do is in `flowfl.learning.stigmergy_board`).
- "flood": at every step, its barrier mark of its newest round and its updates of the recent
  rounds written again with a new Lamport stamp and the same value: every one a valid entry that
  every replica verifies, stores and re-broadcasts.

Which robots attack is `attackers` (explicit ids plus a seeded draw); every draw depends on the
run's config only, so a live run and its replay attack alike, bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from statistics import NormalDist

import numpy as np

from flowfl.config import AttackSection, Config, round_half_up
from flowfl.wire.messages import RobotId, Sample, Step

#: Samples' steps from this one on are the part a forecaster predicts (`flowfl.learning.model.OBSERVED`).
POISON_FROM = 32
#: Steps between two re-broadcasts of an old round by a "replay_old" attacker.
ANNOUNCE_PERIOD = 50

MODEL_ATTACKS = ("scale", "sign_flip", "noise", "alie", "ipm", "inflate", "replay_old")
"""Kinds that change the update the attacker shares."""
DATA_ATTACKS = ("poison_shift", "poison_reverse")
"""Kinds that change the samples the attacker trains on."""


def attackers(a: AttackSection, k: int, run_seed: int) -> frozenset[RobotId]:
    """The robots that attack: `a.robots` plus a draw from (a.seed, run_seed) up to round(fraction * K)."""
    if a.kind == "none":
        return frozenset()
    chosen = sorted(set(a.robots))
    more = round_half_up(a.fraction * k) - len(chosen)
    if more > 0:
        rest = [i for i in range(k) if i not in chosen]
        rng = np.random.default_rng([a.seed, run_seed, 0xA77AC])
        chosen += [int(x) for x in rng.choice(rest, size=min(more, len(rest)), replace=False)]
    return frozenset(chosen)


def alie_z(k: int, m: int) -> float:
    """Baruch et al.'s z_max for n = k participants of which m attack (0 when no shift hides)."""
    s = math.floor(k / 2 + 1) - m
    p = (k - s) / k
    if not 0.0 < p < 1.0:
        return 0.0
    return max(0.0, NormalDist().inv_cdf(p))


def honest_moments(own: np.ndarray, others: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(mu, sigma) per coordinate of the honest changes known (`others`), float64; fewer than two:
    the attacker's own change `own` stands in (mu = own, sigma = |own|)."""
    if len(others) < 2:
        d = np.asarray(own, dtype=np.float64)
        return d, np.abs(d)
    stack = np.stack([np.asarray(o, dtype=np.float64) for o in others])
    return stack.mean(axis=0), stack.std(axis=0)


def tampered_weights(kind: str, a: AttackSection, base: np.ndarray, trained: np.ndarray,
                     rng: np.random.Generator | None = None,
                     moments: tuple[np.ndarray, np.ndarray] | None = None, z: float = 0.0) -> np.ndarray:
    """The weights a model attacker of `kind` shares instead of `trained` (float32; module docstring)."""
    b = np.asarray(base, dtype=np.float64)
    d = np.asarray(trained, dtype=np.float64) - b
    if kind == "scale":
        out = b + a.scale * d
    elif kind == "sign_flip":
        out = b - d
    elif kind == "noise":
        if rng is None:
            raise ValueError("the noise attack needs its generator")
        out = b + rng.normal(0.0, a.noise_std, size=b.shape)
    elif kind in ("alie", "ipm"):
        mu, sigma = moments if moments is not None else honest_moments(d, [])
        out = b + mu - z * sigma if kind == "alie" else b - a.ipm_epsilon * mu
    else:
        raise ValueError(f"{kind!r} is not an attack on the shared weights")
    return out.astype(np.float32)


def poisoned(kind: str, a: AttackSection, sample: Sample) -> Sample:
    """The sample a data attacker of `kind` trains on instead of `sample`."""
    xy = np.array(sample.xy, dtype=np.float64)
    if kind == "poison_shift":
        xy[POISON_FROM:, 1] += a.shift
    elif kind == "poison_reverse":
        xy = xy[::-1].copy()
    else:
        raise ValueError(f"{kind!r} is not an attack on the samples")
    return replace(sample, xy=xy)


@dataclass
class Attack:
    """One attacking robot's behaviour (its learning tier calls it; module docstring)."""

    robot: RobotId
    section: AttackSection
    k: int
    run_seed: int
    colluders: frozenset[RobotId]
    """Every attacker of the run (they leave each other out of the honest statistics)."""
    max_samples: int
    """The largest sample count the swarm accepts (inflate)."""
    shared: dict[int, tuple[np.ndarray, int]] = field(default_factory=dict)
    """Round -> (weights, count) of this robot's honest updates (replay_old), the last rounds only."""
    acts: dict[str, int] = field(default_factory=dict)
    """What it did, by kind of act (for the robot's json)."""

    @property
    def kind(self) -> str:
        return self.section.kind

    def active(self, step: Step) -> bool:
        return step >= self.section.start_step

    def _count(self, what: str) -> None:
        self.acts[what] = self.acts.get(what, 0) + 1

    def poison(self, step: Step, samples: list[Sample]) -> list[Sample]:
        """The samples this robot's tier keeps of the ones recorded this step."""
        if self.kind not in DATA_ATTACKS or not samples or not self.active(step):
            return samples
        self.acts["samples_poisoned"] = self.acts.get("samples_poisoned", 0) + len(samples)
        return [poisoned(self.kind, self.section, s) for s in samples]

    def tamper(self, step: Step, r: int, base: np.ndarray, weights: np.ndarray, n_samples: int,
               previous: Mapping[RobotId, tuple[np.ndarray, int]], previous_base: np.ndarray | None
               ) -> tuple[np.ndarray, int]:
        """(weights, count) this robot shares for round r instead of its honest (weights, n_samples).

        `previous`: the updates of round r - 1 this robot's board holds (robot -> (weights, count));
        `previous_base`: round r - 1's base model (None: not known)."""
        honest = (np.asarray(weights, np.float32), int(n_samples))
        if self.kind == "replay_old":
            self.shared[r] = honest
            for old in [q for q in self.shared if q < r - self.section.replay_lag]:
                del self.shared[old]
        if self.kind not in MODEL_ATTACKS or not self.active(step) or n_samples == 0:
            return honest
        self._count("updates_tampered")
        if self.kind == "inflate":
            return honest[0], self.max_samples
        if self.kind == "replay_old":
            oldest = min(self.shared)
            return self.shared[oldest] if oldest < r else honest
        rng = None
        if self.kind == "noise":
            rng = np.random.default_rng([self.section.seed, self.run_seed, self.robot, r])
        moments, z = None, 0.0
        if self.kind in ("alie", "ipm"):
            others = []
            if previous_base is not None:
                pb = np.asarray(previous_base, dtype=np.float64)
                others = [np.asarray(w, dtype=np.float64) - pb for j, (w, n) in sorted(previous.items())
                          if j not in self.colluders and n > 0]
            moments = honest_moments(np.asarray(weights, np.float64) - np.asarray(base, np.float64), others)
            z = self.section.alie_z or alie_z(self.k, len(self.colluders))
        return tampered_weights(self.kind, self.section, base, weights, rng, moments, z), honest[1]

    def summary(self) -> dict:
        return {"kind": self.kind, "from_step": self.section.start_step, **dict(sorted(self.acts.items()))}


def attack_for(rid: RobotId, cfg: Config, max_samples: int) -> Attack | None:
    """Robot `rid`'s `Attack` under `cfg` (None: it is honest)."""
    who = attackers(cfg.attack, cfg.run.robots, cfg.run.seed)
    if rid not in who:
        return None
    return Attack(rid, cfg.attack, cfg.run.robots, cfg.run.seed, who, max_samples)
