"""Visualization adapter: what a run shows in Rerun.

Every function takes the stream explicitly (an `rr.RecordingStream`, or a `Batch` wrapping one);
nothing here touches Rerun's global recording, and the algorithms never import this module.
Entity paths are built only in `entities` below.

Timelines: "step" (control steps, shared by the world and every robot process) and "round"
(learning rounds). Round results are also stamped on "step" when the caller knows the step,
so the loss plots fill in whichever timeline is active in the viewer.

Frames: the arena (walls, obstacles, robots, trails, radio links) is in the arena frame, drawn
with y up. Forecasts are drawn twice: in the arena (`log_arena_forecast`: the observer's latest
forecast of each neighbour, taken to the arena with the observer's pose at the sample's start,
on top of the swarm), and in the observer's frame fixed at the sample's start, the frame the
model sees (`log_prediction`, `messages.Sample`), one view per observer.

Cost: a Rerun log call costs ~50-150 us of Python whatever it carries, so each step is one call
per entity (all robots in one Points2D, all radio links in one LineStrips2D), arrays go to Rerun
as prebuilt Arrow arrays, and in a hot loop the stream is wrapped in a `Batch`, which holds the
"step" rows back and sends them as columns every few steps (one `send_columns` per entity).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from rerun.components import ColorBatch, LineStrip2DBatch, Position2DBatch

from flowfl.frames import from_frame
from flowfl.learning.scheduling import LearningStats, State
from flowfl.wire.messages import RobotId

STEP = "step"
ROUND = "round"

#: Robot body radius drawn in the arena, m.
ROBOT_RADIUS = 0.07
#: Poses kept per robot for its trail.
TRAIL_LENGTH = 50
#: Steps between two trail updates (a trail is 50 points per robot: the heaviest entity).
TRAIL_EVERY = 5
#: Steps a `Batch` holds back by default.
BATCH_STEPS = 10


# ------------------------------------------------------------------------------- entity paths


class entities:
    """Every Rerun entity path of a run, built in one place."""

    ARENA = "arena"
    WALLS = "arena/walls"
    BOXES = "arena/boxes"
    CYLINDERS = "arena/cylinders"
    NEST = "arena/nest"
    ZONES = "arena/zones"
    LIGHTS = "arena/lights"
    FOOD = "arena/food"
    ROBOTS = "arena/robots"
    KILLED = "arena/killed"
    TRAILS = "arena/trails"
    LINKS = "arena/links"
    FORECASTS = "arena/forecasts"
    ROBOT_ROOT = "robots"
    PREDICTIONS = "predictions"
    FEDERATED_LOSS = "federated/loss"

    @staticmethod
    def robot(r: RobotId) -> str:
        return f"robots/{r}"

    @staticmethod
    def barrier(r: RobotId) -> str:
        """samples, quota, ready-list size, quorum (one Scalars, four series)."""
        return f"robots/{r}/barrier"

    @staticmethod
    def round(r: RobotId) -> str:
        return f"robots/{r}/round"

    @staticmethod
    def state(r: RobotId) -> str:
        """The learning-tier state as a code (`STATE_CODES`)."""
        return f"robots/{r}/state"

    @staticmethod
    def events(r: RobotId) -> str:
        """State transitions as text."""
        return f"robots/{r}/events"

    @staticmethod
    def refused(r: RobotId) -> str:
        """Counters under faults: entries refused, learners dropped, rejoins (one Scalars, three series)."""
        return f"robots/{r}/refused"

    @staticmethod
    def suspected_by(r: RobotId, observer: RobotId) -> str:
        """1 while robot `observer` suspects robot `r` (`flowfl.learning.reputation`), else 0."""
        return f"robots/{r}/suspected_by/{observer}"

    @staticmethod
    def val_loss(r: RobotId) -> str:
        return f"robots/{r}/val_loss"

    @staticmethod
    def prediction(observer: RobotId, neighbour: RobotId) -> str:
        return f"predictions/{observer}/{neighbour}"

    @staticmethod
    def observed(observer: RobotId, neighbour: RobotId) -> str:
        return f"predictions/{observer}/{neighbour}/observed"

    @staticmethod
    def predicted(observer: RobotId, neighbour: RobotId) -> str:
        return f"predictions/{observer}/{neighbour}/predicted"

    @staticmethod
    def truth(observer: RobotId, neighbour: RobotId) -> str:
        return f"predictions/{observer}/{neighbour}/truth"

    @staticmethod
    def observer_frame(observer: RobotId) -> str:
        """Every forecast of `observer` in its own frame."""
        return f"predictions/{observer}"

    @staticmethod
    def arena_forecast(observer: RobotId, neighbour: RobotId, part: str) -> str:
        """`observer`'s forecast of `neighbour` in the arena; `part` is one of `FORECAST_PARTS`."""
        return f"arena/forecasts/{observer}/{neighbour}/{part}"


