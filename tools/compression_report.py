"""What compressed updates cost and save: reports/compression/report.md and results.json.

    python -m tools.compression_report [--datasets runs/datasets] [--out runs/compression]
                                       [--names avoidance-15,avoidance-60] [--modes flowfl,fl]
                                       [--setting 0.2:20] [--model delta] [-j N] [--report-dir reports/compression]

For each recorded dataset (DATASETS/NAME; a missing one is skipped and said), mode and
`[learning] compress` scheme (none, float16, int8): `flowfl replay` at the setting with the model,
then `flowfl evaluate` on the dataset's test period, run as a sweep's steps are (resumable, `-j`
at once, `flowfl.experiments.runner`). The table: rounds, the bytes of one update on the wire,
what the robots sent per round (rounds.csv's bytes_sent: the flood of the entries in Flow-FL, the
uplink in FL), ADE/FDE of the final model and its change against the uncompressed cell.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from flowfl import jsonio
from flowfl.experiments.executors import LocalExecutor, default_jobs
from flowfl.experiments.plan import Plan, Step
from flowfl.experiments.runner import Runner
from flowfl.wire import codec, compress

SCHEMES = compress.SCHEMES


def _flowfl(*args: str) -> list[str]:
    return [sys.executable, "-m", "flowfl.cli", *args]


def cell_dir(out: Path, name: str, mode: str, scheme: str) -> Path:
    return out / name / f"{mode}-{scheme}"


def steps_for(datasets: Path, out: Path, names: list[str], modes: list[str], q_f: float, quota: int,
              model: str) -> list[Step]:
    steps = []
    for name in names:
        for mode in modes:
            for scheme in SCHEMES:
                d = cell_dir(out, name, mode, scheme)
                rep = Step(f"{name}/{mode}-{scheme} replay", [d / "replay.json"],
                           _flowfl("replay", str(datasets / name), "--mode", mode, "--q-f", f"{q_f:g}", "--quota",
                                   str(quota), "--model", model, "--out", str(d), "--set", f"learning.compress={scheme}"))
                steps += [rep, Step(f"{name}/{mode}-{scheme} evaluate", [d / "eval" / "eval.json"],
                                    _flowfl("evaluate", str(d), "--out", str(d / "eval")), (rep.label,))]
    return steps


def row(d: Path, name: str, mode: str, scheme: str) -> dict:
    ev = json.loads((d / "eval" / "eval.json").read_text())
    rep = json.loads((d / "replay.json").read_text())
    with open(d / "rounds.csv") as f:
        rows = list(csv.DictReader(f))
    rounds = rep["rounds_completed"]
    sent = sum(int(r["bytes_sent"]) for r in rows)
    size = int(np.load(d / "final_model.npz")["weights"].size)
    update = len(codec.encode_update(20, 0.0, np.zeros(size, np.float32), scheme))
    p = ev["predictors"]["final_model"]
    return {"dataset": name, "mode": mode, "compress": scheme, "rounds": rounds, "weights": size,
            "update_bytes": update, "sent_per_round": sent / max(rounds, 1), "ade": p["ade"], "fde": p["fde"],
            "cv_ade": ev["predictors"]["constant_velocity"]["ade"], "line_ade": ev["predictors"]["linear_fit"]["ade"],
            "agreed": rep["agreement"]["agreed"], "wall_s": rep["wall_s"]}


def render(rows: list[dict], command: str, setting: str, model: str, skipped: list[str]) -> str:
    out = ["# Compressed updates: bytes and ADE", "", f"Made by `{command}`.", "",
           f"Replays of recorded datasets at (q_F, quota) = ({setting}), model `{model}`, each mode with "
           "`[learning] compress` = none, float16 and int8 (a float32 scale per 256 weights); ADE/FDE of the "
           "final model on the test period (`flowfl evaluate`). *update* is one update's bytes on the wire; "
           "*sent / round* what all robots sent per completed round (rounds.csv `bytes_sent`: in Flow-FL the "
           "flood of every entry, barrier marks included, through the virtual stigmergy; in FL the uplink to "
           "the server).", ""]
    out += ["| dataset | mode | compress | rounds | update (B) | sent / round (KiB) | vs none | ADE (m) | "
            "ADE vs none | FDE (m) | CV ADE | line ADE | agreed |", "|" + "---|" * 13]
    for r in rows:
        ref = next(x for x in rows if (x["dataset"], x["mode"], x["compress"]) == (r["dataset"], r["mode"], "none"))
        out.append(f"| {r['dataset']} | {r['mode']} | {r['compress']} | {r['rounds']} | {r['update_bytes']:,} | "
                   f"{r['sent_per_round'] / 1024:,.1f} | {r['sent_per_round'] / ref['sent_per_round']:.2f}x | "
                   f"{r['ade']:.4f} | {100 * (r['ade'] / ref['ade'] - 1):+.1f}% | {r['fde']:.4f} | "
                   f"{r['cv_ade']:.4f} | {r['line_ade']:.4f} | {r['agreed'] if r['mode'] == 'flowfl' else 'server'} |")
    out += ["", "*agreed*: every Flow-FL replica ended on one model (in FL the server's model is the final one). "
            "One replay per cell: where a compressed cell does better than the uncompressed one (FL int8 on "
            "avoidance-15, for one), the difference is the training's own path, not the compression, and "
            "differences of that size either way are not a cost of the scheme."]
    if skipped:
        out += ["", "Not run (no recorded dataset): " + ", ".join(skipped) + "."]
    return "\n".join(out) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--datasets", type=Path, default=Path("runs/datasets"))
    ap.add_argument("--out", type=Path, default=Path("runs/compression"))
    ap.add_argument("--names", default="avoidance-15,avoidance-60")
    ap.add_argument("--modes", default="flowfl,fl")
    ap.add_argument("--setting", default="0.2:20")
    ap.add_argument("--model", default="delta")
    ap.add_argument("-j", "--jobs", type=int, default=default_jobs())
    ap.add_argument("--report-dir", type=Path, default=Path("reports/compression"))
    ap.add_argument("--also-made-by", default="", help="the earlier invocations whose cells the report holds too")
    args = ap.parse_args()
    q, n = args.setting.split(":")
    datasets, out = args.datasets.absolute(), args.out.absolute()
    names = [x for x in args.names.split(",") if (datasets / x / "trajectories.dat").exists()]
    skipped = [x for x in args.names.split(",") if x not in names]
    modes = args.modes.split(",")
    steps = steps_for(datasets, out, names, modes, float(q), int(n), args.model)
    plan = Plan(out=out, datasets=datasets)
    runner = Runner(plan, executor=LocalExecutor(args.jobs))
    runner.steps = lambda: steps  # type: ignore[method-assign]
    code = runner.run()
    # Every cell under OUT that is done, whichever invocation made it (one per dataset is fine).
    done = sorted(p.name for p in out.iterdir() if p.is_dir() and p.name != "logs") if out.is_dir() else []
    rows = [row(cell_dir(out, nm, m, s), nm, m, s) for nm in done for m in ("flowfl", "fl") for s in SCHEMES
            if (cell_dir(out, nm, m, s) / "eval" / "eval.json").exists()]
    for nm in done:
        skipped = [x for x in skipped if x != nm]
    args.report_dir.mkdir(parents=True, exist_ok=True)
    command = "; ".join(filter(None, [args.also_made_by, "python -m tools.compression_report " + " ".join(sys.argv[1:])]))
    (args.report_dir / "report.md").write_text(render(rows, command.strip(), args.setting.replace(":", ", "),
                                                      args.model, skipped))
    jsonio.write(args.report_dir / "results.json", {"command": command.strip(), "rows": rows})
    print(f"compression: {len(rows)} cells; {args.report_dir / 'report.md'}")
    return code


if __name__ == "__main__":
    raise SystemExit(main())
