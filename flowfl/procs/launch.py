"""`flowfl up`: start a run's router, world and robots; watch it; stop everything cleanly.

Processes, each in its own session so that a terminal's Ctrl-C reaches only the launcher, which
then stops them in order (world first, so that it can tell the robots and flush its files):

    router     Zenoh session in router mode on the run's endpoint
    server     mode fl only: the FL server (rounds, FedAvg); writes server.json, final_model.npz
    world      physics, sensing, radio, clock; writes the run directory
    template   has imported torch & co. once; forks one robot process per id
    robot N    forked from the template; its own Zenoh session

The run directory gets `run.toml` (the resolved configuration), `processes.json` (pids and the
endpoint, for fault injection), `logs/` (one log per process) and, with [zenoh] auth,
`credentials/` (fresh per run: the router's dictionary and ACL, one file per role; see
flowfl.procs.credentials). Every process opens its session with its own role's credentials.

Faults: the launcher applies the `[faults]` schedule (world.faults) as the world's status
reaches each step, executes the requests `flowfl kill` leaves in RUN_DIR/control/ (restart a
robot after it exited, wake a frozen one), reports every robot that exited with its code, and
writes what it did to RUN_DIR/faults.json (flowfl.procs.fault_control). A restarted robot is
forked from the template like the others (same id, a new process). The live line is
flowfl.procs.progress's, the viewer flowfl.procs.viewer_child's.

Exit codes of `flowfl up`: 0 the run finished; 1 the world failed; 2 bad configuration or the
run could not start; 3 the Zenoh router died mid-run; 130 stopped by Ctrl-C (or SIGTERM).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from datetime import datetime
from pathlib import Path

from flowfl import rundir
from flowfl.analysis import vote
from flowfl.config import Config
from flowfl.errors import (
    ConfigError,
    ExitCode,
    FlowflError,
    MessageError,
    TransportError,
    WriteError,
)
from flowfl.procs import fault_control, viewer_child
from flowfl.procs.pids import pid_alive, signal_pid
from flowfl.procs.progress import Progress
from flowfl.wire import codec, keys
from flowfl.wire.transport import free_port

log = logging.getLogger("flowfl.launch")

STOP_GRACE_S = 15.0


def resolve_endpoint(listen: str) -> str:
    """`tcp/HOST:0` -> `tcp/HOST:<a free port>`; anything else unchanged."""
    proto, _, addr = listen.partition("/")
    host, _, port = addr.rpartition(":")
    if port == "0":
        return f"{proto}/{host}:{free_port(host)}"
    return listen


def wait_for_port(endpoint: str, timeout_s: float, proc: subprocess.Popen) -> None:
    _, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise TransportError(
                f"the router exited with code {proc.returncode} before listening on {endpoint}"
            )
        try:
            with socket.create_connection((host, int(port)), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise TransportError(f"the router did not listen on {endpoint} within {timeout_s:.0f} s")


def default_out(cfg: Config) -> Path:
    return Path("runs") / f"{cfg.run.name}-{datetime.now().strftime('%Y%m%d-%H%M%S')}"


def _cli(*args: str, log_level: str = "INFO") -> list[str]:
    """The command line of a run's process: `flowfl --log-level LEVEL ARGS...` in this interpreter."""
    return [sys.executable, "-m", "flowfl.cli", "--log-level", log_level, *args]


