"""Physics of the emulated swarm: K Khepera IV-like robots in a pymunk (Chipmunk) space.

The paper's experiments ran in ARGoS, whose 2D dynamics engine is Chipmunk; this module is the
same engine through pymunk (paper Section IV-B, "Behavior types"; `docs/scenarios.md` "Robots").

- Robots are dynamic discs (diameter 0.14 m, mass 0.54 kg) with differential steering (axle
  0.1054 m). Every physics substep each body's velocity is set from its wheel speeds,
  v = (vl + vr) / 2 along the heading and w = (vr - vl) / axle; the collision solver then removes
  what would penetrate walls, obstacles and other robots, so contacts hold.
- Wheel bias: the paper's Table I gives a drive bias N(0, 0.0001) per robot
  (`docs/scenarios.md`, "Robots"). We read
  0.0001 as the *standard deviation* in m/s of an additive bias per wheel, drawn once per robot
  at construction: the wheel runs at command + bias (also when the command is 0).
- A control step is 0.1 s made of 10 substeps of 0.01 s. Same seed and same wheel commands give
  bit-identical poses (Chipmunk is deterministic; all randomness comes from one seeded
  Generator per purpose).
- Proximity: 8 rays at 2*pi*k/8 from the heading, from the robot's rim out to 0.25 m; reading
  1 - d / 0.25 of the nearest wall, obstacle or other robot (0: nothing). Computed analytically
  with numpy (walls as half-planes, boxes as segments, cylinders and robots as circles).
- Range-and-bearing (neighbour sensing and the radio): `Sim.pairs`, the robots within range
  and, with line of sight on, with no box or cylinder (optionally no robot) between their
  centres, as ARGoS's range-and-bearing medium (`world.sight`).
- Light: sum over the lights of 1 / (1 + d^2) times the unit vector to the light, in the
  robot's frame; every light is seen from everywhere (also the mixed arena's three).
- Flocking light: it is moved (to a random spot >= 1.5 m from the swarm centroid) when the
  swarm centroid comes within 0.5 m of it, or when 1500 steps passed since the last move.
- Food: a robot not carrying whose centre is over an item (closer than its 0.1 m radius) picks it
  up, whatever it is doing, and the item respawns at a random spot of the food region (outside
  the nest); a carrying robot whose centre is in the nest drops it, which counts as a delivery
  for that robot. Food, nest and lights are not physical.
- Zones (mixed arena): a robot's zone is the first of `Layout.zones` whose rectangle holds its
  centre (`Sensors.zone`).
"""

from __future__ import annotations

import math

import numpy as np
import pymunk
import pymunk.batch as pbatch

from flowfl.wire.messages import N_PROXIMITY, NO_ZONE, Sensors
from world.arenas import (
    FOOD_RADIUS,
    ROBOT_RADIUS,
    ArenaParams,
    Layout,
    Light,
    build_layout,
    draw_food,
    draw_light,
)
from world.radio import in_range_pairs
from world.sight import Occluders, occluders, visible

__all__ = [
    "Sim", "ArenaParams", "ROBOT_RADIUS", "AXLE", "DT", "SUBSTEPS", "PROXIMITY_RANGE",
    "neighbour_views",
]

AXLE = 0.1054
ROBOT_MASS = 0.54
DT = 0.1
SUBSTEPS = 10
WHEEL_BIAS_STD = 0.0001
PROXIMITY_RANGE = 0.25
WALL_RADIUS = 0.05
#: The flocking light moves when the swarm centroid comes this close, or after this many steps.
LIGHT_REACHED = 0.5
LIGHT_TIMEOUT = 1500

