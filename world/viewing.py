"""What the world process shows in the Rerun viewer: the arena, the swarm, the radio links,
each robot's learning-tier state (from its commands), killed robots, and the federated loss.

A thin shell over `flowfl.viz`; the world loop calls it once per step.
"""

from __future__ import annotations

import logging
from collections import defaultdict

import numpy as np

from flowfl import viewer, viz
from flowfl.config import Config
from flowfl.fedavg import federated_loss
from flowfl.messages import LEARNER, RoundRecord

log = logging.getLogger("flowfl.world.viewing")

#: Steps between two updates of the moving items (lights, food).
ITEMS_EVERY = 10


class WorldView:
    """The world's stream on the run's shared recording."""

    def __init__(self, cfg: Config, geometry: dict) -> None:
        v = cfg.viewer
        self.cfg = cfg
        self.k = cfg.run.robots
        self.url = v.grpc_url
        self.rec = viewer.open_recording(v.app_id, v.recording_id, v.grpc_url,
                                         blueprint=viz.blueprint(geometry.get("size"), self.k))
        self.out = viz.Batch(self.rec, viz.BATCH_STEPS)
        self.trails = viz.Trails(self.k)
        self.moving = cfg.run.behavior != "avoidance"
        viz.log_arena(self.out, geometry)
        self._losses: dict[int, list[tuple[float, int]]] = defaultdict(list)
        self._reported: dict[int, set[int]] = defaultdict(set)
        self._logged: set[int] = set()

    def on_step(self, step: int, poses: np.ndarray, pairs: np.ndarray, live: set[int],
                states: dict[int, str], sim) -> None:
        if step % self.cfg.viewer.world_every == 0:
            viz.log_world_step(self.out, step, poses, pairs, live, states or None, self.trails)
        if self.moving and step % ITEMS_EVERY == 0:
            viz.log_items(self.out, step, sim.geometry())

    def on_round_record(self, r: RoundRecord, live: set[int]) -> None:
        """Log a round's federated loss once every live robot has accounted for the round."""
        if r.role == LEARNER and r.val_loss == r.val_loss:
            self._losses[r.round].append((r.val_loss, r.n_samples))
        self._reported[r.round].add(r.robot)
        if r.round not in self._logged and live <= self._reported[r.round] and self._losses[r.round]:
            self._logged.add(r.round)
            viz.log_federated_loss(self.out, r.round, federated_loss(self._losses[r.round]), step=r.step_done)

    def close(self) -> None:
        self.out.flush()
        viewer.close_recording(self.rec, self.url)