#: The entities of a forecast drawn in the arena: its paths (observed, truth, since, predicted) and
#: its points (where the observed path starts, labelled, and where the two futures end).
FORECAST_PARTS = ("paths", "points")


# ------------------------------------------------------------------------------------ colours

def _rgba(r: int, g: int, b: int, a: int = 255) -> int:
    return (r << 24) | (g << 16) | (b << 8) | a


STATE_CODES = {State.IDLE.value: 0, State.BARRIER.value: 1, State.LEARNING.value: 2,
               State.SHARING.value: 3, State.SYNCING.value: 4}
#: Colour per learning-tier state; UNKNOWN when the world does not know the states.
STATE_COLORS = {
    State.IDLE.value: _rgba(66, 133, 244),
    State.BARRIER.value: _rgba(251, 140, 0),
    State.LEARNING.value: _rgba(229, 57, 53),
    State.SHARING.value: _rgba(67, 160, 71),
}
UNKNOWN_COLOR = _rgba(66, 133, 244)
KILLED_COLOR = _rgba(150, 150, 150)
LINK_COLOR = _rgba(120, 144, 156, 140)
TRAIL_COLOR = _rgba(90, 90, 90, 110)
WALL_COLOR = _rgba(40, 40, 40)
BOX_COLOR = _rgba(121, 85, 72)
CYLINDER_COLOR = _rgba(141, 110, 99)
NEST_COLOR = _rgba(255, 213, 79)
LIGHT_COLOR = _rgba(255, 235, 59)
FOOD_COLOR = _rgba(46, 125, 50)
#: Forecast colours, apart from the state colours of the robots they are drawn over.
OBSERVED_COLOR = _rgba(0, 172, 193)
PREDICTED_COLOR = _rgba(216, 27, 196)
TRUTH_COLOR = _rgba(33, 33, 33)
SINCE_COLOR = _rgba(60, 60, 60, 170)
#: Forecasts are drawn over robots (Points2D draw at 30), links and trails (LineStrips2D at 20).
FORECAST_DRAW_ORDER = 40.0
ZONE_NAMES = {0: "avoidance", 1: "flocking", 2: "foraging"}


# ------------------------------------------------------------------------------ arrow builders

_POS_TYPE = Position2DBatch._ARROW_DATATYPE
_STRIP_TYPE = LineStrip2DBatch._ARROW_DATATYPE
_COLOR_TYPE = ColorBatch._ARROW_DATATYPE


def _positions(xy: np.ndarray) -> pa.Array:
    """(N, 2) floats -> a Position2D Arrow array (no per-point Python)."""
    flat = pa.array(np.ascontiguousarray(xy, dtype=np.float32).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, type=_POS_TYPE)


