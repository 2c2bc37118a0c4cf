"""Benchmark the emulation backbone: start-up time, steps/s, CPU and memory per process kind.

    python -m tools.bench_backbone [--robots 15,60] [--steps 2000] [--behavior avoidance]
                                   [--keep] [--timeout S] [FLOWFL-UP-ARGS...]

For each K it runs, as a child process,

    flowfl up compose/<behavior>-<K>.toml --steps N --out <tmp>/run \\
        --listen tcp/127.0.0.1:<free port> --no-progress [FLOWFL-UP-ARGS...]

(any argument this tool does not know is passed through to `flowfl up`, e.g. `--set
radio.range=3` or a viewer flag, so that one setting can be compared on and off; a lone `--`
also ends this tool's own arguments) and watches it from outside, without psutil:

* start-up: seconds from launching `flowfl up` until the robots' pids are known (the launcher's
  `processes.json` appears) and until all K robots are up (the world's `N of K robots up` log
  line, timed by its own time stamp, or the first world status with live == K, whichever is
  first);
* stepping: steps per wall second of the stepping phase as the world measured it (`world.json`)
  and the x-real-time factor (one step is 0.1 simulated seconds);
* per process kind (router, world, template, launcher, robots): CPU seconds (utime + stime from
  /proc/PID/stat, sampled every `--cpu-interval` s, the last value before the process exited),
  the share of one core each kind used during the stepping phase, and resident memory RSS and
  PSS from /proc/PID/smaps_rollup, the peak over `--mem-samples` rounds taken during the
  stepping phase only (evenly spaced from 10 % to 95 % of the steps, by the world's status),
  because that is when memory is at its working size. PSS divides each page shared by n processes by n, so it is the honest figure
  for robots forked from the template; RSS counts shared pages once per process. The run's total
  PSS is the largest sum over all its processes at one sampling instant.

A robot that dies early keeps the last figures sampled before it exited; the report says which
robots exited before the world finished (and with what code, from the launcher's log).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLK_TCK = os.sysconf("SC_CLK_TCK")
KIND_ORDER = ("router", "world", "template", "launcher", "viewer-feed", "viewer")
#: Memory is sampled from this fraction of the steps on (the robots have been running a while).
MEM_FROM_FRACTION = 0.10
UP_LINE = re.compile(r"^(\d\d):(\d\d):(\d\d)\.(\d{3}) world INFO (\d+) of (\d+) robots up\s*$")
EXIT_LINE = re.compile(r"robot (\d+) exited with code (-?\d+)")


# ---------------------------------------------------------------------------- /proc readers


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def read_stat(pid: int) -> tuple[str, float, int] | None:
    """(state, CPU seconds utime+stime, start time in ticks) of `pid`, or None if it is gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            data = f.read()
    except OSError:
        return None
    rest = data.rsplit(b")", 1)[1].split()
    # rest[0] is field 3 (state); utime, stime are fields 14, 15; starttime is field 22.
    return rest[0].decode(), (int(rest[11]) + int(rest[12])) / CLK_TCK, int(rest[19])


def read_rollup(pid: int) -> tuple[int, int] | None:
    """(RSS, PSS) in KiB from /proc/PID/smaps_rollup, or None if it is gone or unreadable."""
    try:
        with open(f"/proc/{pid}/smaps_rollup", "rb") as f:
            data = f.read()
    except OSError:
        return None
    rss = pss = None
    for line in data.splitlines():
        if line.startswith(b"Rss:"):
            rss = int(line.split()[1])
        elif line.startswith(b"Pss:"):
            pss = int(line.split()[1])
    if rss is None or pss is None:
        return None  # a zombie has an empty rollup
    return rss, pss


def meminfo_total_gib() -> float:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return int(line.split()[1]) / 2**20
    except OSError:
        pass
    return float("nan")


# ---------------------------------------------------------------------------- one process


