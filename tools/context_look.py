"""Print the test ADE/FDE of centralized delta and context models on a dataset recorded with context.

    python -m tools.context_look runs/datasets/avoidance-15-ctx [--epochs 30] [--inputs track,track+neighbours,...]

A quick look while the context model is built (issue 18): constant velocity and the least-squares
line (their windows chosen on the training period, as `flowfl evaluate` does), then each model
trained centrally for `--epochs` passes over the pooled training-period samples of the dataset,
scored on its test period. `--inputs` adds context models with encodings switched off (the
information ablation: "track", "track+neighbours", "track+sensors"). The dataset must have been
recorded with `[run] record_context = true`.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.context_look", description=__doc__.splitlines()[0])
    ap.add_argument("dataset", help="a run directory recorded with [run] record_context = true")
    ap.add_argument("--epochs", type=int, default=30, help="centralized epochs per model (default 30)")
    ap.add_argument("--inputs", default="", help="comma-separated ablations of the context model to add")
    args = ap.parse_args(argv)

    from flowfl.analysis import metrics
    from flowfl.analysis.evaluate import period_of, split_samples
    from flowfl.experiments import centralized
    from flowfl.learning import model, training

    rd, cfg, pools = centralized.load(args.dataset, context=True)
    _, test_s = split_samples(rd.samples(context=True), period_of(rd))
    x2, y = model.windows(test_s)
    xc, _ = model.windows(test_s, width=model.input_width("context"))
    tx, ty = model.windows(pools.train)
    k, _ = metrics.best_velocity_window(tx, ty)
    lk, _ = metrics.best_line_window(tx, ty)
    x64 = x2.astype(np.float64)
    print(f"{args.dataset}: {len(pools.train)} training, {len(test_s)} test samples")
    print(f"{'constant velocity':34s} ADE {metrics.ade(metrics.constant_velocity(x64, k, model.PREDICTED), y).mean:.4f}")
    print(f"{'least-squares line':34s} ADE {metrics.ade(metrics.linear_fit(x64, lk, model.PREDICTED), y).mean:.4f}")
    runs = [("delta", None), ("context", None)] + [("context", i) for i in args.inputs.split(",") if i]
    for kind, inputs in runs:
        t0 = time.process_time()
        if inputs is None:
            r = centralized.train(cfg, pools, args.epochs, kind=kind)
            weights = r.model.weights
        else:  # the same recipe, with a model whose encodings are switched off
            weights = _train_ablation(cfg, pools, args.epochs, inputs, model, training)
        predictor = model.Predictor(kind)
        if inputs is not None:
            predictor.model = model.ContextForecaster(inputs=inputs)
            predictor.model.eval()
        p = predictor.predict(weights, xc if kind == "context" else x2)
        name = kind if inputs is None else f"context ({inputs})"
        print(f"{name:34s} ADE {metrics.ade(p, y).mean:.4f}  FDE {metrics.fde(p, y).mean:.4f}  "
              f"({args.epochs} epochs, {time.process_time() - t0:.0f} CPU s)")
    return 0


def _train_ablation(cfg, pools, epochs: int, inputs: str, model, training) -> np.ndarray:
    recipe = dataclasses.replace(training.Recipe.of(cfg.learning), kind="context", batches_per_epoch=0)
    learner = training.LocalEpoch(recipe, training.robot_seed(cfg.run.seed, cfg.run.robots))
    learner.trainer.model = model.ContextForecaster(inputs=inputs, hidden=recipe.hidden, dropout=recipe.dropout)
    learner.trainer._params = list(learner.trainer.model.parameters())
    learner.trainer._square_avg = [p.detach().clone().zero_() for p in learner.trainer._params]
    width = model.input_width("context")
    x, y = model.windows(pools.train, width=width)
    vx, vy = model.windows(pools.val, width=width)
    w = recipe.initial_weights(cfg.learning.seed)
    for epoch in range(1, epochs + 1):
        w = learner.run_windows(w, x, y, vx, vy, epoch).weights
    return w


if __name__ == "__main__":
    raise SystemExit(main())
