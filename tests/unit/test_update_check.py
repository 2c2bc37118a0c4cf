"""One update check: a replica's entry check, FedAvg, the FL server and both boards' `refuses` agree."""

from __future__ import annotations

import numpy as np
import pytest

from flowfl.config import LearningSection
from flowfl.learning import entry_checks, update_check
from flowfl.learning.barrier import weights_key
from flowfl.learning.fedavg import aggregate
from flowfl.learning.fl_server import FLServer
from flowfl.learning.scheduling import Update
from flowfl.learning.server_board import ServerBoard
from flowfl.learning.stigmergy import Entry
from flowfl.learning.stigmergy_board import StigmergyBoard
from flowfl.wire import codec
from tests.unit.test_fl_server import ready, update

SIZE = 6
K = 4
MAX_WEIGHT = 50.0
MAX_SAMPLES = 30
LIMITS = entry_checks.Limits(K, SIZE, MAX_SAMPLES, 100, MAX_WEIGHT)


def _w(fill: float = 0.5, size: int = SIZE) -> np.ndarray:
    return np.full(size, fill, np.float32)


CASES = [
    (_w(), 12, None),
    (_w(size=SIZE + 1), 12, update_check.BAD_SHAPE),
    (_w(float("nan")), 12, update_check.NON_FINITE),
    (_w(float("-inf")), 12, update_check.NON_FINITE),
    (_w(MAX_WEIGHT * 2), 12, update_check.TOO_LARGE),
    (_w(MAX_WEIGHT), MAX_SAMPLES, None),
    (_w(), MAX_SAMPLES + 1, update_check.SAMPLE_RANGE),
    (_w(), -1, update_check.SAMPLE_RANGE),
]


def _entry(w: np.ndarray, n: int) -> str | None:
    return entry_checks.check_entry(weights_key(1, 2), Entry(codec.encode_update(n, 0.1, w), 1, 2), LIMITS)


def _server(w: np.ndarray, n: int) -> str | None:
    s = FLServer(K, 0.5, np.zeros(SIZE, np.float32), 50, max_weight=MAX_WEIGHT, max_samples=MAX_SAMPLES)
    s.on_step(0, [ready(0), ready(1)])
    s.on_step(1, [update(0, 1, n, w)])
    bad = [why.removeprefix("invalid update: ") for why in s.rejected if why.startswith("invalid update: ")]
    assert len(bad) <= 1
    return bad[0] if bad else None


def _aggregate(w: np.ndarray, n: int) -> str | None:
    return aggregate({2: (w, n)}, SIZE, MAX_WEIGHT, max_samples=MAX_SAMPLES).rejected.get(2)


def _stigmergy_board(w: np.ndarray, n: int) -> str | None:
    return StigmergyBoard(2, K, 0.5, SIZE, LIMITS).refuses(Update(w, n, 0.1))


def _server_board(w: np.ndarray, n: int) -> str | None:
    return ServerBoard(2, K, 0.5, SIZE, MAX_WEIGHT, max_samples=MAX_SAMPLES).refuses(Update(w, n, 0.1))


@pytest.mark.parametrize("w, n, reason", CASES)
@pytest.mark.parametrize("check", [_entry, _server, _aggregate, _stigmergy_board, _server_board])
def test_every_taker_of_updates_gives_the_same_reason(check, w, n, reason):
    assert check(w, n) == reason


def test_an_abstention_completes_a_round_but_is_never_averaged():
    # 0 samples: a stigmergy entry and a robot's own share may carry it; an aggregate and the server refuse it.
    assert _entry(_w(), 0) is None and _stigmergy_board(_w(), 0) is None and _server_board(_w(), 0) is None
    assert _aggregate(_w(), 0) == _server(_w(), 0) == update_check.SAMPLE_RANGE


def test_the_reasons_a_replica_counts_include_the_update_checks():
    assert set(update_check.UPDATE_REASONS) <= set(entry_checks.REASONS)
    assert update_check.DEFAULT_MAX_WEIGHT == LearningSection().max_weight == entry_checks.Limits(1, 1, 1, 1).max_weight
