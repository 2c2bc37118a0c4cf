"""The `flowfl` command: its argument parser, and `COMMANDS`, the table from subcommand to handler.

Every option of every subcommand is declared here. Each subcommand runs one handler,
`cmd_<name>(args) -> int`, which lives beside what it runs (`flowfl up` in flowfl/procs/launch.py,
`flowfl rounds` in flowfl/analysis/rounds.py, ...) and is imported only when that subcommand
runs: `flowfl --help`, and every command that does not learn, never imports torch.

The processes `flowfl up` starts (world, server, router, viewer-feed, template; their handlers are
in flowfl/procs/entry.py) parse like the user's commands but `--help` lists them apart.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import shutil
import sys
import textwrap
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

from flowfl import log as flog
from flowfl.errors import ExitCode, FlowflError

log = logging.getLogger("flowfl")


class Command(NamedTuple):
    """What a subcommand runs, and how its process logs."""

    handler: str
    """"module:function", imported when the subcommand runs."""
    role: str | None
    """The role its log records carry; `{name}` fields are the parsed arguments (e.g. `{id}`).
    None: logging is left as it is."""


#: Subcommand -> its handler. The internal ones (`INTERNAL`) are started by `flowfl up`.
COMMANDS: dict[str, Command] = {
    "up": Command("flowfl.procs.launch:cmd_up", "flowfl"),
    "kill": Command("flowfl.procs.launch:cmd_kill", "flowfl"),
    "view": Command("flowfl.viewer.serve:cmd_view", "flowfl"),
    "agent": Command("flowfl.procs.entry:cmd_agent", "robot-{id}"),
    "vote": Command("flowfl.analysis.vote:cmd_vote", "flowfl"),
    "rounds": Command("flowfl.analysis.rounds:cmd_rounds", "flowfl"),
    "replay": Command("flowfl.experiments.replay:cmd_replay", "replay"),
    "evaluate": Command("flowfl.analysis.evaluate:cmd_evaluate", "flowfl"),
    "centralized": Command("flowfl.experiments.centralized:cmd_centralized", "flowfl"),
    "ablate": Command("flowfl.experiments.ablation:cmd_ablate", "flowfl"),
    "context": Command("flowfl.experiments.context:cmd_context", "context"),
    "sweep": Command("flowfl.experiments.sweep:cmd_sweep", "sweep"),
    "robustness": Command("flowfl.experiments.robustness_report:cmd_robustness", "robustness"),
    "bench": Command("flowfl.bench.cli:cmd_bench", None),
    "dataset": Command("flowfl.analysis.table2:cmd_dataset", "flowfl"),
    "export": Command("flowfl.analysis.export:cmd_export", "flowfl"),
    "world": Command("flowfl.procs.entry:cmd_world", "world"),
    "server": Command("flowfl.procs.entry:cmd_server", "server"),
    "router": Command("flowfl.procs.entry:cmd_router", "router"),
    "viewer-feed": Command("flowfl.procs.entry:cmd_viewer_feed", "viewer-feed"),
    "template": Command("flowfl.procs.entry:cmd_template", "template"),
}

#: Internal subcommands -> their one-line help: the processes of a run, which `flowfl up` starts.
INTERNAL = {
    "world": "the world process: physics, sensing, radio, clock; writes the run directory",
    "server": "the FL server process (mode fl)",
    "router": "the run's Zenoh router",
    "viewer-feed": "feeds the world's frames into the run's Rerun recording ([viewer] mode web or save)",
    "template": "imports the robot code once, then forks one robot process per id it reads on stdin",
}

#: Where argparse starts the help of each subcommand in `--help`'s list (its `max_help_position`).
HELP_COLUMN = 24

#: Subcommands that read run directories: the arguments that name them.
RUN_DIR_ARGS = {"rounds": ("run_dir",), "vote": ("run_dir",), "replay": ("run_dir",), "evaluate": ("run_dir", "test"),
                "centralized": ("run_dir", "more_run_dirs"), "dataset": ("run_dir",),
                "export": ("run_dir",), "ablate": ("dataset",)}

#: One compute thread per process (robots are processes): set before torch is imported. With
#: OpenMP's default pool, 60 robots training at once spin 2 threads each on 2 cores and an
#: epoch that takes 0.1 s alone took over a minute.
ONE_THREAD = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")

Subparsers = argparse._SubParsersAction
"""What `add_subparsers` returns (argparse has no public name for it): `add_parser` adds a subcommand."""


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="flowfl", description="Emulated robot swarm with federated learning.",
        epilog=_internal_listing(), formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--version", action=_Version, help="print flowfl's version and exit")
    _add_log_level(ap, _inherited_log_level())
    sub = ap.add_subparsers(dest="cmd", required=True, help="`flowfl COMMAND --help` lists its options")
    for configure in SUBCOMMANDS:
        configure(sub)
    # The usage's {...} names the commands of the list: not the internal ones (argparse's default names all).
    sub.metavar = "{" + ",".join(name for name in sub.choices if name not in INTERNAL) + "}"
    for parser in _subparsers(ap):  # `flowfl rounds X --log-level debug` as well as `flowfl --log-level debug ...`
        _add_log_level(parser, argparse.SUPPRESS)
    return ap


# ------------------------------------------------------------------------------- options of several commands


def _add_zenoh(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", required=True, metavar="ENDPOINT", help="Zenoh router endpoint, e.g. tcp/127.0.0.1:7447")


def _add_credentials(p: argparse.ArgumentParser, what: str = "this process's role") -> None:
    p.add_argument("--credentials", type=Path, metavar="FILE",
                   help=f"credentials file of {what} (RUN_DIR/credentials/...json), when the run has access control")


def _add_exit_with(p: argparse.ArgumentParser) -> None:
    p.add_argument("--exit-with", type=int, metavar="PID", help=argparse.SUPPRESS)


def _add_run_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, required=True, metavar="RUN_TOML", help="the run's RUN_DIR/run.toml")


def _add_run_out(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, metavar="RUN_DIR", help="the run directory")


def _add_no_progress(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-progress", action="store_true", help="no progress line on stderr")


def _add_set(p: argparse.ArgumentParser, help: str, metavar: str = "SECTION.FIELD=VALUE") -> None:
    """`--set`: config overrides, repeatable (`flowfl.config_overrides`)."""
    p.add_argument("--set", action="append", default=[], metavar=metavar, help=help)


def _add_json(p: argparse.ArgumentParser, what: str) -> None:
    """`--json`: print `what` as JSON on stdout instead of the table."""
    p.add_argument("--json", action="store_true", help=f"print {what} as JSON on stdout instead of the table")


def _add_datasets(p: argparse.ArgumentParser) -> None:
    p.add_argument("--datasets", type=Path, metavar="DIR", help="recorded datasets, DIR/<behavior>-<K> (default runs/datasets)")


def _add_report_only(p: argparse.ArgumentParser, what: str = "of what the cells hold now") -> None:
    p.add_argument("--report-only", action="store_true", help=f"run nothing: write the report {what}")


class _ViewerOption(argparse.Action):
    """`--viewer MODE [URL|PATH]`, checked as it is read: it takes what follows it, so a CONFIG
    written after it gets a message that says so rather than "CONFIG is required"."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        from flowfl.config import viewer_option

        try:
            viewer_option(values)
        except FlowflError as exc:
            raise argparse.ArgumentError(self, str(exc)) from None
        setattr(namespace, self.dest, values)


