"""A benchmarked run's figures: as JSON-able data (`measure`), and as text (`report`, `summary`, `format_measure`)."""

from __future__ import annotations

import json

from flowfl.bench.epoch import learning_figures
from flowfl.bench.procfs import Proc, meminfo_total_gib, thread_cpu
from flowfl.bench.watch import Result

#: Kinds of process reported one row each, in this order (the robots follow, summed).
KIND_ORDER = ("router", "world", "template", "launcher", "viewer-feed", "viewer")
#: Simulated seconds per control step (world/sim.py DT).
STEP_S = 0.1


def fmt(v: float | None, spec: str = ".1f", none: str = "-") -> str:
    """`v` formatted by `spec`, or `none` for None and NaN."""
    return none if v is None or v != v else format(v, spec)


# ---------------------------------------------------------------------------- text


def report(res: Result, nproc: int) -> str:
    """The table of one run: start-up, stepping, and CPU and memory per process."""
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
    lines.append(f"start-up: robot pids known after {fmt(res.t_pids, '.2f')} s; all {res.k} robots up after "
                 f"{fmt(res.t_up, '.2f')} s" + (f" ({'; '.join(up_src)})" if up_src else " (never)"))
    if w:
        sps = w.get("steps_per_s", 0.0)
        lines.append(f"stepping: {w.get('steps')} steps in {w.get('wall_s', 0):.1f} s wall = {sps:.1f} steps/s "
                     f"= {sps / 10:.2f}x real time; missed answers {w.get('missed_answers')}, "
                     f"late commands {w.get('late_commands')}, live at end {len(w.get('live_at_end', []))}/{res.k}")
    else:
        lines.append("stepping: no world.json (the world did not finish)")
    lines.append(f"wall: run ended {fmt(res.t_end, '.1f')} s after launch (world.json at {fmt(res.t_world_done, '.1f')} s); "
                 f"memory sampled {res.mem_rounds} times over {res.win_wall:.1f} s of stepping")
    lines.append("")
    hdr = f"{'process':<15}{'n':>4}{'CPU s':>10}{'CPU% step':>11}{'RSS MiB':>10}{'PSS MiB':>10}"
    lines.append(hdr)
    lines.append("-" * len(hdr))

    def pct(p: Proc) -> float | None:
        if res.win_wall <= 0 or p.cpu_at_win_start is None or p.cpu_at_win_end is None:
            return None
        return 100.0 * (p.cpu_at_win_end - p.cpu_at_win_start) / res.win_wall

    def row(name: str, n: int, cpu, pct, rss, pss) -> None:
        lines.append(f"{name:<15}{n:>4}{fmt(cpu, '.1f'):>10}{fmt(pct, '.0f'):>11}"
                     f"{fmt(rss, '.0f'):>10}{fmt(pss, '.0f'):>10}")

    by_kind: dict[str, list[Proc]] = {}
    for p in res.procs:
        by_kind.setdefault(p.kind, []).append(p)
    total_cpu = total_pct = 0.0
    for kind in KIND_ORDER:
        for p in by_kind.get(kind, []):
            share = pct(p)
            total_cpu += p.cpu_s or 0.0
            total_pct += share or 0.0
            row(kind, 1, p.cpu_s, share, p.rss_peak / mib if p.mem_samples else None,
                p.pss_peak / mib if p.mem_samples else None)
    robots = by_kind.get("robot", [])
    if robots:
        cpus = [p.cpu_s or 0.0 for p in robots]
        pcts = [pct(p) or 0.0 for p in robots]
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
    """One line of one run: start-up, steps per second, total PSS."""
    w = res.world or {}
    sps = w.get("steps_per_s")
    extra = ""
    if res.early_gone:
        extra = f", {len(res.early_gone)} robots died early"
    if not w:
        extra += ", world did not finish"
    return (f"K={res.k}: up in {fmt(res.t_up)} s, "
            + (f"{sps:.1f} steps/s ({sps / 10:.1f}x real time)" if sps is not None else "no steps/s")
            + f", PSS total {res.pss_total_peak / 2**20:.2f} GiB{extra}")


