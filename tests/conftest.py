"""Shared helpers for the end-to-end tests (real `flowfl` processes on loopback), and the check
that no test leaves a process behind.

Leak check: every process a test starts inherits FLOWFL_TEST_SESSION=<pytest's pid>, set here
before any test runs. After each test (and its function fixtures), any process of the session
that was not there before the test is given `LEAK_GRACE_S` to end; what is still running then
is reported by command line, killed, and the test errors at teardown. At the end of the session
the same holds for everything (processes of module or session fixtures). A process is the
session's if /proc/PID/environ (the environment it was started with) carries the session's
marker or it descends from pytest; the other processes of the machine (the long experiment
jobs run `flowfl.cli replay/sweep/up` too) carry neither and are never touched.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: Environment variable marking the processes of a test session: the pid of its pytest.
SESSION_VAR = "FLOWFL_TEST_SESSION"
ME = os.getpid()
SESSION = str(ME)
os.environ[SESSION_VAR] = SESSION  # before any test: every child, grandchild, daemon inherits it
# A suite started in the background of a non-interactive shell (`cmd &`) inherits SIGINT
# ignored, and so would every process it starts: the tests that stop a process with Ctrl-C
# (SIGINT) would find it ignored. Restore the default, which children inherit.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
#: How long a test's processes may take to end after it (children with --exit-with poll each 1 s).
LEAK_GRACE_S = float(os.environ.get("FLOWFL_LEAK_GRACE_S", "10"))


# --------------------------------------------------------------- processes left behind


@dataclass(frozen=True)
class Proc:
    """One process, as /proc shows it."""

    pid: int
    ppid: int
    start: int
    """Start time (clock ticks since boot): (pid, start) names a process even across pid reuse."""
    state: str
    session: str | None
    """Its FLOWFL_TEST_SESSION (None: unset, or its environment is not ours to read)."""
    cmdline: str

    @property
    def key(self) -> tuple[int, int]:
        return (self.pid, self.start)


def session_processes(procs: Iterable[Proc], session: str, me: int) -> list[Proc]:
    """The live processes of test session `session` run by pytest `me`, by pid (pytest excluded).

    A process belongs to it if it carries the session's marker (it was started, at any depth, by
    the session: even a daemon reparented to init) or descends from `me` (a child started with
    an environment of its own). Zombies are over: not counted.
    """
    procs = list(procs)
    by_pid = {p.pid: p for p in procs}

    def descends(p: Proc) -> bool:
        seen: set[int] = set()
        while p.ppid > 0 and p.ppid not in seen:
            if p.ppid == me:
                return True
            seen.add(p.ppid)
            parent = by_pid.get(p.ppid)
            if parent is None:
                return False
            p = parent
        return False

    return sorted((p for p in procs if p.pid != me and p.state != "Z" and (p.session == session or descends(p))),
                  key=lambda p: p.pid)


def read_proc(pid: int) -> Proc | None:
    """Process `pid` from /proc (None if it is gone)."""
    base = Path("/proc") / str(pid)
    try:
        stat = (base / "stat").read_text()
        cmd = (base / "cmdline").read_bytes()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()  # after "pid (comm)": state ppid ... starttime is field 22
    session = None
    try:
        for entry in (base / "environ").read_bytes().split(b"\0"):
            if entry.startswith(SESSION_VAR.encode() + b"="):
                session = entry.split(b"=", 1)[1].decode(errors="replace")
    except OSError:
        pass
    return Proc(pid, int(fields[1]), int(fields[19]), fields[0], session,
                cmd.replace(b"\0", b" ").decode(errors="replace").strip())


def read_procs() -> list[Proc]:
    """Every process of the machine /proc lets us see."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            p = read_proc(int(entry))
            if p is not None:
                out.append(p)
    return out


def left_behind(before: set[tuple[int, int]], grace: float = LEAK_GRACE_S) -> list[Proc]:
    """The session's processes not in `before` still running after up to `grace` seconds."""
    t_end = time.monotonic() + grace
    while True:
        new = [p for p in session_processes(read_procs(), SESSION, ME) if p.key not in before]
        if not new or time.monotonic() >= t_end:
            return new
        time.sleep(0.1)