def stall_option(p: argparse.ArgumentParser) -> None:
    """`--stall-minutes` of the commands that run sweep steps (`flowfl.experiments.runner.stall_s`)."""
    p.add_argument("--stall-minutes", type=float, default=30.0, metavar="M",
                   help="kill a step as hung when it writes neither its log nor its progress for M minutes "
                        "and count it as failed (default 30; 0: never)")


def parse_ids(text: str) -> list[int]:
    """'0-4,7' -> [0, 1, 2, 3, 4, 7]."""
    ids: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        a, _, b = part.partition("-")
        try:
            lo, hi = int(a), int(b or a)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"bad robot id list {text!r}: use e.g. 0-4,7"
            ) from None
        ids.update(range(lo, hi + 1))
    return sorted(ids)


# ------------------------------------------------------------------------------- one function per subcommand


def configure_up(sub: Subparsers) -> None:
    p = sub.add_parser("up", help="start a run: router, world and robot processes")
    p.add_argument("config", type=Path, help="the run's configuration, e.g. compose/smoke.toml; a shipped one "
                                              "(compose/NAME.toml, or NAME) is found from any folder")
    p.add_argument("--out", type=Path, metavar="RUN_DIR", help="run directory (default runs/<name>-<time>)")
    p.add_argument("--steps", type=int, metavar="N",
                   help="control steps of the run, 10 per simulated second (overrides [run] steps)")
    p.add_argument("--seed", type=int, metavar="S", help="the run's seed: with the lockstep clock, the same seed "
                                                         "gives the same run (overrides [run] seed)")
    p.add_argument("--robots", type=int, metavar="K", help="swarm size K (overrides [run] robots)")
    _add_set(p, "override a config field (repeatable)")
    p.add_argument("--agents", type=parse_ids, metavar="IDS",
                   help="robot ids to start here (default all; others join with `flowfl agent`)")
    p.add_argument("--listen", metavar="ENDPOINT", help="router endpoint (overrides [zenoh] listen)")
    _add_no_progress(p)
    p.add_argument("--viewer", nargs="+", metavar=("MODE", "URL|PATH"), action=_ViewerOption,
                   help="none; web: live Rerun web viewer on 127.0.0.1 ([viewer] bind, web_port, grpc_port); "
                        "save [PATH]: the recording to PATH (default RUN_DIR/run.rrd); connect [URL]: send it to a "
                        "Rerun viewer already open (default rerun+http://127.0.0.1:9876/proxy, a native `rerun`); "
                        "overrides [viewer] mode, save_path, connect_url; goes after CONFIG")


