"""Signed stigmergy entries (`[learning] sign_entries`, `flowfl.wire.signing`), as pure logic.

Forgeries (another writer's id, a tampered value, an entry of another run, a drop signed by the
wrong robot) are refused by every replica and counted, and a swarm that hears them runs the
same rounds to the same models, byte for byte, as the same swarm without them.
"""

from __future__ import annotations

import json
from dataclasses import replace

import msgpack
import numpy as np
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from flowfl.config import ConfigError, from_dict
from flowfl.learning.barrier import READY, barrier_key, drop_key, encode_drop, weights_key
from flowfl.learning.entry_checks import BAD_SIGNATURE, FOREIGN_KEY
from flowfl.learning.scheduling import InlineJob, RoundScheduler, Update
from flowfl.learning.stigmergy import Put, Query
from flowfl.learning.stigmergy_board import StigmergyBoard
from flowfl.wire import access, codec, signing
from flowfl.wire.messages import Packet
from tests.unit.test_learning import SIZE, Swarm, full, line

K = 4
KEYS = signing.RunKeys.derived("signed", 3, K)
RINGS = KEYS.keyrings()


def forge(private: bytes, run_id: str, key: str, value: bytes, ts: int, writer: int) -> Put:
    """A Put claiming `writer`, signed with `private` (whoever's it is) for run `run_id`."""
    msg = signing.signed_message(run_id, key, writer, ts, value)
    return Put(key, value, ts, writer, Ed25519PrivateKey.from_private_bytes(private).sign(msg))


def honest(writer: int, key: str, value: bytes, ts: int = 1) -> Put:
    return forge(KEYS.private[writer], KEYS.run_id, key, value, ts, writer)


def update(value: float, n: int = 2) -> bytes:
    return codec.encode_update(n, 0.1, np.full(SIZE, value, np.float32))


def signed_board(robot: int) -> StigmergyBoard:
    return StigmergyBoard(robot, K, 0.5, SIZE, keyring=RINGS[robot])


# -- keys and bytes -----------------------------------------------------------------------------


def test_a_signature_covers_run_key_writer_timestamp_and_value():
    ring = RINGS[1]
    sig = ring.sign("weights/2/1", 1, 5, b"abc")
    assert len(sig) == signing.SIG_BYTES and ring.verify("weights/2/1", 1, 5, b"abc", sig)
    assert RINGS[0].verify("weights/2/1", 1, 5, b"abc", sig), "any robot verifies with the public table"
    for args in (("weights/2/0", 1, 5, b"abc"), ("weights/2/1", 0, 5, b"abc"), ("weights/2/1", 1, 6, b"abc"),
                 ("weights/2/1", 1, 5, b"abd")):
        assert not ring.verify(*args, sig), args
    other_run = signing.Keyring("another/run", ring.public)
    assert not other_run.verify("weights/2/1", 1, 5, b"abc", sig)
    assert not ring.verify("weights/2/1", 1, 5, b"abc", sig[:-1] + bytes([sig[-1] ^ 1]))
    assert not ring.verify("weights/2/1", 1, 5, b"abc", b"")
    with pytest.raises(ValueError, match="no private key to sign as writer 2"):
        ring.sign("weights/2/2", 2, 1, b"abc")


def test_derived_keys_are_a_function_of_the_run_and_fresh_keys_are_not():
    assert signing.RunKeys.derived("signed", 3, K) == KEYS
    assert signing.RunKeys.derived("signed", 4, K).private != KEYS.private
    a, b = signing.RunKeys.fresh("x", 2), signing.RunKeys.fresh("x", 2)
    assert a.private != b.private and a.run_id != b.run_id


