"""The FL server process: `flowfl server` (mode fl; the launcher starts it before the world).

A lockstep participant like a robot, in the same loop (`agent.participant.run`): each step the
world sends it a `ServerView` (the uplink payloads due at that step) on its own key and waits for
its `ServerCommand` (the payloads for robots). The rounds are `flowfl.learning.fl_server.FLServer`'s.
At the end of the run (the world's stop view, the world's token gone, or SIGTERM) it writes
`server.json` (rounds, READY order, rejects) and `final_model.npz` (the newest aggregate) into
the run directory.
"""

from __future__ import annotations

import logging
from pathlib import Path

from agent import participant
from agent.participant import Ending
from flowfl import rundir
from flowfl.config import Config
from flowfl.errors import ExitCode, MessageError, TransportError, WriteError
from flowfl.learning.entry_checks import run_limits
from flowfl.learning.fl_server import FLServer
from flowfl.learning.scheduling import member_timeout
from flowfl.log import Drops
from flowfl.wire import codec
from flowfl.wire.messages import ServerCommand, ServerView

log = logging.getLogger("flowfl.server")


class ServerShell:
    """Maps the world's server views to commands (no I/O): the server's `agent.participant.Participant`."""

    #: Server views are taken one by one, in order: each carries the uplink payloads of its step.
    takes_newest = False

    def __init__(self, core: FLServer) -> None:
        self.core = core
        self.drops = Drops(log)
        self.last_step = -1
        self.last_answer: bytes | None = None
        self.views = 0

    def decode(self, payloads: list[bytes]) -> ServerView | None:
        """The one queued server view in `payloads`, or None if it is malformed (dropped, counted)."""
        (payload,) = payloads
        try:
            return codec.decode_server_view(payload)
        except MessageError as exc:
            self.drops.drop("malformed server view", str(exc))
            return None

    def handle(self, view: ServerView) -> bytes | None:
        """The encoded command answering `view` (the last one again if re-sent), or None if it is stale."""
        if view.step == self.last_step:
            return self.last_answer  # the world re-sent a view we answered: answer again
        if view.step < self.last_step:
            self.drops.drop("stale server view", f"step {view.step} < {self.last_step}")
            return None
        self.views += 1
        out = self.core.on_step(view.step, view.packets)
        self.last_step = view.step
        self.last_answer = codec.encode_server_command(ServerCommand(view.step, tuple(out), self.core.completed))
        return self.last_answer

    def after_answer(self) -> None:
        """Nothing: the server has no work off the lockstep path."""


#: What server.json's `ended` says for each way the loop ends (the server does not watch its router).
ENDED = {Ending.RUN_OVER: "run over", Ending.LAST_STEP: "run over", Ending.WORLD_GONE: "world gone",
         Ending.STOPPED: "stopped"}


def write_outputs(core: FLServer, out: Path, hidden: int, kind: str, extra: dict) -> None:
    """server.json and the final model (the newest aggregate) into the run directory."""
    out.mkdir(parents=True, exist_ok=True)
    rundir.write_server(out / rundir.SERVER_JSON, {**core.summary(), **extra})
    final_round, weights = core.final_model()
    rundir.write_model(out / rundir.FINAL_MODEL, rundir.ModelFile(weights, final_round, hidden, kind))
    log.info("final model: round %d -> %s", final_round, out / rundir.FINAL_MODEL)


def main(cfg: Config, out: Path, connect: str, credentials=None) -> int:
    """Serve the rounds of `cfg`'s run against the router at `connect` until the run ends."""
    from flowfl.learning import model
    from flowfl.learning.plugins import aggregation_rule
    from flowfl.wire.transport import ZenohBus

    stop = participant.stop_on_signals(log)
    lc = cfg.learning
    keyring = credentials.signing if credentials is not None else None
    if lc.sign_entries and (keyring is None or len(keyring.public) != cfg.run.robots):
        log.error("server: [learning] sign_entries is on, but its credentials hold no public keys of this "
                  "%d-robot run: use RUN_DIR/credentials/server.json", cfg.run.robots)
        return ExitCode.BAD_INPUT
    initial = model.initial_weights(lc.seed, lc.hidden, kind=lc.model)
    core = FLServer(cfg.run.robots, lc.q_f, initial, member_timeout(lc, cfg.run.robots), max_weight=lc.max_weight,
                    rule=aggregation_rule(lc.aggregate, lc), keyring=keyring if lc.sign_entries else None,
                    max_samples=run_limits(cfg, int(initial.size)).max_samples)
    if core.keyring is not None:
        log.info("signed updates: an update is accepted only with its robot's signature (%d public keys)",
                 len(core.keyring.public))
    shell = ServerShell(core)
    name = cfg.run.name
    try:
        with ZenohBus(connect=connect, lease_ms=cfg.zenoh.lease_ms, credentials=credentials) as bus:
            end = participant.run(
                bus, participant.Keys.server(name), shell, stop, steps=cfg.run.steps,
                startup_timeout_s=cfg.clock.startup_timeout_s,
                ready=lambda: log.info("FL server up in run %s: K = %d, quorum ceil(%g * K) = %d, latency %d steps",
                                       name, core.k, lc.q_f, core.quorum, lc.server_latency_steps))
            if end.ending is Ending.LAST_STEP:
                log.info("the run ended at step %d (its last)", end.step)
            elif end.ending is Ending.WORLD_GONE:
                log.warning("the world is gone at step %d of %d without ending the run: stopping",
                            end.step, cfg.run.steps)
            elif end.ending is Ending.NEVER_CAME:
                log.error("no world of run %s appeared: giving up", name)
                return ExitCode.BAD_INPUT
            elif end.ending is Ending.RUN_OVER:
                log.info("the world ended the run at step %d", end.step)
    except TransportError as exc:
        log.error("server: %s", exc)
        return ExitCode.BAD_INPUT
    try:
        write_outputs(core, out, lc.hidden, lc.model, {"ended": ENDED[end.ending], "views": shell.views,
                                                       "last_step": shell.last_step, "dropped": shell.drops.as_dict()})
    except WriteError as exc:  # a full disk: said; the launcher's run fails with it
        log.error("server: %s", exc)
        return ExitCode.FAILED
    st = core.stats()
    log.info("server done: %d rounds, %d rejected updates", st.completed, st.rejected)
    return ExitCode.OK
