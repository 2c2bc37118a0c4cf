"""End to end: serverless Flow-FL with real robot processes, real torch training, real Zenoh."""

from __future__ import annotations

import json

import numpy as np
import pytest

from flowfl import rundir
from flowfl.analysis import rounds
from flowfl.learning.barrier import quorum_for
from flowfl.learning.scheduling import digest
from flowfl.wire.messages import LEARNER

#: It reads shared recordings (tests/e2e/conftest.py): one xdist worker runs all their readers.
pytestmark = pytest.mark.xdist_group("recordings")


def test_flowfl_learns_and_every_replica_agrees(flowfl_run):
    """The shared Flow-FL recording (tests/e2e/conftest.py). That a seeded run repeats exactly is
    test_replay's replay-equals-live check (and test_backbone's for the physics)."""
    out = flowfl_run
    records = rundir.read_rounds(out / rundir.ROUNDS)
    summaries = rounds.summarize(records, quorum_for(0.5, 6))
    agents = [json.loads((out / "agents" / f"robot-{i}.json").read_text())["learning"] for i in range(6)]
    done_everywhere = min(s["completed"] for s in agents)
    assert done_everywhere >= 3, f"only {done_everywhere} rounds completed on every robot"

    # Every replica holds the same ready list and aggregates the same weights for every round.
    for r in range(1, done_everywhere + 1):
        infos = [s["rounds"][str(r)] for s in agents]
        assert len({tuple(i["ready"]) for i in infos}) == 1, f"round {r}: ready lists differ"
        assert len({i["aggregate"] for i in infos}) == 1, f"round {r}: aggregates differ"
        learners = {rec.robot for rec in records if rec.round == r and rec.role == LEARNER}
        assert learners == set(infos[0]["ready"]), f"round {r}: learners in rounds.csv != ready list"
        assert len(learners) >= 3

    # Learning: the federated validation loss of the last complete round is below the first's.
    losses = [s.federated_loss for s in summaries if s.round <= done_everywhere]
    assert losses[-1] < losses[0], losses

    # Each learner's steps are in the state machine's order; every robot accounts for each round.
    for rec in records:
        if rec.role == LEARNER:
            assert 0 <= rec.step_ready <= rec.step_quorum_seen < rec.step_shared <= rec.step_done
            assert rec.n_samples >= 8 and np.isfinite(rec.val_loss)
    for r in range(1, done_everywhere + 1):
        assert sorted(rec.robot for rec in records if rec.round == r) == list(range(6))
    for i in range(6):  # stigmergy traffic is accounted (bytes since the robot's previous record)
        mine = [rec for rec in records if rec.robot == i]
        assert sum(rec.bytes_sent for rec in mine) > 0 and sum(rec.bytes_received for rec in mine) > 0

    # The final model is the newest aggregate the robots agree on.
    with np.load(out / rundir.FINAL_MODEL) as z:
        assert int(z["round"]) == max(s["final_round"] for s in agents)
        assert digest(z["weights"]) in {s["final_digest"] for s in agents}
        assert z["weights"].shape == (2912,) and np.isfinite(z["weights"]).all()

    # Every sample the robots recorded came with its context, in context.bin, one record each;
    # the context's first row is the observer at the sample's origin.
    from flowfl.wire.context import OWN_HEADING, OWN_XY

    samples = rundir.RunDir(out).samples(context=True)
    assert samples and all(s.context is not None for s in samples)
    assert len(rundir.RunDir(out).contexts()) == len(samples)
    assert all(s.context[0, OWN_XY].tolist() == [0.0, 0.0] and s.context[0, OWN_HEADING].tolist() == [1.0, 0.0]
               for s in samples)