def _strips(points: np.ndarray, lengths: np.ndarray) -> pa.Array:
    """Points (P, 2) cut into consecutive strips of `lengths` -> a LineStrip2D Arrow array."""
    offsets = np.zeros(len(lengths) + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    pts = pa.FixedSizeListArray.from_arrays(
        pa.array(np.ascontiguousarray(points, dtype=np.float32).reshape(-1)), type=_STRIP_TYPE.value_type
    )
    return pa.ListArray.from_arrays(pa.array(offsets), pts, type=_STRIP_TYPE)


def _colors(rgba: np.ndarray) -> pa.Array:
    return pa.array(np.asarray(rgba, dtype=np.uint32), type=_COLOR_TYPE)


# ----------------------------------------------------------------------------------- sending


class Batch:
    """A stream whose "step" rows are held back and sent as columns every `steps` steps.

    Wrap the process's stream once (`batch = Batch(rec)`), pass `batch` wherever a stream goes,
    and `flush()` before closing. The viewer then lags by at most `steps` steps; each flush is
    one `send_columns` per entity instead of one `log` per entity per step. Rows on other
    timelines, and static data, go straight to the stream.
    """

    def __init__(self, rec: rr.RecordingStream, steps: int = BATCH_STEPS) -> None:
        self.rec = rec
        self.steps = max(1, int(steps))
        self._first: int | None = None
        self._rows: dict[str, _Rows] = {}

    def put(self, path: str, archetype: type, step: int, fields: Mapping[str, Any]) -> None:
        """Queue one row of `archetype` fields for `path` at `step`."""
        if self._first is not None and step >= self._first + self.steps:
            self.flush()
        if self._first is None:
            self._first = step
        rows = self._rows.get(path)
        if rows is None or rows.archetype is not archetype:
            if rows is not None:
                self._send(path, rows)
            rows = self._rows[path] = _Rows(archetype)
        rows.add(step, fields)

    def flush(self) -> None:
        """Send every queued row."""
        for path, rows in self._rows.items():
            self._send(path, rows)
        self._rows.clear()
        self._first = None

    def _send(self, path: str, rows: _Rows) -> None:
        if not rows.steps:
            return
        for _names, steps, columns in rows.columns():
            self.rec.send_columns(path, indexes=[rr.TimeColumn(STEP, sequence=steps)], columns=columns)
        rows.steps.clear()


@dataclass
class _Rows:
    """Queued rows of one entity, grouped by which fields they carry."""

    archetype: type
    steps: list[int] = field(default_factory=list)
    groups: dict[tuple[str, ...], tuple[list[int], dict[str, list[Any]]]] = field(default_factory=dict)

    def add(self, step: int, fields: Mapping[str, Any]) -> None:
        names = tuple(sorted(fields))
        steps, values = self.groups.setdefault(names, ([], {n: [] for n in names}))
        steps.append(step)
        for n in names:
            values[n].append(_as_array(fields[n]))
        self.steps.append(step)

    def columns(self) -> Iterable[tuple[tuple[str, ...], list[int], list[rr.ComponentColumn]]]:
        for names, (steps, values) in self.groups.items():
            merged = {n: _concat(v) for n, v in values.items()}
            lengths = {n: [len(a) for a in v] for n, v in values.items()}
            cols = []
            for batch in self.archetype.from_fields(**merged).as_component_batches():
                descr = batch.component_descriptor()
                name = descr.component.split(":", 1)[1]
                cols.append(rr.ComponentColumn(descr, batch, lengths=lengths[name]))
            yield names, steps, cols
        self.groups.clear()


def _as_array(value: Any) -> pa.Array | np.ndarray:
    if isinstance(value, pa.Array):
        return value
    if isinstance(value, (list, tuple)) and value and isinstance(value[0], str):
        return pa.array(value, type=pa.string())
    return np.atleast_1d(np.asarray(value))


def _concat(parts: list[Any]) -> Any:
    """Concatenate one field's rows (all Arrow arrays, or all numpy arrays)."""
    if len(parts) == 1:
        return parts[0]
    if isinstance(parts[0], pa.Array):
        return pa.concat_arrays(parts)
    return np.concatenate(parts)


Stream = rr.RecordingStream | Batch


def _stream(rec: Stream) -> rr.RecordingStream:
    return rec.rec if isinstance(rec, Batch) else rec


def _put(rec: Stream, path: str, archetype: type, times: Mapping[str, int], **fields: Any) -> None:
    """Log one row now, or queue it if `rec` is a Batch and the row is on "step" only."""
    if isinstance(rec, Batch) and set(times) == {STEP}:
        rec.put(path, archetype, times[STEP], fields)
        return
    stream = _stream(rec)
    stream.reset_time()
    for timeline, t in times.items():
        stream.set_time(timeline, sequence=int(t))
    stream.log(path, archetype.from_fields(**fields))


# ------------------------------------------------------------------------------------- arena


def log_arena(rec: Stream, geometry: Mapping[str, Any], step: int = 0) -> None:
    """Log the arena of `Sim.geometry()` and the views' fixed styling (static).

    Lights and food can move (food respawns, the flocking light jumps), and static data would
    shadow any later update, so they are logged on "step" at `step` (see `log_items`).
    """
    stream = _stream(rec)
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
                                              colors=_rgba(0, 0, 0, 60), radii=0.005, draw_order=0.5),
                   static=True)
    _log_styling(stream)
    log_items(rec, step, geometry)


