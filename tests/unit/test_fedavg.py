"""Unit tests of FedAvg aggregation, update validation and the federated loss (Eq. 2)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from flowfl.learning.fedavg import aggregate, fedavg, federated_loss
from flowfl.learning.update_check import (
    BAD_SHAPE,
    NON_FINITE,
    SAMPLE_RANGE,
    TOO_LARGE,
    check_update,
)

SIZE = 4


def _w(*values: float) -> np.ndarray:
    return np.array(values, dtype=np.float32)


def test_fedavg_weighted_math_on_hand_values() -> None:
    out = fedavg([(_w(1, 2, 3, 4), 1), (_w(5, 6, 7, 8), 3)])
    np.testing.assert_array_equal(out, _w(4, 5, 6, 7))
    assert out.dtype == np.float32


def test_fedavg_equal_counts_is_plain_mean() -> None:
    out = fedavg([(_w(0, 0, 0, 3), 7), (_w(2, 4, -6, 0), 7)])
    np.testing.assert_array_equal(out, _w(1, 2, -3, 1.5))


def test_fedavg_single_update_is_itself() -> None:
    w = np.random.default_rng(0).normal(size=2912).astype(np.float32)
    np.testing.assert_array_equal(fedavg([(w, 13)]), w)


def test_fedavg_is_bit_identical_in_any_order() -> None:
    rng = np.random.default_rng(1)
    updates = [(rng.normal(size=2912).astype(np.float32), int(n)) for n in (3, 17, 1, 60, 17)]
    reference = fedavg(updates)
    for perm in itertools.permutations(updates):
        assert fedavg(list(perm)).tobytes() == reference.tobytes()


def test_fedavg_accumulates_in_float64() -> None:
    # In float32, 1e8 + 1 == 1e8: a float32 sum would lose the 1 in some orders.
    for perm in itertools.permutations([(_w(1e8), 1), (_w(1), 1), (_w(-1e8), 1)]):
        np.testing.assert_array_equal(fedavg(list(perm)), _w(1 / 3))


def test_fedavg_raises_on_misuse() -> None:
    with pytest.raises(ValueError):
        fedavg([])
    with pytest.raises(ValueError):
        fedavg([(_w(1, 2, 3, 4), 1), (_w(1, 2, 3), 1)])
    with pytest.raises(ValueError):
        fedavg([(_w(1, 2, 3, 4), 0)])
    with pytest.raises(ValueError):
        fedavg([(_w(1, 2, 3, 4), -1), (_w(1, 2, 3, 4), 2)])


@pytest.mark.parametrize(
    "weights, n, reason",
    [
        (_w(1, 2, 3), 5, BAD_SHAPE),
        (np.zeros((2, 2), np.float32), 5, BAD_SHAPE),
        (np.zeros(SIZE, np.float64), 5, BAD_SHAPE),
        ([1.0, 2.0, 3.0, 4.0], 5, BAD_SHAPE),
        (_w(1, float("nan"), 3, 4), 5, NON_FINITE),
        (_w(1, float("inf"), 3, 4), 5, NON_FINITE),
        (_w(1, 2, 3, -float("inf")), 5, NON_FINITE),
        (_w(1, 2, 3, 2000), 5, TOO_LARGE),
        (_w(1, 2, 3, 4), -2, SAMPLE_RANGE),
        (_w(1, 2, 3, 4), 0, SAMPLE_RANGE),
        (_w(1, 2, 3, 4), 2.0, SAMPLE_RANGE),
        (_w(1, 2, 3, 4), True, SAMPLE_RANGE),
        (_w(1, 2, 3), 0, BAD_SHAPE),  # the shape is checked first
    ],
)
def test_aggregate_refuses_what_the_update_check_refuses(weights: object, n: object, reason: str) -> None:
    assert check_update(weights, n, SIZE) == reason
    res = aggregate({3: (weights, n), 4: (_w(1, 2, 3, 4), 2)}, SIZE)  # type: ignore[dict-item]
    assert res.rejected == {3: reason} and res.used == (4,)


def test_the_update_check_accepts_sound_updates() -> None:
    assert check_update(_w(1, 2, 3, 4), 5, SIZE) is None
    assert check_update(_w(1, 2, 3, 4), np.int64(5), SIZE) is None
    assert check_update(_w(1, 2, 3, 1000), 5, SIZE) is None  # the default max_weight is [learning]'s
    assert check_update(_w(1, 2, 3, 2000), 5, SIZE, max_weight=float("inf")) is None
    assert check_update(_w(1, 2, 3, 4), 0, SIZE, abstention=True) is None  # a stigmergy entry may abstain
    assert check_update(_w(1, 2, 3, 4), 9, SIZE, max_samples=9) is None
    assert check_update(_w(1, 2, 3, 4), 10, SIZE, max_samples=9) == SAMPLE_RANGE
    assert check_update(_w(1, 2, 3, 4), -1, SIZE, abstention=True) == SAMPLE_RANGE


def test_aggregate_averages_valid_and_counts_rejects() -> None:
    updates = {
        4: (_w(5, 6, 7, 8), 3),
        1: (_w(1, 2, 3, 4), 1),
        2: (_w(1, 2, 3), 9),
        3: (_w(0, float("nan"), 0, 0), 9),
        7: (_w(9, 9, 9, 9), -1),
        8: "garbage",
    }
    result = aggregate(updates, SIZE)  # type: ignore[arg-type]
    assert result.weights is not None
    np.testing.assert_array_equal(result.weights, _w(4, 5, 6, 7))
    assert result.used == (1, 4)
    assert sorted(result.rejected) == [2, 3, 7, 8]
    assert all(isinstance(r, str) and r for r in result.rejected.values())
    assert result.total_samples == 4
    with pytest.raises(TypeError):
        result.rejected[9] = "read-only"  # type: ignore[index]


def test_aggregate_with_nothing_valid() -> None:
    result = aggregate({1: (_w(1, 2), 3)}, SIZE)
    assert result.weights is None
    assert result.used == ()
    assert list(result.rejected) == [1]
    empty = aggregate({}, SIZE)
    assert empty.weights is None and empty.used == () and not empty.rejected


def test_federated_loss_is_eq2() -> None:
    assert federated_loss([(0.5, 1), (1.0, 3)]) == pytest.approx((0.5 + 3.0) / 4)
    assert federated_loss([(0.2, 10)]) == pytest.approx(0.2)


def test_federated_loss_skips_zero_counts_and_rejects_negative() -> None:
    assert federated_loss([(float("nan"), 0), (0.3, 2)]) == pytest.approx(0.3)
    assert math.isnan(federated_loss([]))
    assert math.isnan(federated_loss([(0.1, 0)]))
    with pytest.raises(ValueError):
        federated_loss([(0.1, -1)])
