"""Profile a live run with py-spy: where the world's and a few robots' CPU time goes.

    python -m tools.profile_run [--robots 60] [--steps 3000] [--duration 20] [--sample 3]
                                [--out DIR] [FLOWFL-UP-ARGS...]

Starts `flowfl up compose/avoidance-<K>.toml` with Flow-FL on (quota 20, q_F 0.2, lockstep;
override with `--set ...`), waits until the world is stepping, then samples the world and
`--sample` robots with `py-spy record --format raw` for `--duration` seconds at once. Each
process's samples are grouped by the first frame (from the leaf up) that falls in a known part
of the step (Zenoh, msgpack, codec, stigmergy, radio, views, controller, recorder, training,
...), and the table gives the share of samples per part. Samples of threads that are waiting
(idle) are left out by py-spy, so the shares are of the CPU the process used. Raw stacks are
kept in DIR (`<process>.txt`) for a flame graph (e.g. `py-spy`'s own svg, or speedscope).

Needs py-spy (`pip install py-spy`) and the right to ptrace the run's processes (root, or
`kernel.yama.ptrace_scope = 0`).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: (part, substrings of a frame "function (file:line)"), matched from the leaf frame upwards.
PARTS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("training (torch)", ("torch/", "flowfl/learning/training.py", "flowfl/learning/model.py")),
    ("msgpack", ("msgpack",)),
    ("codec", ("flowfl/wire/codec",)),  # codec.py and the codec_*.py it gathers
    ("stigmergy merge", ("flowfl/learning/stigmergy.py",)),
    ("validation", ("flowfl/learning/entry_checks.py", "flowfl/learning/update_check.py")),
    ("fedavg", ("flowfl/learning/fedavg.py",)),
    ("barrier / board", ("flowfl/learning/stigmergy_board.py", "flowfl/learning/barrier.py")),
    ("scheduling", ("flowfl/learning/scheduling.py", "agent/tiers.py")),
    ("radio", ("world/radio.py",)),
    ("recorder", ("agent/recorder.py",)),
    ("controller", ("agent/controllers.py",)),
    ("viewer", ("flowfl/viewer/robot.py", "flowfl/viewer/", "rerun")),
    ("world: views and pairs", ("world/sim.py", "world/sight.py")),
    ("world: physics", ("pymunk",)),
    ("writers", ("flowfl/rundir/",)),
    ("zenoh", ("zenoh", "flowfl/wire/transport.py")),
    ("world: step loop", ("world/main.py", "world/step.py", "world/server_relay.py")),
    ("robot: step loop", ("agent/main.py", "agent/robot.py", "agent/participant.py")),
    ("numpy", ("numpy/",)),
    ("threading / queue", ("threading.py", "queue.py")),
)


def part_of(frames: list[str]) -> str:
    """The part of the step a sampled stack (leaf first) belongs to."""
    for frame in frames:
        for part, needles in PARTS:
            if any(n in frame for n in needles):
                return part
    return "other"


def summarize(raw: Path) -> tuple[Counter, int]:
    """Samples per part in one py-spy raw (collapsed) file: `frame;frame;... count` per line."""
    parts: Counter = Counter()
    total = 0
    for line in raw.read_text(errors="replace").splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        n = int(count)
        frames = stack.split(";")[::-1]  # leaf first
        parts[part_of(frames)] += n
        total += n
    return parts, total


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", type=int, default=60)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--duration", type=float, default=20.0, help="seconds of sampling")
    ap.add_argument("--sample", type=int, default=3, help="how many robots to sample")
    ap.add_argument("--rate", type=int, default=200, help="py-spy samples per second")
    ap.add_argument("--out", type=Path, default=None, help="keep the raw stacks here")
    ap.add_argument("--gil", action="store_true",
                    help="only sample threads that hold the GIL (Python work, without waits py-spy counts as active)")
    args, extra = ap.parse_known_args(argv)
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if not Path(spy).exists():
        print("py-spy is not installed: pip install py-spy", file=sys.stderr)
        return 2
    out = args.out or Path(tempfile.mkdtemp(prefix="flowfl-profile-"))
    out.mkdir(parents=True, exist_ok=True)
    run_dir = out / "run"
    cfg = ROOT / "compose" / f"avoidance-{args.robots}.toml"
    if not cfg.exists():
        cfg = ROOT / "compose" / "avoidance-15.toml"
        extra = ["--set", f"run.robots={args.robots}", *extra]
    cmd = [sys.executable, "-m", "flowfl.cli", "up", str(cfg), "--steps", str(args.steps), "--out", str(run_dir),
           "--no-progress", "--set", "learning.mode=flowfl", "--set", "learning.quota=20",
           "--set", "learning.q_f=0.2", *extra]
    print("running:", " ".join(cmd[2:]), flush=True)
    up = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    try:
        procs = wait_for_robots(run_dir, args.robots, up)
        time.sleep(3.0)  # past start-up: the robots are stepping and soon training
        targets = {"world": procs["world"]}
        robots = procs["robots"]
        for rid in sorted(robots, key=int)[: args.sample]:
            targets[f"robot-{rid}"] = robots[rid]
        spies = {name: subprocess.Popen([spy, "record", "--pid", str(pid), "--duration", str(int(args.duration)),
                                         "--rate", str(args.rate), "--format", "raw", "--nonblocking", *(["--gil"] if args.gil else []),
                                         "--output", str(out / f"{name}.txt")],
                                        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
                 for name, pid in targets.items()}
        for name, p in spies.items():
            _, err = p.communicate(timeout=args.duration + 60)
            if p.returncode != 0:
                print(f"py-spy on {name} failed: {err.decode(errors='replace').strip()[-300:]}", file=sys.stderr)
        up.wait(timeout=3600)
    finally:
        if up.poll() is None:
            up.terminate()
            up.wait(60)
    print(f"\nK = {args.robots}, Flow-FL on; {args.duration:.0f} s of samples at {args.rate}/s; raw stacks in {out}\n")
    rows = {}
    for name in targets:
        raw = out / f"{name}.txt"
        if raw.exists():
            rows[name] = summarize(raw)
    names = list(rows)
    all_parts = sorted({p for parts, _ in rows.values() for p in parts},
                       key=lambda p: -sum(rows[n][0][p] / max(rows[n][1], 1) for n in names))
    print("| part | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for p in all_parts:
        print(f"| {p} | " + " | ".join(f"{100 * rows[n][0][p] / max(rows[n][1], 1):.1f}%" for n in names) + " |")
    print("| samples | " + " | ".join(str(rows[n][1]) for n in names) + " |")
    world = run_dir / "world.json"
    if world.exists():
        w = json.loads(world.read_text())
        print(f"\nworld: {w['steps']} steps in {w['wall_s']:.1f} s ({w['steps_per_s']:.1f} steps/s, "
              f"{w['steps_per_s'] / 10:.1f}x real time)")
    return 0


def wait_for_robots(run_dir: Path, k: int, up: subprocess.Popen, timeout_s: float = 180.0) -> dict:
    """The run's processes.json once all K robots have a pid."""
    t_end = time.monotonic() + timeout_s
    path = run_dir / "processes.json"
    while time.monotonic() < t_end:
        if up.poll() is not None:
            raise SystemExit(f"flowfl up exited with code {up.returncode} before its robots were up "
                             f"(see {run_dir / 'logs'})")
        try:
            procs = json.loads(path.read_text())
            if len(procs.get("robots", {})) >= k and procs.get("world"):
                return procs
        except (OSError, ValueError):
            pass
        time.sleep(0.2)
    raise SystemExit(f"the robots of {run_dir} were not all up within {timeout_s:.0f} s")


if __name__ == "__main__":
    raise SystemExit(main())