def kill_all(procs: Iterable[Proc]) -> None:
    """SIGKILL each of `procs` that is still the same process."""
    for p in procs:
        now = read_proc(p.pid)
        if now is not None and now.start == p.start:
            try:
                os.kill(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def describe(procs: Iterable[Proc]) -> str:
    return "\n".join(f"  pid {p.pid} (parent {p.ppid}): {p.cmdline[:300] or '?'}" for p in procs)


@pytest.fixture(autouse=True)
def no_process_left_behind(request):
    """Fail the test (at teardown) if a process it started outlives it and its fixtures."""
    before = {p.key for p in session_processes(read_procs(), SESSION, ME)}
    yield
    left = left_behind(before)
    if left:
        kill_all(left)
        pytest.fail(f"{request.node.nodeid} left {len(left)} process(es) running (killed now):\n"
                    f"{describe(left)}", pytrace=False)


def pytest_sessionfinish(session, exitstatus):
    """At the end: any process of the session still running is reported, killed, and fails the run."""
    left = left_behind(set())
    if not left:
        return
    kill_all(left)
    tr = session.config.pluginmanager.get_plugin("terminalreporter")
    text = f"the test session left {len(left)} process(es) running (killed now):\n{describe(left)}"
    if tr is not None:
        tr.write_sep("=", "processes left behind", red=True)
        tr.write_line(text)
    else:
        sys.stderr.write(text + "\n")
    if session.exitstatus == pytest.ExitCode.OK:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def flowfl(*args: str) -> list[str]:
    return [sys.executable, "-m", "flowfl.cli", *args]


def open_bus(endpoint: str, run_dir: Path | None = None, role: str = "observer", timeout: float = 30.0):
    """A ZenohBus on a `flowfl up` router, retried until it is up; with `role`'s credentials when the
    run has them (RUN_DIR/credentials/ROLE.json, written before the router starts)."""
    from flowfl.errors import TransportError
    from flowfl.procs.credentials import credentials_file, load_credentials
    from flowfl.wire.transport import ZenohBus

    t_end = time.monotonic() + timeout
    while True:
        path = credentials_file(run_dir, role) if run_dir is not None else None
        creds = load_credentials(path) if path is not None and path.exists() else None
        try:
            return ZenohBus(connect=endpoint, credentials=creds, connect_timeout_ms=1000)
        except TransportError:
            if time.monotonic() > t_end:
                raise
            time.sleep(0.2)


def write_config(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def dump_logs(run_dir: Path) -> str:
    out = []
    for f in sorted((run_dir / "logs").glob("*.log")) if (run_dir / "logs").exists() else []:
        out.append(f"==== {f.name}\n" + "\n".join(f.read_text(errors="replace").splitlines()[-30:]))
    return "\n".join(out)


@dataclass
class Run:
    """A `flowfl up` started in its own process group."""

    proc: subprocess.Popen
    out: Path
    endpoint: str

    def wait(self, timeout: float = 240) -> int:
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            pytest.fail(f"flowfl up did not finish within {timeout} s\n{self.output()}\n{dump_logs(self.out)}")
        return self.proc.returncode

    def kill(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait()
        # The launcher's children live in their own sessions: kill them too.
        info = self.processes()
        names = ("router", "world", "template", "server", "viewer-feed", "viewer")
        for pid in [v for k, v in info.items() if k in names] + list(info.get("robots", {}).values()):
            try:
                os.kill(int(pid), signal.SIGKILL)
            except (ProcessLookupError, TypeError, ValueError):
                pass

    def output(self) -> str:
        return (self.out / "launcher.out").read_text(errors="replace") if (self.out / "launcher.out").exists() else ""

    def processes(self, timeout: float = 0) -> dict:
        path = self.out / "processes.json"
        t_end = time.monotonic() + timeout
        while True:
            if path.exists():
                try:
                    return json.loads(path.read_text())
                except json.JSONDecodeError:
                    pass
            if time.monotonic() >= t_end:
                return {}
            time.sleep(0.1)

    def check(self, timeout: float = 240) -> None:
        code = self.wait(timeout)
        assert code == 0, f"flowfl up exited {code}\n{self.output()}\n{dump_logs(self.out)}"


def start_run(config: Path, out: Path, *args: str) -> Run:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    out.mkdir(parents=True, exist_ok=True)
    logf = open(out / "launcher.out", "wb")  # noqa: SIM115 - lives as long as the run
    proc = subprocess.Popen(
        flowfl("up", str(config), "--out", str(out), "--listen", endpoint, "--no-progress", *args),
        stdout=logf, stderr=subprocess.STDOUT, start_new_session=True, cwd=ROOT,
    )
    return Run(proc, out, endpoint)


@pytest.fixture
def run_factory(tmp_path):
    runs: list[Run] = []

    def make(config_text: str, name: str = "run", *args: str) -> Run:
        cfg = write_config(tmp_path / f"{name}.toml", config_text)
        r = start_run(cfg, tmp_path / name, *args)
        runs.append(r)
        return r

    yield make
    for r in runs:
        if r.proc.poll() is None:
            r.kill()
