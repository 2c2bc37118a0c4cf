"""Faults of a run and the requests that control them, both sides.

`flowfl kill` (`kill`) signals one robot of a running run and, with `--restart-after` or `--for`,
leaves a request in RUN_DIR/control/ (one JSON file each) for the run's launcher. The launcher's
`Injector` applies the `[faults]` schedule (world.faults) as the world's status reaches each
step, executes those requests (restart a robot after it exited, wake a frozen one) and the
timers they set; `write_faults` writes what it did to RUN_DIR/faults.json.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

from flowfl import jsonio, rundir
from flowfl.config import Config
from flowfl.errors import ExitCode, FlowflError
from flowfl.procs.pids import pid_alive
from world import faults

log = logging.getLogger("flowfl.launch")

#: Where `flowfl kill` leaves requests for the launcher (one JSON file each).
CONTROL_DIR = "control"
FAULTS_JSON = "faults.json"

#: `signal_robot(robot, signal, why)`: signal a robot of the run; False if it is not running here.
SignalRobot = Callable[[int, signal.Signals, str], bool]


def kill(out: Path, rid: int, sig: str = "KILL", restart_after_s: float | None = None,
         for_s: float | None = None) -> int:
    """`flowfl kill`: signal robot `rid` of the run in `out`; ask its launcher to restart or wake it."""
    path = out / rundir.PROCESSES_JSON
    procs = rundir.read_processes(path)
    pid = procs.robots.get(rid)
    if pid is None:
        raise FlowflError(f"{path}: run has no robot {rid} started by its launcher (robots: "
                          f"{', '.join(map(str, sorted(procs.robots))) or 'none'})")
    if not pid_alive(procs.launcher):
        raise FlowflError(f"{path}: the run's launcher (pid {procs.launcher}) is not running: the run is over")
    signum = {"KILL": signal.SIGKILL, "STOP": signal.SIGSTOP, "CONT": signal.SIGCONT, "TERM": signal.SIGTERM}[sig]
    if restart_after_s is not None and signum in (signal.SIGSTOP, signal.SIGCONT):
        raise FlowflError(f"--restart-after goes with --signal KILL or TERM, not {sig} (a frozen robot wakes with --for)")
    if for_s is not None and signum != signal.SIGSTOP:
        raise FlowflError(f"--for goes with --signal STOP, not {sig}")
    if not pid_alive(pid):
        if restart_after_s is None:
            raise FlowflError(f"robot {rid} (pid {pid}) is not running: restart it with --restart-after 0")
    else:
        os.kill(pid, signum)
        log.info("robot %d (pid %d): sent SIG%s", rid, pid, sig)
    request = None
    if restart_after_s is not None:
        request = {"action": "restart", "robot": rid, "after_s": restart_after_s}
    elif for_s is not None:
        request = {"action": "cont", "robot": rid, "after_s": for_s}
    if request is not None:
        folder = out / CONTROL_DIR
        folder.mkdir(exist_ok=True)
        name = f"{time.time_ns()}-{rid}"
        tmp = folder / f"{name}.tmp"
        tmp.write_text(jsonio.dumps(request, indent=None))
        tmp.replace(folder / f"{name}.json")  # the launcher reads only complete requests
        log.info("asked the launcher (pid %d) to %s robot %d in %.1f s", procs.launcher,
                 "restart" if request["action"] == "restart" else "wake", rid, request["after_s"])
    return ExitCode.OK


def read_requests(folder: Path, robots: int) -> Iterator[tuple[str, int, float]]:
    """Take the requests `flowfl kill` wrote into `folder` (bad ones are logged and removed), one
    (action "restart" | "cont", robot, seconds after) at a time, each file removed first."""
    if not folder.is_dir():
        return
    for path in sorted(folder.glob("*.json")):
        try:
            req = json.loads(path.read_text())
            what, rid, after = req["action"], int(req["robot"]), float(req.get("after_s", 0.0))
            if what not in ("restart", "cont") or not 0 <= rid < robots:
                raise ValueError(f"unknown action {what!r} or robot {rid}")
        except (OSError, ValueError, KeyError, TypeError) as exc:
            log.error("control request %s is malformed (%s): ignored", path, exc)
            path.unlink(missing_ok=True)
            continue
        path.unlink(missing_ok=True)
        log.info("request: %s robot %d after %.1f s", what, rid, after)
        yield what, rid, after


class Injector:
    """The fault actions still due in one run: the planned faults of the robots started here, the
    freezes to wake (at a world step, or after seconds), the robots to restart once they exited,
    and the requests in the run's control folder.

    `signal_robot` signals a robot, `restart` forks one again from the template; times are the
    monotonic clock's, as the robots' exit times (`exited_at`) are.
    """

    def __init__(self, plan: list[faults.FaultEvent], control: Path, robots: int, signal_robot: SignalRobot,
                 restart: Callable[[int], None]) -> None:
        self.plan = plan
        self.control = control
        self.robots = robots
        self._signal_robot = signal_robot
        self._restart = restart
        self._timers: list[tuple[float, str, int]] = []  # (wall time due, "restart" | "cont", robot)
        self._wake_at: list[tuple[int, int]] = []  # (world step due, robot): freezes of freeze_for_steps
        self._restart_on_exit: dict[int, float] = {}  # robot -> seconds after its exit
        self._lock = threading.Lock()

    @classmethod
    def of_run(cls, cfg: Config, agents: list[int], out: Path, signal_robot: SignalRobot,
               restart: Callable[[int], None]) -> Injector:
        """The injector of the run of `cfg` in `out`, for the robots `agents` started by this launcher."""
        plan = faults.schedule(cfg.faults, cfg.run.robots, cfg.run.steps, cfg.run.seed)
        plan = [e for e in plan if e.robot in agents]  # only robots started here
        return cls(plan, out / CONTROL_DIR, cfg.run.robots, signal_robot, restart)

    def due(self, step: int) -> bool:
        """Whether a planned fault is due at world step `step`."""
        return bool(self.plan) and self.plan[0].step <= step

    def apply(self, step: int, exits: Mapping[int, int], exited_at: Mapping[int, float]) -> None:
        """Apply the planned faults due at world step `step`, the due timers and the requests;
        `exits` are the exit codes of the robots that exited (and not restarted since)."""
        with self._lock:  # called by the watch loop and by the status handler
            self._apply(step, exits, exited_at)

    def _apply(self, step: int, exits: Mapping[int, int], exited_at: Mapping[int, float]) -> None:
        now = time.monotonic()
        while self.plan and self.plan[0].step <= step:
            e = self.plan.pop(0)
            if e.action == faults.KILL:
                if self._signal_robot(e.robot, signal.SIGKILL, "kill") and e.seconds >= 0:
                    self._restart_on_exit[e.robot] = e.seconds
            elif self._signal_robot(e.robot, signal.SIGSTOP, "freeze"):
                if e.wake_step >= 0:
                    self._wake_at.append((e.wake_step, e.robot))
                else:
                    self._timers.append((now + e.seconds, "cont", e.robot))
        for wake, rid in [w for w in self._wake_at if w[0] <= step]:
            self._wake_at.remove((wake, rid))
            self._signal_robot(rid, signal.SIGCONT, "wake")
        for what, rid, after in read_requests(self.control, self.robots):
            if what == "restart":
                self._restart_on_exit[rid] = after
            else:
                self._timers.append((time.monotonic() + after, "cont", rid))
        for rid, after in list(self._restart_on_exit.items()):
            if rid in exited_at and rid in exits:
                del self._restart_on_exit[rid]
                self._timers.append((exited_at[rid] + after, "restart", rid))
        due = [t for t in self._timers if t[0] <= now]
        self._timers = [t for t in self._timers if t[0] > now]
        for _t, what, rid in due:
            if what == "cont":
                self._signal_robot(rid, signal.SIGCONT, "wake")
            else:
                self._restart(rid)


def write_faults(out: Path, cfg: Config, events: list[dict], exits: Mapping[int, int]) -> None:
    """Write RUN_DIR/faults.json: the planned faults and what was done (kills, freezes, exits, restarts)."""
    planned = faults.schedule(cfg.faults, cfg.run.robots, cfg.run.steps, cfg.run.seed)
    data = {"planned": [{"step": e.step, "action": e.action, "robot": e.robot, "seconds": e.seconds}
                        for e in planned],
            "partition": {"at": cfg.faults.partition_at, "steps": cfg.faults.partition_steps},
            "events": events, "exits": {str(r): c for r, c in sorted(exits.items())}}
    with rundir.whole_file(out / FAULTS_JSON) as tmp:
        tmp.write_text(jsonio.dumps(data, 1) + "\n", encoding="utf-8")
