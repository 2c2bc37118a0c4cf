"""Signed stigmergy entries in real runs (`[learning] sign_entries`): the credentials step makes the
keys, live robots sign and verify (and, in FL, the server verifies the robots' updates), a replay
equals the live run bit for bit, forgeries injected
into a replay change nothing, and a robot whose key is not the run's is heard by no replica.

The live runs are the shared feature recordings (tests/e2e/conftest.py: signed, with the context
model, compressed updates and a robust rule on; their replays read the context back).

The pure tests are in tests/unit/test_signed_entries.py.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

from flowfl import rundir
from flowfl.experiments import replay
from flowfl.learning.barrier import READY, barrier_key, drop_key, encode_drop, weights_key
from flowfl.learning.entry_checks import BAD_SIGNATURE
from flowfl.learning.stigmergy import Put
from flowfl.procs.credentials import credentials_file
from flowfl.wire import codec, signing
from flowfl.wire.access import load_credentials
from tests.helpers import ROOT, flowfl, small_learning_config

#: It reads shared recordings (tests/e2e/conftest.py): one xdist worker runs all their readers.
pytestmark = pytest.mark.xdist_group("feature-recordings")

CONFIG = small_learning_config("signed", "sign_entries = true")


@pytest.fixture(scope="module")
def live(flowfl_features_run) -> Path:
    """The signed Flow-FL recording."""
    return flowfl_features_run


def _recording(run_dir):
    """The recording and its replay config (the context model's input read back from context.bin)."""
    rec = replay.with_context(replay.load_recording(run_dir))
    return rec, replay.replay_config(rec.cfg)


def test_a_signed_live_run_learns_and_its_replay_is_the_same_bit_for_bit(live, flowfl_features_replay):
    rings = [load_credentials(credentials_file(live, f"robot-{i}")).signing for i in range(6)]
    assert all(r is not None and r.robot == i for i, r in enumerate(rings))
    assert len({r.public for r in rings}) == 1 and len({r.run_id for r in rings}) == 1
    assert load_credentials(credentials_file(live, "world")).signing is None
    for i in range(6):
        learning = json.loads((live / rundir.agent_json(i)).read_text())["learning"]
        assert learning["signed"] is True and learning["refused"] == {}, (i, learning["refused"])
    assert rundir.RunDir(live).config().learning.sign_entries
    out = flowfl_features_replay
    assert all(r["signed"] for r in json.loads((out / "replay.json").read_text())["robots"])
    live_rows = (live / rundir.ROUNDS).read_bytes()
    assert live_rows.count(b"\n") > 12, "the live run completed too few rounds to compare"
    assert (out / rundir.ROUNDS).read_bytes() == live_rows, "byte counts included: signed payloads have one size"
    with np.load(live / rundir.FINAL_MODEL) as a, np.load(out / rundir.FINAL_MODEL) as b:
        assert int(a["round"]) == int(b["round"]) >= 3
        assert a["weights"].tobytes() == b["weights"].tobytes()


def test_a_signed_fl_run_verifies_every_update_and_its_replay_is_the_same_bit_for_bit(fl_features_run,
                                                                                     fl_features_replay):
    """FL with a server: robots sign their updates, the server (public keys only) verifies them.

    2000 steps: two rounds close before the test split (training stops at train_fraction of the run)."""
    live = fl_features_run
    server = load_credentials(credentials_file(live, "server")).signing
    robot = load_credentials(credentials_file(live, "robot-0")).signing
    assert server is not None and server.private is None and server.robot is None
    assert robot is not None and (server.run_id, server.public) == (robot.run_id, robot.public)
    assert "signed updates: an update is accepted only with its robot's signature (6 public keys)" in (
        live / "logs" / "server.log").read_text()
    summary = json.loads((live / rundir.SERVER_JSON).read_text())
    assert summary["rejected"] == {}, summary["rejected"]
    assert summary["completed"] >= 2 and all(r["aggregated"] for r in summary["rounds"] if r["step_done"] >= 0)
    learning = rundir.RunDir(live).config().learning
    assert learning.sign_entries and learning.mode == "fl"
    out = fl_features_replay
    live_rows = (live / rundir.ROUNDS).read_bytes()
    assert (out / rundir.ROUNDS).read_bytes() == live_rows, "byte counts included: signed updates have one size"
    with np.load(live / rundir.FINAL_MODEL) as a, np.load(out / rundir.FINAL_MODEL) as b:
        assert int(a["round"]) == int(b["round"]) >= 2
        assert a["weights"].tobytes() == b["weights"].tobytes()


def test_forgeries_injected_into_a_signed_replay_are_refused_everywhere_and_change_nothing(live):
    """Against the live run itself, which a replay without forgeries equals (the test above)."""
    rec, cfg = _recording(live)
    records = rundir.read_rounds(live / rundir.ROUNDS)
    final = rundir.read_model(live / rundir.FINAL_MODEL)
    digests = [json.loads((live / rundir.agent_json(i)).read_text())["learning"]["final_digest"] for i in range(6)]
    keys = signing.RunKeys.derived(cfg.run.name, cfg.run.seed, 6)  # the replay's keys
    other = signing.RunKeys.derived(cfg.run.name, cfg.run.seed + 1, 6)
    size = final.weights.size

    def forge(private: bytes, run_id: str, key: str, value: bytes, ts: int, writer: int) -> Put:
        msg = signing.signed_message(run_id, key, writer, ts, value)
        return Put(key, value, ts, writer, Ed25519PrivateKey.from_private_bytes(private).sign(msg))

    forged, n = {}, 0
    firsts = sorted(min(rr.step_done for rr in records if rr.round == k and rr.step_done >= 0) for k in (1, 2, 3))
    for step in (t + 20 for t in firsts):  # just after each of the first three rounds completed somewhere
        r = max(rr.round for rr in records if 0 <= rr.step_done <= step) + 1  # the round open then
        half = codec.encode_update(5, 0.0, np.full(size, 0.5, np.float32))
        good = forge(keys.private[1], keys.run_id, weights_key(r, 1), half, 100, 1)
        msgs = [
            forge(keys.private[2], keys.run_id, weights_key(r, 1), half, 100, 1),  # robot 2 signs as robot 1
            Put(good.key, codec.encode_update(5, 0.0, np.full(size, 0.7, np.float32)), 100, 1, good.sig),  # tampered
            forge(other.private[1], other.run_id, weights_key(r, 1), half, 100, 1),  # another run's entry
            forge(keys.private[2], keys.run_id, drop_key(r, 0), encode_drop({3, 4}), 100, 0),  # drop, wrong signer
            forge(keys.private[2], keys.run_id, barrier_key(r, 5), READY, 100, 5),
        ]
        per_step = len(msgs)
        n += per_step
        forged[step] = tuple((i, codec.encode_vs(m)) for i in range(6) for m in msgs)
    res = replay.run(rec, cfg, faults=replay.ReplayFaults(inject=forged))
    for i in range(6):  # a robot hears a step's forgeries all or none (none: no robot in range then)
        refused = res.summaries[i]["refused"]
        assert set(refused) == {BAD_SIGNATURE} and refused[BAD_SIGNATURE] % per_step == 0, (i, refused)
        assert per_step <= refused[BAD_SIGNATURE] <= n, (i, refused)
        assert res.summaries[i]["final_digest"] == digests[i]
    strip = [(r.round, r.robot, r.role, r.step_ready, r.step_quorum_seen, r.step_shared, r.step_done, r.n_samples,
              r.bytes_sent) for r in res.records]
    assert strip == [(r.round, r.robot, r.role, r.step_ready, r.step_quorum_seen, r.step_shared, r.step_done,
                      r.n_samples, r.bytes_sent) for r in records]
    assert res.final_weights.tobytes() == final.weights.tobytes()


def test_a_robot_signing_with_a_key_that_is_not_the_runs_is_heard_by_no_replica(run_factory, tmp_path):
    """Robot 3 holds valid credentials to connect but signs with a key of its own making."""
    run = run_factory(CONFIG.replace("robots = 6", "robots = 4").replace("steps = 2500", "steps = 1500")
                      .replace("[learning]", "[clock]\ndeadline_s = 5.0\n\n[learning]"), "impostor",
                      "--agents", "0-2")
    path = credentials_file(run.out, "robot-3")
    import time

    t_end = time.monotonic() + 60
    while not path.exists():
        assert time.monotonic() < t_end, f"no {path}"
        time.sleep(0.1)
    time.sleep(0.2)
    d = json.loads(path.read_text())
    mine = Ed25519PrivateKey.generate()
    d["signing"]["private_key"] = mine.private_bytes_raw().hex()
    d["signing"]["public_keys"][3] = mine.public_key().public_bytes(Encoding.Raw, PublicFormat.Raw).hex()
    fake = tmp_path / "robot-3.json"
    fake.write_text(json.dumps(d))
    agent = subprocess.run(flowfl("agent", "--connect", run.endpoint, "--id", "3", "--credentials", str(fake),
                                  "--out", str(tmp_path / "remote")), cwd=ROOT, capture_output=True, text=True,
                           timeout=300)
    assert agent.returncode == 0, agent.stderr
    run.check()
    finals = set()
    for i in range(3):
        learning = json.loads((run.out / rundir.agent_json(i)).read_text())["learning"]
        assert learning["refused"].get(BAD_SIGNATURE, 0) > 0, (i, learning["refused"])
        assert set(learning["refused"]) == {BAD_SIGNATURE}
        assert learning["completed"] >= 1
        assert all(3 not in rnd["ready"] and 3 not in rnd["updates"] for rnd in learning["rounds"].values())
        finals.add((learning["final_round"], learning["final_digest"]))
    assert len(finals) == 1, f"the honest robots disagree: {finals}"