@dataclass
class Proc:
    kind: str  # router, world, template, launcher, robot
    pid: int
    rid: int | None = None
    start_ticks: int | None = None
    cpu_s: float | None = None  # last sampled utime+stime
    gone_at: float | None = None  # bench clock when first seen gone
    cpu_at_win_start: float | None = None
    cpu_at_win_end: float | None = None
    rss_peak: int = 0  # KiB, stepping-phase samples only
    pss_peak: int = 0
    mem_samples: int = 0

    def sample_cpu(self, now: float) -> None:
        if self.gone_at is not None:
            return
        st = read_stat(self.pid)
        if st is None or (self.start_ticks is not None and st[2] != self.start_ticks):
            self.gone_at = now  # exited (or, after a long while, its pid was reused)
            return
        state, cpu, start = st
        if self.start_ticks is None:
            self.start_ticks = start
        self.cpu_s = cpu  # a zombie still reports its final times
        if state in ("Z", "X"):
            self.gone_at = now

    def sample_mem(self) -> tuple[int, int] | None:
        if self.gone_at is not None:
            return None
        m = read_rollup(self.pid)
        if m is None:
            return None
        self.rss_peak = max(self.rss_peak, m[0])
        self.pss_peak = max(self.pss_peak, m[1])
        self.mem_samples += 1
        return m


# ---------------------------------------------------------------------------- one run


@dataclass
class Result:
    k: int
    behavior: str
    steps: int
    cmd: list[str]
    out: Path
    loadavg: tuple[float, float, float]
    code: int | None = None
    t_pids: float | None = None
    t_up_log: float | None = None
    up_log_n: int | None = None
    t_up_status: float | None = None
    t_world_done: float | None = None
    t_end: float | None = None
    world: dict | None = None
    procs: list[Proc] = field(default_factory=list)
    pss_total_peak: int = 0  # KiB, largest simultaneous sum
    pss_total_step: int | None = None
    mem_rounds: int = 0
    mem_cpu_s: float = 0.0
    win_wall: float = 0.0
    exits: dict[int, int] = field(default_factory=dict)
    early_gone: list[int] = field(default_factory=list)
    bench_cpu_s: float = 0.0
    notes: list[str] = field(default_factory=list)

    @property
    def t_up(self) -> float | None:
        ts = [t for t in (self.t_up_log, self.t_up_status) if t is not None]
        return min(ts) if ts else None


class StatusWatch:
    """Follows the world's status over Zenoh (optional: needs the zenoh package)."""

    def __init__(self, endpoint: str, run: str, k: int, t0: float, run_dir: Path | None = None) -> None:
        self.endpoint, self.run, self.k, self.t0 = endpoint, run, k, t0
        self.run_dir = run_dir  # its credentials/observer.json, when the run has access control
        self.last: dict = {}
        self.t_all_up: float | None = None
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._main, daemon=True)
        self._thread.start()

    def _main(self) -> None:
        try:
            from flowfl.errors import FlowflError, MessageError
            from flowfl.wire import codec, keys
            from flowfl.wire.transport import ZenohBus
        except ImportError as exc:
            self.error = f"no status watch: {exc}"
            return

        def on_status(_key: str, payload: bytes) -> None:
            try:
                st = codec.decode_status(payload)
            except MessageError:
                return
            self.last = st
            if self.t_all_up is None and st.get("live", 0) >= self.k:
                self.t_all_up = time.monotonic() - self.t0

        bus = None
        while bus is None and not self._stop.is_set():
            try:
                creds = None
                if self.run_dir is not None:
                    from flowfl.procs.credentials import credentials_file, load_credentials

                    path = credentials_file(self.run_dir, "observer")
                    creds = load_credentials(path) if path.exists() else None
                bus = ZenohBus(connect=self.endpoint, connect_timeout_ms=1000, credentials=creds)
            except FlowflError:
                self._stop.wait(0.2)  # the router is not listening yet
        if bus is None:
            return
        try:
            bus.subscribe(keys.world_status(self.run), on_status)
            self._stop.wait()
        finally:
            bus.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)


def _log_time(hms: tuple[str, str, str, str], launch_wall: float) -> float:
    """A log line's local HH:MM:SS.mmm as seconds after `launch_wall` (epoch seconds)."""
    base = datetime.fromtimestamp(launch_wall)
    t = base.replace(hour=int(hms[0]), minute=int(hms[1]), second=int(hms[2]),
                     microsecond=int(hms[3]) * 1000)
    if t < base - timedelta(hours=12):
        t += timedelta(days=1)  # the run crossed midnight
    return t.timestamp() - launch_wall