def test_a_keyring_travels_in_a_credentials_file_and_a_mismatched_one_is_refused():
    c = access.Credentials("run", "robot-2", "run.robot-2", "pw", None, RINGS[2])
    back = access.parse_credentials(c.to_json(), "robot-2.json")
    assert back.signing == RINGS[2] and back.signing.sign("k", 2, 1, b"v") == RINGS[2].sign("k", 2, 1, b"v")
    d = json.loads(c.to_json())
    d["signing"]["private_key"] = KEYS.private[1].hex()
    with pytest.raises(ConfigError, match=r"robot-2.json: field 'signing' holds a private key that is not robot 2's"):
        access.parse_credentials(json.dumps(d), "robot-2.json")
    d["signing"] = {"run_id": "r", "public_keys": ["zz"]}
    with pytest.raises(ConfigError, match="not hex"):
        access.parse_credentials(json.dumps(d), "robot-2.json")
    assert access.parse_credentials(access.Credentials("r", "world", "u", "p").to_json(), "w").signing is None


def test_sign_entries_needs_auth():
    with pytest.raises(ConfigError, match=r"\[learning\] sign_entries: needs \[zenoh\] auth"):
        from_dict({"learning": {"sign_entries": True}, "zenoh": {"auth": False}})
    assert from_dict({}).learning.sign_entries is False


def test_unsigned_payloads_are_unchanged_and_signed_ones_carry_64_more_bytes():
    p = Put("weights/1/2", update(1.0), 3, 2)
    plain = codec.encode_vs(p)
    assert len(msgpack.unpackb(plain)) == 6, "the unsigned wire form is the one before signing"
    signed = replace(p, sig=RINGS[2].sign(p.key, 2, 3, p.value))
    data = codec.encode_vs(signed)
    assert codec.decode_vs(data) == signed and codec.decode_vs(plain) == p
    assert len(data) - len(plain) == signing.SIG_BYTES + 2  # bin8 header: 2 bytes
    q = Query("weights/1/2", p.value, 3, 2, signed.sig)
    assert codec.decode_vs(codec.encode_vs(q)) == q
    with pytest.raises(codec.MessageError, match="vs.sig"):
        codec.decode_vs(msgpack.packb(["vs", "q", "weights/1/2", None, 0, 0, b"x"]))


# -- one replica --------------------------------------------------------------------------------


def forgeries(r: int) -> dict[str, Put]:
    other = signing.RunKeys.derived("signed", 99, K)  # a run with its own keys
    return {
        "another writer's id": forge(KEYS.private[2], KEYS.run_id, weights_key(r, 1), update(9.0), 7, 1),
        "tampered value": replace(honest(1, weights_key(r, 1), update(1.0), 7), value=update(9.0)),
        "tampered timestamp": replace(honest(1, weights_key(r, 1), update(1.0), 7), timestamp=8),
        "another run's entry": forge(other.private[1], other.run_id, weights_key(r, 1), update(9.0), 7, 1),
        "same keys, another run id": forge(KEYS.private[1], "signed/another", weights_key(r, 1), update(9.0), 7, 1),
        "unsigned": Put(weights_key(r, 1), update(9.0), 7, 1),
        "drop signed by the wrong robot": forge(KEYS.private[2], KEYS.run_id, drop_key(r, 1), encode_drop({3}), 7, 1),
        "barrier mark of another robot": forge(KEYS.private[2], KEYS.run_id, barrier_key(r + 1, 3), READY, 7, 3),
    }


def test_every_forgery_is_refused_before_merging_and_counted_by_reason():
    b = signed_board(0)
    for j in (1, 2, 3):
        assert b.vs.receive(honest(j, barrier_key(1, j), READY))
    assert b.vs.receive(honest(1, weights_key(1, 1), update(1.0)))
    held = b.vs.snapshot()
    forged = forgeries(1)
    for what, put in forged.items():
        assert not b.vs.receive(put), what
        assert not b.vs.receive(Query(put.key, put.value, put.timestamp, put.writer, put.sig)), what
    assert b.refused() == {BAD_SIGNATURE: 2 * len(forged)}
    assert b.vs.snapshot() == held
    assert b.missing(1) == {2, 3} and b.aggregate_round(1)[0] == 1.0
    # Writing another robot's key under one's own name is refused before any signature is read.
    assert not b.vs.receive(honest(2, weights_key(1, 1), update(9.0), 9))
    assert b.refused()[FOREIGN_KEY] == 1


