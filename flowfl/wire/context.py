"""A sample's context: what its observer sensed while it watched the neighbour's first steps.

A sample (`flowfl.wire.messages.Sample`) is one neighbour's track in the observer's frame fixed
at the sample's start. A forecaster is given its first `CONTEXT_STEPS` points (the observed part,
`flowfl.learning.model.OBSERVED`) and predicts the rest. The context is what the same robot sensed
at each of those observed steps, so a forecaster may use it at the moment it predicts; nothing
of it comes from after the observed part, and nothing from outside the observer's own sensors
(the world's ground truth is never in it):

| columns | field | what |
|---|---|---|
| 0-1 | `own_xy` | the observer's own position, in the sample's frame |
| 2-3 | `own_heading` | cos and sin of its heading relative to the sample's frame |
| 4-15 | `others` | `NEIGHBOURS` other neighbours (not the tracked one), nearest to the tracked robot first: x, y in the sample's frame and 1, or 0, 0, 0 for a slot with nobody |
| 16-23 | `proximity` | the `N_PROXIMITY` proximity rays, in [0, 1], in the robot's body order |
| 24-25 | `light` | the light vector (sum of intensity x direction), turned into the sample's frame |

All float32, one row per observed step: an array of shape (`CONTEXT_STEPS`, `CONTEXT_FEATURES`).
The robot computes it from its views when the sample completes (`context_of`) and trains on
exactly that float32 array; the world writes it to `context.bin` (`flowfl.rundir.context`), from
which a replay reads back the same bytes.

A neighbour's position comes from range and bearing in the observer's frame at that step; it is
taken to the sample's frame with the observer's own pose (from its positioning sensor), as the
recorder does for the tracked neighbour. "Nearest to the tracked robot" ranks by distance to the
tracked robot's position at that step (computed in the arena frame), ties by robot id.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from flowfl.wire.messages import N_PROXIMITY, Neighbour, RobotId

#: Observed steps a context covers (the forecasters' observed window).
CONTEXT_STEPS = 32
#: Other neighbours kept per step.
NEIGHBOURS = 4
#: Column slices of a context row.
OWN_XY = slice(0, 2)
OWN_HEADING = slice(2, 4)
OTHERS = slice(4, 4 + 3 * NEIGHBOURS)
PROXIMITY = slice(OTHERS.stop, OTHERS.stop + N_PROXIMITY)
LIGHT = slice(PROXIMITY.stop, PROXIMITY.stop + 2)
#: Values per observed step.
CONTEXT_FEATURES = LIGHT.stop
CONTEXT_DTYPE = np.dtype("<f4")
#: The fields in column order, with their widths (the file's header names them).
FIELDS: tuple[tuple[str, int], ...] = (("own_xy", 2), ("own_heading", 2), ("others", 3 * NEIGHBOURS),
                                       ("proximity", N_PROXIMITY), ("light", 2))


def context_row(origin: tuple[float, float, float], pose: tuple[float, float, float], tracked: RobotId,
                neighbours: Sequence[Neighbour], proximity: Sequence[float], light: Sequence[float]) -> np.ndarray:
    """One observed step's row: the observer at `pose` (arena frame) saw `neighbours` (its own frame
    at that step) and read `proximity` and `light`; `origin` is the sample's frame (the observer's
    pose at the sample's start). `tracked` must be among `neighbours` (ValueError otherwise)."""
    px, py, th = (float(v) for v in pose)
    c, s = math.cos(th), math.sin(th)
    arena = {nb.id: (px + c * nb.x - s * nb.y, py + s * nb.x + c * nb.y) for nb in neighbours}
    return np.asarray(context_values(origin, pose, tracked, arena, proximity, light), np.float64)


Sensed = tuple[tuple[float, float, float], np.ndarray, np.ndarray, Sequence[float], Sequence[float]]
"""One observed step as the recorder keeps it: (pose, the neighbours' ids (int64, n), their arena
positions (float64, (n, 2)): the sightings taken to the arena with the observer's pose, proximity, light)."""


def sensed(pose: tuple[float, float, float], arena: dict[RobotId, tuple[float, float]],
           proximity: Sequence[float], light: Sequence[float]) -> Sensed:
    """A step's `Sensed` from the neighbours' arena positions by id."""
    ids = np.fromiter(arena, np.int64, len(arena))
    xy = np.array(list(arena.values()), np.float64).reshape(len(arena), 2)
    return (pose, ids, xy, proximity, light)


