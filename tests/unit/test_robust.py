"""The robust aggregation rules (`flowfl.learning.robust`): known answers, order independence bit
for bit, the base=None fallbacks, the contract probe, their `[learning]` parameters."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from flowfl import config
from flowfl.config import AGGREGATE_RULES, LearningSection
from flowfl.errors import ConfigError
from flowfl.learning import fedavg, plugin_checks, plugins, robust
from flowfl.learning.plugins import RoundUpdate

ROBUST = ("median", "trimmed_mean", "clip", "balance")
RULES = {name: plugins.aggregation_rule(name) for name in ROBUST}


def _w(*values: float) -> np.ndarray:
    a = np.array(values, dtype=np.float32)
    a.setflags(write=False)
    return a


def _ups(*rows: tuple[tuple[float, ...], int]) -> tuple[RoundUpdate, ...]:
    """Updates of robots 0, 1, ... from (weights, sample count) pairs."""
    return tuple(RoundUpdate(i, _w(*w), n) for i, (w, n) in enumerate(rows))


def _permutations(ups):
    return itertools.permutations(ups) if len(ups) <= 5 else (ups, ups[::-1], ups[1:] + ups[:1])


# ------------------------------------------------------------------ registry and contract

def test_each_is_registered_by_name_and_passes_the_contract_probe():
    for name in ROBUST:
        assert AGGREGATE_RULES[name].startswith("flowfl.learning.robust:")
        for size in (2912, 3040, 1):  # the paper and delta models' sizes, and a tiny one
            plugin_checks.check_rule(RULES[name], size, name)
            plugin_checks.check_rule(plugins.aggregation_rule(name, LearningSection()), size, name)


def test_the_run_parameters_are_bound_from_the_learning_section():
    ups = _ups(((0.0,), 1), ((1.0,), 1), ((2.0,), 1), ((3.0,), 1), ((100.0,), 1))
    assert plugins.aggregation_rule("fedavg", LearningSection()) is fedavg.fedavg_rule  # nothing to bind
    assert plugins.aggregation_rule("median", LearningSection()) is robust.median_rule
    untrimmed = plugins.aggregation_rule("trimmed_mean", LearningSection(trim=0.0))
    assert untrimmed(ups, None)[0] == pytest.approx(106 / 5)
    assert plugins.aggregation_rule("trimmed_mean", LearningSection())(ups, None)[0] == 2.0
    clip = plugins.aggregation_rule("clip", LearningSection(clip_norm=0.5))
    assert clip(_ups(((10.0,), 1)), _w(0.0))[0] == 0.5
    strict = plugins.aggregation_rule("balance", LearningSection(balance_gamma=0.01))
    base = _w(10.0)
    assert strict(_ups(((11.0,), 1)), base).tobytes() == base.tobytes()  # refused at gamma 0.01
    assert RULES["balance"](_ups(((11.0,), 1)), base)[0] == 11.0  # accepted at the default 0.5


@pytest.mark.parametrize("field, value", [("trim", 0.5), ("trim", -0.1), ("clip_norm", -1.0),
                                          ("clip_norm", float("inf")), ("balance_gamma", 0.0)])
def test_bad_parameters_are_refused_in_one_line(field, value):
    with pytest.raises(ConfigError, match=rf"^t\.toml: \[learning\] {field}: expected .*, got") as err:
        config.from_dict({"learning": {field: value}}, "t.toml")
    assert "\n" not in str(err.value)


def test_unknown_rule_names_list_the_builtins():
    with pytest.raises(ConfigError, match="expected one of fedavg, median, trimmed_mean, clip, balance or"):
        config.from_dict({"learning": {"aggregate": "krum"}}, "t.toml")


# ------------------------------------------------------------------ known answers

def test_median_of_three_ignores_one_outlier():
    ups = _ups(((1.0, 1.0), 5), ((2.0, 2.0), 1), ((1000.0, -1000.0), 90))
    np.testing.assert_array_equal(RULES["median"](ups, None), _w(2.0, 1.0))


def test_median_is_unweighted_and_of_an_even_count_the_midpoint():
    ups = _ups(((0.0,), 1), ((1.0,), 1), ((3.0,), 1000), ((10.0,), 1))
    np.testing.assert_array_equal(RULES["median"](ups, _w(5.0)), _w(2.0))  # counts and base do not matter


def test_trimmed_mean_of_five_drops_one_at_each_end_per_coordinate():
    ups = _ups(((0.0, 5.0), 1), ((1.0, -100.0), 1), ((2.0, 1.0), 1), ((3.0, 2.0), 1), ((100.0, 3.0), 50))
    np.testing.assert_array_equal(RULES["trimmed_mean"](ups, None), _w(2.0, 2.0))


@pytest.mark.parametrize("n, trim, k", [(1, 0.2, 0), (4, 0.2, 0), (5, 0.2, 1), (9, 0.2, 1), (10, 0.2, 2),
                                        (10, 0.0, 0), (3, 0.49, 1), (2, 0.49, 0), (7, 0.45, 3)])
def test_trimmed_count_is_floor_of_trim_n_and_leaves_one(n, trim, k):
    assert robust.trimmed_count(n, trim) == k
    assert n - 2 * k >= 1


def test_trimmed_mean_of_too_few_updates_is_the_plain_mean():
    ups = _ups(((0.0,), 1), ((1.0,), 9), ((8.0,), 1))
    np.testing.assert_array_equal(RULES["trimmed_mean"](ups, None), _w(3.0))


def test_clip_bounds_a_huge_update_to_the_median_change():
    base = _w(1.0, 1.0)
    ups = _ups(((2.0, 1.0), 1), ((1.0, 2.0), 1), ((101.0, 1.0), 1))  # changes of norm 1, 1, 100
    np.testing.assert_allclose(RULES["clip"](ups, base), _w(1 + 2 / 3, 1 + 1 / 3))  # tau = 1
    fixed = robust.clip_rule(ups, base, clip_norm=0.5)
    np.testing.assert_allclose(fixed, _w(1 + 1 / 3, 1 + 1 / 6))


def test_clip_weights_the_clipped_changes_by_sample_count():
    base = _w(0.0)
    ups = _ups(((1.0,), 3), ((-1.0,), 1), ((50.0,), 4))  # norms 1, 1, 50: tau 1
    np.testing.assert_allclose(RULES["clip"](ups, base), _w((3 - 1 + 4) / 8))


def test_balance_refuses_a_far_update_and_averages_the_rest_as_fedavg():
    base = _w(3.0, 4.0)  # norm 5: accepted within 2.5 at gamma 0.5
    near = _ups(((3.0, 5.0), 2), ((4.0, 4.0), 6))
    far = RoundUpdate(7, _w(30.0, 40.0), 100)
    out = RULES["balance"]((*near, far), base)
    assert out.tobytes() == fedavg.fedavg([(u.weights, u.n_samples) for u in near]).tobytes()
    assert [u.robot for u in robust.balance_accepted((far, *near), base)] == [0, 1]


def test_balance_with_nothing_accepted_keeps_the_base():
    base = _w(3.0, 4.0)
    out = RULES["balance"](_ups(((30.0, 40.0), 1), ((-30.0, 4.0), 1)), base)
    assert out.tobytes() == base.tobytes() and out.dtype == np.float32


# ------------------------------------------------------------------ base None

def test_base_none_median_and_trimmed_mean_do_not_use_the_base():
    ups = _ups(((0.0, 1.0), 1), ((1.0, 5.0), 2), ((7.0, 2.0), 3))
    for name in ("median", "trimmed_mean"):
        assert RULES[name](ups, None).tobytes() == RULES[name](ups, _w(9.0, 9.0)).tobytes()


def test_base_none_clip_centres_on_the_coordinate_wise_median():
    ups = _ups(((0.0,), 1), ((1.0,), 1), ((10.0,), 1))  # median 1; changes -1, 0, 9; tau 1
    np.testing.assert_array_equal(RULES["clip"](ups, None), _w(1.0))


def test_base_none_balance_filters_by_distance_to_the_median():
    ups = _ups(((3.0, 4.0), 1), ((3.0, 5.0), 3), ((300.0, 400.0), 1))  # median (3, 5), norm ~5.8
    out = RULES["balance"](ups, None)
    np.testing.assert_array_equal(out, fedavg.fedavg([(ups[0].weights, 1), (ups[1].weights, 3)]))
    lone = _ups(((0.0, 0.0), 1), ((1.0, 0.0), 1))  # median (0.5, 0): neither within 0.25 of it
    np.testing.assert_array_equal(RULES["balance"](lone, None), _w(0.5, 0.0))


# ------------------------------------------------------------------ properties

@st.composite
def rounds(draw):
    n = draw(st.integers(1, 7))
    size = draw(st.integers(1, 12))
    robots = draw(st.lists(st.integers(0, 63), min_size=n, max_size=n, unique=True))
    value = st.floats(-1000, 1000, width=32, allow_nan=False)
    ups = []
    for r in sorted(robots):
        w = np.array(draw(st.lists(value, min_size=size, max_size=size)), dtype=np.float32)
        if draw(st.booleans()) and ups:
            w = ups[0].weights.copy()  # ties: equal weights from two learners
        w.setflags(write=False)
        ups.append(RoundUpdate(r, w, draw(st.integers(1, 200))))
    base = None
    if draw(st.booleans()):
        base = np.array(draw(st.lists(value, min_size=size, max_size=size)), dtype=np.float32)
        base.setflags(write=False)
    return tuple(ups), base


@pytest.mark.parametrize("name", ROBUST)
@settings(max_examples=150, deadline=None)
@given(case=rounds(), data=st.data())
def test_every_rule_is_order_independent_bit_for_bit_and_sound(name, case, data):
    ups, base = case
    rule = RULES[name]
    before = [u.weights.tobytes() for u in ups]
    out = rule(ups, base)
    assert isinstance(out, np.ndarray) and out.dtype == np.float32 and out.shape == ups[0].weights.shape
    assert np.isfinite(out).all()
    shuffled = data.draw(st.permutations(ups))
    assert rule(tuple(shuffled), base).tobytes() == out.tobytes()
    assert rule(list(reversed(ups)), base).tobytes() == out.tobytes()
    assert [u.weights.tobytes() for u in ups] == before  # inputs untouched
    assert rule(ups, base).tobytes() == out.tobytes()  # no state between calls
    lo = np.min([u.weights for u in ups], axis=0)
    hi = np.max([u.weights for u in ups], axis=0)
    if name in ("median", "trimmed_mean") or (name == "balance" and base is None):
        # within the updates' range per coordinate (up to float32 rounding)
        assert np.all(out >= lo - 1e-3 * (1 + np.abs(lo))) and np.all(out <= hi + 1e-3 * (1 + np.abs(hi)))


@settings(max_examples=60, deadline=None)
@given(case=rounds())
def test_a_single_update_is_returned_by_median_trimmed_mean_and_clip(case):
    ups, base = case
    one = ups[:1]
    for name in ("median", "trimmed_mean", "clip"):
        np.testing.assert_allclose(RULES[name](one, base), one[0].weights, rtol=1e-6, atol=1e-3)


@settings(max_examples=60, deadline=None)
@given(case=rounds())
def test_balance_accepting_every_update_is_fedavg_bit_for_bit(case):
    ups, base = case
    ref = np.median([u.weights for u in ups], axis=0) if base is None else base
    assume(np.any(ref != 0))  # around a zero reference the bound is 0 whatever gamma
    # gamma = inf accepts every update (1e30 did not: times a tiny reference norm it is still tiny)
    out = robust.balance_rule(ups, base, balance_gamma=math.inf)
    assert out.tobytes() == fedavg.fedavg_rule(ups, base).tobytes()


def test_every_permutation_of_a_real_sized_round_gives_the_same_bits():
    rng = np.random.default_rng(3)
    base = rng.normal(0, 0.1, 3040).astype(np.float32)
    ups = tuple(RoundUpdate(r, (base + rng.normal(0, 0.02, 3040)).astype(np.float32), int(n))
                for r, n in zip((2, 5, 11, 12, 40), (8, 17, 9, 8, 30), strict=True))
    for name in ROBUST:
        ref = RULES[name](ups, base).tobytes()
        assert all(RULES[name](p, base).tobytes() == ref for p in _permutations(ups))
