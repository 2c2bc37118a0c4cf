"""Replay: the learning tiers of all K robots in one process over a recorded run.

A recorded run's trajectories.dat says which sample each robot completed at which step, and its
comm_graph.dat which robots could hear each other at every step. A replay feeds both to K
learning tiers built by the same factory as the live robot processes (`agent.tiers`),
trains with the same local epoch, and carries stigmergy messages over the same radio core
(`world.radio`), one hop per step along the recorded graph; in mode fl it carries the
uplinks and downlinks over the same infrastructure link core to the same server core. A
lossless lockstep run replayed with its own learning settings gives the same rounds.csv and the
same final weights as live; with other settings (q_F, quota, model, mode) it is the experiment
the paper runs on its recorded datasets (Section V).

Faults (`ReplayFaults`): radio loss on the recorded graph, robots that die at a step
(a dead robot is no longer stepped and its links are cut), that come back at a step with a fresh
tier (a restarted process: empty replica, the world's step far along) or that freeze for an
interval (not stepped, links cut, then stepped again with the same tier). The result says which
robots were alive at the end; the final model is voted among them.

Timing, as the live world has it: the view of step t carries the packets sent at steps < t that
are due (one hop per step); a sample whose last point is at step t reaches its robot's tier at
step t; the radio links of step t are comm_graph.dat's rows of step t.
"""

from __future__ import annotations

import argparse
import functools
import logging
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flowfl import jsonio, rundir
from flowfl import log as flog
from flowfl.analysis.vote import final_agreement
from flowfl.config import Config, apply_override, from_dict
from flowfl.errors import ConfigError, ExitCode, RunDirError
from flowfl.experiments import status
from flowfl.learning import plugin_checks
from flowfl.learning.attacks import attackers
from flowfl.learning.entry_checks import run_limits
from flowfl.learning.scheduling import InlineJob, RoundScheduler, digest
from flowfl.learning.stigmergy_board import StigmergyBoard
from flowfl.wire import codec, signing
from flowfl.wire.messages import Neighbour, RoundRecord, Sample, Sensors, View
from world.radio import Radio

log = logging.getLogger("flowfl.replay")

_NO_PAIRS = np.empty((0, 2), dtype=np.int64)
#: Decoded stigmergy payloads a replay keeps (a K = 60 step has a few hundred in flight).
DECODE_CACHE = 4096


@dataclass
class Recording:
    """What a replay reads of a recorded run."""

    path: Path
    cfg: Config
    samples: dict[int, dict[int, list[Sample]]]
    """Step -> robot -> samples completed at that step, in neighbour-id order (as the recorder emits)."""
    graph: dict[int, np.ndarray]
    """Step -> (M, 2) ordered pairs in communication range, sorted."""
    steps: int
    """Steps the run recorded (its last step + 1)."""


def with_context(rec: Recording) -> Recording:
    """`rec` with every sample's context (context.bin), for the context model; RunDirError if a
    sample has none."""
    from dataclasses import replace

    contexts = rundir.RunDir(rec.path).contexts()
    samples: dict[int, dict[int, list[Sample]]] = {}
    for step, by_robot in rec.samples.items():
        samples[step] = {}
        for robot, lst in by_robot.items():
            out = []
            for s in lst:
                ctx = contexts.get((s.observer, s.neighbour, s.start))
                if ctx is None:
                    raise RunDirError(f"{rec.path / rundir.CONTEXT} has no context for the sample of robot "
                                      f"{s.observer}, neighbour {s.neighbour}, step {s.start}: record the run again "
                                      "with [run] record_context = true")
                out.append(replace(s, context=ctx))
            samples[step][robot] = out
    return replace(rec, samples=samples)


