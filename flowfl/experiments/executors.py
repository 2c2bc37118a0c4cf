"""Where a sweep's steps run: processes on this machine, or tasks on a Dask distributed cluster.

A step is one `flowfl` command (`flowfl.experiments.plan.Step`). Both executors run it the same
way, as its own process whose output goes to the step's log file and whose progress goes to its
status file (`flowfl.experiments.status`); the runner (`flowfl.experiments.runner`) decides
what to start and reads the files. A step's result is its files in the cell's directory, so it
is the same bytes wherever it ran.

`LocalExecutor` starts the command as a child process. `DaskExecutor` submits `run_step` to a
cluster (`flowfl sweep --cluster tcp://HOST:8786`): a worker runs the same command with its own
Python, in the same directories, which must therefore be one shared path on every machine (NFS
or the like; checked before the first step). A worker that dies mid-step is replaced by the
scheduler, which runs the step again elsewhere (Dask's `allowed-failures`); a step that fails
by its own exit code is not retried (it would fail the same way) but reported, and the sweep
stays resumable. Either way a step's process dies with the process that started it (Linux
`PR_SET_PDEATHSIG`), so a killed worker leaves no orphan writing into a cell that runs again.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Protocol

from flowfl.errors import FlowflError
from flowfl.experiments import status

#: The Dask event, one per sweep, that tells its running steps to stop (Ctrl-C of the sweep).
CANCEL_EVENT = "flowfl-sweep-cancel-{}"
#: Seconds between a Dask step's looks at the cancel event.
CANCEL_POLL_S = 1.0
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        pass  # not Linux: the step may outlive a killed parent


def local_command(cmd: list[str]) -> list[str]:
    """`cmd` with this machine's Python when it is a `python -m flowfl.cli` command (a worker's
    interpreter lives where its machine installed it)."""
    if len(cmd) >= 3 and cmd[1:3] == ["-m", "flowfl.cli"]:
        return [sys.executable, *cmd[1:]]
    return list(cmd)


def start_step(cmd: list[str], logfile: str, status_file: str) -> subprocess.Popen:
    """Start one step's process: output to `logfile`, progress to `status_file`."""
    with open(logfile, "w") as f:
        return subprocess.Popen(local_command(cmd), stdout=f, stderr=subprocess.STDOUT,
                                env={**os.environ, status.STATUS_ENV: status_file},
                                preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)


def run_step(cmd: list[str], logfile: str, status_file: str, cancel: str | None = None) -> int:
    """Run one step to its end on this machine (a Dask task); its exit code.

    With `cancel` (the name of a Dask event), the step is killed when the event is set.
    """
    p = start_step(cmd, logfile, status_file)
    event = None
    if cancel is not None:
        from distributed import Event

        event = Event(cancel)
    try:
        while True:
            try:
                return p.wait(timeout=CANCEL_POLL_S)
            except subprocess.TimeoutExpired:
                if event is not None and event.is_set():
                    p.kill()
                    p.wait()
                    return -int(signal.SIGKILL)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


class Handle(Protocol):
    def poll(self) -> int | None:
        """The step's exit code once it ended, else None."""

    def kill(self) -> None:
        """Stop the step (the sweep was interrupted)."""

    @property
    def where(self) -> str:
        """Where it runs, for the log (a pid or a worker's address)."""


class Executor(Protocol):
    slots: int
    """How many steps it runs at once."""

    def start(self, key: str, cmd: list[str], logfile: Path, status_file: Path) -> Handle: ...

    def close(self) -> None: ...


class _Process:
    def __init__(self, p: subprocess.Popen) -> None:
        self.p = p

    def poll(self) -> int | None:
        return self.p.poll()

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
        self.p.wait()

    @property
    def where(self) -> str:
        return f"pid {self.p.pid}"


class LocalExecutor:
    """Steps as child processes of the sweep, `slots` at once."""

    def __init__(self, slots: int) -> None:
        if slots < 1:
            raise FlowflError(f"-j {slots}: expected at least 1 step at once")
        self.slots = slots

    def start(self, key: str, cmd: list[str], logfile: Path, status_file: Path) -> Handle:
        return _Process(start_step(cmd, str(logfile), str(status_file)))

    def close(self) -> None:
        pass


class _Task:
    def __init__(self, future, client) -> None:
        self.future = future
        self.client = client
        self.error = "(no output)"
        """Why the task failed without an exit code of its step (a lost worker or scheduler)."""

    def poll(self) -> int | None:
        if not self.future.done():
            return None
        try:
            return int(self.future.result())
        except Exception as exc:  # KilledWorker (workers kept dying on it), a lost scheduler, ...
            self.error = f"{type(exc).__name__}: {exc}"
            return -1

    def kill(self) -> None:
        self.future.cancel()

    @property
    def where(self) -> str:
        return f"Dask task {self.future.key}"


def default_jobs() -> int:
    """Steps at once by default on this machine: one per core (each step trains on one thread)."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


class DaskExecutor:
    """Steps as tasks of an existing Dask distributed cluster, as many at once as it has worker
    threads (or `slots`, if given).

    `address`: the scheduler's (tcp://HOST:8786). `shared`: directories every worker must see at
    the same path (the datasets and the sweep's cells); checked on each worker before the first step.
    """

    def __init__(self, address: str, shared: list[Path], slots: int | None = None, timeout_s: float = 30.0) -> None:
        try:
            from distributed import Client, Event
        except ImportError:
            raise FlowflError("--cluster needs Dask distributed: pip install -c constraints.txt -e '.[cluster]'") from None
        try:
            self.client = Client(address, timeout=timeout_s)
        except (OSError, TimeoutError) as exc:
            raise FlowflError(f"--cluster {address}: cannot reach the Dask scheduler ({exc}): start one with "
                              "`dask scheduler` and workers with `dask worker ADDRESS --nthreads 1`") from None
        self.address = address
        self.cancel = CANCEL_EVENT.format(f"{os.getpid()}-{time.time_ns()}")
        self._event = Event(self.cancel, client=self.client)
        try:
            self.client.wait_for_workers(1, timeout=timeout_s)
        except TimeoutError:
            pass
        threads = self.client.nthreads()
        if not threads:
            self.client.close()
            raise FlowflError(f"--cluster {address}: the scheduler has had no worker for {timeout_s:.0f} s: start some with "
                              f"`dask worker {address} --nthreads 1` on each machine")
        seen = self.client.run(_sees, [str(p) for p in shared])
        blind = {w: missing for w, missing in seen.items() if missing}
        if blind:
            self.client.close()
            worker, missing = next(iter(blind.items()))
            raise FlowflError(f"--cluster {address}: worker {worker} does not see {missing[0]} "
                              f"({len(blind)} of {len(seen)} workers blind): a sweep's datasets and cells must be "
                              "one shared path on every machine (NFS, or the same mount point)")
        self.slots = slots or sum(threads.values())

    def start(self, key: str, cmd: list[str], logfile: Path, status_file: Path) -> Handle:
        future = self.client.submit(run_step, cmd, str(logfile), str(status_file), self.cancel,
                                    key=f"flowfl-{key}-{time.time_ns()}", pure=False)
        return _Task(future, self.client)

    def close(self) -> None:
        try:
            self._event.set()  # steps still running (an interrupted sweep) kill their process
        finally:
            self.client.close()


def _sees(paths: list[str]) -> list[str]:
    """The `paths` a worker cannot see (run on each worker)."""
    return [p for p in paths if not os.path.isdir(p)]
