"""The worked plug-in examples of docs/plugins.md through live runs and replay (real processes).

One live Flow-FL run uses both examples (`flowfl_examples.clipped:clipped_fedavg` to aggregate,
`flowfl_examples.mlp:mlp` to forecast); `flowfl replay` of it gives the same rounds.csv and
final model bit for bit, and a replay with FedAvg instead gives another model: the rule is
what made the run's result. A plug-in that breaks its contract is refused by `flowfl replay`
before any round. The FL server takes its rule through the same `plugins.aggregation_rule` as
the robots (a plug-in rule in the server: tests/unit/test_plugins.py; the server process using a
rule other than FedAvg live: test_robust_aggregation's median).
"""

from __future__ import annotations

import subprocess
import textwrap

import pytest

from flowfl import rundir
from tests.helpers import ROOT, flowfl, small_learning_config
from tests.helpers import model_of as _model
from tests.helpers import replay_into as _replay

EXAMPLES = ROOT / "docs" / "examples"
CLIPPED = "flowfl_examples.clipped:clipped_fedavg"
MLP = "flowfl_examples.mlp:mlp"

CONFIG = small_learning_config("plugins", f'aggregate = "{CLIPPED}"', f'model = "{MLP}"')


@pytest.fixture
def on_path(monkeypatch, tmp_path):
    """docs/examples and tmp_path (for other plug-ins) on the PYTHONPATH every process inherits, and here."""
    monkeypatch.setenv("PYTHONPATH", f"{EXAMPLES}:{tmp_path}")
    monkeypatch.syspath_prepend(str(EXAMPLES))


def test_both_examples_live_replay_the_same_and_the_rule_changes_the_result(run_factory, tmp_path, on_path):
    live = run_factory(CONFIG, "live")
    live.check(300)
    rows = (live.out / rundir.ROUNDS).read_bytes()
    assert rows.count(b"\n") > 12, "the live run completed too few rounds to compare"
    final = _model(live.out)
    assert final.model == MLP and final.weights.size == 10_400 and final.round >= 3

    _replay(live.out, tmp_path / "same")
    assert (tmp_path / "same" / rundir.ROUNDS).read_bytes() == rows
    again = _model(tmp_path / "same")
    assert again.round == final.round and again.weights.tobytes() == final.weights.tobytes()

    _replay(live.out, tmp_path / "fedavg", "learning.aggregate=fedavg")
    other = _model(tmp_path / "fedavg")
    assert other.model == MLP and other.round == final.round
    assert other.weights.tobytes() != final.weights.tobytes(), "the clipped rule did not change the model"

    # A rule that breaks its contract is refused before the replay's first round.
    (tmp_path / "arrival.py").write_text(textwrap.dedent("""
        import numpy as np
        def last_wins(updates, base):
            return np.asarray(updates[-1].weights, np.float32)
    """))
    p = subprocess.run(flowfl("replay", str(live.out), "--out", str(tmp_path / "refused"), "--no-progress",
                              "--set", "learning.aggregate=arrival:last_wins"),
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert p.returncode == 2, p.stderr
    assert "[learning] aggregate = 'arrival:last_wins': the result depends on the order" in p.stderr
    assert "Traceback" not in p.stderr and not (tmp_path / "refused").exists()