def configure_kill(sub: Subparsers) -> None:
    p = sub.add_parser("kill", help="fault injection: kill, freeze or restart one robot of a running run")
    p.add_argument("run_dir", type=Path, help="the run's directory (its processes.json)")
    p.add_argument("robot", type=int, metavar="ROBOT_ID", help="the robot's id")
    p.add_argument("--signal", choices=("KILL", "TERM", "STOP", "CONT"), default="KILL",
                   help="KILL (default) or TERM: stop it; STOP: freeze it; CONT: wake it")
    p.add_argument("--restart-after", type=float, metavar="S",
                   help="the launcher restarts the robot S seconds after it exited")
    p.add_argument("--for", dest="for_s", type=float, metavar="S", help="with --signal STOP: wake it after S seconds")


def configure_view(sub: Subparsers) -> None:
    p = sub.add_parser("view", help="open a saved run (RUN_DIR/run.rrd) in the Rerun web viewer")
    p.add_argument("run_dir", type=Path, help="a run directory recorded with --viewer save, or an .rrd file")


def configure_agent(sub: Subparsers) -> None:
    p = sub.add_parser("agent", help="run one robot process")
    p.add_argument("--id", type=int, required=True, metavar="N", help="the robot's id, 0..K-1 (one not started by `flowfl up`)")
    _add_zenoh(p)
    p.add_argument("--run", metavar="NAME", help="run name (default: the only run on the router)")
    p.add_argument("--out", type=Path, metavar="DIR", help="directory for this robot's summary and final model "
                                                        "(DIR/agents/robot-N.json, robot-N-model.npz)")
    _add_credentials(p, "this robot: copy RUN_DIR/credentials/robot-N.json from the run's host")


