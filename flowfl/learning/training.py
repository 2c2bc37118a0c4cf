"""The local epoch, one recipe for every mode (paper Section IV-A "LEARNING", Section V-A).

A learner holding samples and a round's base weights: splits its samples in time (the first
80% train, the last 20% validate, `model.split`), trains one local epoch of RMSProp from the
base weights (`model.Trainer`) at the round's learning rate (`Recipe.lr_at`), and reports the new weights and the validation MSE. Robots in
Flow-FL and FL mode, the FL server's learners, the centralized baseline
(`flowfl.experiments.centralized`) and replay all call this module, so the same inputs give
bit-identical weights in any process.

Seeds: a learner's stream is `robot_seed(run seed, robot id)`, and an epoch's shuffle and
dropout masks come from (that stream, epoch seed), the epoch seed being the round number.

The test split (`flowfl.learning.timesplit`): callers pick the samples a learner trains on (the
round scheduler keeps only samples starting before the test period; the centralized baseline
does the same). A `LocalEpoch` given `test_start` also refuses, with ValueError, any sample that
starts at or after it, so a test sample reaching training is a loud error and never a silent
leak.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from flowfl.config import Config, LearningSection
from flowfl.learning import model, timesplit
from flowfl.wire.messages import RobotId, Sample, Step

#: robot seed = run seed * ROBOT_SEED_STRIDE + robot id (a prime, so runs' streams do not meet).
ROBOT_SEED_STRIDE = 100_003


def robot_seed(run_seed: int, robot: RobotId) -> int:
    """The training stream of robot `robot` in a run seeded `run_seed`."""
    return run_seed * ROBOT_SEED_STRIDE + robot


def batch_steps(rule: int, n_train: int) -> int | None:
    """Minibatch steps of an epoch under `[learning] batches_per_epoch` (None: one pass).

    -1: as many steps as training samples (the authors' scripts); 0: one pass; N: N steps.
    """
    if rule < -1:
        raise ValueError(f"batches_per_epoch must be -1, 0 or a count, got {rule}")
    if rule == 0:
        return None
    return max(n_train, 1) if rule < 0 else rule


@dataclass(frozen=True)
class Recipe:
    """What a local epoch is made of: the model and the optimiser's settings."""

    kind: str = "paper"
    """Forecaster kind (`model.MODELS`)."""
    hidden: int = model.HIDDEN
    dropout: float = model.DROPOUT
    lr: float = model.LEARNING_RATE
    batch_size: int = model.BATCH_SIZE
    batches_per_epoch: int = -1
    """The `[learning] batches_per_epoch` rule (`batch_steps`)."""
    lr_decay_rounds: int = 0
    """`[learning] lr_decay_rounds` (`lr_at`): 0 keeps the learning rate constant."""

    @classmethod
    def of(cls, lc: LearningSection) -> Recipe:
        """The recipe a run's `[learning]` section configures."""
        return cls(lc.model, lc.hidden, lc.dropout, lc.lr, lc.batch_size, lc.batches_per_epoch, lc.lr_decay_rounds)

    def lr_at(self, round_: int) -> float:
        """The learning rate of round (or centralized epoch) `round_`, counted from 1.

        Constant (`lr`) when `lr_decay_rounds` is 0, the paper's setting; else
        lr * tau / (tau + round - 1) with tau = `lr_decay_rounds`: halved after tau rounds, a
        third after 2 tau. A function of the round number only, so every learner of a round,
        every replica, the server mode, replay and the centralized baseline (epoch = round) use
        the same rate.
        """
        tau = self.lr_decay_rounds
        if tau <= 0:
            return self.lr
        return self.lr * tau / (tau + max(round_, 1) - 1)

    def initial_weights(self, seed: int) -> np.ndarray:
        """The common initial weights drawn from `seed` (`[learning] seed`)."""
        return model.initial_weights(seed, self.hidden, kind=self.kind)


@dataclass(frozen=True)
class EpochResult:
    """The outcome of one local epoch."""

    weights: np.ndarray
    """New flat float32 weights."""
    train_loss: float
    """Mean minibatch MSE during the epoch (training mode, with dropout), metres^2."""
    val_loss: float
    """MSE of the new weights on the validation samples (eval mode), metres^2; NaN for none."""
    n_train: int
    n_val: int


class LocalEpoch:
    """One learner's local epoch; callable as the round scheduler's `Train`.

    Holds one `model.Trainer` (one model, one optimizer reset each epoch): not thread-safe, use
    one per thread.
    """

    def __init__(self, recipe: Recipe, seed: int, *, test_start: Step | None = None) -> None:
        """`seed`: the learner's stream (`robot_seed`); `test_start`: refuse samples from there on."""
        self.recipe = recipe
        self.seed = seed
        self.test_start = test_start
        self.trainer = model.Trainer(recipe.kind, recipe.hidden, recipe.lr, recipe.batch_size, seed,
                                     dropout=recipe.dropout)

    def run(self, base: np.ndarray, samples: Sequence[Sample], epoch_seed: int) -> EpochResult:
        """Split `samples` 80/20 in time, train one epoch from `base`, validate the result."""
        self._refuse_test(samples)
        train_s, val_s = model.split(samples)
        width = model.input_width(self.recipe.kind)
        return self.run_windows(base, *model.windows(train_s, width=width), *model.windows(val_s, width=width),
                                epoch_seed)

    def run_windows(self, base: np.ndarray, x: np.ndarray, y: np.ndarray, val_x: np.ndarray,
                    val_y: np.ndarray, epoch_seed: int) -> EpochResult:
        """One epoch on windows already cut and split (`model.windows`); the caller filtered them."""
        steps = batch_steps(self.recipe.batches_per_epoch, len(x))
        weights, loss = self.trainer.train_epoch(base, x, y, epoch_seed, steps=steps,
                                                 lr=self.recipe.lr_at(epoch_seed))
        return EpochResult(weights, loss, self.trainer.evaluate(weights, val_x, val_y), len(x), len(val_x))

    def __call__(self, base: np.ndarray, samples: list[Sample], epoch_seed: int) -> tuple[np.ndarray, float]:
        """`run`, as (new weights, validation loss)."""
        r = self.run(base, samples, epoch_seed)
        return r.weights, r.val_loss

    def _refuse_test(self, samples: Sequence[Sample]) -> None:
        if self.test_start is None:
            return
        late = [s for s in samples if s.start >= self.test_start]
        if late:
            s = late[0]
            raise ValueError(f"{len(late)} of {len(samples)} samples start in the test period (first: robot "
                             f"{s.observer} neighbour {s.neighbour} at step {s.start} >= {self.test_start})")


def run_test_start(cfg: Config) -> Step:
    """First step of a run's test period (`[run] steps`, `[learning] train_fraction`)."""
    return timesplit.test_start(cfg.run.steps, cfg.learning.train_fraction)


def make_train(rid: RobotId, cfg: Config) -> LocalEpoch:
    """Robot `rid`'s local epoch in the run `cfg` configures."""
    return LocalEpoch(Recipe.of(cfg.learning), robot_seed(cfg.run.seed, rid), test_start=run_test_start(cfg))


def initial_weights(cfg: Config) -> np.ndarray:
    """The run's common initial weights (`[learning] seed`, `model`, `hidden`)."""
    return Recipe.of(cfg.learning).initial_weights(cfg.learning.seed)
