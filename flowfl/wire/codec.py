"""Bytes <-> message objects, over msgpack; the one place where wire formats live.

Every message is a msgpack array whose first element is a type tag, so a message sent on the
wrong key is recognised as such. Arrays travel as raw bytes + dtype + shape. Every `decode_x`
raises `MessageError` (and only that) for anything it cannot turn into a valid `x`.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import msgpack
import numpy as np

from flowfl.errors import MessageError
from flowfl.wire import compress, context
from flowfl.wire.messages import (
    EMPTY_INBOX,
    LEARNER,
    N_PROXIMITY,
    OBSERVER,
    Addressed,
    Bundle,
    Command,
    FlDone,
    FlReady,
    FlStart,
    FlUpdate,
    Frame,
    Heard,
    Inbox,
    Neighbour,
    Packet,
    Put,
    Query,
    RoundRecord,
    Sample,
    Sensors,
    ServerCommand,
    ServerView,
    View,
)

TAG_VIEW = "view"
TAG_COMMAND = "cmd"
TAG_STATUS = "status"

#: Hard cap on what a decoder accepts, so one absurd message cannot eat a process's memory.
MAX_MESSAGE_BYTES = 64 * 1024 * 1024


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _unpack(data: bytes, tag: str) -> list:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MessageError(f"{tag}: expected bytes, got {type(data).__name__}")
    if len(data) > MAX_MESSAGE_BYTES:
        raise MessageError(f"{tag}: message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several unrelated types
        raise MessageError(f"{tag}: not msgpack ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(obj, list) or not obj or obj[0] != tag:
        head = obj[0] if isinstance(obj, list) and obj else type(obj).__name__
        raise MessageError(f"expected a '{tag}' message, got {head!r}")
    return obj


def _int(v: Any, what: str, lo: int | None = 0) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or (lo is not None and v < lo):
        raise MessageError(f"{what}: expected an integer >= {lo}, got {v!r}")
    return v


def _float(v: Any, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise MessageError(f"{what}: expected a finite number, got {v!r}")
    return float(v)


def _list(v: Any, what: str, n: int | None = None) -> list:
    if not isinstance(v, list) or (n is not None and len(v) != n):
        raise MessageError(
            f"{what}: expected a list{'' if n is None else f' of {n}'}, got {v!r:.60}"
        )
    return v


def _bytes(v: Any, what: str) -> bytes:
    if not isinstance(v, bytes):
        raise MessageError(f"{what}: expected bytes, got {type(v).__name__}")
    return v


def encode_array(a: np.ndarray) -> list:
    """Encode an array as [dtype, shape, raw bytes]."""
    a = np.ascontiguousarray(a)
    return [a.dtype.str, list(a.shape), a.tobytes()]


def decode_array(
    v: Any, what: str, dtype: str | None = None, shape: tuple | None = None
) -> np.ndarray:
    """Decode [dtype, shape, bytes]; check dtype and shape when given (None in shape = any)."""
    dt, shp, raw = _list(v, what, 3)
    if not isinstance(dt, str):  # numpy reads lists and maps as structured dtypes, raising anything
        raise MessageError(f"{what}: dtype must be a string, got {type(dt).__name__}")
    try:
        d = np.dtype(dt)
    except Exception:  # numpy's dtype parser raises TypeError, ValueError, SyntaxError, ...
        raise MessageError(f"{what}: unknown dtype {dt!r:.20}") from None
    if d.kind not in "fiu" or (dtype is not None and d != np.dtype(dtype)):
        raise MessageError(f"{what}: dtype {dt!r} not accepted")
    dims = tuple(_int(x, f"{what} shape") for x in _list(shp, f"{what} shape"))
    if shape is not None and (
        len(dims) != len(shape)
        or any(s is not None and s != x for s, x in zip(shape, dims, strict=True))
    ):
        raise MessageError(f"{what}: shape {dims} does not match {shape}")
    if any(x > MAX_MESSAGE_BYTES for x in dims):  # also on empty arrays: numpy cannot shape those
        raise MessageError(f"{what}: shape {dims} has an axis longer than {MAX_MESSAGE_BYTES}")
    if math.prod(x for x in dims if x) * d.itemsize > MAX_MESSAGE_BYTES:  # an empty array's other
        # axes too: numpy refuses a shape whose nonzero axes multiply past what memory could hold
        raise MessageError(f"{what}: shape {dims} spans more than {MAX_MESSAGE_BYTES} bytes")
    raw = _bytes(raw, what)
    if len(raw) != math.prod(dims) * d.itemsize:  # Python ints: no int64 overflow
        raise MessageError(f"{what}: {len(raw)} bytes do not fill shape {dims} of {d}")
    return np.frombuffer(raw, dtype=d).reshape(dims)


def encode_weights(w: np.ndarray, scheme: str = "none") -> list:
    """Flat weights in the wire form of `scheme` (`flowfl.wire.compress`: none, float16, int8)."""
    w = np.ascontiguousarray(w, dtype=np.float32).reshape(-1)
    if scheme == "none":
        return encode_array(w)
    if scheme == "float16":
        return ["f16", encode_array(w.astype("<f2"))]
    if scheme == "int8":
        scales, codes = compress.quantize_int8(w, compress.INT8_BLOCK)
        return ["i8", compress.INT8_BLOCK, encode_array(scales), encode_array(codes)]
    raise ValueError(f"unknown compression {scheme!r}: expected one of {', '.join(compress.SCHEMES)}")


def decode_weights(v: Any, what: str) -> np.ndarray:
    """The flat float32 weights of any of the wire forms of `encode_weights`; MessageError if malformed."""
    if isinstance(v, list) and v and v[0] == "f16":
        _list(v, what, 2)
        out = decode_array(v[1], what, "<f2", (None,)).astype(np.float32)
        if not np.isfinite(out).all():
            raise MessageError(f"{what}: float16 weights that are not finite")
        return out
    if isinstance(v, list) and v and v[0] == "i8":
        _list(v, what, 4)
        block = _int(v[1], f"{what} block", 1)
        if block > MAX_MESSAGE_BYTES:
            raise MessageError(f"{what}: block {block} longer than a message")
        scales = decode_array(v[2], f"{what} scales", "<f4", (None,))
        codes = decode_array(v[3], f"{what} codes", "|i1", (None,))
        if len(scales) != -(-codes.size // block):
            raise MessageError(f"{what}: {len(scales)} scales for {codes.size} codes in blocks of {block}")
        if not (np.isfinite(scales).all() and (scales >= 0).all()):
            raise MessageError(f"{what}: scales must be finite and >= 0")
        return compress.dequantize_int8(scales, codes, block)
    return decode_array(v, what, "<f4", (None,))


def roundtrip_weights(w: np.ndarray, scheme: str) -> np.ndarray:
    """The weights a receiver decodes from `w` sent under `scheme`."""
    return decode_weights(encode_weights(w, scheme), "weights")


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


# ---------------------------------------------------------------- Radio beacon (connectivity probe)

TAG_BEACON = "beacon"


def encode_beacon(robot: int, step: int) -> bytes:
    return _pack([TAG_BEACON, robot, step])


def decode_beacon(data: bytes) -> tuple[int, int]:
    o = _unpack(data, TAG_BEACON)
    _list(o, "beacon", 3)
    return _int(o[1], "beacon.robot"), _int(o[2], "beacon.step")


def payload_tag(data: bytes) -> str | None:
    """The type tag of a radio payload, or None if it is not a flowfl message (reads the tag only)."""
    # Fast path for what flowfl itself sends: a fixarray whose first item is a short fixstr.
    if len(data) >= 2 and 0x91 <= data[0] <= 0x9F and 0xA1 <= data[1] <= 0xBF:
        n = data[1] & 0x1F
        if len(data) >= 2 + n:
            try:
                return data[2 : 2 + n].decode()
            except UnicodeDecodeError:
                return None
    try:
        u = msgpack.Unpacker(raw=False, max_buffer_size=len(data) + 1)
        u.feed(data)
        if u.read_array_header() < 1:
            return None
        tag = u.unpack()
    except Exception:
        return None
    return tag if isinstance(tag, str) else None


# ---------------------------------------------------------------- Virtual stigmergy (radio payloads)

TAG_VS = "vs"
_VS_KINDS = {"p": "put", "q": "query"}


def encode_vs(msg) -> bytes:
    """A stigmergy Put or Query as one radio payload (a signed entry's signature as a 7th element)."""
    if isinstance(msg, Put):
        kind = "p"
    elif isinstance(msg, Query):
        kind = "q"
    else:
        raise TypeError(f"not a stigmergy message: {msg!r}")
    fields = [TAG_VS, kind, msg.key, msg.value, msg.timestamp, msg.writer]
    if msg.sig:  # unsigned entries keep the 6-element form, byte for byte
        fields.append(msg.sig)
    return _pack(fields)


#: Most `Put`s one `Bundle` payload may carry.
MAX_BUNDLE = 4096


def encode_bundle(puts) -> bytes:
    """Several Puts as one payload: [vs, "b", [[key, value, ts, writer(, sig)], ...]]."""
    items = []
    for m in puts:
        item = [m.key, m.value, m.timestamp, m.writer]
        if m.sig:
            item.append(m.sig)
        items.append(item)
    return _pack([TAG_VS, "b", items])


def _decode_bundle(o: list) -> Bundle:
    items = _list(o[2], "vs bundle")
    if not 1 <= len(items) <= MAX_BUNDLE:
        raise MessageError(f"vs bundle: expected 1 to {MAX_BUNDLE} puts, got {len(items)}")
    puts = []
    for item in items:
        if not isinstance(item, list) or len(item) not in (4, 5):
            raise MessageError(f"vs bundle: expected puts of 4 or 5 fields, got {item!r:.60}")
        key = item[0]
        if not isinstance(key, str) or not key:
            raise MessageError("vs bundle key: expected a non-empty string")
        ts = _int(item[2], "vs bundle timestamp", 1)
        sig = b""
        if len(item) == 5:
            sig = _bytes(item[4], "vs bundle sig")
            if not sig:
                raise MessageError("vs bundle sig: a signature element is not empty")
        puts.append(Put(key, _bytes(item[1], "vs bundle value"), ts, _int(item[3], "vs bundle writer"), sig))
    return Bundle(tuple(puts))


def decode_vs(data: bytes):
    """Decode a stigmergy payload into a Put, Query or Bundle (the replica validates the rest)."""
    o = _unpack(data, TAG_VS)
    if isinstance(o, list) and len(o) == 3 and o[1] == "b":
        return _decode_bundle(o)
    if not isinstance(o, list) or len(o) not in (6, 7):
        raise MessageError(f"vs: expected a list of 6 or 7, got {o!r:.60}")
    kind, key, value = o[1], o[2], o[3]
    if not isinstance(kind, str) or kind not in _VS_KINDS:  # a list or map is unhashable: no `in` on it
        raise MessageError(f"vs: unknown kind {kind!r:.20}")
    if not isinstance(key, str) or not key:
        raise MessageError("vs.key: expected a non-empty string")
    ts = _int(o[4], "vs.timestamp")
    writer = _int(o[5], "vs.writer")
    sig = b""
    if len(o) == 7:
        sig = _bytes(o[6], "vs.sig")
        if not sig:
            raise MessageError("vs.sig: a signature element is not empty")
    if kind == "p":
        if ts < 1:
            raise MessageError("vs.timestamp of a put must be >= 1")
        return Put(key, _bytes(value, "vs.value"), ts, writer, sig)
    if value is not None:
        _bytes(value, "vs.value")
    elif sig:
        raise MessageError("vs.sig: a query without an entry carries no signature")
    return Query(key, value, ts, writer, sig)


# ---------------------------------------------------------------- A learner's update (stigmergy value)

TAG_UPDATE = "upd"


def encode_update(n_samples: int, val_loss: float, weights: np.ndarray, scheme: str = "none") -> bytes:
    """A learner's shared result: its sample count, validation loss and weights (`encode_weights`)."""
    return _pack([TAG_UPDATE, int(n_samples), float(val_loss), encode_weights(weights, scheme)])


#: Decoded updates kept by `decode_update` (per process; a robot holds a few rounds of them).
UPDATE_CACHE = 256


def decode_update(data: bytes) -> tuple[int, float, np.ndarray]:
    """(n_samples, val_loss, flat float32 weights). Values (NaN, size) are the aggregator's to check.

    The weights are read-only. The last `UPDATE_CACHE` payloads decoded are kept: a replica reads
    an update when it checks it and again for each aggregate and judgement of its round, and the
    robots of a one-process replay all decode the same payloads; decoding is a pure function of the
    bytes, so the cached answer is the one a fresh decode gives.
    """
    if type(data) is bytes:
        return _decode_update_cached(data)
    return _decode_update(data)


@functools.lru_cache(maxsize=UPDATE_CACHE)
def _decode_update_cached(data: bytes) -> tuple[int, float, np.ndarray]:
    return _decode_update(data)  # a MessageError is raised again at every call: errors are not cached


def _decode_update(data: bytes) -> tuple[int, float, np.ndarray]:
    o = _unpack(data, TAG_UPDATE)
    _list(o, "update", 4)
    n = o[1]
    if not isinstance(n, int) or isinstance(n, bool):
        raise MessageError(f"update.n_samples: expected an integer, got {n!r}")
    loss = o[2]
    if isinstance(loss, bool) or not isinstance(loss, (int, float)):
        raise MessageError(f"update.val_loss: expected a number, got {loss!r}")
    weights = decode_weights(o[3], "update.weights")
    weights.flags.writeable = False
    return n, float(loss), weights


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


# ---------------------------------------------------------------- FL messages (payloads on the link)

TAG_FL = "fl"
_FL_READY, _FL_UPDATE, _FL_START, _FL_DONE = "r", "u", "s", "d"

FlMessage = FlReady | FlUpdate | FlStart | FlDone


def encode_fl(msg: FlMessage) -> bytes:
    """One FL message as an infrastructure-link payload."""
    if isinstance(msg, FlReady):
        return _pack([TAG_FL, _FL_READY, msg.robot, msg.round, msg.n_samples])
    if isinstance(msg, FlUpdate):
        body = [TAG_FL, _FL_UPDATE, msg.robot, msg.round, int(msg.n_samples), float(msg.val_loss),
                msg.packed if msg.packed is not None else encode_array(np.asarray(msg.weights, np.float32))]
        return _pack(body if msg.sig is None else [*body, msg.sig])  # unsigned: the 7 fields as before
    if isinstance(msg, FlStart):
        return _pack([TAG_FL, _FL_START, msg.round, list(msg.learners), encode_array(np.asarray(msg.weights, np.float32))])
    if isinstance(msg, FlDone):
        return _pack([TAG_FL, _FL_DONE, msg.round, list(msg.learners)])
    raise TypeError(f"not an FL message: {msg!r}")


def _learners(v: Any, what: str) -> tuple[int, ...]:
    ids = tuple(_int(x, f"{what}.learners") for x in _list(v, f"{what}.learners"))
    if len(set(ids)) != len(ids):
        raise MessageError(f"{what}.learners: repeated ids in {list(ids)}")
    return ids


def decode_fl(data: bytes) -> FlMessage:
    """Decode an FL payload. Weights must be a flat float32 vector; their size, finiteness and a
    positive count are the server's to check (`fedavg.validate_update`), so they reach it."""
    o = _unpack(data, TAG_FL)
    kind = o[1] if len(o) > 1 else None
    if kind == _FL_READY:
        _list(o, "fl ready", 5)
        return FlReady(_int(o[2], "fl ready.robot"), _int(o[3], "fl ready.round", 1), _int(o[4], "fl ready.n_samples"))
    if kind == _FL_UPDATE:
        if len(o) not in (7, 8):
            _list(o, "fl update", 7)
        n, loss = o[4], o[5]
        if not isinstance(n, int) or isinstance(n, bool):
            raise MessageError(f"fl update.n_samples: expected an integer, got {n!r}")
        if isinstance(loss, bool) or not isinstance(loss, (int, float)):
            raise MessageError(f"fl update.val_loss: expected a number, got {loss!r}")
        return FlUpdate(_int(o[2], "fl update.robot"), _int(o[3], "fl update.round", 1), n, float(loss),
                        decode_weights(o[6], "fl update.weights"),
                        _bytes(o[7], "fl update.sig") if len(o) == 8 else None)
    if kind == _FL_START:
        _list(o, "fl start", 5)
        return FlStart(_int(o[2], "fl start.round", 1), _learners(o[3], "fl start"),
                       decode_array(o[4], "fl start.weights", "<f4", (None,)))
    if kind == _FL_DONE:
        _list(o, "fl done", 4)
        return FlDone(_int(o[2], "fl done.round", 1), _learners(o[3], "fl done"))
    raise MessageError(f"fl: unknown kind {kind!r:.20}")
