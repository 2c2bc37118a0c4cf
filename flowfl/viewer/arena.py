"""The arena view: walls, obstacles, lights and food, and each step's robots, radio links, trails.

The arena is drawn in the arena frame with y up (Rerun's 2D views draw y down: `log_arena`
flips the arena and forecast roots). Forecasts drawn over it are `flowfl.viewer.forecasts`'.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pyarrow as pa
import rerun as rr

from flowfl.viewer.entities import entities
from flowfl.viewer.palette import (
    BOX_COLOR,
    CYLINDER_COLOR,
    FOOD_COLOR,
    KILLED_COLOR,
    LIGHT_COLOR,
    LINK_COLOR,
    NEST_COLOR,
    STATE_COLORS,
    TRAIL_COLOR,
    UNKNOWN_COLOR,
    WALL_COLOR,
    rgba,
)
from flowfl.viewer.panels import style_federated_loss
from flowfl.viewer.stream import (
    STEP,
    Stream,
    arrow_colors,
    arrow_positions,
    arrow_strips,
    put,
    recording,
)

#: Robot body radius drawn in the arena, m.
ROBOT_RADIUS = 0.07
#: Poses kept per robot for its trail.
TRAIL_LENGTH = 50
#: Steps between two trail updates (a trail is 50 points per robot: the heaviest entity).
TRAIL_EVERY = 5
ZONE_NAMES = {0: "avoidance", 1: "flocking", 2: "foraging"}


def log_arena(rec: Stream, geometry: Mapping[str, Any], step: int = 0) -> None:
    """Log the arena of `Sim.geometry()` and the views' fixed styling (static).

    Lights and food can move (food respawns, the flocking light jumps), and static data would
    shadow any later update, so they are logged on "step" at `step` (see `log_items`).
    """
    stream = recording(rec)
    # Rerun's 2D views draw y down; flip the arena and forecast roots so y points up.
    flip = rr.Transform3D(scale=[1.0, -1.0, 1.0])
    stream.log(entities.ARENA, flip, static=True)
    stream.log(entities.PREDICTIONS, flip, static=True)
    walls = [np.asarray(w, dtype=np.float32) for w in geometry.get("walls", [])]
    if walls:
        stream.log(entities.WALLS, rr.LineStrips2D(walls, colors=WALL_COLOR, radii=0.02), static=True)
    boxes = [np.asarray(b + b[:1], dtype=np.float32) for b in geometry.get("boxes", [])]
    if boxes:
        stream.log(entities.BOXES, rr.LineStrips2D(boxes, colors=BOX_COLOR, radii=0.015), static=True)
    cyl = np.asarray(geometry.get("cylinders", []), dtype=np.float32).reshape(-1, 3)
    if len(cyl):
        stream.log(entities.CYLINDERS, rr.Points2D(cyl[:, :2], radii=cyl[:, 2], colors=CYLINDER_COLOR),
                   static=True)
    nest = geometry.get("nest")
    if nest is not None:
        xmin, ymin, xmax, ymax = (float(v) for v in nest)
        stream.log(entities.NEST, rr.Boxes2D(mins=[[xmin, ymin]], sizes=[[xmax - xmin, ymax - ymin]],
                                             colors=NEST_COLOR, labels=["nest"], radii=0.015,
                                             draw_order=1.0), static=True)
    zones = geometry.get("zones", [])  # [xmin, ymin, xmax, ymax, zone] rectangles (mixed arena)
    if zones:
        mins = [[float(z[0]), float(z[1])] for z in zones]
        sizes = [[float(z[2]) - float(z[0]), float(z[3]) - float(z[1])] for z in zones]
        labels = [ZONE_NAMES.get(int(z[4]), str(z[4])) for z in zones]
        stream.log(entities.ZONES, rr.Boxes2D(mins=mins, sizes=sizes, labels=labels,
                                              colors=rgba(0, 0, 0, 60), radii=0.005, draw_order=0.5),
                   static=True)
    style_federated_loss(stream)
    log_items(rec, step, geometry)


def log_items(rec: Stream, step: int, geometry: Mapping[str, Any]) -> None:
    """Log the current lights and food items of `geometry` at `step`."""
    lights = np.asarray(geometry.get("lights", []), dtype=np.float32).reshape(-1, 2)
    food = np.asarray(geometry.get("food", []), dtype=np.float32).reshape(-1, 2)
    times = {STEP: step}
    put(rec, entities.LIGHTS, rr.Points2D, times, positions=arrow_positions(lights), radii=[0.06],
         colors=arrow_colors([LIGHT_COLOR]))
    put(rec, entities.FOOD, rr.Points2D, times, positions=arrow_positions(food),
         radii=[float(geometry.get("food_radius", 0.1))], colors=arrow_colors([FOOD_COLOR]))




class Trails:
    """The last `length` poses of every robot (a ring buffer the world process owns)."""

    def __init__(self, k: int, length: int = TRAIL_LENGTH, every: int = TRAIL_EVERY) -> None:
        self.k = k
        self.length = length
        self.every = max(1, every)
        self._xy = np.zeros((k, length, 2), dtype=np.float32)
        self._n = 0  # poses pushed so far
        self._head = 0  # next slot

    def push(self, poses: np.ndarray) -> None:
        """Append one step's poses, shape (k, >=2)."""
        self._xy[:, self._head, :] = poses[:, :2]
        self._head = (self._head + 1) % self.length
        self._n += 1

    def due(self, step: int) -> bool:
        return step % self.every == 0

    def ordered(self) -> np.ndarray:
        """The kept poses, oldest first, shape (k, n, 2)."""
        n = min(self._n, self.length)
        if n < self.length:
            return self._xy[:, :n]
        return np.roll(self._xy, -self._head, axis=1)


