"""What a Flow-FL replica lets into its virtual stigmergy (the world trusts nothing it cannot check).

A radio payload is opaque to the world, and a stigmergy `Put` re-broadcast by a neighbour carries
an entry written by someone else: the writer field is a claim. Without signatures a replica cannot
prove who wrote an entry, but it can refuse every entry that no robot of this run could have
written. `check_entry` is applied by `Stigmergy.receive` to every received entry BEFORE it is
merged, so a refused entry is never stored, averaged or re-broadcast. The rules:

- the key is one the learning tier uses: `barrier/{r}/{w}`, `weights/{r}/{w}` or `drop/{r}/{w}`;
- the writer is a robot of this run (0 <= writer < K) and the key's robot is the writer (robot w
  writes only its own entries);
- the round is at most `max_round` (below);
- a barrier value is `READY`; a drop value lists robots of the run, canonically;
- an update decodes (`codec.decode_update`) and passes the one update check
  (`flowfl.learning.update_check.check_update`): the model's size (float32, flat), a sample count
  in 0..`max_samples` (0: an abstention, shared by a learner whose epoch failed: it completes the
  round and carries no weight), and every weight finite with |w| <= `max_weight`.

The bounds are constants of the run, never of the receiver's clock, so every replica makes the
same decision about the same entry (a check that depended on when an entry arrived would let
replicas hold different sets of updates for ever):

- `max_samples` = (K - 1) * ceil(test_start / sample_length): a robot records a neighbour in
  non-overlapping windows of `sample_length` steps, and only the windows that start before the
  test period are kept, so no robot can have trained on more, in one round or in the whole run.
- `max_round` = 1 + floor(K * floor(max_samples / quota) / quorum): every ready mark spends a
  quota of its robot's samples, and a round is marked only after the one before it reached a quorum
  of marks, so the rounds of a run are at most one more than the marks the swarm can make divided
  by the quorum.

With `[learning] sign_entries`, the writer's Ed25519 signature is checked too (`flowfl.wire.signing`),
after the key and writer checks and before the value is read (BAD_SIGNATURE): the writer field is
then a proof, not a claim, so a robot can write only its own keys (its barrier marks, updates and
drop entries) and cannot alter or re-date another robot's entry while relaying it.

Each refusal is counted by reason (`REASONS`), in the replica's stats and the robot's json.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from flowfl.config import Config
from flowfl.errors import MessageError
from flowfl.learning.barrier import (
    READY,
    decode_drop,
    parse_barrier_key,
    parse_drop_key,
    parse_weights_key,
    quorum_for,
)
from flowfl.learning.stigmergy import Entry
from flowfl.learning.timesplit import test_start
from flowfl.learning.update_check import (
    BAD_SHAPE,
    DEFAULT_MAX_WEIGHT,
    NON_FINITE,
    SAMPLE_RANGE,
    TOO_LARGE,
    check_update,
)
from flowfl.wire import codec

UNKNOWN_KEY = "unknown key"
UNKNOWN_WRITER = "writer not a robot of this run"
FOREIGN_KEY = "key of another robot"
ROUND_RANGE = "round out of range"
BAD_BARRIER = "bad barrier value"
BAD_DROP = "bad drop list"
UNDECODABLE = "undecodable update"
BAD_SIGNATURE = "bad signature"

REASONS = (UNKNOWN_KEY, UNKNOWN_WRITER, FOREIGN_KEY, ROUND_RANGE, BAD_BARRIER, BAD_DROP, UNDECODABLE,
           BAD_SHAPE, SAMPLE_RANGE, NON_FINITE, TOO_LARGE, BAD_SIGNATURE)
"""Every reason `check_entry` gives, for counters that list all of them (an update's four are
`flowfl.learning.update_check`'s)."""

Verify = Callable[[str, Entry], bool]
"""`verify(key, entry)`: whether the entry carries its writer's valid signature (`flowfl.wire.signing`)."""


@dataclass(frozen=True)
class Limits:
    """The run's constants an entry is checked against."""

    k: int
    """Robots of the run: writers are 0..k-1."""
    size: int
    """Values in the model's flat weight vector."""
    max_samples: int
    """The most samples an update can count."""
    max_round: int
    """The highest round a key can name."""
    max_weight: float = DEFAULT_MAX_WEIGHT
    """The largest weight magnitude an update can hold."""


def limits_for(k: int, size: int, test_start: int, sample_length: int, quota: int, quorum: int,
               max_weight: float = DEFAULT_MAX_WEIGHT) -> Limits:
    """The limits of a run (the bounds are derived in the module docstring)."""
    max_samples = max(1, (k - 1) * math.ceil(max(test_start, 1) / sample_length))
    max_round = 1 + (k * (max_samples // max(quota, 1))) // max(quorum, 1)
    return Limits(k, size, max_samples, max_round, float(max_weight))


def run_limits(cfg: Config, size: int) -> Limits:
    """The limits of the run `cfg` describes, for a model of `size` weights (every board and the FL server)."""
    lc = cfg.learning
    return limits_for(cfg.run.robots, size, test_start(cfg.run.steps, lc.train_fraction), cfg.robot.sample_length,
                      lc.quota, quorum_for(lc.q_f, cfg.run.robots), lc.max_weight)


def unbounded(k: int, size: int, max_weight: float = DEFAULT_MAX_WEIGHT) -> Limits:
    """Limits that check keys, writers, shapes and magnitudes but not counts (unit tests)."""
    return Limits(k, size, 2**62, 2**62, float(max_weight))


def check_key(key: str, limits: Limits) -> str | None:
    """Return why a key (asked for or written) is not one of this run's, or None."""
    parsed = parse_barrier_key(key) or parse_weights_key(key) or parse_drop_key(key)
    if parsed is None:
        return UNKNOWN_KEY
    r, robot = parsed
    if robot >= limits.k:
        return UNKNOWN_WRITER
    if r > limits.max_round:
        return ROUND_RANGE
    return None


def check_entry(key: str, entry: Entry | None, limits: Limits, verify: Verify | None = None) -> str | None:
    """Return why a received entry (or a query for `key`, entry None) must be refused, or None.

    `verify(key, entry)` (signed runs) checks the writer's signature once the key and writer are
    known to be the run's and before the value is read: a forged or tampered entry is refused as
    BAD_SIGNATURE whatever its value holds.
    """
    why = check_key(key, limits)
    if why is not None or entry is None:
        return why
    if not 0 <= entry.writer < limits.k:
        return UNKNOWN_WRITER
    barrier = parse_barrier_key(key)
    drop = parse_drop_key(key) if barrier is None else None
    parsed = barrier or drop or parse_weights_key(key)
    assert parsed is not None
    if parsed[1] != entry.writer:
        return FOREIGN_KEY
    if verify is not None and not verify(key, entry):
        return BAD_SIGNATURE
    if barrier is not None:
        return None if entry.value == READY else BAD_BARRIER
    if drop is not None:
        ids = decode_drop(entry.value)
        return None if ids is not None and max(ids) < limits.k else BAD_DROP
    try:
        n, _loss, w = codec.decode_update(entry.value)
    except MessageError:
        return UNDECODABLE
    return check_update(w, n, limits.size, limits.max_weight, limits.max_samples, abstention=True)
