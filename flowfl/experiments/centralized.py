"""The centralized baseline (paper Section V): one model trained on every robot's samples.

What the swarm could learn if all its samples sat on one machine:

- Samples: every training-period sample of every robot (start < the run's test start,
  `flowfl.learning.timesplit`); test samples are never trained on.
- Validation, the learners' rule: each robot's training-period samples are split 80/20 in time
  (`model.split`); the pooled first 80%s train, the pooled last 20%s validate, so the per-epoch
  validation MSE is comparable with the federated loss of Eq. 2 (metres^2).
- Epochs: as many as the Flow-FL (or FL) run had rounds (the rounds some robot saw complete in
  its `rounds.csv`), unless given, and at most what a budget of minibatch steps allows
  (`max_steps`, `epochs_within`; none by default). At K = 60 a round-matched baseline is out
  of reach here: a 50,000-step avoidance K=60 run has ~129,000 training samples (~4,000
  minibatch steps, ~10 CPU s per epoch) and ~800 Flow-FL rounds at (0.2, 20), over two CPU
  hours per model, so `flowfl sweep` caps the baseline at 400,000 steps (100 epochs there;
  every K = 15 cell stays below the cap). The account records the rounds and the cap, and
  the report marks a capped baseline.
- Recipe: the local epoch of `flowfl.learning.training` (same model kind, hidden size, dropout,
  RMSProp settings, batch size; RMSProp state reset each epoch; initial weights from the run's
  `[learning] seed`; epoch seed = epoch number; stream `robot_seed(run seed, K)`, the id after
  the last robot's) with one exception: an epoch is one pass over the pooled samples
  (`batches_per_epoch` 0) unless told otherwise. The learners' default rule (-1: as many
  minibatch steps as samples, the authors' scripts) means 16 passes over a learner's 16
  training samples, but 19,726 steps (32 passes) over the pooled 19,726 training samples of a
  50,000-step avoidance K=15 run (4,932 validation samples). Measured there (CPU time of one process, one
  thread): one pass + validation 2.5 s (paper) / 2.9 s (delta) per epoch, so 100 epochs take
  4-5 minutes; the learners' rule would take ~60 s / ~95 s per epoch, hours per sweep cell.
  One pass is also the ordinary meaning of an epoch.

Pure apart from reading and writing the run directory; the wall clock and the progress report
are injected (by `cmd_centralized`, the `flowfl centralized` command: a progress line on stderr).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from flowfl import log as flog
from flowfl import rundir
from flowfl.config import Config
from flowfl.errors import ConfigError, ExitCode, FlowflError, RunDirError
from flowfl.experiments import status
from flowfl.learning import model, plugin_checks, timesplit, training
from flowfl.wire.messages import RoundRecord, Sample, Step

log = logging.getLogger("flowfl.centralized")

#: Called after every epoch with (epoch, epochs, result, seconds since the start).
Progress = Callable[[int, int, training.EpochResult, float], None]


@dataclass(frozen=True)
class Pools:
    """The pooled training and validation samples of a run's training period."""

    train: list[Sample]
    val: list[Sample]
    test_start: Step
    """First step of the test period; no sample here starts at or after it."""


def pool(samples: Sequence[Sample], test_start: Step) -> Pools:
    """Split each robot's training-period samples 80/20 in time and pool the parts."""
    by_robot: dict[int, list[Sample]] = defaultdict(list)
    for s in samples:
        if s.start < test_start:
            by_robot[s.observer].append(s)
    train: list[Sample] = []
    val: list[Sample] = []
    for rid in sorted(by_robot):
        t, v = model.split(by_robot[rid])
        train.extend(t)
        val.extend(v)
    return Pools(train, val, test_start)


def rounds_completed(records: Sequence[RoundRecord]) -> int:
    """Rounds of a learning run that some robot saw complete (`step_done` set)."""
    return len({r.round for r in records if r.step_done >= 0})


@dataclass(frozen=True)
class Result:
    """The baseline's account (`rundir.CentralizedSummary`) and its final model."""

    summary: rundir.CentralizedSummary
    model: rundir.ModelFile
    snapshots: dict[int, Result] = dataclasses.field(default_factory=dict)
    """Epoch count -> the account and model after that many epochs (see `train`)."""


