"""What a forecasting robot draws in the arena (flowfl/viewer/robot.py): which samples it forecasts,
where (the sample's origin), and when a forecast leaves the arena.

Rerun is not involved: the stream is a disabled one and the drawing modules' log calls are recorded.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pytest
import rerun as rr

from flowfl.config import Config
from flowfl.learning import model
from flowfl.learning.scheduling import LearningStats
from flowfl.viewer import robot as viewing
from flowfl.wire.messages import Sample


@dataclass
class FakeLearning:
    global_weights: np.ndarray

    def stats(self) -> LearningStats:
        return LearningStats(state="IDLE", round=1, completed=0, samples=0, quota=5, quorum=2, ready_seen=0,
                             rejected_updates=0, bytes_sent=0, bytes_received=0)


@pytest.fixture
def calls(monkeypatch):
    seen: list[tuple] = []
    monkeypatch.setattr(viewing.viewer, "open_recording", lambda *a, **k: rr.RecordingStream("t", default_enabled=False))
    monkeypatch.setattr(viewing.forecasts, "log_arena_forecast",
                        lambda _rec, robot, nb, step, origin, *paths, since: seen.append(
                            ("arena", robot, nb, step, origin, len(since))))
    monkeypatch.setattr(viewing.forecasts, "clear_arena_forecast",
                        lambda _rec, robot, nb, step: seen.append(("clear", robot, nb, step)))
    monkeypatch.setattr(viewing.forecasts, "log_prediction",
                        lambda _rec, robot, nb, step, *paths: seen.append(("frame", robot, nb, step)))
    return seen


def view(rid: int = 0, forecast_every: int = 1) -> viewing.RobotView:
    cfg = Config()
    cfg = cfg.replace("learning", mode="flowfl").replace("viewer", mode="save", forecasters=2,
                                                         forecast_every=forecast_every)
    return viewing.RobotView(rid, cfg)


def sample(nb: int, end: int, origin=(0.5, 0.0, 1.0)) -> Sample:
    xy = np.cumsum(np.full((100, 2), 0.01), axis=0)
    return Sample(0, nb, end - 99, xy, origin=origin)


def run(v: viewing.RobotView, steps: int, samples: dict[int, list[Sample]]) -> None:
    learning = FakeLearning(model.initial_weights(0))
    for step in range(steps):
        v.on_step(step, learning, (), samples.get(step, []))


def test_every_sample_is_forecast_with_forecast_every_1_and_drawn_at_its_origin(calls) -> None:
    s = sample(3, 120)
    run(view(forecast_every=1), 130, {120: [s, sample(4, 120, origin=None)]})
    # Both in the robot's frame; only the one that knows its origin in the arena, at that origin.
    assert [c for c in calls if c[0] == "frame"] == [("frame", 0, 3, 120), ("frame", 0, 4, 120)]
    # The 20 steps after the window lead the forecast to where the neighbour is now.
    assert [c for c in calls if c[0] == "arena"] == [("arena", 0, 3, 120, s.origin, 20)]


def test_one_in_forecast_every_samples(calls) -> None:
    run(view(forecast_every=3), 10, {1: [sample(1, 1), sample(2, 1)], 2: [sample(1, 2), sample(2, 2)]})
    assert [c[2:4] for c in calls if c[0] == "frame"] == [(1, 1), (2, 2)]  # samples 1 and 4 of 4


def test_a_forecast_leaves_the_arena_after_one_sample_length_unless_replaced(calls) -> None:
    ttl = viewing.FORECAST_TTL
    run(view(), 10 + 2 * ttl + 5, {10: [sample(1, 10), sample(2, 10)], 10 + ttl: [sample(1, 10 + ttl)]})
    arena = [c for c in calls if c[0] in ("arena", "clear")]
    o = (0.5, 0.0, 1.0)
    assert arena == [("arena", 0, 1, 10, o, 20), ("arena", 0, 2, 10, o, 20),
                     ("arena", 0, 1, 10 + ttl, o, 20),  # replaced at the step it would expire
                     ("clear", 0, 2, 10 + ttl),
                     ("clear", 0, 1, 10 + 2 * ttl)]


def test_robots_past_the_forecasters_draw_nothing(calls) -> None:
    run(view(rid=2), 5, {1: [sample(1, 1)]})
    assert calls == []


@dataclass
class CountingLearning:
    global_weights: np.ndarray
    refused: int = 0
    dropped: int = 0
    rejoins: int = 0

    def stats(self) -> LearningStats:
        return LearningStats(state="IDLE", round=1, completed=0, samples=0, quota=5, quorum=2, ready_seen=0,
                             rejected_updates=self.refused, bytes_sent=0, bytes_received=0, dropped=self.dropped)


def test_fault_counters_are_logged_at_the_first_step_and_when_one_moves(calls, monkeypatch):
    logged: list[tuple] = []
    monkeypatch.setattr(viewing.panels, "log_robot_faults", lambda _rec, robot, step, *c: logged.append((robot, step, *c)))
    v = view(rid=5)
    learning = CountingLearning(model.initial_weights(0))
    for step in range(6):
        if step == 2:
            learning.refused = 3
        if step == 4:
            learning.dropped, learning.rejoins = 1, 1
        v.on_step(step, learning, (), [])
    assert logged == [(5, 0, 0, 0, 0), (5, 2, 3, 0, 0), (5, 4, 3, 1, 1)]


@dataclass
class SuspectingLearning(CountingLearning):
    suspects: tuple = ()

    def stats(self) -> LearningStats:
        return dataclasses.replace(super().stats(), suspects=self.suspects)


def test_suspects_are_logged_when_they_change(calls, monkeypatch):
    logged: list[tuple] = []
    monkeypatch.setattr(viewing.panels, "log_suspects",
                        lambda _rec, robot, step, now, before: logged.append((robot, step, now, before)))
    v = view(rid=1)
    learning = SuspectingLearning(model.initial_weights(0))
    for step in range(6):
        if step == 2:
            learning.suspects = (4,)
        if step == 4:
            learning.suspects = (3, 4)
        v.on_step(step, learning, (), [])
    assert logged == [(1, 2, (4,), ()), (1, 4, (3, 4), (4,))]


def test_log_suspects_marks_each_robot_it_starts_or_stops_suspecting(monkeypatch):
    put: list[tuple] = []
    monkeypatch.setattr(viewing.panels, "put", lambda _rec, entity, kind, times, **kw: put.append((entity, kw)))
    viewing.panels.log_suspects(None, 1, 7, (3, 4), (4, 5))
    marks = {e: float(kw["scalars"][0]) for e, kw in put if "suspected_by" in e}
    assert marks == {"robots/3/suspected_by/1": 1.0, "robots/5/suspected_by/1": 0.0}
    text = [kw["text"][0] for e, kw in put if e == "robots/1/events"]
    assert text == ["robot 1 suspects 3, 4"]


def test_a_context_model_forecasts_from_the_samples_context(calls, monkeypatch) -> None:
    """The context model's forecast is made from the sample's track and context (28 columns), and
    it is the Predictor's; a sample without a context is not forecast."""
    from flowfl.wire.context import CONTEXT_DTYPE, CONTEXT_FEATURES, CONTEXT_STEPS

    predicted = []
    monkeypatch.setattr(viewing.forecasts, "log_prediction",
                        lambda _rec, robot, nb, step, observed, pred, truth: predicted.append(pred))
    cfg = Config().replace("learning", mode="flowfl", model="context").replace(
        "viewer", mode="save", forecasters=1, forecast_every=1).replace("run", record_context=True)
    v = viewing.RobotView(0, cfg)
    s = dataclasses.replace(sample(3, 120), context=np.zeros((CONTEXT_STEPS, CONTEXT_FEATURES), CONTEXT_DTYPE))
    w = model.initial_weights(0, kind="context")
    learning = FakeLearning(w)
    v.on_step(120, learning, (), [s, dataclasses.replace(sample(4, 120), context=None)])
    assert len(predicted) == 1
    x, _ = model.windows([s], width=model.input_width("context"))
    np.testing.assert_array_equal(predicted[0], model.Predictor("context").predict(w, x)[0])
