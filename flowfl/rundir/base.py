"""What the run directory's file families share: the path argument type, the buffered text writer
and the whole-file writer (`whole_file`).

The text files (`dat`: trajectories.dat, comm_graph.dat, poses.dat; `csvfile`: rounds.csv) are
written through `TextWriter`, each with a 1 MiB buffer.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import TracebackType
from typing import IO, Self

import numpy as np

from flowfl.errors import RunDirError, WriteError

_BUFFER = 1 << 20

PathArg = str | os.PathLike[str]


class TextWriter:
    """A buffered text file opened for writing, usable as a context manager (`binary`: bytes)."""

    def __init__(self, path: PathArg, binary: bool = False) -> None:
        self.path = Path(path)
        self._file: IO = (open(self.path, "wb", buffering=_BUFFER) if binary
                          else open(self.path, "w", buffering=_BUFFER, encoding="ascii"))

    @contextmanager
    def _writing(self) -> Iterator[None]:
        """An OSError inside (a full disk) becomes a WriteError naming this file."""
        try:
            yield
        except OSError as exc:
            raise cannot_write(self.path, exc, "the file holds what was written before") from exc

    def _put(self, data: str | bytes) -> None:
        """Append `data` (a full buffer goes to the operating system here)."""
        with self._writing():
            self._file.write(data)

    def flush(self) -> None:
        """Push buffered rows to the operating system."""
        with self._writing():
            self._file.flush()

    def close(self) -> None:
        """Flush and close the file (idempotent; the file is closed even when the flush fails)."""
        with self._writing():
            self._file.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def cannot_write(path: PathArg, exc: OSError, kept: str) -> WriteError:
    """The WriteError of `path` that `exc` (ENOSPC, EFBIG, EROFS, ...) could not write; `kept`
    says what the file holds now."""
    return WriteError(f"cannot write: {exc.strerror or exc}; is its disk full? Free space and run again ({kept})", path)


@contextmanager
def whole_file(path: PathArg) -> Iterator[Path]:
    """Write `path` whole or not at all: yields a temporary path beside it to write, which then
    replaces `path`. On an OSError (a full disk) the temporary file is removed, `path` keeps what
    it held, and a WriteError names `path`."""
    tmp = Path(f"{os.fspath(path)}.tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as exc:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise cannot_write(path, exc, "it was not written; what it held before stands") from exc


def read_binary_header(path: Path, fmt: str, what: str) -> tuple[dict, int]:
    """The JSON header line of a binary run-directory file of format `fmt`, and its length in bytes.

    `what` names the file in the errors (e.g. "a context.bin"); a `RunDirError` names `path` when
    there is no header line, it is not JSON, or it is not of format `fmt`.
    """
    with open(path, "rb") as f:
        line = f.readline(1 << 16)
    if not line.endswith(b"\n"):
        raise RunDirError(f"{path}: no header line: not {what} (write it again with this version)")
    try:
        head = json.loads(line)
    except ValueError:
        raise RunDirError(f"{path}: the header line is not JSON") from None
    if not isinstance(head, dict) or head.get("format") != fmt:
        raise RunDirError(f"{path}: not a {fmt} file")
    return head, len(line)


def read_binary_records(path: Path, head: dict, offset: int, expected: dict, fields: tuple[str, ...],
                        record) -> np.ndarray:
    """The fixed-size records after a binary file's header, read-only, once the header's `fields`
    are checked against `expected` (RunDirError naming the field); a last record cut short (the
    writer was killed mid-write) is left out with a warning."""
    for name in fields:
        if head.get(name) != expected[name]:
            raise RunDirError(f"{path}: header field {name!r} is {head.get(name)!r}, this version reads "
                              f"{expected[name]!r}: record the run again with this version")
    raw = np.fromfile(path, dtype=np.uint8, offset=offset)
    whole, extra = divmod(raw.size, record.itemsize)
    if extra:
        warnings.warn(f"{path}: the last record is cut short ({extra} of {record.itemsize} bytes): left out",
                      stacklevel=3)
    recs = raw[: whole * record.itemsize].view(record)
    recs.flags.writeable = False
    return recs
