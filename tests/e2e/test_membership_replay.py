"""Replays of a recorded 8-robot learning run with faults injected (`flowfl.experiments.replay.ReplayFaults`):
deaths, radio loss, restarts, freezes and forged updates, each against the same run without them.

The pure tests of the same rules, on K tiers over a simulated radio, are in
tests/unit/test_membership.py (a dead learner dropped after the member timeout, a restarted robot
syncing to the newest round, a frozen one rejoining); the live runs with real processes killed,
restarted and frozen are tests/e2e/test_faults_learning.py. Here: what the replay's fault
injection does on a real recording, each kind of fault once.
"""

from __future__ import annotations

import numpy as np
import pytest

from flowfl import rundir
from flowfl.analysis.vote import final_agreement
from flowfl.experiments import replay
from flowfl.learning.barrier import READY, barrier_key, weights_key
from flowfl.learning.fedavg import fedavg
from flowfl.learning.stigmergy import Put
from flowfl.wire import codec
from flowfl.wire.messages import LEARNER

#: It reads shared recordings (tests/e2e/conftest.py): one xdist worker runs all their readers.
pytestmark = pytest.mark.xdist_group("k8-recording")


@pytest.fixture(scope="module")
def recording(k8_run):
    """The shared 8-robot, 4,000-step learning run (tests/e2e/conftest.py) and its replay config."""
    rec = replay.load_recording(k8_run)
    return rec, replay.replay_config(rec.cfg)


@pytest.fixture(scope="module")
def clean(recording, k8_run):
    """Its replay without faults, which is the live run, round for round."""
    rec, cfg = recording
    res = replay.run(rec, cfg)
    assert [(r.round, r.robot, r.role, r.step_ready, r.step_done) for r in res.records] == [
        (r.round, r.robot, r.role, r.step_ready, r.step_done) for r in rundir.read_rounds(k8_run / rundir.ROUNDS)]
    return res


def victims(clean: replay.ReplayResult) -> tuple[int, int, int, int]:
    """(learner, step) killed mid-epoch and (ready robot, step) killed after marking, before its round."""
    learners = sorted((r for r in clean.records if r.role == LEARNER), key=lambda r: r.step_quorum_seen)
    mid = [r for r in learners if 1200 <= r.step_quorum_seen and r.step_shared > r.step_quorum_seen + 1]
    a = mid[0]
    b = next(r for r in learners if r.robot != a.robot and r.step_ready > a.step_shared + 10
             and r.step_quorum_seen - r.step_ready > 5)
    return a.robot, a.step_quorum_seen + 1, b.robot, b.step_ready + 2


def finals(res: replay.ReplayResult) -> dict[int, tuple[int, str]]:
    return {i: (res.summaries[i]["final_round"], res.summaries[i]["final_digest"]) for i in res.alive}
def test_under_radio_loss_every_live_robot_ends_on_the_same_final_model(recording, clean):
    rec, cfg = recording
    res = replay.run(rec, cfg, faults=replay.ReplayFaults(loss=0.5, seed=4))
    agree = final_agreement(res.summaries, res.alive)
    assert agree["agreed"], agree
    assert len(set(finals(res).values())) == 1
    assert agree["final_round"] >= 0.6 * clean.final_round
    # The final model is the FedAvg of the final round's updates, recomputed from any replica.
    r = agree["final_round"]
    ups = [(u.weights, u.n_samples) for u in _board(res, 0).updates(r).values() if u.n_samples]
    assert res.final_weights.tobytes() == fedavg(ups).tobytes()


def _board(res, i):
    return res.tiers[res.alive[i]].board
def test_a_frozen_robot_rejoins_after_it_wakes(recording, clean):
    rec, cfg = recording
    learner, t1, _, _ = victims(clean)
    # Frozen for 1,000 steps: the others complete several rounds meanwhile (epochs of 40 steps),
    # so it wakes far behind and must catch up.
    res = replay.run(rec, cfg, faults=replay.ReplayFaults(freeze={learner: (t1, t1 + 1000)}))
    s = res.summaries[learner]
    assert s["rejoins"] == 1 and s["caught_up"] and s["caught_up"][0][0] - (t1 + 1000) <= 100
    assert final_agreement(res.summaries, res.alive)["agreed"]
