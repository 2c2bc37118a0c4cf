"""`flowfl robustness`: every insider attack against every aggregation rule, on recorded datasets.

The grid: datasets (default avoidance-15 and flocking-15, recorded by `flowfl up` like the paper
sweep's) x aggregation rules (`[learning] aggregate`: fedavg, median, trimmed_mean, clip, balance)
x attacks (`[attack] kind`, `flowfl.learning.attacks`) x attackers (1 and 3 of the K robots, drawn
by `[attack] fraction`), plus the clean run of every rule, at (q_F, quota) = (0.2, 20), the paper's
setting with 3 learners a round, and for `WIDE_RULES` at (0.6, 60), 9 learners a round (`SETTINGS`;
FedAvg there at 3 attackers only).
Each cell is a `flowfl replay` of the dataset with the delta model in serverless Flow-FL at its
setting with the cell's `--set`s, then `flowfl evaluate` on the dataset's test period. Cells are independent and run `-j`
at a time; a cell is done when its `eval/eval.json` exists, so an interrupted run resumes.

Two more kinds of evidence go in the report:

- forgeries: a replay with `[learning] sign_entries` and, every `FORGE_EVERY` steps, entries forged
  by robot 0 (another writer's update, a tampered value, another run's entry, a drop and a ready
  mark signed by the wrong robot) put on the radio; compared with the same signed replay without
  them: the final model and rounds must be the same bytes;
- live: each attack in a real run (`flowfl up compose/smoke.toml`, 6 robot processes, robot 2
  attacking) and its `flowfl replay`: the rounds and final model must be the same bytes.

Layout: OUT/q<q_F>-<quota>/<dataset>/<rule>/<attack>-<m>of<K>/ (clean: .../<rule>/clean/),
OUT/forge/, OUT/live/<attack>/. The report (`reports/robustness/report.md`, `flowfl.experiments.robustness_report`,
which also holds the command) reads only what the cells left.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flowfl import jsonio, rundir
from flowfl.config import ATTACK_KINDS, STIGMERGY_ATTACKS
from flowfl.errors import FlowflError
from flowfl.experiments import runner, status
from flowfl.learning import reputation

log = logging.getLogger("flowfl.robustness")

RULES = ("fedavg", "median", "trimmed_mean", "clip", "balance")
ATTACKS = tuple(k for k in ATTACK_KINDS if k != "none")
DATASETS = ("avoidance-15", "flocking-15")
ATTACKERS = (1, 3)
#: (q_F, quota) of the cells: the paper's (0.2, 20), three learners a round at K = 15, and (0.6, 60),
#: nine a round, the first of the paper's settings whose round always has an honest majority
#: when 3 of 15 robots attack (`honest_majority`).
SETTINGS = ((0.2, 20), (0.6, 60))
PAPER_SETTING = SETTINGS[0]
#: The rules run at the wider settings: the median, the simplest rule that an honest majority of
#: a round's learners makes safe, at every attacker count; and FedAvg, the undefended reference,
#: at the largest count only (what the wider quorum alone does against the most attackers).
WIDE_RULES = ("fedavg", "median")
WIDE_REFERENCE = "fedavg"
MODEL = "delta"
FORGE_EVERY = 2500
LIVE_CONFIG = "smoke"
LIVE_STEPS = 3000
LIVE_ATTACKER = 2
#: Targets of the report (the issue's): ADE within this factor of the clean run, clean cost below.
WITHIN = 1.10
CLEAN_COST = 0.03


@dataclass(frozen=True)
class Cell:
    dataset: str
    rule: str
    attack: str  # "none": the clean run
    attackers: int
    setting: tuple[float, int] = PAPER_SETTING

    @property
    def name(self) -> str:
        return "clean" if self.attack == "none" else f"{self.attack}-{self.attackers}of{self.k}"

    @property
    def k(self) -> int:
        return int(self.dataset.rsplit("-", 1)[1])

    @property
    def setting_name(self) -> str:
        return f"q{self.setting[0]}-{self.setting[1]}"

    @property
    def key(self) -> tuple:
        """What identifies the cell in results.json (`row`)."""
        return (self.setting_name, self.dataset, self.rule, self.attack, self.attackers)

    def dir(self, out: Path) -> Path:
        return out / self.setting_name / self.dataset / self.rule / self.name

    def sets(self) -> list[str]:
        s = [f"learning.aggregate={self.rule}"]
        if self.attack != "none":
            s += [f"attack.kind={self.attack}", f"attack.fraction={self.attackers / self.k!r}"]
        return s


def grid(datasets=DATASETS, rules=RULES, attacks=ATTACKS, counts=ATTACKERS, settings=SETTINGS) -> list[Cell]:
    """Every cell, the most telling first: the clean runs, the wider settings (`WIDE_RULES`, the
    reference at the largest count only), then the paper's setting; 3 attackers before 1."""
    def rules_at(s, m) -> list[str]:
        if s == PAPER_SETTING:
            return list(rules)
        return [r for r in rules if r in WIDE_RULES and (r != WIDE_REFERENCE or m == max(counts))]
    order = sorted(settings, key=lambda s: s == PAPER_SETTING)
    cells = [Cell(d, r, "none", 0, s) for s in settings for d in datasets for r in rules_at(s, max(counts))]
    for s in order:
        cells += [Cell(d, r, a, m, s) for m in sorted(counts, reverse=True) for d in datasets for a in attacks
                  for r in rules_at(s, m)]
    return cells


