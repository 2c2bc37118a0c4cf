"""Unit tests of the forecaster, windowing, the split, weight vectors and the local trainer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from flowfl.learning.model import (
    FIT_STEPS,
    MODELS,
    DeltaForecaster,
    Forecaster,
    Predictor,
    Trainer,
    WeightSpec,
    flatten,
    initial_weights,
    input_width,
    load_flat,
    split,
    weight_spec,
    windows,
)
from flowfl.wire.messages import Sample

ROOT = Path(__file__).resolve().parents[2]


def _line_samples(n: int, seed: int, length: int = 100) -> list[Sample]:
    """Straight-line trajectories at 5-10 cm/s (0.5-1 cm per step) from random starts."""
    rng = np.random.default_rng(seed)
    samples = []
    for i in range(n):
        start = rng.uniform(-1.0, 1.0, size=2)
        angle = rng.uniform(0.0, 2 * np.pi)
        speed = rng.uniform(0.005, 0.01)
        steps = np.arange(length)[:, None]
        xy = start + steps * speed * np.array([np.cos(angle), np.sin(angle)])
        samples.append(Sample(observer=0, neighbour=i % 7, start=10 * i, xy=xy,
                              context=_context(np.random.default_rng([seed, i]))))
    return samples


def _context(rng: np.random.Generator) -> np.ndarray:
    """A made-up context (the context model reads it; the other kinds ignore it)."""
    from flowfl.wire.context import CONTEXT_DTYPE, CONTEXT_FEATURES, CONTEXT_STEPS, OTHERS

    ctx = rng.normal(0.0, 0.3, size=(CONTEXT_STEPS, CONTEXT_FEATURES))
    ctx[:, OTHERS.start + 2:OTHERS.stop:3] = rng.integers(0, 2, size=(CONTEXT_STEPS, 4))
    return ctx.astype(CONTEXT_DTYPE)


def _windows(kind: str, samples: list[Sample]) -> tuple[np.ndarray, np.ndarray]:
    return windows(samples, width=input_width(kind))


def test_forecaster_shapes() -> None:
    model = Forecaster()
    out = model(torch.zeros(5, 32, 2))
    assert out.shape == (5, 48, 2)
    assert Forecaster(hidden=8, predicted=10)(torch.zeros(3, 32, 2)).shape == (3, 10, 2)


def test_weight_spec() -> None:
    spec = weight_spec()
    assert spec.size == 2912  # LSTM(2, 16): 4*16*(2+16) + 2*64; Linear(16, 96): 16*96 + 96
    assert spec.names == (
        "lstm.weight_ih_l0",
        "lstm.weight_hh_l0",
        "lstm.bias_ih_l0",
        "lstm.bias_hh_l0",
        "dense.weight",
        "dense.bias",
    )
    assert spec.shapes[1] == (64, 16)
    assert weight_spec(hidden=32).size == 4 * 32 * 34 + 2 * 128 + 32 * 96 + 96
    assert WeightSpec.of(Forecaster()) == spec


def test_windows_cut_observed_and_predicted() -> None:
    xy = np.arange(200, dtype=np.float64).reshape(100, 2)
    X, Y = windows([Sample(0, 1, 0, xy), Sample(0, 2, 5, xy + 1)])
    assert X.shape == (2, 32, 2) and Y.shape == (2, 48, 2)
    assert X.dtype == np.float32 and Y.dtype == np.float32
    np.testing.assert_array_equal(X[0], xy[:32])
    np.testing.assert_array_equal(Y[0], xy[32:80])
    np.testing.assert_array_equal(Y[1, -1], xy[79] + 1)


def test_windows_reject_short_samples_and_accept_none() -> None:
    with pytest.raises(ValueError):
        windows([Sample(0, 1, 0, np.zeros((79, 2)))])
    with pytest.raises(ValueError):
        windows([Sample(0, 1, 0, np.zeros((100, 3)))])
    X, Y = windows([Sample(0, 1, 0, np.zeros((80, 2)))])
    assert X.shape == (1, 32, 2) and Y.shape == (1, 48, 2)
    X, Y = windows([])
    assert X.shape == (0, 32, 2) and Y.shape == (0, 48, 2)


def test_split_first_80_percent_in_time_train() -> None:
    samples = _line_samples(10, seed=0)
    shuffled = [samples[i] for i in np.random.default_rng(3).permutation(10)]
    train, validation = split(shuffled)
    assert [s.start for s in train] == [s.start for s in samples[:8]]
    assert [s.start for s in validation] == [s.start for s in samples[8:]]
    assert [len(p) for p in split(_line_samples(60, 0))] == [48, 12]
    assert [len(p) for p in split(_line_samples(20, 0))] == [16, 4]
    assert [len(p) for p in split(_line_samples(3, 0))] == [2, 1]
    assert [len(p) for p in split(_line_samples(1, 0))] == [1, 0]
    assert split([]) == ([], [])


def test_initial_weights_are_seeded() -> None:
    a, b = initial_weights(7), initial_weights(7)
    assert a.dtype == np.float32 and a.shape == (2912,)
    assert a.tobytes() == b.tobytes()
    assert a.tobytes() != initial_weights(8).tobytes()
    assert np.isfinite(a).all()
    assert initial_weights(7, hidden=32).size == weight_spec(hidden=32).size
    model = Forecaster()
    load_flat(model, a)
    bias = model.lstm.bias_ih_l0.detach().numpy()
    np.testing.assert_array_equal(bias[16:32], 1.0)  # forget gate
    np.testing.assert_array_equal(np.delete(bias, np.s_[16:32]), 0.0)
    w_hh = model.lstm.weight_hh_l0.detach().numpy().astype(np.float64)
    np.testing.assert_allclose(w_hh.T @ w_hh, np.eye(16), atol=1e-5)  # orthonormal columns


_CHILD = """
import hashlib, numpy as np
from flowfl.learning.model import Trainer, initial_weights
from tests.unit.test_model import _line_samples
from flowfl.learning.model import windows
w = initial_weights(11)
X, Y = windows(_line_samples(20, seed=5))
new, loss = Trainer("paper", 16, 1e-3, 8, seed=3).train_epoch(w, X, Y, epoch_seed=2)
print(hashlib.sha256(w.tobytes()).hexdigest(), hashlib.sha256(new.tobytes()).hexdigest())
"""


def test_flatten_load_round_trip() -> None:
    model = Forecaster()
    flat = np.random.default_rng(0).normal(size=2912).astype(np.float32)
    load_flat(model, flat)
    back = flatten(model)
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back, flat)
    other = Forecaster()
    load_flat(other, back)
    x = torch.randn(4, 32, 2)
    model.eval()
    other.eval()
    assert torch.equal(model(x), other(x))


def test_load_flat_rejects_wrong_size() -> None:
    model = Forecaster()
    with pytest.raises(ValueError):
        load_flat(model, np.zeros(2911, np.float32))
    with pytest.raises(ValueError):
        load_flat(model, np.zeros((2, 1456), np.float32))
    with pytest.raises(ValueError):
        load_flat(Forecaster(hidden=32), initial_weights(0))


def test_train_epoch_is_deterministic() -> None:
    X, Y = windows(_line_samples(30, seed=1))
    w = initial_weights(0)
    a, loss_a = Trainer("paper", 16, 1e-3, 8, seed=4).train_epoch(w, X, Y, epoch_seed=9)
    trainer = Trainer("paper", 16, 1e-3, 8, seed=4)
    b, loss_b = trainer.train_epoch(w, X, Y, epoch_seed=9)
    assert a.tobytes() == b.tobytes() and loss_a == loss_b
    # Reusing the trainer gives the same result: the optimizer state is reset each round.
    trainer.train_epoch(b, X, Y, epoch_seed=1)
    c, _ = trainer.train_epoch(w, X, Y, epoch_seed=9)
    assert c.tobytes() == a.tobytes()
    # Another epoch seed or robot seed shuffles and drops out differently.
    assert trainer.train_epoch(w, X, Y, epoch_seed=10)[0].tobytes() != a.tobytes()
    assert Trainer("paper", 16, 1e-3, 8, seed=5).train_epoch(w, X, Y, 9)[0].tobytes() != a.tobytes()
    # The input weights are not modified.
    assert w.tobytes() == initial_weights(0).tobytes()


def test_training_lowers_validation_loss() -> None:
    train, validation = split(_line_samples(60, seed=2))
    X, Y = windows(train)
    vX, vY = windows(validation)
    trainer = Trainer("paper", 16, 1e-2, 8, seed=0)
    w = initial_weights(0)
    before = trainer.evaluate(w, vX, vY)
    losses = []
    for epoch in range(15):
        w, loss = trainer.train_epoch(w, X, Y, epoch_seed=epoch)
        losses.append(loss)
    after = trainer.evaluate(w, vX, vY)
    assert after < 0.2 * before, (before, after)
    assert losses[-1] < losses[0]


def test_steps_run_several_passes() -> None:
    X, Y = windows(_line_samples(10, seed=3))
    w = initial_weights(0)
    one = Trainer("paper", 16, 1e-3, 4, seed=0).train_epoch(w, X, Y, 0)[0]
    many = Trainer("paper", 16, 1e-3, 4, seed=0, steps=10).train_epoch(w, X, Y, 0)[0]
    first_pass = Trainer("paper", 16, 1e-3, 4, seed=0, steps=3).train_epoch(w, X, Y, 0)[0]
    assert first_pass.tobytes() == one.tobytes()  # 10 samples in batches of 4: 3 steps a pass
    assert many.tobytes() != one.tobytes()


@pytest.mark.parametrize("kind", MODELS)
def test_predict_and_evaluate_agree(kind: str) -> None:
    X, Y = _windows(kind, _line_samples(7, seed=4))
    trainer = Trainer(kind)
    w = initial_weights(1, kind=kind)
    pred = Predictor(kind).predict(w, X)
    assert pred.shape == (7, 48, 2) and pred.dtype == np.float32
    mse = float(np.mean((pred.astype(np.float64) - Y) ** 2))
    assert trainer.evaluate(w, X, Y) == pytest.approx(mse, rel=1e-5)
    np.testing.assert_array_equal(Predictor(kind).predict(w, X), pred)  # eval mode: no dropout
    assert np.isnan(trainer.evaluate(w, X[:0], Y[:0]))


def test_kinds_have_different_sizes_and_refuse_each_other() -> None:
    assert MODELS == ("paper", "delta", "context")
    paper, delta = weight_spec("paper"), weight_spec("delta")
    assert paper.size == 2912 and delta.size == 3040  # 4 inputs: 4*16*(4+16) + 2*64 + 16*96 + 96
    assert paper.names == delta.names and WeightSpec.of(DeltaForecaster()) == delta
    X, _ = windows(_line_samples(2, seed=0))
    with pytest.raises(ValueError, match=r"\(2912 values\), a .delta. model with hidden 16 has 3040"):
        Predictor("delta").predict(initial_weights(0), X)
    with pytest.raises(ValueError, match=r"\(3040 values\), a .paper. model with hidden 16 has 2912"):
        Trainer("paper").train_epoch(initial_weights(0, kind="delta"), *windows(_line_samples(2, 0)), 0)
    with pytest.raises(ValueError, match="unknown model kind 'tiny'"):
        Trainer("tiny")
    with pytest.raises(ValueError, match="unknown model kind"):
        Predictor(16)  # type: ignore[arg-type]


def test_untrained_delta_model_is_a_fitted_straight_line() -> None:
    """The delta model's dense layer starts at zero: it extrapolates a least-squares line."""
    X, Y = windows(_line_samples(5, seed=6))
    rng = np.random.default_rng(0)
    X = X + rng.normal(scale=0.005, size=X.shape).astype(np.float32)  # noisy observations
    w = initial_weights(3, kind="delta")
    pred = Predictor("delta").predict(w, X)
    t = np.arange(32 - FIT_STEPS, 32)
    line = np.empty((5, 48, 2))
    for i in range(5):
        for c in range(2):
            slope, intercept = np.polyfit(t, X[i, -FIT_STEPS:, c].astype(np.float64), 1)
            line[i, :, c] = intercept + slope * np.arange(32, 80)
    np.testing.assert_allclose(pred, line, atol=1e-5)
    # Straight lines: constant velocity is almost exact, the paper's untrained model is not.
    clean, truth = windows(_line_samples(5, seed=6))
    err = np.abs(Predictor("delta").predict(w, clean) - truth).max()
    assert err < 1e-4
    assert np.abs(Predictor("paper").predict(initial_weights(3), clean) - truth).max() > 100 * err


