"""What a robot process shows in the Rerun viewer: its barrier panel, its rounds, forecasts, faults.

Faults: a counter series per robot (`panels.log_robot_faults`): the updates and stigmergy entries
its replica refused (forged or absurd), the learners it dropped after the member timeout, and its
rejoins; logged at the first step and whenever one of them moves. Suspects
(`flowfl.learning.reputation`): when the robots this robot suspects change, a line in its events
and `robots/J/suspected_by/THIS` (1 or 0) under every robot J it starts or stops suspecting.

A thin shell over `flowfl.viewer.panels` and `flowfl.viewer.forecasts`: it owns the robot's recording stream and decides what to log;
the learning tier never sees Rerun.

Forecasts: the selected robots are the forecasters, robots 0..N-1 of `[viewer] forecasters`
(default 3; none without learning). Each logs the current model's forecast for one in
`[viewer] forecast_every` of the samples it completes (1: every sample, so that every tracked
neighbour has one), twice: in the arena, where the sample's `origin` (the robot's pose at the
sample's start) takes it, and in its own frame. In the arena a forecast stays until the next
one of the same neighbour replaces it or `FORECAST_TTL` steps have passed, so what is drawn is
the robot's current view of its neighbours.
"""

from __future__ import annotations

import logging

import numpy as np

from flowfl.config import Config
from flowfl.viewer import forecasts, panels, stream
from flowfl.viewer import serve as viewer
from flowfl.wire.messages import LEARNER, SAMPLE_LENGTH, RoundRecord, Sample

log = logging.getLogger("flowfl.viewer.robot")

#: Steps a forecast stays in the arena: one sample length, when the same neighbour, tracked all
#: along, completes its next sample.
FORECAST_TTL = SAMPLE_LENGTH


class RobotView:
    """One robot's stream on the run's shared recording."""

    def __init__(self, rid: int, cfg: Config) -> None:
        v = cfg.viewer
        self.rid = rid
        self.cfg = cfg
        self.url = v.grpc_url
        self.rec = viewer.open_recording(v.app_id, v.recording_id, v.grpc_url)
        self.out = stream.Batch(self.rec, 50)
        self._prev = None
        self._samples_seen = 0
        self._predictor = None
        self.forecasting = rid < v.forecasters and cfg.learning.mode != "none"
        self._in_arena: dict[int, int] = {}  # neighbour -> step of its forecast drawn in the arena
        self._faults: tuple[int, int, int] | None = None
        self._suspects: tuple[int, ...] = ()

    def on_step(self, step: int, learning, records: tuple[RoundRecord, ...], samples: list[Sample]) -> None:
        if learning is None:
            return
        stats = learning.stats()
        faults = (stats.rejected_updates, stats.dropped, getattr(learning, "rejoins", 0))
        if faults != self._faults:  # refused entries, dropped learners, rejoins: logged when one moves
            panels.log_robot_faults(self.out, self.rid, step, *faults)
            self._faults = faults
        if stats.suspects != self._suspects:  # reputation: the robots it suspects, when that changes
            panels.log_suspects(self.out, self.rid, step, stats.suspects, self._suspects)
            self._suspects = stats.suspects
        self._prev = panels.log_robot_step(self.out, self.rid, step, stats, self._prev)
        for r in records:
            panels.log_round(self.out, self.rid, r.round, r.val_loss, r.role == LEARNER, step=r.step_done)
        if not self.forecasting:
            return
        every = self.cfg.viewer.forecast_every
        for s in samples:
            self._samples_seen += 1
            if every == 1 or self._samples_seen % every == 1:
                self._forecast(step, s, learning.global_weights)
        # After the new forecasts: one replaced at this very step is not cleared at the same step.
        for nb in [nb for nb, t in self._in_arena.items() if step - t >= FORECAST_TTL]:
            forecasts.clear_arena_forecast(self.out, self.rid, nb, step)
            del self._in_arena[nb]

    def _forecast(self, step: int, s: Sample, weights: np.ndarray) -> None:
        """The current model's 48-step forecast from the first 32 steps of a finished sample."""
        from flowfl.learning import model

        if self._predictor is None:
            self._predictor = model.Predictor(self.cfg.learning.model, self.cfg.learning.hidden)
        xy = np.asarray(s.xy, dtype=np.float32)
        observed, truth = xy[: model.OBSERVED], xy[model.OBSERVED : model.OBSERVED + model.PREDICTED]
        width = model.input_width(self.cfg.learning.model)
        if width != 2 and s.context is None:
            return  # the context model forecasts from the sample's context: none, no forecast
        x = observed[None] if width == 2 else model.windows([s], width=width)[0]
        pred = self._predictor.predict(weights, x)[0]
        forecasts.log_prediction(self.out, self.rid, s.neighbour, step, observed, pred, truth)
        if s.origin is not None:
            forecasts.log_arena_forecast(self.out, self.rid, s.neighbour, step, s.origin, observed, pred, truth,
                                   since=xy[model.OBSERVED + model.PREDICTED :])
            self._in_arena[s.neighbour] = step

    def close(self) -> None:
        self.out.flush()
        viewer.close_recording(self.rec, self.url)
