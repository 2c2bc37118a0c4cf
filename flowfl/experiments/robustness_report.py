"""`flowfl robustness`: run the cells that are missing (`flowfl.experiments.robustness`), then write
reports/robustness/report.md from what the cells left."""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import logging
import os
import sys
import time
from pathlib import Path

from flowfl import jsonio, rundir
from flowfl import log as flog
from flowfl.errors import ExitCode, FlowflError
from flowfl.experiments import robustness as rb
from flowfl.experiments.runner import stall_s
from flowfl.learning.barrier import quorum_for

log = logging.getLogger("flowfl.robustness")

COMMAND = "flowfl robustness --datasets runs/datasets --out runs/robustness -j 2"
#: The report and results.json are rewritten every this many cells while the grid runs.
REPORT_EVERY = 10


def _fmt(x: float | None, digits: int = 4) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:+.1f}%"


def kept_rows(report_dir: Path, digests: dict[str, str] | None) -> dict[tuple, dict]:
    """The rows of an earlier results.json, by cell key, that still stand: made from the dataset of
    the same digest (`digests`: dataset -> digest of the dataset present; None: keep every row, as
    when only the report is written). They let the grid span machines whose runs/ is gone."""
    path = report_dir / "results.json"
    if not path.exists():
        return {}
    try:
        rows = json.loads(path.read_text())["rows"]
    except (ValueError, KeyError, TypeError) as exc:
        raise FlowflError(f"{path}: not a robustness results file ({exc}); move it away to start afresh") from exc
    out = {}
    for r in rows:
        if "setting" not in r or not r.get("dataset_digest"):
            continue
        if digests is not None and digests.get(r["dataset"]) != r["dataset_digest"]:
            continue
        out[(r["setting"], r["dataset"], r["rule"], r["attack"], r["attackers"])] = r
    return out


def restore_checks(report_dir: Path, out: Path, digests: dict[str, str]) -> int:
    """Put the forgery and live results an earlier results.json holds back under `out` (a forgery
    result only for the dataset of the same digest), so that they are not run again; how many."""
    path = report_dir / "results.json"
    if not path.exists():
        return 0
    try:
        held = json.loads(path.read_text())
        forge, live = held.get("forge", []), held.get("live", [])
    except (ValueError, AttributeError) as exc:
        raise FlowflError(f"{path}: not a robustness results file ({exc}); move it away to start afresh") from exc
    n = 0
    for x in forge:
        dest = out / "forge" / f"{x['dataset']}.json"
        if not dest.exists() and x.get("dataset_digest") and digests.get(x["dataset"]) == x["dataset_digest"]:
            dest.parent.mkdir(parents=True, exist_ok=True)
            jsonio.write(dest, x)
            n += 1
    for x in live:
        dest = out / "live" / f"{x['attack']}.json"
        if not dest.exists():
            dest.parent.mkdir(parents=True, exist_ok=True)
            jsonio.write(dest, x)
            n += 1
    return n


def collect(out: Path, cells: list, kept: dict[tuple, dict] | None = None,
            digests: dict[str, str] | None = None) -> dict:
    """cell -> its row, for the cells done here (run directories under `out`) or kept (`kept_rows`);
    `digests` (dataset -> `rb.dataset_digest`) go into the rows of run directories."""
    rows = {}
    for c in cells:
        if (c.dir(out) / "eval" / "eval.json").exists() and (c.dir(out) / "replay.json").exists():
            r = rb.row(c, out, (digests or {}).get(c.dataset))
            if r["dataset_digest"] is None and kept and c.key in kept:
                r["dataset_digest"] = kept[c.key]["dataset_digest"]
            rows[c] = r
        elif kept and c.key in kept:
            rows[c] = kept[c.key]
    return rows


def _pick(rows: dict, setting: tuple, rule: str, attack: str, attackers: int, dataset: str | None = None) -> dict | None:
    """The row of that cell among `rows` (cell -> row; any dataset if None), or None."""
    return next((r for c, r in rows.items() if c.setting == setting and c.rule == rule and c.attack == attack
                 and c.attackers == attackers and dataset in (None, c.dataset)), None)


