"""Compressed weights on the wire: `[learning] compress = "none" | "float16" | "int8"`.

A learner's shared weights (a Flow-FL update entry, an FL update) travel in one of three forms,
which the receiver tells apart by their first field:

- none: `[dtype "<f4", [n], raw]`, the float32 vector as `codec.encode_array` writes it (what
  every entry held before; the bytes of an uncompressed run are unchanged);
- float16: `["f16", ["<f2", [n], raw]]`, half precision (2 bytes a weight);
- int8: `["i8", block, ["<f4", [m], scales], ["|i1", [n], raw]]`, symmetric 8-bit codes, one
  float32 scale per `block` consecutive weights (m = ceil(n / block)): weight i is
  code[i] * scales[i // block], scale = max |w| of the block / 127 (1 byte a weight plus
  4 / block). A scale per block rather than per tensor: the wire needs no model's layout,
  and a block's largest weight bounds its error more tightly than a tensor's would.

Every replica decodes the same bytes with the same float32 operations, so all of them, and the
writer itself (which aggregates its own entry as the others do), hold the same weights bit for
bit. A malformed form (unknown tag, sizes that do not fit, a non-finite or negative scale, a
float16 that is infinite) is a `MessageError`, refused like any other malformed entry.

The numbers are here; the framing is `flowfl.wire.codec.encode_weights` / `decode_weights`.
"""

from __future__ import annotations

import numpy as np

SCHEMES = ("none", "float16", "int8")
#: Weights per int8 scale.
INT8_BLOCK = 256


def quantize_int8(w: np.ndarray, block: int = INT8_BLOCK) -> tuple[np.ndarray, np.ndarray]:
    """(float32 scales, one per block; int8 codes, one per weight) of the flat weights `w`."""
    w = np.ascontiguousarray(w, dtype=np.float32).reshape(-1)
    n = w.size
    m = -(-n // block)
    padded = np.zeros(m * block, np.float32)
    padded[:n] = w
    blocks = padded.reshape(m, block)
    scales = (np.abs(blocks).max(axis=1) / np.float32(127.0)).astype(np.float32)
    safe = np.where(scales > 0, scales, np.float32(1.0)).astype(np.float32)
    codes = np.rint(blocks / safe[:, None]).clip(-127, 127).astype(np.int8).reshape(-1)[:n]
    return scales, codes


def dequantize_int8(scales: np.ndarray, codes: np.ndarray, block: int) -> np.ndarray:
    """The float32 weights of int8 `codes` and their blocks' `scales` (checked by the caller)."""
    return (codes.astype(np.float32) * np.repeat(scales, block)[:codes.size]).astype(np.float32)


def wire_bytes(n: int, scheme: str, block: int = INT8_BLOCK) -> int:
    """Bytes of the weights of an n-weight vector under `scheme` (the raw arrays, no framing)."""
    return {"none": 4 * n, "float16": 2 * n, "int8": n + 4 * -(-n // block)}[scheme]
