"""`context.bin`: the samples' contexts (`flowfl.wire.context`), beside `trajectories.dat`.

The format, version 1:
- one header line of ASCII JSON ending in a newline: {"format": "flowfl-context", "version": 1,
  "steps": 32, "features": 26, "dtype": "<f4", "fields": [["own_xy", 2], ...]} (the layout of a
  row, as `flowfl.wire.context.FIELDS` says);
- then one fixed-size little-endian record per sample, in the order the world wrote its
  samples: observer (int32), neighbour (int32), start step (int64), the context
  (steps x features float32, row-major).

A sample's context is found by (observer, neighbour, start), which names one sample of a run.
The world writes a record for every sample that came with one (the robots record contexts from
this version on); a run directory recorded before has no context.bin, and its samples have none.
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
from flowfl.wire.context import (
    CONTEXT_DTYPE,
    CONTEXT_FEATURES,
    CONTEXT_STEPS,
    FIELDS,
    OTHERS,
    check_context,
)
from flowfl.wire.messages import RobotId, Sample, Step

FORMAT = "flowfl-context"
VERSION = 1
RECORD = np.dtype([("observer", "<i4"), ("neighbour", "<i4"), ("start", "<i8"),
                   ("context", CONTEXT_DTYPE, (CONTEXT_STEPS, CONTEXT_FEATURES))])
"""One record of context.bin."""

Key = tuple[RobotId, RobotId, Step]


def header() -> bytes:
    """The header line of a context.bin written by this version."""
    return (jsonio.dumps({"format": FORMAT, "version": VERSION, "steps": CONTEXT_STEPS,
                          "features": CONTEXT_FEATURES, "dtype": CONTEXT_DTYPE.str,
                          "fields": [list(f) for f in FIELDS]}, indent=None) + "\n").encode("ascii")


class ContextWriter(TextWriter):
    """Append the contexts of samples to a context.bin (samples without one are skipped)."""

    def __init__(self, path: PathArg) -> None:
        super().__init__(path, binary=True)
        self._put(header())
        self.written = 0

    def write(self, sample: Sample) -> None:
        if sample.context is None:
            return
        rec = np.zeros((), RECORD)
        rec["observer"], rec["neighbour"], rec["start"] = sample.observer, sample.neighbour, sample.start
        rec["context"] = sample.context
        self._put(rec.tobytes())
        self.written += 1


def read_contexts(path: PathArg) -> dict[Key, np.ndarray]:
    """(observer, neighbour, start) -> the sample's context (read-only float32 views of the file's bytes)."""
    path = Path(path)
    head, offset = read_binary_header(path, FORMAT, "a context.bin")
    expected = json.loads(header())
    recs = read_binary_records(path, head, offset, expected, ("version", "steps", "features", "dtype", "fields"), RECORD)
    out: dict[Key, np.ndarray] = {}
    for i, (o, n, s) in enumerate(zip(recs["observer"].tolist(), recs["neighbour"].tolist(),
                                      recs["start"].tolist(), strict=True)):
        key = (o, n, s)
        if key in out:
            raise RunDirError(f"{path}: record {i} repeats the sample (observer {o}, neighbour {n}, start {s})")
        out[key] = recs["context"][i]
    ctx = recs["context"]
    marks = ctx[:, :, OTHERS][:, :, 2::3]
    good = np.isfinite(ctx).all(axis=(1, 2)) & ((marks == 0) | (marks == 1)).all(axis=(1, 2))
    if not good.all():
        bad = int(np.argmin(good))
        raise RunDirError(f"{path}: record {bad}: {check_context(np.array(ctx[bad]))}")
    return out


def with_contexts(samples: list[Sample], contexts: dict[Key, np.ndarray]) -> list[Sample]:
    """`samples` with the context each one has in `contexts` (a sample without one keeps None)."""
    from dataclasses import replace

    return [replace(s, context=contexts.get((s.observer, s.neighbour, s.start))) for s in samples]