def test_own_entries_are_signed_and_relays_forward_the_writers_signature():
    a, relay, far = signed_board(1), signed_board(2), signed_board(3)
    a.put_update(1, Update(np.full(SIZE, 2.0, np.float32), 3, 0.1))
    (msg,) = a.vs.outgoing()
    assert msg.sig and RINGS[3].verify(msg.key, 1, msg.timestamp, msg.value, msg.sig)
    assert relay.vs.receive(codec.decode_vs(codec.encode_vs(msg)))
    (fwd,) = relay.vs.outgoing()
    assert fwd == msg, "the relay sends the entry as the writer signed it"
    assert far.vs.receive(fwd) and far.refused() == {}


def test_a_signed_but_lying_drop_never_removes_an_update_and_is_visible():
    b = signed_board(0)
    for j in (1, 2, 3):
        b.vs.receive(honest(j, barrier_key(1, j), READY))
    b.vs.receive(honest(1, weights_key(1, 1), update(1.0)))
    b.vs.receive(honest(3, weights_key(1, 3), update(3.0)))
    before = b.aggregate_round(1).tobytes()
    assert b.vs.receive(honest(2, drop_key(1, 2), encode_drop({1, 3})))  # robot 2 drops the live 1 and 3
    assert b.dropped(1) == {1, 3} and b.missing(1) == {2}
    assert b.aggregate_round(1).tobytes() == before, "the updates held are still averaged"
    assert b.summary(0)["drops_contradicted"] == {"2": 2}


# -- K tiers ------------------------------------------------------------------------------------


class SignedSwarm(Swarm):
    """A `Swarm` whose replicas sign their entries and check everyone's (or not, `signed=False`)."""

    def __init__(self, k, links, signed=True, **kw):
        super().__init__(k, links, **kw)
        rings = signing.RunKeys.derived("signed", 3, k).keyrings()
        self.tiers = [RoundScheduler(t.robot, t.cfg, StigmergyBoard(t.robot, k, 0.5, SIZE,
                                                                    keyring=rings[t.robot] if signed else None),
                                     t.train, InlineJob, np.zeros(SIZE, np.float32)) for t in self.tiers]

    def run_with(self, steps: int, inject: dict[int, list[bytes]]) -> None:
        """Run, delivering `inject[t]` to every robot at step t, as if every neighbour sent it."""
        for _ in range(steps):
            for payload in inject.get(self.step, ()):
                for i in range(self.k):
                    self.inbox[i].append(Packet((i + 1) % self.k, payload))
            self.run(1)


def outcome(sw: Swarm):
    records = [(r.round, r.robot, r.role, r.step_ready, r.step_quorum_seen, r.step_shared, r.step_done,
                r.n_samples, r.bytes_sent) for r in sw.records]
    return records, [(t.final_model()[0], t.final_model()[1].tobytes()) for t in sw.tiers]


def test_signing_changes_no_round_and_no_model():
    a, b = SignedSwarm(4, line(4), signed=True), SignedSwarm(4, line(4), signed=False)
    a.run(200)
    b.run(200)
    ra, ma = outcome(a)
    rb, mb = outcome(b)
    assert [x[:-1] for x in ra] == [x[:-1] for x in rb] and ma == mb
    assert min(t.completed for t in a.tiers) >= 4
    for t in a.tiers:  # every entry a replica holds carries its writer's own signature
        for key, e in t.board.vs.snapshot().items():
            assert RINGS[0].verify(key, e.writer, e.timestamp, e.value, e.sig), (t.robot, key)


@pytest.mark.parametrize("links", [full, line], ids=["full", "line"])
def test_forgeries_heard_by_every_replica_change_no_round_and_no_byte_of_the_model(links):
    clean = SignedSwarm(K, links(K))
    clean.run(220)
    attacked = SignedSwarm(K, links(K))
    inject: dict[int, list[bytes]] = {}
    for step in (30, 75, 120, 170):
        done = [rec.round for rec in clean.records if rec.step_done <= step]
        r = (max(done) if done else 0) + 1  # the round open then
        inject[step] = [codec.encode_vs(p) for p in forgeries(r).values()]
    attacked.run_with(220, inject)
    assert outcome(attacked) == outcome(clean)
    n = sum(len(v) for v in inject.values())
    for t in attacked.tiers:
        assert t.board.refused() == {BAD_SIGNATURE: n}, t.robot
    assert min(t.completed for t in clean.tiers) >= 4


