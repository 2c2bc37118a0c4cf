"""The sweep's report: our Tables II, III and IV beside the paper's, the results as data, and the figures.

Reads only the files a sweep leaves (datasets' trajectories.dat and world.json, each cell's
eval/eval.json and centralized.json) and writes into one directory: `report.md`, the tidy
`results.csv` and `results.json` (`flowfl.experiments.results`: Tables III and IV, the targets
and the Table IV chart are drawn from those rows, so the report and the data agree), the Table
IV chart (`table4-<behavior>-<K>-<model>.png`: ADE and FDE with std per mode and baseline) and
the figures (loss curves with the stopping rule's windowed average, time between rounds,
forecasts). A cell that is missing shows as "-" and is listed at the end, so a partial sweep
still reports what it has.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from flowfl import rundir
from flowfl.analysis import paper
from flowfl.experiments import results
from flowfl.experiments.plan import Cell, Plan

MODES = results.MODES
MODE_NAMES = {"centralized": "C", "fl": "FL", "flowfl": "Flow-FL"}


def _load(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _f(v: Any, fmt: str = "{:.3f}") -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return fmt.format(v)


def _pm(row: results.Row | None) -> str:
    """A row's value ± std, or "-"."""
    if row is None or row.value is None:
        return "-"
    return f"{row.value:.3f} ± {row.std:.3f}" if row.std is not None else f"{row.value:.3f}"


def table2(plan: Plan) -> tuple[str, list[str]]:
    """Table II of every dataset of the plan beside the paper's; and the datasets missing."""
    from flowfl.analysis.table2 import dataset_stats

    lines = ["| dataset | K | samples (ours) | samples (paper) | ours / paper | per robot (ours) | per robot (paper) "
             "| per robot / 10 min (ours) | per robot / 10 min (paper) |",
             "|---|---|---|---|---|---|---|---|---|"]
    missing = []
    seen = set()
    for cell in plan.cells:
        if cell.dataset in seen:
            continue
        seen.add(cell.dataset)
        ds = plan.dataset_dir(cell)
        ref = paper.TABLE2.get(cell.behavior, {}).get(cell.robots)
        try:
            world = rundir.read_world(ds / rundir.WORLD_JSON)
            samples = rundir.read_trajectories(ds / rundir.TRAJECTORIES)
            st = dataset_stats(samples, robots=cell.robots, total_steps=int(world.steps))
        except Exception:  # a dataset not recorded (yet): say so in the table
            missing.append(cell.dataset)
            lines.append(f"| {cell.behavior} | {cell.robots} | - | {ref[0]:,} | - | - | - | - | - |" if ref else
                         f"| {cell.behavior} | {cell.robots} | - | - | - | - | - | - | - |")
            continue
        window = (f"{st.per_window_mean:,.0f} ± {st.per_window_stdev:,.0f}" if st.windows else "-")
        if ref:
            lines.append(f"| {cell.behavior} | {cell.robots} | {st.samples:,} | {ref[0]:,} | {st.samples / ref[0]:.2f} "
                         f"| {st.per_robot_mean:,.0f} ± {st.per_robot_stdev:,.0f} | {ref[1]:,} ± {ref[2]:,} "
                         f"| {window} | {ref[3]} ± {ref[4]} |")
        else:
            lines.append(f"| {cell.behavior} | {cell.robots} | {st.samples:,} | - | - | "
                         f"{st.per_robot_mean:,.0f} ± {st.per_robot_stdev:,.0f} | - | {window} | - |")
    return "\n".join(lines), missing


def _settings_header(plan: Plan) -> tuple[str, str]:
    cols = " | ".join(f"({q:g}, {n})" for q, n in plan.settings)
    return f"| | | {cols} |", "|---|---|" + "---|" * len(plan.settings)


def _paper_index(q: float, n: int) -> int | None:
    try:
        return paper.SETTINGS.index((q, n))
    except ValueError:
        return None


