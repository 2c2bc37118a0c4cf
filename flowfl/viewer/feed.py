"""The viewer feed: a process of its own that turns the world's frames into the Rerun recording.

The world publishes one small `Frame` per step on `flowfl/<run>/world/frame` (DROP congestion
control: a slow viewer never holds the world back) and does no Rerun work itself; this process
logs the arena, the swarm, the radio links, each robot's learning-tier state, killed robots
and the federated loss per round, through `flowfl.viewer.arena` and `flowfl.viewer.panels`. `flowfl up --viewer ...` starts it.
"""

from __future__ import annotations

import logging
import queue
import signal
import threading
from collections import defaultdict

from flowfl.config import Config
from flowfl.errors import ExitCode, MessageError, TransportError
from flowfl.learning.fedavg import federated_loss
from flowfl.log import Drops
from flowfl.viewer import arena, layout, panels, stream
from flowfl.viewer import serve as viewer
from flowfl.wire import codec, keys
from flowfl.wire.messages import LEARNER, Frame, RoundRecord

log = logging.getLogger("flowfl.viewer.feed")


class WorldFeed:
    """Logs frames into the run's recording (no I/O besides the stream it is given)."""

    def __init__(self, cfg: Config, rec) -> None:
        self.cfg = cfg
        self.k = cfg.run.robots
        self.out = stream.Batch(rec, stream.BATCH_STEPS)
        self.trails = arena.Trails(self.k)
        self._arena_logged = False
        self._losses: dict[int, list[tuple[float, int]]] = defaultdict(list)
        self._reported: dict[int, set[int]] = defaultdict(set)
        self._logged: set[int] = set()
        self.frames = 0

    def on_frame(self, f: Frame) -> None:
        self.frames += 1
        if f.geometry is not None:
            if not self._arena_logged:
                arena.log_arena(self.out, f.geometry, f.step)
                self._arena_logged = True
            else:
                arena.log_items(self.out, f.step, f.geometry)
        if len(f.poses) == self.k:
            states = {r: s for r, s in enumerate(f.states) if s}
            arena.log_world_step(self.out, f.step, f.poses, f.pairs, set(f.live), states or None, self.trails)
        for r in f.rounds:
            self._round(r, frozenset(f.live))

    def _round(self, r: RoundRecord, live: frozenset[int]) -> None:
        """Log a round's federated loss once every live robot has accounted for the round."""
        if r.role == LEARNER and r.val_loss == r.val_loss:
            self._losses[r.round].append((r.val_loss, r.n_samples))
        self._reported[r.round].add(r.robot)
        if r.round not in self._logged and live <= self._reported[r.round] and self._losses[r.round]:
            self._logged.add(r.round)
            panels.log_federated_loss(self.out, r.round, federated_loss(self._losses[r.round]), step=r.step_done)

    def flush(self) -> None:
        self.out.flush()


def main(cfg: Config, connect: str, arena_size: float, credentials=None) -> int:
    """Feed the world's frames of `cfg`'s run (an arena of side `arena_size` m) into its recording until the world is gone."""
    from flowfl.wire.transport import ZenohBus

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    v = cfg.viewer
    size = arena_size
    forecasters = min(v.forecasters, cfg.run.robots) if cfg.learning.mode != "none" else 0
    rec = viewer.open_recording(v.app_id, v.recording_id, v.grpc_url,
                                blueprint=layout.blueprint(size, cfg.run.robots, forecasters or None))
    feed = WorldFeed(cfg, rec)
    drops = Drops(log)
    frames: queue.Queue = queue.Queue(maxsize=10_000)
    world_seen = threading.Event()
    world_gone = threading.Event()

    def on_frame(_key: str, payload: bytes) -> None:
        try:
            frames.put_nowait(payload)
        except queue.Full:
            drops.drop("frame (viewer behind)")

    def on_world(_key: str, alive: bool) -> None:
        (world_seen if alive else world_gone).set()

    try:
        with ZenohBus(connect=connect, credentials=credentials) as bus:
            bus.subscribe(keys.world_frame(cfg.run.name), on_frame)
            bus.watch_alive(keys.world_alive(cfg.run.name), on_world)
            while not stop.is_set():
                try:
                    payload = frames.get(timeout=0.5)
                except queue.Empty:
                    if world_seen.is_set() and world_gone.is_set():
                        break
                    continue
                try:
                    feed.on_frame(codec.decode_frame(payload))
                except MessageError as exc:
                    drops.drop("malformed frame", str(exc))
    except TransportError as exc:
        log.error("%s", exc)
        return ExitCode.BAD_INPUT
    feed.flush()
    viewer.close_recording(rec, v.grpc_url)
    log.info("viewer feed done: %d frames, dropped %s", feed.frames, drops.as_dict() or "nothing")
    return ExitCode.OK
