"""End to end: FL with a server (mode fl) with real processes: world, FL server, robots, Zenoh, torch."""

from __future__ import annotations

import numpy as np
import pytest

from flowfl import rundir
from flowfl.wire.messages import LEARNER
from tests.e2e.conftest import FL_LATENCY as LATENCY

#: It reads shared recordings (tests/e2e/conftest.py): one xdist worker runs all their readers.
pytestmark = pytest.mark.xdist_group("recordings")

K = 6


def test_fl_server_rounds_take_the_first_ready_robots(fl_run):
    """The shared FL recording (tests/e2e/conftest.py). That a seeded run repeats exactly is
    test_replay's replay-equals-live check."""
    out = fl_run
    server = rundir.read_server(out / rundir.SERVER_JSON)
    assert server["quorum"] == 3  # ceil(0.4 * 6); Flow-FL's barrier would take round(2.4) = 2
    done = [r for r in server["rounds"] if r["step_done"] >= 0]
    assert len(done) >= 3, f"only {len(done)} rounds completed"
    assert server["rejected_total"] == 0, server["rejected"]
    # A normal end is quiet: the server and every robot saw the world end the run.
    for log in (out / "logs").glob("*.log"):
        assert "the world is gone" not in log.read_text(), log.name
    assert server["ended"] == "run over"

    # Each round's learners are the first ceil(q_F K) robots of the server's ready FIFO.
    fifo, order = [], iter(server["ready_order"])
    for rnd in server["rounds"]:
        while len(fifo) < server["quorum"]:
            fifo.append(next(order))
        picked, fifo = fifo[: server["quorum"]], fifo[server["quorum"]:]
        assert rnd["learners"] == [e["robot"] for e in picked], rnd
        assert all(e["step"] <= rnd["step_start"] for e in picked)

    # rounds.csv (what the robots recorded) agrees with the server, and with the link's latency:
    # a READY sent at step t is queued at t + L; START sent at s arrives at s + L; DONE likewise.
    records = rundir.read_rounds(out / rundir.ROUNDS)
    ready_step = {}
    fifo, order = [], iter(server["ready_order"])
    for rnd in server["rounds"]:
        while len(fifo) < server["quorum"]:
            fifo.append(next(order))
        for e in fifo[: server["quorum"]]:
            ready_step[(rnd["round"], e["robot"])] = e["step"]
        fifo = fifo[server["quorum"]:]
    for rnd in done:
        r = rnd["round"]
        rows = {rec.robot: rec for rec in records if rec.round == r}
        assert sorted(rows) == list(range(K)), f"round {r}: rows of robots {sorted(rows)}"
        assert sorted(j for j, rec in rows.items() if rec.role == LEARNER) == sorted(rnd["learners"])
        for j, rec in rows.items():
            assert rec.step_done == rnd["step_done"] + LATENCY
            if rec.role == LEARNER:
                assert rec.step_ready + LATENCY == ready_step[(r, j)]
                assert rec.step_quorum_seen == rnd["step_start"] + LATENCY
                assert rec.step_quorum_seen < rec.step_shared < rec.step_done
                assert rec.n_samples == rnd["n_samples"][str(j)] and np.isfinite(rec.val_loss)
                assert rec.bytes_sent > 0 and rec.bytes_received > 0  # READY/UPDATE up, START/DONE down

    # The final model is the server's newest aggregate, finite, of the paper's size.
    m = rundir.read_model(out / rundir.FINAL_MODEL)
    assert m.round == server["final_round"] == done[-1]["round"]
    assert m.weights.shape == (2912,) and np.isfinite(m.weights).all()

    world = rundir.read_world(out / rundir.WORLD_JSON)
    link = world.link
    assert link["latency_steps"] == LATENCY and link["up_packets"] > 0 and link["down_packets"] > 0
    assert link["dropped_up"] == 0 and link["dropped_down"] == 0 and link["server_missed_answers"] == 0
    assert world.missed_answers == 0
