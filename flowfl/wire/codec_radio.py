"""Radio payloads between robots: a Flow-FL board's messages and the connectivity beacon (`flowfl.wire.codec`).

A board's payloads all carry the tag `TAG_VS` (the robot hands every payload of that tag to its
learning tier), then a kind:

- "p" `Put`, "q" `Query`: [vs, kind, key, value, timestamp, writer(, sig)] (a stigmergy entry);
- "b" `Bundle`: [vs, "b", [[key, value, timestamp, writer(, sig)], ...]];
- "s" `SyncRequest`: [vs, "s"];
- "n" `NeighbourList`: [vs, "n", [robot ids, ascending]].
"""

from __future__ import annotations

from flowfl.errors import MessageError
from flowfl.wire.codec_base import _bytes, _int, _list, _pack, _unpack
from flowfl.wire.messages import BoardMessage, Bundle, NeighbourList, Put, Query, SyncRequest

# ---------------------------------------------------------------- Virtual stigmergy and its board

TAG_VS = "vs"
_PUT, _QUERY, _BUNDLE, _SYNC, _NEIGHBOURS = "p", "q", "b", "s", "n"

#: Most `Put`s one `Bundle` payload may carry.
MAX_BUNDLE = 4096
#: Most robots one `NeighbourList` may name.
MAX_NEIGHBOURS = 1 << 16


def encode_vs(msg: BoardMessage) -> bytes:
    """A board's message as one radio payload (a signed entry's signature as a 7th element)."""
    if isinstance(msg, Put):
        kind = _PUT
    elif isinstance(msg, Query):
        kind = _QUERY
    elif isinstance(msg, Bundle):
        return encode_bundle(msg.puts)
    elif isinstance(msg, SyncRequest):
        return _pack([TAG_VS, _SYNC])
    elif isinstance(msg, NeighbourList):
        return _pack([TAG_VS, _NEIGHBOURS, list(msg.neighbours)])
    else:
        raise TypeError(f"not a stigmergy message: {msg!r}")
    fields = [TAG_VS, kind, msg.key, msg.value, msg.timestamp, msg.writer]
    if msg.sig:  # unsigned entries keep the 6-element form, byte for byte
        fields.append(msg.sig)
    return _pack(fields)


def encode_bundle(puts) -> bytes:
    """Several Puts as one payload: [vs, "b", [[key, value, ts, writer(, sig)], ...]]."""
    items = []
    for m in puts:
        item = [m.key, m.value, m.timestamp, m.writer]
        if m.sig:
            item.append(m.sig)
        items.append(item)
    return _pack([TAG_VS, _BUNDLE, items])


def _decode_bundle(o: list) -> Bundle:
    _list(o, "vs bundle", 3)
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


def _decode_neighbours(o: list) -> NeighbourList:
    ids = _list(_list(o, "vs neighbours", 3)[2], "vs neighbours")
    if not 1 <= len(ids) <= MAX_NEIGHBOURS:
        raise MessageError(f"vs neighbours: expected 1 to {MAX_NEIGHBOURS} robots, got {len(ids)}")
    for x in ids:
        _int(x, "vs neighbours id")
    if any(a >= b for a, b in zip(ids, ids[1:], strict=False)):
        raise MessageError("vs neighbours: ids are not ascending without repeats")
    return NeighbourList(tuple(ids))


def _decode_entry(o: list) -> Put | Query:
    if len(o) not in (6, 7):
        raise MessageError(f"vs: expected a list of 6 or 7, got {o!r:.60}")
    kind, key, value = o[1], o[2], o[3]
    if not isinstance(key, str) or not key:
        raise MessageError("vs.key: expected a non-empty string")
    ts = _int(o[4], "vs.timestamp")
    writer = _int(o[5], "vs.writer")
    sig = b""
    if len(o) == 7:
        sig = _bytes(o[6], "vs.sig")
        if not sig:
            raise MessageError("vs.sig: a signature element is not empty")
    if kind == _PUT:
        if ts < 1:
            raise MessageError("vs.timestamp of a put must be >= 1")
        return Put(key, _bytes(value, "vs.value"), ts, writer, sig)
    if value is not None:
        _bytes(value, "vs.value")
    elif sig:
        raise MessageError("vs.sig: a query without an entry carries no signature")
    return Query(key, value, ts, writer, sig)


def decode_vs(data: bytes) -> BoardMessage:
    """Decode a board's payload (`encode_vs`); the replica validates an entry's key and value."""
    o = _unpack(data, TAG_VS)
    kind = o[1] if len(o) > 1 else None
    if not isinstance(kind, str):  # a list or map is unhashable: no comparison that hashes it
        raise MessageError(f"vs: unknown kind {kind!r:.20}")
    if kind == _PUT or kind == _QUERY:
        return _decode_entry(o)
    if kind == _BUNDLE:
        return _decode_bundle(o)
    if kind == _SYNC:
        _list(o, "vs sync request", 2)
        return SyncRequest()
    if kind == _NEIGHBOURS:
        return _decode_neighbours(o)
    raise MessageError(f"vs: unknown kind {kind!r:.20}")


# ---------------------------------------------------------------- Radio beacon (connectivity probe)

TAG_BEACON = "beacon"


def encode_beacon(robot: int, step: int) -> bytes:
    return _pack([TAG_BEACON, robot, step])


def decode_beacon(data: bytes) -> tuple[int, int]:
    o = _unpack(data, TAG_BEACON)
    _list(o, "beacon", 3)
    return _int(o[1], "beacon.robot"), _int(o[2], "beacon.step")