_RAY_ANGLES = 2 * np.pi * np.arange(N_PROXIMITY) / N_PROXIMITY


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to (-pi, pi]."""
    return np.pi - np.mod(np.pi - a, 2 * np.pi)


class Sim:
    """A seeded arena with `n_robots` robots driven by wheel commands, one control step at a time."""

    def __init__(
        self,
        behavior: str,
        n_robots: int,
        seed: int,
        params: ArenaParams | None = None,
        *,
        line_of_sight: bool = False,
        robots_block: bool = False,
    ) -> None:
        root = np.random.SeedSequence(seed)
        layout_ss, bias_ss, events_ss = root.spawn(3)
        self.layout: Layout = build_layout(
            behavior, n_robots, np.random.default_rng(layout_ss), params
        )
        self.behavior = behavior
        self.n_robots = n_robots
        self.line_of_sight = line_of_sight
        """Boxes and cylinders cut range-and-bearing pairs (`pairs`)."""
        self.robots_block = robots_block
        """With line of sight, a third robot's body cuts a pair too."""
        self.occluders: Occluders = occluders(self.layout)
        self.half = self.layout.half
        self.step_count = 0
        self._events = np.random.default_rng(events_ss)
        self.wheel_bias = np.random.default_rng(bias_ss).normal(0.0, WHEEL_BIAS_STD, (n_robots, 2))

        self.space = pymunk.Space()
        self.space.gravity = (0.0, 0.0)
        self.space.collision_slop = 0.001
        self.space.iterations = 10
        self._build_static()
        self.bodies: list[pymunk.Body] = []
        moment = pymunk.moment_for_circle(ROBOT_MASS, 0.0, ROBOT_RADIUS)
        for x, y, theta in self.layout.robots:
            body = pymunk.Body(ROBOT_MASS, moment)
            body.position = (x, y)
            body.angle = theta
            shape = pymunk.Circle(body, ROBOT_RADIUS)
            shape.friction = 0.0
            shape.elasticity = 0.0
            self.space.add(body, shape)
            self.bodies.append(body)

        self._init_batch()

        self.lights: list[Light] = list(self.layout.lights)
        self.light_moves = 0
        """How many times the movable light moved (for any reason)."""
        self.light_reached = 0
        """How many of those moves happened because the swarm reached the light."""
        self._last_light_move = 0
        self.food = np.asarray(self.layout.food, dtype=np.float64).reshape(-1, 2)
        self.carrying = np.zeros(n_robots, dtype=bool)
        self.deliveries = np.zeros(n_robots, dtype=np.int64)
        """Food items delivered to the nest, per robot."""
        self.pickups = np.zeros(n_robots, dtype=np.int64)
        self._prepare_sensor_geometry()

    # -- construction -------------------------------------------------------------------------

    def _build_static(self) -> None:
        h, r = self.half, WALL_RADIUS
        o = h + r  # segment axis so that the inner face is at +-h
        sb = self.space.static_body
        walls = [((-o, -o), (o, -o)), ((o, -o), (o, o)), ((o, o), (-o, o)), ((-o, o), (-o, -o))]
        for a, b in walls:
            seg = pymunk.Segment(sb, a, b, r)
            seg.friction = 0.0
            self.space.add(seg)
        for box in self.layout.boxes:
            poly = pymunk.Poly(sb, box.corners())
            poly.friction = 0.0
            self.space.add(poly)
        for x, y, rad in self.layout.cylinders:
            circ = pymunk.Circle(sb, rad, offset=(x, y))
            circ.friction = 0.0
            self.space.add(circ)

    def _init_batch(self) -> None:
        # pymunk.batch reads and writes all bodies in one call, in the space's native order
        # (robots in insertion order, then the static body); map that order to robot ids.
        fields = pbatch.BodyFields
        buf = pbatch.Buffer()
        pbatch.get_space_bodies(self.space, fields.BODY_ID, buf)
        order = np.frombuffer(buf.int_buf(), dtype=np.uintp).tolist()
        row = {body_id: r for r, body_id in enumerate(order)}
        self._rows = np.asarray([row[b.id] for b in self.bodies], dtype=np.intp)
        self._get_fields = fields.ANGLE | fields.POSITION  # record: angle, x, y
        self._get_buf = pbatch.Buffer()
        self._set_fields = fields.VELOCITY | fields.ANGULAR_VELOCITY  # record: vx, vy, w
        self._set_records = np.zeros((len(order), 3), dtype=np.float64)  # others stay at 0
        self._set_buf = pbatch.Buffer()
        self._set_buf.set_float_buf(self._set_records)

    def _read_bodies(self) -> np.ndarray:
        """Return the (K, 3) raw records angle, x, y of the robots' bodies."""
        self._get_buf.clear()
        pbatch.get_space_bodies(self.space, self._get_fields, self._get_buf)
        rec = np.frombuffer(self._get_buf.float_buf(), dtype=np.float64).reshape(-1, 3)
        return rec[self._rows]

    def _prepare_sensor_geometry(self) -> None:
        corners = np.asarray([b.corners() for b in self.layout.boxes], dtype=np.float64)
        corners = corners.reshape(-1, 4, 2)
        self._seg_a = corners  # (B, 4, 2): edge j of box b runs from corner j to corner j + 1
        self._seg_e = np.roll(corners, -1, axis=1) - corners
        self._box_c = np.asarray([(b.x, b.y) for b in self.layout.boxes], dtype=np.float64)
        self._box_c = self._box_c.reshape(-1, 2)
        self._box_r = np.asarray([b.half * math.sqrt(2) for b in self.layout.boxes])
        self._cyl = np.asarray(self.layout.cylinders, dtype=np.float64).reshape(-1, 3)
        nest = self.layout.nest
        self._nest = None if nest is None else np.asarray(nest, dtype=np.float64)
        self._zone_rects = [(z.xmin, z.ymin, z.xmax, z.ymax, z.zone) for z in self.layout.zones]

    # -- state --------------------------------------------------------------------------------

    def poses(self) -> np.ndarray:
        """Return the (K, 3) poses x, y, theta (theta wrapped to (-pi, pi])."""
        rec = self._read_bodies()
        return np.column_stack([rec[:, 1], rec[:, 2], wrap_angle(rec[:, 0])])

    def zones(self, poses: np.ndarray | None = None) -> np.ndarray:
        """Return each robot's mixed-arena zone (NO_ZONE elsewhere), as `arenas.zone_of`."""
        p = self.poses() if poses is None else poses
        z = np.full(len(p), NO_ZONE, dtype=np.int64)
        x, y = p[:, 0], p[:, 1]
        for xmin, ymin, xmax, ymax, zone in self._zone_rects:
            inside = (x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax)
            z[inside & (z == NO_ZONE)] = zone  # the first zone listed owns a shared border
        return z

    def on_nest(self, poses: np.ndarray | None = None) -> np.ndarray:
        """Return whether each robot's centre is in the nest."""
        p = self.poses() if poses is None else poses
        if self._nest is None:
            return np.zeros(self.n_robots, dtype=bool)
        xmin, ymin, xmax, ymax = self._nest
        return (p[:, 0] >= xmin) & (p[:, 0] <= xmax) & (p[:, 1] >= ymin) & (p[:, 1] <= ymax)

    # -- sensors ------------------------------------------------------------------------------

    def proximity(self, poses: np.ndarray | None = None, reach: float = PROXIMITY_RANGE) -> np.ndarray:
        """Return the (K, 8) proximity readings in [0, 1] (`reach`: the rays' length, m; the
        robots' sensors are `PROXIMITY_RANGE` long, an evaluation's oracle may look farther)."""
        p = self.poses() if poses is None else poses
        k = self.n_robots
        ang = p[:, 2:3] + _RAY_ANGLES[None, :]  # (K, 8)
        ux, uy = np.cos(ang), np.sin(ang)
        ox = p[:, 0:1] + ROBOT_RADIUS * ux
        oy = p[:, 1:2] + ROBOT_RADIUS * uy
        L = reach
        t = np.full((k, N_PROXIMITY), np.inf)
        h = self.half
        with np.errstate(divide="ignore", invalid="ignore"):
            # Walls: half-planes x = +-h, y = +-h; an origin already past a wall reads 0 distance.
            for o, u in ((ox, ux), (oy, uy)):
                tw = np.where(u > 0, (h - o) / u, np.where(u < 0, (-h - o) / u, np.inf))
                t = np.minimum(t, np.maximum(tw, 0.0))
            # Only (robot, object) pairs closer than the sensing reach are intersected.
            reach = L + ROBOT_RADIUS
            if len(self._box_c):
                d = np.hypot(
                    self._box_c[None, :, 0] - p[:, None, 0], self._box_c[None, :, 1] - p[:, None, 1]
                )
                ri, bi = np.nonzero(d < reach + self._box_r)
                if len(ri):
                    np.minimum.at(
                        t,
                        ri,
                        _ray_segments(
                            ox[ri], oy[ri], ux[ri], uy[ri], self._seg_a[bi], self._seg_e[bi]
                        ),
                    )
            circles = np.concatenate(
                [self._cyl, np.column_stack([p[:, :2], np.full(k, ROBOT_RADIUS)])]
            )
            d = np.hypot(circles[None, :, 0] - p[:, None, 0], circles[None, :, 1] - p[:, None, 1])
            near = d < reach + circles[None, :, 2]
            near[np.arange(k), len(self._cyl) + np.arange(k)] = False  # not itself
            ri, ci = np.nonzero(near)
            if len(ri):
                np.minimum.at(t, ri, _ray_circles(ox[ri], oy[ri], ux[ri], uy[ri], circles[ci]))
        return np.where(t <= L, 1.0 - t / L, 0.0)

    def light(self, poses: np.ndarray | None = None) -> np.ndarray:
        """Return the (K, 2) light vectors in each robot's frame (see module docstring)."""
        p = self.poses() if poses is None else poses
        out = np.zeros((self.n_robots, 2))
        if not self.lights:
            return out
        c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
        for lt in self.lights:
            dx, dy = lt.x - p[:, 0], lt.y - p[:, 1]
            d = np.hypot(dx, dy)
            w = np.where(d > 1e-9, 1.0 / (1.0 + d * d) / np.maximum(d, 1e-9), 0.0)
            out[:, 0] += w * (c * dx + s * dy)
            out[:, 1] += w * (-s * dx + c * dy)
        return out

    def readings(self) -> tuple[np.ndarray, np.ndarray]:
        """Return every robot's proximity (K, 8) and light (K, 2) readings for the current state."""
        p = self.poses()
        return self.proximity(p), self.light(p)

    def sensors(self, readings: tuple[np.ndarray, np.ndarray] | None = None) -> list[Sensors]:
        """Return every robot's `Sensors` for the current state (`readings`: this state's, if made)."""
        p = self.poses()
        prox_a, light_a = self.readings() if readings is None else readings
        prox = prox_a.tolist()
        light = light_a.tolist()
        nest = self.on_nest(p).tolist()
        zones = self.zones(p).tolist()
        carrying = self.carrying.tolist()
        return [
            Sensors(
                proximity=tuple(prox[i]),
                light=(light[i][0], light[i][1]),
                on_nest=nest[i],
                carrying=carrying[i],
                zone=zones[i],
            )
            for i in range(self.n_robots)
        ]

    def pairs(
        self, radius: float, poses: np.ndarray | None = None, live: np.ndarray | None = None
    ) -> np.ndarray:
        """Return the ordered pairs (i, j) that range-and-bearing links at this step.

        Both live (if `live` is given), within `radius` (`in_range_pairs`) and, with line of
        sight on, with no box, cylinder (or, with robots_block, robot) between them
        (`world.sight`). Sorted by (i, j), symmetric. Sensing and the radio both use it.
        """
        p = self.poses() if poses is None else poses
        pairs = in_range_pairs(p[:, :2], radius, live)
        occ = self.occluders
        if not self.line_of_sight or len(pairs) == 0:
            return pairs
        if not (len(occ.boxes) or len(occ.circles) or self.robots_block):
            return pairs  # nothing in the arena can cut a line of sight
        return pairs[visible(pairs, p[:, :2], occ, self.robots_block)]

    # -- dynamics -----------------------------------------------------------------------------

    def step(self, wheels: np.ndarray) -> None:
        """Advance one control step (0.1 s) with (K, 2) left/right wheel speeds in m/s."""
        w = np.asarray(wheels, dtype=np.float64)
        if w.shape != (self.n_robots, 2):
            raise ValueError(f"wheels must have shape ({self.n_robots}, 2), got {w.shape}")
        # The bias is the motors' error: a robot whose motors are off (both wheels 0) stays put.
        w = w + self.wheel_bias * np.any(w != 0.0, axis=1, keepdims=True)
        v = (w[:, 0] + w[:, 1]) / 2
        rec, rows = self._set_records, self._rows
        rec[rows, 2] = (w[:, 1] - w[:, 0]) / AXLE
        dt = DT / SUBSTEPS
        for _ in range(SUBSTEPS):
            angle = self._read_bodies()[:, 0]
            rec[rows, 0] = v * np.cos(angle)
            rec[rows, 1] = v * np.sin(angle)
            pbatch.set_space_bodies(self.space, self._set_fields, self._set_buf)
            self.space.step(dt)
        self.step_count += 1
        p = self.poses()
        self._handle_food(p)
        self._move_light(p)

    def _handle_food(self, p: np.ndarray) -> None:
        if self._nest is not None:
            drop = self.carrying & self.on_nest(p)
            self.deliveries += drop
            self.carrying &= ~drop
        if len(self.food) == 0 or self.layout.food_region is None:
            return
        d = np.hypot(self.food[None, :, 0] - p[:, None, 0], self.food[None, :, 1] - p[:, None, 1])
        d[self.carrying] = np.inf
        for i in np.flatnonzero(d.min(axis=1) < FOOD_RADIUS):  # robots in id order
            j = int(np.argmin(d[i]))
            if d[i, j] < FOOD_RADIUS:  # not taken by a lower id this step
                self.carrying[i] = True
                self.pickups[i] += 1
                self.food[j] = draw_food(self._events, self.layout.food_region)
                dj = np.hypot(self.food[j, 0] - p[:, 0], self.food[j, 1] - p[:, 1])
                d[:, j] = np.where(self.carrying, np.inf, dj)

    def _move_light(self, p: np.ndarray) -> None:
        region = self.layout.light_region
        if region is None:
            return
        idx = next(i for i, lt in enumerate(self.lights) if lt.movable)
        lt = self.lights[idx]
        centroid = (float(p[:, 0].mean()), float(p[:, 1].mean()))
        reached = math.hypot(centroid[0] - lt.x, centroid[1] - lt.y) < LIGHT_REACHED
        if reached or self.step_count - self._last_light_move >= LIGHT_TIMEOUT:
            x, y = draw_light(self._events, region, centroid)
            self.lights[idx] = Light(x, y, movable=True)
            self.light_moves += 1
            self.light_reached += int(reached)
            self._last_light_move = self.step_count

    # -- viewer -------------------------------------------------------------------------------

    def geometry(self) -> dict:
        """Describe the arena for a viewer (plain lists of floats; lights and food are current)."""
        h = self.half
        lay = self.layout
        return {
            "behavior": self.behavior,
            "size": 2 * h,
            "robot_radius": ROBOT_RADIUS,
            "walls": [
                [[-h, -h], [h, -h]],
                [[h, -h], [h, h]],
                [[h, h], [-h, h]],
                [[-h, h], [-h, -h]],
            ],
            "boxes": [[list(c) for c in b.corners()] for b in lay.boxes],
            "cylinders": [list(c) for c in lay.cylinders],
            "nest": None if lay.nest is None else list(lay.nest),
            "lights": [[lt.x, lt.y] for lt in self.lights],
            "food": self.food.tolist(),
            "food_radius": FOOD_RADIUS,
            "zones": [[z.xmin, z.ymin, z.xmax, z.ymax, z.zone] for z in lay.zones],
        }