def log_items(rec: Stream, step: int, geometry: Mapping[str, Any]) -> None:
    """Log the current lights and food items of `geometry` at `step`."""
    lights = np.asarray(geometry.get("lights", []), dtype=np.float32).reshape(-1, 2)
    food = np.asarray(geometry.get("food", []), dtype=np.float32).reshape(-1, 2)
    times = {STEP: step}
    _put(rec, entities.LIGHTS, rr.Points2D, times, positions=_positions(lights), radii=[0.06],
         colors=_colors([LIGHT_COLOR]))
    _put(rec, entities.FOOD, rr.Points2D, times, positions=_positions(food),
         radii=[float(geometry.get("food_radius", 0.1))], colors=_colors([FOOD_COLOR]))


def _log_styling(stream: rr.RecordingStream) -> None:
    """Static series styling (names, colours) that every plot picks up."""
    stream.log(entities.FEDERATED_LOSS, rr.SeriesLines(names=["federated loss"], colors=np.array([_rgba(0, 0, 0)], dtype=np.uint32),
                                                       widths=[2.5]), static=True)


#: Values logged only on change hold until the next one (drawn as steps, not ramps).
_STEP_AFTER = rr.components.InterpolationMode.StepAfter


def style_robot(rec: Stream, robot: RobotId) -> None:
    """Log robot `robot`'s series names (static; once per robot, done by `log_robot_step`)."""
    stream = _stream(rec)
    stream.log(entities.barrier(robot), rr.SeriesLines(
        names=[f"{robot} samples", f"{robot} quota", f"{robot} ready seen", f"{robot} quorum"],
        colors=np.array([_rgba(66, 133, 244), _rgba(120, 120, 120), _rgba(251, 140, 0), _rgba(229, 57, 53)],
                        dtype=np.uint32),
        widths=[1.5, 1.0, 1.5, 1.0], interpolation_mode=_STEP_AFTER), static=True)
    stream.log(entities.round(robot), rr.SeriesLines(names=[f"{robot} round"], interpolation_mode=_STEP_AFTER),
               static=True)
    stream.log(entities.state(robot), rr.SeriesLines(names=[f"{robot} state"], interpolation_mode=_STEP_AFTER),
               static=True)
    stream.log(entities.val_loss(robot), rr.SeriesPoints(names=[f"{robot} val loss"], marker_sizes=[3.0]),
               static=True)


# -------------------------------------------------------------------------------- world step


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
    _put(rec, entities.ROBOTS, rr.Points2D, times, positions=_positions(xy[ids]), colors=_colors(colors),
         radii=[ROBOT_RADIUS], labels=_labels(tuple(ids.tolist()), "{}"))
    dead = np.flatnonzero(~alive)
    _put(rec, entities.KILLED, rr.Points2D, times, positions=_positions(xy[dead]),
         colors=_colors([KILLED_COLOR]), radii=[ROBOT_RADIUS],
         labels=_labels(tuple(dead.tolist()), "robot {} (killed)"))
    links = undirected(pairs)
    if len(links):
        links = links[(links < k).all(axis=1)]
    pts = xy[links.reshape(-1)] if len(links) else np.zeros((0, 2))
    _put(rec, entities.LINKS, rr.LineStrips2D, times, strips=_strips(pts, np.full(len(links), 2)),
         colors=_colors([LINK_COLOR]), radii=[0.006])
    if trails is not None:
        trails.push(poses)
        if trails.due(step):
            tr = trails.ordered()
            n = tr.shape[1]
            _put(rec, entities.TRAILS, rr.LineStrips2D, times,
                 strips=_strips(tr.reshape(-1, 2), np.full(k, n)), colors=_colors([TRAIL_COLOR]),
                 radii=[0.008])