def honest_majority(k: int, q_f: float, m: int) -> bool:
    """Whether every round has more honest learners than attackers when m of k robots attack:
    a round has round(q_F * k) learners, of whom at most m attack."""
    from flowfl.learning.barrier import quorum_for

    return quorum_for(q_f, k) > 2 * m


def no_majority_share(k: int, q_f: float, m: int) -> float:
    """The share of rounds whose learners are at least half attackers if a round's round(q_F * k)
    learners were drawn at random from k robots of which m attack (hypergeometric)."""
    from math import comb

    from flowfl.learning.barrier import quorum_for

    n = quorum_for(q_f, k)
    return sum(comb(m, x) * comb(k - m, n - x) for x in range(0, min(m, n) + 1) if 2 * x >= n) / comb(k, n)


def dataset_digest(path: Path) -> str:
    """sha256 (16 hex digits) of what a replay reads of a recorded dataset: trajectories and comm graph."""
    import hashlib

    h = hashlib.sha256()
    for name in (rundir.TRAJECTORIES, rundir.COMM_GRAPH):
        with open(path / name, "rb") as f:
            while chunk := f.read(1 << 22):
                h.update(chunk)
    return h.hexdigest()[:16]


def _flowfl(*args: str) -> list[str]:
    return [sys.executable, "-m", "flowfl.cli", *args]


def run_cell(cell: Cell, datasets: Path, out: Path, stall_s: float | None = runner.STALL_S) -> dict:
    """Replay and evaluate one cell (skipped if done); return its result row. A command of it that
    writes nothing for `stall_s` is killed as hung (`_check`)."""
    d = cell.dir(out)
    ev = d / "eval" / "eval.json"
    if not ev.exists():
        q_f, quota = cell.setting
        cmd = _flowfl("replay", str(datasets / cell.dataset), "--mode", "flowfl", "--q-f", str(q_f), "--quota",
                      str(quota), "--model", MODEL, "--out", str(d), "--no-progress", "--log-level", "warning",
                      *(a for s in cell.sets() for a in ("--set", s)))
        _check(cmd, d.parent / f"{cell.name}.log", stall_s)
        _check(_flowfl("evaluate", str(d), "--json", "--log-level", "warning"), d.parent / f"{cell.name}.eval.log",
               stall_s)
    return row(cell, out, cached_digest(datasets / cell.dataset))


_DIGESTS: dict[Path, str] = {}


def cached_digest(path: Path) -> str:
    """`dataset_digest`, once per dataset and process."""
    key = path.resolve()
    if key not in _DIGESTS:
        _DIGESTS[key] = dataset_digest(path)
    return _DIGESTS[key]


def no_majority_rounds(run: Path, attackers: set[int]) -> int:
    """Rounds of a cell's rounds.csv whose learners were at least half attackers."""
    import csv

    learners: dict[int, set[int]] = {}
    with open(run / rundir.ROUNDS) as f:
        for rec in csv.DictReader(f):
            if rec["role"] == "learner":
                learners.setdefault(int(rec["round"]), set()).add(int(rec["robot_id"]))
    return sum(1 for ls in learners.values() if 2 * len(ls & attackers) >= len(ls))