def run_one(args: argparse.Namespace, k: int, passthrough: list[str], scratch: Path) -> Result:
    compose = ROOT / "compose" / f"{args.behavior}-{k}.toml"
    if not compose.exists():
        raise SystemExit(f"bench_backbone: {compose} does not exist "
                         f"(have: {', '.join(p.stem for p in sorted((ROOT / 'compose').glob('*.toml')))})")
    import tomllib

    run_name = tomllib.loads(compose.read_text())["run"]["name"]
    for i, a in enumerate(passthrough):  # a passed-through run.name override renames the keys
        v = a.split("=", 1)[1] if a.startswith("--set=") else passthrough[i + 1] if a == "--set" and i + 1 < len(passthrough) else ""
        if v.replace(" ", "").startswith("run.name="):
            run_name = v.split("=", 1)[1].strip().strip("'\"")
    out = scratch / f"K{k}" / "run"
    out.parent.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "flowfl.cli", "up", str(compose.relative_to(ROOT)),
           "--steps", str(args.steps), "--out", str(out), "--listen", endpoint, "--no-progress",
           *passthrough]
    res = Result(k, args.behavior, args.steps, cmd, out, os.getloadavg())
    launcher_log = out.parent / "launcher.log"
    world_log = out / "logs" / "world.log"
    processes_json = out / "processes.json"
    world_json = out / "world.json"
    bench_cpu0 = resource.getrusage(resource.RUSAGE_SELF)

    t0 = time.monotonic()
    wall0 = time.time()
    with open(launcher_log, "wb") as lf:
        launcher = subprocess.Popen(cmd, cwd=ROOT, stdout=lf, stderr=subprocess.STDOUT)
    watch = StatusWatch(endpoint, run_name, k, t0, out) if not args.no_status else None
    procs: dict[int, Proc] = {}
    procs[launcher.pid] = Proc("launcher", launcher.pid)
    log_pos = 0
    log_buf = b""
    last_mem = -1e9
    # Memory rounds at evenly spaced steps of the stepping phase (smaps_rollup walks every page
    # table of the process, which is not free with 60 torch-sized processes on a small machine).
    n = max(1, args.mem_samples)
    lo = MEM_FROM_FRACTION * args.steps
    mem_marks = [lo + (0.95 * args.steps - lo) * i / max(1, n - 1) for i in range(n)]
    win_start: float | None = None
    win_end: float | None = None
    interrupted = False
    deadline = t0 + args.timeout

    def in_window() -> bool:
        st = watch.last if watch else {}
        if res.t_world_done is not None or st.get("final"):
            return False
        if st:
            return st.get("step", 0) >= max(1, MEM_FROM_FRACTION * args.steps) and st.get("wall", 0) > 0
        # No status: from 5 s after all robots were up.
        return res.t_up is not None and time.monotonic() - t0 > res.t_up + 5.0

    try:
        while True:
            now = time.monotonic()
            done = launcher.poll() is not None
            # --- the pids
            if res.t_pids is None and processes_json.exists():
                try:
                    pj = json.loads(processes_json.read_text())
                except (OSError, ValueError):
                    pj = None  # being written: next round
                if pj is not None:
                    # The file's own time stamp, not this loop's (up to one interval late).
                    try:
                        res.t_pids = min(now - t0, processes_json.stat().st_mtime - wall0)
                    except OSError:
                        res.t_pids = now - t0
                    for kind in ("router", "world", "template", "viewer-feed", "viewer"):
                        if isinstance(pj.get(kind), int):
                            procs[pj[kind]] = Proc(kind, pj[kind])
                    for rid, pid in pj.get("robots", {}).items():
                        procs[pid] = Proc("robot", pid, int(rid))
                    if len(pj.get("robots", {})) != k:
                        res.notes.append(f"processes.json lists {len(pj.get('robots', {}))} robots, not {k}")
            # --- the world's "N of K robots up" line
            if res.t_up_log is None and world_log.exists():
                try:
                    with open(world_log, "rb") as f:
                        f.seek(log_pos)
                        chunk = f.read()
                except OSError:
                    chunk = b""
                log_pos += len(chunk)
                log_buf += chunk
                *lines, log_buf = log_buf.split(b"\n")
                for raw in lines:
                    m = UP_LINE.match(raw.decode(errors="replace"))
                    if m:
                        res.up_log_n = int(m.group(5))
                        if res.up_log_n >= k:
                            res.t_up_log = _log_time(m.groups()[:4], wall0)
                        else:
                            res.notes.append(f"the world started with only {m.group(5)} of {m.group(6)} "
                                             f"robots (startup timeout) at {_log_time(m.groups()[:4], wall0):.1f} s")
                            res.t_up_log = float("nan")
                        break
            if watch and res.t_up_status is None and watch.t_all_up is not None:
                res.t_up_status = watch.t_all_up
            if res.t_world_done is None and world_json.exists():
                try:
                    res.t_world_done = min(now - t0, world_json.stat().st_mtime - wall0)
                except OSError:
                    res.t_world_done = now - t0
            # --- CPU, every round (cheap), so the last value is at most one interval old
            for p in procs.values():
                p.sample_cpu(now)
            # --- memory, during the stepping phase
            win = in_window()
            if win and win_start is None:
                win_start = now
                for p in procs.values():
                    p.cpu_at_win_start = p.cpu_s
            if win_start is not None and win_end is None and not win:
                win_end = now
                for p in procs.values():
                    p.cpu_at_win_end = p.cpu_s
            step_now = watch.last.get("step", 0) if watch and watch.last else None
            if step_now is not None:  # by step; none after the last mark
                mem_due = win and bool(mem_marks) and step_now >= mem_marks[0]
            else:
                mem_due = win and now - last_mem >= args.mem_interval
            if mem_due:
                last_mem = now
                while mem_marks and step_now is not None and step_now >= mem_marks[0]:
                    mem_marks.pop(0)
                c0 = time.process_time()
                total = 0
                for p in procs.values():
                    m = p.sample_mem()
                    if m:
                        total += m[1]
                res.mem_rounds += 1
                res.mem_cpu_s += time.process_time() - c0
                if total > res.pss_total_peak:
                    res.pss_total_peak = total
                    res.pss_total_step = (watch.last.get("step") if watch else None)
            if done:
                break
            if now > deadline and not interrupted:
                res.notes.append(f"timeout after {args.timeout:.0f} s: stopped the run with SIGINT")
                launcher.send_signal(signal.SIGINT)
                interrupted = True
                deadline = now + 60
            elif now > deadline:
                launcher.kill()
            # Faster once the world is done, so that the robots' last CPU figure is fresh.
            time.sleep(args.cpu_interval / (4 if res.t_world_done is not None else 1))
    except KeyboardInterrupt:
        launcher.send_signal(signal.SIGINT)
        launcher.wait(60)
        raise
    finally:
        if watch:
            watch.close()
    res.code = launcher.wait()
    res.t_end = time.monotonic() - t0
    if win_start is not None:
        if win_end is None:
            win_end = time.monotonic()
            for p in procs.values():
                p.cpu_at_win_end = p.cpu_s
        res.win_wall = win_end - win_start
    res.procs = list(procs.values())
    if world_json.exists():
        try:
            res.world = json.loads(world_json.read_text())
        except ValueError:
            res.notes.append("world.json is not valid JSON")
    bench_cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    res.bench_cpu_s = (bench_cpu1.ru_utime + bench_cpu1.ru_stime) - (bench_cpu0.ru_utime + bench_cpu0.ru_stime)
    # --- robots that died early
    try:
        for m in EXIT_LINE.finditer(launcher_log.read_text(errors="replace")):
            res.exits[int(m.group(1))] = int(m.group(2))
    except OSError:
        pass
    if res.t_world_done is not None:
        res.early_gone = sorted(p.rid for p in res.procs
                                if p.kind == "robot" and p.gone_at is not None
                                and p.gone_at - t0 < res.t_world_done - 0.5)
    if res.world and res.world.get("membership"):
        downs = [(s, r) for s, r, what in res.world["membership"] if what == "down"]
        if downs:
            res.notes.append("the world saw robots go down: "
                             + ", ".join(f"robot {r} at step {s}" for s, r in downs[:10])
                             + (" ..." if len(downs) > 10 else ""))
    if watch and watch.error:
        res.notes.append(watch.error)
    return res


