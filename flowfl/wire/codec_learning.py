"""A learner's results on the wire: the update a stigmergy entry holds and the FL link's messages (`flowfl.wire.codec`).

- `encode_update` / `decode_update`: a `weights/{r}/{w}` entry's value, [upd, n_samples, val_loss,
  weights in the form of `encode_weights`];
- `encode_fl` / `decode_fl`: the payloads between the robots and the FL server (mode fl),
  `FlReady`, `FlUpdate` up, `FlStart`, `FlDone` down, [fl, kind, ...].

Values are the update check's (`flowfl.learning.update_check`): a decoder only makes sure the
fields have their types, so that a bad update reaches the check and is counted there.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from flowfl.errors import MessageError
from flowfl.wire.codec_base import (
    _bytes,
    _int,
    _list,
    _pack,
    _unpack,
    decode_array,
    decode_weights,
    encode_array,
    encode_weights,
)
from flowfl.wire.messages import FlDone, FlReady, FlStart, FlUpdate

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
    positive count are the server's to check (`update_check.check_update`), so they reach it."""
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
