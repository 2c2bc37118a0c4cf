"""Unit tests of the forecaster, windowing, the split, weight vectors and the local trainer."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from flowfl.core.model import (
    Forecaster,
    Trainer,
    WeightSpec,
    flatten,
    initial_weights,
    load_flat,
    split,
    weight_spec,
    windows,
)
from flowfl.wire.messages import Sample

ROOT = Path(__file__).resolve().parents[1]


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
        samples.append(Sample(observer=0, neighbour=i % 7, start=10 * i, xy=xy))
    return samples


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
from flowfl.core.model import Trainer, initial_weights
from tests.test_model import _line_samples
from flowfl.core.model import windows
w = initial_weights(11)
X, Y = windows(_line_samples(20, seed=5))
new, loss = Trainer(16, 1e-3, 8, seed=3).train_epoch(w, X, Y, epoch_seed=2)
print(hashlib.sha256(w.tobytes()).hexdigest(), hashlib.sha256(new.tobytes()).hexdigest())
"""


def test_weights_are_bit_identical_across_processes() -> None:
    out = subprocess.run(
        [sys.executable, "-c", _CHILD], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    w = initial_weights(11)
    X, Y = windows(_line_samples(20, seed=5))
    new, _ = Trainer(16, 1e-3, 8, seed=3).train_epoch(w, X, Y, epoch_seed=2)
    expected = (
        f"{hashlib.sha256(w.tobytes()).hexdigest()} {hashlib.sha256(new.tobytes()).hexdigest()}"
    )
    assert out.stdout.strip() == expected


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
    a, loss_a = Trainer(16, 1e-3, 8, seed=4).train_epoch(w, X, Y, epoch_seed=9)
    trainer = Trainer(16, 1e-3, 8, seed=4)
    b, loss_b = trainer.train_epoch(w, X, Y, epoch_seed=9)
    assert a.tobytes() == b.tobytes() and loss_a == loss_b
    # Reusing the trainer gives the same result: the optimizer state is reset each round.
    trainer.train_epoch(b, X, Y, epoch_seed=1)
    c, _ = trainer.train_epoch(w, X, Y, epoch_seed=9)
    assert c.tobytes() == a.tobytes()
    # Another epoch seed or robot seed shuffles and drops out differently.
    assert trainer.train_epoch(w, X, Y, epoch_seed=10)[0].tobytes() != a.tobytes()
    assert Trainer(16, 1e-3, 8, seed=5).train_epoch(w, X, Y, 9)[0].tobytes() != a.tobytes()
    # The input weights are not modified.
    assert w.tobytes() == initial_weights(0).tobytes()


def test_training_lowers_validation_loss() -> None:
    train, validation = split(_line_samples(60, seed=2))
    X, Y = windows(train)
    vX, vY = windows(validation)
    trainer = Trainer(16, 1e-2, 8, seed=0)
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
    one = Trainer(16, 1e-3, 4, seed=0).train_epoch(w, X, Y, 0)[0]
    many = Trainer(16, 1e-3, 4, seed=0, steps=10).train_epoch(w, X, Y, 0)[0]
    first_pass = Trainer(16, 1e-3, 4, seed=0, steps=3).train_epoch(w, X, Y, 0)[0]
    assert first_pass.tobytes() == one.tobytes()  # 10 samples in batches of 4: 3 steps a pass
    assert many.tobytes() != one.tobytes()


def test_predict_and_evaluate_agree() -> None:
    X, Y = windows(_line_samples(7, seed=4))
    trainer = Trainer()
    w = initial_weights(1)
    pred = trainer.predict(w, X)
    assert pred.shape == (7, 48, 2) and pred.dtype == np.float32
    mse = float(np.mean((pred.astype(np.float64) - Y) ** 2))
    assert trainer.evaluate(w, X, Y) == pytest.approx(mse, rel=1e-5)
    np.testing.assert_array_equal(trainer.predict(w, X), pred)  # eval mode: no dropout
    assert np.isnan(trainer.evaluate(w, X[:0], Y[:0]))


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