# ---------------------------------------------------------------------------- report


def _f(v: float | None, fmt: str = ".1f", none: str = "-") -> str:
    return none if v is None or v != v else format(v, fmt)


def report(res: Result, nproc: int) -> str:
    mib = 1024.0
    lines = []
    w = res.world or {}
    lines.append("")
    lines.append(f"=== K={res.k}  {res.behavior}  {res.steps} steps  (flowfl up exit code {res.code})")
    lines.append("command: " + " ".join(res.cmd))
    lines.append(f"machine: nproc {nproc}, load average at start "
                 + " ".join(f"{x:.2f}" for x in res.loadavg) + f", MemTotal {meminfo_total_gib():.1f} GiB")
    up_src = []
    if res.t_up_log is not None and res.t_up_log == res.t_up_log:
        up_src.append(f"world log {res.t_up_log:.2f} s")
    if res.t_up_status is not None:
        up_src.append(f"status live=={res.k} {res.t_up_status:.2f} s")
    lines.append(f"start-up: robot pids known after {_f(res.t_pids, '.2f')} s; all {res.k} robots up after "
                 f"{_f(res.t_up, '.2f')} s" + (f" ({'; '.join(up_src)})" if up_src else " (never)"))
    if w:
        sps = w.get("steps_per_s", 0.0)
        lines.append(f"stepping: {w.get('steps')} steps in {w.get('wall_s', 0):.1f} s wall = {sps:.1f} steps/s "
                     f"= {sps / 10:.2f}x real time; missed answers {w.get('missed_answers')}, "
                     f"late commands {w.get('late_commands')}, live at end {len(w.get('live_at_end', []))}/{res.k}")
    else:
        lines.append("stepping: no world.json (the world did not finish)")
    lines.append(f"wall: run ended {_f(res.t_end, '.1f')} s after launch (world.json at {_f(res.t_world_done, '.1f')} s); "
                 f"memory sampled {res.mem_rounds} times over {res.win_wall:.1f} s of stepping")
    lines.append("")
    hdr = f"{'process':<15}{'n':>4}{'CPU s':>10}{'CPU% step':>11}{'RSS MiB':>10}{'PSS MiB':>10}"
    lines.append(hdr)
    lines.append("-" * len(hdr))

    def share(p: Proc) -> float | None:
        if res.win_wall <= 0 or p.cpu_at_win_start is None or p.cpu_at_win_end is None:
            return None
        return 100.0 * (p.cpu_at_win_end - p.cpu_at_win_start) / res.win_wall

    def row(name: str, n: int, cpu, pct, rss, pss) -> None:
        lines.append(f"{name:<15}{n:>4}{_f(cpu, '.1f'):>10}{_f(pct, '.0f'):>11}"
                     f"{_f(rss, '.0f'):>10}{_f(pss, '.0f'):>10}")

    by_kind: dict[str, list[Proc]] = {}
    for p in res.procs:
        by_kind.setdefault(p.kind, []).append(p)
    total_cpu = total_pct = 0.0
    for kind in KIND_ORDER:
        for p in by_kind.get(kind, []):
            pct = share(p)
            total_cpu += p.cpu_s or 0.0
            total_pct += pct or 0.0
            row(kind, 1, p.cpu_s, pct, p.rss_peak / mib if p.mem_samples else None,
                p.pss_peak / mib if p.mem_samples else None)
    robots = by_kind.get("robot", [])
    if robots:
        cpus = [p.cpu_s or 0.0 for p in robots]
        pcts = [share(p) or 0.0 for p in robots]
        sampled = [p for p in robots if p.mem_samples]
        rss = [p.rss_peak / mib for p in sampled]
        pss = [p.pss_peak / mib for p in sampled]
        n = len(robots)
        total_cpu += sum(cpus)
        total_pct += sum(pcts)
        row("robots total", n, sum(cpus), sum(pcts), sum(rss) if rss else None, sum(pss) if pss else None)
        row("robots mean", n, sum(cpus) / n, sum(pcts) / n, sum(rss) / len(rss) if rss else None,
            sum(pss) / len(pss) if pss else None)
        row("robots max", n, max(cpus), max(pcts), max(rss) if rss else None, max(pss) if pss else None)
        if len(sampled) < n:
            lines.append(f"  ({n - len(sampled)} robots had no memory sample during stepping)")
    lines.append("-" * len(hdr))
    lines.append(f"{'all':<15}{len(res.procs):>4}{total_cpu:>10.1f}{total_pct:>11.0f}"
                 f"{'':>10}{res.pss_total_peak / mib:>10.0f}   (PSS: largest simultaneous sum, "
                 f"{res.pss_total_peak / 2**20:.2f} GiB, at step {res.pss_total_step})")
    lines.append(f"(CPU% step: share of one core during the stepping phase, {nproc * 100}% = all cores; "
                 f"per-process memory rows are each process's own peak; this tool used {res.bench_cpu_s:.1f} CPU s, "
                 f"{res.mem_cpu_s:.1f} s of it reading smaps_rollup)")
    if res.early_gone:
        lines.append("robots that exited before the world finished: "
                     + ", ".join(f"{r} (code {res.exits.get(r, '?')})" for r in res.early_gone))
    elif res.exits:
        lines.append("robots that exited with a non-zero code: "
                     + ", ".join(f"{r} ({c})" for r, c in sorted(res.exits.items())))
    for n in res.notes:
        lines.append("note: " + n)
    return "\n".join(lines)


