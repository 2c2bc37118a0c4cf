"""Print the test ADE/FDE of centralized delta and context models on a dataset recorded with context.

    python -m tools.context_look runs/datasets/avoidance-15 [--epochs 30] [--rows track,neighbours,sensors,oracle]

A quick look while the context model is built (issue 18): constant velocity and the least-squares
line (their windows chosen on the training period, as `flowfl evaluate` does), the delta model,
then the context model fed each row of the information ablation (`flowfl.analysis.information`),
each trained centrally for `--epochs` passes over the pooled training-period samples and scored
on the test period. The dataset must have been recorded with `[run] record_context = true`.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.context_look", description=__doc__.splitlines()[0])
    ap.add_argument("dataset", help="a run directory recorded with [run] record_context = true")
    ap.add_argument("--epochs", type=int, default=30, help="centralized epochs per model (default 30)")
    ap.add_argument("--rows", default="track,neighbours,sensors,oracle", help="ablation rows to train")
    ap.add_argument("--no-delta", action="store_true", help="skip the delta model")
    args = ap.parse_args(argv)

    from flowfl.analysis import information, metrics
    from flowfl.analysis.evaluate import period_of, split_samples
    from flowfl.experiments import centralized
    from flowfl.learning import model

    rd, cfg, pools = centralized.load(args.dataset, context=True)
    _, test_s = split_samples(rd.samples(context=True), period_of(rd))
    x2, y = model.windows(test_s)
    tx, ty = model.windows(pools.train)
    k, _ = metrics.best_velocity_window(tx, ty)
    lk, _ = metrics.best_line_window(tx, ty)
    x64 = x2.astype(np.float64)
    print(f"{args.dataset}: {len(pools.train)} training, {len(test_s)} test samples")
    print(f"{'constant velocity':24s} ADE {metrics.ade(metrics.constant_velocity(x64, k, model.PREDICTED), y).mean:.4f}")
    line = metrics.ade(metrics.linear_fit(x64, lk, model.PREDICTED), y).mean
    print(f"{'least-squares line':24s} ADE {line:.4f}")
    runs = ([] if args.no_delta else [("delta", None)]) + [("context", r) for r in args.rows.split(",") if r]
    for kind, row in runs:
        t0 = time.process_time()
        if row is None:
            p_train, x_test = pools, x2
        else:
            changed = information.ablate(rd, cfg, [*pools.train, *pools.val, *test_s], row)
            a, b = len(pools.train), len(pools.train) + len(pools.val)
            p_train = centralized.Pools(changed[:a], changed[a:b], pools.test_start)
            x_test, _ = model.windows(changed[b:], width=model.input_width(kind))
        r = centralized.train(cfg, p_train, args.epochs, kind=kind)
        p = model.Predictor(kind).predict(r.model.weights, x_test)
        a = metrics.ade(p, y).mean
        name = kind if row is None else f"context ({row})"
        print(f"{name:24s} ADE {a:.4f}  FDE {metrics.fde(p, y).mean:.4f}  x line {a / line:.3f}  "
              f"val {r.summary.val_loss[-1]:.5f}  ({args.epochs} epochs, {time.process_time() - t0:.0f} CPU s)",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
