"""Benchmark the emulation backbone: start-up time, steps/s, CPU and memory per process kind.

    python -m tools.bench_backbone [--robots 15,60] [--steps 2000] [--behavior avoidance]
                                   [--keep] [--timeout S] [FLOWFL-UP-ARGS...]

For each K it runs, as a child process,

    flowfl up compose/<behavior>-<K>.toml --steps N --out <tmp>/run \\
        --listen tcp/127.0.0.1:<free port> --no-progress [FLOWFL-UP-ARGS...]

(any argument this tool does not know is passed through to `flowfl up`, e.g. `--set
radio.range=3` or a viewer flag, so that one setting can be compared on and off; a lone `--`
also ends this tool's own arguments) and watches it from outside, without psutil:

* start-up: seconds from launching `flowfl up` until the robots' pids are known (the launcher's
  `processes.json` appears) and until all K robots are up (the world's `N of K robots up` log
  line, timed by its own time stamp, or the first world status with live == K, whichever is
  first);
* stepping: steps per wall second of the stepping phase as the world measured it (`world.json`)
  and the x-real-time factor (one step is 0.1 simulated seconds);
* per process kind (router, world, template, launcher, robots): CPU seconds (utime + stime from
  /proc/PID/stat, sampled every `--cpu-interval` s, the last value before the process exited),
  the share of one core each kind used during the stepping phase, and resident memory RSS and
  PSS from /proc/PID/smaps_rollup, the peak over `--mem-samples` rounds taken during the
  stepping phase only (evenly spaced from 10 % to 95 % of the steps, by the world's status),
  because that is when memory is at its working size. PSS divides each page shared by n processes by n, so it is the honest figure
  for robots forked from the template; RSS counts shared pages once per process. The run's total
  PSS is the largest sum over all its processes at one sampling instant.

A robot that dies early keeps the last figures sampled before it exited; the report says which
robots exited before the world finished (and with what code, from the launcher's log).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path

# The measuring code lives in flowfl.procs.bench (`flowfl bench` uses it too); these names stay
# importable from here.
from flowfl.procs.bench import (  # noqa: F401
    CLK_TCK,
    KIND_ORDER,
    MEM_FROM_FRACTION,
    ROOT,
    Proc,
    Result,
    StatusWatch,
    _log_time,
    free_port,
    meminfo_total_gib,
    read_rollup,
    read_stat,
    report,
    run_one,
    summary,
)

# ---------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    passthrough: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, passthrough = argv[:i], argv[i + 1:]
    ap = argparse.ArgumentParser(
        prog="python -m tools.bench_backbone", allow_abbrev=False,
        description=__doc__.splitlines()[0],
        epilog="Unknown arguments (and all after a lone --) are passed through to `flowfl up`.")
    ap.add_argument("--robots", default="15,60", help="comma-separated K values (default 15,60)")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--behavior", default="avoidance", help="compose/<behavior>-<K>.toml")
    ap.add_argument("--repeat", type=int, default=1, help="runs per K (default 1)")
    ap.add_argument("--cpu-interval", type=float, default=0.25, help="seconds between CPU samples")
    ap.add_argument("--mem-samples", type=int, default=10,
                    help="memory rounds, at evenly spaced steps from 10%% to 95%% of the run (default 10)")
    ap.add_argument("--mem-interval", type=float, default=5.0,
                    help="seconds between memory rounds when there is no world status (--no-status)")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds before a run is stopped")
    ap.add_argument("--no-status", action="store_true", help="do not subscribe to the world's status")
    ap.add_argument("--keep", action="store_true", help="keep the run directories")
    ap.add_argument("--scratch", type=Path, help="where run directories go (default a temp dir)")
    args, unknown = ap.parse_known_args(argv)
    passthrough = unknown + passthrough
    try:
        ks = [int(x) for x in args.robots.split(",") if x.strip()]
    except ValueError:
        ap.error(f"--robots {args.robots!r}: expected e.g. 15,60")
    try:
        nproc = len(os.sched_getaffinity(0))
    except AttributeError:
        nproc = os.cpu_count() or 1
    scratch = args.scratch or Path(tempfile.mkdtemp(prefix="bench-backbone-"))
    scratch.mkdir(parents=True, exist_ok=True)
    results: list[Result] = []
    failed = False
    try:
        for k in ks:
            for rep in range(args.repeat):
                sub = scratch / (f"rep{rep}" if args.repeat > 1 else ".")
                print(f"[bench_backbone] K={k}{f' run {rep + 1}/{args.repeat}' if args.repeat > 1 else ''}: "
                      f"running {args.steps} steps ...", file=sys.stderr, flush=True)
                res = run_one(args, k, passthrough, sub)
                results.append(res)
                print(report(res, nproc), flush=True)
                if res.code != 0 or not res.world:
                    failed = True
                    print(f"(run directory kept: {res.out}; launcher log {res.out.parent / 'launcher.log'})")
    finally:
        if not args.keep and not failed and args.scratch is None:
            shutil.rmtree(scratch, ignore_errors=True)
        elif results:
            print(f"\nrun directories: {scratch}")
    print("\nsummary")
    for res in results:
        print(summary(res))
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
