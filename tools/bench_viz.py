"""Print the cost per control step of `arena.log_world_step` + `panels.log_robot_step`, in us.

    python -m tools.bench_viz [--steps N] [--batch B]

The sink is a running server (`viewer.start_server(tmp, "save")`, the `rerun` CLI on
loopback). One process logs the world step of K robots (all robots, radio links of a random
geometric graph, trails every `arena.TRAIL_EVERY` steps) and the barrier panel of all K robots
(so the robot figure is K times one robot's cost). Modes: `direct` (one log call per entity per
step) and `batch` (`stream.Batch`, one send_columns per entity every B steps; one Batch for the
world and one per robot, as each process would hold). Robot stats change
at ~1 step in 3 (samples), as in a run; `log_robot_step` sends only what changed.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from flowfl.learning.scheduling import LearningStats
from flowfl.viewer import arena, panels, stream
from flowfl.viewer import serve as viewer

STATES = ["IDLE", "BARRIER", "LEARNING", "SHARING"]


def bench(url: str, k: int, steps: int, batch: int | None) -> tuple[float, float]:
    """Return (world us/step, all robots us/step)."""
    rec = viewer.open_recording("flowfl_bench", viewer.new_recording_id(), url)
    # A world process and K robot processes each batch their own rows: one Batch each here.
    world = stream.Batch(rec, batch) if batch else rec
    robots = {r: stream.Batch(rec, batch) if batch else rec for r in range(k)}
    rng = np.random.default_rng(0)
    half = 2.0 if k <= 15 else 4.0
    poses = rng.uniform(-half, half, (k, 3))
    trails = arena.Trails(k)
    prev: dict[int, LearningStats] = {}
    t_world = t_robot = 0.0
    for step in range(steps):
        poses[:, :2] += rng.normal(0, 0.01, (k, 2))
        d = np.hypot(poses[:, None, 0] - poses[None, :, 0], poses[:, None, 1] - poses[None, :, 1])
        ii, jj = np.nonzero((d < 1.0) & (d > 0))
        pairs = np.stack([ii, jj], axis=1)
        live = set(range(k))
        states = {r: STATES[(r + step // 50) % 4] for r in range(k)}
        t0 = time.perf_counter()
        arena.log_world_step(world, step, poses, pairs, live, states, trails)
        t1 = time.perf_counter()
        for r in range(k):
            s = LearningStats(state=states[r], round=1 + step // 200, completed=step // 200,
                              samples=(step + r) // 3 % 20, quota=20, quorum=max(1, k // 2),
                              ready_seen=(step // 25) % (k // 2 + 1), rejected_updates=0, bytes_sent=0,
                              bytes_received=0)
            prev[r] = panels.log_robot_step(robots[r], r, step, s, prev.get(r))
        t2 = time.perf_counter()
        t_world += t1 - t0
        t_robot += t2 - t1
    if batch:  # the last flushes are logging cost too
        t0 = time.perf_counter()
        world.flush()
        t1 = time.perf_counter()
        for b in robots.values():
            b.flush()
        t_world += t1 - t0
        t_robot += time.perf_counter() - t1
    viewer.close_recording(rec, url)
    return t_world / steps * 1e6, t_robot / steps * 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--batch", type=int, default=stream.BATCH_STEPS)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp, viewer.start_server(tmp, "save") as srv:
        print(f"sink: {srv.grpc_url} (rerun --serve-grpc --save), {args.steps} steps")
        print(f"{'K':>4} {'mode':>10} {'world us/step':>14} {'robots us/step':>15} {'per robot us':>13}")
        for k in (15, 60):
            for mode, batch in (("direct", None), (f"batch {args.batch}", args.batch)):
                w, r = bench(srv.grpc_url, k, args.steps, batch)
                print(f"{k:>4} {mode:>10} {w:>14.0f} {r:>15.0f} {r / k:>13.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
