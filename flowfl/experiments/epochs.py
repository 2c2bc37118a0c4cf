"""A replay's local epochs in worker processes, so that the learners of a step train at once.

In lockstep a learner starts its local epoch when it sees the quorum and shares the result
`epoch_steps` later (`flowfl.learning.scheduling`); a replay with `InlineJob` trains at once, one
learner after another, in the replay's only process. `EpochPool` hands each epoch to one of N
forked workers instead and the scheduler reads the result when it is due, while the replay goes
on stepping the other tiers and the flood. An epoch is a pure function of (robot, base weights,
samples, epoch seed) (`flowfl.learning.training`: the same inputs give the same bits in any
process), so the replay's rounds and final model are the same bytes as with `InlineJob`.

Workers are forked when the pool is made, before the replay trains anything (torch's thread
pools are not started yet); each builds its robots' `LocalEpoch`s as it needs them, one thread
each. A worker that dies breaks the pool: the scheduler would share an empty update for the lost
epoch, so the pool remembers it (`lost`) and the replay stops with that error instead of
writing a result that is not the recording's.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

import numpy as np

from flowfl.config import Config

_cfg: Config | None = None
_epochs: dict[int, Callable] = {}


def _init(cfg: Config) -> None:
    global _cfg
    _cfg = cfg
    _epochs.clear()
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def _epoch(rid: int, base: np.ndarray, samples: list, seed: int) -> tuple[np.ndarray, float]:
    from flowfl.learning.training import make_train

    assert _cfg is not None, "epoch worker without its config"
    train = _epochs.get(rid)
    if train is None:
        train = _epochs[rid] = make_train(rid, _cfg)
    return train(base, samples, seed)


class _Pending:
    """An epoch handed to a worker; `PoolJob` waits for it."""

    def __init__(self, future: Future, pool: EpochPool) -> None:
        self.future = future
        self.pool = pool


class PoolJob:
    """The scheduler's `Submit` for pooled epochs: `fn` (a robot's pooled `Train` call) returns at
    once; `result()` waits for the worker's answer (or raises its error)."""

    def __init__(self, fn: Callable) -> None:
        self._pending: _Pending = fn()

    def done(self) -> bool:
        return self._pending.future.done()

    def result(self) -> tuple[np.ndarray, float]:
        try:
            return self._pending.future.result()
        except BrokenProcessPool as exc:
            self._pending.pool.lost = f"an epoch worker died ({exc})"
            raise


class EpochPool:
    """N forked workers that run local epochs; `train(rid)` is robot rid's `Train` for `PoolJob`."""

    def __init__(self, cfg: Config, workers: int) -> None:
        if workers < 1:
            raise ValueError(f"an epoch pool needs at least one worker, got {workers}")
        self.workers = workers
        self.lost: str | None = None
        """Why an epoch was lost (a worker died), once one was: the replay must stop."""
        self._pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("fork"), initializer=_init,
                                         initargs=(cfg,))

    def train(self, rid: int) -> Callable:
        def pooled(base: np.ndarray, samples: list, seed: int) -> _Pending:
            return _Pending(self._pool.submit(_epoch, rid, np.asarray(base, np.float32), list(samples), int(seed)),
                            self)

        return pooled

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> EpochPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
