"""The robust aggregation rules (`flowfl.learning.robust`) in real runs: a live Flow-FL run with
"trimmed_mean" and a live FL run with "median" each equal their `flowfl replay` bit for bit
(rounds.csv and the final model), and a replay of each with FedAvg gives another model: the robots
and the FL server really aggregated with the rule the config names; and a replay at another
`[learning] trim` gives another model: the robots used the run's trim.
"""

from __future__ import annotations

from flowfl import rundir
from tests.e2e.test_plugins import _model, _replay
from tests.helpers import ROOT, finished_run


def _live_equals_replay_and_differs_from_fedavg(tmp_path, sets: tuple[str, ...], steps: int, rounds: int):
    """Run compose/smoke.toml live with `sets`, check its replay and a FedAvg replay; (run dir, final model)."""
    args = [a for s in sets for a in ("--set", s)]
    live = finished_run(ROOT / "compose" / "smoke.toml", tmp_path / "live", "--steps", str(steps), *args)
    rows = (live.out / rundir.ROUNDS).read_bytes()
    final = _model(live.out)
    assert final.model == "delta" and final.round >= rounds, f"too few rounds to compare: {final.round}"

    _replay(live.out, tmp_path / "same")  # the recorded run.toml names the rule and its parameters
    assert (tmp_path / "same" / rundir.ROUNDS).read_bytes() == rows
    again = _model(tmp_path / "same")
    assert again.round == final.round and again.weights.tobytes() == final.weights.tobytes()

    _replay(live.out, tmp_path / "fedavg", "learning.aggregate=fedavg")
    other = _model(tmp_path / "fedavg")
    assert other.round == final.round
    assert other.weights.tobytes() != final.weights.tobytes(), "the robust rule did not change the model"
    return live.out, final


def test_flowfl_trimmed_mean_live_equals_replay(tmp_path):
    # trim 0.34 drops one value at each end of 3 or 4 updates (smoke rounds have 3-4 learners).
    run_dir, final = _live_equals_replay_and_differs_from_fedavg(
        tmp_path, ("learning.model=delta", "learning.aggregate=trimmed_mean", "learning.trim=0.34"),
        steps=3000, rounds=3)
    _replay(run_dir, tmp_path / "untrimmed", "learning.trim=0")  # the robots used the run's trim
    assert _model(tmp_path / "untrimmed").weights.tobytes() != final.weights.tobytes()


def test_fl_median_live_equals_replay(tmp_path):
    _live_equals_replay_and_differs_from_fedavg(
        tmp_path, ("learning.model=delta", "learning.mode=fl", "learning.aggregate=median"),
        steps=2000, rounds=2)