def load_recording(run_dir: str | Path) -> Recording:
    """Read a recorded run; RunDirError in one line if something it needs is missing."""
    path = rundir.RunDir(run_dir).path  # a missing path, a file, a directory without run.toml: one line
    toml = path / rundir.RUN_TOML
    try:
        cfg = from_dict(rundir.read_run_toml(toml), str(toml))
    except ConfigError as exc:
        raise RunDirError(str(exc)) from None
    for name in (rundir.TRAJECTORIES, rundir.COMM_GRAPH):
        if not (path / name).is_file():
            raise RunDirError(f"{path} has no {name}: a replay needs the recorded samples and communication graph")
    graph = rundir.read_comm_graph(path / rundir.COMM_GRAPH)
    samples: dict[int, dict[int, list[Sample]]] = defaultdict(lambda: defaultdict(list))
    last = max(graph) if graph else -1
    for s in rundir.read_trajectories(path / rundir.TRAJECTORIES):
        if not 0 <= s.observer < cfg.run.robots:
            raise RunDirError(f"{path / rundir.TRAJECTORIES}: observer {s.observer} is not a robot of this "
                              f"{cfg.run.robots}-robot run")
        done = s.start + len(s.xy) - 1
        samples[done][s.observer].append(s)
        last = max(last, done)
    for by_robot in samples.values():
        for lst in by_robot.values():
            lst.sort(key=lambda s: s.neighbour)
    steps = min(cfg.run.steps, last + 1) if last >= 0 else 0
    world = path / rundir.WORLD_JSON
    if world.is_file():
        try:
            steps = int(rundir.read_world(world).steps)
        except (RunDirError, AttributeError, TypeError, ValueError):
            pass
    return Recording(path, cfg, samples, graph, steps)


def replay_config(cfg: Config, mode: str | None = None, q_f: float | None = None, quota: int | None = None,
                  model: str | None = None, overrides: dict | None = None) -> Config:
    """The recorded run's configuration with the replay's learning settings.

    `overrides`: [learning] field -> value, and under the key "attack" a dict of [attack] fields
    (`parse_learning_sets`): an attack replayed on the recorded world."""
    changes = dict(overrides or {})
    attack = changes.pop("attack", None) or {}
    for name, value in (("mode", mode), ("q_f", q_f), ("quota", quota), ("model", model)):
        if value is not None:
            changes[name] = value
    data = cfg.to_dict()
    data["learning"].update(changes)
    data["attack"].update(attack)
    data["clock"]["mode"] = "lockstep"
    out = from_dict(data, "replay settings")
    if out.learning.mode == "none":
        raise ConfigError("replay settings: [learning] mode: a replay needs a learning mode (flowfl or fl); "
                          "the run did not learn: give --mode flowfl or --mode fl")
    return out


def parse_learning_sets(sets: Sequence[str]) -> dict:
    """Parse `learning.field=value` and `attack.field=value` strings into a {field: value} dict of
    [learning] fields, with the [attack] fields as a dict under "attack"; ConfigError on another section."""
    data: dict = {}
    for item in sets:
        sec, _ = apply_override(data, item, f"--set {item}")
        if sec not in ("learning", "attack"):
            raise ConfigError(f"--set {item}: a replay replays the recorded world; only [learning] and [attack] "
                              "fields can be changed (e.g. --set learning.lr=0.003, --set attack.kind=noise)")
    out = dict(data.get("learning", {}))
    if "attack" in data:
        out["attack"] = data["attack"]
    return out


@dataclass(frozen=True)
class ReplayFaults:
    """Faults to inject into a replay (robot ids -> steps)."""

    loss: float = 0.0
    """Probability that one copy of a radio packet is lost."""
    seed: int = 0
    """Seed of the loss draws."""
    kill: Mapping[int, int] = field(default_factory=dict)
    """Robot -> the step from which it is dead."""
    restart: Mapping[int, int] = field(default_factory=dict)
    """Robot -> the step at which it comes back as a fresh process (after its `kill` step)."""
    freeze: Mapping[int, tuple[int, int]] = field(default_factory=dict)
    """Robot -> (first, last + 1) steps during which it is frozen."""
    inject: Mapping[int, tuple[tuple[int, bytes], ...]] = field(default_factory=dict)
    """Step -> (sender, payload) broadcasts to put on the radio then (a hostile robot's forgeries)."""

    def down(self, robot: int, step: int) -> bool:
        """Whether `robot` is dead or frozen at `step`."""
        k = self.kill.get(robot)
        if k is not None and step >= k and not (robot in self.restart and step >= self.restart[robot]):
            return True
        f = self.freeze.get(robot)
        return f is not None and f[0] <= step < f[1]


@dataclass
class ReplayResult:
    records: list[RoundRecord]
    final_round: int
    final_weights: np.ndarray
    summaries: list[dict]
    steps: int
    wall_s: float
    server: dict | None = None
    alive: tuple[int, ...] = ()
    """Robots alive at the end (all of them without faults)."""
    tiers: list = field(default_factory=list)
    """The K learning tiers in their final state (for tests)."""


