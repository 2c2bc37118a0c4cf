"""`flowfl context`: the context model against the delta model and the kinematic baselines, and the
information ablation, on the paper's four datasets, resumable, with `reports/context/report.md`.

    flowfl context -j 2            # avoidance and flocking, K = 15 and 60, (0.2, 20) and (0.6, 60)

The grid is the paper sweep's (`flowfl.experiments.plan`), restricted to (q_F, quota) = (0.2, 20)
and (0.6, 60) and the models delta and context: per dataset, setting and model a Flow-FL and an
FL replay, the centralized baseline and `flowfl evaluate` of each. A missing dataset is recorded
with `[run] record_context = true` (its samples' context, `readings.bin` for the oracle); a
dataset recorded without it cannot feed the context model and the steps that need it fail
naming the file. Beside the grid, per dataset, the four rows of the information ablation
(`flowfl ablate`, `flowfl.experiments.ablation`): the context model trained centrally on the
track only, + the other neighbours, + the observer's sensors, and the oracle, each with the same
budget of minibatch steps. A step is done when its files exist, so a second run resumes.

The report is the sweep's (Tables II-IV, targets, figures) followed by this study's tables
(`report_sections`): each dataset's ADE/FDE of the context model in C / FL / Flow-FL beside the
delta model, the least-squares line and constant velocity, the ablation rows, and the issue's
targets met or not, with the ablation's verdict where one is missed.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from flowfl.analysis import information
from flowfl.errors import FlowflError
from flowfl.experiments import ablation, report, results
from flowfl.experiments.executors import LocalExecutor, default_jobs
from flowfl.experiments.plan import Cell, Plan, Step, _flowfl
from flowfl.experiments.runner import Runner, stall_s

log = logging.getLogger("flowfl.context")

SETTINGS = ((0.2, 20), (0.6, 60))
MODELS = ("delta", "context")
ROWS = information.ROWS
ROW_NAMES = {"track": "(a) track only", "neighbours": "(b) + other neighbours",
             "sensors": "(c) + the observer's sensors (the context model)",
             "oracle": "(d) oracle: the tracked robot's ground truth"}
#: The issue's targets: Flow-FL context ADE / line ADE at most this, per K.
LINE_TARGET = {15: 0.85, 60: 0.75}
#: Flow-FL within this factor of its centralized ADE.
CENTRAL_TARGET = 1.10


@dataclass
class ContextPlan(Plan):
    """The sweep's plan plus each dataset's ablation rows."""

    ablation_steps: int = ablation.MAX_STEPS
    carried: frozenset[str] = frozenset()
    """Files (relative to `out`) whose rows the report keeps from its earlier results.json: the
    steps that would write them are not run again (nor the replays and recordings only they need)."""

    def ablation_dir(self, behavior: str, k: int, row: str) -> Path:
        return self.out / f"{behavior}-{k}" / f"ablation-{row}"

    def all_steps(self) -> tuple[list[Step], list[str]]:
        steps, missing = super().all_steps()
        out: list[Step] = []
        for step in steps:
            out.append(step)
            if step.label.startswith("record "):  # the dataset's ablation rows follow its recording
                out += self._ablations(step.label.removeprefix("record "), (step.label,))
        if not self.record:  # the datasets are there: their ablation rows first (the cheapest steps)
            first: list[Step] = []
            for behavior, k in dict.fromkeys((c.behavior, c.robots) for c in self.cells):
                name = f"{behavior}-{k}"
                if not any(name in m for m in missing):
                    first += self._ablations(name, ())
            out = first + out
        return self._without_carried(out), missing

    def _without_carried(self, steps: list[Step]) -> list[Step]:
        """`steps` less those whose files are all carried, and less the replays and recordings that no
        remaining step needs (their files are only other steps' inputs)."""
        if not self.carried:
            return steps

        def carried(s: Step) -> bool:
            return bool(s.done) and all(p.is_relative_to(self.out) and str(p.relative_to(self.out)) in self.carried
                                        for p in s.done)

        def intermediate(s: Step) -> bool:
            return s.label.endswith(" replay") or s.label.startswith("record ")

        keep = {s.label for s in steps if not intermediate(s) and not carried(s)}
        while True:
            more = {a for s in steps if s.label in keep for a in s.after} - keep
            if not more:
                return [s for s in steps if s.label in keep]
            keep |= more

    def _ablations(self, dataset: str, after: tuple[str, ...]) -> list[Step]:
        behavior, k = dataset.rsplit("-", 1)
        out = []
        for row in ROWS:
            d = self.ablation_dir(behavior, int(k), row)
            out.append(Step(f"{dataset}/ablation-{row}", [d / ablation.ABLATION_JSON],
                            _flowfl("ablate", str(self.datasets / dataset), "--row", row, "--out", str(d),
                                    "--max-steps", str(self.ablation_steps)), after))
        return out


def _fmt(v: float | None, fmt: str = "{:.4f}") -> str:
    return "-" if v is None else fmt.format(v)


def report_sections(plan: ContextPlan, res, dest: Path | None = None, carried: Sequence[str] = ()) -> list[str]:
    """This study's tables and targets (module docstring), as report lines; with `dest`, each
    dataset's ablation chart is drawn there too; `carried`: datasets whose rows come from an
    earlier results.json (said in the report)."""
    parts = ["## The context model, dataset by dataset", "",
             "ADE / FDE (m) on the test period. Flow-FL and FL: the final model of the replay; C: the centralized "
             "baseline trained for as many epochs as the Flow-FL cell had rounds (within the sweep's budget). "
             "The kinematic baselines fit their window on the training period, as `flowfl evaluate` does.", ""]
    if carried:
        parts += [f"Some rows of {', '.join(carried)} come from this report's results.json of an earlier run of "
                  "the same command (their cells were made on another machine or in an earlier session: a dataset "
                  "is recorded again bit for bit from its seed and a replay repeats its cell's bytes, so they are "
                  "not run again; `--fresh` runs everything). The loss and timing figures of those cells are not "
                  "redrawn.", ""]
    verdicts = []
    for behavior, k in dict.fromkeys((c.behavior, c.robots) for c in plan.cells):
        header = "| forecaster | " + " | ".join(f"({q:g}, {n}) {m}" for q, n in plan.settings
                                              for m in ("Flow-FL", "FL", "C")) + " |"
        lines = [f"### {behavior}, K = {k}", "", header, "|" + "---|" * (1 + 3 * len(plan.settings))]

        # the baselines are the same in every cell's evaluation: the first cell evaluated has them
        cells = [Cell(behavior, k, q, n, m) for m in plan.models for q, n in plan.settings]
        first = next((c for c in cells if res.value(c, "none", "ade", "linear_fit") is not None), cells[0])
        line_ade = res.value(first, "none", "ade", "linear_fit")
        for name, predictor in (("constant velocity", "constant_velocity"), ("least-squares line", "linear_fit")):
            v = [res.value(first, "none", m, predictor) for m in ("ade", "fde")]
            lines.append(f"| {name} | " + " | ".join(f"{_fmt(v[0])} / {_fmt(v[1])}" for _ in range(3 * len(plan.settings)))
                         + " |")
        for model in plan.models:
            row = [f"| {model} |"]
            for q, n in plan.settings:
                c = Cell(behavior, k, q, n, model)
                for mode in ("flowfl", "fl", "centralized"):
                    row.append(f" {_fmt(res.value(c, mode, 'ade'))} / {_fmt(res.value(c, mode, 'fde'))} |")
            lines.append("".join(row))
        abl = {r: _ablation(res, behavior, k, r) for r in ROWS}
        lines += ["", f"Information ablation, {behavior}, K = {k} (the context model trained centrally on the "
                  "pooled training period, each row with the same budget of minibatch steps):", "",
                  "| row | ADE (m) | FDE (m) | ADE / line | epochs (steps) |", "|---|---|---|---|---|"]
        for r in ROWS:
            a = abl[r]
            lines.append(f"| {ROW_NAMES[r]} | {_fmt(a and a.ade)} | {_fmt(a and a.fde)} | "
                         f"{_fmt(a and line_ade and a.ade / line_ade, '{:.3f}')} | "
                         f"{'-' if a is None else f'{a.epochs} ({a.steps:,})'} |")
        floor = noise_floor(plan, behavior, k)
        if floor is not None:
            lines += ["", f"A forecast that knew the neighbour's true future would still score ADE {floor:.4f} m "
                      "against the recorded one: the sightings carry white noise "
                      f"({floor / NOISE_TO_ADE:.3f} m per axis), and the mean length of such an error is "
                      f"{NOISE_TO_ADE:.3f} times that (the noise floor)."]
        parts += lines + [""]
        chart = f"ablation-{behavior}-{k}.png"
        if dest is not None and ablation_chart(res, first, abl, dest / chart, f"{behavior}, K = {k}", floor):
            parts += [f"![information ablation, {behavior}, K = {k}]({chart})", ""]
        verdicts += _targets(plan, res, behavior, k, line_ade, abl)
    parts += ["## Targets", ""] + verdicts + [""]
    return parts


#: Mean length of a 2-D error whose axes are independent N(0, s^2): sqrt(pi / 2) s.
NOISE_TO_ADE = math.sqrt(math.pi / 2)


def noise_floor(plan: ContextPlan, behavior: str, k: int) -> float | None:
    """The ADE of a perfect forecast against the noisy recorded future (the dataset's sensing noise)."""
    from flowfl import rundir
    from flowfl.errors import RunDirError

    try:
        return NOISE_TO_ADE * rundir.RunDir(plan.datasets / f"{behavior}-{k}").config().sensing.noise
    except (RunDirError, OSError):
        return None


def ablation_chart(res, first: Cell, abl: dict[str, RowScore | None], path: Path, title: str,
                   floor: float | None = None) -> bool:
    """Test ADE of the kinematic baselines and of each ablation row, one bar each; False if no row is there."""
    if not any(abl.values()):
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bars = [("constant velocity", res.value(first, "none", "ade", "constant_velocity"), "0.55"),
            ("least-squares line", res.value(first, "none", "ade", "linear_fit"), "tab:brown")]
    bars += [(ROW_NAMES[r].split(":")[0].replace(" (the context model)", ""), a and a.ade, colour)
             for (r, a), colour in zip(abl.items(), ("tab:olive", "tab:cyan", "tab:blue", "black"), strict=True)]
    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    x = range(len(bars))
    ax.bar(x, [v if v is not None else float("nan") for _, v, _ in bars], color=[c for _, _, c in bars])
    ax.set_xticks(list(x), [name for name, _, _ in bars], rotation=20, ha="right", fontsize=8)
    if floor is not None:
        ax.axhline(floor, ls="--", color="tab:red", lw=1.0, label=f"noise floor {floor:.4f} m")
        ax.legend(fontsize=8, loc="upper right")
    ax.set_ylabel("test ADE (m)")
    ax.grid(axis="y", alpha=0.3)
    ax.set_title(f"Information ablation, {title} (context model, centralized)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


@dataclass(frozen=True)
class RowScore:
    """One ablation row's figures, as the report reads them from the collected rows."""

    ade: float
    fde: float
    epochs: int
    steps: int


def ablation_rows(plan: ContextPlan) -> list[results.Row]:
    """The ablation.json files of the plan's datasets as result rows: model context, mode centralized,
    predictor `ablation_<row>`, metrics ade, fde (n: test samples), epochs and steps."""
    out = []
    for behavior, k in dict.fromkeys((c.behavior, c.robots) for c in plan.cells):
        for r in ROWS:
            path = plan.ablation_dir(behavior, k, r) / ablation.ABLATION_JSON
            if not path.exists():
                continue
            a = ablation.read(path)
            src = str(path.relative_to(plan.out))
            for metric, value, n, unit in (("ade", a.ade, a.n_test, "m"), ("fde", a.fde, a.n_test, "m"),
                                           ("epochs", a.epochs, None, "epoch"), ("steps", a.steps, None, "step")):
                out.append(results.Row(behavior, k, "context", "centralized", 0.0, 0, f"ablation_{r}", metric,
                                       value, None, n, unit, src))
    return out


def collect(plan: ContextPlan, earlier: Path | None = None) -> tuple[results.Collected, list[str]]:
    """The rows of the plan's cells and ablation rows, and the rows of `earlier` (a results.json this
    command wrote before) whose file is not here (its cell was made on another machine or in an
    earlier session); the second value lists the datasets some of whose rows are such."""
    res = results.collect(plan)
    res.rows += ablation_rows(plan)
    here = {r.source for r in res.rows}
    old = [r for r in (results.read_json(earlier) if earlier is not None else []) if r.source and r.source not in here]
    if old:
        res.rows += old
        got = {r.source for r in old}
        res.missing = [m for m in res.missing if m not in got]
    return res, sorted({f"{r.dataset}-{r.K}" for r in old})


def _ablation(res: results.Collected, behavior: str, k: int, row: str) -> RowScore | None:
    got = {r.metric: r.value for r in res.rows
           if (r.dataset, r.K, r.predictor) == (behavior, k, f"ablation_{row}")}
    if any(got.get(m) is None for m in ("ade", "fde", "epochs", "steps")):
        return None
    return RowScore(got["ade"], got["fde"], int(got["epochs"]), int(got["steps"]))


def _targets(plan: ContextPlan, res, behavior: str, k: int, line_ade: float | None,
             abl: dict[str, RowScore | None]) -> list[str]:
    """One line per (dataset, setting): the issue's three targets met or not, and why where not."""
    out = []
    goal = LINE_TARGET.get(k)
    for q, n in plan.settings:
        c, d = Cell(behavior, k, q, n, "context"), Cell(behavior, k, q, n, "delta")
        f, cen = res.value(c, "flowfl", "ade"), res.value(c, "centralized", "ade")
        delta = res.value(d, "flowfl", "ade")
        if f is None or line_ade is None or goal is None:
            out.append(f"- {behavior}-{k} ({q:g}, {n}): not run yet")
            continue
        ratio = f / line_ade
        parts = [f"Flow-FL context / line {ratio:.3f} (target <= {goal:.2f}: {'met' if ratio <= goal else 'missed'})"]
        if cen:
            parts.append(f"Flow-FL / C {f / cen:.3f} (target <= {CENTRAL_TARGET:.2f}: "
                         f"{'met' if f / cen <= CENTRAL_TARGET else 'missed'}; C / line {cen / line_ade:.3f})")
        if delta:
            parts.append(f"against the delta model's Flow-FL {f / delta:.3f} ({'not worse' if f <= delta else 'worse'})")
        line = f"- **{behavior}-{k} ({q:g}, {n})**: " + "; ".join(parts)
        oracle, sensed = abl.get("oracle"), abl.get("sensors")
        if ratio > goal and oracle is not None:
            o = oracle.ade / line_ade
            line += f". Why: the oracle reaches {o:.3f} of the line"
            if o > goal:
                line += ": the information is missing (even ground truth about the tracked robot is not below the target)"
            else:
                # the model on the observer's whole context, trained centrally: the ablation's row (c) or C
                central = [v for v in (sensed and sensed.ade, cen) if v]
                best = min(central) / line_ade if central else None
                if best is not None and best > goal:
                    line += (f", the observer's whole context {best:.3f} at best (centralized): the information "
                             "exists but the observer does not sense it")
                elif best is not None:
                    line += (f", the observer's whole context {best:.3f} at best (centralized): what the observer "
                             "senses is enough when trained centrally; the federated training falls short")
        out.append(line)
    return out


def main(args: argparse.Namespace) -> int:
    root = Path.cwd()
    behaviors = args.behaviors.split(",")
    try:
        robots = [int(x) for x in args.robots.split(",")]
    except ValueError:
        raise FlowflError(f"--robots: expected comma-separated integers, got {args.robots!r}") from None
    if args.ablation_steps < 1:
        raise FlowflError(f"--ablation-steps {args.ablation_steps}: expected at least 1")
    models = tuple(args.models.split(","))
    if not models or any(m not in MODELS for m in models) or "context" not in models:
        raise FlowflError(f"--models {args.models!r}: expected context and optionally delta, comma-separated "
                          "(the order the steps run in)")
    plan = ContextPlan(out=(args.out or root / "runs" / "context").absolute(),
                       datasets=(args.datasets or root / "runs" / "datasets").absolute(),
                       behaviors=behaviors, robots=robots, settings=SETTINGS, models=models,
                       record=not args.no_record, centralized_max_steps=args.centralized_max_steps,
                       ablation_steps=args.ablation_steps)
    dest = (args.report_dir or root / "reports") / "context"
    earlier = None if args.fresh else dest / results.JSON
    if earlier is not None:
        plan.carried = frozenset(r.source for r in results.read_json(earlier) if r.source)
    plan.out.mkdir(parents=True, exist_ok=True)
    code = 0
    if not args.report_only:
        code = Runner(plan, executor=LocalExecutor(args.jobs or default_jobs()),
                      stall_s=stall_s(args.stall_minutes)).run()
    # The command that makes the whole report (a --report-only pass writes it from cells made before).
    argv = [a for a in sys.argv[2:] if a != "--report-only"] if len(sys.argv) > 1 else []
    command = " ".join(["flowfl", "context", *argv])
    res, carried = collect(plan, earlier)
    if carried:
        log.info("rows of %s kept from the report's earlier results.json (their files are not here)", ", ".join(carried))
    path = report.write(plan, dest, command, extra=lambda res: report_sections(plan, res, dest, carried),
                        title="flowfl context: the context model and the information ablation", collected=res)
    log.info("report: %s", path)
    return code


def cmd_context(args: argparse.Namespace) -> int:
    return main(args)

