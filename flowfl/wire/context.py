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
tracked robot's position at that step, ties by robot id.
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


def _to_frame(x0: float, y0: float, c0: float, s0: float, x: float, y: float) -> tuple[float, float]:
    dx, dy = x - x0, y - y0
    return c0 * dx + s0 * dy, -s0 * dx + c0 * dy


def context_row(origin: tuple[float, float, float], pose: tuple[float, float, float], tracked: RobotId,
                neighbours: Sequence[Neighbour], proximity: Sequence[float], light: Sequence[float]) -> np.ndarray:
    """One observed step's row: the observer at `pose` (arena frame) saw `neighbours` (its own frame
    at that step) and read `proximity` and `light`; `origin` is the sample's frame (the observer's
    pose at the sample's start). `tracked` must be among `neighbours` (ValueError otherwise)."""
    row = np.zeros(CONTEXT_FEATURES, np.float64)
    x0, y0, th0 = (float(v) for v in origin)
    c0, s0 = math.cos(th0), math.sin(th0)
    px, py, th = (float(v) for v in pose)
    c, s = math.cos(th), math.sin(th)
    row[OWN_XY] = _to_frame(x0, y0, c0, s0, px, py)
    dth = th - th0
    row[OWN_HEADING] = (math.cos(dth), math.sin(dth))
    seen: dict[RobotId, tuple[float, float]] = {}
    for nb in neighbours:  # own frame at this step -> arena -> the sample's frame
        seen[nb.id] = _to_frame(x0, y0, c0, s0, px + c * nb.x - s * nb.y, py + s * nb.x + c * nb.y)
    if tracked not in seen:
        raise ValueError(f"the tracked robot {tracked} is not among the neighbours seen")
    tx, ty = seen.pop(tracked)
    ranked = sorted(seen.items(), key=lambda kv: ((kv[1][0] - tx) ** 2 + (kv[1][1] - ty) ** 2, kv[0]))
    for slot, (_, (x, y)) in enumerate(ranked[:NEIGHBOURS]):
        row[OTHERS.start + 3 * slot: OTHERS.start + 3 * slot + 3] = (x, y, 1.0)
    if len(proximity) != N_PROXIMITY:
        raise ValueError(f"expected {N_PROXIMITY} proximity readings, got {len(proximity)}")
    row[PROXIMITY] = proximity
    lx, ly = float(light[0]), float(light[1])
    cd, sd = math.cos(dth), math.sin(dth)  # the body frame at this step -> the sample's frame
    row[LIGHT] = (cd * lx - sd * ly, sd * lx + cd * ly)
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