def _add_internal_parser(sub: Subparsers, name: str) -> argparse.ArgumentParser:
    """An internal subcommand (`INTERNAL`): it parses, but `--help` lists it in the epilog, not the commands.

    `help=argparse.SUPPRESS` does not hide a subparser (argparse prints the literal
    "==SUPPRESS==" in its list); a subparser added without `help=` has no entry in the list, and
    `build_parser` leaves it out of the usage's `{...}`.
    """
    return sub.add_parser(name, description=f"{INTERNAL[name]}. `flowfl up` starts it.")


def configure_processes(sub: Subparsers) -> None:
    """The internal subcommands, in `INTERNAL`'s order: the processes `flowfl up` starts."""
    for name in ("world", "server"):
        p = _add_internal_parser(sub, name)
        _add_run_config(p)
        _add_zenoh(p)
        _add_run_out(p)
        _add_credentials(p)
        _add_exit_with(p)
    p = _add_internal_parser(sub, "router")
    p.add_argument("--listen", required=True, metavar="ENDPOINT", help="endpoint to listen on")
    p.add_argument("--lease-ms", type=int, default=1000, metavar="MS", help="Zenoh lease in ms (default 1000)")
    p.add_argument("--zenoh-config", type=Path, metavar="FILE",
                   help="JSON object of Zenoh config path -> JSON5 value (RUN_DIR/credentials/router.json)")
    _add_exit_with(p)
    p = _add_internal_parser(sub, "viewer-feed")
    _add_run_config(p)
    _add_zenoh(p)
    _add_credentials(p)
    _add_exit_with(p)
    p = _add_internal_parser(sub, "template")
    _add_run_config(p)
    _add_zenoh(p)
    _add_run_out(p)
    p.add_argument("--credentials-dir", type=Path, metavar="DIR", help="robot N uses DIR/robot-N.json")
    _add_exit_with(p)


def configure_vote(sub: Subparsers) -> None:
    p = sub.add_parser("vote", help="vote a run's final model from the robot summaries in RUN_DIR/agents/ "
                                    "(after copying in those of robots that ran on other hosts)")
    p.add_argument("run_dir", type=Path, help="the run's directory (writes RUN_DIR/final_model.npz)")


def configure_rounds(sub: Subparsers) -> None:
    p = sub.add_parser("rounds", help="per-round federated loss and barrier time of a learning run")
    p.add_argument("run_dir", type=Path, help="a run's directory (its rounds.csv and comm_graph.dat), or a replay's")
    _add_json(p, "the rounds")


def configure_replay(sub: Subparsers) -> None:
    p = sub.add_parser("replay", help="replay a recorded run's learning in one process (any mode, q_F, quota, model)")
    p.add_argument("run_dir", type=Path, help="the recorded run (its trajectories.dat and comm_graph.dat)")
    p.add_argument("--mode", choices=("flowfl", "fl"), help="learning mode (default: the run's)")
    p.add_argument("--q-f", type=float, metavar="Q", help="quorum fraction q_F (default: the run's)")
    p.add_argument("--quota", type=int, metavar="N", help="sample quota (default: the run's)")
    p.add_argument("--model", metavar="KIND", help="forecaster: paper or delta (default: the run's)")
    _add_set(p, "override another [learning] field, e.g. learning.lr=0.003, or replay an insider "
                "attack, e.g. attack.kind=noise --set attack.fraction=0.2 (repeatable)")
    p.add_argument("--out", type=Path, metavar="DIR", help="output directory (default RUN_DIR/replays/<settings>)")
    p.add_argument("--workers", type=int, default=0, metavar="N",
                   help="run the learners' local epochs in N worker processes, the same bytes as in one "
                        "(default 0: in the replay's process)")
    _add_no_progress(p)


def configure_evaluate(sub: Subparsers) -> None:
    p = sub.add_parser("evaluate", help="ADE/FDE of a run's models and baselines on its test period, "
                                        "round timing, plots")
    p.add_argument("run_dir", type=Path, help="the run (or replay) whose models are scored")
    p.add_argument("--test", type=Path, metavar="OTHER_RUN_DIR",
                   help="score RUN_DIR's models on this run's test period instead (e.g. another seed)")
    p.add_argument("--out", type=Path, metavar="DIR",
                   help="where eval.json, predictions.npz and the PNGs go (default RUN_DIR/eval)")
    _add_json(p, "the report (eval.json's content and where it went)")


