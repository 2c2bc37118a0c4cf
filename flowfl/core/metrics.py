"""Evaluation metrics of the paper (Section V): ADE and FDE (Eq. 6 and 7), the stopping round.

Pure numpy. Trajectories are arrays of shape (N, T, 2): N trajectories of T predicted (x, y)
positions, in metres.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DisplacementError:
    """A displacement error over N trajectories: the paper's figure and its spread."""

    mean: float
    """The metric as the paper defines it (mean over trajectories), metres."""
    std: float
    """Population standard deviation over trajectories (the paper's mean +- std), metres."""
    per_trajectory: np.ndarray
    """The error of each trajectory, float64 shape (N,)."""


def _distances(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Return the (N, T) Euclidean distances between predicted and true positions."""
    p = np.asarray(pred, dtype=np.float64)
    t = np.asarray(true, dtype=np.float64)
    if p.shape != t.shape:
        raise ValueError(f"pred has shape {p.shape}, true has shape {t.shape}")
    if p.ndim != 3 or p.shape[2] != 2 or p.shape[0] == 0 or p.shape[1] == 0:
        raise ValueError(f"expected (N, T, 2) with N, T >= 1, got {p.shape}")
    return np.linalg.norm(p - t, axis=2)


def _summary(per_trajectory: np.ndarray) -> DisplacementError:
    return DisplacementError(
        mean=float(per_trajectory.mean()),
        std=float(per_trajectory.std()),
        per_trajectory=per_trajectory,
    )


def ade(pred: np.ndarray, true: np.ndarray) -> DisplacementError:
    """Average Displacement Error (Eq. 6): mean L2 distance over all N trajectories and T steps.

    Each trajectory's value is its mean distance over the T steps; with equal T for all, the
    mean of those equals Eq. 6.
    """
    return _summary(_distances(pred, true).mean(axis=1))


def fde(pred: np.ndarray, true: np.ndarray) -> DisplacementError:
    """Final Displacement Error (Eq. 7): mean L2 distance between the final positions."""
    return _summary(_distances(pred, true)[:, -1])


def windowed_average(losses: Sequence[float], window: int = 5) -> np.ndarray:
    """Return A[r] = mean(losses[r - window + 1 : r + 1]) for r = window - 1, ..., len - 1."""
    if window < 1:
        raise ValueError(f"window must be positive, got {window}")
    x = np.asarray(losses, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError("losses must be a sequence of numbers")
    if x.size < window:
        return np.zeros(0)
    return np.convolve(x, np.full(window, 1.0 / window), mode="valid")


def stopping_round(losses: Sequence[float], window: int = 5, threshold: float = 1e-4) -> int | None:
    """Return the first round at which the windowed average of the loss changes < threshold.

    `losses[r]` is the (federated validation) loss after round r, r = 0, 1, ... The windowed
    average at round r >= window - 1 is A[r] = mean(losses[r - window + 1 .. r]) (a moving
    average over `window` rounds, 5 in the paper). The stopping round is the smallest
    r >= window with |A[r] - A[r - 1]| < threshold (0.0001 in the paper), returned as an index
    into `losses` (add 1 for a 1-based round number); None if the curve never settles. Since
    A[r] - A[r-1] = (losses[r] - losses[r - window]) / window, a NaN in either loss never stops.
    """
    if threshold <= 0:
        raise ValueError(f"threshold must be positive, got {threshold}")
    averages = windowed_average(losses, window)
    changes = np.abs(np.diff(averages))
    hits = np.flatnonzero(changes < threshold)
    if hits.size == 0:
        return None
    return int(hits[0]) + window