def defence_name(setting: tuple[float, int], rule: str) -> str:
    return f"{rule} at ({setting[0]}, {setting[1]})"


def recommend(rows: dict, datasets) -> tuple[tuple | None, dict]:
    """The defence (setting, rule) with a clean cost under `CLEAN_COST` whose worst attacked ADE /
    own clean ADE is lowest. The clean cost is against FedAvg at the paper's setting, the default a
    defence replaces, on the worse of the datasets."""
    stats = {}
    for setting in rb.SETTINGS:
        for rule in rb.RULES:
            cost, worst, within, below, n = [], None, 0, 0, 0
            for d in datasets:
                clean = _pick(rows, setting, rule, "none", 0, d)
                base = _pick(rows, rb.PAPER_SETTING, "fedavg", "none", 0, d)
                if clean is None or base is None:
                    continue
                cost.append(clean["ade"] / base["ade"] - 1)
                for c, r in rows.items():
                    if c.dataset != d or c.setting != setting or c.rule != rule or c.attack == "none":
                        continue
                    n += 1
                    ratio = r["ade"] / clean["ade"]
                    within += ratio <= rb.WITHIN
                    below += r["ade"] < r["cv_ade"]
                    if worst is None or ratio > worst[0]:
                        worst = (ratio, f"{c.attack} {c.attackers}/{c.k} on {d}")
            stats[(setting, rule)] = {"cost": max(cost) if cost else None, "worst": worst, "within": within,
                                      "below_cv": below, "n": n}
    ok = [k for k, s in stats.items() if s["cost"] is not None and s["cost"] < rb.CLEAN_COST and s["worst"]]
    best = min(ok, key=lambda k: stats[k]["worst"][0]) if ok else None
    return best, stats


def meets(s: dict, total: int) -> bool:
    """Whether a defence's stats meet the targets over all `total` of its attack cells."""
    return s["n"] == total and s["worst"] is not None and s["worst"][0] <= rb.WITHIN and s["below_cv"] == s["n"]


def _rules_at(cells: list, setting: tuple, m: int | None = None) -> list[str]:
    """The rules the grid `cells` runs at that setting (and with m attackers, if given)."""
    return [r for r in rb.RULES if any(c.setting == setting and c.rule == r and m in (None, c.attackers)
                                       for c in cells)]


def _intro(rows: dict, cells: list) -> list[str]:
    """The title, how the report is made, what a cell is, and the honest majorities a setting gives."""
    L = ["# Insiders: attacks against aggregation rules", ""]
    add = L.append
    add("Made by (from the repository root; the cells stay in `runs/robustness/`, gitignored; the two "
        "datasets are recorded first, 50,000 steps each, as for the paper sweep):")
    add("")
    add("```sh")
    add("for d in avoidance-15 flocking-15; do flowfl up compose/$d.toml --out runs/datasets/$d --no-progress; done")
    add(COMMAND)
    add("```")
    add("")
    settings = ", ".join(f"({q}, {n})" for q, n in rb.SETTINGS)
    add(f"Every cell is a `flowfl replay` of the recorded dataset in serverless Flow-FL at (q_F, quota) = one "
        f"of {settings}, the `{rb.MODEL}` model, with `[learning] aggregate` = the rule and `[attack]` "
        "= the attack, its attackers drawn by `[attack] fraction` (m of the K = 15 robots), then "
        "`flowfl evaluate` on the dataset's test period (the last 20% of the run, never trained on). "
        "ADE/FDE in metres, of the swarm's final model. What each attack does is in "
        "`flowfl/learning/attacks.py`; the rules are in `flowfl/learning/robust.py`. A defence is a rule "
        "at a setting: at (0.2, 20) a round has 3 learners, so a round in which 2 of the 3 attack has "
        "no honest majority and no rule of the round's updates alone can outvote them; at (0.6, 60) a "
        "round has 9 learners and 3 attackers are always a minority.")
    add("")
    L += _majorities(rows)
    add("")
    done, total = len(rows), len(cells)
    if done < total:
        add(f"**{done} of {total} cells done so far**; `-` marks a cell not run yet (the command resumes).")
        add("")
    return L


