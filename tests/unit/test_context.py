"""A sample's context: its rows by hand, its alignment with the sample, its file and its wire form."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.recorder import Recorder
from flowfl.errors import MessageError, RunDirError
from flowfl.rundir.context import RECORD, ContextWriter, header, read_contexts, with_contexts
from flowfl.wire import codec
from flowfl.wire.context import (
    CONTEXT_DTYPE,
    CONTEXT_FEATURES,
    CONTEXT_STEPS,
    LIGHT,
    OTHERS,
    OWN_HEADING,
    OWN_XY,
    PROXIMITY,
    check_context,
    context_row,
)
from flowfl.wire.messages import Neighbour, Sample, Sensors


def sighting(observer: tuple[float, float, float], at: tuple[float, float], rid: int) -> Neighbour:
    """What an observer at pose `observer` sees of a robot at arena point `at`: its own frame."""
    x0, y0, th = observer
    dx, dy = at[0] - x0, at[1] - y0
    c, s = math.cos(th), math.sin(th)
    return Neighbour(rid, c * dx + s * dy, -s * dx + c * dy)


def test_a_row_by_hand_three_robots() -> None:
    # The sample's frame: the observer at (1, 2) facing +y. Now it stands at (1, 3) facing -x,
    # tracks robot 7 at (0, 3) and sees robot 8 at (1, 5) and robot 9 at (3, 3).
    origin, pose = (1.0, 2.0, math.pi / 2), (1.0, 3.0, math.pi)
    nbs = [sighting(pose, (0.0, 3.0), 7), sighting(pose, (1.0, 5.0), 8), sighting(pose, (3.0, 3.0), 9)]
    prox = tuple(k / 10 for k in range(8))
    row = context_row(origin, pose, 7, nbs, prox, (0.5, 0.0))  # light straight ahead of it (-x)
    # In the sample's frame x is arena +y and y is arena -x: arena (a, b) -> (b - 2, 1 - a).
    np.testing.assert_allclose(row[OWN_XY], (1.0, 0.0), atol=1e-12)
    np.testing.assert_allclose(row[OWN_HEADING], (0.0, 1.0), atol=1e-12)  # turned left a quarter
    # Robot 8 is sqrt(5) from robot 7, robot 9 is 3 away: 8 first.
    np.testing.assert_allclose(row[OTHERS], (3.0, 0.0, 1.0, 1.0, -2.0, 1.0) + (0.0,) * 6, atol=1e-12)
    np.testing.assert_allclose(row[PROXIMITY], prox)
    np.testing.assert_allclose(row[LIGHT], (0.0, 0.5), atol=1e-12)  # arena -x is the sample's +y


def test_a_row_keeps_the_nearest_four_and_ties_by_id() -> None:
    origin = pose = (0.0, 0.0, 0.0)
    nbs = [Neighbour(1, 0.0, 0.0)] + [Neighbour(10 + i, 1.0, 0.0) for i in range(3)] + \
        [Neighbour(2, 0.0, 1.0), Neighbour(3, 5.0, 5.0)]
    row = context_row(origin, pose, 1, nbs, (0.0,) * 8, (0.0, 0.0))
    slots = row[OTHERS].reshape(4, 3)
    np.testing.assert_allclose(slots[:, 2], 1.0)
    assert [tuple(p) for p in slots[:, :2]] == [(0.0, 1.0), (1.0, 0.0), (1.0, 0.0), (1.0, 0.0)]  # 2, then 10-12
    with pytest.raises(ValueError, match="not among"):
        context_row(origin, pose, 4, nbs, (0.0,) * 8, (0.0, 0.0))


def test_the_recorder_aligns_the_context_with_the_sample_step_by_step() -> None:
    """Three robots: the observer turns in place, robot 1 walks, robot 2 stands; every step's
    proximity ray 0 holds the step number, so a row shows which step it was sensed at."""
    rec = Recorder(0, length=40)
    out: list[Sample] = []
    poses = {}
    for step in range(5, 50):
        pose = (2.0, 2.0, 0.01 * step)
        poses[step] = pose
        b, c = (3.0 + 0.01 * step, 2.0), (2.0, 4.0)
        nbs = [sighting(pose, b, 1)] + ([sighting(pose, c, 2)] if step >= 8 else [])
        out += rec.observe(step, pose, nbs, Sensors(proximity=(step / 1000,) + (0.0,) * 7, light=(0.1, 0.0)))
    s1 = next(s for s in out if s.neighbour == 1)
    s2 = next(s for s in out if s.neighbour == 2)
    assert (s1.start, s2.start) == (5, 8)
    for s in (s1, s2):
        assert s.context is not None and s.context.dtype == CONTEXT_DTYPE
        assert s.context.shape == (CONTEXT_STEPS, CONTEXT_FEATURES)
        np.testing.assert_array_equal(s.context[:, PROXIMITY][:, 0],
                                      np.float32(np.arange(s.start, s.start + CONTEXT_STEPS) / 1000))
        for k in (0, 17, CONTEXT_STEPS - 1):  # each row is context_row of that step
            step = s.start + k
            pose = poses[step]
            nbs = [sighting(pose, (3.0 + 0.01 * step, 2.0), 1)] + ([sighting(pose, (2.0, 4.0), 2)] if step >= 8 else [])
            want = context_row(s.origin, pose, s.neighbour, nbs, (step / 1000,) + (0.0,) * 7, (0.1, 0.0))
            np.testing.assert_array_equal(s.context[k], want.astype(CONTEXT_DTYPE))
    # Robot 1's first three steps had nobody else: empty slots; from step 8 robot 2 is in slot 0.
    assert s1.context[:3, OTHERS.start + 2].tolist() == [0.0, 0.0, 0.0]
    assert s1.context[3:, OTHERS.start + 2].tolist() == [1.0] * (CONTEXT_STEPS - 3)
    # The observer's own heading turns 0.01 rad a step in the sample's frame.
    np.testing.assert_allclose(s1.context[:, OWN_HEADING][:, 1], np.sin(0.01 * np.arange(CONTEXT_STEPS)), atol=1e-6)


def test_no_sensors_or_a_short_track_means_no_context() -> None:
    rec = Recorder(0, length=40)
    out = []
    for step in range(40):
        out += rec.observe(step, (0.0, 0.0, 0.0), [Neighbour(1, 1.0, 0.0)])
    assert len(out) == 1 and out[0].context is None
    short = Recorder(0, length=CONTEXT_STEPS - 1)
    got = []
    for step in range(CONTEXT_STEPS):
        got += short.observe(step, (0.0, 0.0, 0.0), [Neighbour(1, 1.0, 0.0)], Sensors())
    assert got and all(s.context is None for s in got)


def _sample(observer: int, neighbour: int, start: int, seed: int) -> Sample:
    rng = np.random.default_rng(seed)
    ctx = rng.normal(size=(CONTEXT_STEPS, CONTEXT_FEATURES)).astype(CONTEXT_DTYPE)
    ctx[:, OTHERS.start + 2::3][:, :4] = rng.integers(0, 2, size=(CONTEXT_STEPS, 4))
    return Sample(observer, neighbour, start, rng.normal(size=(100, 2)), context=ctx)


def test_the_file_round_trips_and_joins_by_sample(tmp_path) -> None:
    samples = [_sample(o, n, s, i) for i, (o, n, s) in enumerate([(0, 1, 0), (1, 0, 0), (0, 1, 100), (2, 0, 7)])]
    bare = Sample(3, 1, 5, np.zeros((100, 2)))
    path = tmp_path / "context.bin"
    with ContextWriter(path) as w:
        for s in [*samples, bare]:
            w.write(s)
    assert w.written == 4
    got = read_contexts(path)
    assert set(got) == {(s.observer, s.neighbour, s.start) for s in samples}
    for s in samples:
        assert got[(s.observer, s.neighbour, s.start)].tobytes() == s.context.tobytes()
    back = with_contexts([Sample(s.observer, s.neighbour, s.start, s.xy) for s in [*samples, bare]], got)
    assert [b.context is not None for b in back] == [True] * 4 + [False]


def test_a_cut_record_is_left_out_and_bad_files_are_named(tmp_path) -> None:
    path = tmp_path / "context.bin"
    with ContextWriter(path) as w:
        w.write(_sample(0, 1, 0, 1))
        w.write(_sample(0, 2, 0, 2))
    data = path.read_bytes()
    path.write_bytes(data[:-10])
    with pytest.warns(UserWarning, match="cut short"):
        assert list(read_contexts(path)) == [(0, 1, 0)]
    path.write_bytes(b'{"format": "other"}\n')
    with pytest.raises(RunDirError, match="not a flowfl-context"):
        read_contexts(path)
    path.write_bytes(header().replace(b'"steps": 32', b'"steps": 16'))
    with pytest.raises(RunDirError, match="'steps'"):
        read_contexts(path)
    rec = np.zeros((), RECORD)
    rec["context"][0, 0] = np.nan
    path.write_bytes(header() + rec.tobytes())
    with pytest.raises(RunDirError, match="record 0: .*NaN"):
        read_contexts(path)
    path.write_bytes(header() + np.zeros((), RECORD).tobytes() * 2)
    with pytest.raises(RunDirError, match="repeats the sample"):
        read_contexts(path)


def test_the_wire_carries_a_context_and_refuses_a_bad_one() -> None:
    s = _sample(4, 5, 60, 3)
    back = codec.decode_sample(codec.encode_sample(s))
    assert back == s and back.context.tobytes() == s.context.tobytes()
    plain = codec.decode_sample(codec.encode_sample(Sample(4, 5, 60, s.xy)))
    assert plain.context is None
    for bad in (np.full((CONTEXT_STEPS, CONTEXT_FEATURES), np.inf, CONTEXT_DTYPE),
                np.zeros((CONTEXT_STEPS - 1, CONTEXT_FEATURES), CONTEXT_DTYPE)):
        enc = codec.encode_sample(Sample(4, 5, 60, s.xy, context=bad))
        with pytest.raises(MessageError, match="sample.context"):
            codec.decode_sample(enc)
    marked = s.context.copy()
    marked[0, OTHERS.start + 2] = 0.5
    assert "mark" in check_context(marked)
    with pytest.raises(MessageError, match="mark"):
        codec.decode_sample(codec.encode_sample(Sample(4, 5, 60, s.xy, context=marked)))



def test_the_block_computation_gives_the_rows_bit_for_bit() -> None:
    """`context_array` (all steps at once, what the recorder uses) against `context_values` row by
    row, on random crowds with ties in distance, steps with nobody else and turning observers."""
    from flowfl.wire.context import context_array, context_values, sensed

    rng = np.random.default_rng(7)
    for case in range(40):
        origin = tuple(rng.uniform(-3, 3, 3))
        rows, steps = [], []
        for _ in range(CONTEXT_STEPS):
            pose = tuple(rng.uniform(-3, 3, 3).tolist())
            n = int(rng.integers(0, 9)) if case % 4 else 0
            arena = {1: (0.5, 0.5)}
            for j in rng.choice(np.arange(2, 30), size=n, replace=False).tolist():
                arena[j] = ((0.5 + 0.25 * int(rng.integers(-2, 3)), 0.5) if case % 3 == 0
                            else tuple(rng.uniform(-3, 3, 2).tolist()))
            arena = dict(sorted(arena.items()))
            prox, light = tuple(rng.uniform(0, 1, 8).tolist()), tuple(rng.normal(size=2).tolist())
            rows.append(context_values(origin, pose, 1, arena, prox, light))
            steps.append(sensed(pose, arena, prox, light))
        got = context_array(origin, 1, steps)
        assert got.dtype == CONTEXT_DTYPE and got.tobytes() == np.array(rows, CONTEXT_DTYPE).tobytes(), case
    with pytest.raises(ValueError, match="not among"):
        context_array((0.0, 0.0, 0.0), 5, steps)
