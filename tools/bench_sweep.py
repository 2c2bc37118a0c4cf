"""Time `flowfl sweep` one step at a time against several at once, and check the cells are the same bytes.

    python -m tools.bench_sweep [--datasets runs/datasets] [--out runs/bench-sweep] [--jobs 1,2]
                                [--behaviors avoidance] [--robots 15] [--settings 0.2:20,...]
                                [--models paper,delta] [--cluster ADDRESS]

Runs the same sweep once per `--jobs` value (`flowfl sweep -j N`, and once on `--cluster` if
given), each into its own directory OUT/j<N> from nothing, one after another on the same
recorded datasets (never recorded here: give them with --datasets), and prints for each: the
wall time, the CPU time of its steps (children's), and the speed-up over the first; then
whether every cell's deterministic files (`SAME`: the final model, rounds.csv, the centralized
model, eval.json without its paths, predictions.npz) are identical across the runs.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from flowfl import jsonio

SAME = ("final_model.npz", "rounds.csv", "centralized_model.npz", "eval/eval.json", "eval/predictions.npz")
#: Fields of eval.json that say where a cell lies, not what it holds.
WHERE = ("wall_s", "run_dir", "test_run_dir")


def digests(cells: Path) -> dict[str, str]:
    """sha256 (16 hex digits) of each deterministic file of each cell under `cells` (DATASET/CELL/...)."""
    out = {}
    for path in sorted(p for p in cells.glob("*/*/**/*") if p.is_file()):
        rel = path.relative_to(cells)
        inner = "/".join(rel.parts[2:])
        if inner not in SAME:
            continue
        data = path.read_bytes()
        if path.suffix == ".json":
            doc = json.loads(data)
            for key in WHERE:
                doc.pop(key, None)
            data = jsonio.dumps(dict(sorted(doc.items())), indent=None).encode()
        out[str(rel)] = hashlib.sha256(data).hexdigest()[:16]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--datasets", type=Path, default=Path("runs/datasets"))
    ap.add_argument("--out", type=Path, default=Path("runs/bench-sweep"))
    ap.add_argument("--jobs", default="1,2", help="comma-separated -j values, the first is the reference")
    ap.add_argument("--cluster", help="also run the sweep on this Dask scheduler (tcp://HOST:8786)")
    ap.add_argument("--behaviors", default="avoidance")
    ap.add_argument("--robots", default="15")
    ap.add_argument("--settings", default="0.2:20,0.2:60,0.6:20,0.6:60")
    ap.add_argument("--models", default="paper,delta")
    ap.add_argument("--keep", action="store_true", help="reuse cells of an earlier bench (resume, not a timing)")
    args = ap.parse_args()
    runs = [(f"j{j}", ["-j", j]) for j in args.jobs.split(",")]
    if args.cluster:
        runs.append(("cluster", ["--cluster", args.cluster]))
    print(f"bench_sweep: {args.behaviors} K={args.robots} settings {args.settings} models {args.models}, "
          f"{os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}", flush=True)
    rows = []
    for name, extra in runs:
        cells = args.out / name
        if cells.exists() and not args.keep:
            shutil.rmtree(cells)
        cmd = [sys.executable, "-m", "flowfl.cli", "sweep", "--name", f"bench-{name}", "--datasets",
               str(args.datasets), "--out", str(cells), "--report-dir", str(args.out / "reports"), "--no-record",
               "--behaviors", args.behaviors, "--robots", args.robots, "--settings", args.settings,
               "--models", args.models, *extra]
        before = os.times()
        t = time.perf_counter()
        code = subprocess.run(cmd).returncode
        wall = time.perf_counter() - t
        after = os.times()
        cpu = after.children_user + after.children_system - before.children_user - before.children_system
        rows.append((name, code, wall, cpu, digests(cells)))
        print(f"bench_sweep: {name}: exit {code}, {wall / 60:.1f} min wall, {cpu / 60:.1f} min CPU", flush=True)
    ref = rows[0]
    print(f"\n{'run':<10} {'exit':>4} {'wall min':>9} {'CPU min':>8} {'speed-up':>8}  cells")
    for name, code, wall, cpu, dig in rows:
        same = "reference" if dig is ref[4] else ("identical" if dig == ref[4] else
                                                   f"DIFFER: {sorted(k for k in set(dig) | set(ref[4]) if dig.get(k) != ref[4].get(k))[:4]}")
        print(f"{name:<10} {code:>4} {wall / 60:>9.1f} {cpu / 60:>8.1f} {ref[2] / wall:>7.2f}x  {same}")
    print(f"{len(ref[4])} cell files compared ({', '.join(SAME)})")
    return 0 if all(r[1] == 0 and r[4] == ref[4] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