def summary(res: Result) -> str:
    w = res.world or {}
    sps = w.get("steps_per_s")
    extra = ""
    if res.early_gone:
        extra = f", {len(res.early_gone)} robots died early"
    if not w:
        extra += ", world did not finish"
    return (f"K={res.k}: up in {_f(res.t_up)} s, "
            + (f"{sps:.1f} steps/s ({sps / 10:.1f}x real time)" if sps is not None else "no steps/s")
            + f", PSS total {res.pss_total_peak / 2**20:.2f} GiB{extra}")


# ---------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    passthrough: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, passthrough = argv[:i], argv[i + 1:]
    ap = argparse.ArgumentParser(
        prog="python -m tools.bench_backbone", allow_abbrev=False,
        description=__doc__.splitlines()[0],
        epilog="Unknown arguments (and all after a lone --) are passed through to `flowfl up`.")
    ap.add_argument("--robots", default="15,60", help="comma-separated K values (default 15,60)")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--behavior", default="avoidance", help="compose/<behavior>-<K>.toml")
    ap.add_argument("--repeat", type=int, default=1, help="runs per K (default 1)")
    ap.add_argument("--cpu-interval", type=float, default=0.25, help="seconds between CPU samples")
    ap.add_argument("--mem-samples", type=int, default=10,
                    help="memory rounds, at evenly spaced steps from 10%% to 95%% of the run (default 10)")
    ap.add_argument("--mem-interval", type=float, default=5.0,
                    help="seconds between memory rounds when there is no world status (--no-status)")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds before a run is stopped")
    ap.add_argument("--no-status", action="store_true", help="do not subscribe to the world's status")
    ap.add_argument("--keep", action="store_true", help="keep the run directories")
    ap.add_argument("--scratch", type=Path, help="where run directories go (default a temp dir)")
    args, unknown = ap.parse_known_args(argv)
    passthrough = unknown + passthrough
    try:
        ks = [int(x) for x in args.robots.split(",") if x.strip()]
    except ValueError:
        ap.error(f"--robots {args.robots!r}: expected e.g. 15,60")
    try:
        nproc = len(os.sched_getaffinity(0))
    except AttributeError:
        nproc = os.cpu_count() or 1
    scratch = args.scratch or Path(tempfile.mkdtemp(prefix="bench-backbone-"))
    scratch.mkdir(parents=True, exist_ok=True)
    results: list[Result] = []
    failed = False
    try:
        for k in ks:
            for rep in range(args.repeat):
                sub = scratch / (f"rep{rep}" if args.repeat > 1 else ".")
                print(f"[bench_backbone] K={k}{f' run {rep + 1}/{args.repeat}' if args.repeat > 1 else ''}: "
                      f"running {args.steps} steps ...", file=sys.stderr, flush=True)
                res = run_one(args, k, passthrough, sub)
                results.append(res)
                print(report(res, nproc), flush=True)
                if res.code != 0 or not res.world:
                    failed = True
                    print(f"(run directory kept: {res.out}; launcher log {res.out.parent / 'launcher.log'})")
    finally:
        if not args.keep and not failed and args.scratch is None:
            shutil.rmtree(scratch, ignore_errors=True)
        elif results:
            print(f"\nrun directories: {scratch}")
    print("\nsummary")
    for res in results:
        print(summary(res))
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
