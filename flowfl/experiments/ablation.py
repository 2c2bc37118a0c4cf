"""`flowfl ablate`: one row of the information ablation, trained centrally and scored on the test period.

    flowfl ablate runs/datasets/avoidance-15 --row oracle --max-steps 40000 --out runs/context/avoidance-15/ablation-oracle

The context model (`[learning] model = "context"`) is trained on the dataset's pooled
training-period samples, as the centralized baseline is (`flowfl.experiments.centralized`), with
their context changed as the row says (`flowfl.analysis.information`: "track", "neighbours",
"sensors", "oracle"), for as many whole passes as fit in `--max-steps` minibatch steps (at least
one, at most `--epochs`); the test-period samples, changed the same way, are scored against
their recorded future. The same rows on every dataset get the same step budget, so a row's
ADE says what its information is worth, not how long it trained. Writes OUT/ablation.json
(`Ablation`) and OUT/model.npz; a sweep counts the step done when ablation.json exists.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

from flowfl import jsonio, rundir
from flowfl.errors import ExitCode, FlowflError, RunDirError

#: Default minibatch-step budget of a row (about 65 passes at K = 15, 10 at K = 60).
MAX_STEPS = 40_000
ABLATION_JSON = "ablation.json"
MODEL = "model.npz"


@dataclass(frozen=True)
class Ablation:
    """What one row gave (ablation.json)."""

    dataset: str
    row: str
    epochs: int
    steps: int
    """Minibatch steps taken."""
    n_train: int
    n_test: int
    ade: float
    fde: float
    val_loss: tuple[float, ...]
    wall_s: float


def run(dataset: Path, row: str, out: Path, max_steps: int = MAX_STEPS, epochs: int = 1000,
        progress=None) -> Ablation:
    """Train and score one row (module docstring); write OUT/ablation.json and OUT/model.npz."""
    from flowfl.analysis import information, metrics
    from flowfl.analysis.evaluate import period_of, split_samples
    from flowfl.experiments import centralized
    from flowfl.learning import model

    if row not in information.ROWS:
        raise FlowflError(f"--row {row!r}: expected one of {', '.join(information.ROWS)}")
    if max_steps < 1 or epochs < 1:
        raise FlowflError("--max-steps and --epochs must be at least 1")
    t0 = time.perf_counter()
    rd, cfg, pools = centralized.load(dataset, context=True)
    if row == "oracle":
        for name in (rundir.POSES, rundir.READINGS):
            rd.require(name)
    _, test = split_samples(rd.samples(context=True), period_of(rd))
    if not test:
        raise RunDirError(f"{rd.path / rundir.TRAJECTORIES}: no sample in the test period: nothing to score")
    changed = information.ablate(rd, cfg, [*pools.train, *pools.val, *test], row)  # the oracle's rays once
    a, b = len(pools.train), len(pools.train) + len(pools.val)
    train_p = centralized.Pools(changed[:a], changed[a:b], pools.test_start)
    test_s = changed[b:]
    per_epoch = centralized.steps_per_epoch(len(train_p.train), 0)
    n_epochs = max(1, min(epochs, max_steps // per_epoch))
    cfg = dataclasses.replace(cfg, learning=dataclasses.replace(cfg.learning, model="context"))
    result = centralized.train(cfg, train_p, n_epochs, kind="context", clock=time.perf_counter, progress=progress)
    x, y = model.windows(test_s, width=model.input_width("context"))
    pred = model.Predictor("context", hidden=result.model.hidden).predict(result.model.weights, x)
    a = Ablation(rd.path.name, row, n_epochs, n_epochs * per_epoch, len(train_p.train), len(test_s),
                 float(metrics.ade(pred, y).mean), float(metrics.fde(pred, y).mean),
                 tuple(result.summary.val_loss), time.perf_counter() - t0)
    out.mkdir(parents=True, exist_ok=True)
    rundir.write_model(out / MODEL, result.model)
    jsonio.write(out / ABLATION_JSON, dataclasses.asdict(a))  # last: the step is done once it exists
    return a


def read(path: Path) -> Ablation:
    """An ablation.json, as `Ablation`; RunDirError naming the file if it is not one."""
    import json

    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        data["val_loss"] = tuple(data["val_loss"])
        return Ablation(**data)
    except (OSError, ValueError, TypeError, KeyError) as exc:
        raise RunDirError(f"{path}: not an ablation.json ({exc}): run its `flowfl ablate` again") from None


def cmd_ablate(args: argparse.Namespace) -> int:
    """Run `flowfl ablate` with a progress line on stderr."""
    import logging

    from flowfl.experiments import centralized

    progress = None if args.no_progress else centralized.stderr_progress()
    a = run(args.dataset, args.row, args.out, args.max_steps, args.epochs, progress)
    logging.getLogger("flowfl").info("ablation %s on %s: %d epochs (%d steps), test ADE %.4f FDE %.4f -> %s",
                                     a.row, a.dataset, a.epochs, a.steps, a.ade, a.fde, args.out / ABLATION_JSON)
    return ExitCode.OK
