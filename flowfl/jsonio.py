"""JSON as flowfl writes it: strict (RFC 8259), with NaN and the infinities as null.

Python's `json` writes `NaN`, `Infinity` and `-Infinity` by default, which no other JSON reader
accepts. Every JSON file and every `--json` output flowfl writes goes through `dumps` (or
`write`, its atomic file form): a non-finite float becomes null, numpy scalars and arrays become
numbers and lists, tuples become lists, and any other object (a `Path`, ...) its `str`. Readers
that want NaN back map null to NaN themselves (`flowfl.rundir.records` does for its numbers).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any


def plain(value: Any) -> Any:
    """`value` with every non-finite float as None, numpy values as Python ones, tuples as lists."""
    if isinstance(value, bool) or value is None or isinstance(value, int | str):
        return value
    if isinstance(value, float):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {k if isinstance(k, str) else str(k): plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [plain(v) for v in value]
    tolist = getattr(value, "tolist", None)  # numpy scalars and arrays, without importing numpy
    if callable(tolist) and type(value).__module__ == "numpy":
        return plain(tolist())
    return value


def dumps(value: Any, indent: int | None = 1) -> str:
    """Strict JSON text of `value` (`plain` first); objects JSON has no type for become their `str`."""
    return json.dumps(plain(value), indent=indent, allow_nan=False, default=str)


def write(path: str | os.PathLike[str], value: Any, indent: int | None = 1) -> None:
    """Write `dumps(value)` and a newline to `path` atomically (write aside, then rename)."""
    tmp = Path(f"{os.fspath(path)}.tmp")
    try:
        tmp.write_text(dumps(value, indent) + "\n", encoding="utf-8")
        os.replace(tmp, path)
    except OSError:  # a full disk: no half-written file left beside `path`
        tmp.unlink(missing_ok=True)
        raise
