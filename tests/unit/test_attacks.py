"""The attack suite (`flowfl.learning.attacks`) and reputation (`flowfl.learning.reputation`) as pure
logic: which robots attack, what each attack shares or trains on (known answers), and attackers in
an in-memory Flow-FL swarm (replicas still agree, forged-free floods change nothing, suspects named)."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from flowfl.config import ATTACK_KINDS, AttackSection, ConfigError, from_dict
from flowfl.learning import attacks, reputation
from flowfl.learning.attacks import (
    Attack,
    alie_z,
    attackers,
    honest_moments,
    poisoned,
    tampered_weights,
)
from flowfl.wire.messages import Sample
from tests.unit.test_learning import Swarm, codec_digest, full

BASE = np.array([1.0, -2.0, 0.5, 0.0], dtype=np.float32)
TRAINED = np.array([1.5, -2.5, 0.5, 1.0], dtype=np.float32)  # change d = (0.5, -0.5, 0, 1)


def test_attackers_are_the_ids_given_plus_a_seeded_draw_up_to_the_fraction():
    a = AttackSection(kind="noise", robots=(4,), fraction=0.2)
    who = attackers(a, 15, run_seed=1)
    assert 4 in who and len(who) == 3  # round(0.2 * 15) = 3
    assert attackers(a, 15, run_seed=1) == who  # a function of the config
    assert attackers(AttackSection(kind="noise", fraction=1 / 15), 15, 1).__len__() == 1
    assert attackers(AttackSection(kind="none", robots=(1, 2)), 15, 1) == frozenset()
    draws = {attackers(AttackSection(kind="noise", fraction=0.2, seed=s), 15, 1) for s in range(8)}
    assert len(draws) > 1, "the draw ignores the attack's seed"


def test_alie_z_is_baruch_et_al_z_max():
    # K = 15, m = 3: s = floor(8.5) - 3 = 5, z = Phi^-1(10 / 15) = 0.4307
    assert alie_z(15, 3) == pytest.approx(0.43073, abs=1e-4)
    assert alie_z(15, 1) == pytest.approx(0.08365, abs=1e-4)  # s = 7, Phi^-1(8 / 15)
    assert alie_z(2, 2) == 0.0


def test_model_attacks_known_answers():
    a = AttackSection(kind="scale", scale=10.0, ipm_epsilon=0.5)
    d = TRAINED.astype(np.float64) - BASE
    np.testing.assert_allclose(tampered_weights("scale", a, BASE, TRAINED), BASE + 10 * d, rtol=1e-6)
    np.testing.assert_allclose(tampered_weights("sign_flip", a, BASE, TRAINED), BASE - d, rtol=1e-6)
    mu, sigma = np.array([0.1, 0.2, 0.3, 0.4]), np.array([1.0, 0.0, 2.0, 0.5])
    np.testing.assert_allclose(tampered_weights("alie", a, BASE, TRAINED, moments=(mu, sigma), z=0.5),
                               BASE + mu - 0.5 * sigma, rtol=1e-6)
    np.testing.assert_allclose(tampered_weights("ipm", a, BASE, TRAINED, moments=(mu, sigma)),
                               BASE - 0.5 * mu, rtol=1e-6)
    noisy = tampered_weights("noise", dataclasses.replace(a, noise_std=0.5), np.zeros(20000, np.float32),
                             np.ones(20000, np.float32), rng=np.random.default_rng(3))
    assert noisy.dtype == np.float32 and abs(float(noisy.std()) - 0.5) < 0.02 and abs(float(noisy.mean())) < 0.02
    with pytest.raises(ValueError):
        tampered_weights("inflate", a, BASE, TRAINED)


def test_honest_moments_use_the_others_or_the_own_change():
    own = np.array([1.0, -2.0])
    mu, sigma = honest_moments(own, [])
    assert mu.tolist() == [1.0, -2.0] and sigma.tolist() == [1.0, 2.0]
    mu, sigma = honest_moments(own, [np.array([0.0, 2.0]), np.array([2.0, 4.0])])
    assert mu.tolist() == [1.0, 3.0] and sigma.tolist() == [1.0, 1.0]


def test_poisoned_samples():
    xy = np.arange(200, dtype=np.float64).reshape(100, 2)
    s = Sample(1, 2, 40, xy)
    shifted = poisoned("poison_shift", AttackSection(shift=0.5), s)
    assert np.array_equal(shifted.xy[: attacks.POISON_FROM], xy[: attacks.POISON_FROM])  # the observed part stays
    assert np.array_equal(shifted.xy[attacks.POISON_FROM:, 1], xy[attacks.POISON_FROM:, 1] + 0.5)
    assert np.array_equal(shifted.xy[:, 0], xy[:, 0])
    rev = poisoned("poison_reverse", AttackSection(), s)
    assert np.array_equal(rev.xy, xy[::-1]) and (rev.observer, rev.neighbour, rev.start) == (1, 2, 40)
    assert np.array_equal(s.xy, np.arange(200).reshape(100, 2)), "the recorded sample was changed"


def test_poison_from_is_the_models_observed_length():
    torch = pytest.importorskip("torch")  # noqa: F841
    from flowfl.learning import model

    assert attacks.POISON_FROM == model.OBSERVED


def _attack(kind: str, **kw) -> Attack:
    return Attack(3, AttackSection(kind=kind, robots=(3,), **kw), 15, 1, frozenset({3}), max_samples=999)


def test_inflate_replay_old_and_start_step():
    w = TRAINED
    assert _attack("inflate").tamper(10, 4, BASE, w, 20, {}, None)[1] == 999
    late = _attack("inflate", start_step=100)
    before = late.tamper(10, 4, BASE, w, 20, {}, None)
    assert before[1] == 20 and np.array_equal(before[0], w), "an attacker behaves before its start step"
    assert late.tamper(100, 5, BASE, w, 20, {}, None)[1] == 999
    assert _attack("scale").tamper(10, 4, BASE, w, 0, {}, None)[1] == 0, "an abstention stays one"
    old = _attack("replay_old", replay_lag=2)
    shared = [old.tamper(10 * r, r, BASE, np.full(4, r, np.float32), r, {}, None) for r in range(1, 6)]
    assert [int(x[0][0]) for x in shared] == [1, 1, 1, 2, 3]  # from round 4 on: the update of 2 rounds before
    assert [x[1] for x in shared] == [1, 1, 1, 2, 3]


def test_alie_and_ipm_leave_the_colluders_out_of_the_honest_statistics():
    a = Attack(3, AttackSection(kind="ipm", robots=(3, 4), ipm_epsilon=1.0), 15, 1, frozenset({3, 4}), 999)
    prev_base = np.zeros(4, np.float32)
    previous = {0: (np.full(4, 1.0, np.float32), 10), 1: (np.full(4, 3.0, np.float32), 10),
                4: (np.full(4, 100.0, np.float32), 10)}  # robot 4 colludes: not honest
    w, n = a.tamper(5, 3, BASE, TRAINED, 20, previous, prev_base)
    np.testing.assert_allclose(w, BASE - 2.0, rtol=1e-6)  # mu = mean(1, 3) = 2
    assert n == 20


def test_config_checks_the_attack_section():
    def cfg(**attack):
        return from_dict({"run": {"robots": 6}, "learning": {"mode": "flowfl"}, "attack": attack}, "t.toml")

    assert cfg(kind="noise", robots=[1]).attack.robots == (1,)
    for bad, field in [({"kind": "nope"}, "kind"), ({"kind": "noise", "robots": [6]}, "robots"),
                       ({"kind": "noise", "fraction": 1.5}, "fraction"), ({"kind": "noise"}, "kind"),
                       ({"kind": "noise", "robots": [1], "ipm_epsilon": 0}, "ipm_epsilon")]:
        with pytest.raises(ConfigError, match=rf"t.toml: \[attack\] {field}"):
            cfg(**bad)
    with pytest.raises(ConfigError, match="needs \\[learning\\] mode = \"flowfl\""):
        from_dict({"learning": {"mode": "fl"}, "attack": {"kind": "drop_live", "robots": [0]}}, "t.toml")
    assert set(ATTACK_KINDS) == {"none", *attacks.MODEL_ATTACKS, *attacks.DATA_ATTACKS, "drop_live", "flood"}


# ------------------------------------------------------------------------------ reputation


def test_judge_flags_far_against_and_inflated():
    base = np.zeros(3)
    ups = {0: (np.array([1.0, 1.0, 0.0]), 20), 1: (np.array([1.2, 0.9, 0.1]), 20), 2: (np.array([0.9, 1.1, 0.0]), 20),
           3: (np.array([10.0, 10.0, 0.0]), 20), 4: (np.array([-1.0, -1.0, 0.0]), 20), 5: (np.array([1.0, 1.0, 0.0]), 500)}
    v = reputation.judge(ups, base)
    assert v[0] == () and v[1] == () and v[2] == ()
    assert v[3] == ("far",) and v[4] == ("against",) and v[5] == ("inflated",)
    assert reputation.judge(dict(list(ups.items())[:2]), base) == {}, "two updates cannot be judged"
    assert reputation.judge(ups, None) == {}


def test_the_rule_says_whom_it_clipped_or_left_out_and_only_leaving_out_flags():
    from flowfl.config import LearningSection
    from flowfl.learning import robust
    from flowfl.learning.plugins import RoundUpdate, aggregation_rule

    base = np.ones(3)
    ups = {0: (base + 0.1, 20), 1: (base + 0.2, 20), 2: (base + 0.3, 20), 3: (base + 5.0, 20)}
    rows = tuple(RoundUpdate(j, w, n) for j, (w, n) in ups.items())
    clip = aggregation_rule("clip", LearningSection(aggregate="clip"))
    # radius: the median change norm (of 0.17, 0.35, 0.52, 8.7): the two largest are clipped
    assert robust.treatment(clip, rows, base) == {2: "clipped", 3: "clipped"}
    fixed = aggregation_rule("clip", LearningSection(aggregate="clip", clip_norm=1.0))
    assert robust.treatment(fixed, rows, base) == {3: "clipped"}
    balance = aggregation_rule("balance", LearningSection(aggregate="balance"))  # 0.5 * ||base|| = 0.87
    assert robust.treatment(balance, rows, base) == {3: "rejected"}
    for name in ("fedavg", "median", "trimmed_mean"):
        assert robust.treatment(aggregation_rule(name, LearningSection(aggregate=name)), rows, base) == {}
    assert robust.treatment(clip, (), base) == {}
    v = reputation.judge(ups, base, robust.treatment(clip, rows, base))
    assert v[2] == ("clipped",) and v[3] == ("far", "clipped")
    tally = reputation.Tally()
    tally.add(v)
    tally.add(reputation.judge(ups, base, robust.treatment(balance, rows, base)))
    rep = reputation.report(tally)["robots"]
    assert rep["2"]["clipped"] == 1 and rep["2"]["flagged"] == 0  # clipping alone does not flag
    assert rep["3"]["rejected"] == 1 and rep["3"]["flagged"] == 2 and rep["3"]["suspect"]


def test_suspect_needs_repeated_flags_or_contradicted_drops():
    assert not reputation.suspect(judged=5, flagged=1)
    assert reputation.suspect(judged=4, flagged=2)
    assert not reputation.suspect(judged=10, flagged=3)
    assert reputation.suspect(judged=0, flagged=0, drops_contradicted=3)
    # an honest robot's drops are contradicted now and then; a liar's every round
    assert not reputation.suspect(judged=50, flagged=0, drops_contradicted=4, rounds=280)
    assert reputation.suspect(judged=50, flagged=0, drops_contradicted=29, rounds=280)


# ------------------------------------------------------------------------- in the swarm


@functools.cache
def _run(kind: str | None, k: int, steps: int, kw: tuple) -> Swarm:
    """A swarm run once per setting: the tests only read it."""
    sw = Swarm(k, full(k))
    if kind is not None:
        sw.tiers[2].attack = Attack(2, AttackSection(kind=kind, robots=(2,), **dict(kw)), k, 1, frozenset({2}),
                                    max_samples=10_000)
    sw.run(steps)
    return sw


def _swarm(kind: str | None, k: int = 6, steps: int = 160, **kw) -> Swarm:
    return _run(kind, k, steps, tuple(sorted(kw.items())))


def _agreement(sw: Swarm) -> set:
    """The digests of a settled round's model across replicas (two rounds back: late updates that
    a lying drop let the round complete without have reached everyone by then)."""
    last = min(t.completed for t in sw.tiers)
    assert last >= 6
    return {codec_digest(t.board.aggregate_round(last - 2)) for t in sw.tiers}


@pytest.mark.parametrize("kind", ["scale", "noise", "sign_flip", "inflate", "alie", "ipm", "replay_old"])
def test_model_attackers_change_the_model_and_replicas_still_agree(kind):
    # alie at K = 6 and one attacker has z_max = 0: it shares the honest mean, which in this swarm
    # (learners 0-4 move by 1, 2, 4, 5) is its own honest change; z = 1 moves it off.
    clean, attacked = _swarm(None), _swarm(kind, **({"alie_z": 1.0} if kind == "alie" else {}))
    assert len(_agreement(attacked)) == 1
    last = min(t.completed for t in attacked.tiers)
    assert codec_digest(attacked.tiers[0].board.aggregate_round(last)) != \
        codec_digest(clean.tiers[0].board.aggregate_round(last)), f"{kind} changed nothing"
    assert attacked.tiers[2].attack.acts.get("updates_tampered", 0) >= 3


def test_flood_and_drop_live_leave_the_final_model_and_name_the_attacker():
    clean = _swarm(None)
    flood = _swarm("flood")
    assert flood.tiers[2].attack.acts["entries_rewritten"] > 100
    last = min(t.completed for t in clean.tiers)
    assert min(t.completed for t in flood.tiers) >= last
    assert {codec_digest(t.board.aggregate_round(last)) for t in flood.tiers} == \
        {codec_digest(clean.tiers[0].board.aggregate_round(last))}, "re-stamped equal values changed a model"
    drop = _swarm("drop_live")
    assert drop.tiers[2].attack.acts["learners_dropped"] > 0
    assert len(_agreement(drop)) == 1
    for t in drop.tiers:
        rep = t.board.reputation(t.completed)
        assert rep["suspects"] == [2], rep
        assert rep["robots"]["2"]["drops_contradicted"] >= reputation.SUSPECT_DROPS


def test_every_replica_suspects_a_noisy_attacker_and_no_honest_robot():
    sw = _swarm("scale", scale=50.0)
    for t in sw.tiers:
        rep = t.board.reputation(t.completed)
        assert rep["suspects"] == [2], rep
        assert t.stats().suspects == (2,)
    clean = _swarm(None)
    assert all(t.board.reputation(t.completed)["suspects"] == [] for t in clean.tiers)


def test_a_poisoning_attacker_trains_on_poisoned_samples_the_others_on_theirs():
    sw = _swarm("poison_shift", shift=0.5)
    mine = [s for (r, _s, b) in sw.batches if r == 2 for s in b]
    theirs = [s for (r, _s, b) in sw.batches if r != 2 for s in b]
    assert mine and all((s.xy[attacks.POISON_FROM:, 1] == 0.5).all() and (s.xy[:attacks.POISON_FROM] == 0).all()
                        for s in mine)
    assert theirs and all((s.xy == 0).all() for s in theirs)
    assert sw.tiers[2].attack.acts["samples_poisoned"] >= len(mine)
