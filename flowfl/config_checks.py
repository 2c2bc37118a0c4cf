"""What one config field accepts, declared beside the field, and the loop that checks a section.

A field of a `flowfl.config` section carries its check in its metadata:

    steps: int = field(default=50_000, metadata=at_least(1))
    loss: float = field(default=0.0, metadata=within(0, 1, "expected a probability in [0, 1]"))
    mode: str = field(default="lockstep", metadata=one_of(CLOCK_MODES))

`refusal(section)` names the first field whose value its check refuses, and what it expected.
Rules between fields (a pose per robot, TLS needs auth) are small functions in `flowfl.config`.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

#: The metadata key of a field's check.
CHECK = "check"

_PLUGIN_PATH = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*")


def is_plugin_path(value: str) -> bool:
    """Whether `value` has the form of a plug-in's dotted path, `package.module:name`."""
    return isinstance(value, str) and bool(_PLUGIN_PATH.fullmatch(value))


class Check(Protocol):
    """What a field accepts: `refuses(value)` says whether it does not, `why` what it expected."""

    @property
    def why(self) -> str: ...

    def refuses(self, value: Any) -> bool: ...


@dataclass(frozen=True)
class Bound:
    """Numbers from `lo` up to `hi`, either end included or not."""

    lo: float
    """The lower limit."""
    hi: float | None = None
    """The upper limit; None: none, and then NaN passes like infinity (neither is below `lo`)."""
    lo_open: bool = False
    """`lo` itself is refused."""
    hi_open: bool = False
    """`hi` itself is refused."""
    expected: str = ""
    """What the error says was expected; empty: `expected >= lo` (`> lo` with lo_open)."""

    @property
    def why(self) -> str:
        return self.expected or f"expected {'>' if self.lo_open else '>='} {self.lo}"

    def refuses(self, value: float) -> bool:
        if self.hi is None:
            return value <= self.lo if self.lo_open else value < self.lo
        above = self.lo < value if self.lo_open else self.lo <= value
        below = value < self.hi if self.hi_open else value <= self.hi
        return not (above and below)


@dataclass(frozen=True)
class OneOf:
    """One of a few names, or with `plugins` a plug-in's `package.module:name` as well."""

    names: tuple[str, ...]
    """The names accepted."""
    plugins: bool = False
    """A plug-in's dotted path is accepted too."""

    @property
    def why(self) -> str:
        tail = " or a plug-in's package.module:name" if self.plugins else ""
        return f"expected one of {', '.join(self.names)}{tail}"

    def refuses(self, value: str) -> bool:
        return value not in self.names and not (self.plugins and is_plugin_path(value))


@dataclass(frozen=True)
class Must:
    """Any value that `test` accepts."""

    test: Callable[[Any], bool]
    """True for a value that is accepted."""
    why: str
    """What the error says was expected."""

    def refuses(self, value: Any) -> bool:
        return not self.test(value)


def at_least(lo: float, expected: str = "") -> Mapping[str, Check]:
    """The metadata of a number field that accepts `lo` and above."""
    return {CHECK: Bound(lo, expected=expected)}


def above(lo: float, expected: str = "") -> Mapping[str, Check]:
    """The metadata of a number field that accepts what is above `lo`."""
    return {CHECK: Bound(lo, lo_open=True, expected=expected)}


def within(lo: float, hi: float, expected: str, *, lo_open: bool = False,
           hi_open: bool = False) -> Mapping[str, Check]:
    """The metadata of a number field that accepts `lo` to `hi` (an open end excluded)."""
    return {CHECK: Bound(lo, hi, lo_open, hi_open, expected)}


def one_of(names: Iterable[str], *, plugins: bool = False) -> Mapping[str, Check]:
    """The metadata of a string field that accepts `names` (and plug-in paths, with `plugins`)."""
    return {CHECK: OneOf(tuple(names), plugins)}


def must(test: Callable[[Any], bool], expected: str) -> Mapping[str, Check]:
    """The metadata of a field that accepts the values `test` is true for."""
    return {CHECK: Must(test, expected)}


def refusal(section: Any) -> tuple[str, str] | None:
    """(field, what it expected) of the first field of dataclass `section` whose check refuses its value."""
    for f in dataclasses.fields(section):
        check: Check | None = f.metadata.get(CHECK)
        if check is not None and check.refuses(getattr(section, f.name)):
            return f.name, check.why
    return None
