"""Cheaper updates in real runs. Compressed updates: a live signed Flow-FL run with int8 updates and a live signed FL
run with float16 updates each equal their `flowfl replay` bit for bit (rounds.csv and the final
model), every replica ends on one model, and the same replay uncompressed gives another model
while its robots send several times the bytes: the robots really sent (and signed) compressed
weights, and every receiver decoded them alike. The pruned relay: a live run equals its replay,
and the replay with the flood completes rounds too, with more weight broadcasts."""

from __future__ import annotations

import csv
import json

from flowfl import rundir
from tests.e2e.test_plugins import _model, _replay
from tests.helpers import ROOT, finished_run


def _sent(run_dir) -> int:
    with open(run_dir / rundir.ROUNDS) as f:
        return sum(int(r["bytes_sent"]) for r in csv.DictReader(f))


def _live_equals_replay(tmp_path, sets: tuple[str, ...], steps: int, rounds: int, other: str = "learning.compress=none"):
    args = [a for s in sets for a in ("--set", s)]
    live = finished_run(ROOT / "compose" / "smoke.toml", tmp_path / "live", "--steps", str(steps), *args)
    final = _model(live.out)
    assert final.round >= rounds, f"too few rounds to compare: {final.round}"
    _replay(live.out, tmp_path / "same")
    assert (tmp_path / "same" / rundir.ROUNDS).read_bytes() == (live.out / rundir.ROUNDS).read_bytes()
    again = _model(tmp_path / "same")
    assert again.round == final.round and again.weights.tobytes() == final.weights.tobytes()
    _replay(live.out, tmp_path / "plain", other)
    return live.out, tmp_path / "plain"


def test_flowfl_int8_signed_live_equals_replay_and_sends_a_quarter(tmp_path):
    live, plain = _live_equals_replay(tmp_path, ("learning.model=delta", "learning.compress=int8",
                                                 "learning.sign_entries=true"), steps=3000, rounds=3)
    assert _model(plain).weights.tobytes() != _model(live).weights.tobytes(), "compression did not change the model"
    agree = json.loads((live / rundir.WORLD_JSON).read_text())
    assert agree["steps"] == 3000
    for path in sorted((live / rundir.AGENTS).glob("robot-*.json")):
        a = rundir.read_agent(path).learning
        assert a["signed"] and not a["refused"] and a["rejected_updates"] == 0, (path.name, a["refused"])
    summaries = [rundir.read_agent(p).learning for p in sorted((live / rundir.AGENTS).glob("robot-*.json"))]
    assert len({s["final_digest"] for s in summaries}) == 1, [s["final_digest"] for s in summaries]
    # The learners' updates are most of what they send: a quarter of the weights' bytes shows.
    assert _sent(live) < 0.45 * _sent(plain), (_sent(live), _sent(plain))


def test_fl_float16_signed_live_equals_replay(tmp_path):
    live, plain = _live_equals_replay(tmp_path, ("learning.model=delta", "learning.mode=fl",
                                                  "learning.compress=float16", "learning.sign_entries=true"),
                                       steps=2000, rounds=2)
    assert _model(plain).weights.tobytes() != _model(live).weights.tobytes(), "compression did not change the model"
    server = json.loads((live / "server.json").read_text())
    assert server["rejected_total"] == 0 and server["completed"] >= 2, server  # every signature held
    assert _sent(live) < 0.6 * _sent(plain), (_sent(live), _sent(plain))  # half the weights' bytes


def test_flowfl_pruned_relay_live_equals_replay_with_fewer_broadcasts(tmp_path):
    live, flood = _live_equals_replay(tmp_path, ("learning.model=delta", "learning.relay=pruned",
                                                 "learning.sign_entries=true"), steps=3000, rounds=3,
                                      other="learning.relay=flood")
    summaries = [rundir.read_agent(p).learning for p in sorted((live / rundir.AGENTS).glob("robot-*.json"))]
    assert sum(s["relays_skipped"] for s in summaries) > 0
    assert len({s["final_digest"] for s in summaries}) == 1
    assert _model(flood).round >= 3
    assert _sent(live) < _sent(flood), (_sent(live), _sent(flood))
