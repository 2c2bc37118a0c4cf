"""What a robot process shows in the Rerun viewer: its barrier panel, its rounds, forecasts.

A thin shell over `flowfl.viz`: it owns the robot's recording stream and decides what to log;
the learning tier never sees Rerun.
"""

from __future__ import annotations

import logging

import numpy as np

from flowfl.config import Config
from flowfl.viewer import serve as viewer
from flowfl.viewer import viz
from flowfl.wire.messages import LEARNER, RoundRecord, Sample

log = logging.getLogger("flowfl.agent.viewing")


class RobotView:
    """One robot's stream on the run's shared recording."""

    def __init__(self, rid: int, cfg: Config) -> None:
        v = cfg.viewer
        self.rid = rid
        self.cfg = cfg
        self.url = v.grpc_url
        self.rec = viewer.open_recording(v.app_id, v.recording_id, v.grpc_url)
        self.out = viz.Batch(self.rec, 50)
        self._prev = None
        self._samples_seen = 0
        self._predictor = None
        self.forecasting = rid < v.forecasters and cfg.learning.mode != "none"

    def on_step(self, step: int, learning, records: tuple[RoundRecord, ...], samples: list[Sample]) -> None:
        if learning is None:
            return
        self._prev = viz.log_robot_step(self.out, self.rid, step, learning.stats(), self._prev)
        for r in records:
            viz.log_round(self.out, self.rid, r.round, r.val_loss, r.role == LEARNER, step=r.step_done)
        if self.forecasting and samples:
            for s in samples:
                self._samples_seen += 1
                if self._samples_seen % self.cfg.viewer.forecast_every == 1:
                    self._forecast(step, s, learning.global_weights)

    def _forecast(self, step: int, s: Sample, weights: np.ndarray) -> None:
        """The current model's 48-step forecast from the first 32 steps of a finished sample."""
        from flowfl.core import model

        if self._predictor is None:
            self._predictor = model.Predictor(self.cfg.learning.model, self.cfg.learning.hidden)
        xy = np.asarray(s.xy, dtype=np.float32)
        pred = self._predictor.predict(weights, xy[None, : model.OBSERVED])[0]
        viz.log_prediction(self.out, self.rid, s.neighbour, step, xy[: model.OBSERVED], pred,
                           xy[model.OBSERVED : model.OBSERVED + model.PREDICTED])

    def close(self) -> None:
        self.out.flush()
        viewer.close_recording(self.rec, self.url)
