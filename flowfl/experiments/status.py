"""How far a sweep step is: the `flowfl` command that runs it tells the sweep that waits for it.

The sweep's runner (`flowfl.experiments.runner`) starts each step with `STATUS_ENV` set to a
file of its own (SWEEP_DIR/logs/<step>.status.json). A command that knows its progress
publishes it there (`Publisher`): `flowfl replay` and `flowfl up` their step, total and
completed rounds, `flowfl centralized` its epoch and losses; at most once a second, atomically, and once more at
the end. The runner reads the file while it waits (`read`) and draws the step's line from it
(`flowfl.experiments.runner.step_line`: a replay's with `replay.Progress.format`, so a cell in
the sweep shows what `flowfl replay` shows when run alone). Without `STATUS_ENV` (a command run
by hand) a publisher does nothing.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from flowfl import jsonio

#: The environment variable naming the status file of the step a command runs as.
STATUS_ENV = "FLOWFL_STATUS_FILE"
#: Wall seconds between two publications of a running command.
EVERY_S = 1.0


@dataclass(frozen=True)
class Status:
    """A command's progress: `done` of `total` units (steps, epochs) after `elapsed_s` wall seconds."""

    kind: str
    """The command: "replay", "run" (`flowfl up`) or "centralized"."""
    done: int
    total: int
    elapsed_s: float
    rounds: int | None = None
    """replay: learning rounds complete everywhere so far."""
    train_loss: float | None = None
    """centralized: the last epoch's training and validation loss."""
    val_loss: float | None = None
    final: bool = False
    """The command has published its last status (it is done or stopping)."""


class Publisher:
    """Writes a command's `Status` to the file `STATUS_ENV` names (nothing without it)."""

    def __init__(self, kind: str, path: Path | None, clock: Callable[[], float] = time.monotonic) -> None:
        self.kind = kind
        self.path = path
        self.clock = clock
        self.t0 = clock()
        self._next = self.t0 + EVERY_S  # the first second's speed and ETA are the start-up's
        self._last: Status | None = None

    @classmethod
    def from_env(cls, kind: str) -> Publisher:
        path = os.environ.get(STATUS_ENV)
        return cls(kind, Path(path) if path else None)

    def publish(self, done: int, total: int, *, elapsed_s: float | None = None, final: bool = False,
                **extra: Any) -> None:
        """Publish the progress if a second has passed since the last time (always when `final`)."""
        if self.path is None:
            return
        now = self.clock()
        self._last = Status(self.kind, int(done), int(total), now - self.t0 if elapsed_s is None else elapsed_s,
                            final=final, **extra)
        if not final and now < self._next:
            return
        self._next = now + EVERY_S
        try:
            jsonio.write(self.path, asdict(self._last), indent=None)
        except OSError:  # the sweep's log directory went away: progress is not worth failing for
            self.path = None

    def close(self) -> None:
        """Publish the last status seen as final."""
        if self._last is not None and not self._last.final:
            last = asdict(self._last)
            for name in ("kind", "final"):
                del last[name]
            self.publish(final=True, **last)


def quiet_s(files: list[Path], started: float, now: float | None = None) -> float:
    """Wall seconds since a step last showed a sign of life: the newest change of its `files`
    (its log and status file), or its start (`started`, a `time.time()`) if none changed since.

    A step that writes neither for long is hung (a process blocked on a dead peer, a deadlock),
    not slow: a replay or a run writes its status every second, a centralized training at every
    epoch (a minute or two on a K = 60 dataset), and a command that tells no progress
    (`flowfl evaluate`) ends in minutes.
    """
    last = started
    for f in files:
        try:
            last = max(last, f.stat().st_mtime)
        except OSError:
            pass
    return (time.time() if now is None else now) - last


def read(path: Path) -> Status | None:
    """The status in `path`, or None if there is none (yet) or it is not one."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return Status(**data)
    except (OSError, ValueError, TypeError):
        return None