class Progress:
    """A live line on a terminal (or a line every 10% elsewhere): step, simulated time, speed, rounds, ETA."""

    def __init__(self, total: int, stream=None, label: str = "replay", show: bool = True) -> None:
        self.total = max(total, 1)
        self.stream = stream or sys.stderr
        self.label = label
        self.show = show
        """False (`--no-progress`): no line, only the status a sweep that runs this reads."""
        self.tty = getattr(self.stream, "isatty", lambda: False)()
        self.t0 = time.monotonic()
        self._next = 0.0
        self._decile = -1
        self.status = status.Publisher.from_env("replay")
        """The same progress for the sweep that runs this replay, if one does (`flowfl.experiments.status`)."""

    def update(self, step: int, rounds: int) -> None:
        self.status.publish(step, self.total, rounds=rounds)
        if not self.show:
            return
        now = time.monotonic()
        decile = 10 * step // self.total
        if self.tty and now < self._next:
            return
        if not self.tty and decile == self._decile:
            return
        self._next, self._decile = now + 0.5, decile
        if self.tty:
            flog.show_status(self.stream, self.format(step, self.total, rounds, now - self.t0, self.label,
                                                      flog.status_width(self.stream)))
        else:
            self.stream.write(self.format(step, self.total, rounds, now - self.t0, self.label) + "\n")
            self.stream.flush()

    @staticmethod
    def format(step: int, total: int, rounds: int | None, elapsed: float, label: str = "replay",
               width: int | None = None) -> str:
        """The line after `elapsed` wall seconds, at most `width` columns (None: all of it); a
        narrow terminal drops the sim time first, then the speed, the rounds and the ETA. No
        rounds field with `rounds` None (a run that does not learn)."""
        speed = step / elapsed if elapsed > 0 else 0.0
        eta = (total - step) / speed if speed > 0 else float("nan")
        fields = [(f"{label}: step {step}/{total}", 0)]
        if eta == eta:
            fields += [(f"sim {step / 10:.0f} s", 4), (f"{speed / 10:.0f}x real time", 3),
                       ("" if rounds is None else f"rounds {rounds}", 2), (f"ETA {eta:.0f} s", 1)]
        return flog.fit_fields(fields, width)

    def close(self) -> None:
        self.status.close()
        if self.tty and self.show:
            flog.end_status(self.stream)


TrainFactory = Callable[[int, Config], Callable]


def _default_train(rid: int, cfg: Config) -> Callable:
    """Make robot `rid`'s local epoch, as the live robot process makes it."""
    from flowfl.learning.training import make_train

    return make_train(rid, cfg)


def _initial(cfg: Config) -> np.ndarray:
    from flowfl.learning import model

    lc = cfg.learning
    return model.initial_weights(lc.seed, lc.hidden, kind=lc.model)


def run(rec: Recording, cfg: Config, train_factory: TrainFactory | None = None,
        progress: Progress | None = None, faults: ReplayFaults | None = None, workers: int = 0) -> ReplayResult:
    """Replay `rec` with the learning settings of `cfg` (and `faults`, if given).

    `workers` > 0: the local epochs run in that many worker processes (`flowfl.experiments.epochs`),
    the same bytes as in this process (0); not with a `train_factory` of the caller's.
    """
    if workers > 0 and train_factory is not None:
        raise ValueError("a replay's epoch workers train with the run's own local epoch: no train_factory")
    if workers > 0:
        from flowfl.experiments.epochs import EpochPool

        with EpochPool(cfg, workers) as pool:  # forked before this process trains anything
            return _run(rec, cfg, None, progress, faults, pool)
    return _run(rec, cfg, train_factory or _default_train, progress, faults, None)


#: What a tier reads of its view besides the step, its neighbours' ids and its packets: the same
#: pose and sensors for every robot at every step (a replay has no world).
_POSE = (0.0, 0.0, 0.0)
_SENSORS = Sensors()