class Launch:
    """The processes of one run and their orderly stop. Each process logs at `log_level` (robots
    at the level of the template they are forked from)."""

    def __init__(self, cfg: Config, out: Path, agents: list[int] | None, log_level: str = "INFO") -> None:
        self.cfg = cfg
        self.out = out
        self.log_level = log_level
        self.agents = list(range(cfg.run.robots)) if agents is None else agents
        self.endpoint = resolve_endpoint(cfg.zenoh.listen)
        if cfg.zenoh.tls:
            self.endpoint = "tls/" + self.endpoint.partition("/")[2]
        self.access = None  # credentials.RunAccess, with [zenoh] auth
        self.logs = out / "logs"
        self.procs: dict[str, subprocess.Popen] = {}
        self.robot_pids: dict[int, int] = {}
        self.robot_exits: dict[int, int] = {}
        self._spawned = threading.Event()
        self.env: dict[str, str] = {}
        self.viewer = None
        self.tpl: subprocess.Popen | None = None
        self._tpl_lock = threading.Lock()
        self.step = 0
        self.router_died = False
        self.template_died = False
        """The robot template exited before forking every local robot (`_read_template`)."""
        self._stopping = False
        self.injector = fault_control.Injector.of_run(cfg, self.agents, out, self._signal_robot, self.restart)
        self._exited_at: dict[int, float] = {}
        self.done: list[dict] = []  # every fault action taken and every robot exit, in order
        self._t0 = time.monotonic()

    def _popen(self, name: str, args: list[str], **kw) -> subprocess.Popen:
        logf = open(self.logs / f"{name}.log", "ab")  # noqa: SIM115 - the child owns it
        env = dict(os.environ, PYTHONUNBUFFERED="1", **self.env)
        proc = subprocess.Popen(
            args, stdout=kw.pop("stdout", logf), stderr=logf, start_new_session=True, env=env, **kw
        )
        logf.close()
        self.procs[name] = proc
        return proc

    def start(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        self.logs.mkdir(exist_ok=True)
        if self.cfg.viewer.mode != "none":
            self._start_viewer()
        run_toml = self.out / rundir.RUN_TOML
        rundir.write_run_toml(run_toml, self.cfg.to_dict())
        me = str(os.getpid())
        router_args = ["--listen", self.endpoint, "--lease-ms", str(self.cfg.zenoh.lease_ms), "--exit-with", me]
        if self.cfg.zenoh.auth:
            from flowfl.procs import credentials

            self.access = credentials.prepare(self.cfg, self.out, self.endpoint)
            router_args += ["--zenoh-config", str(self.access.router_json)]
        router = self._popen("router", _cli("router", *router_args, log_level=self.log_level))
        wait_for_port(self.endpoint, 15.0, router)
        common = ("--config", str(run_toml), "--connect", self.endpoint, "--out", str(self.out), "--exit-with", me)
        if self.viewer is not None:
            self._popen("viewer-feed", _cli("viewer-feed", "--config", str(run_toml), "--connect", self.endpoint,
                                            *self._creds("feed"), "--exit-with", me, log_level=self.log_level))
        if self.cfg.learning.mode == "fl":  # up before the world, which waits for its token
            self._popen("server", _cli("server", *common, *self._creds("server"), log_level=self.log_level))
        self._popen("world", _cli("world", *common, *self._creds("world"), log_level=self.log_level))
        if self.agents:
            tpl = self._popen(
                "template",
                _cli("template", *common,
                     *(("--credentials-dir", str(self.access.directory)) if self.access else ()),
                     log_level=self.log_level),
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
                bufsize=1,
            )
            self.tpl = tpl
            threading.Thread(target=self._read_template, args=(tpl,), daemon=True).start()
            for rid in self.agents:
                tpl.stdin.write(f"spawn {rid}\n")
            tpl.stdin.flush()
        else:
            self._spawned.set()
        self._spawned.wait(timeout=120)
        self.write_processes()

    def _creds(self, role: str) -> tuple[str, ...]:
        """The `--credentials FILE` arguments of `role`'s process (none without access control)."""
        return ("--credentials", str(self.access.file(role))) if self.access is not None else ()

    def credentials(self, role: str):
        """The credentials of `role` in this run, or None without access control."""
        if self.access is None:
            return None
        from flowfl.wire.access import load_credentials

        return load_credentials(self.access.file(role))

    def _start_viewer(self) -> None:
        """Start the run's viewer (`viewer_child.start`): its environment goes to every process, and
        run.toml names its recording."""
        self.viewer = viewer_child.start(self.cfg, self.out)
        if self.viewer is not None:
            self.env = dict(self.viewer.env)
            self.cfg = viewer_child.recording_config(self.cfg, self.viewer)

    def _read_template(self, tpl: subprocess.Popen) -> None:
        for line in tpl.stdout:
            parts = line.split()
            if len(parts) == 3 and parts[0] == "pid":
                rid = int(parts[1])
                if self.robot_exits.pop(rid, None) is not None:
                    log.info("robot %d restarted as pid %s", rid, parts[2])
                    self._record("restarted", rid, pid=int(parts[2]))
                self.robot_pids[rid] = int(parts[2])
                if len(self.robot_pids) == len(self.agents):
                    self._spawned.set()
                if self._spawned.is_set():
                    self.write_processes()
            elif len(parts) == 3 and parts[0] == "exit":
                rid, code = int(parts[1]), int(parts[2])
                self.robot_exits[rid] = code
                self._exited_at[rid] = time.monotonic()
                self._record("exit", rid, code=code)
                how = f"was killed by signal {-code}" if code < 0 else f"exited with code {code}"
                # A clean exit at the run's end is the normal case: said once, in the final summary.
                at_end = code == 0 and self.step >= self.cfg.run.steps - 1
                (log.debug if at_end else log.info if code == 0 else log.warning)(
                    "robot %d %s at step ~%d (see %s)", rid, how, self.step, self.logs / f"robot-{rid}.log")
            elif parts and parts[0] == "error":
                log.error("template: %s", line.strip())
        missing = sorted(set(self.agents) - set(self.robot_pids))
        if missing and not self._stopping:
            self.template_died = True  # no robot of `missing` will ever start: `watch` stops the run
            log.error("the robot template exited (code %s) before forking robot(s) %s: stopping the run (see %s)",
                      tpl.wait(), ", ".join(map(str, missing)), self.logs / "template.log")
        self._spawned.set()

    def _record(self, what: str, rid: int, **info) -> None:
        self.done.append({"t": round(time.monotonic() - self._t0, 3), "step": self.step, "event": what,
                          "robot": rid, **info})

    def restart(self, rid: int) -> None:
        """Fork robot `rid` again from the template (a fresh process with the same id)."""
        if self.tpl is None or self.tpl.poll() is not None:
            log.error("cannot restart robot %d: the robot template is not running", rid)
            return
        if rid in self.robot_pids and rid not in self.robot_exits:
            log.warning("robot %d is still running (pid %d): not restarted", rid, self.robot_pids[rid])
            return
        with self._tpl_lock:
            try:
                self.tpl.stdin.write(f"spawn {rid}\n")
                self.tpl.stdin.flush()
            except (OSError, ValueError) as exc:
                log.error("cannot restart robot %d: the template's input is closed (%s)", rid, exc)

    def _signal_robot(self, rid: int, sig: signal.Signals, why: str) -> bool:
        pid = self.robot_pids.get(rid)
        if pid is None or rid in self.robot_exits:
            log.warning("fault %s: robot %d is not running here", why, rid)
            return False
        signal_pid(pid, sig)
        log.warning("fault: %s robot %d (pid %d, %s) at step ~%d", why, rid, pid, sig.name, self.step)
        self._record(why, rid, pid=pid, signal=sig.name)
        return True

    def apply_faults(self) -> None:
        """Apply the planned faults due at the world's current step, the due timers and the requests."""
        self.injector.apply(self.step, self.robot_exits, self._exited_at)

    def write_faults(self) -> None:
        """Write RUN_DIR/faults.json: the planned faults and what was done (kills, freezes, exits, restarts)."""
        fault_control.write_faults(self.out, self.cfg, self.done, self.robot_exits)

    def write_processes(self) -> None:
        with self._tpl_lock:  # the template reader rewrites it on a restart
            self._write_processes()

    def _write_processes(self) -> None:
        v = self.viewer
        rundir.write_processes(self.out / rundir.PROCESSES_JSON, rundir.Processes(
            self.endpoint, os.getpid(), {name: p.pid for name, p in self.procs.items()}, dict(self.robot_pids),
            viewer=v.proc.pid if v is not None and v.proc else None,
            viewer_url=v.url if v is not None else None, viewer_grpc=v.grpc_url if v is not None else None))

    def watch(self, stop: threading.Event, progress: Progress | None) -> int:
        """Follow the world's status until it exits (or `stop`); return its exit code.

        The world's step also goes to the status file of a sweep that runs this as a step (with or
        without `progress`): the sweep shows it, and tells a run that goes on from one that hangs.
        """
        from flowfl.experiments import status
        from flowfl.wire.transport import ZenohBus

        world = self.procs["world"]
        sweep = status.Publisher.from_env("run")

        def on_status(_key: str, payload: bytes) -> None:
            try:
                st = codec.decode_status(payload)
            except MessageError:
                return
            if isinstance(st.get("step"), int):
                self.step = st["step"]
                if self.injector.due(self.step):
                    self.apply_faults()  # at once: the world steps on meanwhile
            if progress:
                progress.update(st)
            if isinstance(st.get("step"), int) and isinstance(st.get("steps"), int):
                rounds = st.get("rounds")
                sweep.publish(st["step"], st["steps"], rounds=rounds if isinstance(rounds, int) else None)

        with ZenohBus(connect=self.endpoint, credentials=self.credentials("observer")) as bus:
            bus.subscribe(keys.world_status(self.cfg.run.name), on_status)
            while world.poll() is None:
                if stop.wait(0.2):
                    break
                router = self.procs["router"]
                if router.poll() is not None:
                    self.router_died = True
                    log.error("the Zenoh router died (pid %d, exit code %d) at step ~%d: stopping the run "
                              "(see %s)", router.pid, router.returncode, self.step, self.logs / "router.log")
                    break
                if self.template_died:
                    break
                self.apply_faults()
        if progress:
            progress.close()
        sweep.close()
        return world.poll() if world.poll() is not None else -1

    def failed_at_end(self) -> list[str]:
        """The robots (not restarted since) and the FL server that exited with `ExitCode.FAILED`:
        one that could not write its end-of-run files (a full disk), or crashed."""
        names = [f"robot {rid}" for rid, c in sorted(self.robot_exits.items()) if c == ExitCode.FAILED]
        server = self.procs.get("server")
        if server is not None and server.poll() == ExitCode.FAILED:
            names.append("server")
        return names

    def stop_all(self) -> int:
        """Stop the world, then the robots, then the template and router; return the world's code."""
        self._stopping = True
        world = self.procs.get("world")
        if world and self.router_died:  # it notices by itself, says so, and writes its files
            _wait(world, self.cfg.clock.router_lost_s + 10.0, quiet=True)
        if world and world.poll() is None:
            world.send_signal(signal.SIGTERM)
        code = _wait(world) if world else 0
        t_end = time.monotonic() + STOP_GRACE_S
        while time.monotonic() < t_end and any(
            pid_alive(pid) for rid, pid in self.robot_pids.items() if rid not in self.robot_exits
        ):
            time.sleep(0.1)
        for rid, pid in self.robot_pids.items():
            if rid not in self.robot_exits and pid_alive(pid):
                log.warning("robot %d (pid %d) did not stop: killing it", rid, pid)
                signal_pid(pid, signal.SIGTERM)
        tpl = self.procs.get("template")
        if tpl:
            try:
                tpl.stdin.close()
            except OSError:
                pass
            _wait(tpl, 5.0)
        server = self.procs.get("server")
        if server:  # it ends on the world's stop view (or when the world's token is gone)
            if _wait(server, STOP_GRACE_S) != 0:
                log.warning("the FL server exited with code %s (see %s)", server.returncode,
                            self.logs / "server.log")
        feed = self.procs.get("viewer-feed")
        if feed:
            _wait(feed, 30.0)  # it ends when the world's token is gone, after flushing
        router = self.procs.get("router")
        if router and router.poll() is None:
            router.send_signal(signal.SIGTERM)
            _wait(router, 5.0)
        return code if code is not None else -1


def _wait(proc: subprocess.Popen, timeout_s: float = STOP_GRACE_S, quiet: bool = False) -> int | None:
    try:
        return proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        if quiet:
            return None
        log.warning("pid %d did not stop within %.0f s: killing it", proc.pid, timeout_s)
        proc.kill()
        return proc.wait()


def up(
    cfg: Config, out: Path | None = None, agents: list[int] | None = None, progress: bool = True,
    log_level: str = "INFO",
) -> int:
    """Run `cfg` to the end (or Ctrl-C); return 0 if the world finished cleanly. Every process
    of the run logs at `log_level`."""
    from flowfl.learning import plugin_checks

    try:
        plugin_checks.check(cfg.learning)  # a plug-in that breaks its contract: before any process
    except ConfigError as exc:
        log.error("%s", exc)
        return ExitCode.BAD_INPUT
    out = out or default_out(cfg)
    launch = Launch(cfg, out, agents, log_level)
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    code = ExitCode.FAILED
    world_code = None
    unwritten = False
    try:
        log.info("run directory: %s", out)
        launch.start()
        if launch.access is not None:
            log.info("router on %s with access control; a robot joins from another host with its own "
                     "credentials (copy %s there): flowfl agent --connect %s --id N --credentials robot-N.json",
                     launch.endpoint, launch.access.file("robot-N"), launch.endpoint)
        else:
            log.info("router on %s; robots join from other hosts with: flowfl agent --connect %s --id N",
                     launch.endpoint, launch.endpoint)
        code = launch.watch(stop, Progress() if progress else None)
        if stop.is_set():
            log.info("stopping (Ctrl-C)")
    except FlowflError as exc:
        log.error("%s", exc)
    finally:
        try:
            for rid, pid in list(launch.robot_pids.items()):  # a robot left frozen would never stop
                if rid not in launch.robot_exits:
                    signal_pid(pid, signal.SIGCONT)
            world_code = launch.stop_all()
            try:
                launch.write_faults()
                if cfg.learning.mode == "flowfl":  # in mode fl the server wrote it
                    vote.write_final_model(out, sorted(set(range(cfg.run.robots)) - set(launch.agents)))
            except WriteError as exc:  # a full disk at the end: said, and the run fails
                log.error("%s", exc)
                unwritten = True
        finally:  # whatever failed above, the viewer's rerun child is stopped
            viewer_child.close(launch.viewer, launch.out, stop, keep=sys.stdin.isatty())
            for s, h in old.items():
                signal.signal(s, h)
    if launch.template_died:
        log.error("the run could not start its robots: the robot template failed (see %s)", out / "logs" / "template.log")
        return ExitCode.FAILED
    if launch.router_died or world_code == ExitCode.ROUTER_LOST:
        log.error("the run stopped because its Zenoh router died (exit %d); what it recorded up to then is in %s",
                  ExitCode.ROUTER_LOST, out)
        return ExitCode.ROUTER_LOST
    failed = launch.failed_at_end()
    if failed or unwritten:
        if failed:
            log.error("%s failed (exit code %d): see %s", " and ".join(failed), ExitCode.FAILED,
                      ", ".join(str(launch.logs / f"{name.replace(' ', '-')}.log") for name in failed))
        log.error("the run's files are not all written; what was written is in %s", out)
        return ExitCode.FAILED
    if code == ExitCode.OK and world_code == ExitCode.OK:
        log.info("run finished: %s", out)
        return ExitCode.OK
    if stop.is_set() and world_code == ExitCode.OK:
        log.info("run stopped early; what it recorded is in %s", out)
        return ExitCode.INTERRUPTED
    world_log = out / "logs" / "world.log"
    why = _last_error(world_log)
    log.error("the world exited with code %s%s: see %s", world_code, f" ({why})" if why else "", world_log)
    return ExitCode.FAILED


def _last_error(path: Path) -> str | None:
    """The message of the last ERROR line of a process's log, if it has one."""
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return None
    return next((line.split(" ERROR ", 1)[1] for line in reversed(lines) if " ERROR " in line), None)


def cmd_up(args: argparse.Namespace) -> int:
    """Run `flowfl up`: load the compose file with the options' overrides and run it to the end."""
    from flowfl import config

    overrides: list[config.Override] = list(args.set)
    for name, field in (
        ("steps", "run.steps"),
        ("seed", "run.seed"),
        ("robots", "run.robots"),
        ("listen", "zenoh.listen"),
    ):
        value = getattr(args, name)
        if value is not None:  # errors about it name the option: "--steps 0: [run] steps: ..."
            overrides.append((f"--{name} {value}",
                              f"{field}={value!r}" if isinstance(value, str) else f"{field}={value}"))
    if args.viewer is not None:
        overrides += viewer_overrides(args.viewer)
    return up(config.load(config.find_config(args.config), overrides), args.out, args.agents,
              progress=not args.no_progress, log_level=args.log_level)


def viewer_overrides(values: list[str]) -> list[tuple[str, str]]:
    """`--viewer MODE [URL|PATH]` as overrides: [viewer] mode, and connect_url (connect URL) or
    save_path (save PATH); bad values are a one-line ConfigError that names the option."""
    from flowfl.config import viewer_option

    label = "--viewer " + " ".join(values)
    try:
        mode, value = viewer_option(values)
    except ConfigError as exc:
        raise ConfigError(f"{label}: {exc}") from None
    out = [(label, f"viewer.mode={json.dumps(mode)}")]
    if value is not None:
        field = "connect_url" if mode == "connect" else "save_path"
        out.append((label, f"viewer.{field}={json.dumps(value)}"))
    return out


def cmd_kill(args: argparse.Namespace) -> int:
    """Run `flowfl kill`: signal one robot of a running run (`fault_control.kill`)."""
    return fault_control.kill(args.run_dir, args.robot, args.signal, args.restart_after, args.for_s)