#: Seconds between two looks at a running command of a cell.
POLL_S = 2.0


def _check(cmd: list[str], logfile: Path, stall_s: float | None = runner.STALL_S) -> None:
    """Run one command of a cell to its end, its stderr to `logfile`; a FlowflError if it failed, or
    if it wrote neither its log nor its status file for `stall_s` (killed as hung; None: never)."""
    logfile.parent.mkdir(parents=True, exist_ok=True)
    status_file = logfile.with_suffix(".status.json")
    status_file.unlink(missing_ok=True)
    started = time.time()
    with open(logfile, "w") as f:
        p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=f,
                             env={**os.environ, status.STATUS_ENV: str(status_file)})
        try:
            while True:
                try:
                    rc = p.wait(timeout=POLL_S)
                    break
                except subprocess.TimeoutExpired:
                    quiet = status.quiet_s([logfile, status_file], started)
                    if stall_s is not None and quiet >= stall_s:
                        raise FlowflError(f"{' '.join(cmd[2:5])}... wrote nothing for {quiet / 60:.0f} min (its log and "
                                          f"status unchanged): killed as hung; see {logfile}; running the command "
                                          "again retries the cell") from None
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
    status_file.unlink(missing_ok=True)
    if rc != 0:
        raise FlowflError(f"{' '.join(cmd[2:5])}... failed with exit code {rc}: see {logfile}")


def row(cell: Cell, out: Path, digest: str | None = None) -> dict:
    """What a done cell says: ADE/FDE, the baselines, rounds, agreement, who was suspected; `digest`:
    the dataset's (`dataset_digest`), which tells whether a kept row still stands for the dataset."""
    d = cell.dir(out)
    ev = json.loads((d / "eval" / "eval.json").read_text())
    rep = json.loads((d / "replay.json").read_text())
    p = ev["predictors"]
    attackers = set(rep.get("attack", {}).get("robots", []))
    robots = rep["robots"]
    honest = [s for i, s in enumerate(robots) if i not in attackers]
    # Suspects by today's rule (`reputation.suspect`) from the counts each replica kept.
    named = [{int(w) for w, v in s.get("reputation", {}).get("robots", {}).items()
              if reputation.suspect(v["judged"], v["flagged"], v["drops_contradicted"], s.get("completed", 0))}
             for s in honest]
    return {"setting": cell.setting_name, "dataset": cell.dataset, "dataset_digest": digest, "rule": cell.rule, "attack": cell.attack, "attackers": cell.attackers,
            "attacker_ids": sorted(attackers), "ade": p["final_model"]["ade"], "fde": p["final_model"]["fde"],
            "cv_ade": p["constant_velocity"]["ade"], "line_ade": p["linear_fit"]["ade"],
            "rounds": rep["rounds_completed"], "agreed": rep["agreement"]["agreed"],
            "caught": (sum(len(n & attackers) for n in named) / (len(named) * len(attackers))
                       if attackers and named else None),
            "false_suspects": sum(len(n - attackers) for n in named) / max(len(named), 1),
            "no_majority_rounds": no_majority_rounds(d, attackers) if attackers else 0,
            "wall_s": rep["wall_s"]}


# ------------------------------------------------------------------------------ forgeries