def format_measure(m: dict) -> str:
    """The `flowfl bench` lines of one run (after `report`'s table)."""
    z = m["zenoh"]
    lines = [f"simulated seconds per wall second: {fmt(m['sim_s_per_wall_s'], '.2f')} "
             f"({fmt(m['steps_per_s'], '.1f')} steps/s)"]
    tcp = z.get("router_tcp")
    lines.append(f"zenoh per step: {z['messages_per_step']:.1f} messages (views {z['views_per_step']:.1f}, "
                 f"commands {z['commands_per_step']:.1f}, status {z['status_per_step']:.2f}); "
                 + (f"router TCP {tcp['bytes_in'] / 1024:.1f} KiB in + {tcp['bytes_out'] / 1024:.1f} KiB out "
                    f"({tcp['segments_in'] + tcp['segments_out']:.0f} segments, {tcp['connections']} connections, "
                    f"over {tcp['steps']} steps)" if tcp else z.get("router_tcp_note", "")))
    lines.append(f"radio per step: {z['radio_broadcasts_per_step']:.2f} broadcasts, "
                 f"{z['radio_deliveries_per_step']:.2f} deliveries, {z['radio_bytes_sent_per_step'] / 1024:.1f} KiB "
                 f"sent, {z['radio_bytes_received_per_step'] / 1024:.1f} KiB received by the robots (payload bytes per "
                 f"packet; identical payloads in one view cross the router once)")
    threads = {kind: row["cores_while_stepping_by_thread"] for kind, row in m["processes"].items()
               if "cores_while_stepping_by_thread" in row}
    if threads:
        lines.append("cores while stepping, by thread (main / Zenoh's runtime / other Python threads): " + "; ".join(
            f"{kind} {t['main']:.2f} / {t['zenoh']:.2f} / {t['other']:.2f}" for kind, t in threads.items()))
    wt = m.get("world_step_ms")
    if wt:
        lines.append("world step loop per step (wall / CPU ms): " + ", ".join(
            f"{phase} {v['wall']:.2f}/{v['cpu']:.2f}" for phase, v in wt.items())
            + " (collect: waiting for the robots' answers and decoding them)")
    main = z.get("robot_main_us_per_step")
    if main:
        lines.append("robot main thread CPU per step: " + ", ".join(
            f"{part} {us:.0f} us" for part, us in main.items() if part != "total")
            + f"; {main['total']:.0f} us in all (thread CPU time, the learner's thread and Zenoh's not included)")
    sig = z.get("robot_signing_per_step")
    if sig:
        share = f" ({100 * sig['cpu_us'] / main['total']:.1f}% of the main thread's)" if main else ""
        lines.append(f"signed entries per robot per step: {sig['signed']:.3f} signed, {sig['verified']:.3f} "
                     f"checked, {sig['cpu_us']:.1f} us CPU{share}")
    ln = m["learning"]
    if ln is None:
        lines.append("learning: off")
    elif "note" in ln:
        lines.append("learning: " + ln["note"])
    else:
        ew = ln["epoch_wall"]
        lines.append(f"learning: {ln['rounds_completed']} rounds, {ln['local_epochs']} local epochs; an epoch lasts "
                     f"{fmt(ln['epoch_steps_median'], '.0f')} steps (epoch_steps {ln['epoch_steps_config']}) on "
                     f"{fmt(ln['samples_per_epoch_median'], '.0f')} samples; "
                     + (f"timed here: {ew['median_ms']:.1f} ms (first {ew['first_ms']:.0f} ms, {ew['samples']} samples)"
                        if "median_ms" in ew else ew.get("note", "")))
        if ln["barrier_by_hop_diameter"]:
            lines.append("barrier time by hop diameter: " + "; ".join(
                f"diameter {d}: mean {v['mean_steps']:.1f} steps, max {v['max_steps']} ({v['learner_rounds']} learner-rounds)"
                for d, v in ln["barrier_by_hop_diameter"].items()))
    return "\n".join(lines)


# ---------------------------------------------------------------------------- JSON-able figures


def measure(res: Result) -> dict:
    """Everything `flowfl bench` reports about one run, as plain JSON-able data."""
    w = res.world or {}
    steps = int(w.get("steps", 0) or 0)
    sps = w.get("steps_per_s")
    return {
        "k": res.k, "behavior": res.behavior, "steps": res.steps, "exit_code": res.code,
        "command": res.cmd, "run_dir": str(res.out),
        "load_average_at_start": list(res.loadavg),
        "steps_per_s": sps,
        "sim_s_per_wall_s": sps * STEP_S if sps is not None else None,
        "stepping_wall_s": w.get("wall_s"),
        "missed_answers": w.get("missed_answers"),
        "startup": {"pids_known_s": res.t_pids, "all_up_s": res.t_up,
                    "world_done_s": res.t_world_done, "run_ended_s": res.t_end},
        "processes": _kind_rows(res),
        "zenoh": _messages(res, steps),
        "world_step_ms": {phase: {"wall": v["wall"] / steps * 1e3, "cpu": v["cpu"] / steps * 1e3}
                          for phase, v in (w.get("step_time_s") or {}).items()} if steps else None,
        "learning": learning_figures(res.out),
        "robots_exited_early": res.early_gone,
        "notes": res.notes,
    }


def _share(res: Result, p: Proc) -> float | None:
    """The cores `p` used during the stepping window (None without a window)."""
    if res.win_wall <= 0 or p.cpu_at_win_start is None or p.cpu_at_win_end is None:
        return None
    return (p.cpu_at_win_end - p.cpu_at_win_start) / res.win_wall