def test_a_signed_run_refuses_to_build_a_board_without_the_robots_keys():
    from agent.tiers import make_board

    cfg = from_dict({"run": {"robots": K}, "learning": {"mode": "flowfl", "sign_entries": True}})
    with pytest.raises(ConfigError, match=r"robot 2: \[learning\] sign_entries is on.*robot-2.json"):
        make_board(2, cfg, SIZE)
    with pytest.raises(ConfigError, match="signing keys of this 4-robot run"):
        make_board(2, cfg, SIZE, keyring=signing.RunKeys.derived("x", 0, 5).keyring(2))
    assert make_board(2, cfg, SIZE, keyring=RINGS[2]).keyring is RINGS[2]
    unsigned = from_dict({"run": {"robots": K}, "learning": {"mode": "flowfl"}})
    assert make_board(2, unsigned, SIZE, keyring=RINGS[2]).keyring is None


def test_a_live_robot_counts_and_times_what_signing_costs_it():
    from agent.robot import AgentStats, TimedKeyring
    from flowfl.bench.report import _signing

    stats = AgentStats()
    ring = TimedKeyring(RINGS[1], stats.signing)
    assert ring.public == RINGS[1].public and ring.robot == 1 and ring.run_id == KEYS.run_id
    key = barrier_key(2, 1)
    sig = ring.sign(key, 1, 5, READY)
    assert sig == RINGS[1].sign(key, 1, 5, READY)  # the same signature as the plain keyring's
    assert ring.verify(key, 1, 5, READY, sig) and not ring.verify(key, 1, 6, READY, sig)
    with pytest.raises(ValueError):
        ring.sign(key, 2, 5, READY)  # not its key: still refused, still counted
    assert stats.signing["signed"] == 2 and stats.signing["verified"] == 2 and stats.signing["cpu_s"] > 0
    agents = [{"views": 10, "signing": stats.signing}, {"views": 10, "signing": {"signed": 0, "verified": 0}}]
    per_step = _signing(agents)
    assert per_step["signed"] == 0.1 and per_step["verified"] == 0.1 and per_step["cpu_us"] > 0
    assert _signing([{"views": 10, "signing": {"signed": 0, "verified": 0, "cpu_s": 0.0}}]) is None


def test_a_forged_entry_inside_a_bundle_is_refused_and_its_honest_neighbours_are_taken():
    """A bundle's entries are checked one by one, as if each had come alone: one forgery among
    honest marks is refused and counted, the honest ones merge; the bundle is never remembered as
    known (its forgery is not held), so hearing it again checks and refuses the forgery again."""
    from flowfl.wire.messages import Heard, Neighbour, View

    def view(step: int) -> View:
        return View(step, 0, (0.0, 0.0, 0.0), (Neighbour(1, 0.0, 0.0),))

    marks = [honest(1, barrier_key(1, 1), READY), honest(3, barrier_key(1, 3), READY)]
    forged = forgeries(1)["barrier mark of another robot"]
    tampered = replace(honest(2, drop_key(1, 2), encode_drop({1})), value=encode_drop({1, 3}))
    payload = codec.encode_bundle([marks[0], forged, tampered, marks[1]])
    b = signed_board(0)
    b.receive(1, view(1), [Heard(payload, (1,))], 0)
    assert b.ready(1) == {1, 3}, "the honest marks merged, the forged mark of robot 3's next round did not"
    assert b.vs.peek(forged.key) is None and b.vs.peek(tampered.key) is None
    assert b.dropped(1) == frozenset()
    assert b.refused() == {BAD_SIGNATURE: 2}
    assert {p.key for p in b.vs.outgoing()} == {m.key for m in marks}, "only the honest entries are relayed"
    b.receive(2, view(2), [Heard(payload, (1,))], 0)
    assert b.refused() == {BAD_SIGNATURE: 4} and b.ready(1) == {1, 3} and not b.vs.outgoing()
