"""`[learning] relay = "pruned"`: a robot does not re-broadcast weights its neighbours all heard
from the same sender; with a neighbour the sender does not reach, or no neighbour list, it does.
Rounds complete and replicas agree as with the flood, with fewer weight broadcasts."""

from __future__ import annotations

import msgpack
import numpy as np

from flowfl.learning.barrier import READY, barrier_key, weights_key
from flowfl.learning.scheduling import Update
from flowfl.learning.stigmergy_board import StigmergyBoard
from flowfl.wire import codec
from flowfl.wire.messages import Heard, Neighbour, NeighbourList, Put, Query, View
from tests.unit.test_learning import Swarm, codec_digest, full

SIZE = 6


def _view(step: int, robot: int, nbrs) -> View:
    return View(step, robot, (0.0, 0.0, 0.0), tuple(Neighbour(j, 0.0, 0.0) for j in nbrs))


def _weights_put(writer: int = 0) -> bytes:
    b = StigmergyBoard(writer, 5, 0.4, SIZE, relay="pruned")
    b.put_update(1, Update(np.ones(SIZE, np.float32), 4, 0.1))
    e = b.vs.peek(weights_key(1, writer))
    return codec.encode_vs(Put(weights_key(1, writer), e.value, e.timestamp, e.writer, e.sig))


def _list(nbrs) -> bytes:
    return codec.encode_vs(NeighbourList(tuple(sorted(nbrs))))


def _relayed(board: StigmergyBoard) -> bool:
    return any(isinstance(m := codec.decode_vs(p), Put) and m.key.startswith("weights/")
               for p in board.outgoing(1, 0).radio)


def test_weights_all_my_neighbours_heard_from_the_sender_are_not_relayed():
    b = StigmergyBoard(1, 5, 0.4, SIZE, relay="pruned")
    b.receive(1, _view(1, 1, (0, 2)), [Heard(_weights_put(), (0,)), Heard(_list((1, 2, 3)), (0,))], 0)
    assert b.vs.peek(weights_key(1, 0)) is not None  # taken in all the same
    assert not _relayed(b) and b.relays_skipped == 1


def test_a_neighbour_the_sender_does_not_reach_gets_the_relay():
    b = StigmergyBoard(1, 5, 0.4, SIZE, relay="pruned")
    b.receive(1, _view(1, 1, (0, 2, 4)), [Heard(_weights_put(), (0,)), Heard(_list((1, 2)), (0,))], 0)
    assert _relayed(b) and b.relays_skipped == 0


def test_without_the_senders_list_or_with_the_flood_it_relays():
    b = StigmergyBoard(1, 5, 0.4, SIZE, relay="pruned")
    b.receive(1, _view(1, 1, (0,)), [Heard(_weights_put(), (0,))], 0)
    assert _relayed(b)
    f = StigmergyBoard(1, 5, 0.4, SIZE)
    f.receive(1, _view(1, 1, (0,)), [Heard(_weights_put(), (0,)), Heard(_list((1,)), (0,))], 0)
    assert _relayed(f)


def test_two_senders_cover_together_and_a_claimed_writer_is_not_trusted():
    b = StigmergyBoard(1, 5, 0.4, SIZE, relay="pruned")
    # A list names no sender: robot 3's counts as robot 3's (the radio's sender).
    b.receive(1, _view(1, 1, (0, 2, 3, 4)), [Heard(_weights_put(), (0, 3)), Heard(_list((1, 2)), (0,)),
                                            Heard(_list((1, 4)), (3,))], 0)
    assert not _relayed(b)


def test_a_garbled_neighbour_list_is_malformed_and_covers_nothing():
    b = StigmergyBoard(1, 5, 0.4, SIZE, relay="pruned")
    garbled = msgpack.packb([codec.TAG_VS, "n", [2, 1]], use_bin_type=True)  # not ascending
    b.receive(1, _view(1, 1, (0, 2)), [Heard(_weights_put(), (0,)), Heard(garbled, (0,))], 0)
    assert b.malformed == 1 and _relayed(b) and b.relays_skipped == 0
    # The old form, a query of key "nbrs", is an entry of no key of the run: refused as such.
    old = codec.encode_vs(Query("nbrs", b"1,2", 1, 0))
    b.receive(2, _view(2, 1, (0, 2)), [Heard(old, (0,))], 0)
    assert b.refused() == {"unknown key": 1}


def test_a_broadcast_carries_the_neighbour_list_of_its_view():
    b = StigmergyBoard(2, 5, 0.4, SIZE, relay="pruned")
    b.receive(4, _view(4, 2, (1, 3)), [], 0)
    b.put_update(1, Update(np.ones(SIZE, np.float32), 4, 0.1))
    msgs = [codec.decode_vs(p) for p in b.outgoing(4, 0).radio]
    lists = [m for m in msgs if isinstance(m, NeighbourList)]
    assert lists == [NeighbourList((1, 3))] and isinstance(msgs[-1], NeighbourList)
    b.vs.put(barrier_key(2, 2), READY)  # a step without weights: no list
    assert not [m for m in map(codec.decode_vs, b.outgoing(5, 0).radio) if isinstance(m, NeighbourList)]


class _Pruned(Swarm):
    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        for t in self.tiers:
            t.board.relay = "pruned"


def test_rounds_complete_and_replicas_agree_with_fewer_weight_broadcasts():
    flood, pruned = Swarm(8, full(8)), _Pruned(8, full(8))
    for sw in (flood, pruned):
        sw.run(200)
    assert min(t.completed for t in pruned.tiers) >= min(t.completed for t in flood.tiers) - 1 >= 4
    last = min(t.completed for t in pruned.tiers)
    for r in range(1, last + 1):
        assert len({codec_digest(t.board.aggregate_round(r)) for t in pruned.tiers}) == 1
    assert sum(t.board.relays_skipped for t in pruned.tiers) > 0