def table3(plan: Plan, res: results.Collected, behavior: str, k: int, model: str) -> str:
    """Convergence: final validation loss, stopping round and time, rounds, barrier time."""
    cells = [c for c in plan.cells if c.behavior == behavior and c.robots == k and c.model == model]
    head, rule = _settings_header(plan)
    rows = [head, rule]
    ref = paper.TABLE3.get(behavior) if k == 60 and model == "paper" else None

    def row(label: str, mode: str, metric: str, fmt: str, ref_key: str | None = None) -> None:
        values = [_f(res.value(c, mode, metric), fmt) for c in cells]
        rows.append(f"| {label} | {MODE_NAMES[mode]} | " + " | ".join(values) + " |")
        if ref and ref_key and mode in ref.get(ref_key, {}):
            refs = []
            for c in cells:
                i = _paper_index(c.q_f, c.quota)
                refs.append(str(ref[ref_key][mode][i]) if i is not None else "-")
            rows.append(f"| *paper* | *{MODE_NAMES[mode]}* | " + " | ".join(f"*{v}*" for v in refs) + " |")

    for m in MODES:
        row("validation loss", m, "val_loss", "{:.4f}", "val_loss")
    for m in ("fl", "flowfl"):
        row("stopping round", m, "stopping_round", "{:.0f}", "stopping_round")
    for m in ("fl", "flowfl"):
        row("stopping time (s)", m, "stopping_time_s", "{:.0f}", "stopping_time_s")
    for m in ("fl", "flowfl"):
        row("rounds", m, "rounds", "{:.0f}")
    rows.append("| epochs | C | " + " | ".join(_epochs(res, c) for c in cells) + " |")
    row("time between rounds (s)", "flowfl", "round_interval_s", "{:.1f}")
    row("time between rounds (s)", "fl", "round_interval_s", "{:.1f}")
    row("barrier time (steps)", "flowfl", "barrier_steps", "{:.1f}")
    return "\n".join(rows)


def _epochs(res: results.Collected, cell: Cell) -> str:
    """The baseline's epochs; with a star and the rounds when the step budget capped them."""
    epochs, rounds = res.value(cell, "centralized", "epochs"), res.value(cell, "centralized", "rounds")
    if epochs is None:
        return "-"
    if rounds and epochs < rounds:
        return f"{epochs:.0f}* (of {rounds:.0f})"
    return f"{epochs:.0f}"


#: Table IV's rows and the chart's bars: (mode, predictor or None for the mode's model, label).
PREDICTORS = (*((m, None, MODE_NAMES[m]) for m in MODES),
              (results.BASELINE, "constant_velocity", "constant velocity"),
              (results.BASELINE, "linear_fit", "least-squares line"),
              (results.BASELINE, "zero_velocity", "zero velocity"))


def table4(plan: Plan, res: results.Collected, behavior: str, k: int, model: str) -> str:
    """Prediction quality on the test period: ADE and FDE (mean ± std), three modes and baselines."""
    cells = [c for c in plan.cells if c.behavior == behavior and c.robots == k and c.model == model]
    head, rule = _settings_header(plan)
    rows = [head, rule]
    ref = paper.TABLE4.get(behavior) if k == 60 and model == "paper" else None
    for metric in ("ade", "fde"):
        for mode, predictor, label in PREDICTORS:
            rows.append(f"| {metric.upper()} (m) | {label} | "
                        + " | ".join(_pm(res.find(c, mode, metric, predictor)) for c in cells) + " |")
            if ref and mode in MODES:
                refs = []
                for c in cells:
                    i = _paper_index(c.q_f, c.quota)
                    refs.append("{:.2f} ± {:.2f}".format(*ref[metric][mode][i]) if i is not None else "-")
                rows.append(f"| *paper* | *{MODE_NAMES[mode]}* | " + " | ".join(f"*{v}*" for v in refs) + " |")
    return "\n".join(rows)