def _majorities(rows: dict) -> list[str]:
    """Per setting and attacker count: the rounds without an honest majority, expected and measured."""
    L = ["| (q_F, quota) | learners a round | attackers | rounds without an honest majority, learners drawn "
         "at random | measured (FedAvg, every attack at that count, both datasets) |",
         "|---|---|---|---|---|"]
    for setting in rb.SETTINGS:
        for m in sorted(rb.ATTACKERS):
            got = [(r["no_majority_rounds"], r["rounds"]) for c, r in rows.items() if c.setting == setting
                   and c.rule == "fedavg" and c.attackers == m and r.get("no_majority_rounds") is not None]
            measured = (f"{sum(a for a, _ in got)} of {sum(b for _, b in got)} rounds "
                        f"({100 * sum(a for a, _ in got) / max(1, sum(b for _, b in got)):.1f}%)") if got else "-"
            L.append(f"| {setting} | {quorum_for(setting[0], 15)} | {m} of 15 | "
                     f"{100 * rb.no_majority_share(15, setting[0], m):.1f}% | {measured} |")
    return L


def _headline(stats: dict, best: tuple | None, per_defence: dict, cells: list) -> list[str]:
    """Per defence its clean cost and worst attacked cell, and the recommended (or least bad) one."""
    L = ["## Headline", ""]
    add = L.append
    add(f"Per defence, over its attack cells: the clean-run cost (its clean ADE over FedAvg's at the paper's "
        f"setting {rb.PAPER_SETTING}, the worse of the datasets), the worst attacked ADE over its own clean "
        f"ADE, and how many cells stay within {rb.WITHIN:.2f}x of its clean ADE and below constant velocity.")
    add("")
    add("| defence | clean cost | worst attacked / clean | worst cell | within 10% | below CV |")
    add("|---|---|---|---|---|---|")
    for k, s in stats.items():
        if k[1] not in _rules_at(cells, k[0]):
            continue
        w = s["worst"]
        mark = " **(recommended)**" if k == best and meets(s, per_defence[k]) else (
            " **(least bad)**" if k == best else "")
        add(f"| {defence_name(*k)}{mark} | {_pct(s['cost'])} | {_fmt(w[0], 2) + 'x' if w else '-'} | "
            f"{w[1] if w else '-'} | {s['within']} of {s['n']} | {s['below_cv']} of {s['n']} |")
    add("")
    if best is not None:
        s = stats[best]
        if meets(s, per_defence[best]):
            add(f"Recommended: **{defence_name(*best)}**: a clean cost under {100 * rb.CLEAN_COST:.0f}%, and every "
                f"attack cell within {100 * (rb.WITHIN - 1):.0f}% of its clean ADE and below constant velocity.")
        else:
            add(f"**No defence meets the targets** (every attack within {100 * (rb.WITHIN - 1):.0f}% of the clean "
                f"ADE and below constant velocity, clean cost under {100 * rb.CLEAN_COST:.0f}%, all "
                f"{per_defence[best]} attack cells run). Least bad so far: **{defence_name(*best)}** (clean cost "
                f"under {100 * rb.CLEAN_COST:.0f}%, smallest worst cell: {s['worst'][0]:.2f}x, {s['worst'][1]}).")
    add("")
    return L


def _dataset(d: str, rows: dict, cells: list) -> list[str]:
    """The section of dataset `d`: its baselines, clean runs, attacked ADEs, and rounds and suspects."""
    drows = {c: r for c, r in rows.items() if c.dataset == d}
    any_row = next(iter(drows.values()))
    L = [f"## {d}", "",
         f"Constant velocity ADE {_fmt(any_row['cv_ade'])} m; least-squares line {_fmt(any_row['line_ade'])} m.", ""]
    L += _clean_runs(drows, cells)
    for setting in rb.SETTINGS:
        for m in sorted(rb.ATTACKERS):
            L += _attacked(drows, cells, setting, m)
    for setting in rb.SETTINGS:
        L += _rounds_and_suspects(drows, setting)
    return L


