"""The information ablation: the context model fed less, or more, than the observer sensed.

Rows (a)-(d) of `reports/context/` train and score the same model (`[learning] model =
"context"`) on the same samples with their context changed by `ablate`:

- (a) "track": every context column zero: the track alone;
- (b) "neighbours": the other neighbours' slots kept, the observer's own columns zero;
- (c) "sensors": the whole context the observer recorded (the model as robots run it);
- (d) "oracle": the oracle context below, ground truth the observer never had.

## The oracle context

A context model (`flowfl.learning.model.ContextForecaster`) reads, per observed step, a row of
`flowfl.wire.context`'s layout: what the *observer* sensed. The oracle fills the same layout with
what the *tracked* robot's own controller reacts to, taken from the world's ground truth:

| columns | the observer's context | the oracle |
|---|---|---|
| `own_xy` | the observer's position | the tracked robot's true position |
| `own_heading` | the observer's heading | the tracked robot's true heading |
| `others` | the 4 other neighbours the observer saw, nearest to the tracked robot | the 4 robots truly nearest to the tracked robot within sensing range, seen or not |
| `proximity` | the observer's 8 rays (0.25 m) | the tracked robot's 8 rays, `REACH` long (walls, boxes, cylinders, robots) |
| `light` | the observer's light vector | the tracked robot's light vector |

all in the sample's frame (the observer's true pose at the sample's start), float32. The same
architecture fed this row is row (d) of `reports/context/`: how much of a neighbour's next 4.8 s
is predictable at all from its surroundings; the gap to the observer's own context is what the
observer's sensing misses. It needs a run recorded with `[run] record_context = true`
(`poses.dat` and `readings.bin`) and is never a robot's input: only evaluation code imports this
module.

The rays are `REACH` (0.5 m) long rather than the sensors' 0.25 m: an avoidance robot at 0.05 m/s
covers 0.24 m in the 4.8 s forecast, and turns when its front rays read 0.25 (an obstacle 0.19 m
ahead), so what makes it turn within the forecast lies up to ~0.43 m ahead now.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from flowfl import rundir
from flowfl.config import Config
from flowfl.wire.context import (
    CONTEXT_DTYPE,
    CONTEXT_FEATURES,
    CONTEXT_STEPS,
    LIGHT,
    NEIGHBOURS,
    OTHERS,
    PROXIMITY,
)
from flowfl.wire.messages import Sample

#: The rows of the ablation, in order.
ROWS = ("track", "neighbours", "sensors", "oracle")

#: Length of the oracle's rays, m.
REACH = 0.5
#: Samples handled at once (bounds the memory of the nearest-robot search at K = 60).
CHUNK = 2048


def rays(cfg: Config, poses: np.ndarray, reach: float = REACH) -> np.ndarray:
    """Every robot's 8 rays of length `reach` at every step of `poses` (T, K, 3): (T, K, 8) float32.

    The arena (walls, boxes, cylinders) is rebuilt from the run's config, as the world built it.
    """
    from world.sim import Sim
    from world.step import arena_params

    r = cfg.run
    sim = Sim(r.behavior, r.robots, r.seed, arena_params(cfg),
              line_of_sight=cfg.sensing.line_of_sight, robots_block=cfg.sensing.robots_block)
    out = np.empty(poses.shape[:2] + (8,), np.float32)
    for t in range(len(poses)):
        out[t] = sim.proximity(poses[t], reach)
    return out


def contexts(samples: Sequence[Sample], steps: np.ndarray, poses: np.ndarray, readings: np.ndarray,
             long_rays: np.ndarray, sense_range: float) -> np.ndarray:
    """The oracle context of each sample, (N, 32, 26) float32 (module docstring).

    `steps`/`poses` as `rundir.read_poses` gives them (T,), (T, K, 3); `readings` (T, K, 10) from
    readings.bin, `long_rays` (T, K, 8) from `rays`, all indexed by the same steps.
    """
    n = len(samples)
    out = np.zeros((n, CONTEXT_STEPS, CONTEXT_FEATURES), CONTEXT_DTYPE)
    if n == 0:
        return out
    if len(steps) == 0 or not (np.diff(steps) == 1).all():
        raise ValueError("poses must hold consecutive steps")
    first = int(steps[0])
    start = np.array([s.start for s in samples], np.int64) - first
    obs = np.array([s.observer for s in samples], np.int64)
    tracked = np.array([s.neighbour for s in samples], np.int64)
    if start.min() < 0 or start.max() + CONTEXT_STEPS > len(steps):
        raise ValueError("a sample's observed steps are outside the recorded poses")
    offs = np.arange(CONTEXT_STEPS)
    for lo in range(0, n, CHUNK):
        sl = slice(lo, min(n, lo + CHUNK))
        t = start[sl, None] + offs[None, :]  # (m, 32)
        j = tracked[sl, None]
        origin = poses[start[sl], obs[sl]]  # (m, 3): the sample's frame
        c0, s0 = np.cos(origin[:, 2])[:, None], np.sin(origin[:, 2])[:, None]
        me = poses[t, j]  # (m, 32, 3)
        dx, dy = me[..., 0] - origin[:, None, 0], me[..., 1] - origin[:, None, 1]
        block = out[sl]
        block[..., 0], block[..., 1] = c0 * dx + s0 * dy, -s0 * dx + c0 * dy
        dth = me[..., 2] - origin[:, None, 2]
        cd, sd = np.cos(dth), np.sin(dth)
        block[..., 2], block[..., 3] = cd, sd
        everyone = poses[t]  # (m, 32, K, 3)
        d2 = (everyone[..., 0] - me[..., None, 0]) ** 2 + (everyone[..., 1] - me[..., None, 1]) ** 2
        d2[np.arange(d2.shape[0])[:, None], offs[None, :], j] = np.inf  # not itself
        nearest = np.argsort(d2, axis=-1, kind="stable")[..., :NEIGHBOURS]  # ties by robot id
        nd2 = np.take_along_axis(d2, nearest, axis=-1)
        there = nd2 <= sense_range * sense_range
        ox = np.take_along_axis(everyone[..., 0], nearest, axis=-1) - origin[:, None, None, 0]
        oy = np.take_along_axis(everyone[..., 1], nearest, axis=-1) - origin[:, None, None, 1]
        slots = np.zeros(nearest.shape + (3,))
        slots[..., 0] = np.where(there, c0[..., None] * ox + s0[..., None] * oy, 0.0)
        slots[..., 1] = np.where(there, -s0[..., None] * ox + c0[..., None] * oy, 0.0)
        slots[..., 2] = there
        m = nearest.shape[-1]
        block[..., OTHERS.start:OTHERS.start + 3 * m] = slots.reshape(slots.shape[0], CONTEXT_STEPS, 3 * m)
        block[..., PROXIMITY] = long_rays[t, j]
        light = readings[t, j, 8:10]
        block[..., LIGHT.start] = cd * light[..., 0] - sd * light[..., 1]
        block[..., LIGHT.start + 1] = sd * light[..., 0] + cd * light[..., 1]
    return out


def with_oracle(rd: rundir.RunDir, cfg: Config, samples: Sequence[Sample]) -> list[Sample]:
    """`samples` with the oracle context in place of the observer's (module docstring)."""
    steps, poses = rundir.read_poses(rd.require(rundir.POSES))
    rsteps, readings = rd.readings()
    if len(rsteps) != len(steps) or (len(steps) and (rsteps[0] != steps[0])):
        raise ValueError(f"{rd.path}: readings.bin and poses.dat cover different steps")
    ctx = contexts(samples, steps, poses, readings, rays(cfg, poses), cfg.sensing.range)
    return [replace(s, context=ctx[i]) for i, s in enumerate(samples)]


def ablate(rd: rundir.RunDir, cfg: Config, samples: Sequence[Sample], row: str) -> list[Sample]:
    """`samples` (with their recorded context) as row `row` of the ablation feeds them (module docstring)."""
    if row not in ROWS:
        raise ValueError(f"ablation row {row!r}: expected one of {', '.join(ROWS)}")
    if any(s.context is None for s in samples):
        raise ValueError("a sample has no context: the ablation needs a run recorded with [run] record_context = true")
    if row == "sensors":
        return list(samples)
    if row == "oracle":
        return with_oracle(rd, cfg, samples)
    out = []
    for s in samples:
        ctx = np.zeros_like(s.context)
        if row == "neighbours":
            ctx[:, OTHERS] = s.context[:, OTHERS]
        out.append(replace(s, context=ctx))
    return out
