"""One robot process: `flowfl agent --id N`.

The robot talks only over Zenoh, and only with the world: it reads its `View` on its own `down`
key and answers with one `Command` on its own `up` key per step. Its radio packets reach other
robots only through the world's link filter. What it answers is `agent.robot.Robot`'s; the
lockstep loop is `agent.participant.run`, the same as the FL server's.

Exit codes (`flowfl.errors.ExitCode`): OK the run ended; BAD_INPUT it could not start (no
router, no world, bad id); ROUTER_LOST its Zenoh router was lost for `[clock] router_lost_s`;
WORLD_LOST its world went away before the run's end.
"""

from __future__ import annotations

import logging
from pathlib import Path

from agent import participant
from agent.participant import WORLD_GRACE_S, Ending
from agent.robot import Robot
from flowfl.config import Config
from flowfl.errors import ExitCode
from flowfl.wire import keys

log = logging.getLogger("flowfl.agent")


def fetch_config(bus, run: str | None, timeout_s: float = 30.0) -> Config:
    """Ask the world for the run's configuration (the only run, if `run` is None)."""
    import time
    import tomllib

    from flowfl.config import from_dict
    from flowfl.errors import TransportError

    keyexpr = keys.config(run) if run else keys.any_config()
    t_end = time.monotonic() + timeout_s
    replies = bus.query(keyexpr, 1.0)
    while not replies and time.monotonic() < t_end:
        log.info("waiting for a world to answer on %s", keyexpr)
        time.sleep(0.5)
        replies = bus.query(keyexpr, 1.0)
    if not replies:
        raise TransportError(
            f"no world answered on {keyexpr} within {timeout_s:.0f} s: "
            "start the run with `flowfl up` first (or check --run)"
        )
    if len(replies) > 1:
        runs = sorted(keys.run_of(k) for k, _ in replies)
        raise TransportError(f"several runs on this router ({', '.join(runs)}): choose one with --run")
    key, text = replies[0]
    return from_dict(tomllib.loads(text.decode()), f"config from {key}")


def main(rid: int, connect: str, run: str | None = None, out: Path | None = None,
         cfg: Config | None = None, credentials=None) -> int:
    """Run robot `rid` against the router at `connect` until the world says stop (`credentials`: robot rid's)."""
    from flowfl.errors import FlowflError, TransportError, WriteError
    from flowfl.wire import access
    from flowfl.wire.transport import RefusedError, ZenohBus

    if credentials is not None:
        if credentials.role != access.robot_role(rid):
            log.error("robot %d: the credentials given are those of %s, not of robot %d: use "
                      "RUN_DIR/credentials/%s.json", rid, credentials.role, rid, access.robot_role(rid))
            return ExitCode.BAD_INPUT
        if run is not None and run != credentials.run:
            log.error("robot %d: --run %s, but the credentials are of run %s", rid, run, credentials.run)
            return ExitCode.BAD_INPUT
        run = credentials.run

    stop = participant.stop_on_signals()
    try:
        with ZenohBus(connect=connect, credentials=credentials) as bus:
            if cfg is None:
                cfg = fetch_config(bus, run)
            if not 0 <= rid < cfg.run.robots:
                log.error("robot id %d is out of range: run %s has robots 0..%d", rid, cfg.run.name, cfg.run.robots - 1)
                return ExitCode.BAD_INPUT
            keyring = credentials.signing if credentials is not None else None
            if keyring is not None and keyring.robot != rid:
                log.error("robot %d: the signing key in the credentials is robot %s's: use "
                          "RUN_DIR/credentials/%s.json", rid, keyring.robot, access.robot_role(rid))
                return ExitCode.BAD_INPUT
            robot = Robot(rid, cfg, keyring)
            name = cfg.run.name
            end = participant.run(
                bus, participant.Keys.robot(name, rid), robot, stop, steps=cfg.run.steps,
                startup_timeout_s=cfg.clock.startup_timeout_s, router_lost_s=cfg.clock.router_lost_s,
                ready=lambda: log.info("robot %d up in run %s", rid, name), cpu=robot.stats.main_cpu_s)
            code = ExitCode.OK
            if end.ending is Ending.ROUTER_LOST:
                log.error("robot %d: the Zenoh router at %s has been unreachable for %.1f s at step %d: "
                          "stopping (exit %d)", rid, connect, cfg.clock.router_lost_s, end.step, ExitCode.ROUTER_LOST)
                code = ExitCode.ROUTER_LOST
            elif end.ending is Ending.LAST_STEP:
                log.info("the run ended at step %d (its last)", end.step)
            elif end.ending is Ending.WORLD_GONE:
                log.error("robot %d: the world is gone at step %d of %d without ending the run: "
                          "stopping (exit %d)", rid, end.step, cfg.run.steps, ExitCode.WORLD_LOST)
                code = ExitCode.WORLD_LOST
            elif end.ending is Ending.NEVER_CAME:
                log.error("robot %d: no world of run %s appeared within %.0f s: giving up", rid, name,
                          cfg.clock.startup_timeout_s + WORLD_GRACE_S)
                return ExitCode.BAD_INPUT
            elif end.ending is Ending.RUN_OVER:
                log.info("the world ended the run at step %d", end.step)
            summary = robot.summary()
            robot.close()
    except RefusedError as exc:
        if credentials is None:
            log.error("robot %d: the router at %s requires credentials: copy RUN_DIR/credentials/%s.json from "
                      "the run's host and pass --credentials FILE", rid, connect, access.robot_role(rid))
        else:
            log.error("robot %d: %s", rid, exc)
        return ExitCode.BAD_INPUT
    except TransportError as exc:
        log.error("robot %d: %s", rid, exc)
        return ExitCode.BAD_INPUT
    except FlowflError as exc:
        log.error("robot %d: %s", rid, exc)
        return ExitCode.BAD_INPUT
    if out is not None:
        from flowfl import rundir

        try:
            (out / rundir.AGENTS).mkdir(parents=True, exist_ok=True)
            rundir.write_agent(out / rundir.agent_json(rid), rundir.AgentSummary.of(summary))
            if robot.learning is not None:
                final_round, weights = robot.learning.final_model()
                try:
                    rundir.write_model(out / rundir.agent_model(rid), rundir.ModelFile(
                        weights, final_round, cfg.learning.hidden, cfg.learning.model))
                except WriteError:
                    raise
                except FlowflError as exc:  # NaN weights: no model file, the swarm's vote goes without it
                    log.error("robot %d: final model not written: %s", rid, exc)
        except WriteError as exc:  # a full disk: said, and the launcher counts the robot as failed
            log.error("robot %d: %s", rid, exc)
            return ExitCode.FAILED
        except OSError as exc:  # agents/ could not be made
            log.error("robot %d: cannot make %s: %s", rid, out / rundir.AGENTS, exc.strerror or exc)
            return ExitCode.FAILED
    log.info("robot %d done: %d views, %d samples, dropped %s", rid, summary["views"], summary["samples"],
             summary["dropped"] or "nothing")
    return code