def table4_chart(plan: Plan, res: results.Collected, behavior: str, k: int, model: str, path: Path) -> bool:
    """Table IV as a bar chart: ADE and FDE (bars: mean, whiskers: ± std) per setting, mode and baseline.

    The paper's K = 60 figures, where it has them, are drawn as black diamonds with their std.
    Write `path` and return True, or write nothing and return False when no cell has a score yet.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = [c for c in plan.cells if c.behavior == behavior and c.robots == k and c.model == model]
    if not any(res.find(c, mode, "ade", predictor) for c in cells for mode, predictor, _ in PREDICTORS):
        return False
    ref = paper.TABLE4.get(behavior) if k == 60 and model == "paper" else None
    fig, axes = plt.subplots(1, 2, figsize=(max(6.0, 2.2 * len(cells) + 2.5) * 2 / 1.6, 4.0), squeeze=False)
    width = 0.8 / len(PREDICTORS)
    x = np.arange(len(cells))
    for ax, metric in zip(axes[0], ("ade", "fde"), strict=True):
        top = 0.0
        for j, (mode, predictor, label) in enumerate(PREDICTORS):
            found = [res.find(c, mode, metric, predictor) for c in cells]
            mean = np.array([r.value if r and r.value is not None else np.nan for r in found], dtype=float)
            std = np.array([r.std if r and r.std is not None else 0.0 for r in found], dtype=float)
            pos = x - 0.4 + width * (j + 0.5)
            ax.bar(pos, mean, width * 0.92, yerr=std, capsize=2, color=CHART_COLOURS[j], label=label,
                   error_kw={"lw": 0.8, "ecolor": "0.25"})
            if np.isfinite(mean).any():
                top = max(top, float(np.nanmax(mean + std)))
            if ref and mode in MODES:
                idx = [_paper_index(c.q_f, c.quota) for c in cells]
                pm = [ref[metric][mode][i] if i is not None else (np.nan, np.nan) for i in idx]
                ax.errorbar(pos, [p[0] for p in pm], yerr=[p[1] for p in pm], fmt="D", ms=3.5, color="black",
                            elinewidth=0.8, capsize=2, label="paper (K = 60)" if mode == MODES[0] else None)
        ax.set_xticks(x, [f"({c.q_f:g}, {c.quota})" for c in cells])
        ax.set_xlabel("($q_F$, quota)")
        ax.set_ylabel(f"{metric.upper()} (m)")
        ax.set_ylim(bottom=0, top=top * 1.08 if top > 0 else 1)
        ax.grid(axis="y", alpha=0.3)
        ax.set_title(f"{metric.upper()}: mean (bar) ± std (whisker) over the test samples", fontsize=9)
    handles, labels = axes[0][0].get_legend_handles_labels()
    order = sorted(range(len(labels)), key=lambda i: labels[i].startswith("paper"))  # the paper's last
    handles, labels = [handles[i] for i in order], [labels[i] for i in order]
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 7), fontsize=8, frameon=False)
    fig.suptitle(f"Table IV: prediction quality on the test period, {behavior}, K = {k}, {model} model",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


#: One colour per `PREDICTORS` entry (C, FL, Flow-FL, then the baselines).
CHART_COLOURS = ("tab:green", "tab:orange", "tab:blue", "0.55", "tab:brown", "tab:purple")


def targets(plan: Plan, res: results.Collected) -> str:
    """The issue's targets, per dataset: better model vs constant velocity, Flow-FL vs centralized."""
    lines = ["| dataset | model | (q_F, quota) | Flow-FL ADE | C ADE | Flow-FL / C | CV ADE | model / CV "
             "| line ADE | model / line |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for c in plan.cells:
        f = res.value(c, "flowfl", "ade")
        if f is None:
            continue
        ce = res.value(c, "centralized", "ade")
        cv = res.value(c, results.BASELINE, "ade", "constant_velocity")
        line = res.value(c, results.BASELINE, "ade", "linear_fit")

        def ratio(other: float | None, f: float = f) -> str:
            return f"{f / other:.2f}" if other else "-"

        lines.append(f"| {c.dataset} | {c.model} | ({c.q_f:g}, {c.quota}) | {f:.3f} | "
                     f"{_f(ce)} | {ratio(ce)} | {_f(cv)} | {ratio(cv)} | {_f(line)} | {ratio(line)} |")
    return "\n".join(lines)


def figures(plan: Plan, dest: Path) -> list[str]:
    """Loss curves (Fig. 5, with the stopping rule's windowed average) and time between rounds (Fig. 6)
    per dataset and model; Fig. 7 copied."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from flowfl.analysis import metrics, plots

    made = []
    groups = sorted({(c.behavior, c.robots, c.model) for c in plan.cells})
    for behavior, k, model in groups:
        cells = [c for c in plan.cells if (c.behavior, c.robots, c.model) == (behavior, k, model)]
        fig, axes = plt.subplots(1, len(cells), figsize=(4.2 * len(cells), 3.4), squeeze=False, sharey=True)
        fig2, axes2 = plt.subplots(1, len(cells), figsize=(4.2 * len(cells), 3.4), squeeze=False, sharey=True)
        any_data = False
        for ax, ax2, c in zip(axes[0], axes2[0], cells, strict=True):
            for mode, style, colour in (("flowfl", "-", "tab:blue"), ("fl", "--", "tab:orange")):
                ev = _load(plan.cell_dir(c, mode) / "eval" / "eval.json")
                rounds = (ev or {}).get("rounds") or []
                if rounds:
                    any_data = True
                    series = plots.loss_series(rounds)
                    ax.plot(series.rounds, series.loss, style, color=colour, label=MODE_NAMES[mode], lw=0.9,
                            alpha=0.55)
                    if series.average:
                        ax.plot(series.average_rounds, series.average, style, color=colour, lw=1.8,
                                label=f"{MODE_NAMES[mode]}, {metrics.STOP_WINDOW}-round average")
                    ax2.plot([r["step_done"] / 10 for r in rounds], [r["interval_s"] for r in rounds], style,
                             label=MODE_NAMES[mode], lw=1.0)
            cen = _load(plan.cell_dir(c, "flowfl") / "centralized.json")
            if cen and cen.get("val_loss"):
                loss = [np.nan if v is None else v for v in cen["val_loss"]]
                ax.plot(range(1, len(loss) + 1), loss, ":", color="tab:green", label="C (epochs)", lw=1.2)
            ax.set_title(f"(q_F, quota) = ({c.q_f:g}, {c.quota})", fontsize=9)
            ax.set_xlabel("round / epoch")
            ax.set_yscale("log")
            ax2.set_title(f"({c.q_f:g}, {c.quota})", fontsize=9)
            ax2.set_xlabel("simulated time (s)")
        axes[0][0].set_ylabel("validation loss (MSE, m²)")
        axes2[0][0].set_ylabel("time since previous round (s)")
        for a in (axes[0][0], axes2[0][0]):
            if a.get_legend_handles_labels()[0]:  # nothing drawn yet (cells not run): no legend, no warning
                a.legend(fontsize=8)
        fig.suptitle(f"Validation loss, {behavior}, K = {k}, {model} model", fontsize=10)
        fig2.suptitle(f"Time between rounds, {behavior}, K = {k}, {model} model", fontsize=10)
        for f, name in ((fig, f"loss-{behavior}-{k}-{model}.png"), (fig2, f"timing-{behavior}-{k}-{model}.png")):
            f.tight_layout()
            if any_data:
                f.savefig(dest / name, dpi=110)
                made.append(name)
            plt.close(f)
        first = cells[0]
        src = plan.cell_dir(first, "flowfl") / "eval" / "trajectories.png"
        if src.exists():
            name = f"trajectories-{behavior}-{k}-{model}.png"
            shutil.copyfile(src, dest / name)
            made.append(name)
    return made


def write(plan: Plan, dest: Path, command: str, extra: Callable[[results.Collected], list[str]] | None = None,
          title: str | None = None, collected: results.Collected | None = None) -> Path:
    """Write dest/report.md (and its figures) for `plan`; return the report's path. `extra` gives a
    study's own sections (report lines, from the same collected rows), put after the targets;
    `collected`: the rows to report (default: what `results.collect` finds in the plan's cells)."""
    dest.mkdir(parents=True, exist_ok=True)
    res = collected if collected is not None else results.collect(plan)
    results.write_csv(dest / results.CSV, res.rows)
    results.write_json(dest / results.JSON, res.rows, command)
    t2, missing_ds = table2(plan)
    parts = [
        f"# {title or f'flowfl sweep: {dest.name}'}",
        "",
        "Made by:",
        "",
        f"```sh\n{command}\n```",
        "",
        "Every figure below comes from our own runs: datasets recorded live by `flowfl up` (one OS process per "
        "robot, line-of-sight range-and-bearing), learning replayed on them by `flowfl replay` (the same "
        "learning tiers as the live robots, bit for bit), scored by `flowfl evaluate` on each dataset's test "
        "period (samples that start in the last 20% of the run; nobody trains on them). Paper figures are in "
        "*italics* where the paper has them (Tables III and IV are the paper's K = 60 results only).",
        "",
        f"The same figures as data, one row per (dataset, K, model, mode, q_F, quota, predictor, metric): "
        f"[{results.CSV}]({results.CSV}), [{results.JSON}]({results.JSON}) (columns: "
        "`flowfl.experiments.results`).",
        "",
        "## Table II: datasets",
        "",
        t2,
        "",
    ]
    groups = sorted({(c.behavior, c.robots, c.model) for c in plan.cells})
    budget = (f"by the budget of {plan.centralized_max_steps:,} minibatch steps" if plan.centralized_max_steps
              else "(none here: no budget)")
    parts += ["## Table III: convergence", "",
              f"C's epochs equal the Flow-FL cell's rounds; `N* (of R)` marks a baseline cut at N epochs {budget}.",
              ""]
    for behavior, k, model in groups:
        parts += [f"### {behavior}, K = {k}, {model} model", "", table3(plan, res, behavior, k, model), ""]
    parts += ["## Table IV: prediction quality on the test period", "",
              "Bars: mean over the test samples; whiskers: ± their standard deviation"
              + (" (black diamonds: the paper's)." if any(k == 60 for _b, k, _m in groups) else "."), ""]
    for behavior, k, model in groups:
        parts += [f"### {behavior}, K = {k}, {model} model", "", table4(plan, res, behavior, k, model), ""]
        chart = f"table4-{behavior}-{k}-{model}.png"
        if table4_chart(plan, res, behavior, k, model, dest / chart):
            parts += [f"![Table IV, {behavior}, K = {k}, {model} model]({chart})", ""]
    parts += ["## Targets" if extra is None else "## The paper sweep's targets", "", targets(plan, res), ""]
    if extra is not None:
        parts += extra(res)
    made = figures(plan, dest)
    if made:
        parts += ["## Figures", ""] + [f"![{m}]({m})" for m in made] + [""]
    missing = sorted(set(res.missing))
    if missing_ds or missing:
        parts += ["## Not in this report (yet)", ""]
        parts += [f"- dataset {d}: not recorded" for d in missing_ds]
        parts += [f"- {m}" for m in missing]
        parts += ["", "Run the same command again to resume: finished steps are skipped.", ""]
    path = dest / "report.md"
    notes = dest / "notes.md"
    if notes.exists():  # hand-written discussion, kept across regenerations
        parts += ["## Discussion", "", notes.read_text().strip(), ""]
    path.write_text("\n".join(parts))
    return path