def undirected(pairs: np.ndarray | Sequence[tuple[int, int]]) -> np.ndarray:
    """Each unordered pair of the ordered pairs once, shape (M, 2), lower id first, sorted."""
    p = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if not len(p):
        return p
    lo, hi = np.minimum(p[:, 0], p[:, 1]), np.maximum(p[:, 0], p[:, 1])
    keep = lo != hi
    lo, hi = lo[keep], hi[keep]
    n = int(hi.max()) + 1 if len(hi) else 1
    code = np.unique(lo * n + hi)
    return np.stack([code // n, code % n], axis=1)


def state_colors(k: int, live: set[int] | frozenset[int], states: Mapping[int, str] | None) -> np.ndarray:
    """The colour of each robot 0..k-1 (uint32 RGBA)."""
    if states:
        get = STATE_COLORS.get
        out = np.fromiter((get(states.get(r, ""), UNKNOWN_COLOR) for r in range(k)), dtype=np.uint32, count=k)
    else:
        out = np.full(k, UNKNOWN_COLOR, dtype=np.uint32)
    if len(live) < k:
        out[[r for r in range(k) if r not in live]] = KILLED_COLOR
    return out


@functools.lru_cache(maxsize=64)
def _labels(ids: tuple[int, ...], fmt: str) -> pa.Array:
    return pa.array([fmt.format(r) for r in ids], type=pa.string())


def log_world_step(
    rec: Stream,
    step: int,
    poses: np.ndarray,
    pairs: np.ndarray | Sequence[tuple[int, int]],
    live: set[int] | frozenset[int],
    states: Mapping[int, str] | None = None,
    trails: Trails | None = None,
) -> None:
    """Log the swarm at `step`: robots, killed robots, radio links, and trails when due.

    `poses` is (K, 3), row r = robot r; `pairs` the ordered pairs in communication range;
    `states` robot -> learning-tier state name (None: not known to the caller).
    """
    poses = np.asarray(poses)
    k = len(poses)
    times = {STEP: step}
    xy = poses[:, :2]
    alive = np.fromiter((r in live for r in range(k)), dtype=bool, count=k)
    ids = np.flatnonzero(alive)
    colors = state_colors(k, live, states)[ids]
    put(rec, entities.ROBOTS, rr.Points2D, times, positions=arrow_positions(xy[ids]), colors=arrow_colors(colors),
         radii=[ROBOT_RADIUS], labels=_labels(tuple(ids.tolist()), "{}"))
    dead = np.flatnonzero(~alive)
    put(rec, entities.KILLED, rr.Points2D, times, positions=arrow_positions(xy[dead]),
         colors=arrow_colors([KILLED_COLOR]), radii=[ROBOT_RADIUS],
         labels=_labels(tuple(dead.tolist()), "robot {} (killed)"))
    links = undirected(pairs)
    if len(links):
        links = links[(links < k).all(axis=1)]
    pts = xy[links.reshape(-1)] if len(links) else np.zeros((0, 2))
    put(rec, entities.LINKS, rr.LineStrips2D, times, strips=arrow_strips(pts, np.full(len(links), 2)),
         colors=arrow_colors([LINK_COLOR]), radii=[0.006])
    if trails is not None:
        trails.push(poses)
        if trails.due(step):
            tr = trails.ordered()
            n = tr.shape[1]
            put(rec, entities.TRAILS, rr.LineStrips2D, times,
                 strips=arrow_strips(tr.reshape(-1, 2), np.full(k, n)), colors=arrow_colors([TRAIL_COLOR]),
                 radii=[0.008])
