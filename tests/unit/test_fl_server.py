"""FL with a server: the server's rounds (driven step by step by hand), the link, the robot's board."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from flowfl.config import LearningSection
from flowfl.learning.fedavg import fedavg
from flowfl.learning.fl_server import FLServer, server_quorum
from flowfl.learning.scheduling import InlineJob, RoundScheduler, State
from flowfl.learning.server_board import ServerBoard
from flowfl.wire import codec
from flowfl.wire.messages import (
    LEARNER,
    OBSERVER,
    FlDone,
    FlReady,
    FlStart,
    FlUpdate,
    Packet,
    Sample,
    View,
)
from world.infralink import InfraLink

SIZE = 6
W0 = np.arange(SIZE, dtype=np.float32) / 10


def ready(robot, rnd=1, n=20) -> Packet:
    return Packet(robot, codec.encode_fl(FlReady(robot, rnd, n)))


def update(robot, rnd, n, w, loss=0.5, sender=None) -> Packet:
    return Packet(robot if sender is None else sender,
                  codec.encode_fl(FlUpdate(robot, rnd, n, loss, np.asarray(w, np.float32))))


def decoded(out):
    return [(a.dest, codec.decode_fl(a.payload)) for a in out]


@pytest.mark.parametrize("q_f, k, want", [(0.2, 15, 3), (0.6, 15, 9), (0.2, 60, 12), (0.6, 60, 36),
                                          (0.5, 6, 3), (0.21, 15, 4), (0.5, 5, 3), (0.01, 10, 1), (1.0, 7, 7)])
def test_server_quorum_is_the_ceiling(q_f, k, want):
    assert server_quorum(q_f, k) == want


def test_learners_are_the_first_ceil_qf_k_ready_robots_in_order():
    s = FLServer(k=10, q_f=0.25, initial_weights=W0, share_timeout_steps=100)  # quorum ceil(2.5) = 3
    assert s.quorum == 3
    assert s.on_step(0, [ready(7), ready(2)]) == []  # 2 of 3: no round
    out = decoded(s.on_step(1, [ready(5), ready(0), ready(9)]))
    assert [d for d, _ in out] == [7, 2, 5]
    for _, m in out:
        assert isinstance(m, FlStart) and m.round == 1 and m.learners == (7, 2, 5)
        assert np.array_equal(m.weights, W0)
    assert s.queue == [0, 9]  # not picked: they wait, in order, for the next round
    assert [(e.step, e.robot) for e in s.ready_log] == [(0, 7), (0, 2), (1, 5), (1, 0), (1, 9)]
    # Nothing starts while round 1 is open, even with a quorum queued.
    assert s.on_step(2, [ready(4)]) == []
    # Round 1 closes when the three learners answered; DONE goes to every robot, then round 2
    # takes the first three of the FIFO (0, 9, 4) with the new global model.
    ws = {7: np.full(SIZE, 1.0), 2: np.full(SIZE, 2.0), 5: np.full(SIZE, 4.0)}
    ns = {7: 10, 2: 30, 5: 60}
    assert s.on_step(3, [update(7, 1, ns[7], ws[7]), update(2, 1, ns[2], ws[2])]) == []
    out = decoded(s.on_step(4, [update(5, 1, ns[5], ws[5], loss=0.25)]))
    dones = [(d, m) for d, m in out if isinstance(m, FlDone)]
    starts = [(d, m) for d, m in out if isinstance(m, FlStart)]
    assert [d for d, _ in dones] == list(range(10)) and all(m.learners == (7, 2, 5) and m.round == 1 for _, m in dones)
    assert out.index(dones[-1]) < out.index(starts[0])  # DONE(1) before START(2)
    expected = fedavg([(ws[j].astype(np.float32), ns[j]) for j in ws])
    assert np.allclose(expected, (10 * 1 + 30 * 2 + 60 * 4) / 100)
    assert [d for d, _ in starts] == [0, 9, 4]
    assert all(m.round == 2 and m.learners == (0, 9, 4) and np.array_equal(m.weights, expected) for _, m in starts)
    r1 = s.summary()["rounds"][0]
    assert r1["used"] == [2, 5, 7] and r1["total_samples"] == 100 and not r1["timed_out"]
    assert r1["federated_loss"] == pytest.approx((10 * 0.5 + 30 * 0.5 + 60 * 0.25) / 100)
    assert s.final_model()[0] == 1 and np.array_equal(s.final_model()[1], expected)


def test_bad_and_late_updates_are_rejected_and_counted(caplog):
    caplog.set_level(logging.WARNING, logger="flowfl.server")
    s = FLServer(k=6, q_f=0.5, initial_weights=W0, share_timeout_steps=50)
    s.on_step(0, [ready(0), ready(1), ready(2), ready(3)])
    good = np.ones(SIZE)
    s.on_step(1, [
        update(3, 1, 5, good),                 # not a learner of round 1 (queued for round 2)
        update(0, 2, 5, good),                 # a round that is not open
        update(0, 1, 5, good, sender=1),       # robot field does not match the sender
        update(0, 1, 5, np.ones(SIZE + 1)),    # wrong size: counts as robot 0's answer
        update(0, 1, 5, good),                 # a second update
        update(1, 1, 5, np.full(SIZE, np.nan)),  # NaN
        Packet(2, b"\x93garbage"),            # not an FL message
        Packet(4, codec.encode_fl(FlDone(1, (0,)))),  # a server message sent to the server
        update(2, 1, -3, good),               # negative count
        update(2, 1, 5, good),                # too late to replace it: a second update
    ])
    rej = s.rejected
    assert rej["update from a robot that is not a learner of the round"] == 1
    assert rej["update for a round that is not open"] == 1
    assert rej["update whose robot id does not match its sender"] == 1
    assert rej["invalid update: wrong weight shape"] == 1
    assert rej["second update from a learner"] == 2
    assert rej["invalid update: non-finite weights"] == 1
    assert rej["invalid update: sample count out of range"] == 1
    assert rej["malformed payload"] == 1 and rej["a server message sent to the server"] == 1
    assert s.rejected_total() == 10
    # All three learners answered (with nothing valid): round 1 closed at step 1, global unchanged.
    r1 = s.rounds[0]
    assert r1.step_done == 1 and r1.used == () and not r1.aggregated
    assert s.final_model()[0] == 0 and np.array_equal(s.final_model()[1], W0)
    s.on_step(2, [update(1, 1, 5, good)])  # a late update of a closed round
    assert s.rejected["late update (its round is closed)"] == 1
    # Each reason is logged once, however often it happens.
    second = [r for r in caplog.records if "second update" in r.getMessage()]
    assert len(second) == 1


def test_a_round_times_out_and_aggregates_what_arrived():
    s = FLServer(k=4, q_f=0.5, initial_weights=W0, share_timeout_steps=10)
    s.on_step(0, [ready(1), ready(3)])  # round 1 starts at step 0 with learners 1, 3
    s.on_step(2, [update(1, 1, 8, np.full(SIZE, 3.0))])
    assert s.on_step(9, []) == [] and s.open is not None
    out = decoded(s.on_step(10, [ready(0)]))
    assert [d for d, m in out if isinstance(m, FlDone)] == [0, 1, 2, 3]
    r1 = s.rounds[0]
    assert r1.timed_out and r1.used == (1,) and r1.answered == [1] and r1.step_done == 10
    assert np.array_equal(s.global_weights, np.full(SIZE, 3.0, np.float32))
    # Robot 3 answers late: rejected; robot 1 queues again; round 2 starts with 0 and 1.
    out = decoded(s.on_step(11, [update(3, 1, 8, np.ones(SIZE)), ready(1)]))
    assert s.rejected == {"late update (its round is closed)": 1}
    assert [(d, m.round, m.learners) for d, m in out] == [(0, 2, (0, 1)), (1, 2, (0, 1))]


def test_a_robot_is_queued_once():
    s = FLServer(k=4, q_f=0.5, initial_weights=W0, share_timeout_steps=10)
    s.on_step(0, [ready(2), ready(2), ready(2, 3)])
    assert s.queue == [2] and s.ignored == {"ready from a robot already waiting": 2}
    s.on_step(1, [ready(0), ready(0)])  # round 1: (2, 0); a learner's READY before it answered
    assert s.queue == [] and s.open.learners == (2, 0)
    s.on_step(2, [Packet(9, codec.encode_fl(FlReady(9, 1, 5)))])  # an id outside the run
    assert s.rejected == {"ready whose robot id does not match its sender": 1} and s.queue == []


def test_link_delivers_after_the_latency_in_order():
    link = InfraLink(latency_steps=3, k=4)
    link.send_up(5, 2, [b"a", b"bb"])
    link.send_up(5, 0, [b"c"])
    link.send_up(6, 1, [b"d"])
    assert link.take_up(7) == ()
    assert link.take_up(8) == (Packet(2, b"a"), Packet(2, b"bb"), Packet(0, b"c"))
    assert link.take_up(9, server_live=False) == ()
    link.send_down(8, 3, b"x")
    link.send_down(8, 3, b"y")
    link.send_down(8, 1, b"z")
    link.send_down(8, 7, b"nobody")
    assert link.take_down(10) == {}
    assert link.take_down(11, live={3}) == {3: (b"x", b"y")}
    st = link.stats()
    assert (st.up_packets, st.up_bytes, st.down_packets, st.down_bytes) == (4, 5, 3, 3)
    assert st.dropped_up == 1 and st.dropped_down == 2  # d (no server); z (robot 1 down) and robot 7
    with pytest.raises(ValueError):
        InfraLink(0, 4)


# ---------------------------------------------------------------- robots' boards + server, by hand


def toy_train(base, samples, seed):
    """A deterministic local epoch: move the weights by the mean of the samples' first x."""
    shift = float(np.mean([s.xy[0, 0] for s in samples]))
    return np.asarray(base, np.float32) + np.float32(shift), 1.0 / (1 + seed)


