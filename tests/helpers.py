"""Helpers for the tests that start real `flowfl` processes on loopback."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from flowfl.wire.transport import free_port  # noqa: F401 - the tests' one port picker

ROOT = Path(__file__).resolve().parents[1]


def flowfl(*args: str) -> list[str]:
    return [sys.executable, "-m", "flowfl.cli", *args]


def open_bus(endpoint: str, run_dir: Path | None = None, role: str = "observer", timeout: float = 30.0):
    """A ZenohBus on a `flowfl up` router, retried until it is up; with `role`'s credentials when the
    run has them (RUN_DIR/credentials/ROLE.json, written before the router starts)."""
    from flowfl.errors import TransportError
    from flowfl.procs.credentials import credentials_file
    from flowfl.wire.access import load_credentials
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


def small_learning_config(name: str, *learning: str) -> str:
    """The e2e tests' short learning run: 6 robots of avoidance, 2,500 steps, seed 11, Flow-FL
    with quota 8 and q_F 0.5; `learning`: more `[learning]` lines (e.g. 'sign_entries = true')."""
    lines = "".join(f"{line}\n" for line in learning)
    return f"""
[run]
name = "{name}"
behavior = "avoidance"
robots = 6
steps = 2500
seed = 11

[learning]
mode = "flowfl"
quota = 8
q_f = 0.5
{lines}"""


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


def finished_run(config: Path, out: Path, *args: str, timeout: float = 300) -> Run:
    """`start_run` and wait for it to finish (`Run.check`); killed if it is still running after."""
    run = start_run(config, out, *args)
    try:
        run.check(timeout)
    finally:
        if run.proc.poll() is None:
            run.kill()
    return run




def replay_into(run_dir: Path, out: Path, *sets: str, real: bool = False) -> Path:
    """`flowfl replay RUN_DIR --out OUT [--set SECTION.FIELD=VALUE ...]`; OUT.

    In this process through `flowfl.cli.main` (what the console script calls: the same parsing and
    handler, without a new interpreter importing torch again), or with `real` as a command of its own.
    """
    args = ["replay", str(run_dir), "--out", str(out), "--no-progress", *[a for s in sets for a in ("--set", s)]]
    if real:
        p = subprocess.run(flowfl(*args), capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert p.returncode == 0, p.stderr
    else:
        from flowfl import cli

        assert cli.main(args) == 0, f"flowfl {' '.join(args)} failed"
    return out


def model_of(run_dir: Path):
    """The run's (or replay's) final_model.npz."""
    from flowfl import rundir

    return rundir.read_model(run_dir / rundir.FINAL_MODEL)