def neighbour_views(poses: np.ndarray, pairs: np.ndarray, noise: np.ndarray) -> dict[int, list]:
    """Per observer, its neighbours as a flat [id, x, y, ...] list in its own frame, plus noise.

    `pairs` are `Sim.pairs` (sorted by observer), `noise` one (x, y) row per pair. The flat list
    is what a view carries on the wire (`codec.encode_view_parts`).
    """
    out: dict[int, list] = {}
    if len(pairs) == 0:
        return out
    i, j = pairs[:, 0], pairs[:, 1]
    d = poses[j, :2] - poses[i, :2]
    c, s = np.cos(poses[i, 2]), np.sin(poses[i, 2])
    lx = (c * d[:, 0] + s * d[:, 1] + noise[:, 0]).tolist()
    ly = (-s * d[:, 0] + c * d[:, 1] + noise[:, 1]).tolist()
    ids = j.tolist()
    cuts = (np.flatnonzero(i[1:] != i[:-1]) + 1).tolist()
    for a, b in zip([0, *cuts], [*cuts, len(ids)], strict=True):
        flat = [None] * (3 * (b - a))
        flat[0::3], flat[1::3], flat[2::3] = ids[a:b], lx[a:b], ly[a:b]
        out[int(i[a])] = flat
    return out


