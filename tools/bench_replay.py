"""Print how fast `flowfl replay` runs over a recorded dataset (steps/s, CPU and wall time, RSS).

    python -m tools.bench_replay DATASET [--mode flowfl] [--q-f 0.2] [--quota 20] [--model paper]
                                 [--steps N] [--out DIR] [--profile FILE]

Loads the recording (timed apart), truncates it to `--steps` (default: all), replays it with the
learning settings given and prints: steps/s, simulated seconds per wall second, CPU s
(process time) and wall s of the replay loop, peak RSS, rounds complete everywhere, and the
time spent in the local epoch (training) against the rest (boards, radio, replay loop). The
machine may be shared: CPU s is the figure to compare, wall s depends on the load (printed).
`--out DIR` writes the replay directory (rounds.csv, final_model.npz ...) as `flowfl replay`
does, to check that a change leaves the results byte-identical; `--profile FILE` dumps a
cProfile of the loop.
"""

from __future__ import annotations

import argparse
import os
import resource
import time
from pathlib import Path

from flowfl.config import Config
from flowfl.experiments import replay
from flowfl.learning.scheduling import digest
from flowfl.learning.training import make_train


def _rows_digest(records) -> str:
    """sha256 of the round records as rounds.csv holds them (to compare two replays)."""
    import hashlib

    return hashlib.sha256(repr([tuple(vars(r).values()) if hasattr(r, "__dict__") else tuple(r)
                                for r in records]).encode()).hexdigest()[:16]


class _TimedTrain:
    """A robot's local epoch that adds its CPU and wall time to shared counters."""

    def __init__(self, inner, clock: dict[str, float]) -> None:
        self.inner = inner
        self.clock = clock

    def __call__(self, base, samples, epoch_seed):
        c0, w0 = time.process_time(), time.perf_counter()
        try:
            return self.inner(base, samples, epoch_seed)
        finally:
            self.clock["cpu"] += time.process_time() - c0
            self.clock["wall"] += time.perf_counter() - w0
            self.clock["epochs"] += 1


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path, help="a recorded run directory")
    parser.add_argument("--mode", default="flowfl", choices=("flowfl", "fl"))
    parser.add_argument("--q-f", type=float, default=0.2)
    parser.add_argument("--quota", type=int, default=20)
    parser.add_argument("--model", default="paper")
    parser.add_argument("--steps", type=int, default=0, help="replay only the first N steps (0: all)")
    parser.add_argument("--out", type=Path, help="write the replay directory here")
    parser.add_argument("--profile", type=Path, help="write a cProfile of the replay loop here")
    parser.add_argument("--workers", type=int, default=0,
                        help="local epochs in N worker processes (flowfl replay --workers; 0: in the replay's process)")
    args = parser.parse_args()

    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    rec = replay.load_recording(args.dataset)
    load_s = time.perf_counter() - t0
    if args.steps:
        rec.steps = min(rec.steps, args.steps)
    cfg = replay.replay_config(rec.cfg, args.mode, args.q_f, args.quota, args.model)
    clock = {"cpu": 0.0, "wall": 0.0, "epochs": 0}

    def factory(rid: int, c: Config):
        return _TimedTrain(make_train(rid, c), clock)

    profiler = None
    if args.profile:
        import cProfile

        profiler = cProfile.Profile()
    c0, w0 = time.process_time(), time.perf_counter()
    if profiler is not None:
        profiler.enable()
    if args.workers:  # epochs elsewhere: their time is not this process's (children's CPU below)
        res = replay.run(rec, cfg, workers=args.workers)
    else:
        res = replay.run(rec, cfg, train_factory=factory)
    if profiler is not None:
        profiler.disable()
        profiler.dump_stats(str(args.profile))
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    workers_cpu = kids.ru_utime + kids.ru_stime
    load1 = os.getloadavg()[0]
    if args.out:
        replay.write_outputs(args.out, rec, cfg, res)
    rounds = min((s["completed"] for s in res.summaries), default=0)
    rss_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    steps = rec.steps
    print(f"dataset {args.dataset} ({cfg.run.robots} robots), mode {args.mode}, q_F {args.q_f:g}, "
          f"quota {args.quota}, model {args.model}, {steps} steps")
    print(f"load average {load0:.1f} -> {load1:.1f} on {os.cpu_count()} cores; recording loaded in {load_s:.1f} s")
    print(f"steps/s        {steps / wall:10.0f} wall   {steps / max(cpu, 1e-9):10.0f} cpu")
    print(f"sim s / wall s {steps / 10 / wall:10.1f}        sim s / cpu s {steps / 10 / max(cpu, 1e-9):10.1f}")
    print(f"replay         {cpu:10.2f} cpu s {wall:10.2f} wall s")
    if args.workers:
        print(f"  workers      {workers_cpu:10.2f} cpu s (training, in {args.workers} processes)")
    else:
        print(f"  training     {clock['cpu']:10.2f} cpu s {clock['wall']:10.2f} wall s  ({clock['epochs']} epochs)")
        print(f"  the rest     {cpu - clock['cpu']:10.2f} cpu s {wall - clock['wall']:10.2f} wall s")
    print(f"final digest   {digest(res.final_weights)}  rounds.csv {_rows_digest(res.records)}")
    print(f"peak RSS       {rss_mib:10.0f} MiB")
    print(f"rounds         {rounds:10d} complete everywhere, final model of round {res.final_round}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
