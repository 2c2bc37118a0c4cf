"""`flowfl evaluate`: score a run's models and baselines on its test period (paper Section V).

- Test set: the samples whose start lies in the last 20% of the run (`flowfl.learning.timesplit`),
  of RUN_DIR or, with `--test`, of another run. Each is cut into 32 observed and 48 true
  positions (`flowfl.learning.model.windows`), in the observer's frame at the sample's start.
- Predictors: every model file of RUN_DIR (`final_model.npz`, `centralized_model.npz`, ...),
  constant velocity (the mean displacement over the last k observed steps, k chosen by minimum
  ADE on RUN_DIR's training-period samples) and zero velocity (the neighbour stands still).
- Figures: ADE and FDE (Eq. 6, 7) with their spread; the federated validation loss per round
  (Eq. 2); the stopping round (5-round windowed average changing by < 1e-4) and its time; the
  time between rounds (Fig. 6); barrier time per round beside the hop diameter (Section V-C).

Writes `eval.json`, `predictions.npz` and PNG plots into the output directory.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from flowfl import jsonio, rundir
from flowfl.analysis import metrics
from flowfl.errors import ExitCode, RunDirError
from flowfl.learning import timesplit
from flowfl.learning.model import OBSERVED, PREDICTED, windows
from flowfl.wire.messages import Sample

if TYPE_CHECKING:
    from flowfl.config import Config


#: Control steps per simulated second.
STEPS_PER_S = 10
#: Names of the kinematic baselines in eval.json and predictions.npz.
CONSTANT_VELOCITY = "constant_velocity"
ZERO_VELOCITY = "zero_velocity"
LINEAR_FIT = "linear_fit"
"""Least-squares line through the last k observed positions, extrapolated (k chosen on training data)."""


@dataclass(frozen=True)
class Period:
    """The test period of one run."""

    run_dir: Path
    steps: int
    """Control steps the run simulated."""
    train_fraction: float
    start: int
    """First step of the test period: samples that start here or later are test samples."""


def period_of(rd: rundir.RunDir) -> Period:
    """The test period of a run, from its world.json (steps done) and run.toml (train fraction)."""
    cfg = rd.config()
    fraction = cfg.learning.train_fraction
    steps = rd.steps()
    return Period(rd.path, steps, fraction, timesplit.test_start(steps, fraction))


def split_samples(samples: Sequence[Sample], period: Period) -> tuple[list[Sample], list[Sample]]:
    """(training-period, test) samples long enough for one window (observed + predicted steps)."""
    need = OBSERVED + PREDICTED
    long = [s for s in samples if len(s.xy) >= need]
    train = [s for s in long if s.start < period.start]
    test = [s for s in long if s.start >= period.start]
    return train, test


@dataclass(frozen=True)
class Scored:
    """One predictor's forecasts of the test set and their errors."""

    name: str
    predicted: np.ndarray
    """(N, 48, 2) predicted positions."""
    ade: metrics.DisplacementError
    fde: metrics.DisplacementError
    info: dict[str, Any]
    """What else eval.json says about the predictor (kind, round, k, ...)."""

    def entry(self) -> dict[str, Any]:
        """The predictor's eval.json entry."""
        return {"ade": self.ade.mean, "ade_std": self.ade.std, "fde": self.fde.mean, "fde_std": self.fde.std,
                "n": int(self.predicted.shape[0]), **self.info}


def score(name: str, predicted: np.ndarray, true: np.ndarray, **info: Any) -> Scored:
    """Score one predictor's forecasts against the truth."""
    return Scored(name, predicted, metrics.ade(predicted, true), metrics.fde(predicted, true), info)


def predict_with(m: rundir.ModelFile, observed: np.ndarray) -> np.ndarray:
    """Rebuild the forecaster of a model file and predict (N, 48, 2) positions."""
    from flowfl.learning import model

    predictor = model.Predictor(kind=m.model, hidden=m.hidden)
    return np.asarray(predictor.predict(m.weights, observed), dtype=np.float64)