def context_array(origin: tuple[float, float, float], tracked: RobotId, steps: Sequence[Sensed]) -> np.ndarray:
    """The float32 context of a sample from its observed steps (`Sensed`), one row per step."""
    n = len(steps)
    x0, y0, th0 = (float(v) for v in origin)
    c0, s0 = math.cos(th0), math.sin(th0)
    poses = np.array([st[0] for st in steps], np.float64).reshape(n, 3)
    dth = poses[:, 2] - th0
    cd = np.array([math.cos(v) for v in dth.tolist()])  # math's, as everywhere else in the project
    sd = np.array([math.sin(v) for v in dth.tolist()])
    out = np.zeros((n, CONTEXT_FEATURES), np.float64)
    dx, dy = poses[:, 0] - x0, poses[:, 1] - y0
    out[:, 0], out[:, 1] = c0 * dx + s0 * dy, -s0 * dx + c0 * dy
    out[:, 2], out[:, 3] = cd, sd
    counts = np.array([len(st[1]) for st in steps], np.int64)
    ids = np.concatenate([st[1] for st in steps])
    xy = np.concatenate([st[2] for st in steps])
    row = np.repeat(np.arange(n), counts)
    mine = ids == tracked
    if np.bincount(row[mine], minlength=n).min(initial=1) < 1 or mine.sum() != n:
        raise ValueError(f"the tracked robot {tracked} is not among the neighbours seen at every step")
    t = xy[mine]  # the tracked robot's position at each step (one per step, in step order)
    width = int(counts.max()) - 1
    if width > 0:
        others = ~mine
        orow = row[others]
        ocounts = counts - 1
        col = np.arange(len(orow)) - np.repeat(np.cumsum(ocounts) - ocounts, ocounts)
        oid = np.zeros((n, width), np.int64)
        xs = np.zeros((n, width))
        ys = np.zeros((n, width))
        valid = np.zeros((n, width), bool)
        oxy = xy[others]
        oid[orow, col], xs[orow, col], ys[orow, col], valid[orow, col] = ids[others], oxy[:, 0], oxy[:, 1], True
        d2 = np.where(valid, (xs - t[:, :1]) ** 2 + (ys - t[:, 1:]) ** 2, np.inf)
        order = np.lexsort((oid, d2), axis=-1)[:, :NEIGHBOURS]
        keep = np.take_along_axis(valid, order, axis=-1)
        ox = np.take_along_axis(xs, order, axis=-1) - x0
        oy = np.take_along_axis(ys, order, axis=-1) - y0
        m = order.shape[1]
        slots = np.zeros((n, NEIGHBOURS, 3))
        slots[:, :m, 0] = np.where(keep, c0 * ox + s0 * oy, 0.0)
        slots[:, :m, 1] = np.where(keep, -s0 * ox + c0 * oy, 0.0)
        slots[:, :m, 2] = keep
        out[:, OTHERS] = slots.reshape(n, 3 * NEIGHBOURS)
    prox = np.array([st[3] for st in steps], np.float64)
    if prox.shape != (n, N_PROXIMITY):
        raise ValueError(f"expected {N_PROXIMITY} proximity readings a step, got shape {prox.shape}")
    out[:, PROXIMITY] = prox
    light = np.array([st[4] for st in steps], np.float64).reshape(n, 2)
    out[:, LIGHT.start] = cd * light[:, 0] - sd * light[:, 1]
    out[:, LIGHT.start + 1] = sd * light[:, 0] + cd * light[:, 1]
    return out.astype(CONTEXT_DTYPE)


def context_values(origin: tuple[float, float, float], pose: tuple[float, float, float], tracked: RobotId,
                   arena: dict[RobotId, tuple[float, float]], proximity: Sequence[float],
                   light: Sequence[float]) -> list[float]:
    """One row, step by step in plain Python: the reference `context_array` is tested against."""
    x0, y0, th0 = (float(v) for v in origin)
    c0, s0 = math.cos(th0), math.sin(th0)
    px, py, th = (float(v) for v in pose)
    dth = th - th0
    cd, sd = math.cos(dth), math.sin(dth)
    dx, dy = px - x0, py - y0
    row = [c0 * dx + s0 * dy, -s0 * dx + c0 * dy, cd, sd]
    at = arena.get(tracked)
    if at is None:
        raise ValueError(f"the tracked robot {tracked} is not among the neighbours seen")
    tax, tay = at
    near = sorted([((ax - tax) ** 2 + (ay - tay) ** 2, j) for j, (ax, ay) in arena.items() if j != tracked])
    for _, j in near[:NEIGHBOURS]:  # ranked in the arena: distances are the same in any frame
        ax, ay = arena[j]
        dx, dy = ax - x0, ay - y0
        row += (c0 * dx + s0 * dy, -s0 * dx + c0 * dy, 1.0)
    row += (0.0, 0.0, 0.0) * (NEIGHBOURS - min(len(near), NEIGHBOURS))
    if len(proximity) != N_PROXIMITY:
        raise ValueError(f"expected {N_PROXIMITY} proximity readings, got {len(proximity)}")
    row += (float(v) for v in proximity)
    lx, ly = float(light[0]), float(light[1])  # the body frame at this step -> the sample's frame
    row += (cd * lx - sd * ly, sd * lx + cd * ly)
    return row


def check_context(context: np.ndarray, what: str = "context") -> str | None:
    """Why `context` is not a sample's context (shape, dtype, finite values, slot marks), or None."""
    if not isinstance(context, np.ndarray) or context.dtype != CONTEXT_DTYPE:
        return f"{what}: expected a {CONTEXT_DTYPE} array"
    if context.shape != (CONTEXT_STEPS, CONTEXT_FEATURES):
        return f"{what}: expected shape {(CONTEXT_STEPS, CONTEXT_FEATURES)}, got {context.shape}"
    if not np.isfinite(context).all():
        return f"{what}: holds NaN or infinite values"
    marks = context[:, OTHERS][:, 2::3]
    if not np.isin(marks, (0.0, 1.0)).all():
        return f"{what}: a neighbour slot's mark is neither 0 nor 1"
    return None
