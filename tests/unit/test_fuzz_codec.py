"""Fuzz every decoder of flowfl.wire.codec: it returns a valid message or raises MessageError, nothing else.

Three kinds of input: random bytes; random msgpack structures behind each message's own tag (so
they get past the tag check into the field checks); and valid messages with one part replaced
by a random value. "Valid" means the result re-encodes and decodes to an equal message.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flowfl.errors import MessageError
from flowfl.learning.stigmergy import Put, Query
from flowfl.wire import codec
from flowfl.wire.messages import (
    Addressed,
    Bundle,
    Command,
    FlDone,
    FlReady,
    FlStart,
    FlUpdate,
    Frame,
    Neighbour,
    NeighbourList,
    Packet,
    RoundRecord,
    Sample,
    Sensors,
    ServerCommand,
    ServerView,
    SyncRequest,
    View,
)

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _same_array(a, b) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)


def _reencodes_view(v):
    assert isinstance(v, View)
    assert codec.decode_view(codec.encode_view(v)) == v


def _reencodes_command(c):
    assert isinstance(c, Command)
    assert codec.decode_command(codec.encode_command(c)) == c


def _reencodes_status(s):
    assert isinstance(s, dict)


def _reencodes_beacon(b):
    assert isinstance(b, tuple) and len(b) == 2 and all(isinstance(x, int) and x >= 0 for x in b)
    assert codec.decode_beacon(codec.encode_beacon(*b)) == b


def _reencodes_vs(m):
    assert isinstance(m, (Put, Query, Bundle, SyncRequest, NeighbourList))
    assert codec.decode_vs(codec.encode_vs(m)) == m


def _reencodes_update(u):
    n, loss, w = u
    assert isinstance(n, int) and isinstance(loss, float) and w.dtype == np.float32 and w.ndim == 1
    n2, loss2, w2 = codec.decode_update(codec.encode_update(n, loss, w))
    assert n2 == n and (loss2 == loss or (math.isnan(loss) and math.isnan(loss2))) and _same_array(w2, w)


def _reencodes_frame(f):
    assert isinstance(f, Frame)
    g = codec.decode_frame(codec.encode_frame(f))
    assert _same_array(g.poses, f.poses) and _same_array(g.pairs, f.pairs)
    assert (g.step, g.live, g.states, g.rounds) == (f.step, f.live, f.states, f.rounds)
    # geometry is a free map (the viewer's): compared by its encoding, so that a NaN in it equals itself
    assert _pack(g.geometry) == _pack(f.geometry)


def _reencodes_server_view(v):
    assert isinstance(v, ServerView)
    assert codec.decode_server_view(codec.encode_server_view(v)) == v


def _reencodes_server_command(c):
    assert isinstance(c, ServerCommand)
    assert codec.decode_server_command(codec.encode_server_command(c)) == c


def _reencodes_fl(m):
    assert isinstance(m, (FlReady, FlUpdate, FlStart, FlDone))
    assert codec.decode_fl(codec.encode_fl(m)) == m


#: decoder, its tag, the validity check of what it returns.
DECODERS = {
    "view": (codec.decode_view, codec.TAG_VIEW, _reencodes_view),
    "command": (codec.decode_command, codec.TAG_COMMAND, _reencodes_command),
    "status": (codec.decode_status, codec.TAG_STATUS, _reencodes_status),
    "beacon": (codec.decode_beacon, codec.TAG_BEACON, _reencodes_beacon),
    "vs": (codec.decode_vs, codec.TAG_VS, _reencodes_vs),
    "update": (codec.decode_update, codec.TAG_UPDATE, _reencodes_update),
    "frame": (codec.decode_frame, codec.TAG_FRAME, _reencodes_frame),
    "server_view": (codec.decode_server_view, codec.TAG_SERVER_VIEW, _reencodes_server_view),
    "server_command": (codec.decode_server_command, codec.TAG_SERVER_COMMAND, _reencodes_server_command),
    "fl": (codec.decode_fl, codec.TAG_FL, _reencodes_fl),
}


def _rr(rid: int = 1) -> RoundRecord:
    return RoundRecord(2, rid, "learner", 10, 11, 12, 13, 40, 0.25, 1000, 2000)


def _sample(rid: int = 1) -> Sample:
    return Sample(rid, 2, 5, np.arange(160, dtype=np.float64).reshape(80, 2) / 7)


#: One valid encoding of each message kind (some with every field set).
VALID = {
    "view": [codec.encode_view(View(7, 1, (0.5, -1.0, 3.0), (Neighbour(2, 0.1, 0.2), Neighbour(3, -1.0, 2.0)),
                                    Sensors(light=(1.0, 2.0), on_nest=True, zone=2),
                                    (Packet(2, b"ab"), Packet(3, b"ab"), Packet(2, b"c")), False, (b"dl",)))],
    "command": [codec.encode_command(Command(7, 1, (0.1, -0.2), (b"x", b"yy"), (_sample(),), (_rr(),), "BARRIER",
                                             (b"up",)))],
    "status": [codec.encode_status({"step": 3, "live": 2, "rounds": 1})],
    "beacon": [codec.encode_beacon(3, 9)],
    "vs": [codec.encode_vs(Put("weights/1/2", b"v", 3, 2)), codec.encode_vs(Query("barrier/1/", None, 0, 4)),
           codec.encode_bundle([Put("barrier/1/2", b"1", 1, 2), Put("drop/1/2", b"3", 1, 2, b"s")]),
           codec.encode_vs(SyncRequest()), codec.encode_vs(NeighbourList((0, 3, 9)))],
    "update": [codec.encode_update(40, 0.5, np.linspace(-1, 1, 12, dtype=np.float32))],
    "frame": [codec.encode_frame(Frame(4, np.zeros((3, 3)), np.array([[0, 1], [1, 0]], np.int32), (0, 1, 2),
                                       ("IDLE", "", "BARRIER"), (_rr(),), {"lights": [[1.0, 2.0]]}))],
    "server_view": [codec.encode_server_view(ServerView(5, (Packet(1, b"a"), Packet(2, b"a")), False))],
    "server_command": [codec.encode_server_command(ServerCommand(5, (Addressed(1, b"z"),), 2))],
    "fl": [codec.encode_fl(FlReady(1, 2, 30)),
           codec.encode_fl(FlUpdate(1, 2, 30, 0.1, np.ones(6, np.float32))),
           codec.encode_fl(FlStart(2, (0, 1), np.zeros(6, np.float32))),
           codec.encode_fl(FlDone(2, (0, 1)))],
}


def check(name: str, data: bytes) -> None:
    """Decode `data` with decoder `name`: a MessageError, or a result that passes its validity check."""
    decode, _tag, valid = DECODERS[name]
    try:
        out = decode(data)
    except MessageError:
        return
    valid(out)


# Leaves that reach every branch: booleans, ints from -2**63 to 2**64-1 (msgpack's range), floats
# including NaN and inf, strings, bytes; nested in lists and maps.
LEAVES = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.integers(-3, 100)
          | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12) | st.binary(max_size=24)
          | st.sampled_from(["<f4", "<f8", "<i4", "|u1", "|b1", "<c8", "O", "V8", "S3", "<M8", "learner",
                             "observer", "p", "q", "r", "u", "s", "d", "b", "n"]))
TREES = st.recursive(LEAVES, lambda ch: st.lists(ch, max_size=6) | st.dictionaries(st.text(max_size=4), ch,
                                                                                    max_size=3), max_leaves=30)


def _pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


@pytest.mark.parametrize("name", sorted(DECODERS))
@FUZZ
@given(data=st.binary(max_size=200))
def test_random_bytes(name, data):
    check(name, data)


@pytest.mark.parametrize("name", sorted(DECODERS))
@FUZZ
@given(body=st.lists(TREES, max_size=10))
def test_random_structures_behind_the_right_tag(name, body):
    check(name, _pack([DECODERS[name][1], *body]))


def _paths(obj, path=()):
    """Every position in a nested list structure (the root excluded)."""
    if isinstance(obj, list):
        for i, x in enumerate(obj):
            yield (*path, i)
            yield from _paths(x, (*path, i))


def _replace(obj, path, value):
    if not path:
        return value
    out = list(obj)
    out[path[0]] = _replace(obj[path[0]], path[1:], value)
    return out


@pytest.mark.parametrize("name", sorted(DECODERS))
@FUZZ
@given(data=st.data())
def test_valid_messages_with_one_part_replaced(name, data):
    raw = data.draw(st.sampled_from(VALID[name]))
    tree = msgpack.unpackb(raw, raw=False, strict_map_key=False)
    paths = [p for p in _paths(tree) if p != (0,)]  # keep the tag: get past it into the fields
    path = data.draw(st.sampled_from(paths))
    value = data.draw(TREES)
    check(name, _pack(_replace(tree, path, value)))


@pytest.mark.parametrize("name", sorted(DECODERS))
def test_the_valid_messages_decode(name):
    decode, _tag, valid = DECODERS[name]
    for raw in VALID[name]:
        valid(decode(raw))


@FUZZ
@given(dtype=st.sampled_from(["<f4", "<f8", "<i4", "|u1"]),
       shape=st.lists(st.integers(0, 2**64 - 1) | st.integers(0, 5), max_size=4),
       raw=st.binary(max_size=64))
def test_array_shapes_of_any_size(dtype, shape, raw):
    # Shapes whose product overflows int64 (or exceeds the bytes given) are a MessageError.
    try:
        a = codec.decode_array([dtype, shape, raw], "a")
    except MessageError:
        return
    assert a.shape == tuple(shape) and a.nbytes == len(raw)


@FUZZ
@given(data=st.binary(max_size=64))
def test_payload_tag_returns_a_string_or_none(data):
    tag = codec.payload_tag(data)
    assert tag is None or isinstance(tag, str)


@FUZZ
@given(tree=TREES)
def test_payload_tag_of_any_structure(tree):
    tag = codec.payload_tag(_pack(tree))
    assert tag is None or isinstance(tag, str)
