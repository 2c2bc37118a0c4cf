"""Unit tests of the fault schedule (world.faults) and the [faults] section."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flowfl import config
from flowfl.errors import ConfigError
from world import faults


def section(**kw) -> config.FaultsSection:
    return config.FaultsSection(**kw)


def test_given_robots_and_steps_are_taken_as_they_are() -> None:
    plan = faults.schedule(section(kill=(1, 4), kill_at=(300, 100), restart_after_s=2.0, freeze=(2,),
                                   freeze_at=(200,), freeze_for_s=5.0), 8, 1000, seed=3)
    assert plan == [faults.FaultEvent(100, faults.KILL, 4, 2.0), faults.FaultEvent(200, faults.FREEZE, 2, 5.0),
                    faults.FaultEvent(300, faults.KILL, 1, 2.0)]


def test_a_freeze_of_steps_wakes_at_its_step() -> None:
    plan = faults.schedule(section(freeze=(2, 5), freeze_at=(200, 700), freeze_for_steps=300), 8, 1000, seed=3)
    assert [(e.robot, e.step, e.wake_step) for e in plan] == [(2, 200, 500), (5, 700, 1000)]


def test_only_the_listed_robots_restart() -> None:
    plan = faults.schedule(section(kill=(1, 4), kill_at=(300, 100), restart_after_s=2.0, restart=(4,)), 8, 1000, 0)
    assert [(e.robot, e.seconds) for e in plan] == [(4, 2.0), (1, -1.0)]


@settings(max_examples=50, deadline=None)
@given(st.integers(1, 60), st.floats(0, 1), st.integers(100, 100_000), st.integers(0, 2**31))
def test_a_drawn_schedule_is_a_function_of_the_seed_and_stays_in_its_window(k, fraction, steps, seed) -> None:
    f = section(kill=(0,), kill_fraction=fraction, window=(0.25, 0.5))
    plan = faults.schedule(f, k, steps, seed)
    assert plan == faults.schedule(f, k, steps, seed)
    robots = [e.robot for e in plan]
    assert len(robots) == len(set(robots)) == 1 + min(k - 1, round(fraction * k))
    assert 0 in robots and all(0 <= r < k for r in robots)
    lo, hi = int(0.25 * steps), int(0.5 * steps)
    assert all(lo <= e.step < max(hi, lo + 1) for e in plan)
    assert [(e.step, e.robot) for e in plan] == sorted((e.step, e.robot) for e in plan)


def test_other_seeds_draw_other_victims() -> None:
    f = section(kill_fraction=0.25)
    plans = {tuple((e.robot, e.step) for e in faults.schedule(f, 16, 10_000, s)) for s in range(10)}
    assert len(plans) > 5


def test_partition_interval_and_the_midline() -> None:
    f = section(partition_at=10, partition_steps=5)
    assert [s for s in range(30) if faults.partitioned(f, s)] == [10, 11, 12, 13, 14]
    assert not any(faults.partitioned(section(), s) for s in range(100))
    x = np.array([-1.0, -0.1, 0.2, 3.0])
    assert not faults.across(x, 0, 1) and faults.across(x, 1, 2) and not faults.across(x, 2, 3)


@pytest.mark.parametrize("text, field", [
    ("kill = [9]", "kill"), ("freeze = [1]\nkill = [1]", "freeze"), ("kill_fraction = 1.5", "kill_fraction"),
    ("window = [0.8, 0.2]", "window"), ("freeze_for_s = 0", "freeze_for_s"), ("freeze_for_steps = -1", "freeze_for_steps"), ("kill_at = [100000]", "kill_at"),
    ("partition_steps = -1", "partition_steps"),
])
def test_bad_faults_name_the_field(tmp_path, text, field) -> None:
    p = tmp_path / "f.toml"
    p.write_text(f"[run]\nrobots = 4\nsteps = 1000\n[faults]\n{text}\n")
    with pytest.raises(ConfigError, match=rf"\[faults\] {field}"):
        config.load(p)


def test_clock_and_radio_fields(tmp_path) -> None:
    p = tmp_path / "c.toml"
    p.write_text("[clock]\nsuspend_after_s = 0\n")
    with pytest.raises(ConfigError, match=r"\[clock\] suspend_after_s"):
        config.load(p)
    p.write_text("[radio]\nbandwidth = -5\n")
    with pytest.raises(ConfigError, match=r"\[radio\] bandwidth"):
        config.load(p)
    cfg = config.Config()
    assert cfg.clock.suspend_after_s == 2.0 and cfg.radio.bandwidth == 0


KILLED_WRITER = """
import sys
import numpy as np
from flowfl import rundir
from flowfl.wire.messages import Sample
out = sys.argv[1]
poses = np.random.default_rng(0).normal(size=(7, 3))
with rundir.PoseWriter(out + "/poses.dat") as pw, rundir.TrajectoryWriter(out + "/trajectories.dat") as tw, \\
        rundir.CommGraphWriter(out + "/comm_graph.dat") as gw:
    step = 0
    while True:
        pw.write(step, poses)
        gw.write(step, np.array([[0, 1], [1, 0], [2, 5]]))
        tw.write(Sample(1, 2, step, np.ones((100, 2)) * 0.123456))
        if step % 37 == 0:
            pw.flush(); gw.flush(); tw.flush()
        if step == 3000:
            print("ready", flush=True)
        step += 1
"""


