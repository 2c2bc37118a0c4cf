"""`flowfl robustness`: run the cells that are missing (`flowfl.experiments.robustness`), then write
reports/robustness/report.md from what the cells left."""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import logging
import sys
import time
from pathlib import Path

from flowfl import jsonio, rundir
from flowfl import log as flog
from flowfl.errors import ExitCode, FlowflError
from flowfl.experiments import robustness as rb

log = logging.getLogger("flowfl.robustness")

COMMAND = "flowfl robustness --datasets runs/datasets --out runs/robustness -j 2"


def _fmt(x: float | None, digits: int = 4) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:+.1f}%"


def collect(out: Path, cells: list) -> dict:
    """cell -> its row, for the cells done."""
    rows = {}
    for c in cells:
        if (c.dir(out) / "eval" / "eval.json").exists() and (c.dir(out) / "replay.json").exists():
            rows[c] = rb.row(c, out)
    return rows


def recommend(rows: dict, datasets) -> tuple[str | None, dict]:
    """The rule with a clean cost under `CLEAN_COST` whose worst attacked ADE / own clean ADE is lowest."""
    stats = {}
    for rule in rb.RULES:
        cost, worst, within, below, n = [], None, 0, 0, 0
        for d in datasets:
            clean = next((r for c, r in rows.items() if c.dataset == d and c.rule == rule and c.attack == "none"), None)
            base = next((r for c, r in rows.items() if c.dataset == d and c.rule == "fedavg" and c.attack == "none"), None)
            if clean is None or base is None:
                continue
            cost.append(clean["ade"] / base["ade"] - 1)
            for c, r in rows.items():
                if c.dataset != d or c.rule != rule or c.attack == "none":
                    continue
                n += 1
                ratio = r["ade"] / clean["ade"]
                within += ratio <= rb.WITHIN
                below += r["ade"] < r["cv_ade"]
                if worst is None or ratio > worst[0]:
                    worst = (ratio, f"{c.attack} {c.attackers}/{c.k} on {d}")
        stats[rule] = {"cost": max(cost) if cost else None, "worst": worst, "within": within, "below_cv": below, "n": n}
    ok = [r for r in rb.RULES if stats[r]["cost"] is not None and stats[r]["cost"] < rb.CLEAN_COST and stats[r]["worst"]]
    best = min(ok, key=lambda r: stats[r]["worst"][0]) if ok else None
    return best, stats