# -------------------------------------------------------------------------------- robot step


def log_robot_step(rec: Stream, robot: RobotId, step: int, stats: LearningStats,
                   previous: LearningStats | None = None) -> LearningStats:
    """Log robot `robot`'s barrier panel at `step`; return `stats` (pass it back as `previous`).

    The barrier panel is one series group per robot: samples vs quota, the size of the ready
    list its replica holds for its round vs the quorum; plus its round number and its state
    (a code, `STATE_CODES`, and a text line at each transition). With `previous`, only what
    changed is sent: most steps then log nothing.
    """
    times = {STEP: step}
    if previous is None:
        style_robot(rec, robot)
    if previous is None or (stats.samples, stats.quota, stats.ready_seen, stats.quorum) != (
            previous.samples, previous.quota, previous.ready_seen, previous.quorum):
        _put(rec, entities.barrier(robot), rr.Scalars, times,
             scalars=np.array([stats.samples, stats.quota, stats.ready_seen, stats.quorum], dtype=np.float64))
    if previous is None or stats.round != previous.round:
        _put(rec, entities.round(robot), rr.Scalars, times, scalars=np.array([stats.round], dtype=np.float64))
    if previous is None or stats.state != previous.state:
        _put(rec, entities.state(robot), rr.Scalars, times,
             scalars=np.array([STATE_CODES.get(stats.state, -1)], dtype=np.float64))
        was = "start" if previous is None else previous.state
        _put(rec, entities.events(robot), rr.TextLog, times,
             text=[f"robot {robot}: {was} -> {stats.state} (round {stats.round}, "
                   f"{stats.samples}/{stats.quota} samples, {stats.ready_seen}/{stats.quorum} ready)"],
             level=["INFO"])
    return stats


def log_robot_faults(rec: Stream, robot: RobotId, step: int, refused: int, dropped: int, rejoins: int) -> None:
    """Log robot `robot`'s fault counters at `step`: stigmergy entries refused, learners dropped, rejoins."""
    _put(rec, entities.refused(robot), rr.Scalars, {STEP: step},
         scalars=np.array([refused, dropped, rejoins], dtype=np.float64))


def log_suspects(rec: Stream, robot: RobotId, step: int, suspects: tuple[RobotId, ...],
                 previous: tuple[RobotId, ...] = ()) -> None:
    """Log that robot `robot` now suspects `suspects` (it suspected `previous`): a line in its events
    and, under each robot it starts or stops suspecting, `suspected_by/{robot}` set to 1 or 0."""
    times = {STEP: step}
    for j in sorted(set(suspects) ^ set(previous)):
        _put(rec, entities.suspected_by(j, robot), rr.Scalars, times,
             scalars=np.array([1.0 if j in suspects else 0.0], dtype=np.float64))
    text = f"robot {robot} suspects {', '.join(map(str, suspects))}" if suspects else f"robot {robot} suspects no one"
    _put(rec, entities.events(robot), rr.TextLog, times, text=[text], level=["WARN" if suspects else "INFO"])


# ------------------------------------------------------------------------------------ rounds


def log_round(rec: Stream, robot: RobotId, round: int, val_loss: float, learner: bool,
              step: int | None = None) -> None:
    """Log robot `robot`'s validation loss of `round` (learners only; NaN is skipped).

    On "round", and also on "step" at `step` when given.
    """
    if not learner or not math.isfinite(val_loss):
        return
    times = {ROUND: round} if step is None else {ROUND: round, STEP: step}
    _put(rec, entities.val_loss(robot), rr.Scalars, times, scalars=np.array([val_loss], dtype=np.float64))


def log_federated_loss(rec: Stream, round: int, loss: float, step: int | None = None) -> None:
    """Log the loss of the federated model after `round`."""
    if not math.isfinite(loss):
        return
    times = {ROUND: round} if step is None else {ROUND: round, STEP: step}
    _put(rec, entities.FEDERATED_LOSS, rr.Scalars, times, scalars=np.array([loss], dtype=np.float64))


