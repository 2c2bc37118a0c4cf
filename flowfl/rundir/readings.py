"""`readings.bin`: every robot's own sensor readings at every step, the ground truth an oracle uses.

Written beside `poses.dat` when `[run] record_context = true`. No robot ever reads it: it is what
each robot's controller was given (its proximity rays and its light vector), so that an evaluation
can ask how much of a neighbour's motion was predictable from what that neighbour itself sensed
(the oracle row of `reports/context/`, `flowfl.analysis.oracle`).

The format, version 1:
- one header line of ASCII JSON ending in a newline: {"format": "flowfl-readings", "version": 1,
  "robots": K, "dtype": "<f4", "fields": [["proximity", 8], ["light", 2]]};
- then one fixed-size little-endian record per step, in step order: the step (int64) and the
  K robots' readings (K x 10 float32, robot i in row i): the 8 proximity rays in [0, 1] in the
  robot's body order, then the light vector in the robot's own frame.

A last record cut short (the world was killed mid-write) is left out with a warning; anything
else malformed is a `RunDirError` naming the file and what is wrong.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from flowfl import jsonio
from flowfl.errors import RunDirError
from flowfl.rundir.base import PathArg, TextWriter, read_binary_header, read_binary_records
from flowfl.wire.messages import N_PROXIMITY

FORMAT = "flowfl-readings"
VERSION = 1
DTYPE = np.dtype("<f4")
FIELDS: tuple[tuple[str, int], ...] = (("proximity", N_PROXIMITY), ("light", 2))
WIDTH = N_PROXIMITY + 2


def header(robots: int) -> bytes:
    """The header line of a readings.bin of `robots` robots."""
    return (jsonio.dumps({"format": FORMAT, "version": VERSION, "robots": robots, "dtype": DTYPE.str,
                          "fields": [list(f) for f in FIELDS]}, indent=None) + "\n").encode("ascii")


def record_type(robots: int) -> np.dtype:
    return np.dtype([("step", "<i8"), ("readings", DTYPE, (robots, WIDTH))])


class ReadingsWriter(TextWriter):
    """Append each step's readings of all robots to a readings.bin."""

    def __init__(self, path: PathArg, robots: int) -> None:
        super().__init__(path, binary=True)
        self._put(header(robots))
        self._rec = np.zeros((), record_type(robots))
        self.robots = robots

    def write(self, step: int, proximity: np.ndarray, light: np.ndarray) -> None:
        """Write one step: `proximity` (K, 8) and `light` (K, 2), robot i in row i."""
        self._rec["step"] = step
        self._rec["readings"][:, :N_PROXIMITY] = proximity
        self._rec["readings"][:, N_PROXIMITY:] = light
        self._put(self._rec.tobytes())


def read_readings(path: PathArg) -> tuple[np.ndarray, np.ndarray]:
    """Return (steps (T,), readings (T, K, 10) float32, read-only) of a readings.bin."""
    path = Path(path)
    head, offset = read_binary_header(path, FORMAT, "a readings.bin")
    robots = head.get("robots")
    if not isinstance(robots, int) or isinstance(robots, bool) or robots < 1:
        raise RunDirError(f"{path}: header field 'robots' is {robots!r}, expected a positive integer")
    expected = json.loads(header(robots))
    recs = read_binary_records(path, head, offset, expected, ("version", "dtype", "fields"), record_type(robots))
    steps = np.array(recs["step"])
    if len(steps) and not (np.diff(steps) == 1).all():
        bad = int(np.argmax(np.diff(steps) != 1)) + 1
        raise RunDirError(f"{path}: record {bad} is step {steps[bad]}, expected {steps[bad - 1] + 1}")
    readings = recs["readings"]
    if not np.isfinite(readings).all():
        bad = int(np.argmin(np.isfinite(readings).all(axis=(1, 2))))
        raise RunDirError(f"{path}: record {bad} (step {steps[bad]}) holds NaN or infinite readings")
    return steps, readings