def configure_centralized(sub: Subparsers) -> None:
    p = sub.add_parser("centralized", help="train the centralized baseline on a run's training-period samples")
    p.add_argument("run_dir", type=Path, help="the run whose samples are pooled (and whose rounds give the epochs)")
    p.add_argument("more_run_dirs", type=Path, nargs="*", metavar="RUN_DIR",
                   help="more run directories over the same samples (a sweep's cells): trained once, "
                        "each gets the baseline of its own completed rounds")
    p.add_argument("--epochs", type=int, metavar="N", help="epochs (default: the run's completed rounds in rounds.csv)")
    p.add_argument("--model", metavar="KIND", help="forecaster: paper, delta or a plug-in's package.module:name "
                   "(default: the run's [learning] model)")
    p.add_argument("--out", type=Path, metavar="FILE",
                   help="centralized.json path (default RUN_DIR/centralized.json; the model goes beside it)")
    p.add_argument("--batches-per-epoch", type=int, default=0, metavar="N",
                   help="0: one pass over the pooled samples (default); -1: as many steps as samples; N: N steps")
    p.add_argument("--max-steps", type=int, metavar="N",
                   help="cap the round-matched epochs at N minibatch steps in all (default: no cap)")
    _add_no_progress(p)


def configure_ablate(sub: Subparsers) -> None:
    p = sub.add_parser("ablate", help="one row of the context model's information ablation, trained centrally")
    p.add_argument("dataset", type=Path, help="a dataset recorded with [run] record_context = true")
    p.add_argument("--row", required=True, choices=("track", "neighbours", "sensors", "oracle"),
                   help="what the model is fed: the track only, + the other neighbours, + the observer's sensors "
                        "(all it recorded), or the oracle's ground truth about the tracked robot")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="where ablation.json and model.npz go")
    p.add_argument("--max-steps", type=int, default=40_000, metavar="N",
                   help="minibatch-step budget: as many whole passes as fit (default 40000)")
    p.add_argument("--epochs", type=int, default=1000, metavar="N", help="at most this many passes (default 1000)")
    _add_no_progress(p)


def configure_sweep(sub: Subparsers) -> None:
    p = sub.add_parser("sweep", help="the paper's Section V grid on recorded datasets (resumable) and its report")
    p.add_argument("--name", default="paper", help="sweep name: runs/sweeps/NAME and reports/NAME (default paper)")
    p.add_argument("--behaviors", default="avoidance", metavar="LIST",
                   help="comma-separated, of avoidance, flocking, foraging, mixed (default avoidance)")
    p.add_argument("--robots", default="15", metavar="LIST", help="comma-separated K values, of 15, 60 (default 15)")
    p.add_argument("--settings", default="0.2:20,0.2:60,0.6:20,0.6:60", metavar="PAIRS",
                   help="comma-separated q_F:quota pairs (default the paper's four: 0.2:20,0.2:60,0.6:20,0.6:60)")
    p.add_argument("--models", default="paper,delta", metavar="LIST",
                   help="comma-separated forecasters: paper, delta or plug-ins (package.module:name) (default paper,delta)")
    _add_datasets(p)
    p.add_argument("--out", type=Path, metavar="DIR", help="cell directories (default runs/sweeps/NAME)")
    p.add_argument("--report-dir", type=Path, help="reports go to REPORT_DIR/NAME (default reports)")
    p.add_argument("--steps", type=int, metavar="N", help="steps of datasets recorded now (default the compose file's 50,000)")
    p.add_argument("--no-record", action="store_true", help="never record a missing dataset")
    _add_set(p, "replay every cell with this [learning] override, e.g. learning.lr_decay_rounds=20 "
                "(repeatable; give the sweep its own --name: cells of another name's settings are reused)",
             metavar="learning.FIELD=VALUE")
    _add_report_only(p)
    _add_sweep_cluster(p)


