"""The one check of a learner's update (flat weights, sample count) before anyone keeps or averages it.

Every place that takes an update in applies `check_update`, so they all refuse the same updates
for the same reason: a Flow-FL replica before it merges a `weights/{r}/{w}` entry
(`flowfl.learning.entry_checks`), FedAvg and the other aggregation rules before they average
(`flowfl.learning.fedavg.aggregate`), the FL server when an UPDATE arrives
(`flowfl.learning.fl_server`), and a robot before it shares its own update (both boards'
`refuses`: one the others would refuse is replaced by an abstention).

The rules, in the order they are checked (the first that fails is the reason):

- BAD_SHAPE: the weights are a flat float32 numpy vector of the model's `size`;
- SAMPLE_RANGE: the sample count is an integer (not a bool) in 1..`max_samples`, or 0..`max_samples`
  where an abstention (0 samples: a learner whose epoch failed completes the round and carries no
  weight) is admissible: a stigmergy entry and a robot's own share, not an update to average;
- NON_FINITE: every weight is finite;
- TOO_LARGE: every weight has |w| <= `max_weight` (`[learning] max_weight`): 3e38 is finite, but
  an average that includes it makes every learner's next epoch overflow to NaN.
"""

from __future__ import annotations

from numbers import Integral

import numpy as np

from flowfl.config import LearningSection

#: The dtype of flat weight vectors on the wire and in the models.
WEIGHT_DTYPE = np.dtype(np.float32)

#: The default bound on weight magnitudes (`[learning] max_weight`'s default).
DEFAULT_MAX_WEIGHT: float = LearningSection.max_weight

BAD_SHAPE = "wrong weight shape"
SAMPLE_RANGE = "sample count out of range"
NON_FINITE = "non-finite weights"
TOO_LARGE = "weights too large"

UPDATE_REASONS = (BAD_SHAPE, SAMPLE_RANGE, NON_FINITE, TOO_LARGE)
"""Every reason `check_update` gives."""


def check_update(weights: object, n_samples: object, size: int, max_weight: float = DEFAULT_MAX_WEIGHT,
                 max_samples: int | None = None, abstention: bool = False) -> str | None:
    """Return why an update must be refused (one of `UPDATE_REASONS`), or None if it is sound.

    `max_samples` None: no upper bound on the count; `abstention`: a count of 0 is admissible.
    """
    if (not isinstance(weights, np.ndarray) or weights.dtype != WEIGHT_DTYPE or weights.ndim != 1
            or weights.size != size):
        return BAD_SHAPE
    if (isinstance(n_samples, bool) or not isinstance(n_samples, Integral)
            or n_samples < (0 if abstention else 1) or (max_samples is not None and n_samples > max_samples)):
        return SAMPLE_RANGE
    if not np.isfinite(weights).all():
        return NON_FINITE
    if weights.size and float(np.abs(weights).max()) > max_weight:
        return TOO_LARGE
    return None