def run_forge(dataset: str, datasets: Path, out: Path) -> dict:
    """A signed replay with forged entries injected, against the same replay without (module docstring)."""
    dest = out / "forge" / f"{dataset}.json"
    if dest.exists():
        return json.loads(dest.read_text())
    from flowfl.experiments import replay
    from flowfl.learning.barrier import READY, barrier_key, drop_key, encode_drop, weights_key
    from flowfl.learning.stigmergy import Put
    from flowfl.wire import codec, signing

    rec = replay.load_recording(datasets / dataset)
    q_f, quota = PAPER_SETTING
    cfg = replay.replay_config(rec.cfg, "flowfl", q_f, quota, MODEL, {"sign_entries": True})
    t0 = time.monotonic()
    clean = replay.run(rec, cfg)
    k = cfg.run.robots
    keys = signing.RunKeys.derived(cfg.run.name, cfg.run.seed, k)
    other = signing.RunKeys.derived(cfg.run.name, cfg.run.seed + 1, k)
    size = clean.final_weights.size
    from nacl.signing import SigningKey

    def signed(run_keys, signer: int, key: str, value: bytes, ts: int, writer: int) -> Put:
        """An entry claiming `writer`, signed with robot `signer`'s key of `run_keys`."""
        msg = signing.signed_message(run_keys.run_id, key, writer, ts, value)
        return Put(key, value, ts, writer, SigningKey(run_keys.private[signer]).sign(msg).signature)

    inject, n = {}, 0
    for step in range(FORGE_EVERY, rec.steps, FORGE_EVERY):
        done = [r.round for r in clean.records if r.step_done <= step]
        r = (max(done) if done else 0) + 1
        bad = codec.encode_update(10, 0.0, np.full(size, 0.9, np.float32))
        msgs = [signed(keys, 0, weights_key(r, 1), bad, 10**6, 1),  # robot 0 signs as robot 1
                Put(weights_key(r, 0), bad, 10**6, 0, b"\0" * signing.SIG_BYTES),  # a made-up signature
                signed(other, 1, weights_key(r, 1), bad, 10**6, 1),  # another run's entry of robot 1
                signed(keys, 0, drop_key(r, 3), encode_drop(frozenset(range(1, k))), 10**6, 3),
                signed(keys, 0, barrier_key(r + 1, 4), READY, 10**6, 4)]
        n += len(msgs)
        inject[step] = tuple((0, codec.encode_vs(m)) for m in msgs)
    forged = replay.run(rec, cfg, faults=replay.ReplayFaults(inject=inject))
    def rows(records) -> list[tuple]:
        """Every field but bytes_received (the forgeries are received, and counted), NaN-safe."""
        return [tuple(map(repr, dataclasses.astuple(dataclasses.replace(x, bytes_received=0)))) for x in records]

    same_rounds = rows(forged.records) == rows(clean.records)
    res = {"dataset": dataset, "forged_sent": n, "refused": [s["refused"].get("bad signature", 0) for s in forged.summaries],
           "same_model": forged.final_weights.tobytes() == clean.final_weights.tobytes(),
           "same_rounds": same_rounds, "final_round": forged.final_round,
           "digest": forged.summaries[0]["final_digest"], "wall_s": round(time.monotonic() - t0, 1),
           "dataset_digest": cached_digest(datasets / dataset)}
    dest.parent.mkdir(parents=True, exist_ok=True)
    jsonio.write(dest, res)
    return res


# ------------------------------------------------------------------------------------ live


def run_live(attack: str, out: Path, stall_s: float | None = runner.STALL_S) -> dict:
    """One real run of compose/smoke.toml with robot 2 attacking, and its replay (module docstring)."""
    d = out / "live" / attack
    dest = out / "live" / f"{attack}.json"
    if dest.exists():
        return json.loads(dest.read_text())
    sets = ["learning.model=delta", f"attack.kind={attack}", f"attack.robots=[{LIVE_ATTACKER}]"]
    if d.exists():
        import shutil

        shutil.rmtree(d)
    _check(_flowfl("up", LIVE_CONFIG, "--steps", str(LIVE_STEPS), "--out", str(d), "--no-progress",
                   *(a for s in sets for a in ("--set", s))), out / "live" / f"{attack}.up.log", stall_s)
    again = d.parent / f"{attack}-replay"
    _check(_flowfl("replay", str(d), "--out", str(again), "--no-progress"), out / "live" / f"{attack}.replay.log",
           stall_s)
    with np.load(d / rundir.FINAL_MODEL) as a, np.load(again / rundir.FINAL_MODEL) as b:
        same_model = a["weights"].tobytes() == b["weights"].tobytes() and int(a["round"]) == int(b["round"])
        final_round = int(a["round"])
    agent = json.loads((d / rundir.agent_json(LIVE_ATTACKER)).read_text())["learning"]
    res = {"attack": attack, "final_round": final_round, "same_model": same_model,
           "same_rounds": (d / rundir.ROUNDS).read_bytes() == (again / rundir.ROUNDS).read_bytes(),
           "acts": agent.get("attack", {})}
    jsonio.write(dest, res)
    return res


# ------------------------------------------------------------------------------------ main


__all__ = ["ATTACKS", "Cell", "RULES", "STIGMERGY_ATTACKS", "grid", "row", "run_cell", "run_forge", "run_live"]
