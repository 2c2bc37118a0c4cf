"""`[learning] bundle`: a step's barrier marks and drops in one radio payload. The codec round-trips
it and refuses malformed ones; a replica that takes in a bundle ends exactly as one that took its
Puts one by one; the swarm's rounds are the same as without bundles, with fewer payloads."""

from __future__ import annotations

import dataclasses

import msgpack
import pytest

from flowfl.errors import MessageError
from flowfl.learning.barrier import READY, barrier_key, drop_key, encode_drop
from flowfl.learning.stigmergy_board import StigmergyBoard
from flowfl.wire import codec
from flowfl.wire.messages import Bundle, Heard, Neighbour, Put, View
from tests.unit.test_learning import Swarm, codec_digest, full

PUTS = (Put(barrier_key(3, 1), READY, 1, 1), Put(barrier_key(3, 4), READY, 2, 4, b"s" * 64),
        Put(drop_key(3, 2), encode_drop({1}), 1, 2))


def test_a_bundle_round_trips():
    msg = codec.decode_vs(codec.encode_bundle(PUTS))
    assert msg == Bundle(PUTS)


@pytest.mark.parametrize("items, why", [
    ([], "1 to"), ([["k", b"v", 1]], "4 or 5"), ([["", b"v", 1, 0]], "non-empty"), ([["k", b"v", 0, 0]], "timestamp"),
    ([["k", "v", 1, 0]], "bytes"), ([["k", b"v", 1, 0, b""]], "not empty"), ("x", "list"),
])
def test_malformed_bundles_are_message_errors(items, why):
    with pytest.raises(MessageError, match=why):
        codec.decode_vs(msgpack.packb([codec.TAG_VS, "b", items], use_bin_type=True))


def _view(step: int) -> View:
    return View(step, 0, (0.0, 0.0, 0.0), (Neighbour(1, 0.0, 0.0),))


def test_a_bundle_is_taken_in_as_its_puts_one_by_one():
    puts = PUTS[:1] + PUTS[2:]  # unsigned, as the boards here expect
    one, each = StigmergyBoard(0, 5, 0.4, 6), StigmergyBoard(0, 5, 0.4, 6)
    one.receive(1, _view(1), [Heard(codec.encode_bundle(puts), (1,))], 0)
    each.receive(1, _view(1), [Heard(codec.encode_vs(p), (1,)) for p in puts], 0)
    assert one.vs.snapshot() == each.vs.snapshot()
    assert one.vs.outgoing() == each.vs.outgoing()
    # Heard again, the same bundle is known: nothing is decoded, nothing changes.
    before = one.vs.stats().received
    one.receive(2, _view(2), [Heard(codec.encode_bundle(puts), (1,))], 0)
    assert one.vs.stats().received == before + len(puts) and not one.vs.outgoing()


class _Unbundled(Swarm):
    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        for t in self.tiers:
            t.board.bundle = False


def test_the_rounds_are_those_of_one_payload_per_put_with_fewer_payloads():
    a, b = Swarm(8, full(8)), _Unbundled(8, full(8))
    payloads = {}
    for name, sw in (("bundled", a), ("single", b)):
        count = 0
        orig = sw.tiers[0].board.outgoing.__func__

        def counting(self, step, completed, orig=orig):
            nonlocal count
            out = orig(self, step, completed)
            count += len(out.radio)
            return out

        for t in sw.tiers:
            t.board.outgoing = counting.__get__(t.board)
        sw.run(300)
        payloads[name] = count
    def rows(sw) -> list[str]:  # every column but the bytes, which bundles change
        return [repr(dataclasses.replace(r, bytes_sent=0, bytes_received=0)) for r in sw.records]

    assert rows(a) == rows(b) and len(rows(a)) > 20
    last = min(t.completed for t in a.tiers)
    assert last >= 4
    assert [codec_digest(t.board.aggregate_round(last)) for t in a.tiers] == \
        [codec_digest(t.board.aggregate_round(last)) for t in b.tiers]
    assert payloads["bundled"] < payloads["single"], payloads
