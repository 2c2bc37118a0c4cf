"""The `flowfl` command's table: every subcommand the parser knows has one handler, `cmd_<name>`."""

from __future__ import annotations

import argparse
import os
import re
import string

import pytest

from flowfl import cli


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    (sub,) = (a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def test_the_table_and_the_parser_name_the_same_subcommands():
    assert set(_subcommands(cli.build_parser())) == set(cli.COMMANDS)
    assert set(cli.INTERNAL) <= set(cli.COMMANDS)
    assert set(cli.RUN_DIR_ARGS) <= set(cli.COMMANDS)


@pytest.mark.parametrize("name", list(cli.COMMANDS))
def test_each_subcommand_imports_its_handler(name):
    h = cli.handler(name)
    assert callable(h) and h.__name__ == "cmd_" + name.replace("-", "_")
    assert h.__module__ == cli.COMMANDS[name].handler.partition(":")[0]


def test_a_log_role_names_only_arguments_of_its_subcommand():
    parsers = _subcommands(cli.build_parser())
    for name, command in cli.COMMANDS.items():
        fields = {f for _text, f, _spec, _conv in string.Formatter().parse(command.role or "") if f}
        assert fields <= {a.dest for a in parsers[name]._actions}, name
    assert cli.COMMANDS["agent"].role.format(id=3) == "robot-3"


def test_parse_ids():
    assert cli.parse_ids("0-4,7") == [0, 1, 2, 3, 4, 7]
    assert cli.parse_ids("3, 1,,2") == [1, 2, 3]
    with pytest.raises(argparse.ArgumentTypeError, match="bad robot id list"):
        cli.parse_ids("a-b")


# ------------------------------------------------------------------------------- help on every argument


def _every_action(parser: argparse.ArgumentParser, path: str = "flowfl"):
    """(command path, action) for every action of `parser` and of every subcommand under it."""
    for action in parser._actions:
        yield path, action
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _every_action(sub, f"{path} {name}")


def _without_help(parser: argparse.ArgumentParser) -> list[str]:
    """The arguments under `parser` that --help shows with no text: all but argparse's own -h and
    the SUPPRESSed ones (--exit-with)."""
    return [f"{path} {'/'.join(a.option_strings) or a.metavar or a.dest}" for path, a in _every_action(parser)
            if not isinstance(a, argparse._HelpAction) and a.help != argparse.SUPPRESS
            and not (a.help or "").strip()]


def test_every_argument_of_every_subcommand_has_help():
    """Each flag and positional of every subcommand, nested ones (`dataset stats`) and the
    subcommand lists themselves included, says what it is in --help."""
    parser = cli.build_parser()
    assert {"flowfl", "flowfl up", "flowfl dataset stats"} <= {p for p, _ in _every_action(parser)}
    assert not _without_help(parser), "arguments without help: " + ", ".join(_without_help(parser))


def test_the_walk_catches_an_argument_without_help():
    """The check above fails on a parser that has one (it is not vacuous)."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--quiet", action="store_true", help="ok")
    ap.add_argument("--hidden", help=argparse.SUPPRESS)
    sub = ap.add_subparsers(dest="cmd", metavar="CMD")
    sub.add_parser("x", help="x").add_argument("run_dir")
    sub.add_parser("y", help="y").add_argument("--seed", help=" ")
    assert _without_help(ap) == ["flowfl CMD", "flowfl x run_dir", "flowfl y --seed"]


def test_internal_commands_are_not_in_the_usage_line():
    usage = cli.build_parser().format_usage()
    (listed,) = re.findall(r"\{([a-z,-]+)\}", usage)
    assert set(listed.split(",")) == set(cli.COMMANDS) - set(cli.INTERNAL), usage


# ------------------------------------------------------------------------------- --log-level, --version


@pytest.mark.parametrize("argv, level", [
    (["rounds", "X"], "INFO"),
    (["--log-level", "debug", "rounds", "X"], "DEBUG"),
    (["rounds", "X", "--log-level", "DEBUG"], "DEBUG"),
    (["--log-level", "Warning", "dataset", "stats", "X"], "WARNING"),
    (["dataset", "stats", "X", "--log-level", "error"], "ERROR"),
    (["--log-level", "error", "rounds", "X", "--log-level", "debug"], "DEBUG"),  # the later one
    (["--log-level", "error", "up", "c.toml", "--steps", "3"], "ERROR"),  # a subcommand keeps the earlier one
])
def test_log_level_in_any_case_before_or_after_the_subcommand(argv, level):
    assert cli.build_parser().parse_args(argv).log_level == level


@pytest.mark.parametrize("argv", [["--log-level", "verbose", "rounds", "X"], ["rounds", "X", "--log-level", "5"]])
def test_an_unknown_log_level_is_a_usage_error_naming_the_levels(argv, capsys):
    with pytest.raises(SystemExit) as e:
        cli.build_parser().parse_args(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "argument --log-level: unknown log level" in err and "use debug, info, warning, error" in err, err


def test_version_is_the_installed_packages(capsys):
    from importlib import metadata

    assert cli.version() == metadata.version("flowfl")
    with pytest.raises(SystemExit) as e:
        cli.build_parser().parse_args(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out == f"flowfl {metadata.version('flowfl')}\n"


def test_version_falls_back_on_the_source_trees_pyproject(monkeypatch):
    import tomllib
    from importlib import metadata

    def not_installed(name):
        raise metadata.PackageNotFoundError(name)

    monkeypatch.setattr(metadata, "version", not_installed)
    expect = tomllib.loads((cli.Path(cli.__file__).parents[1] / "pyproject.toml").read_text())["project"]["version"]
    assert cli.version() == f"{expect} (not installed: from pyproject.toml)"


def test_the_log_level_is_handed_to_child_processes_through_the_environment(monkeypatch, tmp_path):
    """`flowfl --log-level debug sweep ...`: the level goes into FLOWFL_LOG_LEVEL, which the
    flowfl processes it starts read as their default; an explicit flag still wins."""
    from flowfl import cli

    monkeypatch.setenv(cli.LOG_LEVEL_ENV, "warning")
    assert cli.build_parser().parse_args(["rounds", "x"]).log_level == "WARNING"
    assert cli.build_parser().parse_args(["rounds", "x", "--log-level", "debug"]).log_level == "DEBUG"
    monkeypatch.setenv(cli.LOG_LEVEL_ENV, "loud")  # a bad inherited value is not fatal
    assert cli.build_parser().parse_args(["rounds", "x"]).log_level == "INFO"
    assert cli.main(["--log-level", "Debug", "rounds", str(tmp_path / "missing")]) == 2
    assert os.environ[cli.LOG_LEVEL_ENV] == "DEBUG"


def test_the_ablation_rows_the_cli_offers_are_the_ablations():
    """`flowfl ablate --row` lists its choices itself (the parser imports no numpy); they must be
    `information.ROWS`, in its order."""
    from flowfl.analysis import information

    ablate = next(p for p in cli._subparsers(cli.build_parser()) if p.prog.endswith(" ablate"))
    (row,) = [a for a in ablate._actions if "--row" in a.option_strings]
    assert tuple(row.choices) == information.ROWS
