"""A Flow-FL board's control traffic: sync requests travel as `SyncRequest`s, not as stigmergy queries."""

from __future__ import annotations

import msgpack
import numpy as np

from flowfl.learning.barrier import READY, barrier_key, weights_key
from flowfl.learning.scheduling import Update
from flowfl.learning.stigmergy import Put, Query
from flowfl.learning.stigmergy_board import QUERY_PERIOD, StigmergyBoard
from flowfl.wire import codec
from flowfl.wire.messages import Bundle, Heard, SyncRequest, View

SIZE = 6


def _view(step: int, robot: int) -> View:
    return View(step, robot, (0.0, 0.0, 0.0))


def _complete_round(b: StigmergyBoard) -> None:
    for j in (0, 1):
        b.vs.receive(Put(barrier_key(1, j), READY, 1, j))
        b.vs.receive(Put(weights_key(1, j), codec.encode_update(3, 0.1, np.ones(SIZE, np.float32)), 1, j))


def test_a_syncing_board_asks_every_query_period_before_its_weights():
    b = StigmergyBoard(3, 4, 0.5, SIZE)
    b.syncing = True
    b.vs.put(barrier_key(1, 3), READY)
    b.vs.put(barrier_key(2, 3), READY)
    b.put_update(1, Update(np.ones(SIZE, np.float32), 2, 0.1))
    msgs = [codec.decode_vs(p) for p in b.outgoing(QUERY_PERIOD, 0).radio]
    assert [type(m) for m in msgs] == [Bundle, SyncRequest, Put]  # marks, the request, the weights
    assert b.vs.stats().gets == 0  # not a stigmergy query
    assert SyncRequest() not in map(codec.decode_vs, b.outgoing(QUERY_PERIOD + 1, 0).radio)
    b.syncing = False
    assert SyncRequest() not in map(codec.decode_vs, b.outgoing(2 * QUERY_PERIOD, 0).radio)


def test_a_neighbour_that_hears_a_sync_request_rebroadcasts_its_newest_complete_round():
    b = StigmergyBoard(1, 4, 0.5, SIZE)
    _complete_round(b)
    b.receive(5, _view(5, 1), [Heard(codec.encode_vs(SyncRequest()), (3,))], 1)
    keys = set()
    for p in b.outgoing(5, 1).radio:
        m = codec.decode_vs(p)
        keys |= {u.key for u in m.puts} if isinstance(m, Bundle) else {m.key}
    assert b.syncs_answered == 1 and {weights_key(1, 0), weights_key(1, 1), barrier_key(1, 0)} <= keys


def test_a_garbled_sync_request_is_malformed_and_the_old_query_form_is_refused():
    b = StigmergyBoard(1, 4, 0.5, SIZE)
    _complete_round(b)
    garbled = msgpack.packb([codec.TAG_VS, "s", 1], use_bin_type=True)
    old = codec.encode_vs(Query("sync"))
    b.receive(5, _view(5, 1), [Heard(garbled, (3,)), Heard(old, (2,))], 1)
    b.outgoing(5, 1)
    assert b.malformed == 1 and b.refused() == {"unknown key": 1} and b.syncs_answered == 0
