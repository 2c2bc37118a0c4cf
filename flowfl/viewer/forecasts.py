"""Forecasts: a robot's model forecasting a neighbour's path, drawn twice.

In the arena (`log_arena_forecast`: the observer's latest forecast of each neighbour, taken to
the arena with the observer's pose at the sample's start, on top of the swarm), and in the
observer's frame fixed at the sample's start, the frame the model sees (`log_prediction`,
`messages.Sample`), one view per observer.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pyarrow as pa
import rerun as rr

from flowfl.frames import from_frame
from flowfl.viewer.entities import entities
from flowfl.viewer.palette import OBSERVED_COLOR, PREDICTED_COLOR, SINCE_COLOR, TRUTH_COLOR
from flowfl.viewer.stream import STEP, Stream, arrow_colors, arrow_positions, arrow_strips, put
from flowfl.wire.messages import RobotId

#: Forecasts are drawn over robots (Points2D draw at 30), links and trails (LineStrips2D at 20).
FORECAST_DRAW_ORDER = 40.0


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
    put(rec, entities.observed(robot, neighbour), rr.LineStrips2D, times,
         strips=arrow_strips(obs, np.array([len(obs)])), colors=arrow_colors([OBSERVED_COLOR]), radii=[0.01],
         labels=["observed"])
    pred = np.concatenate([last, np.asarray(predicted, dtype=np.float32).reshape(-1, 2)])
    put(rec, entities.predicted(robot, neighbour), rr.LineStrips2D, times,
         strips=arrow_strips(pred, np.array([len(pred)])), colors=arrow_colors([PREDICTED_COLOR]), radii=[0.01],
         labels=["predicted"])
    if truth is not None:
        tru = np.concatenate([last, np.asarray(truth, dtype=np.float32).reshape(-1, 2)])
        put(rec, entities.truth(robot, neighbour), rr.LineStrips2D, times,
             strips=arrow_strips(tru, np.array([len(tru)])), colors=arrow_colors([TRUTH_COLOR]), radii=[0.01],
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
    put(rec, entities.arena_forecast(robot, neighbour, "paths"), rr.LineStrips2D, times,
         strips=arrow_strips(np.concatenate(strips), np.array([len(x) for x in strips])), colors=arrow_colors(colors),
         radii=np.array(radii, dtype=np.float32), draw_order=[FORECAST_DRAW_ORDER])
    put(rec, entities.arena_forecast(robot, neighbour, "points"), rr.Points2D, times,
         positions=arrow_positions(np.array(points)), colors=arrow_colors(dots), radii=[0.022],
         labels=pa.array(labels, type=pa.string()), draw_order=[FORECAST_DRAW_ORDER + 1])


def clear_arena_forecast(rec: Stream, robot: RobotId, neighbour: RobotId, step: int) -> None:
    """Take `robot`'s forecast of `neighbour` out of the arena from `step` on."""
    times = {STEP: step}
    empty = np.zeros((0, 2), dtype=np.float32)
    put(rec, entities.arena_forecast(robot, neighbour, "paths"), rr.LineStrips2D, times,
         strips=arrow_strips(empty, np.zeros(0, dtype=np.int32)))
    put(rec, entities.arena_forecast(robot, neighbour, "points"), rr.Points2D, times, positions=arrow_positions(empty))
