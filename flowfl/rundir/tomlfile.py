"""`run.toml`: the resolved configuration of a run, written by a small TOML writer and read by tomllib."""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping
from typing import Any

import numpy as np

from flowfl.errors import RunDirError
from flowfl.rundir.base import PathArg, whole_file

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")
_ESCAPES = {
    '"': '\\"',
    "\\": "\\\\",
    "\b": "\\b",
    "\t": "\\t",
    "\n": "\\n",
    "\f": "\\f",
    "\r": "\\r",
}


def _key(k: object) -> str:
    if not isinstance(k, str):
        raise TypeError(f"TOML keys must be strings, got {k!r}")
    return k if _BARE_KEY.match(k) else _string(k)


def _string(s: str) -> str:
    out = []
    for ch in s:
        if ch in _ESCAPES:
            out.append(_ESCAPES[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _value(v: Any, where: str) -> str:
    if isinstance(v, bool | np.bool_):
        return "true" if v else "false"
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        f = float(v)
        if math.isnan(f):
            return "nan"
        if math.isinf(f):
            return "inf" if f > 0 else "-inf"
        return repr(f)
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x, f"{where}[{i}]") for i, x in enumerate(v)) + "]"
    raise TypeError(f"{where}: cannot write {type(v).__name__} to TOML")


def _table(lines: list[str], mapping: Mapping[str, Any], prefix: str) -> None:
    subtables = []
    for k, v in mapping.items():
        if isinstance(v, Mapping):
            subtables.append((k, v))
        else:
            lines.append(f"{_key(k)} = {_value(v, prefix + _key(k))}")
    for k, v in subtables:
        name = prefix + _key(k)
        lines.append("")
        lines.append(f"[{name}]")
        _table(lines, v, name + ".")


def dumps_toml(mapping: Mapping[str, Any]) -> str:
    """Return `mapping` (nested dicts of str, int, float, bool and lists of them) as TOML."""
    lines: list[str] = []
    _table(lines, mapping, "")
    return "\n".join(lines).lstrip("\n") + "\n"


def write_run_toml(path: PathArg, mapping: Mapping[str, Any]) -> None:
    """Write the resolved configuration to `path`, atomically (write aside, then rename)."""
    text = dumps_toml(mapping)
    with whole_file(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def read_run_toml(path: PathArg) -> dict[str, Any]:
    """Read a `run.toml` back."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise RunDirError(f"not valid TOML: {exc}", path) from None
