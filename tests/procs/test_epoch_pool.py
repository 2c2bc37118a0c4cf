"""A replay's epoch workers (`flowfl.experiments.epochs`): real forked processes that train as the
replay's own process does, bit for bit, and a worker that dies is a loud error, never a silently
empty update."""

from __future__ import annotations

import os
import signal
from concurrent.futures.process import BrokenProcessPool

import numpy as np
import pytest

from flowfl.config import from_dict
from flowfl.experiments.epochs import EpochPool, PoolJob
from flowfl.learning.training import initial_weights, make_train
from flowfl.wire.messages import Sample


def _samples(n: int, seed: int) -> list[Sample]:
    rng = np.random.default_rng(seed)
    return [Sample(3, j, 10 * j, np.cumsum(rng.normal(0, 0.05, (100, 2)), axis=0)) for j in range(n)]


CFG = from_dict({"run": {"robots": 6, "steps": 100_000}, "learning": {"mode": "flowfl", "model": "delta"}})


def test_pooled_epochs_equal_the_epochs_of_this_process():
    base = initial_weights(CFG)
    here = make_train(3, CFG)(base, _samples(12, 1), 4)
    with EpochPool(CFG, 2) as pool:
        jobs = [PoolJob(lambda rid=rid: pool.train(rid)(base, _samples(12, 1), 4)) for rid in (3, 2, 3)]
        got = [j.result() for j in jobs]
    assert got[0][0].tobytes() == here[0].tobytes() and got[0][1] == here[1]
    assert got[2][0].tobytes() == here[0].tobytes()  # the same worker's second epoch of robot 3
    assert got[1][0].tobytes() != here[0].tobytes()  # robot 2's stream is its own


def test_a_dead_worker_is_an_error_and_marks_the_pool_lost():
    base = initial_weights(CFG)
    with EpochPool(CFG, 1) as pool:
        PoolJob(lambda: pool.train(0)(base, _samples(4, 2), 1)).result()  # the worker is up
        (pid,) = list(pool._pool._processes)
        job = PoolJob(lambda: pool.train(0)(base, _samples(400, 3), 2))
        os.kill(pid, signal.SIGKILL)
        with pytest.raises(BrokenProcessPool):
            job.result()
        assert pool.lost and "worker died" in pool.lost
