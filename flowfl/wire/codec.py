"""Bytes <-> message objects, over msgpack; the one place where wire formats live.

Every message is a msgpack array whose first element is a type tag, so a message sent on the
wrong key is recognised as such. Arrays travel as raw bytes + dtype + shape. Every `decode_x`
raises `MessageError` (and only that) for anything it cannot turn into a valid `x`.

Import this module (`from flowfl.wire import codec`): it holds the messages between the world,
the robots, the FL server's relay and the viewer (views, commands, samples, round records,
status, frames, the server link), and gives every other codec function under its own name, from
the modules that hold them by concern:

- `flowfl.wire.codec_base`: msgpack framing, field checks, arrays and weights, `payload_tag`;
- `flowfl.wire.codec_radio`: radio payloads between robots (a Flow-FL board's messages, beacons);
- `flowfl.wire.codec_learning`: a learner's update (a stigmergy value) and the FL link's messages.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from flowfl.errors import MessageError
from flowfl.wire import context
from flowfl.wire.codec_base import (
    MAX_MESSAGE_BYTES,
    _bytes,
    _float,
    _int,
    _list,
    _pack,
    _unpack,
    decode_array,
    decode_weights,
    encode_array,
    encode_weights,
    payload_tag,
    roundtrip_weights,
)
from flowfl.wire.codec_learning import (
    TAG_FL,
    TAG_UPDATE,
    UPDATE_CACHE,
    FlMessage,
    decode_fl,
    decode_update,
    encode_fl,
    encode_update,
)
from flowfl.wire.codec_radio import (
    MAX_BUNDLE,
    MAX_NEIGHBOURS,
    TAG_BEACON,
    TAG_VS,
    decode_beacon,
    decode_vs,
    encode_beacon,
    encode_bundle,
    encode_vs,
)
from flowfl.wire.messages import (
    EMPTY_INBOX,
    LEARNER,
    N_PROXIMITY,
    OBSERVER,
    Addressed,
    Command,
    Frame,
    Heard,
    Inbox,
    Neighbour,
    Packet,
    RoundRecord,
    Sample,
    Sensors,
    ServerCommand,
    ServerView,
    View,
)

__all__ = [
    "MAX_BUNDLE", "MAX_MESSAGE_BYTES", "MAX_NEIGHBOURS", "TAG_BEACON", "TAG_COMMAND", "TAG_FL", "TAG_FRAME",
    "TAG_SERVER_COMMAND", "TAG_SERVER_VIEW", "TAG_STATUS", "TAG_UPDATE", "TAG_VIEW", "TAG_VS", "UPDATE_CACHE",
    "FlMessage", "MessageError",
    "decode_array", "decode_beacon", "decode_command", "decode_fl", "decode_frame", "decode_round", "decode_sample",
    "decode_server_command", "decode_server_view", "decode_status", "decode_update", "decode_view", "decode_vs",
    "decode_weights", "encode_array", "encode_beacon", "encode_bundle", "encode_command", "encode_fl",
    "encode_frame", "encode_round", "encode_sample", "encode_server_command", "encode_server_view",
    "encode_status", "encode_update", "encode_view", "encode_view_parts", "encode_vs", "encode_weights",
    "payload_tag", "roundtrip_weights",
]

TAG_VIEW = "view"
TAG_COMMAND = "cmd"
TAG_STATUS = "status"


# ---------------------------------------------------------------- View (world -> robot)


def encode_view(v: View) -> bytes:
    return encode_view_parts(v.step, v.robot, v.pose, [x for n in v.neighbours for x in (n.id, n.x, n.y)],
                             v.sensors, v.inbox, v.stop, v.downlink)


def encode_view_parts(step: int, robot: int, pose, neighbours_flat: list, sensors: Sensors,
                      inbox, stop: bool, downlink=(), grouped=None) -> bytes:
    """`encode_view` without building the View: neighbours as a flat [id, x, y, ...] list (the
    world's hot path; `decode_view` reads both the same).

    `grouped`, if given, is the inbox already grouped by payload (`Radio.deliver_grouped`) and
    `inbox` is ignored: the same bytes as the packets it groups."""
    s = sensors
    return _pack(
        [
            TAG_VIEW,
            step,
            robot,
            list(pose),
            neighbours_flat,
            [list(s.proximity), s.light[0], s.light[1], s.on_nest, s.carrying, s.zone],
            _encode_inbox(inbox) if grouped is None else grouped,
            stop,
            list(downlink),
        ]
    )


def _encode_inbox(inbox) -> list:
    """Packets grouped by identical payload: [[positions], [senders], payload] per payload.

    In a flood every neighbour re-broadcasts the same stigmergy entry at the same step, so a
    robot's inbox holds the same 12 KB of weights from dozens of senders; each payload goes on
    the wire once, and the decoder gives back every packet, in order.
    """
    return _encode_groups(inbox if type(inbox) is Inbox else Inbox.of(inbox))


def _encode_groups(inbox: Inbox) -> list:
    return [[list(pos), list(h.senders), h.payload] for h, pos in zip(inbox.groups, inbox.positions(), strict=True)]


def _decode_inbox(v: Any) -> Inbox:
    """A view's inbox, checked as `_decode_grouped` checks it, without taking the groups apart."""
    what = "view.inbox"
    groups = _list(v, what)
    if not groups:
        return EMPTY_INBOX
    heard = []
    positions = []
    flat: list = []
    for g in groups:
        if type(g) is not list or len(g) != 3:
            _list(g, f"{what}[]", 3)  # raises, naming what is wrong
        pos, ids, payload = g
        if type(pos) is not list or type(ids) is not list or len(pos) != len(ids) or not ids:
            _list(pos, f"{what}.positions")
            _list(ids, f"{what}.senders")
            raise MessageError(f"{what}: positions and senders differ in length or are empty")
        if type(payload) is not bytes:
            _bytes(payload, f"{what}.payload")
        if set(map(type, ids)) != {int} or min(ids) < 0:
            for s in ids:
                _int(s, f"{what}.sender")
        flat.extend(pos)
        heard.append(Heard(payload, tuple(ids)))
        positions.append(tuple(pos))
    n = len(flat)
    if set(map(type, flat)) != {int} or set(flat) != set(range(n)):
        raise MessageError(f"{what}: positions are not 0..n-1 exactly once")
    return Inbox(tuple(heard), tuple(positions))


def _encode_grouped(pairs) -> list:
    """(robot id, payload) pairs grouped by identical payload: [[positions], [ids], payload] each."""
    return _encode_groups(Inbox.of(pairs))


def _decode_grouped(v: Any, what: str, role: str) -> list[tuple[int, bytes]]:
    """The (robot id, payload) pairs of `_encode_grouped`, in their original order."""
    groups = _list(v, what)
    total = 0
    for g in groups:
        if type(g) is not list or len(g) != 3:
            _list(g, f"{what}[]", 3)  # raises, naming what is wrong
        pos, ids, payload = g
        _list(pos, f"{what}.positions")
        _list(ids, f"{what}.{role}s")
        _bytes(payload, f"{what}.payload")
        if len(pos) != len(ids):
            raise MessageError(f"{what}: positions and {role}s differ in length")
        total += len(pos)
    out: list[Any] = [None] * total
    for pos, ids, payload in groups:
        for i, s in zip(pos, ids, strict=True):
            if type(i) is not int or not 0 <= i < total:
                raise MessageError(f"{what}: positions are not 0..n-1 exactly once (got {i!r:.20})")
            if type(s) is not int or s < 0:
                _int(s, f"{what}.{role}")
            if out[i] is not None:
                raise MessageError(f"{what}: positions are not 0..n-1 exactly once")
            out[i] = (s, payload)
    return out


def _check_floats(values: list, what: str) -> None:
    """Raise MessageError unless every item is a finite int or float (not a bool)."""
    for x in values:
        if type(x) is float:
            if x - x != 0.0:  # NaN or infinite
                _float(x, what)
        elif type(x) is not int:
            _float(x, what)


def decode_view(data: bytes) -> View:
    o = _unpack(data, TAG_VIEW)
    _list(o, "view", 9)
    step = _int(o[1], "view.step")
    robot = _int(o[2], "view.robot")
    pose_list = _list(o[3], "view.pose", 3)
    _check_floats(pose_list, "view.pose")
    pose = tuple(map(float, pose_list))
    nb = _list(o[4], "view.neighbours")
    if len(nb) % 3:
        raise MessageError("view.neighbours: length is not a multiple of 3")
    ids = nb[0::3]
    for x in ids:
        if type(x) is not int or x < 0:
            _int(x, "neighbour.id")
    xs, ys = nb[1::3], nb[2::3]
    _check_floats(xs, "neighbour.x")
    _check_floats(ys, "neighbour.y")
    neighbours = tuple(map(Neighbour._make, zip(ids, map(float, xs), map(float, ys), strict=True)))
    if len(set(ids)) != len(ids) or robot in ids:
        raise MessageError(f"view.neighbours: repeated ids or the robot itself in {ids}")
    so = _list(o[5], "view.sensors", 6)
    prox_list = _list(so[0], "sensors.proximity", N_PROXIMITY)
    _check_floats(prox_list, "sensors.proximity")
    prox = tuple(map(float, prox_list))
    if not isinstance(so[3], bool) or not isinstance(so[4], bool):
        raise MessageError("view.sensors: on_nest and carrying must be booleans")
    sensors = Sensors(
        prox,
        (_float(so[1], "light.x"), _float(so[2], "light.y")),
        so[3],
        so[4],
        _int(so[5], "zone", -1),
    )
    inbox = _decode_inbox(o[6])
    if not isinstance(o[7], bool):
        raise MessageError("view.stop must be a boolean")
    downlink = tuple(_bytes(b, "view.downlink[]") for b in _list(o[8], "view.downlink"))
    return View(step, robot, pose, neighbours, sensors, inbox, o[7], downlink)  # type: ignore[arg-type]


# ---------------------------------------------------------------- Command (robot -> world)


def encode_sample(s: Sample) -> list:
    out = [s.observer, s.neighbour, s.start, encode_array(np.asarray(s.xy, dtype=np.float64))]
    if s.context is not None:
        out.append(encode_array(np.asarray(s.context, dtype=context.CONTEXT_DTYPE)))
    return out


def decode_sample(v: Any) -> Sample:
    o = _list(v, "sample")
    if len(o) not in (4, 5):
        raise MessageError(f"sample: expected a list of 4 or 5, got {len(o)} elements")
    xy = decode_array(o[3], "sample.xy", "<f8", (None, 2))
    if not np.isfinite(xy).all():
        raise MessageError("sample.xy holds NaN or infinite values")
    ctx = None
    if len(o) == 5:
        ctx = decode_array(o[4], "sample.context", context.CONTEXT_DTYPE.str,
                           (context.CONTEXT_STEPS, context.CONTEXT_FEATURES))
        why = context.check_context(ctx, "sample.context")
        if why is not None:
            raise MessageError(why)
    return Sample(
        _int(o[0], "sample.observer"),
        _int(o[1], "sample.neighbour"),
        _int(o[2], "sample.start"),
        xy,
        context=ctx,
    )


def encode_command(c: Command) -> bytes:
    return _pack(
        [
            TAG_COMMAND,
            c.step,
            c.robot,
            [float(c.wheels[0]), float(c.wheels[1])],
            list(c.broadcast),
            [encode_sample(s) for s in c.samples],
            [encode_round(r) for r in c.rounds],
            c.state,
            list(c.uplink),
        ]
    )


def decode_command(data: bytes) -> Command:
    o = _unpack(data, TAG_COMMAND)
    _list(o, "command", 9)
    if not isinstance(o[7], str) or len(o[7]) > 16:
        raise MessageError(f"command.state: expected a short string, got {o[7]!r:.40}")
    wheels = tuple(_float(x, "command.wheels") for x in _list(o[3], "command.wheels", 2))
    broadcast = tuple(_bytes(b, "command.broadcast[]") for b in _list(o[4], "command.broadcast"))
    samples = tuple(decode_sample(s) for s in _list(o[5], "command.samples"))
    rounds = tuple(decode_round(r) for r in _list(o[6], "command.rounds"))
    uplink = tuple(_bytes(b, "command.uplink[]") for b in _list(o[8], "command.uplink"))
    robot = _int(o[2], "command.robot")
    if any(s.observer != robot for s in samples):
        raise MessageError(f"command from robot {robot} carries samples of another observer")
    if any(r.robot != robot for r in rounds):
        raise MessageError(f"command from robot {robot} carries round records of another robot")
    return Command(_int(o[1], "command.step"), robot, wheels, broadcast, samples, rounds, o[7], uplink)  # type: ignore[arg-type]


def encode_round(r: RoundRecord) -> list:
    return [r.round, r.robot, r.role, r.step_ready, r.step_quorum_seen, r.step_shared, r.step_done,
            r.n_samples, r.val_loss, r.bytes_sent, r.bytes_received]


def decode_round(v: Any) -> RoundRecord:
    o = _list(v, "round record", 11)
    if o[2] not in (LEARNER, OBSERVER):
        raise MessageError(f"round.role: expected {LEARNER!r} or {OBSERVER!r}, got {o[2]!r}")
    loss = o[8]
    if isinstance(loss, bool) or not isinstance(loss, (int, float)):
        raise MessageError(f"round.val_loss: expected a number, got {loss!r}")
    steps = [_int(x, "round.step", -1) for x in o[3:7]]
    return RoundRecord(_int(o[0], "round.round", 1), _int(o[1], "round.robot"), o[2], *steps,
                       _int(o[7], "round.n_samples"), float(loss), _int(o[9], "round.bytes_sent"),
                       _int(o[10], "round.bytes_received"))


# ---------------------------------------------------------------- World status (progress)


def encode_status(status: dict) -> bytes:
    return _pack([TAG_STATUS, status])


def decode_status(data: bytes) -> dict:
    o = _unpack(data, TAG_STATUS)
    _list(o, "status", 2)
    if not isinstance(o[1], dict):
        raise MessageError("status: expected a map")
    return o[1]


# ---------------------------------------------------------------- Viewer frame (world -> viewer feed)

TAG_FRAME = "frame"


def encode_frame(f: Frame) -> bytes:
    return _pack([TAG_FRAME, f.step, encode_array(np.asarray(f.poses, np.float64)),
                  encode_array(np.asarray(f.pairs, np.int32).reshape(-1, 2)), list(f.live), list(f.states),
                  [encode_round(r) for r in f.rounds], f.geometry])


def decode_frame(data: bytes) -> Frame:
    o = _unpack(data, TAG_FRAME)
    _list(o, "frame", 8)
    poses = decode_array(o[2], "frame.poses", "<f8", (None, 3))
    pairs = decode_array(o[3], "frame.pairs", "<i4", (None, 2))
    k = len(poses)
    live = tuple(_int(x, "frame.live") for x in _list(o[4], "frame.live"))
    states = _list(o[5], "frame.states", k)
    if not all(isinstance(x, str) for x in states):
        raise MessageError("frame.states: expected strings")
    if len(pairs) and (pairs.min() < 0 or pairs.max() >= k):
        raise MessageError("frame.pairs: robot id out of range")
    if not np.isfinite(poses).all():
        raise MessageError("frame.poses: NaN or infinite values")
    geometry = o[7]
    if geometry is not None and not isinstance(geometry, dict):
        raise MessageError("frame.geometry: expected a map")
    return Frame(_int(o[1], "frame.step"), poses, pairs, live, tuple(states),
                 tuple(decode_round(r) for r in _list(o[6], "frame.rounds")), geometry)


# ---------------------------------------------------------------- FL server link (world <-> server)

TAG_SERVER_VIEW = "sview"
TAG_SERVER_COMMAND = "scmd"


def encode_server_view(v: ServerView) -> bytes:
    return _pack([TAG_SERVER_VIEW, v.step, _encode_grouped((p.sender, p.payload) for p in v.packets), v.stop])


def decode_server_view(data: bytes) -> ServerView:
    o = _unpack(data, TAG_SERVER_VIEW)
    _list(o, "server view", 4)
    if not isinstance(o[3], bool):
        raise MessageError("server view.stop must be a boolean")
    packets = tuple(Packet(s, b) for s, b in _decode_grouped(o[2], "server view.packets", "sender"))
    return ServerView(_int(o[1], "server view.step"), packets, o[3])


def encode_server_command(c: ServerCommand) -> bytes:
    return _pack([TAG_SERVER_COMMAND, c.step, _encode_grouped((a.dest, a.payload) for a in c.packets), c.completed])


def decode_server_command(data: bytes) -> ServerCommand:
    o = _unpack(data, TAG_SERVER_COMMAND)
    _list(o, "server command", 4)
    packets = tuple(Addressed(d, b) for d, b in _decode_grouped(o[2], "server command.packets", "dest"))
    return ServerCommand(_int(o[1], "server command.step"), packets, _int(o[3], "server command.completed"))

