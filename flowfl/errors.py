"""The flowfl exception tree: one domain error per way a run can fail from outside the code.

    FlowflError                 base of every error flowfl raises on purpose
     ├── ConfigError            bad configuration; the message names the file and the field
     ├── MessageError           a wire message that cannot be decoded or is invalid
     ├── TransportError         the network failed (router unreachable, session closed, ...)
     └── RunDirError            a malformed run-directory file; the message names file and line

Every error takes one message string, so `str(exc)` is the whole story for a log line.
Programming errors (a wrong argument type, a broken invariant) stay `TypeError`, `ValueError`.
"""

from __future__ import annotations

from os import PathLike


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