def _kind_rows(res: Result) -> dict[str, dict]:
    """CPU and memory per process kind, robots summed, and the run's total."""
    rows: dict[str, dict] = {}
    for p in res.procs:
        r = rows.setdefault(p.kind, {"n": 0, "cpu_s": 0.0, "cores_while_stepping": 0.0, "rss_mib": 0.0,
                                     "pss_mib": 0.0, "mem_sampled": 0})
        r["n"] += 1
        r["cpu_s"] += p.cpu_s or 0.0
        r["cores_while_stepping"] += _share(res, p) or 0.0
        if res.win_wall > 0 and p.threads_at_win_start and p.threads_at_win_end:
            by = r.setdefault("cores_while_stepping_by_thread", {"main": 0.0, "zenoh": 0.0, "other": 0.0})
            for role, cpu in thread_cpu(p.threads_at_win_start, p.threads_at_win_end).items():
                by[role] += cpu / res.win_wall
        if p.mem_samples:
            r["rss_mib"] += p.rss_peak / 1024.0
            r["pss_mib"] += p.pss_peak / 1024.0
            r["mem_sampled"] += 1
    if "robot" in rows:
        rows["robot"]["pss_mib_per_robot"] = rows["robot"]["pss_mib"] / max(1, rows["robot"]["mem_sampled"])
        rows["robot"]["cpu_s_per_robot"] = rows["robot"]["cpu_s"] / rows["robot"]["n"]
    rows["total"] = {"n": len(res.procs), "cpu_s": sum(r["cpu_s"] for r in rows.values()),
                     "cores_while_stepping": sum(r["cores_while_stepping"] for r in rows.values()),
                     "pss_mib": res.pss_total_peak / 1024.0, "pss_gib": res.pss_total_peak / 2**20,
                     "pss_note": "largest simultaneous sum over all processes"}
    return rows


def _messages(res: Result, steps: int) -> dict:
    """Zenoh messages and bytes per step: the robots' own counters, the world's radio, the router's TCP."""
    agents = []
    for path in sorted((res.out / "agents").glob("robot-*.json")):
        try:
            d = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(d, dict):
            agents.append(d)
    n = max(1, steps)

    def total(key: str) -> int:
        return sum(int(a.get(key, 0) or 0) for a in agents)

    views_in = total("views") + total("resent") + total("skipped")
    radio = ((res.world or {}).get("radio") or {}).get("total") or {}
    out = {
        "robots_reporting": len(agents),
        "views_per_step": views_in / n,
        "commands_per_step": total("commands") / n,
        "status_per_step": res.statuses / n,
        "messages_per_step": (views_in + total("commands") + res.statuses) / n,
        "messages_note": "views the robots received + commands they sent (agents/*.json) + world statuses "
                         "this tool received; liveliness and config queries not counted",
        "radio_broadcasts_per_step": radio.get("broadcast", 0) / n,
        "radio_deliveries_per_step": radio.get("delivered", 0) / n,
        "radio_bytes_sent_per_step": total("bytes_out") / n,
        "radio_bytes_received_per_step": total("bytes_in") / n,
        "router_tcp": res.traffic.per_step() if res.traffic else None,
        "robot_main_us_per_step": _main_cpu(agents),
        "robot_signing_per_step": _signing(agents),
    }
    if out["router_tcp"] is None:
        out["router_tcp_note"] = ("no `ss` (iproute2) to read the router's TCP counters" if res.traffic and
                                  res.traffic.unavailable else "too few samples of the router's TCP counters")
    else:
        t = out["router_tcp"]
        out["bytes_per_step"] = t["bytes_in"] + t["bytes_out"]
    return out


def _signing(agents: list[dict]) -> dict[str, float] | None:
    """Signatures made and checked per robot per view answered, and their thread CPU in us
    (agents' `signing`; None in a run without signed entries)."""
    views = sum(int(a.get("views", 0) or 0) for a in agents if isinstance(a.get("signing"), dict))
    rows = [a["signing"] for a in agents if isinstance(a.get("signing"), dict)]
    if not views or not any(r.get("signed") or r.get("verified") for r in rows):
        return None
    return {"signed": sum(float(r.get("signed", 0)) for r in rows) / views,
            "verified": sum(float(r.get("verified", 0)) for r in rows) / views,
            "cpu_us": sum(float(r.get("cpu_s", 0.0)) for r in rows) / views * 1e6}


def _main_cpu(agents: list[dict]) -> dict[str, float] | None:
    """A robot main thread's CPU per view answered, by part of its loop (agents' `main_cpu_s`), in us."""
    parts: dict[str, float] = {}
    views = 0
    for a in agents:
        cpu = a.get("main_cpu_s")
        if not isinstance(cpu, dict) or not a.get("views"):
            continue
        views += int(a["views"])
        for part, s in cpu.items():
            parts[part] = parts.get(part, 0.0) + float(s)
    if not views:
        return None
    out = {part: s / views * 1e6 for part, s in parts.items()}
    out["total"] = sum(out.values())
    return out