def round_report(rd: rundir.RunDir, cfg: Config) -> dict[str, Any] | None:
    """Per-round loss, timing and barrier figures of a learning run; None without rounds.csv rows."""
    from flowfl.analysis import rounds
    from flowfl.learning.barrier import quorum_for

    if cfg.learning.mode == "none" or not rd.has(rundir.ROUNDS):
        return None
    summaries = [s for s in rounds.summarize(rd.rounds(), quorum_for(cfg.learning.q_f, cfg.run.robots))
                 if s.step_first_done >= 0]
    if not summaries:
        return None
    graph = rd.comm_graph() if rd.has(rundir.COMM_GRAPH) else {}
    nodes = range(cfg.run.robots)
    done = [s.step_first_done for s in summaries]
    gaps = metrics.intervals(done)
    losses = [s.federated_loss for s in summaries]
    stop = metrics.stopping_round(losses)
    per_round = []
    for s, gap in zip(summaries, gaps.tolist(), strict=True):
        per_round.append({
            "round": s.round, "learners": len(s.learners), "n_samples": s.n_samples,
            "federated_loss": s.federated_loss, "step_quorum": s.step_quorum, "step_done": s.step_first_done,
            "step_done_last": s.step_done, "interval_s": gap / STEPS_PER_S,
            "barrier_mean": s.barrier_mean, "barrier_max": max(s.barrier_times, default=None),
            "barrier_times": list(s.barrier_times),
            "hop_diameter": rounds.hop_diameter_at(graph, s.step_quorum, nodes) if s.step_quorum >= 0 else None,
        })
    barrier = [t for s in summaries for t in s.barrier_times]
    stopping = None
    if stop is not None:
        s = summaries[stop]
        stopping = {"round": s.round, "step": s.step_first_done, "time_s": s.step_first_done / STEPS_PER_S}
    return {
        "rounds": per_round,
        "completed": len(summaries),
        "final_federated_loss": losses[-1],
        "stopping": stopping,
        "timing": {
            "interval_mean_s": float(gaps.mean()) / STEPS_PER_S,
            "interval_std_s": float(gaps.std()) / STEPS_PER_S,
            "barrier_mean_steps": float(np.mean(barrier)) if barrier else math.nan,
            "barrier_median_steps": float(np.median(barrier)) if barrier else math.nan,
            "barrier_max_steps": max(barrier, default=None),
        },
    }


def default_out(run_dir: Path, test_dir: Path | None) -> Path:
    """RUN_DIR/eval, or RUN_DIR/eval-on-<other run> when scored on another run's test set."""
    return run_dir / ("eval" if test_dir is None else f"eval-on-{test_dir.resolve().name}")


def evaluate(run_dir: Path, test_dir: Path | None = None, out: Path | None = None) -> dict[str, Any]:
    """Score RUN_DIR's models and the baselines on the test set; write eval.json, predictions, plots.

    Raise `RunDirError` (one line) for a missing, partial or foreign directory, a model file that
    is refused, or a test set without a sample.
    """
    rd = rundir.RunDir(run_dir)
    td = rd if test_dir is None else rundir.RunDir(test_dir)
    cfg = rd.config()
    own = period_of(rd)
    test_period = own if td is rd else period_of(td)
    train_s, own_test = split_samples(rd.samples(), own)
    test_s = own_test if td is rd else split_samples(td.samples(), test_period)[1]
    need = OBSERVED + PREDICTED
    if not test_s:
        raise RunDirError(f"{td.path} has no test sample: none of {need} steps starts at or after step "
                          f"{test_period.start} (the last {1 - test_period.train_fraction:.0%} of its "
                          f"{test_period.steps} steps)")
    if not train_s:
        raise RunDirError(f"{rd.path} has no training sample to choose constant velocity's k on: none of "
                          f"{need} steps starts before step {own.start}")
    models = rd.models()

    x, y = (a.astype(np.float64) for a in windows(test_s))
    tx, ty = windows(train_s)
    k, train_ades = metrics.best_velocity_window(tx, ty)
    with_context = None  # a context model's input: each test sample's track and its context
    if any(m.model == "context" for m in models.values()):
        from flowfl.learning.model import input_width

        contexts = td.contexts()
        missing = [s for s in test_s if (s.observer, s.neighbour, s.start) not in contexts]
        if missing:
            raise RunDirError(f"{td.path / rundir.CONTEXT} has no context for {len(missing)} of the {len(test_s)} "
                              "test samples: a context model is scored on a run recorded with [run] "
                              "record_context = true")
        with_context, _ = windows(rundir.with_contexts(test_s, contexts), width=input_width("context"))

    scored: list[Scored] = []
    order = sorted(models, key=lambda n: (n != "final_model", n))
    for name in order:
        m = models[name]
        scored.append(score(name, predict_with(m, with_context if m.model == "context" else x), y, kind="model",
                            model=m.model, round=m.round, hidden=m.hidden))
    scored.append(score(CONSTANT_VELOCITY, metrics.constant_velocity(x, k, PREDICTED), y, kind="baseline", k=k))
    line_k, _line_ades = metrics.best_line_window(tx, ty)
    scored.append(score(LINEAR_FIT, metrics.linear_fit(x, line_k, PREDICTED), y, kind="baseline", k=line_k))
    scored.append(score(ZERO_VELOCITY, metrics.zero_velocity(x, PREDICTED), y, kind="baseline"))

    no_model = None
    if rundir.FINAL_MODEL not in {f"{n}.npz" for n in models}:
        no_model = ("the run did not learn ([learning] mode = \"none\")" if cfg.learning.mode == "none"
                    else f"{rd.path} has no {rundir.FINAL_MODEL}")

    out = out or default_out(rd.path, None if td is rd else td.path)
    out.mkdir(parents=True, exist_ok=True)
    rounds_part = round_report(rd, cfg)
    central = rd.centralized()
    report: dict[str, Any] = {
        "run_dir": str(rd.path), "test_run_dir": str(td.path),
        "behavior": cfg.run.behavior, "robots": cfg.run.robots, "learning_mode": cfg.learning.mode,
        "no_model": no_model,
        "test_period": {"start_step": test_period.start, "steps": test_period.steps,
                        "start_s": test_period.start / STEPS_PER_S, "end_s": test_period.steps / STEPS_PER_S,
                        "train_fraction": test_period.train_fraction},
        "window": {"observed": OBSERVED, "predicted": PREDICTED},
        "n_test": len(test_s), "n_train": len(train_s),
        "cv_k": k, "cv_train_ade_by_k": train_ades.tolist(),
        "predictors": {s.name: s.entry() for s in scored},
        "stopping": rounds_part["stopping"] if rounds_part else None,
        "round_timing": rounds_part["timing"] if rounds_part else None,
        "rounds": rounds_part["rounds"] if rounds_part else [],
        "final_federated_loss": rounds_part["final_federated_loss"] if rounds_part else None,
        "centralized": None if central is None else {"epochs": central.epochs, "val_loss": list(central.val_loss)},
    }
    observers = np.array([s.observer for s in test_s])
    rundir.write_predictions(out / rundir.PREDICTIONS, rundir.Predictions(
        x, y, {s.name: s.predicted for s in scored}, observers,
        np.array([s.neighbour for s in test_s]), np.array([s.start for s in test_s])))

    from flowfl.analysis import plots

    report["plots"] = plots.write_all(out, report, x, y, {s.name: s.predicted for s in scored},
                                      observers, np.array([s.start for s in test_s]))
    rundir.write_eval(out / rundir.EVAL_JSON, report)
    report["out"] = str(out)
    return report