def _run(rec: Recording, cfg: Config, train_factory: TrainFactory | None, progress: Progress | None,
         faults: ReplayFaults | None, pool) -> ReplayResult:
    t0 = time.monotonic()
    k = cfg.run.robots
    faults = faults or ReplayFaults()
    initial = _initial(cfg)
    new_tier = _tier_maker(cfg, train_factory, pool, initial)
    tiers: list[RoundScheduler] = [new_tier(i) for i in range(k)]
    faulty = bool(faults.kill or faults.freeze)
    rng = np.random.default_rng(faults.seed) if 0.0 < faults.loss < 1.0 else None
    # A packet reaches all its receivers as one shared payload object: classify it once for all.
    tag_of = functools.lru_cache(maxsize=DECODE_CACHE)(codec.payload_tag)
    radio = Radio(cfg.radio.range, faults.loss, cfg.radio.delay_steps, rng, classify=tag_of,
                  bandwidth=cfg.radio.bandwidth, queue_bytes=cfg.radio.queue_bytes)
    fl = None
    if cfg.learning.mode == "fl":
        fl = _FLSide(cfg, initial)
    records: list[RoundRecord] = []
    graph = _Graph(k)
    for step in range(rec.steps):
        down = [faults.down(i, step) for i in range(k)] if faulty else None
        pairs = graph.at(rec.graph.get(step, _NO_PAIRS), down)
        for i, at in faults.restart.items():
            if at == step:
                tiers[i] = new_tier(i)  # a fresh process: empty replica, no memory of its rounds
        packets = radio.deliver_heard(step, codec.TAG_VS)
        downlink = fl.take_down(step) if fl is not None else {}
        if fl is not None:
            fl.server_step(step)
        by_robot = rec.samples.get(step, {})
        for i in range(k):
            if down is not None and down[i]:
                continue
            # A tier reads its stigmergy packets grouped by payload (`Heard`); it does not read the
            # view's inbox, which a replay does not build.
            view = View(step, i, _POSE, graph.neighbours[i], _SENSORS, downlink=downlink.get(i, ()))
            out = tiers[i].on_step(view, packets.get(i, []), by_robot.get(i, []))
            if out.radio:
                radio.send(step, i, list(out.radio), pairs)
            if fl is not None and out.uplink:
                fl.send_up(step, i, out.uplink)
            records.extend(tiers[i].take_records())
        for sender, payload in faults.inject.get(step, ()):
            radio.send(step, sender, [payload], pairs)
        radio.tick(step, pairs)
        if fl is not None:
            fl.after_robots(step)
        if pool is not None and pool.lost:
            raise RuntimeError(f"replay stopped at step {step}: {pool.lost}: run it again")
        if progress is not None:
            progress.update(step + 1, min(t.completed for t in tiers))
    if progress is not None:
        progress.close()
    return _result(rec, tiers, faults, fl, records, initial, t0)


def _tier_maker(cfg: Config, train_factory: TrainFactory | None, pool,
                initial: np.ndarray) -> Callable[[int], RoundScheduler]:
    """What makes robot i's learning tier, as the live robot process makes it (its local epoch in
    this process with `train_factory`, else in the epoch workers of `pool`)."""
    from agent.tiers import make_tier

    k = cfg.run.robots
    # A packet reaches all its receivers as one shared payload object: decode it once for all.
    # Safe because decoding is a pure function of the bytes into frozen messages.
    decode = functools.lru_cache(maxsize=DECODE_CACHE)(codec.decode_vs)
    # Signed entries: keys derived from the run's name and seed. A signature is 64 bytes whatever
    # the key, so every payload has the live run's size and the replay's outputs are the live ones.
    rings = (signing.RunKeys.derived(cfg.run.name, cfg.run.seed, k).keyrings()
             if cfg.learning.sign_entries else [None] * k)

    def new_tier(i: int) -> RoundScheduler:
        if pool is not None:
            from flowfl.experiments.epochs import PoolJob

            t = make_tier(i, cfg, pool.train(i), PoolJob, initial, rings[i])
        else:
            assert train_factory is not None
            t = make_tier(i, cfg, train_factory(i, cfg), InlineJob, initial, rings[i])
        if isinstance(t.board, StigmergyBoard):
            t.board.decode = decode
        return t

    return new_tier


