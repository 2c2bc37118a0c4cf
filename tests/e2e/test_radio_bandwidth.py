"""End to end: Flow-FL over a radio of 2 KB per robot per step (real processes), and its replay."""

from __future__ import annotations

import json

from flowfl import rundir
from flowfl.experiments import replay

CONFIG = """
[run]
name = "narrow"
behavior = "avoidance"
robots = 6
steps = 2500
seed = 11

[radio]
bandwidth = 2000

[learning]
mode = "flowfl"
quota = 8
q_f = 0.5
"""


def test_signed_flowfl_rounds_complete_over_a_narrow_radio_and_replay_alike(run_factory, tmp_path):
    # Signed, the larger case: every stigmergy payload carries 66 more bytes (`[learning]
    # sign_entries`). The queue's rule is the same for any payload size (tests/unit/test_radio_bandwidth.py).
    live = run_factory(CONFIG + "sign_entries = true\n", "live")
    live.check(400)
    world = json.loads((live.out / rundir.WORLD_JSON).read_text())
    vs = world["radio"]["by_kind"]["vs"]
    # A weight update (~12 KB) needs 6 steps of a 2 KB/step link: stigmergy entries waited in queues.
    assert vs["queue_steps"] > vs["sent"] / 100, vs
    records = rundir.read_rounds(live.out / rundir.ROUNDS)
    completed = {r.round for r in records}
    assert len(completed) >= 3, f"rounds completed over 2 KB/step: {sorted(completed)}"
    with open(live.out / rundir.FINAL_MODEL, "rb"):
        pass
    # The replay's radio queues the same way: same rounds, byte for byte.
    rec = replay.load_recording(live.out)
    cfg = replay.replay_config(rec.cfg)
    assert cfg.radio.bandwidth == 2000
    res = replay.run(rec, cfg)
    out = tmp_path / "replayed"
    replay.write_outputs(out, rec, cfg, res)
    assert (out / rundir.ROUNDS).read_bytes() == (live.out / rundir.ROUNDS).read_bytes()
