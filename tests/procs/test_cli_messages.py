"""What a user sees when a command goes wrong: one line naming what is at fault, an exit code,
never a traceback nor internals. Every check runs the real command in a subprocess
(`python -m flowfl.cli ...` of this venv), because the point is its output and exit code."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from flowfl import config, rundir
from flowfl.wire.messages import RoundRecord
from flowfl.wire.transport import zenoh_cause

ROOT = Path(__file__).resolve().parents[2]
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


USER_COMMANDS = ("up", "kill", "agent", "rounds", "vote", "replay", "evaluate", "centralized", "ablate", "sweep", "context",
                 "dataset", "robustness",
                 "view", "bench", "export")
INTERNAL_COMMANDS = ("world", "server", "router", "viewer-feed", "template")


def test_help_lists_the_user_commands_and_the_internal_ones_apart():
    """--help lists the user's commands, each with its line of help; the processes `flowfl up`
    starts are not among them (a subparser hidden with help=SUPPRESS printed "==SUPPRESS==") but
    under their own "internal commands" heading, and they still parse."""
    p = cli("--help")
    assert p.returncode == 0 and p.stderr == ""
    assert "SUPPRESS" not in p.stdout
    listing, heading, internal = p.stdout.partition("\ninternal commands")
    assert heading, p.stdout
    usage = re.search(r"\{([a-z,-]+)\}", listing)
    assert usage and sorted(usage.group(1).split(",")) == sorted(USER_COMMANDS), listing
    for shown in USER_COMMANDS:
        assert re.search(rf"^    {shown} +\w", listing, re.M), shown
    for name in INTERNAL_COMMANDS:
        assert not re.search(rf"^    {name}\b", listing, re.M), name
        assert re.search(rf"^    {name} +\w", internal, re.M), name
        assert cli(name, "--help").returncode == 0
    p = cli("world", "--config", "x.toml")
    assert p.returncode == 2 and "the following arguments are required: --connect, --out" in p.stderr


def test_help_imports_no_handler():
    """The parser imports no handler module: `flowfl --help` never loads torch, rerun or a process's code."""
    code = ("import sys; from flowfl import cli; cli.build_parser().format_help(); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'rerun', 'zenoh', 'numpy', 'world', "
            "'agent') or m.startswith(('flowfl.procs', 'flowfl.analysis', 'flowfl.experiments', 'flowfl.bench'))))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert p.returncode == 0 and p.stdout.strip() == "[]", p.stdout + p.stderr


# ------------------------------------------------------------------------------- --version, --log-level


def test_version_prints_the_installed_version():
    from importlib import metadata

    p = cli("--version")
    assert p.returncode == 0 and p.stderr == "" and p.stdout == f"flowfl {metadata.version('flowfl')}\n"


def _run_with_a_round(path: Path) -> Path:
    """A run directory whose rounds.csv holds one learning round (what `flowfl rounds` reads)."""
    path.mkdir()
    cfg = config.Config().replace("learning", mode="flowfl").replace("robot", sample_length=100)
    rundir.write_run_toml(path / rundir.RUN_TOML, cfg.to_dict())
    (path / rundir.COMM_GRAPH).write_text("")
    with rundir.RoundsWriter(path / rundir.ROUNDS) as w:
        w.write(RoundRecord(1, 0, "learner", 10, 10, 15, 16, 20, 0.5, 100, 100))
    return path


def test_log_level_in_any_case_before_or_after_the_subcommand(tmp_path):
    """`flowfl --log-level debug rounds X` was `ValueError: Unknown level: 'debug'`, and the option
    was refused after the subcommand. Now both work, in any case, and change only the logging."""
    run = _run_with_a_round(tmp_path / "run")
    plain = cli("rounds", run)
    assert plain.returncode == 0 and plain.stderr == "", plain.stderr
    assert plain.stdout.splitlines()[0].split()[:2] == ["round", "learners"], plain.stdout
    for args in (("--log-level", "debug", "rounds", run), ("rounds", run, "--log-level", "DEBUG"),
                 ("--log-level", "Debug", "rounds", "--log-level", "debug", run)):
        p = cli(*args)
        assert p.returncode == 0 and p.stdout == plain.stdout, (args, p.stderr)
        assert re.search(r"^\S+ flowfl DEBUG flowfl \S+, pid \d+: ", p.stderr, re.M), (args, p.stderr)
    quiet = cli("rounds", tmp_path / "missing", "--log-level", "error")  # ERROR still shows errors
    assert quiet.returncode == 2 and " ERROR not a flowfl run directory" in one_line(quiet)


@pytest.mark.parametrize("args", [("--log-level", "verbose", "rounds", "X"), ("rounds", "X", "--log-level", "5")])
def test_an_unknown_log_level_is_one_usage_line_naming_the_levels(args):
    p = cli(*args)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    last = p.stderr.strip().splitlines()[-1]
    assert "argument --log-level: unknown log level" in last and "use debug, info, warning, error" in last, last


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


# ------------------------------------------------------------------------------- run directories


def _targets(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """Things that are not run directories, and the line each subcommand must say about them."""
    missing = tmp_path / "missing"
    empty = tmp_path / "empty"
    empty.mkdir()
    only_toml = tmp_path / "only-toml"
    only_toml.mkdir()
    cfg = config.Config().replace("learning", mode="flowfl").replace("robot", sample_length=100)
    rundir.write_run_toml(only_toml / rundir.RUN_TOML, cfg.to_dict())
    a_file = tmp_path / "a-file"
    a_file.write_text("not a run\n")
    return {"missing": (missing, f"not a flowfl run directory: {missing} does not exist"),
            "empty": (empty, f"not a flowfl run directory: no run.toml in {empty}"),
            "only-toml": (only_toml, f"{only_toml} has no "),
            "a-file": (a_file, f"not a flowfl run directory: {a_file} is not a directory")}


COMMANDS = {
    "rounds": (("rounds",), ()),
    "dataset stats": (("dataset", "stats"), ()),
    "evaluate": (("evaluate",), ("--out", "{tmp}/eval")),
    "replay": (("replay",), ("--out", "{tmp}/replay", "--no-progress")),
    "centralized": (("centralized",), ("--out", "{tmp}/c.json", "--no-progress")),
    "export model": (("export", "model"), ("--out", "{tmp}/m.pt")),
    "export dataset": (("export", "dataset"), ("--out", "{tmp}/data")),
}


@pytest.mark.parametrize("command", list(COMMANDS))
def test_a_subcommand_on_what_is_not_a_run_says_so_in_one_line(tmp_path, command):
    """Missing path, empty directory, a run.toml alone (was a FileNotFoundError traceback for
    rounds and dataset stats), a file: exit code 2 and one line naming the path and what is
    missing, for every subcommand that reads a run directory."""
    head, tail = COMMANDS[command]
    for kind, (target, expect) in _targets(tmp_path).items():
        p = cli(*head, target, *(a.format(tmp=tmp_path) for a in tail))
        line = one_line(p)
        assert p.returncode == 2, f"{command} on {kind}: exit {p.returncode}: {line}"
        assert expect in line, f"{command} on {kind}: {line}"
        if kind == "only-toml":
            assert any(f"has no {name}" in line for name in
                       (rundir.TRAJECTORIES, rundir.ROUNDS, rundir.COMM_GRAPH, rundir.WORLD_JSON, rundir.FINAL_MODEL)), line


def test_view_on_what_is_not_a_run_says_so_in_one_line(tmp_path):
    t = _targets(tmp_path)
    for kind, expect in (("missing", "does not exist"), ("empty", "no .rrd recording in"),
                         ("only-toml", "no .rrd recording in"),
                         ("a-file", "is neither a run directory nor an .rrd recording")):
        target = t[kind][0]
        p = cli("view", target, timeout=60)
        line = one_line(p)
        assert p.returncode == 2 and str(target) in line and expect in line, f"{kind}: {line}"


def test_rounds_of_a_run_without_learning_or_without_rounds_says_so(tmp_path):
    """No empty table: a run without learning, or one whose rounds.csv holds no round, is one line
    (exit 0: the answer is "none", not a failure)."""
    none = tmp_path / "none"
    none.mkdir()
    rundir.write_run_toml(none / rundir.RUN_TOML, config.Config().to_dict())
    p = cli("rounds", none)
    line = one_line(p, "stdout")
    assert p.returncode == 0 and "a run without learning" in line and str(none) in line

    early = tmp_path / "early"
    early.mkdir()
    cfg = config.Config().replace("learning", mode="flowfl").replace("robot", sample_length=100)
    rundir.write_run_toml(early / rundir.RUN_TOML, cfg.to_dict())
    with rundir.RoundsWriter(early / rundir.ROUNDS):
        pass
    (early / rundir.COMM_GRAPH).write_text("")
    p = cli("rounds", early)
    line = one_line(p, "stdout")
    assert p.returncode == 0 and f"{early}: no learning round in rounds.csv" in line, line

    # A round recorded: the table, not the line.
    with rundir.RoundsWriter(early / rundir.ROUNDS) as w:
        w.write(RoundRecord(1, 0, "learner", 10, 10, 15, 16, 20, 0.5, 100, 100))
    p = cli("rounds", early)
    assert p.returncode == 0 and p.stdout.splitlines()[0].split()[:2] == ["round", "learners"], p.stdout


def test_replay_of_a_run_without_learning_says_which_mode_to_give(tmp_path):
    run = tmp_path / "none"
    run.mkdir()
    rundir.write_run_toml(run / rundir.RUN_TOML, config.Config().to_dict())
    for name in (rundir.TRAJECTORIES, rundir.COMM_GRAPH):
        (run / name).write_text("")
    p = cli("replay", run, "--out", tmp_path / "replay", "--no-progress")
    line = one_line(p)
    assert p.returncode == 2 and "give --mode flowfl or --mode fl" in line, line


def test_sweep_names_a_missing_dataset_instead_of_failing_every_step(tmp_path):
    common = ("--out", tmp_path / "cells", "--report-dir", tmp_path / "reports", "--settings", "0.2:20",
              "--models", "paper", "--no-record")
    p = cli("sweep", "--datasets", tmp_path / "nowhere", *common)
    assert p.returncode == 1 and "Traceback" not in p.stderr
    skipped = [line for line in p.stderr.splitlines() if "skipped:" in line]
    assert len(skipped) == 1 and "dataset avoidance-15" in skipped[0], p.stderr
    assert f"{tmp_path / 'nowhere' / 'avoidance-15'} does not exist" in skipped[0]
    assert "FAILED" not in p.stderr, "no step runs on a dataset that is not there"
    assert "UserWarning" not in p.stderr

    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    p = cli("sweep", "--datasets", a_file, *common)
    line = one_line(p)
    assert p.returncode == 2 and f"--datasets {a_file}: not a directory" in line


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


def test_vote_on_what_is_not_a_run_or_holds_no_model_says_so_in_one_line(tmp_path):
    for kind, (target, expect) in _targets(tmp_path).items():
        p = cli("vote", target, timeout=60)
        line = one_line(p)
        if kind == "only-toml":  # a run, but no robot summary in agents/: no model, exit 1
            assert p.returncode == 1 and "no final model" in line, f"{kind}: {line}"
        else:
            assert p.returncode == 2 and expect in line, f"{kind}: exit {p.returncode}: {line}"
