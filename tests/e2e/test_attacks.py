"""An insider in a real run (`[attack]`, `flowfl.learning.attacks`): robot 2 of 6 robot processes
shares noise instead of its update. Its `flowfl replay` gives the same rounds and final model bit
for bit (the attack is seeded, and the recorded run.toml carries it); a replay without the attack
gives another model (the live attacker really attacked); the attacker's json says what it did,
and every honest replica names it suspect."""

from __future__ import annotations

import json

import numpy as np

from flowfl import rundir
from tests.helpers import ROOT, finished_run
from tests.helpers import model_of as _model
from tests.helpers import replay_into as _replay


def test_a_live_attacker_is_replayed_bit_for_bit_and_named_suspect(tmp_path):
    live = finished_run(ROOT / "compose" / "smoke.toml", tmp_path / "live", "--steps", "3000", "--set",
                        "learning.model=delta", "--set", "attack.kind=noise", "--set", "attack.robots=[2]")
    rows = (live.out / rundir.ROUNDS).read_bytes()
    final = _model(live.out)
    assert final.round >= 3, f"too few rounds to compare: {final.round}"

    attacker = json.loads((live.out / rundir.agent_json(2)).read_text())["learning"]
    assert attacker["attack"]["kind"] == "noise" and attacker["attack"]["updates_tampered"] >= 1
    for i in (0, 1, 3, 4, 5):
        learning = json.loads((live.out / rundir.agent_json(i)).read_text())["learning"]
        assert "attack" not in learning
        assert 2 in learning["reputation"]["suspects"], (i, learning["reputation"])
        assert learning["reputation"]["suspects"] == [2], (i, learning["reputation"])

    _replay(live.out, tmp_path / "same")  # run.toml holds the [attack]
    assert (tmp_path / "same" / rundir.ROUNDS).read_bytes() == rows
    again = _model(tmp_path / "same")
    assert again.round == final.round and again.weights.tobytes() == final.weights.tobytes()
    replayed = json.loads((tmp_path / "same" / "replay.json").read_text())
    assert replayed["attack"] == {"kind": "noise", "robots": [2]}

    _replay(live.out, tmp_path / "honest", "attack.kind=none")
    honest = _model(tmp_path / "honest")
    assert not np.array_equal(honest.weights, final.weights), "the live attacker changed nothing"