def write(out: Path, report_dir: Path, cells: list) -> Path:
    rows = collect(out, cells)
    datasets = [d for d in rb.DATASETS if any(c.dataset == d for c in rows)]
    best, stats = recommend(rows, datasets)
    L: list[str] = []
    add = L.append
    add("# Insiders: attacks against aggregation rules")
    add("")
    add("Made by (from the repository root; the cells stay in `runs/robustness/`, gitignored; the two "
        "datasets are recorded first, 50,000 steps each, as for the paper sweep):")
    add("")
    add("```sh")
    add("for d in avoidance-15 flocking-15; do flowfl up compose/$d.toml --out runs/datasets/$d --no-progress; done")
    add(COMMAND)
    add("```")
    add("")
    q_f, quota = rb.SETTING
    add(f"Every cell is a `flowfl replay` of the recorded dataset in serverless Flow-FL, (q_F, quota) = "
        f"({q_f}, {quota}), the `{rb.MODEL}` model, with `[learning] aggregate` = the rule and `[attack]` "
        "= the attack, its attackers drawn by `[attack] fraction` (m of the K = 15 robots), then "
        "`flowfl evaluate` on the dataset's test period (the last 20% of the run, never trained on). "
        "ADE/FDE in metres, of the swarm's final model. What each attack does is in "
        "`flowfl/learning/attacks.py`; the rules are in `flowfl/learning/robust.py`.")
    add("")
    done, total = len(rows), len(cells)
    if done < total:
        add(f"**{done} of {total} cells done so far**; `-` marks a cell not run yet (the command resumes).")
        add("")
    add("## Headline")
    add("")
    add(f"Per rule, over every attack cell: the clean-run cost (ADE of its clean run over FedAvg's, the worse "
        f"of the datasets), the worst attacked ADE over its own clean ADE, and how many cells stay within "
        f"{rb.WITHIN:.2f}x of its clean ADE and below constant velocity.")
    add("")
    add("| rule | clean cost | worst attacked / clean | worst cell | within 10% | below CV |")
    add("|---|---|---|---|---|---|")
    for rule in rb.RULES:
        s = stats[rule]
        w = s["worst"]
        mark = " **(least bad)**" if rule == best else ""
        add(f"| {rule}{mark} | {_pct(s['cost'])} | {_fmt(w[0], 2) + 'x' if w else '-'} | {w[1] if w else '-'} "
            f"| {s['within']} of {s['n']} | {s['below_cv']} of {s['n']} |")
    add("")
    if best is not None:
        s = stats[best]
        meets = s["worst"][0] <= rb.WITHIN and s["below_cv"] == s["n"]
        if meets:
            add(f"Recommended: **{best}**: a clean cost under {100 * rb.CLEAN_COST:.0f}%, and every attack cell within "
                f"{100 * (rb.WITHIN - 1):.0f}% of its clean ADE and below constant velocity.")
        else:
            add(f"**No rule meets the targets** (every attack within {100 * (rb.WITHIN - 1):.0f}% of the clean ADE and "
                f"below constant velocity, clean cost under {100 * rb.CLEAN_COST:.0f}%). Least bad so far: **{best}** "
                f"(clean cost under {100 * rb.CLEAN_COST:.0f}%, smallest worst cell: {s['worst'][0]:.2f}x, "
                f"{s['worst'][1]}).")
    add("")
    for d in datasets:
        drows = {c: r for c, r in rows.items() if c.dataset == d}
        any_row = next(iter(drows.values()))
        add(f"## {d}")
        add("")
        add(f"Constant velocity ADE {_fmt(any_row['cv_ade'])} m; least-squares line {_fmt(any_row['line_ade'])} m.")
        add("")
        add("### Clean runs")
        add("")
        add("| rule | ADE | FDE | cost vs FedAvg | rounds | replicas agree |")
        add("|---|---|---|---|---|---|")
        base = next((r for c, r in drows.items() if c.rule == "fedavg" and c.attack == "none"), None)
        for rule in rb.RULES:
            r = next((r for c, r in drows.items() if c.rule == rule and c.attack == "none"), None)
            if r is None:
                add(f"| {rule} | - | - | - | - | - |")
                continue
            cost = r["ade"] / base["ade"] - 1 if base else None
            add(f"| {rule} | {_fmt(r['ade'])} | {_fmt(r['fde'])} | {_pct(cost)} | {r['rounds']} | {r['agreed']} |")
        add("")
        for m in sorted(rb.ATTACKERS):
            add(f"### {m} of 15 attackers: final ADE (m)")
            add("")
            add("`*`: more than 10% above the rule's clean ADE; `!`: not below constant velocity.")
            add("")
            add("| attack | " + " | ".join(rb.RULES) + " |")
            add("|---|" + "---|" * len(rb.RULES))
            for a in rb.ATTACKS:
                cells_txt = []
                for rule in rb.RULES:
                    r = next((r for c, r in drows.items() if c.rule == rule and c.attack == a and c.attackers == m), None)
                    clean = next((r for c, r in drows.items() if c.rule == rule and c.attack == "none"), None)
                    if r is None:
                        cells_txt.append("-")
                        continue
                    mark = ("*" if clean and r["ade"] > rb.WITHIN * clean["ade"] else "") + ("!" if r["ade"] >= r["cv_ade"] else "")
                    cells_txt.append(f"{_fmt(r['ade'])}{mark}")
                add(f"| {a} | " + " | ".join(cells_txt) + " |")
            add("")
        add("### Rounds completed, and who the honest replicas suspect (FedAvg, 3 attackers)")
        add("")
        add("Rounds: the rounds complete in every replica. Caught: the share of (honest replica, attacker) "
            "pairs in which the replica names the attacker suspect (`flowfl/learning/reputation.py`); "
            "false: honest robots named suspect, per honest replica.")
        add("")
        add("| attack | rounds (clean: {}) | agree | caught | false |".format(
            base["rounds"] if base else "-"))
        add("|---|---|---|---|---|")
        for a in rb.ATTACKS:
            r = next((r for c, r in drows.items() if c.rule == "fedavg" and c.attack == a and c.attackers == 3), None)
            if r is None:
                add(f"| {a} | - | - | - | - |")
                continue
            caught = "-" if r["caught"] is None else f"{100 * r['caught']:.0f}%"
            add(f"| {a} | {r['rounds']} | {r['agreed']} | {caught} | {r['false_suspects']:.2f} |")
        add("")
    forge = sorted((out / "forge").glob("*.json")) if (out / "forge").exists() else []
    add("## Forged entries (signed run)")
    add("")
    if forge:
        add(f"A replay with `[learning] sign_entries = true` and, every {rb.FORGE_EVERY} steps, five entries forged by "
            "robot 0 put on its radio (robot 1's update signed by robot 0, an update with a made-up signature, "
            "robot 1's update signed with another run's key, a drop of every other robot signed as robot 3, a "
            "ready mark signed as robot 4), against the same signed replay without them.")
        add("")
        add("Same rounds: every field of rounds.csv but the bytes received (the forgeries were received).")
        add("")
        add("| dataset | forged sent | refused per replica (min-max) | same final model | same rounds |")
        add("|---|---|---|---|---|")
        for f in forge:
            x = json.loads(f.read_text())
            add(f"| {x['dataset']} | {x['forged_sent']} | {min(x['refused'])}-{max(x['refused'])} "
                f"| {x['same_model']} | {x['same_rounds']} |")
    else:
        add("Not run yet.")
    add("")
    live = sorted(p for p in (out / "live").glob("*.json")) if (out / "live").exists() else []
    add("## Each attack live")
    add("")
    if live:
        add(f"`flowfl up {rb.LIVE_CONFIG} --steps {rb.LIVE_STEPS} --set learning.model=delta --set attack.kind=KIND "
            f"--set attack.robots=[{rb.LIVE_ATTACKER}]` (6 robot processes over Zenoh, robot {rb.LIVE_ATTACKER} "
            "attacking), then `flowfl replay` of that run: the replay must give the same bytes.")
        add("")
        add("| attack | final round | replay = live (model) | replay = live (rounds.csv) | what the attacker did |")
        add("|---|---|---|---|---|")
        for f in live:
            x = json.loads(f.read_text())
            acts = ", ".join(f"{k} {v}" for k, v in x["acts"].items() if k not in ("kind", "from_step")) or "-"
            add(f"| {x['attack']} | {x['final_round']} | {x['same_model']} | {x['same_rounds']} | {acts} |")
    else:
        add("Not run yet.")
    add("")
    report_dir.mkdir(parents=True, exist_ok=True)
    path = report_dir / "report.md"
    path.write_text("\n".join(L) + "\n")
    jsonio.write(report_dir / "results.json", {"rows": [rows[c] for c in cells if c in rows],
                                                "recommended": best, "rules": stats})
    return path