class _Graph:
    """The recorded radio graph as the tiers read it, step by step.

    What a tier reads of its view is the step, its neighbours' ids and its packets. The neighbour
    tuples (ids, positions 0) are rebuilt only when the graph changes, a robot whose neighbours
    did not change gets the same tuple object again, and an unchanged graph is the same pairs
    array (the radio reuses its split of the same array object).
    """

    def __init__(self, k: int) -> None:
        self.k = k
        self.neighbours: list[tuple[Neighbour, ...]] = [()] * k
        self._ids: list[list[int]] = [[] for _ in range(k)]
        self._last: np.ndarray | None = None

    def at(self, pairs: np.ndarray, down: list[bool] | None) -> np.ndarray:
        """The ordered pairs in range at this step: the recorded `pairs` without the links of the
        robots `down` (None: no robot down); `neighbours` follow them."""
        last = self._last
        if down is not None and any(down) and pairs.size:
            live = ~np.asarray(down, dtype=bool)
            cut = pairs[live[pairs[:, 0]] & live[pairs[:, 1]]]
            pairs = last if last is not None and np.array_equal(cut, last) else cut
        if last is not None and np.array_equal(pairs, last):
            return last
        heard: dict[int, list[int]] = defaultdict(list)
        for a, b in pairs.tolist():
            heard[a].append(b)
        for i in range(self.k):
            ids = heard.get(i, [])
            if ids != self._ids[i]:
                self.neighbours[i] = tuple(Neighbour(j, 0.0, 0.0) for j in ids)
                self._ids[i] = ids
        self._last = pairs
        return pairs


def _result(rec: Recording, tiers: list[RoundScheduler], faults: ReplayFaults, fl: _FLSide | None,
            records: list[RoundRecord], initial: np.ndarray, t0: float) -> ReplayResult:
    """The replay's outcome: the robots alive at the end, their summaries, and the final model
    (the server's in mode fl, else the vote of the robots alive); it started at `t0` (monotonic)."""
    alive = tuple(i for i in range(len(tiers)) if not faults.down(i, rec.steps - 1))
    finals = [tiers[i].final_model() for i in alive]
    summaries = [t.summary() for t in tiers]
    for i, s in enumerate(summaries):
        s["alive"] = i in alive
    if fl is not None:
        final_round, weights = fl.server.final_model()
    else:
        final_round, weights = vote(finals) if finals else (0, initial)
    return ReplayResult(records, final_round, weights, summaries, rec.steps, time.monotonic() - t0,
                        fl.server.summary() if fl is not None else None, alive, tiers)


def vote(finals: list[tuple[int, np.ndarray]]) -> tuple[int, np.ndarray]:
    """The newest round's aggregate that most robots agree on (ties: the smallest digest)."""
    if not finals:
        raise ValueError("no robot to vote")
    newest = max(r for r, _ in finals)
    tally: dict[str, list] = {}
    for r, w in finals:
        if r == newest:
            tally.setdefault(digest(w), [0, w])[0] += 1
    best = min(tally, key=lambda d: (-tally[d][0], d))
    return newest, tally[best][1]


class _FLSide:
    """The server core and the infrastructure link, stepped as the live world steps them."""

    def __init__(self, cfg: Config, initial: np.ndarray) -> None:
        from flowfl.learning.fl_server import FLServer
        from flowfl.learning.plugins import aggregation_rule
        from world.infralink import InfraLink

        lc = cfg.learning
        self.link = InfraLink(lc.server_latency_steps, cfg.run.robots)
        from flowfl.learning.scheduling import member_timeout

        derived = signing.RunKeys.derived(cfg.run.name, cfg.run.seed, cfg.run.robots) if lc.sign_entries else None
        keys = None if derived is None else signing.Keyring(derived.run_id, derived.public())  # the robots' (`run`)
        self.server = FLServer(cfg.run.robots, lc.q_f, initial, member_timeout(lc, cfg.run.robots),
                               max_weight=lc.max_weight, rule=aggregation_rule(lc.aggregate, lc), keyring=keys,
                               max_samples=run_limits(cfg, int(np.asarray(initial).size)).max_samples)
        self._answer: list = []

    def take_down(self, step: int) -> dict[int, tuple[bytes, ...]]:
        return self.link.take_down(step)

    def server_step(self, step: int) -> None:
        self._answer = self.server.on_step(step, self.link.take_up(step))

    def send_up(self, step: int, rid: int, payloads) -> None:
        self.link.send_up(step, rid, payloads)

    def after_robots(self, step: int) -> None:
        for a in self._answer:
            self.link.send_down(step, a.dest, a.payload)
        self._answer = []


