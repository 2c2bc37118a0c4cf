"""readings.bin, the oracle context and the ablation rows of the information ablation."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from flowfl.analysis import information
from flowfl.config import from_dict
from flowfl.errors import RunDirError
from flowfl.rundir.readings import ReadingsWriter, read_readings
from flowfl.wire.context import (
    CONTEXT_DTYPE,
    CONTEXT_FEATURES,
    CONTEXT_STEPS,
    LIGHT,
    OTHERS,
    PROXIMITY,
)
from flowfl.wire.messages import Sample


def test_readings_round_trip_and_refuse_bad_files(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    prox = rng.uniform(0, 1, size=(5, 3, 8))
    light = rng.normal(size=(5, 3, 2))
    path = tmp_path / "readings.bin"
    with ReadingsWriter(path, 3) as w:
        for t in range(5):
            w.write(10 + t, prox[t], light[t])
    steps, r = read_readings(path)
    assert steps.tolist() == [10, 11, 12, 13, 14] and r.shape == (5, 3, 10)
    np.testing.assert_array_equal(r[..., :8], prox.astype(np.float32))
    np.testing.assert_array_equal(r[..., 8:], light.astype(np.float32))
    data = path.read_bytes()
    path.write_bytes(data[:-7])  # the world killed mid-write: the cut record is left out
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert len(read_readings(path)[0]) == 4
    assert "cut short" in str(caught[0].message)
    path.write_bytes(b'{"format": "flowfl-context"}\n')
    with pytest.raises(RunDirError, match="not a flowfl-readings file"):
        read_readings(path)
    head, body = data.split(b"\n", 1)
    path.write_bytes(head.replace(b'"robots": 3', b'"robots": 0') + b"\n" + body)
    with pytest.raises(RunDirError, match="'robots'"):
        read_readings(path)
    bad = bytearray(data)
    rec = 8 + 3 * 10 * 4
    bad[len(head) + 1 + 2 * rec + 8:len(head) + 1 + 2 * rec + 12] = np.float32(np.nan).tobytes()
    path.write_bytes(bytes(bad))
    with pytest.raises(RunDirError, match="record 2 .step 12. holds NaN"):
        read_readings(path)


def _arena_cfg():
    """An avoidance arena 2 m wide, no boxes or cylinders, three robots."""
    return from_dict({"run": {"behavior": "avoidance", "robots": 3, "steps": 40, "seed": 1},
                      "arena": {"size": 2.0, "boxes": 0, "cylinders": 0,
                                "placement": [[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.5, 0.3, 0.0]]}})


def test_the_oracle_puts_the_tracked_robots_truth_in_the_samples_frame() -> None:
    """Observer 0 at the origin facing +y (the sample's frame); it tracks robot 1 at (0.5, 0) facing
    +x, which a wall 0.4 m ahead and robot 2 0.3 m to its left surround. By hand: in the frame
    (x along +y of the arena, y along -x) robot 1 is at (0, -0.5) heading -90 degrees, robot 2 at
    (0.3, -0.5) and the observer at (0, 0)."""
    cfg = _arena_cfg()
    t = CONTEXT_STEPS + 1
    poses = np.zeros((t, 3, 3))
    poses[:, 0] = (0.0, 0.0, math.pi / 2)
    poses[:, 1] = (0.5, 0.0, 0.0)
    poses[:, 2] = (0.5, 0.3, 0.0)
    poses[:, 1, 0] += 0.001 * np.arange(t)  # robot 1 creeps towards the wall
    readings = np.zeros((t, 3, 10), np.float32)
    readings[:, 1, 8:] = (0.2, 0.1)  # robot 1's light vector, in its own frame
    rays = information.rays(cfg, poses, 0.5)
    assert rays[0, 1, 0] == pytest.approx(1.0 - (1.0 - 0.5 - 0.07) / 0.5, abs=1e-6)  # the wall 0.43 m ahead
    assert rays[0, 1, 2] == pytest.approx(1.0 - 0.16 / 0.5, abs=1e-6)  # robot 2, 0.16 m to its left
    assert rays[0, 1, 4] == pytest.approx(1.0 - 0.36 / 0.5, abs=1e-6)  # the observer, 0.36 m behind
    assert rays[0, 1, 6] == 0.0  # nothing within 0.5 m on its right
    s = Sample(0, 1, 1, np.zeros((100, 2)))
    ctx = information.contexts([s], np.arange(t), poses, readings, rays, sense_range=2.0)[0]
    assert ctx.dtype == CONTEXT_DTYPE and ctx.shape == (CONTEXT_STEPS, CONTEXT_FEATURES)
    k = 3  # observed step 3 is world step 4
    np.testing.assert_allclose(ctx[k, 0:2], (0.0, -(0.5 + 0.004)), atol=1e-6)
    np.testing.assert_allclose(ctx[k, 2:4], (0.0, -1.0), atol=1e-6)  # heading -90 degrees
    slots = ctx[k, OTHERS].reshape(4, 3)
    # nearest to robot 1 first: robot 2 (0.3 m) then the observer (0.504 m); then empty slots
    np.testing.assert_allclose(slots[0], (0.3, -(0.5 + 0.0), 1.0), atol=1e-6)
    np.testing.assert_allclose(slots[1], (0.0, 0.0, 1.0), atol=1e-6)
    np.testing.assert_array_equal(slots[2:], 0.0)
    np.testing.assert_array_equal(ctx[k, PROXIMITY], rays[4, 1])
    np.testing.assert_allclose(ctx[k, LIGHT], (0.1, -0.2), atol=1e-6)  # (0.2, 0.1) turned by -90 degrees
    far = information.contexts([s], np.arange(t), poses, readings, rays, sense_range=0.4)[0]
    assert far[k, OTHERS].reshape(4, 3)[1, 2] == 0.0  # the observer is out of sensing range


def test_ablation_rows_zero_what_they_leave_out() -> None:
    rng = np.random.default_rng(1)
    ctx = rng.normal(size=(CONTEXT_STEPS, CONTEXT_FEATURES)).astype(CONTEXT_DTYPE)
    s = Sample(0, 1, 5, rng.normal(size=(100, 2)), context=ctx)
    (a,) = information.ablate(None, None, [s], "track")
    (b,) = information.ablate(None, None, [s], "neighbours")
    (c,) = information.ablate(None, None, [s], "sensors")
    assert not a.context.any()
    np.testing.assert_array_equal(b.context[:, OTHERS], ctx[:, OTHERS])
    assert not np.delete(b.context, np.r_[OTHERS], axis=1).any()
    assert c.context is ctx
    with pytest.raises(ValueError, match="ablation row"):
        information.ablate(None, None, [s], "everything")
    with pytest.raises(ValueError, match="record_context"):
        information.ablate(None, None, [Sample(0, 1, 5, s.xy)], "track")