def run(args: argparse.Namespace) -> int:
    out, datasets = args.out, args.datasets
    cells = rb.grid()
    if not args.report_only:
        missing = [d for d in rb.DATASETS if not (datasets / d / rundir.TRAJECTORIES).exists()]
        if missing:
            log.error("no recorded dataset %s in %s: record it with flowfl up compose/%s.toml --out %s/%s",
                      missing[0], datasets, missing[0], datasets, missing[0])
            return ExitCode.BAD_INPUT
        todo = [c for c in cells if not (c.dir(out) / "eval" / "eval.json").exists()]
        log.info("robustness: %d cells, %d to run, %d at a time -> %s", len(cells), len(todo), args.jobs, out)
        t0, done, failed = time.monotonic(), 0, 0
        with concurrent.futures.ThreadPoolExecutor(max(1, args.jobs)) as pool:
            futures = {pool.submit(rb.run_cell, c, datasets, out): c for c in todo}
            for fut in concurrent.futures.as_completed(futures):
                c = futures[fut]
                done += 1
                try:
                    fut.result()
                except FlowflError as exc:
                    failed += 1
                    log.error("cell %s/%s/%s: %s", c.dataset, c.rule, c.name, exc)
                el = time.monotonic() - t0
                eta = el / done * (len(todo) - done)
                flog.show_status(sys.stderr, flog.fit_fields([
                    (f"robustness: cell {done}/{len(todo)}", 0), (f"{failed} failed", 1),
                    (f"{el / 60:.0f} min", 3), (f"ETA {eta / 60:.0f} min", 0),
                    (f"last {c.dataset} {c.rule} {c.name}", 2)],
                    flog.status_width(sys.stderr)))
        if todo:
            flog.end_status(sys.stderr)
        for d in rb.DATASETS:
            log.info("forgeries on %s: %s", d, rb.run_forge(d, datasets, out))
        if not args.no_live:
            for a in rb.ATTACKS:
                log.info("live %s: %s", a, rb.run_live(a, out))
    path = write(out, args.report_dir, cells)
    log.info("report: %s", path)
    return ExitCode.OK


def cmd_robustness(args: argparse.Namespace) -> int:
    """Run `flowfl robustness`."""
    return run(args)