def _ray_circles(
    ox: np.ndarray, oy: np.ndarray, ux: np.ndarray, uy: np.ndarray, circles: np.ndarray
) -> np.ndarray:
    """Return the (P, 8) distance along pair p's rays to circle p (inf if missed).

    Rays have origins (ox, oy) and unit directions (ux, uy), each (P, 8); circles is (P, 3)
    x, y, r. A ray starting inside its circle reads 0.
    """
    cx, cy, cr = circles[:, 0:1], circles[:, 1:2], circles[:, 2:3]
    wx, wy = ox - cx, oy - cy
    b = wx * ux + wy * uy
    c = wx * wx + wy * wy - cr * cr
    disc = b * b - c
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    return np.where(c <= 0, 0.0, np.where((disc >= 0) & (t >= 0), t, np.inf))


def _ray_segments(
    ox: np.ndarray, oy: np.ndarray, ux: np.ndarray, uy: np.ndarray, a: np.ndarray, e: np.ndarray
) -> np.ndarray:
    """Return the (P, 8) distance along pair p's rays to the nearest of its segments (inf if none).

    Segments of pair p start at a[p, j] and span e[p, j], both (P, S, 2).
    """
    ax, ay = a[:, None, :, 0], a[:, None, :, 1]  # (P, 1, S)
    ex, ey = e[:, None, :, 0], e[:, None, :, 1]
    rx, ry = ux[..., None], uy[..., None]  # (P, 8, 1)
    wx, wy = ax - ox[..., None], ay - oy[..., None]  # (P, 8, S)
    den = rx * ey - ry * ex
    ts = (wx * ey - wy * ex) / den
    ss = (wx * ry - wy * rx) / den
    ok = (np.abs(den) > 1e-12) & (ts >= 0) & (ss >= 0) & (ss <= 1)
    return np.where(ok, ts, np.inf).min(axis=2)
