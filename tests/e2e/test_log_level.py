"""`--log-level` on a real run: given after `flowfl up`, every process of the run (router, world,
template, each forked robot) logs at it; on the recorded run directory `flowfl rounds` takes it
before and after the subcommand, in any case. The launcher's live line, on a real 80-column
terminal (a pty), never reaches the last column."""

from __future__ import annotations

import fcntl
import os
import pty
import re
import struct
import subprocess
import termios
import threading

import pytest

from tests.helpers import ROOT, dump_logs, flowfl, free_port, write_config

CONFIG = """
[run]
name = "loglevel"
behavior = "avoidance"
robots = 6
steps = 1000
seed = 5

[learning]
mode = "flowfl"
quota = 8
q_f = 0.5
"""
COLUMNS = 80
#: The debug record every `flowfl` process writes first (flowfl/cli.py), and each robot's (agent/template.py).
STARTED = re.compile(r" DEBUG flowfl \S+, pid \d+: ")


def _up_on_a_pty(cfg, out, *args: str) -> tuple[int, str]:
    """Run `flowfl up` with its stdout and stderr on a pty of `COLUMNS` columns; its exit code and output."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, COLUMNS, 0, 0))
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    proc = subprocess.Popen(flowfl("up", str(cfg), "--out", str(out), "--listen", f"tcp/127.0.0.1:{free_port()}",
                                   *args), stdin=subprocess.DEVNULL, stdout=slave, stderr=slave, cwd=ROOT, env=env,
                            start_new_session=True)
    os.close(slave)
    chunks: list[bytes] = []

    def read() -> None:
        while True:
            try:
                data = os.read(master, 4096)
            except OSError:  # EIO: every writer closed the pty
                return
            if not data:
                return
            chunks.append(data)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        code = proc.wait(300)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, 9)
        proc.wait()
        pytest.fail(f"flowfl up did not finish\n{dump_logs(out)}")
    finally:
        reader.join(10)
        os.close(master)
    return code, b"".join(chunks).decode(errors="replace")


def test_log_level_reaches_every_process_and_rounds_takes_it_on_either_side(tmp_path):
    cfg = write_config(tmp_path / "run.toml", CONFIG)
    out = tmp_path / "run"
    code, text = _up_on_a_pty(cfg, out, "--log-level", "debug")
    assert code == 0, text + dump_logs(out)

    # The launcher and every process it started log at DEBUG.
    assert STARTED.search(text), text
    for name in ("router", "world", "template"):
        log = (out / "logs" / f"{name}.log").read_text()
        assert STARTED.search(log) and f"--log-level DEBUG {name} " in log, f"{name}.log:\n{log[:2000]}"
    for rid in range(6):
        log = (out / "logs" / f"robot-{rid}.log").read_text()
        assert f"robot-{rid} DEBUG robot {rid}: forked from the template" in log, log[:2000]

    # The live line: whole fields, never wider than the terminal less one column.
    lines = [seg.replace("\x1b[K", "") for seg in re.split(r"[\r\n]", text)]
    progress = [seg for seg in lines if seg.startswith("step ")]
    assert progress, text
    assert max(len(seg) for seg in progress) <= COLUMNS - 1, max(progress, key=len)
    assert all(re.search(r"ETA (\d\d:\d\d:\d\d|--:--:--)$", seg) for seg in progress), progress

    # `flowfl rounds` on the recorded run: the level before or after the subcommand, any case.
    plain = subprocess.run(flowfl("rounds", str(out)), capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert plain.returncode == 0 and " DEBUG " not in plain.stderr, plain.stderr
    assert plain.stdout.split()[:2] == ["round", "learners"], plain.stdout
    for args in (("--log-level", "debug", "rounds", str(out)), ("rounds", str(out), "--log-level", "DEBUG"),
                 ("--log-level", "error", "rounds", str(out), "--log-level", "Debug")):
        p = subprocess.run(flowfl(*args), capture_output=True, text=True, cwd=ROOT, timeout=120)
        assert p.returncode == 0 and "Traceback" not in p.stderr, (args, p.stderr)
        assert STARTED.search(p.stderr), (args, p.stderr)
        assert p.stdout == plain.stdout, args
