"""The context model in a live swarm (real robot processes, real Zenoh, real torch), in both modes:
every replica agrees, and the replay of the recording (context read back from context.bin) equals
live. The live runs are the shared feature recordings (tests/e2e/conftest.py), which use the
context model with the other optional learning features on."""

from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pytest

from flowfl import rundir
from flowfl.experiments import replay
from tests.helpers import flowfl

#: It reads shared recordings (tests/e2e/conftest.py): one xdist worker runs all their readers.
pytestmark = pytest.mark.xdist_group("feature-recordings")


def _replay_equals_live(live_out, replayed):
    """The replay of the recording (context read back from context.bin) has the same rounds.csv
    and final model bytes as live; return the recording."""
    assert (replayed / rundir.ROUNDS).read_bytes() == (live_out / rundir.ROUNDS).read_bytes()
    with np.load(live_out / rundir.FINAL_MODEL) as a, np.load(replayed / rundir.FINAL_MODEL) as b:
        assert a["weights"].tobytes() == b["weights"].tobytes()
    return replay.with_context(replay.load_recording(live_out))


def test_a_context_model_swarm_agrees_and_its_replay_equals_live(flowfl_features_run, flowfl_features_replay,
                                                                  tmp_path):
    live = flowfl_features_run
    agents = [json.loads((live / "agents" / f"robot-{i}.json").read_text())["learning"] for i in range(6)]
    done = min(a["completed"] for a in agents)
    assert done >= 3, f"only {done} rounds everywhere"
    for r in range(1, done + 1):
        assert len({a["rounds"][str(r)]["aggregate"] for a in agents}) == 1, f"round {r}: replicas differ"
    with np.load(live / rundir.FINAL_MODEL) as z:
        assert str(z["model"]) == "context" and z["weights"].size == 5424

    rec = _replay_equals_live(live, flowfl_features_replay)

    # The centralized baseline and the evaluation take the context model too.
    from flowfl.analysis import evaluate
    from flowfl.experiments import centralized

    central = centralized.main(live, epochs=2, out=tmp_path / "central" / rundir.CENTRALIZED_JSON)
    assert central.summary.model == "context" and central.model.weights.size == 5424
    report = evaluate.evaluate(live, out=tmp_path / "eval")
    final = report["predictors"]["final_model"]
    assert final["model"] == "context" and np.isfinite(final["ade"])

    # No test-period context reaches training: the pooled samples all start before the test period,
    # each carries the context.bin record of its own key, and no test sample's key is among them.
    rd, _cfg, pools = centralized.load(live, context=True)
    contexts = rd.contexts()
    pooled = [*pools.train, *pools.val]
    assert pooled and all(s.start < pools.test_start for s in pooled)
    for s in pooled:
        assert np.array_equal(s.context, contexts[(s.observer, s.neighbour, s.start)])
    test_keys = {k for k in contexts if k[2] >= pools.test_start}
    assert test_keys and not test_keys & {(s.observer, s.neighbour, s.start) for s in pooled}

    # readings.bin holds what each robot's sensors read at each step: the proximity rays recomputed
    # from poses.dat (6 decimals) with the sensors' reach agree, robot by robot, step by step.
    from flowfl.analysis import information
    from flowfl.experiments import ablation

    steps, poses = rundir.read_poses(live / rundir.POSES)
    rsteps, readings = rundir.RunDir(live).readings()
    assert rsteps.tolist() == steps.tolist() and readings.shape == (len(steps), 6, 10)
    np.testing.assert_allclose(information.rays(rec.cfg, poses, 0.25), readings[..., :8], atol=1e-4)
    # Two rows of the information ablation on the live run, really trained and scored.
    for row in ("track", "oracle"):
        a = ablation.run(live, row, tmp_path / f"ablation-{row}", max_steps=20)
        assert a.row == row and a.epochs >= 1 and a.n_test > 0 and np.isfinite(a.ade)
        assert ablation.read(tmp_path / f"ablation-{row}" / ablation.ABLATION_JSON) == a


def test_the_context_model_refuses_a_run_without_context(tmp_path):
    p = subprocess.run(flowfl("up", "compose/smoke.toml", "--out", str(tmp_path / "r"), "--no-progress",
                              "--set", 'learning.model="context"'), capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "record_context = true" in p.stderr and "Traceback" not in p.stderr


def test_a_context_model_with_an_fl_server_replays_bit_for_bit(fl_features_run, fl_features_replay, tmp_path):
    """FL with a server (a real server process) on the context model: the replay, which reads the
    context back from context.bin, gives the server's rounds and final model byte for byte."""
    live = fl_features_run
    with np.load(live / rundir.FINAL_MODEL) as z:
        assert str(z["model"]) == "context" and z["weights"].size == 5424
    assert sum(1 for _ in open(live / rundir.ROUNDS)) >= 3  # header + at least two rounds
    _replay_equals_live(live, fl_features_replay)
    # What a sweep does with a replay's directory: its centralized baseline and its evaluation read the
    # recording's context through the links the replay left (context.bin, readings.bin).
    from flowfl.analysis import evaluate
    from flowfl.experiments import centralized

    cell = tmp_path / "replayed"
    shutil.copytree(fl_features_replay, cell, symlinks=True)  # the shared replay stays as it was
    assert (cell / rundir.CONTEXT).is_symlink() and (cell / rundir.READINGS).is_symlink()
    (got,) = centralized.main_many([cell], "context", max_steps=20).values()
    assert got.summary.model == "context" and (cell / rundir.CENTRALIZED_JSON).exists()
    report = evaluate.evaluate(cell, out=cell / "eval")
    assert report["predictors"]["final_model"]["model"] == "context"
    assert np.isfinite(report["predictors"]["final_model"]["ade"])
