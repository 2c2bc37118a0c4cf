"""End to end: Flow-FL learning under faults, with real router, world and robot processes.

Lockstep runs repeat exactly up to the first fault, so a fault-free run of the same seed tells
which robot is a learner (or has marked itself ready) at which step; the faulty run then kills
exactly those robots there ([faults] in the config, applied by the launcher at the planned step).
"""

from __future__ import annotations

import json

import pytest

from flowfl import rundir
from flowfl.analysis.vote import final_agreement
from tests.e2e.conftest import K8_ROBOTS as K
from tests.e2e.conftest import K8_STEPS, k8_config

#: It reads shared recordings (tests/e2e/conftest.py): one xdist worker runs all their readers.
pytestmark = pytest.mark.xdist_group("k8-recording")


def rounds_of(out) -> list:
    return rundir.read_rounds(out / rundir.ROUNDS)


def learning_of(out) -> dict[int, dict]:
    res = {}
    for path in sorted((out / rundir.AGENTS).glob("robot-*.json")):
        a = rundir.read_agent(path)
        res[a.robot] = dict(a.learning)
    return res


def completed_at(rows, robots, step: int) -> int:
    """The newest round every robot of `robots` had completed by `step` (from rounds.csv)."""
    best = {}
    for r in rows:
        if r.robot in robots and 0 <= r.step_done <= step:
            best[r.robot] = max(best.get(r.robot, 0), r.round)
    return min(best.get(i, 0) for i in robots)


def done_between(rows, robot: int, start: int, end: int) -> int:
    """Rounds robot `robot` completed with step_done in [start, end)."""
    return len({r.round for r in rows if r.robot == robot and start <= r.step_done < end})


def assert_one_model_or_explained(agree: dict) -> None:
    """Every live robot is on the swarm's final model, or each one that is not misses (or alone
    holds) an update the radio had not carried to it when the run ended (robots out of range of
    each other at the end): the run says which robot and which update."""
    for robot, why in agree["others"].items():
        assert "the radio had not delivered it" in why, (robot, why)
    assert len(agree["robots"]) >= len(agree["others"]), agree