def _add_sweep_cluster(p: argparse.ArgumentParser) -> None:
    """`flowfl sweep`'s options of where and how its steps run."""
    p.add_argument("-j", "--jobs", type=int, metavar="N",
                   help="steps at once on this machine (default one per core); with --cluster: at most N at once "
                        "(default the cluster's worker threads)")
    p.add_argument("--cluster", metavar="ADDRESS",
                   help="run the steps on a Dask distributed cluster (tcp://HOST:8786); the datasets and cells "
                        "must be one shared path on every worker (see README, a sweep on several machines)")
    p.add_argument("--centralized-max-steps", type=int, default=400_000, metavar="N",
                   help="minibatch-step budget of each centralized baseline (default 400000, which cuts the K = 60 "
                        "cells' round-matched epochs to ~100); 0: no cap")
    p.add_argument("--cluster-timeout", type=float, default=30.0, metavar="S",
                   help="with --cluster: how long to wait for the scheduler and a first worker (default 30)")
    stall_option(p)


def configure_context(sub: Subparsers) -> None:
    p = sub.add_parser("context", help="the context model against delta and the baselines, and the information "
                       "ablation, on the four datasets (resumable) and reports/context/report.md")
    p.add_argument("--behaviors", default="avoidance,flocking", metavar="LIST",
                   help="comma-separated behaviours (default avoidance,flocking)")
    p.add_argument("--robots", default="15,60", metavar="LIST", help="comma-separated K values (default 15,60)")
    p.add_argument("--models", default="delta,context", metavar="LIST",
                   help="context, and delta beside it, in the order their steps run (default delta,context)")
    _add_datasets(p)
    p.add_argument("--out", type=Path, metavar="DIR", help="where the cells go (default runs/context)")
    p.add_argument("--report-dir", type=Path, metavar="DIR", help="the report goes to DIR/context (default reports)")
    p.add_argument("-j", "--jobs", type=int, metavar="N", help="steps at once (default one per core)")
    p.add_argument("--no-record", action="store_true", help="do not record a missing dataset: skip its cells")
    _add_report_only(p, "from what is there")
    p.add_argument("--fresh", action="store_true",
                   help="run every step, even those whose rows the report's results.json already holds")
    p.add_argument("--centralized-max-steps", type=int, default=400_000, metavar="N",
                   help="minibatch-step budget of each centralized baseline (default 400000)")
    p.add_argument("--ablation-steps", type=int, default=40_000, metavar="N",
                   help="minibatch-step budget of each ablation row (default 40000)")
    stall_option(p)


def configure_robustness(sub: Subparsers) -> None:
    p = sub.add_parser("robustness", help="every insider attack against every aggregation rule on recorded "
                                          "datasets (resumable) and reports/robustness/report.md")
    p.add_argument("--datasets", type=Path, default=Path("runs/datasets"), metavar="DIR",
                   help="recorded datasets DIR/avoidance-15 and DIR/flocking-15 (default runs/datasets)")
    p.add_argument("--out", type=Path, default=Path("runs/robustness"), metavar="DIR",
                   help="cell directories (default runs/robustness)")
    p.add_argument("--report-dir", type=Path, default=Path("reports/robustness"), metavar="DIR",
                   help="where report.md and results.json go (default reports/robustness)")
    p.add_argument("-j", "--jobs", type=int, default=2, metavar="N", help="cells replayed at once (default 2)")
    p.add_argument("--no-live", action="store_true", help="skip the live run of each attack")
    p.add_argument("--fresh", action="store_true",
                   help="rerun every cell, even those the report dir's results.json holds for the same dataset")
    _add_report_only(p)
    stall_option(p)


