"""The flowfl exception tree: one domain error per way a run can fail from outside the code.

    FlowflError                 base of every error flowfl raises on purpose
     ├── ConfigError            bad configuration; the message names the file and the field
     ├── MessageError           a wire message that cannot be decoded or is invalid
     ├── TransportError         the network failed (router unreachable, session closed, ...)
     └── RunDirError            a malformed run-directory file; the message names file and line

Every error takes one message string, so `str(exc)` is the whole story for a log line.
Programming errors (a wrong argument type, a broken invariant) stay `TypeError`, `ValueError`.

`ExitCode` is what every flowfl process and command returns to its shell.
"""

from __future__ import annotations

from enum import IntEnum
from os import PathLike


class ExitCode(IntEnum):
    """How a flowfl process or command ended, as its exit status."""

    OK = 0
    """It did what was asked (a run that ended, a command that finished)."""
    FAILED = 1
    """It ran but failed: the world failed, a sweep step failed, no model to vote, a benchmark run failed."""
    BAD_INPUT = 2
    """It could not start: bad config or arguments, a missing or refused file, no router or no world."""
    ROUTER_LOST = 3
    """Its Zenoh router was unreachable for `[clock] router_lost_s`."""
    WORLD_LOST = 4
    """A robot's world went away before the run's end."""
    INTERRUPTED = 130
    """Ctrl-C (SIGINT), as shells report it (128 + 2)."""


class FlowflError(Exception):
    """Base of every error flowfl raises on purpose."""


class ConfigError(FlowflError):
    """A configuration file or override is invalid; the message names the file and the field."""


class MessageError(FlowflError):
    """A wire message cannot be decoded or does not describe a valid message."""


class TransportError(FlowflError):
    """The transport cannot do its job (router unreachable, session closed, ...)."""


class RunDirError(FlowflError):
    """A run-directory file is malformed; the message names the file and, if known, the line."""

    def __init__(
        self, message: str, path: str | PathLike[str] | None = None, line: int | None = None
    ) -> None:
        self.path = None if path is None else str(path)
        self.line = line
        where = "" if self.path is None else self.path if line is None else f"{self.path}:{line}"
        super().__init__(f"{where}: {message}" if where else message)


class WriteError(RunDirError):
    """A run-directory file could not be written (a full disk, a read-only directory); the message
    names the file and says what to do. Unlike a malformed file, nothing is wrong with the data."""