def train(
    cfg: Config,
    pools: Pools,
    epochs: int,
    *,
    kind: str | None = None,
    batches_per_epoch: int = 0,
    clock: Callable[[], float] | None = None,
    progress: Progress | None = None,
    snapshots: Sequence[int] = (),
) -> Result:
    """Train the centralized model of run `cfg` for `epochs` epochs on `pools`.

    `snapshots`: epoch counts at which to keep the model too (`Result.snapshots`); training for
    N epochs is a prefix of training for more (epoch seed = epoch number), so one training
    serves every cell of a sweep that needs a different epoch count.

    `kind` overrides the run's `[learning] model`; `batches_per_epoch` follows the
    `[learning] batches_per_epoch` rule (0: one pass). Raise ValueError without training samples.
    """
    if epochs < 1:
        raise ValueError(f"epochs must be >= 1, got {epochs}")
    if not pools.train:
        raise ValueError("no training-period samples to train on")
    lc = cfg.learning
    if kind is not None:
        try:
            model.check_kind(kind)
        except ValueError as exc:
            raise ConfigError(f"--model: {exc}") from None
        plugin_checks.check(dataclasses.replace(lc, model=kind))  # a plug-in: probed before training
    recipe = dataclasses.replace(training.Recipe.of(lc), batches_per_epoch=batches_per_epoch,
                                 **({"kind": kind} if kind is not None else {}))
    learner = training.LocalEpoch(recipe, training.robot_seed(cfg.run.seed, cfg.run.robots),
                                  test_start=pools.test_start)
    width = model.input_width(recipe.kind)
    x, y = model.windows(pools.train, width=width)
    vx, vy = model.windows(pools.val, width=width)
    now = clock or (lambda: 0.0)
    t0 = now()
    weights = recipe.initial_weights(lc.seed)
    train_loss, val_loss = [], []
    kept: dict[int, Result] = {}
    wanted = set(snapshots)
    for epoch in range(1, epochs + 1):
        r = learner.run_windows(weights, x, y, vx, vy, epoch)
        weights = r.weights
        train_loss.append(r.train_loss)
        val_loss.append(r.val_loss)
        if epoch in wanted:
            kept[epoch] = Result(
                rundir.CentralizedSummary(epoch, tuple(val_loss), tuple(train_loss), len(x), len(vx), recipe.kind,
                                          now() - t0, batches_per_epoch),
                rundir.ModelFile(weights, epoch, recipe.hidden, recipe.kind))
        if progress is not None:
            progress(epoch, epochs, r, now() - t0)
    summary = rundir.CentralizedSummary(epochs, tuple(val_loss), tuple(train_loss), len(x), len(vx),
                                        recipe.kind, now() - t0, batches_per_epoch)
    return Result(summary, rundir.ModelFile(weights, epochs, recipe.hidden, recipe.kind), kept)


def run_steps(rd: rundir.RunDir, cfg: Config) -> int:
    """Control steps the run simulated: world.json if the world wrote it, else `[run] steps`."""
    return rd.steps() if rd.has(rundir.WORLD_JSON) else cfg.run.steps


