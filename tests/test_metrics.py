"""Unit tests of ADE / FDE (Eq. 6, 7) and the stopping round."""

from __future__ import annotations

import numpy as np
import pytest

from flowfl.core.metrics import ade, fde, stopping_round, windowed_average


def _pair() -> tuple[np.ndarray, np.ndarray]:
    """Two trajectories of 3 steps: errors (3-4-5 triangles) of 0, 5, 10 and 1, 1, 1."""
    true = np.zeros((2, 3, 2))
    pred = np.zeros((2, 3, 2))
    pred[0] = [[0.0, 0.0], [3.0, 4.0], [6.0, 8.0]]
    pred[1] = [[1.0, 0.0], [0.0, -1.0], [-1.0, 0.0]]
    return pred, true


def test_ade_on_hand_values() -> None:
    pred, true = _pair()
    result = ade(pred, true)
    np.testing.assert_allclose(result.per_trajectory, [5.0, 1.0])
    assert result.mean == pytest.approx((0 + 5 + 10 + 1 + 1 + 1) / 6)
    assert result.std == pytest.approx(2.0)


def test_fde_on_hand_values() -> None:
    pred, true = _pair()
    result = fde(pred, true)
    np.testing.assert_allclose(result.per_trajectory, [10.0, 1.0])
    assert result.mean == pytest.approx(5.5)
    assert result.std == pytest.approx(4.5)


def test_perfect_prediction_has_zero_error() -> None:
    rng = np.random.default_rng(1)
    true = rng.normal(size=(4, 48, 2))
    assert ade(true, true).mean == 0.0
    assert fde(true.astype(np.float32), true.astype(np.float32)).mean == 0.0


def test_errors_are_symmetric_and_accept_float32() -> None:
    rng = np.random.default_rng(2)
    a = rng.normal(size=(5, 48, 2)).astype(np.float32)
    b = rng.normal(size=(5, 48, 2))
    assert ade(a, b).mean == pytest.approx(ade(b, a).mean)
    assert ade(a, b).per_trajectory.dtype == np.float64


@pytest.mark.parametrize(
    "pred, true",
    [
        (np.zeros((2, 3, 2)), np.zeros((2, 4, 2))),
        (np.zeros((3, 2)), np.zeros((3, 2))),
        (np.zeros((0, 3, 2)), np.zeros((0, 3, 2))),
        (np.zeros((2, 3, 3)), np.zeros((2, 3, 3))),
    ],
)
def test_bad_shapes_raise(pred: np.ndarray, true: np.ndarray) -> None:
    with pytest.raises(ValueError):
        ade(pred, true)
    with pytest.raises(ValueError):
        fde(pred, true)


def test_windowed_average() -> None:
    np.testing.assert_allclose(windowed_average([1, 2, 3, 4, 5, 6], window=3), [2, 3, 4, 5])
    assert windowed_average([1, 2], window=3).size == 0


def test_stopping_round_flat_curve_stops_at_first_comparable_round() -> None:
    # A[4] and A[5] are the first two windowed averages; both are 1.0.
    assert stopping_round([1.0] * 6) == 5
    assert stopping_round([1.0] * 5) is None


def test_stopping_round_decaying_then_flat() -> None:
    # Drops by 0.1 per round for rounds 0..9, then stays at 0.1.
    losses = [1.0 - 0.1 * r for r in range(10)] + [0.1] * 10
    # A[r] - A[r-1] = (L[r] - L[r-5]) / 5: the first r with L[r] == L[r-5] is r = 14.
    assert stopping_round(losses) == 14


def test_stopping_round_threshold_is_strict_and_absolute() -> None:
    # Windowed-average changes are (L[r] - L[r-1]) for window 1: exactly 2e-4, then 5e-5.
    losses = [1.0, 1.0002, 1.0004, 1.00045]
    assert stopping_round(losses, window=1, threshold=1e-4) == 3
    # A change equal to the threshold does not stop (0.25 is exact in binary).
    assert stopping_round([0.0, 0.5, 0.75], window=1, threshold=0.25) is None
    assert stopping_round([0.0, 0.5, 0.75, 0.875], window=1, threshold=0.25) == 3
    # A rise counts as a change too.
    assert stopping_round([1.0, 0.5, 1.0, 1.00001], window=1) == 3


def test_stopping_round_never_settles() -> None:
    losses = [float(r % 2) for r in range(40)]  # A alternates 0.6, 0.4, ...
    assert stopping_round(losses) is None
    assert stopping_round([]) is None


def test_stopping_round_ignores_nan_windows() -> None:
    losses = [1.0] * 4 + [float("nan")] + [1.0] * 5
    # Every window that holds round 4 is NaN; A[9] vs A[10] would be the first clean pair.
    assert stopping_round(losses) is None
    assert stopping_round(losses + [1.0]) == 10


def test_stopping_round_rejects_bad_parameters() -> None:
    with pytest.raises(ValueError):
        stopping_round([1.0] * 10, window=0)
    with pytest.raises(ValueError):
        stopping_round([1.0] * 10, threshold=0.0)