def configure_bench(sub: Subparsers) -> None:
    p = sub.add_parser("bench", help="benchmark whole runs: speed, start-up, CPU and memory per process, "
                                     "Zenoh messages and bytes per step, local epochs, barrier times")
    p.add_argument("--robots", default="15,60", metavar="LIST", help="comma-separated K values (default 15,60)")
    p.add_argument("--steps", type=int, default=1500, metavar="N", help="lockstep steps per run (default 1500)")
    p.add_argument("--behavior", default="avoidance", metavar="BEHAVIOR", help="runs compose/BEHAVIOR-K.toml (default avoidance)")
    p.add_argument("--mode", choices=("flowfl", "fl", "none"), default="flowfl",
                   help="learning mode (default flowfl; none: the backbone alone)")
    p.add_argument("--quota", type=int, default=20, metavar="N", help="sample quota (default 20)")
    p.add_argument("--q-f", type=float, default=0.2, metavar="Q", help="quorum fraction q_F (default 0.2)")
    _add_set(p, "more config overrides for `flowfl up` (repeatable)")
    p.add_argument("--json", type=Path, metavar="FILE", help="also write the figures to FILE as JSON")
    p.add_argument("--keep", action="store_true", help="keep the run directories")
    p.add_argument("--scratch", type=Path, metavar="DIR", help="where run directories go (default a temp dir)")
    p.add_argument("--timeout", type=float, default=1800.0, metavar="S", help="seconds before a run is stopped (default 1800)")
    p.add_argument("--mem-samples", type=int, default=10, metavar="N",
                   help="memory rounds per run, evenly spaced over the steps (default 10)")
    _add_no_progress(p)


def configure_dataset(sub: Subparsers) -> None:
    p = sub.add_parser("dataset", help="federated dataset tools")
    dsub = p.add_subparsers(dest="dataset_cmd", required=True, help="`flowfl dataset stats --help`")
    s = dsub.add_parser("stats", help="print the paper's Table II for a run directory")
    s.add_argument("run_dir", type=Path, help="a run's directory (its trajectories.dat and comm_graph.dat)")
    _add_json(s, "the figures")


def configure_export(sub: Subparsers) -> None:
    p = sub.add_parser("export", help="write a run's final model (TorchScript) or dataset (Parquet) "
                                      "for use outside flowfl")
    esub = p.add_subparsers(dest="export_cmd", required=True, help="`flowfl export model --help`")
    s = esub.add_parser("model", help="the final model as a TorchScript file that torch alone loads: "
                                      "(B, 32, 2) observed positions -> (B, 48, 2) forecast, with a JSON sidecar")
    s.add_argument("run_dir", type=Path, help="a run's directory (its final_model.npz)")
    s.add_argument("--out", type=Path, metavar="FILE",
                   help="the TorchScript file (default RUN_DIR/export/final_model.pt; FILE.json goes beside it)")
    s = esub.add_parser("dataset", help="samples, poses and communication graph as Parquet files, "
                                        "with the train/test period")
    s.add_argument("run_dir", type=Path,
                   help="a run's directory (its trajectories.dat, poses.dat, comm_graph.dat, world.json)")
    s.add_argument("--out", type=Path, metavar="DIR",
                   help="where trajectories.parquet, poses.parquet and comm_graph.parquet go "
                        "(default RUN_DIR/export)")


#: The subcommands in the order `--help` lists them (and argparse's "invalid choice" message names them).
SUBCOMMANDS: tuple[Callable[[Subparsers], None], ...] = (
    configure_up, configure_kill, configure_view, configure_agent, configure_processes, configure_vote,
    configure_rounds, configure_replay, configure_evaluate, configure_centralized, configure_ablate,
    configure_sweep, configure_context, configure_robustness, configure_bench, configure_dataset, configure_export,
)


