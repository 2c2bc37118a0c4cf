"""Sending to Rerun: the timelines, prebuilt Arrow arrays and `Batch`, which the drawings log through.

Every drawing function takes the stream explicitly (an `rr.RecordingStream`, or a `Batch`
wrapping one); nothing in the viewer's drawings touches Rerun's global recording, and the
algorithms never import them.

Timelines: "step" (control steps, shared by the world and every robot process) and "round"
(learning rounds). Round results are also stamped on "step" when the caller knows the step,
so the loss plots fill in whichever timeline is active in the viewer.

Cost: a Rerun log call costs ~50-150 us of Python whatever it carries, so each step is one call
per entity (all robots in one Points2D, all radio links in one LineStrips2D), arrays go to Rerun
as prebuilt Arrow arrays, and in a hot loop the stream is wrapped in a `Batch`, which holds the
"step" rows back and sends them as columns every few steps (one `send_columns` per entity).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa
import rerun as rr
from rerun.components import ColorBatch, LineStrip2DBatch, Position2DBatch

STEP = "step"
ROUND = "round"

#: Steps a `Batch` holds back by default.
BATCH_STEPS = 10


# ------------------------------------------------------------------------------ arrow builders

_POS_TYPE = Position2DBatch._ARROW_DATATYPE
_STRIP_TYPE = LineStrip2DBatch._ARROW_DATATYPE
_COLOR_TYPE = ColorBatch._ARROW_DATATYPE


def arrow_positions(xy: np.ndarray) -> pa.Array:
    """(N, 2) floats -> a Position2D Arrow array (no per-point Python)."""
    flat = pa.array(np.ascontiguousarray(xy, dtype=np.float32).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, type=_POS_TYPE)


def arrow_strips(points: np.ndarray, lengths: np.ndarray) -> pa.Array:
    """Points (P, 2) cut into consecutive strips of `lengths` -> a LineStrip2D Arrow array."""
    offsets = np.zeros(len(lengths) + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    pts = pa.FixedSizeListArray.from_arrays(
        pa.array(np.ascontiguousarray(points, dtype=np.float32).reshape(-1)), type=_STRIP_TYPE.value_type
    )
    return pa.ListArray.from_arrays(pa.array(offsets), pts, type=_STRIP_TYPE)


def arrow_colors(rgba: np.ndarray) -> pa.Array:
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


def recording(rec: Stream) -> rr.RecordingStream:
    return rec.rec if isinstance(rec, Batch) else rec


def put(rec: Stream, path: str, archetype: type, times: Mapping[str, int], **fields: Any) -> None:
    """Log one row now, or queue it if `rec` is a Batch and the row is on "step" only."""
    if isinstance(rec, Batch) and set(times) == {STEP}:
        rec.put(path, archetype, times[STEP], fields)
        return
    stream = recording(rec)
    stream.reset_time()
    for timeline, t in times.items():
        stream.set_time(timeline, sequence=int(t))
    stream.log(path, archetype.from_fields(**fields))