# -------------------------------------------------------------------------------- prediction


def log_prediction(rec: Stream, robot: RobotId, neighbour: RobotId, step: int, observed: np.ndarray,
                   predicted: np.ndarray, truth: np.ndarray | None = None) -> None:
    """Log a forecast of `neighbour` made by `robot` at `step`, in the observer's frame.

    `observed` (32, 2) are the steps the model saw, `predicted` (48, 2) its forecast, `truth`
    (48, 2) the steps that followed once known (call again with it; it replaces the old one).
    The predicted and true strips start at the last observed point so the three read as one
    trajectory.
    """
    times = {STEP: step}
    obs = np.asarray(observed, dtype=np.float32).reshape(-1, 2)
    last = obs[-1:] if len(obs) else np.zeros((0, 2), dtype=np.float32)
    _put(rec, entities.observed(robot, neighbour), rr.LineStrips2D, times,
         strips=_strips(obs, np.array([len(obs)])), colors=_colors([OBSERVED_COLOR]), radii=[0.01],
         labels=["observed"])
    pred = np.concatenate([last, np.asarray(predicted, dtype=np.float32).reshape(-1, 2)])
    _put(rec, entities.predicted(robot, neighbour), rr.LineStrips2D, times,
         strips=_strips(pred, np.array([len(pred)])), colors=_colors([PREDICTED_COLOR]), radii=[0.01],
         labels=["predicted"])
    if truth is not None:
        tru = np.concatenate([last, np.asarray(truth, dtype=np.float32).reshape(-1, 2)])
        _put(rec, entities.truth(robot, neighbour), rr.LineStrips2D, times,
             strips=_strips(tru, np.array([len(tru)])), colors=_colors([TRUTH_COLOR]), radii=[0.01],
             labels=["truth"])