def test_delta_model_is_translation_invariant() -> None:
    """Displacement inputs: shifting a trajectory shifts its forecast by the same amount."""
    X, _ = windows(_line_samples(6, seed=7))
    trainer = Trainer("delta", lr=1e-2, batch_size=4, seed=1)
    w, _ = trainer.train_epoch(initial_weights(0, kind="delta"), X, windows(_line_samples(6, seed=7))[1], 0)
    shift = np.array([0.7, -0.4], np.float32)
    p = Predictor("delta")
    np.testing.assert_allclose(p.predict(w, X + shift), p.predict(w, X) + shift, atol=1e-5)


@pytest.mark.parametrize("kind", MODELS)
def test_both_kinds_learn_braking(kind: str) -> None:
    """Braking neighbours are not constant velocity: either kind learns it on validation data."""
    rng = np.random.default_rng(8)
    samples = []
    for i in range(80):
        heading = rng.uniform(0, 2 * np.pi)
        speed = rng.uniform(0.01, 0.02) * 0.97 ** np.arange(100)
        xy = np.cumsum(speed[:, None] * [np.cos(heading), np.sin(heading)], 0) + rng.uniform(-1, 1, 2)
        samples.append(Sample(0, i % 5, 10 * i, xy, context=np.zeros((32, 26), np.float32)))
    train, validation = split(samples)
    (X, Y), (vX, vY) = _windows(kind, train), _windows(kind, validation)
    trainer = Trainer(kind, lr=1e-2 if kind == "paper" else 3e-3, batch_size=8, seed=0)
    w = initial_weights(0, kind=kind)
    before = trainer.evaluate(w, vX, vY)
    for epoch in range(10):
        w, _ = trainer.train_epoch(w, X, Y, epoch_seed=epoch)
    assert trainer.evaluate(w, vX, vY) < 0.5 * before