def sample(robot, start, value) -> Sample:
    return Sample(robot, (robot + 1) % 5, start, np.full((100, 2), float(value)))


def simulate(k=5, q_f=0.4, quota=2, steps=400, latency=2, every=None, timeout=600):
    """K robot schedulers over ServerBoards and one FLServer, linked through an InfraLink."""
    cfg = LearningSection(mode="fl", quota=quota, q_f=q_f, epoch_steps=3, share_timeout_steps=timeout)
    robots = [RoundScheduler(i, cfg, ServerBoard(i, k, q_f, SIZE), toy_train, InlineJob, W0) for i in range(k)]
    server = FLServer(k, q_f, W0, timeout)
    link = InfraLink(latency, k)
    every = every or [5 + 3 * i for i in range(k)]  # robot i completes a sample every `every[i]` steps
    records = []
    for step in range(steps):
        down = link.take_down(step)
        for i, r in enumerate(robots):
            new = [sample(i, step, i + 1)] if step % every[i] == 0 and step else []
            out = r.on_step(View(step, i, (0.0, 0.0, 0.0), downlink=down.get(i, ())), [], new)
            assert out.radio == ()
            link.send_up(step, i, out.uplink)
            records.extend(r.take_records())
        for a in server.on_step(step, link.take_up(step)):
            link.send_down(step, a.dest, a.payload)
    return robots, server, records


