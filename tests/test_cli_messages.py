"""What a user sees when a command goes wrong: one line naming what is at fault, an exit code,
never a traceback nor internals (issue 10). Every check runs the real command in a subprocess
(`python -m flowfl.cli ...` of this venv), because the point is its output and exit code."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from flowfl.wire.transport import zenoh_cause

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "compose" / "smoke.toml"


def cli(*args: str | Path, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flowfl.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, timeout=timeout)


def one_line(p: subprocess.CompletedProcess, stream: str = "stderr") -> str:
    """The only non-empty line of the process's `stream`; fails on a traceback or more lines."""
    text = getattr(p, stream)
    assert "Traceback" not in p.stdout + p.stderr, p.stdout + p.stderr
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1, f"expected one line on {stream}, got:\n{text}"
    return lines[0]


# ------------------------------------------------------------------------------- flowfl --help


def test_help_hides_the_internal_subcommands_that_still_work():
    """viewer-feed and template are started by the launcher: --help must not list them (it printed
    "==SUPPRESS==" beside them), yet they must still parse."""
    p = cli("--help")
    assert p.returncode == 0
    assert "SUPPRESS" not in p.stdout
    for hidden in ("viewer-feed", "template"):
        assert hidden not in p.stdout, p.stdout
        assert cli(hidden, "--help").returncode == 0
    for shown in ("up", "agent", "rounds", "replay", "evaluate", "centralized", "sweep", "dataset"):
        assert f"\n    {shown} " in p.stdout, shown


# ------------------------------------------------------------------------------- --set


@pytest.mark.parametrize("args, expect", [
    (("--set", "run.robts=3"), "--set run.robts=3: [run] robts: unknown field"),
    (("--set", "run.robots=0"), "--set run.robots=0: [run] robots: expected 1..1000, got 0"),
    (("--set", "rnu.robots=3"), "--set rnu.robots=3: unknown section [rnu]"),
    (("--set", "robots=3"), "--set robots=3: expected section.field=value"),
    (("--steps", "0"), "--steps 0: [run] steps: expected >= 1, got 0"),
])
def test_a_bad_override_is_named_not_the_compose_file(tmp_path, args, expect):
    out = tmp_path / "run"
    p = cli("up", SMOKE, "--out", out, *args)
    line = one_line(p)
    assert p.returncode == 2 and expect in line, line
    assert "smoke.toml" not in line
    assert not out.exists(), "nothing starts on a bad override"


def test_a_bad_field_in_the_file_still_names_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[run]\nrobts = 3\n")
    p = cli("up", bad, "--out", tmp_path / "run", "--set", "run.steps=5")
    line = one_line(p)
    assert p.returncode == 2 and f"{bad}: [run] robts: unknown field" in line


# ------------------------------------------------------------------------------- Zenoh errors


def test_zenoh_cause_drops_the_rust_source_path():
    raw = ("Unable to connect to any of [Single(tcp/127.0.0.1:1)]. Timeout! at /root/.cargo/git/checkouts/"
           "zenoh-9c599d5ef3e0480e/cc83980/zenoh/src/net/runtime/orchestrator.rs:388.")
    assert zenoh_cause(Exception(raw)) == "Unable to connect to any of [Single(tcp/127.0.0.1:1)]. Timeout!"
    assert zenoh_cause(Exception("Address already in use (os error 98) at src/x.rs:12:5.")) == \
        "Address already in use (os error 98)"
    assert zenoh_cause(Exception("plain")) == "plain"


def test_agent_without_router_keeps_the_cause_drops_the_source_path():
    with __import__("socket").socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nothing listens there
    p = cli("agent", "--connect", f"tcp/127.0.0.1:{port}", "--id", "0", timeout=60)
    line = one_line(p)
    assert p.returncode == 2
    assert f"cannot reach the Zenoh router at tcp/127.0.0.1:{port}: Unable to connect" in line, line
    assert ".rs:" not in line and ".cargo" not in line, line
    assert "Is `flowfl up` running" in line