def _clean_runs(drows: dict, cells: list) -> list[str]:
    """One dataset's clean runs (`drows`: its rows), each rule at each setting."""
    L = ["### Clean runs", "",
         "| setting | rule | ADE | FDE | cost vs FedAvg at the paper's setting | rounds | replicas agree |",
         "|---|---|---|---|---|---|---|"]
    base = _pick(drows, rb.PAPER_SETTING, "fedavg", "none", 0)
    for setting in rb.SETTINGS:
        for rule in _rules_at(cells, setting):
            r = _pick(drows, setting, rule, "none", 0)
            if r is None:
                L.append(f"| {setting} | {rule} | - | - | - | - | - |")
                continue
            cost = r["ade"] / base["ade"] - 1 if base else None
            L.append(f"| {setting} | {rule} | {_fmt(r['ade'])} | {_fmt(r['fde'])} | {_pct(cost)} | {r['rounds']} "
                     f"| {r['agreed']} |")
    L.append("")
    return L


def _attacked(drows: dict, cells: list, setting: tuple, m: int) -> list[str]:
    """One dataset's final ADE under each attack by `m` attackers at `setting`, one column per rule."""
    here = _rules_at(cells, setting, m)
    L = [f"### {m} of 15 attackers at (q_F, quota) = {setting}: final ADE (m)", "",
         "`*`: more than 10% above the rule's clean ADE at this setting; `!`: not below constant velocity.", "",
         "| attack | " + " | ".join(here) + " |", "|---|" + "---|" * len(here)]
    for a in rb.ATTACKS:
        cells_txt = []
        for rule in here:
            r, clean = _pick(drows, setting, rule, a, m), _pick(drows, setting, rule, "none", 0)
            if r is None:
                cells_txt.append("-")
                continue
            mark = (("*" if clean and r["ade"] > rb.WITHIN * clean["ade"] else "")
                    + ("!" if r["ade"] >= r["cv_ade"] else ""))
            cells_txt.append(f"{_fmt(r['ade'])}{mark}")
        L.append(f"| {a} | " + " | ".join(cells_txt) + " |")
    L.append("")
    return L


def _rounds_and_suspects(drows: dict, setting: tuple) -> list[str]:
    """One dataset's rounds, honest majorities and suspects under FedAvg with 3 attackers at `setting`."""
    base_s = _pick(drows, setting, "fedavg", "none", 0)
    L = [f"### Rounds, honest majorities, and who the honest replicas suspect (FedAvg at {setting}, "
         "3 attackers)", "",
         "Rounds: the rounds complete in every replica; no majority: rounds whose learners were at least "
         "half attackers. Caught: the share of (honest replica, attacker) pairs in which the replica names "
         "the attacker suspect (`flowfl/learning/reputation.py`); false: honest robots named suspect, per "
         "honest replica.", "",
         "| attack | rounds (clean: {}) | no majority | agree | caught | false |".format(
             base_s["rounds"] if base_s else "-"),
         "|---|---|---|---|---|---|"]
    for a in rb.ATTACKS:
        r = _pick(drows, setting, "fedavg", a, 3)
        if r is None:
            L.append(f"| {a} | - | - | - | - | - |")
            continue
        caught = "-" if r["caught"] is None else f"{100 * r['caught']:.0f}%"
        nm = r.get("no_majority_rounds")
        L.append(f"| {a} | {r['rounds']} | {'-' if nm is None else nm} | {r['agreed']} | {caught} "
                 f"| {r['false_suspects']:.2f} |")
    L.append("")
    return L


def _forgeries(forge: list[Path]) -> list[str]:
    """The forged-entries check, from its result files (one per dataset)."""
    L = ["## Forged entries (signed run)", ""]
    add = L.append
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
    return L


def _live(live: list[Path]) -> list[str]:
    """Each attack in a live run and its replay, from their result files (one per attack)."""
    L = ["## Each attack live", ""]
    add = L.append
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
    return L


