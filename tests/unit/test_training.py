"""The one local-epoch module: recipe, seeds, the test-period guard, bit-identical weights."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from flowfl.config import Config
from flowfl.learning import model, training
from flowfl.wire.messages import Sample

HERE = Path(__file__).resolve().parent


def _line_samples(n: int, seed: int, length: int = 100) -> list[Sample]:
    """Straight lines at 0.5-1 cm per step from random starts, one every 10 steps."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        heading = rng.uniform(0.0, 2 * np.pi)
        step = rng.uniform(0.005, 0.01) * np.array([np.cos(heading), np.sin(heading)])
        out.append(Sample(0, i % 7, 10 * i, rng.uniform(-1.0, 1.0, 2) + np.arange(length)[:, None] * step,
                          context=_context(np.random.default_rng([seed, i]))))
    return out


def _context(rng: np.random.Generator) -> np.ndarray:
    """A made-up context (the context model reads it; the other kinds ignore it)."""
    from flowfl.wire.context import CONTEXT_DTYPE, CONTEXT_FEATURES, CONTEXT_STEPS, OTHERS

    ctx = rng.normal(0.0, 0.3, size=(CONTEXT_STEPS, CONTEXT_FEATURES))
    ctx[:, OTHERS.start + 2:OTHERS.stop:3] = rng.integers(0, 2, size=(CONTEXT_STEPS, 4))
    return ctx.astype(CONTEXT_DTYPE)


def _cfg(kind: str = "paper", steps: int = 10_000, rule: int = -1) -> Config:
    cfg = Config().replace("run", seed=4, steps=steps)
    return cfg.replace("learning", model=kind, batch_size=8, batches_per_epoch=rule)


def _digest(w: np.ndarray) -> str:
    return hashlib.sha256(w.tobytes()).hexdigest()


def test_batch_steps_rule() -> None:
    assert training.batch_steps(-1, 16) == 16
    assert training.batch_steps(-1, 0) == 1
    assert training.batch_steps(0, 16) is None
    assert training.batch_steps(7, 16) == 7
    with pytest.raises(ValueError):
        training.batch_steps(-2, 16)


def test_robot_seed_and_recipe_come_from_the_config() -> None:
    cfg = _cfg("delta")
    epoch = training.make_train(3, cfg)
    assert epoch.seed == 4 * 100_003 + 3 == training.robot_seed(4, 3)
    assert epoch.recipe == training.Recipe("delta", 16, 0.2, 0.001, 8, -1)
    assert epoch.test_start == 8000
    w = training.initial_weights(cfg)
    assert w.tobytes() == model.initial_weights(7, 16, kind="delta").tobytes()


@pytest.mark.parametrize("kind", model.MODELS)
def test_local_epoch_is_the_papers_recipe(kind: str) -> None:
    """split 80/20 in time, one epoch of as many steps as training samples, validation MSE."""
    samples = _line_samples(25, seed=2)[::-1]  # out of time order: the split sorts
    base = model.initial_weights(7, kind=kind)
    r = training.make_train(5, _cfg(kind)).run(base, samples, epoch_seed=3)
    train_s, val_s = model.split(samples)
    trainer = model.Trainer(kind, 16, 1e-3, 8, seed=4 * 100_003 + 5)
    expected, loss = trainer.train_epoch(base, *model.windows(train_s, width=model.input_width(kind)), 3,
                                          steps=len(train_s))
    assert r.weights.tobytes() == expected.tobytes() and r.train_loss == loss
    assert r.val_loss == trainer.evaluate(expected, *model.windows(val_s, width=model.input_width(kind)))
    assert (r.n_train, r.n_val) == (20, 5)
    assert training.make_train(5, _cfg(kind))(base, samples, 3)[0].tobytes() == expected.tobytes()


@pytest.mark.parametrize("kind", model.MODELS)
def test_two_fresh_learners_give_the_same_bits(kind: str) -> None:
    samples = _line_samples(30, seed=1)
    base = model.initial_weights(7, kind=kind)
    a = training.make_train(2, _cfg(kind)).run(base, samples, 4)
    b = training.make_train(2, _cfg(kind)).run(base, samples, 4)
    assert a.weights.tobytes() == b.weights.tobytes() and a.val_loss == b.val_loss
    assert training.make_train(3, _cfg(kind)).run(base, samples, 4).weights.tobytes() != a.weights.tobytes()
    assert training.make_train(2, _cfg(kind)).run(base, samples, 5).weights.tobytes() != a.weights.tobytes()


_CHILD = """
import hashlib, sys
from flowfl.config import Config
from flowfl.learning import training
from tests.unit.test_training import _line_samples
for kind in ("paper", "delta"):
    cfg = Config().replace("run", seed=4, steps=10_000).replace("learning", model=kind, batch_size=8)
    base = training.initial_weights(cfg)
    w, loss = training.make_train(2, cfg)(base, _line_samples(30, seed=1), 4)
    print(kind, hashlib.sha256(w.tobytes()).hexdigest(), repr(loss))
"""


def test_test_period_samples_are_refused() -> None:
    cfg = _cfg(steps=1000)  # test period from step 800
    samples = _line_samples(10, seed=0)  # starts 0, 10, ..., 90
    late = Sample(0, 1, 800, samples[0].xy)
    epoch = training.make_train(0, cfg)
    base = training.initial_weights(cfg)
    with pytest.raises(ValueError, match=r"1 of 11 samples start in the test period .*step 800 >= 800"):
        epoch.run(base, [*samples, late], 1)
    edge = Sample(0, 1, 799, samples[0].xy)
    assert epoch.run(base, [*samples, edge], 1).n_train == 9
    free = training.LocalEpoch(training.Recipe.of(cfg.learning), 0)  # no guard: the caller filters
    assert free.run(base, [*samples, late], 1).n_train == 9


def test_lr_decay_is_a_function_of_the_round_only() -> None:
    constant = training.Recipe(lr=0.002)
    assert [constant.lr_at(r) for r in (1, 2, 50)] == [0.002] * 3
    decay = training.Recipe(lr=0.002, lr_decay_rounds=10)
    assert decay.lr_at(1) == 0.002
    assert decay.lr_at(11) == pytest.approx(0.001)  # halved after tau rounds
    assert decay.lr_at(21) == pytest.approx(0.002 / 3)
    rates = [decay.lr_at(r) for r in range(1, 200)]
    assert all(a > b for a, b in zip(rates, rates[1:], strict=False))
    assert training.Recipe.of(Config().replace("learning", lr_decay_rounds=10).learning).lr_decay_rounds == 10


def test_a_decayed_round_trains_at_its_rate() -> None:
    """Round r of a decaying recipe gives the bits of a constant recipe at lr_at(r)."""
    samples = _line_samples(25, seed=5)
    base = model.initial_weights(7, kind="delta")
    decayed = training.make_train(2, _cfg("delta").replace("learning", lr_decay_rounds=4)).run(base, samples, 9)
    cfg = _cfg("delta").replace("learning", lr=0.001 * 4 / (4 + 9 - 1))
    plain = training.make_train(2, cfg).run(base, samples, 9)
    assert decayed.weights.tobytes() == plain.weights.tobytes()
    undecayed = training.make_train(2, _cfg("delta")).run(base, samples, 9)
    assert np.abs(decayed.weights - base).sum() < np.abs(undecayed.weights - base).sum()
