"""Print the wall time per control step of the physics world (physics + sensors) per arena.

    python -m tools.bench_sim [--steps N]

Wheel commands are a fixed random draw per robot (no controllers), so the figure is the world's
own cost: one `Sim.step` (10 pymunk substeps, food and light bookkeeping) plus one
`Sim.sensors()` and one `Sim.neighbours()` per control step.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from world.sim import Sim

BEHAVIORS = ("avoidance", "flocking", "foraging", "mixed")


def bench(behavior: str, k: int, steps: int) -> tuple[float, float, float]:
    """Return the mean ms per step of physics, sensors and neighbours."""
    sim = Sim(behavior, k, seed=0)
    wheels = np.random.default_rng(0).uniform(0.0, 0.1, (k, 2))
    t_phys = t_sens = t_nb = 0.0
    for _ in range(steps):
        t0 = time.perf_counter()
        sim.step(wheels)
        t1 = time.perf_counter()
        sim.sensors()
        t2 = time.perf_counter()
        sim.neighbours(2.0)
        t3 = time.perf_counter()
        t_phys += t1 - t0
        t_sens += t2 - t1
        t_nb += t3 - t2
    return tuple(1e3 * t / steps for t in (t_phys, t_sens, t_nb))  # type: ignore[return-value]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300)
    args = parser.parse_args()
    print(
        f"{'arena':<10} {'K':>3} {'physics ms':>11} {'sensors ms':>11} {'total ms':>9} {'neighbours ms':>14}"
    )
    for behavior in BEHAVIORS:
        for k in (15, 60):
            phys, sens, nb = bench(behavior, k, args.steps)
            print(
                f"{behavior:<10} {k:>3} {phys:>11.3f} {sens:>11.3f} {phys + sens:>9.3f} {nb:>14.3f}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
