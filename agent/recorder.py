"""Sample windowing: turn per-step neighbour sightings into training samples (paper Section IV-A).

The paper's dataset rule: a robot records a neighbour for `length` (100) contiguous steps,
expressed in the robot's own frame at the start of that trajectory (a fixed frame, independent
of the robot's later motion); a trajectory that is interrupted is dropped.

Here, per neighbour:
- a track starts at the first step the neighbour is seen; its frame is the observer's pose at
  that step;
- each step's sighting (x, y in the observer's frame at that step) is taken to the arena frame
  with the observer's pose at that step, then into the track's frame;
- when a track holds `length` points it is emitted as a `Sample` (with its frame's pose as
  `origin`: `flowfl.frames.from_frame` takes it back to the arena); the neighbour's next track
  starts at the next step it is seen, in a new frame;
- a track whose neighbour is not seen at a step is dropped; a gap in the step numbers (a step
  other than the last one plus one) drops every open track, then the step is recorded normally.

Context (`flowfl.wire.context`): given the sensor readings of each step, the recorder keeps the
last `length` steps of what the observer sensed (its pose, its neighbours, its proximity rays and
light) and gives each sample it emits the context of its first `CONTEXT_STEPS` steps, as float32;
a track shorter than `CONTEXT_STEPS` gets none.

Frames: pose (x, y, theta) in the arena frame, theta counter-clockwise from the arena x axis;
in the robot's frame x points forward and y to the left.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from flowfl.frames import to_frame
from flowfl.wire.context import CONTEXT_STEPS, Sensed, context_array, sensed
from flowfl.wire.messages import SAMPLE_LENGTH, Neighbour, RobotId, Sample, Sensors, Step

#: Decimals of a sample's coordinates (micrometres), as trajectories.dat holds them: a robot trains
#: on exactly the values a replay of the run reads back from the file.
SAMPLE_DECIMALS = 6


@dataclass(frozen=True)
class RecorderStats:
    """A snapshot of a recorder's counters."""

    tracks_open: int
    """Tracks being recorded now."""
    samples_emitted: int
    """Tracks completed and emitted as samples."""
    tracks_dropped: int
    """Tracks dropped, for an interruption or a step gap."""
    gaps: int
    """Steps that did not follow the previous step (each dropped every open track)."""


class _Track:
    """A trajectory being recorded: its start step and pose, and its points in the arena frame."""

    __slots__ = ("start", "pose", "points")

    def __init__(self, start: Step, pose: tuple[float, float, float]) -> None:
        self.start = start
        self.pose = (float(pose[0]), float(pose[1]), float(pose[2]))
        self.points: list[tuple[float, float]] = []

    def in_start_frame(self) -> np.ndarray:
        """Return the points in the frame of the start pose, (n, 2) float64."""
        return to_frame(self.pose, np.array(self.points, dtype=np.float64))


class Recorder:
    """Build one observer's samples from the neighbours it sees, one step at a time."""

    def __init__(self, observer: RobotId, length: int = SAMPLE_LENGTH) -> None:
        if length < 1:
            raise ValueError(f"sample length must be >= 1, got {length}")
        self.observer = observer
        self.length = length
        self._tracks: dict[RobotId, _Track] = {}
        self._sensed: deque[tuple[Step, Sensed]] = deque(maxlen=length)
        """The last `length` steps' readings, for the samples' context."""
        self._last_step: Step | None = None
        self._emitted = 0
        self._dropped = 0
        self._gaps = 0

    def observe(
        self,
        step: Step,
        pose: tuple[float, float, float],
        neighbours: Iterable[Neighbour],
        sensors: Sensors | None = None,
    ) -> list[Sample]:
        """Record this step's sightings; return the samples completed, in neighbour-id order.

        With `sensors` (this step's readings), each sample carries its context (module docstring);
        without, none."""
        seen: dict[RobotId, Neighbour] = {}
        for nb in neighbours:
            if nb.id in seen:
                raise ValueError(f"neighbour {nb.id} seen twice at step {step}")
            if nb.id == self.observer:
                raise ValueError(f"robot {self.observer} sees itself at step {step}")
            seen[nb.id] = nb

        if self._last_step is not None and step != self._last_step + 1:
            self._gaps += 1
            self._dropped += len(self._tracks)
            self._tracks.clear()
            self._sensed.clear()
        self._last_step = step
        if sensors is None:
            self._sensed.clear()

        for rid in [rid for rid in self._tracks if rid not in seen]:
            del self._tracks[rid]
            self._dropped += 1

        px, py = float(pose[0]), float(pose[1])
        cos, sin = math.cos(pose[2]), math.sin(pose[2])
        # Local-now -> arena: rotate by theta, translate by the pose.
        points = {rid: (px + cos * nb.x - sin * nb.y, py + sin * nb.x + cos * nb.y)
                  for rid, nb in sorted(seen.items())}
        if sensors is not None:  # before any sample of this step takes its context
            self._sensed.append((step, sensed((float(pose[0]), float(pose[1]), float(pose[2])), points,
                                              sensors.proximity, sensors.light)))
        done: list[Sample] = []
        for rid, point in points.items():
            track = self._tracks.get(rid)
            if track is None:
                track = self._tracks[rid] = _Track(step, pose)
            track.points.append(point)
            if len(track.points) == self.length:
                del self._tracks[rid]
                self._emitted += 1
                done.append(Sample(self.observer, rid, track.start, np.round(track.in_start_frame(), SAMPLE_DECIMALS),
                                   origin=track.pose, context=self._context(track, rid)))
        return done

    def _context(self, track: _Track, rid: RobotId) -> np.ndarray | None:
        """The context of `track`'s first CONTEXT_STEPS steps, if every one of them was sensed."""
        if self.length < CONTEXT_STEPS or not self._sensed or self._sensed[0][0] > track.start:
            return None
        first = track.start - self._sensed[0][0]
        steps = []
        for k in range(CONTEXT_STEPS):
            step, st = self._sensed[first + k]
            if step != track.start + k:
                return None
            steps.append(st)
        return context_array(track.pose, rid, steps)

    def stats(self) -> RecorderStats:
        """Return a snapshot of the counters."""
        return RecorderStats(len(self._tracks), self._emitted, self._dropped, self._gaps)
