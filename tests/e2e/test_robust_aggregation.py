"""The robust aggregation rules (`flowfl.learning.robust`) in real runs: the Flow-FL recording with
"trimmed_mean" and the FL recording with "median" (tests/e2e/conftest.py) each equal their
`flowfl replay` bit for bit (rounds.csv and the final model), and a replay of each with FedAvg
gives another model: the robots and the FL server really aggregated with the rule the config
names; and a replay at another `[learning] trim` gives another model: the robots used the run's
trim.
"""

from __future__ import annotations

import pytest

from flowfl import rundir
from tests.helpers import model_of as _model
from tests.helpers import replay_into as _replay

#: It reads shared recordings (tests/e2e/conftest.py): one xdist worker runs all their readers.
pytestmark = pytest.mark.xdist_group("feature-recordings")


def _live_equals_replay_and_differs_from_fedavg(live, same, tmp_path, rule: str, rounds: int):
    """The recording `live` aggregated with `rule`: its replay `same` is the same, a FedAvg replay is not."""
    assert rundir.RunDir(live).config().learning.aggregate == rule
    rows = (live / rundir.ROUNDS).read_bytes()
    final = _model(live)
    assert final.round >= rounds, f"too few rounds to compare: {final.round}"

    # The recorded run.toml names the rule and its parameters: the replay uses them.
    assert (same / rundir.ROUNDS).read_bytes() == rows
    again = _model(same)
    assert again.round == final.round and again.weights.tobytes() == final.weights.tobytes()

    _replay(live, tmp_path / "fedavg", "learning.aggregate=fedavg")
    other = _model(tmp_path / "fedavg")
    assert other.round == final.round
    assert other.weights.tobytes() != final.weights.tobytes(), "the robust rule did not change the model"
    return final


def test_flowfl_trimmed_mean_live_equals_replay(flowfl_features_run, flowfl_features_replay, tmp_path):
    # trim 0.34 drops one value at each end of 3 or 4 updates (smoke rounds have 3-4 learners).
    final = _live_equals_replay_and_differs_from_fedavg(flowfl_features_run, flowfl_features_replay, tmp_path,
                                                        "trimmed_mean", rounds=3)
    _replay(flowfl_features_run, tmp_path / "untrimmed", "learning.trim=0")  # the robots used the run's trim
    assert _model(tmp_path / "untrimmed").weights.tobytes() != final.weights.tobytes()


def test_fl_median_live_equals_replay(fl_features_run, fl_features_replay, tmp_path):
    _live_equals_replay_and_differs_from_fedavg(fl_features_run, fl_features_replay, tmp_path, "median", rounds=2)