def write_outputs(out: Path, rec: Recording, cfg: Config, res: ReplayResult) -> None:
    """A replay directory that `flowfl evaluate` reads like a run directory."""
    out.mkdir(parents=True, exist_ok=True)
    data = cfg.to_dict()
    data["run"]["steps"] = rec.cfg.run.steps
    rundir.write_run_toml(out / rundir.RUN_TOML, data)
    with rundir.RoundsWriter(out / rundir.ROUNDS) as w:
        for r in res.records:  # in the order the world writes them: by step, then robot id
            w.write(r)
    for name in (rundir.TRAJECTORIES, rundir.COMM_GRAPH, rundir.WORLD_JSON, rundir.POSES, rundir.CONTEXT,
                 rundir.READINGS):
        if not (rec.path / name).exists():
            continue
        link = out / name
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to((rec.path / name).resolve())
    lc = cfg.learning
    _write_model(out / rundir.FINAL_MODEL, res.final_weights, res.final_round, lc.hidden, lc.model)
    jsonio.write(out / "replay.json", {
        "source": str(rec.path.resolve()), "steps": res.steps, "wall_s": round(res.wall_s, 3),
        "mode": lc.mode, "q_f": lc.q_f, "quota": lc.quota, "model": lc.model, "aggregate": lc.aggregate,
        "attack": {"kind": cfg.attack.kind,
                   "robots": sorted(attackers(cfg.attack, cfg.run.robots, cfg.run.seed))},
        "final_round": res.final_round, "final_digest": digest(res.final_weights),
        "rounds_completed": min((s["completed"] for s in res.summaries), default=0),
        "agreement": final_agreement(res.summaries, res.alive or tuple(range(len(res.summaries)))),
        "server": res.server, "robots": res.summaries})


def _write_model(path: Path, weights: np.ndarray, round_: int, hidden: int, kind: str) -> None:
    rundir.write_model(path, rundir.ModelFile(weights=np.asarray(weights, np.float32), round=int(round_),
                                              hidden=int(hidden), model=kind))


def default_out(run_dir: Path, cfg: Config) -> Path:
    lc = cfg.learning
    rule = "" if lc.aggregate == "fedavg" else f"-{lc.aggregate.replace(':', '.')}"
    a = cfg.attack
    attack = ""
    if a.kind != "none":
        attack = f"-{a.kind}-{len(attackers(a, cfg.run.robots, cfg.run.seed))}of{cfg.run.robots}"
    return run_dir / "replays" / f"{lc.mode}-q{lc.q_f:g}-quota{lc.quota}-{lc.model}{rule}{attack}"


def main(run_dir: str, out: str | None = None, mode: str | None = None, q_f: float | None = None,
         quota: int | None = None, model: str | None = None, progress: bool = True,
         sets: Sequence[str] = (), workers: int = 0) -> int:
    """`flowfl replay`: replay RUN_DIR's learning with these settings; 0 on success, 2 on bad input.

    `sets`: `learning.field=value` overrides of the other [learning] fields (lr, hidden, ...).
    """
    try:
        rec = load_recording(run_dir)
        cfg = replay_config(rec.cfg, mode, q_f, quota, model, parse_learning_sets(sets))
        if cfg.learning.model == "context":
            rec = with_context(rec)
        plugin_checks.check(cfg.learning)  # a plug-in that breaks its contract: before any round
    except (RunDirError, ConfigError) as exc:
        log.error("%s", exc)
        return ExitCode.BAD_INPUT
    dest = Path(out) if out else default_out(rec.path, cfg)
    # K tiers in one process: their per-round lines are the live robots' logs, not the replay's.
    for name in ("flowfl.learning", "flowfl.server"):
        logging.getLogger(name).setLevel(max(logging.WARNING, log.getEffectiveLevel()))
    lc = cfg.learning
    log.info("replaying %s (%d robots, %d steps) in mode %s, q_F %g, quota %d -> %s", rec.path, cfg.run.robots,
             rec.steps, lc.mode, lc.q_f, lc.quota, dest)
    if workers < 0:
        log.error("--workers %d: expected 0 (epochs in this process) or more", workers)
        return ExitCode.BAD_INPUT
    res = run(rec, cfg, progress=Progress(rec.steps, show=progress), workers=workers)
    write_outputs(dest, rec, cfg, res)
    rounds = min((s["completed"] for s in res.summaries), default=0)
    log.info("replay done in %.1f s (%.0fx real time): %d rounds complete everywhere, final model of round %d",
             res.wall_s, rec.steps / 10 / max(res.wall_s, 1e-9), rounds, res.final_round)
    return ExitCode.OK


def cmd_replay(args: argparse.Namespace) -> int:
    """Run `flowfl replay`: replay RUN_DIR's learning with the options' settings."""
    return main(str(args.run_dir), str(args.out) if args.out else None, args.mode, args.q_f, args.quota,
                args.model, progress=not args.no_progress, sets=args.set, workers=args.workers)