def write(out: Path, report_dir: Path, cells: list, kept: dict[tuple, dict] | None = None,
          digests: dict[str, str] | None = None) -> Path:
    """Write REPORT_DIR/report.md and results.json from the cells done under `out` or `kept`."""
    rows = collect(out, cells, kept, digests)
    datasets = [d for d in rb.DATASETS if any(c.dataset == d for c in rows)]
    best, stats = recommend(rows, datasets)
    per_defence = {k: sum(1 for c in cells if (c.setting, c.rule) == k and c.attack != "none") for k in stats}
    forge = sorted((out / "forge").glob("*.json")) if (out / "forge").exists() else []
    live = sorted(p for p in (out / "live").glob("*.json")) if (out / "live").exists() else []
    L = _intro(rows, cells) + _headline(stats, best, per_defence, cells)
    for d in datasets:
        L += _dataset(d, rows, cells)
    L += _forgeries(forge) + _live(live)
    report_dir.mkdir(parents=True, exist_ok=True)
    path = report_dir / "report.md"
    tmp = path.with_suffix(".md.tmp")  # written aside, then renamed: the grid rewrites it as it goes
    tmp.write_text("\n".join(L) + "\n")
    os.replace(tmp, path)
    jsonio.write(report_dir / "results.json", {
        "rows": [rows[c] for c in cells if c in rows],
        "forge": [json.loads(f.read_text()) for f in forge],
        "live": [json.loads(f.read_text()) for f in live],
        "recommended": defence_name(*best) if best and meets(stats[best], per_defence[best]) else None,
        "least_bad": defence_name(*best) if best else None,
        "defences": {defence_name(*k): v for k, v in stats.items()}})
    return path


def run(args: argparse.Namespace) -> int:
    out, datasets = args.out, args.datasets
    stall = stall_s(args.stall_minutes)
    cells = rb.grid()
    kept = kept_rows(args.report_dir, None)
    digests = {d: rb.cached_digest(datasets / d) for d in rb.DATASETS if (datasets / d / rundir.TRAJECTORIES).exists()}
    if not args.fresh:
        restore_checks(args.report_dir, out, digests)
    if not args.report_only:
        missing = [d for d in rb.DATASETS if not (datasets / d / rundir.TRAJECTORIES).exists()]
        if missing:
            log.error("no recorded dataset %s in %s: record it with flowfl up compose/%s.toml --out %s/%s",
                      missing[0], datasets, missing[0], datasets, missing[0])
            return ExitCode.BAD_INPUT
        kept = {} if args.fresh else kept_rows(args.report_dir, digests)
        todo = [c for c in cells if not (c.dir(out) / "eval" / "eval.json").exists() and c.key not in kept]
        log.info("robustness: %d cells, %d kept from %s, %d to run, %d at a time -> %s", len(cells),
                 sum(1 for c in cells if c.key in kept), args.report_dir / "results.json", len(todo), args.jobs, out)
        t0, done, failed = time.monotonic(), 0, 0
        with concurrent.futures.ThreadPoolExecutor(max(1, args.jobs)) as pool:
            futures = {pool.submit(rb.run_cell, c, datasets, out, stall): c for c in todo}
            for fut in concurrent.futures.as_completed(futures):
                c = futures[fut]
                done += 1
                try:
                    fut.result()
                except FlowflError as exc:
                    failed += 1
                    log.error("cell %s/%s/%s/%s: %s", c.setting_name, c.dataset, c.rule, c.name, exc)
                if done % REPORT_EVERY == 0:  # results.json keeps the cells if runs/ is lost
                    write(out, args.report_dir, cells, kept, digests)
                el = time.monotonic() - t0
                eta = el / done * (len(todo) - done)
                flog.show_status(sys.stderr, flog.fit_fields([
                    (f"robustness: cell {done}/{len(todo)}", 0), (f"{failed} failed", 1),
                    (f"{el / 60:.0f} min", 3), (f"ETA {eta / 60:.0f} min", 0),
                    (f"last {c.setting_name} {c.dataset} {c.rule} {c.name}", 2)],
                    flog.status_width(sys.stderr)))
        if todo:
            flog.end_status(sys.stderr)
        for d in rb.DATASETS:
            log.info("forgeries on %s: %s", d, rb.run_forge(d, datasets, out))
        if not args.no_live:
            for a in rb.ATTACKS:
                log.info("live %s: %s", a, rb.run_live(a, out, stall))
    path = write(out, args.report_dir, cells, kept, digests)
    log.info("report: %s", path)
    return ExitCode.OK


def cmd_robustness(args: argparse.Namespace) -> int:
    """Run `flowfl robustness`."""
    return run(args)