def format_report(report: dict[str, Any]) -> str:
    """A short text table of the predictors and the round figures."""
    tp = report["test_period"]
    lines = [f"test set: {report['n_test']} samples of {report['test_run_dir']} starting at or after "
             f"{tp['start_s']:.0f} s (of {tp['end_s']:.0f} s); constant velocity k = {report['cv_k']} "
             f"(chosen on {report['n_train']} training samples)"]
    head = f"{'predictor':<20} {'ADE (m)':>16} {'FDE (m)':>16} {'n':>6}  note"
    lines += [head, "-" * (len(head) + 20)]
    for name, e in report["predictors"].items():
        note = f"{e['model']} model, round {e['round']}" if e["kind"] == "model" else \
            f"k = {e['k']}" if "k" in e else ""
        lines.append(f"{name:<20} {e['ade']:>7.3f} +- {e['ade_std']:<5.3f} {e['fde']:>7.3f} +- {e['fde_std']:<5.3f} "
                     f"{e['n']:>6}  {note}")
    if report["no_model"]:
        lines.append(f"no model: {report['no_model']}")
    if report["rounds"]:
        t = report["round_timing"]
        stop = report["stopping"]
        lines.append(f"rounds: {len(report['rounds'])} complete, final federated loss "
                     f"{report['final_federated_loss']:.5f}; stopping round "
                     + (f"{stop['round']} at {stop['time_s']:.1f} s" if stop else "none (the loss never settled)"))
        lines.append(f"time between rounds {t['interval_mean_s']:.1f} +- {t['interval_std_s']:.1f} s; barrier "
                     f"time mean {t['barrier_mean_steps']:.1f} steps, max {t['barrier_max_steps']}")
    lines.append(f"wrote {report['out']}")
    return "\n".join(lines)


def cmd_evaluate(args: argparse.Namespace) -> int:
    """Run `flowfl evaluate RUN_DIR`: score it, write its eval files, print the report (with `--json`:
    eval.json's content and `out`, where the files went, as one JSON object)."""
    report = evaluate(args.run_dir, args.test, args.out)
    if getattr(args, "json", False):
        sys.stdout.write(jsonio.dumps(report) + "\n")
    else:
        sys.stdout.write(format_report(report) + "\n")
    return ExitCode.OK