def test_two_deaths_one_a_learner_and_a_restart(run_factory, k8_run):
    """The fault-free run is the shared eight-robot recording (tests/e2e/conftest.py)."""
    steps = K8_STEPS
    rows = rounds_of(k8_run)
    # A learner in mid-epoch between steps 1000 and 1800, and another robot waiting at the
    # barrier (ready, round not started) somewhere after that, as the fault-free run says.
    learner = next((r.robot, (r.step_quorum_seen + r.step_shared) // 2) for r in sorted(rows, key=lambda r: r.step_quorum_seen)
                   if r.role == "learner" and 1000 <= r.step_quorum_seen and r.step_shared - r.step_quorum_seen >= 30)
    ready = next((r.robot, (r.step_ready + r.step_quorum_seen) // 2) for r in sorted(rows, key=lambda r: r.step_ready)
                 if r.role == "learner" and r.robot != learner[0] and r.step_ready > learner[1] + 50
                 and r.step_quorum_seen - r.step_ready >= 30)
    (a, s_a), (b, s_b) = learner, ready
    faults = f"""
[faults]
kill = [{a}, {b}]
kill_at = [{s_a}, {s_b}]
restart = [{b}]
restart_after_s = 2.0
"""
    run = run_factory(k8_config("kills", extra=faults), "kills")
    assert run.wait(300) == 0, run.output()
    frows = rounds_of(run.out)
    world = json.loads((run.out / rundir.WORLD_JSON).read_text())
    ups = [(s, r) for s, r, e in world["membership"] if e == "up"]
    back = [s for s, r in ups if r == b][1]  # robot b's second "up": the restarted process
    # Killed mid-epoch: robot a never shared the update of the round it was a learner of.
    killed_round = next(r.round for r in rows if r.robot == a and r.step_quorum_seen <= s_a < r.step_shared)
    assert not [r for r in frows if r.robot == a and r.round >= killed_round and r.step_shared >= 0], \
        "robot a shared after it was killed"
    # Rounds keep completing: per live robot, at least 60% of the fault-free run's after the first
    # kill. Robot b comes back 2 s of wall time after its kill, so how many steps it misses depends
    # on the machine's speed: 13 of 16 rounds were seen with it back ~450 steps later, 11 of 16 on
    # slower runs.
    live = [i for i in range(K) if i not in (a, b)]
    rate_clean = sum(done_between(rows, i, s_a, steps) for i in live) / len(live)
    rate_faults = sum(done_between(frows, i, s_a, steps) for i in live) / len(live)
    assert rate_faults >= 0.6 * rate_clean, (rate_faults, rate_clean)
    # The restarted robot catches up to the swarm's newest round within 100 steps, then learns again.
    mine = learning_of(run.out)[b]
    assert mine["rejoins"] >= 1 and mine["caught_up"], mine
    step_up, adopted = mine["caught_up"][0]
    assert step_up - back <= 100, (back, mine["caught_up"])
    assert adopted >= completed_at(frows, live, back), (adopted, completed_at(frows, live, back))
    assert [r for r in frows if r.robot == b and r.role == "learner" and r.step_shared > step_up], \
        "the restarted robot never learned again"
    summaries = learning_of(run.out)
    agree = final_agreement(summaries, sorted(world["live_at_end"]))
    assert_one_model_or_explained(agree)
    out = run.output()
    for robot in agree["others"]:
        assert f"robot {robot} is not on it" in out, out
    print(f"\nclean: {max(r.round for r in rows)} rounds; kills of {a} at {s_a} (learner), {b} at {s_b} "
          f"(ready), {b} back at {back}, caught up at {step_up} (round {adopted}): "
          f"{max(r.round for r in frows)} rounds; per live robot after the kill {rate_faults:.1f} vs {rate_clean:.1f}; "
          f"final model on {agree['robots']}, not on {agree['others']}")


def test_a_robot_frozen_1500_steps_under_20pct_loss_rejoins_and_all_agree(run_factory):
    # Frozen for a number of the world's steps, not of wall seconds: on a fast machine 20 s were
    # 7,000 steps and robot 2 woke 439 steps before the end, too late to be drawn a learner.
    extra = """
[faults]
freeze = [2]
freeze_at = [1000]
freeze_for_steps = 1500
"""
    run = run_factory(k8_config("frozen", 4000, extra).replace("beacon_period = 1\n", "beacon_period = 1\nloss = 0.2\n"),
                      "frozen")
    assert run.wait(400) == 0, run.output()
    world = json.loads((run.out / rundir.WORLD_JSON).read_text())
    faults = json.loads((run.out / "faults.json").read_text())
    steps = {e["event"]: e["step"] for e in faults["events"] if e.get("robot") == 2}
    assert "freeze" in steps and "wake" in steps, faults
    # The others went on while robot 2 was frozen: the world was not held by it.
    assert steps["wake"] - steps["freeze"] >= 1000, steps
    # Its lease ran out (it left the step barrier) and it came back when it woke.
    events = [(st, e) for st, r, e in world["membership"] if r == 2]
    assert [e for _, e in events] == ["up", "down", "up"], events
    assert steps["freeze"] <= events[1][0] < steps["freeze"] + 500 and events[2][0] >= steps["wake"] - 5, events
    summaries = learning_of(run.out)
    assert summaries[2]["rejoins"] >= 1, summaries[2]
    frows = rounds_of(run.out)
    assert [r for r in frows if r.robot == 2 and r.role == "learner" and r.step_shared > steps["wake"]], \
        "robot 2 never learned again after it woke"
    agree = final_agreement(summaries, sorted(world["live_at_end"]))
    assert_one_model_or_explained(agree)
    assert agree["final_round"] >= 10, agree
    print(f"\nfrozen at {steps['freeze']}, woke at {steps['wake']}; {agree['final_round']} rounds, "
          f"final model on {agree['robots']}, not on {agree['others']}")