def _subparsers(parser: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    """Every subcommand's parser under `parser`, nested ones (`dataset stats`) too."""
    out = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for p in action.choices.values():
                out += [p, *_subparsers(p)]
    return out


def _log_level(text: str) -> str:
    """`--log-level`'s type: one of flowfl.log.LEVELS, in any case."""
    try:
        return flog.level_name(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


#: The log level a flowfl process hands to the flowfl processes it starts, when their command line
#: gives none (`flowfl sweep --log-level debug` -> its replays and evaluations log at debug).
LOG_LEVEL_ENV = "FLOWFL_LOG_LEVEL"


def _inherited_log_level() -> str:
    """The default `--log-level`: the parent flowfl process's (LOG_LEVEL_ENV), else INFO."""
    try:
        return flog.level_name(os.environ.get(LOG_LEVEL_ENV, "INFO"))
    except ValueError:
        return "INFO"


def _add_log_level(p: argparse.ArgumentParser, default: str) -> None:
    """`--log-level`; a subcommand's has no default (SUPPRESS), so that it keeps one given before it."""
    p.add_argument("--log-level", type=_log_level, choices=flog.LEVELS, default=default, metavar="LEVEL",
                   help="debug, info, warning or error, in any case (default info); before or after the "
                        "subcommand, and passed on to every flowfl process this one starts")


def version() -> str:
    """This flowfl's version: the installed package's, else the source tree's pyproject.toml."""
    from importlib import metadata

    try:
        return metadata.version("flowfl")
    except metadata.PackageNotFoundError:
        pass
    import tomllib

    try:
        text = (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text()
        return tomllib.loads(text)["project"]["version"] + " (not installed: from pyproject.toml)"
    except (OSError, KeyError, ValueError):
        return "unknown (not installed)"


class _Version(argparse.Action):
    """`--version`: print `flowfl VERSION` and exit (the version is looked up only then)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest, nargs=0, default=default, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        sys.stdout.write(f"{parser.prog} {version()}\n")
        parser.exit()


def _internal_listing() -> str:
    """Return the `--help` epilog: the internal subcommands, laid out like argparse's list of the others."""
    width = max(shutil.get_terminal_size().columns - 2 - HELP_COLUMN, 20)  # argparse's width and column
    lines = ["internal commands (processes of a run; `flowfl up` starts them):"]
    for name, text in INTERNAL.items():
        first, *more = textwrap.wrap(text, width)
        lines += [f"    {name:<{HELP_COLUMN - 4}}{first}", *(" " * HELP_COLUMN + line for line in more)]
    return "\n".join(lines)


def handler(cmd: str) -> Callable[[argparse.Namespace], int]:
    """Import and return the handler of subcommand `cmd`."""
    module, _, function = COMMANDS[cmd].handler.partition(":")
    return getattr(importlib.import_module(module), function)


def main(argv: list[str] | None = None) -> int:
    for var in ONE_THREAD:
        os.environ.setdefault(var, "1")
    args = build_parser().parse_args(argv)
    os.environ[LOG_LEVEL_ENV] = args.log_level  # every process this one starts (sweep steps, bench runs) inherits it
    try:
        return _dispatch(args, sys.argv[1:] if argv is None else argv)
    except FlowflError as exc:
        log.error("%s", exc)
        return ExitCode.BAD_INPUT
    except KeyboardInterrupt:
        return ExitCode.INTERRUPTED


def _dispatch(args: argparse.Namespace, argv: Sequence[str] = ()) -> int:
    """Set up logging, check the run directories named, run the subcommand's handler."""
    command = COMMANDS[args.cmd]
    if command.role is not None:
        flog.setup(command.role.format(**vars(args)), args.log_level)
        if log.isEnabledFor(logging.DEBUG):  # `version()` reads the package metadata
            log.debug("flowfl %s, pid %d: %s", version(), os.getpid(), " ".join(argv))
    if args.cmd in RUN_DIR_ARGS:  # a path that is not a run: one line at once, before torch is imported
        from flowfl.rundir import RunDir

        for name in RUN_DIR_ARGS[args.cmd]:
            value = getattr(args, name)
            for path in value if isinstance(value, list) else [value] if value is not None else []:
                RunDir(path)
    return handler(args.cmd)(args)


if __name__ == "__main__":
    sys.exit(main())