def test_robots_and_server_complete_rounds_whose_learners_are_the_first_ready():
    robots, server, records = simulate()
    summary = server.summary()
    done = [r for r in summary["rounds"] if r["step_done"] >= 0]
    assert len(done) >= 5
    # Each round's learners are the first `quorum` robots of the ready FIFO (replayed here).
    fifo, order = [], iter(summary["ready_order"])
    for rnd in summary["rounds"]:
        while len(fifo) < server.quorum:
            fifo.append(next(order)["robot"])
        assert rnd["learners"] == fifo[: server.quorum]
        del fifo[: server.quorum]
    # rounds.csv as the robots account for it: every robot has every completed round, with its role.
    for rnd in done:
        rows = {rec.robot: rec for rec in records if rec.round == rnd["round"]}
        assert sorted(rows) == list(range(5)), rnd["round"]
        assert {j for j, rec in rows.items() if rec.role == LEARNER} == set(rnd["learners"])
        for j, rec in rows.items():
            if rec.role == LEARNER:
                assert 0 <= rec.step_ready <= rec.step_quorum_seen < rec.step_shared <= rec.step_done
                assert rec.n_samples >= 2 and rec.n_samples == rnd["n_samples"][str(j)]
            else:
                assert rec.role == OBSERVER and rec.step_done >= rnd["step_done"]
    # The server's global model is FedAvg of the learners' toy epochs, chained over the rounds.
    assert server.rejected_total() == 0 and all(r["aggregated"] and not r["timed_out"] for r in done)
    assert np.all(server.final_model()[1] > W0)
    # A learner started round r from the aggregate of round r-1 (its board holds it).
    for rob in robots:
        for r, start in rob.board.starts.items():
            if r > 1 and robots[0].board.aggregate_round(r - 1) is not None:
                assert np.array_equal(start.weights, robots[0].board.aggregate_round(r - 1))


def test_same_inputs_same_rounds():
    a = simulate()[2]
    b = simulate()[2]
    assert a == b


def test_a_robot_not_picked_waits_and_learns_in_a_later_round():
    # Robots 0..2 fill their quota fast, robot 3 and 4 slowly; quorum ceil(0.4 * 5) = 2.
    robots, server, records = simulate(every=[3, 3, 3, 40, 40], steps=300)
    summary = server.summary()
    picked = [r["learners"] for r in summary["rounds"]]
    assert all(len(ls) == 2 for ls in picked)
    # Robot 2 was ready with 0 and 1 for round 1 and was not picked: it learns in round 2.
    assert picked[0] == [0, 1] and 2 in picked[1]
    mine = {rec.round: rec.role for rec in records if rec.robot == 2}
    assert mine[1] == OBSERVER and mine[2] == LEARNER
    assert all(r.state in (State.IDLE, State.BARRIER, State.LEARNING, State.SHARING) for r in robots)
