"""The barrier and learning panels: per robot its samples vs quota and ready list vs quorum, its
round and learning-tier state (with a text line per transition), fault counters, suspects, and
the validation and federated losses per round.
"""

from __future__ import annotations

import math

import numpy as np
import rerun as rr

from flowfl.learning.scheduling import LearningStats, State
from flowfl.viewer.entities import entities
from flowfl.viewer.palette import rgba
from flowfl.viewer.stream import ROUND, STEP, Stream, put, recording
from flowfl.wire.messages import RobotId

#: The learning-tier state as a number on the state plot.
STATE_CODES = {State.IDLE.value: 0, State.BARRIER.value: 1, State.LEARNING.value: 2,
               State.SHARING.value: 3, State.SYNCING.value: 4}


def style_federated_loss(stream: rr.RecordingStream) -> None:
    """Static series styling (names, colours) that every plot picks up."""
    stream.log(entities.FEDERATED_LOSS, rr.SeriesLines(names=["federated loss"], colors=np.array([rgba(0, 0, 0)], dtype=np.uint32),
                                                       widths=[2.5]), static=True)


#: Values logged only on change hold until the next one (drawn as steps, not ramps).
_STEP_AFTER = rr.components.InterpolationMode.StepAfter


def style_robot(rec: Stream, robot: RobotId) -> None:
    """Log robot `robot`'s series names (static; once per robot, done by `log_robot_step`)."""
    stream = recording(rec)
    stream.log(entities.barrier(robot), rr.SeriesLines(
        names=[f"{robot} samples", f"{robot} quota", f"{robot} ready seen", f"{robot} quorum"],
        colors=np.array([rgba(66, 133, 244), rgba(120, 120, 120), rgba(251, 140, 0), rgba(229, 57, 53)],
                        dtype=np.uint32),
        widths=[1.5, 1.0, 1.5, 1.0], interpolation_mode=_STEP_AFTER), static=True)
    stream.log(entities.round(robot), rr.SeriesLines(names=[f"{robot} round"], interpolation_mode=_STEP_AFTER),
               static=True)
    stream.log(entities.state(robot), rr.SeriesLines(names=[f"{robot} state"], interpolation_mode=_STEP_AFTER),
               static=True)
    stream.log(entities.val_loss(robot), rr.SeriesPoints(names=[f"{robot} val loss"], marker_sizes=[3.0]),
               static=True)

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
        put(rec, entities.barrier(robot), rr.Scalars, times,
             scalars=np.array([stats.samples, stats.quota, stats.ready_seen, stats.quorum], dtype=np.float64))
    if previous is None or stats.round != previous.round:
        put(rec, entities.round(robot), rr.Scalars, times, scalars=np.array([stats.round], dtype=np.float64))
    if previous is None or stats.state != previous.state:
        put(rec, entities.state(robot), rr.Scalars, times,
             scalars=np.array([STATE_CODES.get(stats.state, -1)], dtype=np.float64))
        was = "start" if previous is None else previous.state
        put(rec, entities.events(robot), rr.TextLog, times,
             text=[f"robot {robot}: {was} -> {stats.state} (round {stats.round}, "
                   f"{stats.samples}/{stats.quota} samples, {stats.ready_seen}/{stats.quorum} ready)"],
             level=["INFO"])
    return stats


def log_robot_faults(rec: Stream, robot: RobotId, step: int, refused: int, dropped: int, rejoins: int) -> None:
    """Log robot `robot`'s fault counters at `step`: stigmergy entries refused, learners dropped, rejoins."""
    put(rec, entities.refused(robot), rr.Scalars, {STEP: step},
         scalars=np.array([refused, dropped, rejoins], dtype=np.float64))


def log_suspects(rec: Stream, robot: RobotId, step: int, suspects: tuple[RobotId, ...],
                 previous: tuple[RobotId, ...] = ()) -> None:
    """Log that robot `robot` now suspects `suspects` (it suspected `previous`): a line in its events
    and, under each robot it starts or stops suspecting, `suspected_by/{robot}` set to 1 or 0."""
    times = {STEP: step}
    for j in sorted(set(suspects) ^ set(previous)):
        put(rec, entities.suspected_by(j, robot), rr.Scalars, times,
             scalars=np.array([1.0 if j in suspects else 0.0], dtype=np.float64))
    text = f"robot {robot} suspects {', '.join(map(str, suspects))}" if suspects else f"robot {robot} suspects no one"
    put(rec, entities.events(robot), rr.TextLog, times, text=[text], level=["WARN" if suspects else "INFO"])


# ------------------------------------------------------------------------------------ rounds


def log_round(rec: Stream, robot: RobotId, round: int, val_loss: float, learner: bool,
              step: int | None = None) -> None:
    """Log robot `robot`'s validation loss of `round` (learners only; NaN is skipped).

    On "round", and also on "step" at `step` when given.
    """
    if not learner or not math.isfinite(val_loss):
        return
    times = {ROUND: round} if step is None else {ROUND: round, STEP: step}
    put(rec, entities.val_loss(robot), rr.Scalars, times, scalars=np.array([val_loss], dtype=np.float64))


def log_federated_loss(rec: Stream, round: int, loss: float, step: int | None = None) -> None:
    """Log the loss of the federated model after `round`."""
    if not math.isfinite(loss):
        return
    times = {ROUND: round} if step is None else {ROUND: round, STEP: step}
    put(rec, entities.FEDERATED_LOSS, rr.Scalars, times, scalars=np.array([loss], dtype=np.float64))
