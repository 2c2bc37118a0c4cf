"""`flowfl sweep`: the paper's Section V grid on recorded datasets, resumable, with a report.

The entry of the sweep: checks the arguments, builds the plan (`flowfl.experiments.plan`: the
grid of cells and their step commands), runs what is not done yet (`flowfl.experiments.runner`:
one `flowfl` command per step, skipped when its files are there, showing the running step's own
progress) and writes the report (`flowfl.experiments.report`: Tables II-IV beside the paper's,
the Table IV chart and the figures, and the same figures as data, `results.csv` and
`results.json`, whose columns `flowfl.experiments.results` describes). Live runs happen only to
record a dataset that is missing.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from flowfl.config import BEHAVIORS, LEARNING_MODELS, is_plugin_path
from flowfl.errors import ConfigError, FlowflError
from flowfl.experiments import report
from flowfl.experiments.executors import DaskExecutor, LocalExecutor, default_jobs
from flowfl.experiments.plan import CENTRALIZED_MAX_STEPS, Plan, parse_settings
from flowfl.experiments.runner import STALL_S, Runner, stall_s

log = logging.getLogger("flowfl.sweep")


def main(name: str, out: Path | None, datasets: Path | None, behaviors: Sequence[str], robots: Sequence[int],
         settings: Sequence[tuple[float, int]], models: Sequence[str], steps: int | None, record: bool,
         report_dir: Path | None, report_only: bool = False, sets: Sequence[str] = (), jobs: int | None = None,
         cluster: str | None = None, cluster_timeout_s: float = 30.0,
         centralized_max_steps: int = CENTRALIZED_MAX_STEPS, stall_minutes: float = STALL_S / 60) -> int:
    """`flowfl sweep`: run (or resume) the grid, then write reports/<name>/report.md."""
    from flowfl.experiments.replay import parse_learning_sets

    try:
        parse_learning_sets(sets)
    except ConfigError as exc:
        raise FlowflError(str(exc)) from None
    for b in behaviors:
        if b not in BEHAVIORS:
            raise FlowflError(f"--behaviors: unknown behaviour {b!r}: expected some of {', '.join(BEHAVIORS)}")
    for m in models:
        if m not in LEARNING_MODELS and not is_plugin_path(m):
            raise FlowflError(f"--models: unknown model {m!r}: expected some of {', '.join(LEARNING_MODELS)} "
                              "or a plug-in's package.module:name")
    if datasets is not None and datasets.exists() and not datasets.is_dir():
        raise FlowflError(f"--datasets {datasets}: not a directory (it holds the datasets, DIR/<behavior>-<K>)")
    root = Path.cwd()
    # Absolute paths: a step may run on another machine (--cluster), from another directory.
    plan = Plan(out=(out or root / "runs" / "sweeps" / name).absolute(),
                datasets=(datasets or root / "runs" / "datasets").absolute(),
                behaviors=behaviors, robots=robots, settings=settings, models=models, steps=steps, record=record,
                sets=tuple(sets), centralized_max_steps=centralized_max_steps)
    if centralized_max_steps < 0:
        raise FlowflError(f"--centralized-max-steps {centralized_max_steps}: expected a budget >= 1, or 0 for none")
    stall = stall_s(stall_minutes)
    if jobs is not None and jobs < 1:
        raise FlowflError(f"-j {jobs}: expected at least 1 step at once")
    plan.out.mkdir(parents=True, exist_ok=True)
    code = 0
    if not report_only:
        if cluster:
            plan.datasets.mkdir(parents=True, exist_ok=True)
            executor = DaskExecutor(cluster, [plan.datasets, plan.out], jobs, cluster_timeout_s)
        else:
            executor = LocalExecutor(jobs or default_jobs())
        log.info("sweep: %d steps at once (%s)", executor.slots, cluster or "this machine")
        code = Runner(plan, executor=executor, stall_s=stall).run()
    dest = (report_dir or root / "reports") / name
    command = " ".join(["flowfl", "sweep", *sys.argv[2:]]) if len(sys.argv) > 1 else "flowfl sweep"
    path = report.write(plan, dest, command)
    log.info("report: %s", path)
    return code


def cmd_sweep(args: argparse.Namespace) -> int:
    """Run `flowfl sweep` with the arguments its subparser in `flowfl.cli` parsed (logging is set up)."""
    try:
        robots = [int(x) for x in args.robots.split(",")]
    except ValueError:
        raise FlowflError(f"--robots: expected comma-separated integers, got {args.robots!r}") from None
    return main(args.name, args.out, args.datasets, args.behaviors.split(","), robots,
                parse_settings(args.settings), args.models.split(","), args.steps,
                not args.no_record, args.report_dir, report_only=args.report_only, sets=args.set, jobs=args.jobs,
                cluster=args.cluster, cluster_timeout_s=args.cluster_timeout,
                centralized_max_steps=args.centralized_max_steps, stall_minutes=args.stall_minutes)
