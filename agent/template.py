"""The robot template: a process that imports the heavy modules once, then forks robots.

60 robot processes that each import torch from scratch cost ~13 GB and over two minutes here;
children forked from a process that already imported it share those pages
(`docs/platform.md`, "torch: robots forked from a template"). The
template opens no Zenoh session (children forked from a process with an open session never
showed up); each child opens its own after the fork, and is its own OS process and session.

Protocol on stdin/stdout, one line each (the launcher speaks it):
    -> spawn ID           fork robot ID
    <- pid ID PID         robot ID runs as PID
    <- exit ID CODE       robot ID exited (CODE < 0: killed by signal -CODE)
    stdin closed          wait for the children, then exit
"""

from __future__ import annotations

import importlib
import os
import select
import signal
import sys
import time
from pathlib import Path

from flowfl.errors import ExitCode

#: Imported before any fork so that every robot shares them.
PRELOAD = ("numpy", "msgpack", "zenoh", "pymunk",
           "rerun", "rerun.blueprint", "flowfl.viewer.viz", "flowfl.viewer.serve", "agent.tiers", "flowfl.learning.scheduling", "flowfl.learning.stigmergy_board",
           "agent.main", "agent.robot", "agent.controllers", "flowfl.viewer.robot", "agent.recorder")


#: Imported before any fork too when the run learns (torch: seconds, and hundreds of MB a robot);
#: a robot that does not learn never imports torch, so a run without learning starts without it.
#: (torch.optim, and the torch._dynamo its first step imports, are not needed: the local epoch
#: makes RMSprop's step itself, `flowfl.learning.model._rmsprop_step`.)
LEARNING_PRELOAD = ("torch", "torch.nn", "flowfl.learning.model")


def learns(run_toml: Path) -> bool:
    """Whether the run at `run_toml` learns (True if it cannot be read: the children say why)."""
    from flowfl import config

    try:
        return config.load(run_toml).learning.mode != "none"
    except Exception:
        return True


def preload(modules=PRELOAD) -> None:
    for name in modules:
        try:
            importlib.import_module(name)
        except ImportError:  # a module of a later feature, not installed: the child imports what it needs
            pass


def warm_up(run_toml: Path) -> None:
    """Run one local epoch and one evaluation of the run's model kind, so that the children share the result.

    torch initialises much lazily on the first forward, backward and optimiser step (its
    dispatcher tables, autograd's engine, kernel caches, the allocator's first blocks); done
    here once, those pages are shared copy-on-write by every robot instead of being made again
    in each of them. The epoch's model and data are thrown away: nothing of it reaches a robot's
    learning (a robot builds its own trainer, seeds its own streams).
    """
    from flowfl import config

    try:
        cfg = config.load(run_toml)
    except Exception:  # the children load it again and say what is wrong
        return
    if cfg.learning.mode == "none":
        return
    import numpy as np

    from flowfl.learning import model, training

    recipe = training.Recipe.of(cfg.learning)
    epoch = training.LocalEpoch(recipe, seed=0)
    rng = np.random.default_rng(0)
    n = 2 * recipe.batch_size
    x = rng.normal(size=(n, model.OBSERVED, model.input_width(recipe.kind))).astype(np.float32)
    y = rng.normal(size=(n, model.PREDICTED, 2)).astype(np.float32)
    epoch.run_windows(recipe.initial_weights(0), x, y, x[:4], y[:4], 0)


def freeze_heap() -> None:
    """Move every object made so far out of the garbage collector's reach (`gc.freeze`).

    A collection in a child would otherwise walk (and so write to) the template's objects and
    un-share their pages; frozen, they stay shared for the child's whole life.
    """
    import gc

    gc.collect()
    gc.freeze()


def _child(rid: int, connect: str, run_toml: Path, out: Path, log_dir: Path, creds_dir: Path | None) -> int:
    os.setsid()
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGCHLD):
        signal.signal(sig, signal.SIG_DFL)
    log_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(log_dir / f"robot-{rid}.log", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    devnull = os.open(os.devnull, os.O_RDONLY)
    os.dup2(devnull, 0)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    from agent.main import main
    from flowfl import config, log

    log.setup(f"robot-{rid}", log.log.getEffectiveLevel())  # the template's level: `flowfl --log-level`
    log.log.debug("robot %d: forked from the template (pid %d)", rid, os.getpid())
    creds = None
    if creds_dir is not None:  # robot N's own session uses robot N's credentials
        from flowfl.wire.access import load_credentials, robot_role

        creds = load_credentials(creds_dir / f"{robot_role(rid)}.json")
    return main(rid, connect, out=out, cfg=config.load(run_toml), credentials=creds)


def serve(connect: str, run_toml: Path, out: Path, log_dir: Path, creds_dir: Path | None = None) -> int:
    """Read spawn requests on stdin until it closes; report pids and exits on stdout."""
    preload(PRELOAD + (LEARNING_PRELOAD if learns(run_toml) else ()))
    warm_up(run_toml)
    freeze_heap()
    children: dict[int, int] = {}  # pid -> robot id

    def say(line: str) -> None:
        sys.stdout.write(line + "\n")
        sys.stdout.flush()

    def reap() -> None:
        while children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            rid = children.pop(pid, None)
            if rid is not None:
                say(f"exit {rid} {os.waitstatus_to_exitcode(status)}")

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the launcher decides when robots stop
    say("ready")
    fd = sys.stdin.fileno()
    buf = b""
    stdin_open = True
    while stdin_open or children:
        lines: list[bytes] = []
        if stdin_open:
            # Unbuffered reads: a buffered readline would hide queued lines from select().
            r, _, _ = select.select([fd], [], [], 0.2)
            if r:
                chunk = os.read(fd, 65536)
                if not chunk:
                    stdin_open = False
                buf += chunk
                *lines, buf = buf.split(b"\n")
        else:
            time.sleep(0.2)
        for raw in lines:
            parts = raw.decode(errors="replace").split()
            if len(parts) == 2 and parts[0] == "spawn" and parts[1].isdigit():
                rid = int(parts[1])
                pid = os.fork()
                if pid == 0:
                    code = ExitCode.FAILED
                    try:
                        code = _child(rid, connect, run_toml, out, log_dir, creds_dir)
                    except BaseException:
                        import traceback

                        traceback.print_exc()
                    finally:
                        sys.stderr.flush()
                        os._exit(code)
                children[pid] = rid
                say(f"pid {rid} {pid}")
            elif parts:
                say(f"error unknown request {raw.decode(errors='replace')!r}")
        reap()
    return ExitCode.OK