def steps_per_epoch(n_train: int, batches_per_epoch: int) -> int:
    """Minibatch steps of one epoch over `n_train` samples under the `batches_per_epoch` rule."""
    if batches_per_epoch == 0:
        return max(1, -(-n_train // model.BATCH_SIZE))
    if batches_per_epoch < 0:
        return max(1, n_train)
    return batches_per_epoch


def epochs_within(rounds: int, n_train: int, batches_per_epoch: int, max_steps: int | None) -> int:
    """`rounds` epochs, or fewer (at least 1) if they would take more than `max_steps` steps."""
    if not max_steps:
        return rounds
    if max_steps < 1:
        raise ValueError(f"max_steps must be positive, got {max_steps}")
    return max(1, min(rounds, max_steps // steps_per_epoch(n_train, batches_per_epoch)))


def load(run_dir: Path | str, context: bool = False) -> tuple[rundir.RunDir, Config, Pools]:
    """Open a run directory and pool its training-period samples (`context`: with their context,
    for the context model); RunDirError says what is wrong."""
    rd = rundir.RunDir(run_dir)
    cfg = rd.config()
    samples = rd.samples(context=context)
    if context and any(s.context is None for s in samples):
        raise RunDirError(f"{rd.path / rundir.CONTEXT} lacks the context of some samples: record the run again "
                          "with [run] record_context = true")
    if not samples:
        raise RunDirError(f"{rd.path / rundir.TRAJECTORIES} holds no sample: nothing to train on")
    start = timesplit.test_start(run_steps(rd, cfg), cfg.learning.train_fraction)
    pools = pool(samples, start)
    if not pools.train:
        raise RunDirError(f"{rd.path / rundir.TRAJECTORIES}: no sample starts before the test period "
                          f"(step {start}): nothing to train on")
    return rd, cfg, pools


def _run_model(run_dir: Path | str) -> str | None:
    """The run's `[learning] model`, or None if its run.toml cannot say (load reports that)."""
    try:
        return rundir.RunDir(run_dir).config().learning.model
    except (RunDirError, ConfigError):
        return None


def default_epochs(rd: rundir.RunDir) -> int | None:
    """The run's completed learning rounds, or None without a rounds.csv or a completed round."""
    if not rd.has(rundir.ROUNDS):
        return None
    n = rounds_completed(rd.rounds())
    return n or None


def main(
    run_dir: Path | str,
    epochs: int | None = None,
    kind: str | None = None,
    out: Path | str | None = None,
    *,
    batches_per_epoch: int = 0,
    max_steps: int | None = None,
    clock: Callable[[], float] | None = None,
    progress: Progress | None = None,
) -> Result:
    """Train the baseline of `run_dir`; write centralized.json and centralized_model.npz.

    `out` is where centralized.json goes (default: in the run directory); the model file goes
    beside it. Without `epochs`, the run's completed rounds, capped by `max_steps` minibatch
    steps if given. Raise RunDirError for a missing or empty run directory or an unknown epoch
    count.
    """
    rd, cfg, pools = load(run_dir, context=kind == "context" or (kind is None and _run_model(run_dir) == "context"))
    rounds = default_epochs(rd) or 0
    if epochs is None:
        if not rounds:
            raise RunDirError(f"{rd.path} has no completed learning round in {rundir.ROUNDS}: give --epochs N")
        epochs = _capped(rounds, pools, batches_per_epoch, max_steps)
    if epochs < 1:
        raise RunDirError(f"epochs must be >= 1, got {epochs}")
    result = train(cfg, pools, epochs, kind=kind, batches_per_epoch=batches_per_epoch, clock=clock,
                   progress=progress)
    result = dataclasses.replace(result, summary=dataclasses.replace(
        result.summary, rounds=rounds, max_steps=max_steps or 0))
    json_path = Path(out) if out is not None else rd.file(rundir.CENTRALIZED_JSON)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    rundir.write_centralized(json_path, result.summary)
    rundir.write_model(json_path.with_name(_model_name(json_path)), result.model)
    return result


def _capped(rounds: int, pools: Pools, batches_per_epoch: int, max_steps: int | None) -> int:
    try:
        return epochs_within(rounds, len(pools.train), batches_per_epoch, max_steps)
    except ValueError as e:
        raise RunDirError(f"--max-steps: {e}") from None


def _model_name(json_path: Path) -> str:
    """centralized.json -> centralized_model.npz; X.json -> X_model.npz."""
    if json_path.name == rundir.CENTRALIZED_JSON:
        return rundir.CENTRALIZED_MODEL
    return f"{json_path.stem}_model.npz"


def format_progress(epoch: int, epochs: int, r: training.EpochResult, elapsed: float,
                    width: int | None = None) -> str:
    """One progress line: epoch i/N, losses, elapsed time and ETA, at most `width` columns (None:
    all of it); a narrow terminal drops the elapsed time first, then the train and val losses."""
    eta = elapsed / epoch * (epochs - epoch)
    return flog.fit_fields([(f"centralized: epoch {epoch}/{epochs}", 0), (f"train {r.train_loss:.5f}", 3),
                            (f"val {r.val_loss:.5f}", 2), (f"{elapsed:.0f} s", 4), (f"ETA {eta:.0f} s", 1)],
                           width)



def main_many(run_dirs: Sequence[Path | str], kind: str | None = None, *, batches_per_epoch: int = 0,
              max_steps: int | None = None, clock: Callable[[], float] | None = None,
              progress: Progress | None = None) -> dict[Path, Result]:
    """The baseline of several run directories over the same samples (a sweep's cells), trained once.

    Each directory gets the centralized.json and centralized_model.npz of its own epoch count
    (its completed rounds, capped by `max_steps`), exactly what `main` would write for it
    alone. RunDirError if the
    directories do not hold the same samples (trajectories.dat) or one has no completed round.
    """
    opened = [load(d, context=kind == "context" or (kind is None and _run_model(d) == "context")) for d in run_dirs]
    if not opened:
        raise RunDirError("no run directory given")
    first = opened[0][0].path / rundir.TRAJECTORIES
    epochs: dict[Path, int] = {}
    for rd, _cfg, _pools in opened:
        if (rd.path / rundir.TRAJECTORIES).resolve() != first.resolve():
            raise RunDirError(f"{rd.path} does not share the samples of {opened[0][0].path}: train them separately")
        n = default_epochs(rd)
        if n is None:
            raise RunDirError(f"{rd.path} has no completed learning round in {rundir.ROUNDS}: give --epochs N")
        epochs[rd.path] = n
    _rd, cfg, pools = opened[0]
    rounds = dict(epochs)
    epochs = {p: _capped(n, pools, batches_per_epoch, max_steps) for p, n in rounds.items()}
    result = train(cfg, pools, max(epochs.values()), kind=kind, batches_per_epoch=batches_per_epoch, clock=clock,
                   progress=progress, snapshots=sorted(set(epochs.values())))
    out: dict[Path, Result] = {}
    for rd, _cfg, _pools in opened:
        r = result.snapshots[epochs[rd.path]]
        r = dataclasses.replace(r, summary=dataclasses.replace(r.summary, rounds=rounds[rd.path],
                                                               max_steps=max_steps or 0))
        rundir.write_centralized(rd.file(rundir.CENTRALIZED_JSON), r.summary)
        rundir.write_model(rd.file(rundir.CENTRALIZED_MODEL), r.model)
        out[rd.path] = r
    return out


def stderr_progress() -> Progress:
    """Return a progress report that prints `format_progress` lines on stderr, in place on a terminal."""
    tty = sys.stderr.isatty()
    sweep = status.Publisher.from_env("centralized")  # the same progress for a sweep that runs this

    def progress(epoch: int, epochs: int, r: training.EpochResult, elapsed: float) -> None:
        sweep.publish(epoch, epochs, elapsed_s=elapsed, final=epoch == epochs, train_loss=r.train_loss,
                      val_loss=r.val_loss)
        if tty:
            flog.show_status(sys.stderr, format_progress(epoch, epochs, r, elapsed, flog.status_width(sys.stderr)))
            if epoch == epochs:
                flog.end_status(sys.stderr)
        else:
            sys.stderr.write(format_progress(epoch, epochs, r, elapsed) + "\n")
            sys.stderr.flush()

    return progress


def cmd_centralized(args: argparse.Namespace) -> int:
    """Run `flowfl centralized`: train, with a live progress line on stderr; log where it wrote."""
    progress = None if args.no_progress else stderr_progress()
    if args.more_run_dirs:
        if args.epochs is not None or args.out is not None:
            raise FlowflError("flowfl centralized: with several run directories, each trains for its own completed "
                              "rounds and writes into itself: drop --epochs and --out")
        results = main_many([args.run_dir, *args.more_run_dirs], args.model,
                            batches_per_epoch=args.batches_per_epoch, max_steps=args.max_steps,
                            clock=time.perf_counter, progress=progress)
        for path, r in results.items():
            log.info("centralized %s model: %d epochs, final val loss %.5f -> %s", r.summary.model,
                     r.summary.epochs, r.summary.val_loss[-1], path / rundir.CENTRALIZED_JSON)
        return ExitCode.OK
    result = main(args.run_dir, args.epochs, args.model, args.out,
                  batches_per_epoch=args.batches_per_epoch, max_steps=args.max_steps,
                  clock=time.perf_counter, progress=progress)
    s = result.summary
    where = args.out or args.run_dir / rundir.CENTRALIZED_JSON
    log.info("centralized %s model: %d epochs on %d samples (%d validation), final val loss %.5f, %.1f s -> %s",
             s.model, s.epochs, s.n_train, s.n_val, s.val_loss[-1], s.wall_s, where)
    return ExitCode.OK
