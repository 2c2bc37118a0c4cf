"""Overrides of a config file's fields (`flowfl up --set section.field=value`, `--steps N`), and
where each value came from.

An error about an overridden field names the override, not the file: a typo in
`--set run.robts=3` is reported as `--set run.robts=3: [run] robts: unknown field`.
"""

from __future__ import annotations

import tomllib
from collections.abc import Iterable, Mapping
from typing import Any

from flowfl.errors import ConfigError

Override = str | tuple[str, str]
"""`section.field=value`, or (origin, `section.field=value`) to name the origin in errors
(default `--set section.field=value`; the CLI's `--steps 5` passes ("--steps 5", "run.steps=5"))."""

Where = tuple[str, str | None]
"""(section, field), or (section, None) for a whole section."""


class Origins:
    """Where each field's value came from: the file, or the override that set it."""

    def __init__(self, source: str, fields: Mapping[Where, str] | None = None) -> None:
        self.source = source
        self.fields = dict(fields or {})
        """(section, field) -> origin of the value; (section, None) -> origin of a whole section."""

    def __call__(self, section: str, name: str | None = None) -> str:
        return self.fields.get((section, name), self.source)


def apply_override(data: dict[str, Any], override: str, source: str = "<override>") -> tuple[str, str]:
    """Apply one `section.field=value` override (value parsed as TOML, else a string).

    Returns (section, field). `source` names the override in errors (e.g. `--set run.x=1`).
    """
    key, sep, raw = override.partition("=")
    sec, dot, name = key.strip().partition(".")
    if not sep or not dot or not sec or not name:
        raise ConfigError(f"{source}: expected section.field=value")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    data.setdefault(sec, {})
    if not isinstance(data[sec], dict):
        raise ConfigError(f"{source}: [{sec}] is not a table in the config file")
    data[sec][name] = value
    return sec, name


def apply_overrides(data: dict[str, Any], overrides: Iterable[Override]) -> dict[Where, str]:
    """Apply `overrides` in order; return the origin of each value they set (for `Origins`)."""
    in_file = set(data)
    origins: dict[Where, str] = {}
    for ov in overrides:
        label, ov = ov if isinstance(ov, tuple) else (f"--set {ov}", ov)
        sec, name = apply_override(data, ov, label)
        origins[(sec, name)] = label
        if sec not in in_file:  # a section only overrides brought in (e.g. a misspelt one)
            origins.setdefault((sec, None), label)
    return origins