def test_loss_deaths_and_a_restart_together(recording, clean, capsys):
    """Robot deaths (one a learner mid-epoch, one ready), a restart and 20% loss, at once."""
    rec, cfg = recording
    learner, t1, ready, t2 = victims(clean)
    faults = replay.ReplayFaults(loss=0.2, seed=4, kill={learner: t1, ready: t2}, restart={ready: t2 + 400})
    res = replay.run(rec, cfg, faults=faults)
    agree = final_agreement(res.summaries, res.alive)
    # The restarted robot syncs and learns again (under loss the rounds differ from the clean run's,
    # so whether the killed robot was a learner then is not known here: dropping a dead learner is
    # tests/unit/test_membership.py's).
    s = res.summaries[ready]
    assert s["rejoins"] == 1 and s["caught_up"], s
    step, adopted = s["caught_up"][0]
    mine = [r for r in res.records if r.robot == ready and r.step_done >= t2 + 400]
    assert all(r.round > adopted for r in mine)
    assert any(r.role == LEARNER and r.step_ready >= step for r in mine), "it never learned again"
    with capsys.disabled():
        print(f"\n8 robots, 20% loss, robots {learner} (learner, step {t1}) and {ready} (ready, step {t2}) killed, "
              f"{ready} restarted at step {t2 + 400}: rounds {[s['completed'] for s in res.summaries]} "
              f"(no faults: {[s['completed'] for s in clean.summaries]}); final round {agree['final_round']} "
              f"agreed by {agree['robots']} of live {list(res.alive)}; others {agree['others']}")
    assert len(agree["robots"]) >= len(res.alive) - 1
    assert agree["final_round"] >= 0.6 * clean.final_round
def test_forged_updates_are_refused_by_every_replica_and_never_reach_the_final_model(recording, clean):
    rec, cfg = recording
    size = clean.final_weights.size
    half = np.full(size, 0.5, np.float32)
    huge = half.copy()
    huge[7] = 1e30
    nan = half.copy()
    nan[0] = np.nan
    forged = {}
    for step in (1500, 1900, 2300):
        r = max(rr.round for rr in clean.records if rr.step_done <= step) + 1  # the round open then
        msgs = [
            Put(weights_key(r, 99), codec.encode_update(10**9, 0.0, half), 100, 99),  # the fake writer 99
            Put(weights_key(r, 1), codec.encode_update(5, 0.0, half), 100, 2),  # robot 2 writing robot 1's key
            Put(weights_key(r, 2), codec.encode_update(10**9, 0.0, half), 100, 2),  # 1e9 samples
            Put(weights_key(r, 2), codec.encode_update(5, 0.0, huge), 101, 2),  # |w| = 1e30
            Put(weights_key(r, 2), codec.encode_update(5, 0.0, np.full(size, 3e38, np.float32)), 102, 2),
            Put(weights_key(r, 2), codec.encode_update(5, 0.0, nan), 103, 2),
            Put(barrier_key(r, 99), READY, 100, 99),
        ]
        # Sent from every robot's radio, so that every replica hears each forgery first hand.
        forged[step] = tuple((i, codec.encode_vs(m)) for i in range(8) for m in msgs)
    res = replay.run(rec, cfg, faults=replay.ReplayFaults(inject=forged))
    expected = {"writer not a robot of this run", "key of another robot", "sample count out of range",
                "weights too large", "non-finite weights"}
    for i in range(8):
        refused = res.summaries[i]["refused"]
        assert expected <= set(refused), (i, refused)
        assert res.summaries[i]["final_digest"] == clean.summaries[i]["final_digest"]
    strip = [(r.round, r.robot, r.role, r.step_ready, r.step_quorum_seen, r.step_shared, r.step_done, r.n_samples)
             for r in res.records]
    assert strip == [(r.round, r.robot, r.role, r.step_ready, r.step_quorum_seen, r.step_shared, r.step_done,
                      r.n_samples) for r in clean.records]
    assert res.final_weights.tobytes() == clean.final_weights.tobytes()


