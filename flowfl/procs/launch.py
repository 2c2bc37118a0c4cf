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
"""

from __future__ import annotations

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
from flowfl.config import Config
from flowfl.errors import FlowflError, MessageError, TransportError
from flowfl.wire import codec, keys

log = logging.getLogger("flowfl.launch")

STOP_GRACE_S = 15.0


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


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


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "flowfl.cli", *args]


class Progress:
    """The live line: step, simulated time, speed, live robots, samples, ETA."""

    def __init__(self, stream=None) -> None:
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.last: dict = {}
        self._last_plain = 0.0

    def update(self, st: dict) -> None:
        self.last = st
        line = self.format(st)
        if self.tty:
            self.stream.write("\r" + line.ljust(110)[:110])
            self.stream.flush()
        elif time.monotonic() - self._last_plain > 10 or st.get("final"):
            self._last_plain = time.monotonic()
            self.stream.write(line + "\n")
            self.stream.flush()

    @staticmethod
    def format(st: dict) -> str:
        step, steps, rate = st.get("step", 0), st.get("steps", 0), st.get("steps_per_s", 0.0)
        eta = (steps - step) / rate if rate > 0 else float("nan")
        eta_s = time.strftime("%H:%M:%S", time.gmtime(eta)) if eta == eta else "--:--:--"
        line = (
            f"step {step}/{steps}  sim {st.get('sim_time', 0.0):.1f} s  {rate / 10:.1f}x real time "
            f"({rate:.0f} steps/s)  robots {st.get('live', 0)}/{st.get('k', 0)}  "
            f"samples {st.get('samples', 0)}"
        )
        if "rounds" in st:
            line += f"  rounds {st['rounds']}"
        return line + f"  ETA {eta_s}"

    def close(self) -> None:
        if self.tty and self.last:
            self.stream.write("\n")
            self.stream.flush()


class Launch:
    """The processes of one run and their orderly stop."""

    def __init__(self, cfg: Config, out: Path, agents: list[int] | None) -> None:
        self.cfg = cfg
        self.out = out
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
        router = self._popen("router", _cli("router", *router_args))
        wait_for_port(self.endpoint, 15.0, router)
        common = ("--config", str(run_toml), "--connect", self.endpoint, "--out", str(self.out), "--exit-with", me)
        if self.viewer is not None:
            self._popen("viewer-feed", _cli("viewer-feed", "--config", str(run_toml), "--connect", self.endpoint,
                                            *self._creds("feed"), "--exit-with", me))
        if self.cfg.learning.mode == "fl":  # up before the world, which waits for its token
            self._popen("server", _cli("server", *common, *self._creds("server")))
        self._popen("world", _cli("world", *common, *self._creds("world")))
        if self.agents:
            tpl = self._popen(
                "template",
                _cli("template", *common,
                     *(("--credentials-dir", str(self.access.directory)) if self.access else ())),
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
                bufsize=1,
            )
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
        from flowfl.procs.credentials import load_credentials

        return load_credentials(self.access.file(role))

    def _start_viewer(self) -> None:
        """Start the run's Rerun server; every process logs into one recording on it."""
        from flowfl.viewer import serve as viewer

        self.viewer = viewer.start_server(self.out, self.cfg.viewer.mode)
        self.env = dict(self.viewer.env)
        self.cfg = self.cfg.replace("viewer", grpc_url=self.viewer.grpc_url,
                                    recording_id=viewer.new_recording_id())
        if self.viewer.url:
            log.info("viewer: open %s", self.viewer.url)
        else:
            log.info("viewer: recording to %s (open it later with: flowfl view %s)",
                     self.viewer.rrd_path, self.out)

    def close_viewer(self, stop: threading.Event, keep: bool) -> None:
        """Stop the viewer; with `keep` (web mode, a terminal) serve on until Ctrl-C first."""
        if self.viewer is None:
            return
        if keep and self.viewer.url and not stop.is_set():
            log.info("run over; the viewer stays up at %s until Ctrl-C", self.viewer.url)
            while not stop.wait(0.5) and self.viewer.alive():
                pass
        self.viewer.close()
        if self.viewer.rrd_path is not None and self.viewer.mode == "save":
            log.info("recording saved: %s (open it with: flowfl view %s)", self.viewer.rrd_path, self.out)

    def _read_template(self, tpl: subprocess.Popen) -> None:
        for line in tpl.stdout:
            parts = line.split()
            if len(parts) == 3 and parts[0] == "pid":
                self.robot_pids[int(parts[1])] = int(parts[2])
                if len(self.robot_pids) == len(self.agents):
                    self._spawned.set()
            elif len(parts) == 3 and parts[0] == "exit":
                rid, code = int(parts[1]), int(parts[2])
                self.robot_exits[rid] = code
                if code != 0:
                    log.warning(
                        "robot %d exited with code %d (see %s)",
                        rid,
                        code,
                        self.logs / f"robot-{rid}.log",
                    )
            elif parts and parts[0] == "error":
                log.error("template: %s", line.strip())
        self._spawned.set()

    def write_processes(self) -> None:
        v = self.viewer
        rundir.write_processes(self.out / rundir.PROCESSES_JSON, rundir.Processes(
            self.endpoint, os.getpid(), {name: p.pid for name, p in self.procs.items()}, dict(self.robot_pids),
            viewer=v.proc.pid if v is not None and v.proc else None,
            viewer_url=v.url if v is not None else None, viewer_grpc=v.grpc_url if v is not None else None))

    def watch(self, stop: threading.Event, progress: Progress | None) -> int:
        """Follow the world's status until it exits (or `stop`); return its exit code."""
        from flowfl.wire.transport import ZenohBus

        world = self.procs["world"]

        def on_status(_key: str, payload: bytes) -> None:
            try:
                st = codec.decode_status(payload)
            except MessageError:
                return
            if progress:
                progress.update(st)

        with ZenohBus(connect=self.endpoint, credentials=self.credentials("observer")) as bus:
            bus.subscribe(keys.world_status(self.cfg.run.name), on_status)
            while world.poll() is None:
                if stop.wait(0.2):
                    break
                for name in ("router",):
                    if self.procs[name].poll() is not None:
                        log.error(
                            "the %s exited with code %d (see %s)",
                            name,
                            self.procs[name].returncode,
                            self.logs / f"{name}.log",
                        )
                        stop.set()
        if progress:
            progress.close()
        return world.poll() if world.poll() is not None else -1

    def stop_all(self) -> int:
        """Stop the world, then the robots, then the template and router; return the world's code."""
        world = self.procs.get("world")
        if world and world.poll() is None:
            world.send_signal(signal.SIGTERM)
        code = _wait(world) if world else 0
        t_end = time.monotonic() + STOP_GRACE_S
        while time.monotonic() < t_end and any(
            _pid_alive(pid) for rid, pid in self.robot_pids.items() if rid not in self.robot_exits
        ):
            time.sleep(0.1)
        for rid, pid in self.robot_pids.items():
            if rid not in self.robot_exits and _pid_alive(pid):
                log.warning("robot %d (pid %d) did not stop: killing it", rid, pid)
                _kill(pid, signal.SIGTERM)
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


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # A zombie child of the template counts as gone.
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _kill(pid: int, sig: int) -> None:
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass


def _wait(proc: subprocess.Popen, timeout_s: float = STOP_GRACE_S) -> int | None:
    try:
        return proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        log.warning("pid %d did not stop within %.0f s: killing it", proc.pid, timeout_s)
        proc.kill()
        return proc.wait()


def write_final_model(out: Path) -> Path | None:
    """Write the run's final model: the newest round's aggregate that most robots agree on."""
    vote = rundir.write_final_model(out)
    if vote is None:
        log.warning("no final model: no robot left a learning summary with a model file")
        return None
    for line in vote.refused:
        log.warning("final model vote: %s", line)
    dest = out / rundir.FINAL_MODEL
    log.info("final model: round %d, agreed by %d of %d robots -> %s", vote.model.round, vote.agreed,
             vote.voters, dest)
    return dest


def up(
    cfg: Config, out: Path | None = None, agents: list[int] | None = None, progress: bool = True
) -> int:
    """Run `cfg` to the end (or Ctrl-C); return 0 if the world finished cleanly."""
    out = out or default_out(cfg)
    launch = Launch(cfg, out, agents)
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    code = 1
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
            world_code = launch.stop_all()
            if cfg.learning.mode == "flowfl":  # in mode fl the server wrote it
                write_final_model(out)
        finally:  # whatever failed above, the viewer's rerun child is stopped
            launch.close_viewer(stop, keep=sys.stdin.isatty())
            for s, h in old.items():
                signal.signal(s, h)
    if code == 0 and world_code == 0:
        log.info("run finished: %s", out)
        return 0
    if stop.is_set() and world_code == 0:
        log.info("run stopped early; what it recorded is in %s", out)
        return 130
    log.error("the world exited with code %s: see %s", world_code, out / "logs" / "world.log")
    return 1