def test_trainer_rejects_bad_input() -> None:
    trainer = Trainer()
    w = initial_weights(0)
    X, Y = windows(_line_samples(3, seed=0))
    with pytest.raises(ValueError):
        trainer.train_epoch(w, X[:0], Y[:0], 0)
    with pytest.raises(ValueError):
        trainer.train_epoch(w, X, Y[:, :40], 0)
    with pytest.raises(ValueError):
        trainer.train_epoch(w[:-1], X, Y, 0)
    assert torch.get_num_threads() == 1


def _torch_optim_epoch(trainer: Trainer, weights, X, Y, epoch_seed: int, steps: int | None, foreach: bool):
    """The local epoch written with torch.optim.RMSprop and numpy indexing (the reference)."""
    from flowfl.learning.model import RMSPROP_EPSILON, RMSPROP_RHO, flatten, load_flat

    net = trainer.model
    opt = torch.optim.RMSprop(net.parameters(), lr=trainer.lr, alpha=RMSPROP_RHO, eps=RMSPROP_EPSILON,
                              foreach=foreach)
    x, y = torch.from_numpy(X), torch.from_numpy(Y)
    load_flat(net, weights)
    rng = np.random.default_rng([trainer.seed, epoch_seed])
    generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
    net.train()
    total, seen = 0.0, 0
    for idx in trainer._batches(rng, len(X), steps):
        opt.zero_grad(set_to_none=True)
        loss = torch.nn.MSELoss()(net(x[idx], generator=generator), y[idx])
        loss.backward()
        opt.step()
        total += loss.item() * len(idx)
        seen += len(idx)
    return flatten(net), total / seen


@pytest.mark.parametrize("kind", ["paper", "delta"])
def test_the_epoch_equals_torch_rmsprop_bit_for_bit(kind: str) -> None:
    """The hand-written RMSProp step is torch.optim.RMSprop's, in both of its implementations."""
    X, Y = windows(_line_samples(23, seed=5))
    w = initial_weights(3, kind=kind)
    for foreach in (False, True):
        ours, ref = Trainer(kind, 16, 1e-2, 8, seed=6), Trainer(kind, 16, 1e-2, 8, seed=6)
        a = b = w
        for epoch, steps in enumerate((None, 23, 7, 40)):
            a, loss_a = ours.train_epoch(a, X, Y, epoch_seed=epoch, steps=steps)
            b, loss_b = _torch_optim_epoch(ref, b, X, Y, epoch, steps, foreach)
            assert a.tobytes() == b.tobytes() and loss_a == loss_b, (foreach, epoch)
        assert a.tobytes() != w.tobytes()
