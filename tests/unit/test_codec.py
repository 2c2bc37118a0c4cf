"""Round trips of every wire message, and garbage that must raise MessageError only."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flowfl.errors import MessageError
from flowfl.learning.stigmergy import Put, Query
from flowfl.wire import codec
from flowfl.wire.messages import (
    LEARNER,
    OBSERVER,
    Addressed,
    Bundle,
    Command,
    FlDone,
    FlReady,
    FlStart,
    FlUpdate,
    Heard,
    Inbox,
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


def a_view(**kw) -> View:
    base = dict(
        step=12,
        robot=3,
        pose=(0.5, -1.25, 3.0),
        neighbours=(Neighbour(1, 0.25, -0.5), Neighbour(7, 1.5, 0.0)),
        sensors=Sensors(tuple(float(i) / 8 for i in range(8)), (0.1, -0.2), True, False, 2),
        inbox=(Packet(1, b"abc"), Packet(7, b"\x00" * 100)),
        stop=False,
    )
    base.update(kw)
    return View(**base)


def a_command(**kw) -> Command:
    xy = np.arange(200, dtype=np.float64).reshape(100, 2) / 7.0
    base = dict(
        step=12,
        robot=3,
        wheels=(0.05, -0.05),
        broadcast=(b"x", b"yz"),
        samples=(Sample(3, 1, 0, xy), Sample(3, 7, 5, xy + 1)), state="BARRIER",
        rounds=(RoundRecord(1, 3, LEARNER, 10, 20, 25, 40, 12, 0.25, 1000, 2000),
                RoundRecord(2, 3, OBSERVER, step_quorum_seen=90)),
    )
    base.update(kw)
    return Command(**base)


def test_view_round_trip():
    v = a_view()
    assert codec.decode_view(codec.encode_view(v)) == v


def test_empty_view_round_trip():
    v = View(0, 0, (0.0, 0.0, 0.0))
    assert codec.decode_view(codec.encode_view(v)) == v


def test_command_round_trip():
    c = a_command()
    assert codec.decode_command(codec.encode_command(c)) == c


def test_status_and_beacon_round_trip():
    st_ = {"step": 3, "steps": 10, "final": False}
    assert codec.decode_status(codec.encode_status(st_)) == st_
    assert codec.decode_beacon(codec.encode_beacon(4, 99)) == (4, 99)
    assert codec.payload_tag(codec.encode_beacon(4, 99)) == codec.TAG_BEACON
    assert codec.payload_tag(b"\xc1garbage") is None


def test_view_is_not_a_command():
    with pytest.raises(MessageError, match="expected a 'cmd' message"):
        codec.decode_command(codec.encode_view(a_view()))


GOOD_CMD = ["cmd", 1, 2, [0.0, 0.0], [], [], [], "", []]
XY = np.zeros((1, 2)).tobytes()


@pytest.mark.parametrize(
    "index, value, fragment",
    [
        (3, [0.0], "command.wheels"),  # one wheel
        (1, -1, "command.step"),
        (1, True, "command.step"),
        (3, [float("nan"), 0.0], "command.wheels"),
        (4, ["notbytes"], "command.broadcast"),
        (5, [[2, 1, 0, ["<f8", [100, 2], b"short"]]], "do not fill"),
        (5, [[2, 1, 0, ["<f8", [100, 3], b"\0" * 2400]]], "does not match"),
        (5, [[5, 1, 0, ["<f8", [1, 2], XY]]], "another observer"),
        (5, [[2, 1, 0, ["<f8", [1, 2], np.array([np.nan, 0]).tobytes()]]], "NaN"),
        (6, [[1, 3, "learner", 1, 2, 3, 4, 5, 0.1, 6, 7]], "another robot"),
        (6, [[1, 2, "boss", 1, 2, 3, 4, 5, 0.1, 6, 7]], "round.role"),
        (6, [[0, 2, "learner", 1, 2, 3, 4, 5, 0.1, 6, 7]], "round.round"),
        (7, "X" * 100, "command.state"),
        (8, ["notbytes"], "command.uplink"),
        (8, None, "command.uplink"),
    ],
)
def test_bad_commands_raise_message_error(index, value, fragment):
    assert codec.decode_command(msgpack.packb(GOOD_CMD, use_bin_type=True)).robot == 2
    obj = list(GOOD_CMD)
    obj[index] = value
    with pytest.raises(MessageError, match=fragment):
        codec.decode_command(msgpack.packb(obj, use_bin_type=True))


@pytest.mark.parametrize("obj", [{"cmd": 1}, [], GOOD_CMD[:8], GOOD_CMD + [1]])
def test_wrong_command_shapes_raise_message_error(obj):
    with pytest.raises(MessageError):
        codec.decode_command(msgpack.packb(obj, use_bin_type=True))


@given(st.binary(max_size=300))
@settings(max_examples=300, deadline=None)
def test_garbage_never_raises_anything_but_message_error(data):
    for decode in (
        codec.decode_view,
        codec.decode_command,
        codec.decode_status,
        codec.decode_beacon,
        codec.decode_server_view,
        codec.decode_server_command,
        codec.decode_fl,
    ):
        try:
            decode(data)
        except MessageError:
            pass


@given(st.lists(st.integers(0, 5), max_size=10))
@settings(max_examples=100, deadline=None)
def test_mutated_views_raise_message_error_only(positions):
    raw = msgpack.unpackb(codec.encode_view(a_view()), raw=False)
    for p in positions:
        if p < len(raw):
            raw[p] = "junk"
    try:
        codec.decode_view(msgpack.packb(raw, use_bin_type=True))
    except MessageError:
        pass


def test_stigmergy_messages_round_trip():
    for m in (Put("barrier/1/3", b"1", 4, 3), Query("weights/2/5", None, 0, 0), Query("k", b"v", 2, 9)):
        assert codec.decode_vs(codec.encode_vs(m)) == m


def test_board_control_messages_round_trip():
    for m in (SyncRequest(), NeighbourList((4,)), NeighbourList((0, 2, 7, 40_000)),
              Bundle((Put("barrier/1/3", b"1", 4, 3), Put("drop/1/3", b"2", 1, 3, b"sig")))):
        data = codec.encode_vs(m)
        assert codec.payload_tag(data) == codec.TAG_VS  # the robot hands it to its learning tier
        assert codec.decode_vs(data) == m
    assert codec.encode_vs(SyncRequest()) == msgpack.packb(["vs", "s"], use_bin_type=True)
    assert codec.encode_vs(NeighbourList((1, 3))) == msgpack.packb(["vs", "n", [1, 3]], use_bin_type=True)


@pytest.mark.parametrize("body", [
    ["s", None],                     # a sync request carries nothing
    ["n"],                           # a list without ids
    ["n", []],                       # names no robot
    ["n", [3, 1]],                   # not ascending
    ["n", [1, 1]],                   # a repeat
    ["n", [-1, 2]],                  # not a robot id
    ["n", [1, True]],
    ["n", [1, 2.0]],
    ["n", "1,2"],                    # the value of the old "nbrs" query
    ["n", [1, 2], b"x"],
    [["n"], [1]],                    # an unhashable kind
    ["z"],                           # an unknown kind
    [],
])
def test_garbled_board_control_messages_raise_message_error(body):
    with pytest.raises(MessageError):
        codec.decode_vs(msgpack.packb(["vs", *body], use_bin_type=True))
    with pytest.raises(TypeError):
        codec.encode_vs("sync")  # type: ignore[arg-type]


def test_update_round_trip_and_bad_updates():
    w = np.linspace(-1, 1, 2912, dtype=np.float32)
    n, loss, back = codec.decode_update(codec.encode_update(12, 0.5, w))
    assert (n, loss) == (12, 0.5) and np.array_equal(back, w) and back.dtype == np.float32
    with pytest.raises(MessageError):
        codec.decode_update(msgpack.packb(["upd", 3, 0.1, ["<f8", [2], b"\0" * 16]], use_bin_type=True))
    with pytest.raises(MessageError):
        codec.decode_vs(msgpack.packb(["vs", "p", "k", b"v", 0, 1], use_bin_type=True))  # put at ts 0
    with pytest.raises(MessageError):
        codec.decode_vs(msgpack.packb(["vs", "x", "k", b"v", 1, 1], use_bin_type=True))


def test_identical_payloads_travel_once_and_come_back_in_order():
    big = b"w" * 12_000
    inbox = tuple(Packet(s, big if s % 3 else b"small") for s in range(30))
    v = a_view(inbox=inbox)
    data = codec.encode_view(v)
    assert len(data) < 2 * 12_000  # not 20 copies of the 12 KB payload
    back = codec.decode_view(data)
    assert back.inbox == inbox


def test_a_decoded_inbox_is_grouped_by_payload_in_order_of_first_arrival():
    inbox = (Packet(4, b"a"), Packet(2, b"b"), Packet(9, b"a"), Packet(1, b"c"), Packet(2, b"a"))
    back = codec.decode_view(codec.encode_view(a_view(inbox=inbox))).inbox
    assert back.groups == (Heard(b"a", (4, 9, 2)), Heard(b"b", (2,)), Heard(b"c", (1,)))
    assert list(back) == list(inbox) and back[3] == Packet(1, b"c") and len(back) == 5
    assert back.nbytes() == 5 and back == Inbox.of(inbox) and hash(back) == hash(Inbox.of(inbox))
    assert not codec.decode_view(codec.encode_view(a_view(inbox=()))).inbox
    # An Inbox encodes to the same bytes as its packets do, and as the radio's groups do.
    radio_groups = [[[0, 2, 4], [4, 9, 2], b"a"], [[1], [2], b"b"], [[3], [1], b"c"]]
    v = a_view(inbox=inbox)
    assert codec.encode_view(a_view(inbox=back)) == codec.encode_view(v)
    assert codec.encode_view_parts(v.step, v.robot, v.pose, [x for n in v.neighbours for x in n], v.sensors, (),
                                   v.stop, v.downlink, grouped=radio_groups) == codec.encode_view(v)


@pytest.mark.parametrize("groups, what", [
    ([[[0, 0], [1, 2], b"x"]], "positions"),  # a position twice
    ([[[0, 2], [1, 2], b"x"]], "positions"),  # a gap
    ([[[0.0], [1], b"x"]], "positions"),  # not an integer
    ([[[0], [True], b"x"]], "sender"),
    ([[[0], [-1], b"x"]], "sender"),
    ([[[], [], b"x"]], "empty"),
    ([[[0, 1], [3], b"x"]], "differ"),
    ([[[0], [3], "x"]], "payload"),
    ([[[0], [3]]], "inbox"),
])
def test_a_malformed_inbox_is_refused_naming_what_is_wrong(groups, what):
    raw = msgpack.unpackb(codec.encode_view(a_view()), raw=False)
    raw[6] = groups
    with pytest.raises(MessageError, match=what):
        codec.decode_view(msgpack.packb(raw, use_bin_type=True))


# ---------------------------------------------------------------- FL with a server (mode fl)


def test_uplink_and_downlink_round_trip():
    c = a_command(uplink=(b"ready", b"\x00" * 50))
    assert codec.decode_command(codec.encode_command(c)) == c
    v = a_view(downlink=(b"start", b"done"))
    back = codec.decode_view(codec.encode_view(v))
    assert back == v and back.downlink == (b"start", b"done")


def test_server_view_and_command_round_trip():
    big = b"w" * 12_000
    sv = ServerView(40, (Packet(3, b"r"), Packet(1, big), Packet(0, b"r")), False)
    assert codec.decode_server_view(codec.encode_server_view(sv)) == sv
    assert codec.decode_server_view(codec.encode_server_view(ServerView(7, (), True))) == ServerView(7, (), True)
    # START to 5 learners carries the same weights: they travel once, and every robot keeps its order.
    sc = ServerCommand(41, (Addressed(2, b"done"), Addressed(2, big), Addressed(4, b"done"), Addressed(4, big),
                            Addressed(0, b"done"), Addressed(1, big)), completed=3)
    data = codec.encode_server_command(sc)
    assert len(data) < 2 * 12_000
    assert codec.decode_server_command(data) == sc


def test_fl_messages_round_trip():
    w = np.linspace(-1, 1, 2912, dtype=np.float32)
    for m in (FlReady(3, 2, 20), FlUpdate(3, 2, 20, 0.125, w), FlUpdate(1, 1, 0, float("nan"), w),
              FlUpdate(1, 1, -4, 0.5, w[:10]), FlStart(4, (3, 0, 5), w), FlDone(4, (3, 0, 5))):
        back = codec.decode_fl(codec.encode_fl(m))
        assert back == m and type(back) is type(m)
    assert codec.decode_fl(codec.encode_fl(FlStart(1, (2,), w))).weights.dtype == np.float32
    assert codec.payload_tag(codec.encode_fl(FlDone(1, (0,)))) == codec.TAG_FL


@pytest.mark.parametrize(
    "obj, fragment",
    [
        (["fl", "x", 1], "unknown kind"),
        (["fl"], "unknown kind"),
        (["fl", "r", 1, 0, 5], "fl ready.round"),
        (["fl", "r", -1, 1, 5], "fl ready.robot"),
        (["fl", "r", 1, 1, -5], "fl ready.n_samples"),
        (["fl", "r", 1, 1], "fl ready"),
        (["fl", "u", 1, 1, 2.5, 0.1, ["<f4", [1], b"\0" * 4]], "n_samples"),
        (["fl", "u", 1, 1, 2, "x", ["<f4", [1], b"\0" * 4]], "val_loss"),
        (["fl", "u", 1, 1, 2, 0.1, ["<f8", [1], b"\0" * 8]], "not accepted"),
        (["fl", "u", 1, 1, 2, 0.1, ["<f4", [2, 2], b"\0" * 16]], "does not match"),
        (["fl", "u", 1, 1, 2, 0.1, ["<f4", [3], b"\0" * 4]], "do not fill"),
        (["fl", "s", 1, [1, 1], ["<f4", [1], b"\0" * 4]], "repeated"),
        (["fl", "s", 1, "ab", ["<f4", [1], b"\0" * 4]], "learners"),
        (["fl", "d", 0, [1]], "fl done.round"),
        (["vs", "p", "k", b"v", 1, 1], "expected a 'fl' message"),
        (["sview", 1, [], False], "expected a 'fl' message"),
    ],
)
def test_bad_fl_messages_raise_message_error(obj, fragment):
    with pytest.raises(MessageError, match=fragment):
        codec.decode_fl(msgpack.packb(obj, use_bin_type=True))


@pytest.mark.parametrize(
    "decode, obj, fragment",
    [
        (codec.decode_server_view, ["sview", 1, [], 1], "stop"),
        (codec.decode_server_view, ["sview", -1, [], False], "step"),
        (codec.decode_server_view, ["sview", 1, [[[0], [1, 2], b"x"]], False], "differ in length"),
        (codec.decode_server_view, ["sview", 1, [[[1], [1], b"x"]], False], "positions"),
        (codec.decode_server_view, ["sview", 1, [[[0], [1], "x"]], False], "payload"),
        (codec.decode_server_view, ["sview", 1, []], "server view"),
        (codec.decode_server_command, ["scmd", 1, [[[0], [-1], b"x"]], 0], "dest"),
        (codec.decode_server_command, ["scmd", 1, [], -1], "completed"),
        (codec.decode_server_command, ["cmd", 1, [], 0], "expected a 'scmd' message"),
    ],
)
def test_bad_server_messages_raise_message_error(decode, obj, fragment):
    with pytest.raises(MessageError, match=fragment):
        decode(msgpack.packb(obj, use_bin_type=True))


@given(st.lists(st.integers(0, 6), max_size=8), st.sampled_from(["junk", -1, None, [], b"x", 1.5]))
@settings(max_examples=150, deadline=None)
def test_mutated_fl_messages_raise_message_error_only(positions, junk):
    w = np.ones(4, np.float32)
    for m in (FlUpdate(1, 2, 3, 0.5, w), FlStart(2, (1, 2), w)):
        raw = msgpack.unpackb(codec.encode_fl(m), raw=False)
        for p in positions:
            if p < len(raw):
                raw[p] = junk
        try:
            codec.decode_fl(msgpack.packb(raw, use_bin_type=True))
        except MessageError:
            pass


def test_an_empty_array_whose_other_axes_multiply_past_memory_is_refused():
    """Each axis is short, but numpy cannot shape 0 x 1.3e6 x 1.3e6 x 1.3e6: a MessageError, not ValueError."""
    with pytest.raises(MessageError, match="spans more than"):
        codec.decode_array(["<f4", [0, 1320807, 1321124, 1321438], b""], "a")