def arena_paths(origin: Sequence[float], observed: np.ndarray, predicted: np.ndarray,
                truth: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """A forecast's three paths taken from the observer's frame `origin` (its pose at the sample's
    start) to the arena; the two futures start at the last observed point."""
    obs = from_frame(origin, observed)
    last = obs[-1:]
    pred = np.concatenate([last, from_frame(origin, predicted)])
    tru = None if truth is None else np.concatenate([last, from_frame(origin, truth)])
    return obs, pred, tru


def log_arena_forecast(rec: Stream, robot: RobotId, neighbour: RobotId, step: int, origin: Sequence[float],
                       observed: np.ndarray, predicted: np.ndarray, truth: np.ndarray | None = None,
                       since: np.ndarray | None = None) -> None:
    """Draw `robot`'s forecast of `neighbour` made at `step` in the arena, over the swarm.

    `observed`, `predicted`, `truth` are in the observer's frame fixed at the sample's start,
    as `log_prediction` takes them, and `origin` is the observer's pose at that start
    (`Sample.origin`); `since` (same frame, with `truth` only) is where the neighbour went after
    the truth, up to `step`: a thin line from the truth's end to where the neighbour is at
    `step`, so that each forecast leads to its robot.

    Two entities (`FORECAST_PARTS`), each one row, so that a viewer never shows parts of two
    forecasts: "paths", the strips observed, truth, since, predicted (last, drawn on top), and
    "points", a dot labelled "observer->neighbour" (with an arrow) where the observed path
    starts, away from the ends a person compares, and a dot where each future ends. It
    replaces the previous forecast of the pair; `clear_arena_forecast` takes it away.
    """
    obs, pred, tru = arena_paths(origin, observed, predicted, truth)
    strips, colors, radii = [obs], [OBSERVED_COLOR], [0.012]
    points, dots = [obs[0], pred[-1]], [OBSERVED_COLOR, PREDICTED_COLOR]
    labels = [f"{robot}\u2192{neighbour}", ""]
    if tru is not None:
        strips.append(tru)
        colors.append(TRUTH_COLOR)
        radii.append(0.012)
        points.append(tru[-1])
        dots.append(TRUTH_COLOR)
        labels.append("")
        if since is not None and len(since):
            strips.append(np.concatenate([tru[-1:], from_frame(origin, since)]))
            colors.append(SINCE_COLOR)
            radii.append(0.008)
    strips.append(pred)
    colors.append(PREDICTED_COLOR)
    radii.append(0.014)
    times = {STEP: step}
    _put(rec, entities.arena_forecast(robot, neighbour, "paths"), rr.LineStrips2D, times,
         strips=_strips(np.concatenate(strips), np.array([len(x) for x in strips])), colors=_colors(colors),
         radii=np.array(radii, dtype=np.float32), draw_order=[FORECAST_DRAW_ORDER])
    _put(rec, entities.arena_forecast(robot, neighbour, "points"), rr.Points2D, times,
         positions=_positions(np.array(points)), colors=_colors(dots), radii=[0.022],
         labels=pa.array(labels, type=pa.string()), draw_order=[FORECAST_DRAW_ORDER + 1])


def clear_arena_forecast(rec: Stream, robot: RobotId, neighbour: RobotId, step: int) -> None:
    """Take `robot`'s forecast of `neighbour` out of the arena from `step` on."""
    times = {STEP: step}
    empty = np.zeros((0, 2), dtype=np.float32)
    _put(rec, entities.arena_forecast(robot, neighbour, "paths"), rr.LineStrips2D, times,
         strips=_strips(empty, np.zeros(0, dtype=np.int32)))
    _put(rec, entities.arena_forecast(robot, neighbour, "points"), rr.Points2D, times, positions=_positions(empty))


# --------------------------------------------------------------------------------- blueprint


def blueprint(size: float | None = None, k: int | None = None, forecasters: int | None = None) -> rrb.Blueprint:
    """The default layout: the arena | barrier panel, states, losses | forecasts, transitions.

    `size`: the arena side (m), to frame the arena view; `k`: the number of robots, to list
    each robot's series (view contents only take a trailing `/**` wildcard); `forecasters`: the
    robots 0..N-1 that forecast, one tab each for their forecasts in their own frame (None: one
    view of every observer's).
    """
    bounds = None
    if size:
        h = size / 2 + 0.2
        bounds = rrb.VisualBounds2D(x_range=[-h, h], y_range=[-h, h])

    def per_robot(name: str) -> list[str]:
        if k is None:
            return [f"+ /{entities.ROBOT_ROOT}/**"]
        return [f"+ /{getattr(entities, name)(r)}" for r in range(k)]

    arena = rrb.Spatial2DView(name="arena", origin="/", contents=[f"+ /{entities.ARENA}/**"],
                              visual_bounds=bounds)
    barrier = rrb.TimeSeriesView(name="barrier: samples/quota, ready seen/quorum", origin="/",
                                 contents=per_robot("barrier"))
    states = rrb.TimeSeriesView(name="state (0 idle 1 barrier 2 learning 3 sharing), round", origin="/",
                                contents=per_robot("state") + (per_robot("round") if k is not None else []))
    loss = rrb.TimeSeriesView(name="validation loss per robot, federated loss", origin="/",
                              contents=(per_robot("val_loss") if k is not None else
                                        [f"+ /{entities.ROBOT_ROOT}/**"]) + ["+ /federated/**"])
    if forecasters is None:
        forecast = rrb.Spatial2DView(name="forecasts (observer frame)", origin="/",
                                     contents=[f"+ /{entities.PREDICTIONS}/**"])
    else:
        # origin "/" so that the y-up flip logged at /predictions applies.
        forecast = rrb.Tabs(*[rrb.Spatial2DView(name=f"robot {r}'s frame", origin="/",
                                                contents=[f"+ /{entities.observer_frame(r)}/**"])
                              for r in range(max(1, forecasters))])
    events = rrb.TextLogView(name="transitions", origin="/", contents=[f"+ /{entities.ROBOT_ROOT}/**"])
    return rrb.Blueprint(
        rrb.Horizontal(
            arena,
            rrb.Vertical(barrier, states, loss),
            rrb.Vertical(forecast, events),
            column_shares=[3, 2, 1.5],
        ),
        rrb.TimePanel(timeline=STEP, state="collapsed"),  # the play bar only: the views get the height
        collapse_panels=True,
    )
