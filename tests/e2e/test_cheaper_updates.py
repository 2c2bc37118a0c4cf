"""Cheaper updates in real runs. Compressed updates: the signed Flow-FL recording with int8 updates
and the signed FL recording with float16 updates (tests/e2e/conftest.py) each equal their
`flowfl replay` bit for bit (rounds.csv and the final model), every replica ends on one model, and
the same replay uncompressed gives another model while its robots send several times the bytes:
the robots really sent (and signed) compressed weights, and every receiver decoded them alike. The
pruned relay (on in the Flow-FL recording): the replay with the flood completes rounds too, with
more weight broadcasts."""

from __future__ import annotations

import csv

import pytest

from flowfl import rundir
from tests.helpers import model_of as _model
from tests.helpers import replay_into as _replay

#: It reads shared recordings (tests/e2e/conftest.py): one xdist worker runs all their readers.
pytestmark = pytest.mark.xdist_group("feature-recordings")


def _sent(run_dir) -> int:
    with open(run_dir / rundir.ROUNDS) as f:
        return sum(int(r["bytes_sent"]) for r in csv.DictReader(f))


def _live_equals_replay(live, same, tmp_path, rounds: int, other: str = "learning.compress=none"):
    """The recording `live` equals its replay `same`; return it and the path of its replay with `other`."""
    final = _model(live)
    assert final.round >= rounds, f"too few rounds to compare: {final.round}"
    assert (same / rundir.ROUNDS).read_bytes() == (live / rundir.ROUNDS).read_bytes()
    again = _model(same)
    assert again.round == final.round and again.weights.tobytes() == final.weights.tobytes()
    _replay(live, tmp_path / "plain", other)
    return live, tmp_path / "plain"


def test_flowfl_int8_signed_live_equals_replay_and_sends_a_quarter(flowfl_features_run, flowfl_features_replay,
                                                                  tmp_path):
    live, plain = _live_equals_replay(flowfl_features_run, flowfl_features_replay, tmp_path, rounds=3)
    assert rundir.RunDir(live).config().learning.compress == "int8"
    assert _model(plain).weights.tobytes() != _model(live).weights.tobytes(), "compression did not change the model"
    assert rundir.read_world(live / rundir.WORLD_JSON).steps == 3000
    for path in sorted((live / rundir.AGENTS).glob("robot-*.json")):
        a = rundir.read_agent(path).learning
        assert a["signed"] and not a["refused"] and a["rejected_updates"] == 0, (path.name, a["refused"])
    summaries = [rundir.read_agent(p).learning for p in sorted((live / rundir.AGENTS).glob("robot-*.json"))]
    assert len({s["final_digest"] for s in summaries}) == 1, [s["final_digest"] for s in summaries]
    # The learners' updates are most of what they send: a quarter of the weights' bytes shows.
    assert _sent(live) < 0.45 * _sent(plain), (_sent(live), _sent(plain))


def test_fl_float16_signed_live_equals_replay(fl_features_run, fl_features_replay, tmp_path):
    live, plain = _live_equals_replay(fl_features_run, fl_features_replay, tmp_path, rounds=2)
    assert rundir.RunDir(live).config().learning.compress == "float16"
    assert _model(plain).weights.tobytes() != _model(live).weights.tobytes(), "compression did not change the model"
    server = rundir.read_server(live / rundir.SERVER_JSON)
    assert server["rejected_total"] == 0 and server["completed"] >= 2, server  # every signature held
    assert _sent(live) < 0.6 * _sent(plain), (_sent(live), _sent(plain))  # half the weights' bytes


def test_flowfl_pruned_relay_completes_rounds_with_fewer_broadcasts_than_the_flood(flowfl_features_run, tmp_path):
    live = flowfl_features_run  # its replay equals it: test_flowfl_int8_signed_live_equals_replay
    assert rundir.RunDir(live).config().learning.relay == "pruned"
    _replay(live, tmp_path / "flood", "learning.relay=flood")
    flood = tmp_path / "flood"
    summaries = [rundir.read_agent(p).learning for p in sorted((live / rundir.AGENTS).glob("robot-*.json"))]
    assert sum(s["relays_skipped"] for s in summaries) > 0
    assert len({s["final_digest"] for s in summaries}) == 1
    assert _model(flood).round >= 3
    assert _sent(live) < _sent(flood), (_sent(live), _sent(flood))
