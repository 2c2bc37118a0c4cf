"""The codec's ground floor: msgpack framing, field checks, arrays and weights (`flowfl.wire.codec`).

Every message is a msgpack array whose first element is a type tag (`_unpack` checks it), so a
message sent on the wrong key is recognised as such. Arrays travel as raw bytes + dtype + shape.
Every decoder built on these helpers raises `MessageError` (and only that) for anything it cannot
turn into a valid message. The helpers whose names start with "_" are private to the codec's
modules (`codec`, `codec_radio`, `codec_learning`); importers use `flowfl.wire.codec`.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

from flowfl.errors import MessageError
from flowfl.wire import compress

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
