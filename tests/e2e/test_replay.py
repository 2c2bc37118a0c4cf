"""Replay: the learning of a recorded run in one process equals the live run's (real processes)."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest

from flowfl import rundir
from flowfl.experiments import replay
from tests.e2e.conftest import FLOWFL_STEPS
from tests.helpers import flowfl

#: It reads shared recordings (tests/e2e/conftest.py): one xdist worker runs all their readers.
pytestmark = pytest.mark.xdist_group("recordings")


def test_replay_of_a_lossless_live_run_gives_the_same_rounds_and_final_weights(flowfl_run, tmp_path):
    """The shared Flow-FL recording (tests/e2e/conftest.py)."""
    rec = replay.load_recording(flowfl_run)
    cfg = replay.replay_config(rec.cfg)
    res = replay.run(rec, cfg)
    out = tmp_path / "replayed"
    replay.write_outputs(out, rec, cfg, res)

    live_rows = (flowfl_run / rundir.ROUNDS).read_bytes()
    assert live_rows.count(b"\n") > 12, "the live run completed too few rounds to compare"
    assert (out / rundir.ROUNDS).read_bytes() == live_rows
    with np.load(flowfl_run / rundir.FINAL_MODEL) as a, np.load(out / rundir.FINAL_MODEL) as b:
        assert int(a["round"]) == int(b["round"]) >= 3
        assert a["weights"].tobytes() == b["weights"].tobytes()
    # Test-period samples were recorded, never trained on (the split is in time, 80/20).
    assert sum(s["withheld_test_samples"] for s in res.summaries) > 0
    records = rundir.read_rounds(out / rundir.ROUNDS)
    assert all(r.step_ready < 0.8 * FLOWFL_STEPS for r in records if r.role == "learner")
    _same_with_epoch_workers(rec, cfg, res, tmp_path / "pooled", live_rows)

    # Other settings replay too (the sweep's use): q_F 1.0 needs every robot, so fewer rounds.
    cfg2 = replay.replay_config(rec.cfg, q_f=1.0)
    res2 = replay.run(rec, cfg2)
    assert 0 < res2.final_round < res.final_round


def test_replay_of_a_live_fl_run_gives_the_same_rounds_and_server_model(fl_run, tmp_path):
    """The shared FL recording (tests/e2e/conftest.py)."""
    rec = replay.load_recording(fl_run)
    cfg = replay.replay_config(rec.cfg)
    assert cfg.learning.mode == "fl"
    res = replay.run(rec, cfg)
    out = tmp_path / "replayed"
    replay.write_outputs(out, rec, cfg, res)
    live_rows = (fl_run / rundir.ROUNDS).read_bytes()
    assert live_rows.count(b"\n") > 12
    assert (out / rundir.ROUNDS).read_bytes() == live_rows
    with np.load(fl_run / rundir.FINAL_MODEL) as a, np.load(out / rundir.FINAL_MODEL) as b:
        assert int(a["round"]) == int(b["round"]) >= 2
        assert a["weights"].tobytes() == b["weights"].tobytes()
    _same_with_epoch_workers(rec, cfg, res, tmp_path / "pooled", live_rows)


def _same_with_epoch_workers(rec, cfg, res, out, live_rows: bytes) -> None:
    """The replay with its local epochs in 2 worker processes (`flowfl replay --workers 2`) gives
    the same bytes as in one process, and as live."""
    pooled = replay.run(rec, cfg, workers=2)
    replay.write_outputs(out, rec, cfg, pooled)
    assert (out / rundir.ROUNDS).read_bytes() == live_rows
    assert pooled.final_round == res.final_round
    assert pooled.final_weights.tobytes() == res.final_weights.tobytes()


def test_replay_refuses_what_is_not_a_run(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "a-file").write_text("x")
    for target, expect in ((tmp_path / "missing", "does not exist"),
                           (tmp_path / "empty", "not a flowfl run directory: no run.toml"),
                           (tmp_path / "a-file", "is not a directory")):
        p = subprocess.run(flowfl("replay", str(target)), capture_output=True, text=True, timeout=60)
        assert p.returncode == 2, p.stderr
        assert expect in p.stderr and "Traceback" not in p.stderr
    partial = tmp_path / "partial"
    partial.mkdir()
    rundir.write_run_toml(partial / rundir.RUN_TOML, {"run": {"robots": 3}})
    p = subprocess.run(flowfl("replay", str(partial)), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "trajectories.dat" in p.stderr and "Traceback" not in p.stderr
