"""The context forecaster: its size, its starting point, its set of neighbours, its frame."""

from __future__ import annotations

import numpy as np
import pytest

from flowfl.learning import model
from flowfl.wire import codec
from flowfl.wire.context import CONTEXT_DTYPE, CONTEXT_FEATURES, CONTEXT_STEPS, OTHERS
from flowfl.wire.messages import Sample


def _batch(n: int = 6, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    track = np.cumsum(rng.normal(0.0, 0.01, size=(n, model.OBSERVED, 2)), axis=1)
    ctx = rng.normal(0.0, 0.3, size=(n, model.OBSERVED, CONTEXT_FEATURES))
    ctx[:, :, OTHERS.start + 2:OTHERS.stop:3] = rng.integers(0, 2, size=(n, model.OBSERVED, 4))
    return np.concatenate([track, ctx], axis=2).astype(np.float32)


def test_size_and_update_bytes_stay_under_four_delta_models() -> None:
    ctx, delta = model.weight_spec("context").size, model.weight_spec("delta").size
    assert (ctx, delta) == (5424, 3040)
    w = model.initial_weights(0, kind="context")
    nbytes = len(codec.encode_update(20, 0.1, w))
    assert nbytes < 4 * len(codec.encode_update(20, 0.1, model.initial_weights(0, kind="delta")))


def test_untrained_it_is_the_delta_models_line() -> None:
    x = _batch()
    ctx_pred = model.Predictor("context").predict(model.initial_weights(3, kind="context"), x)
    line = model.Predictor("delta").predict(model.initial_weights(3, kind="delta"), x[:, :, :2])
    np.testing.assert_allclose(ctx_pred, line, atol=1e-6)


def _trained_like(seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (model.initial_weights(seed, kind="context") + rng.normal(0, 0.1, 5424)).astype(np.float32)


def test_the_neighbour_slots_are_a_set_and_it_sees_them() -> None:
    w = _trained_like()
    x = _batch()
    p = model.Predictor("context")
    base = p.predict(w, x)
    swapped = x.copy()
    o = 2 + OTHERS.start
    swapped[:, :, o:o + 3], swapped[:, :, o + 6:o + 9] = x[:, :, o + 6:o + 9], x[:, :, o:o + 3]
    np.testing.assert_allclose(p.predict(w, swapped), base, atol=1e-6)  # slot order does not matter
    moved = x.copy()
    moved[:, -1, o:o + 2] += 1.0  # move a neighbour: the model sees it
    assert not np.allclose(p.predict(w, moved), base)
    gone = x.copy()
    gone[:, :, o + 2:o + 12:3] = 0.0  # nobody in any slot: their positions no longer matter
    scrambled = gone.copy()
    scrambled[:, :, o:o + 2] += 5.0
    np.testing.assert_allclose(p.predict(w, scrambled), p.predict(w, gone), atol=1e-6)


def _turn(v: np.ndarray, a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def test_turning_the_samples_frame_turns_the_forecast() -> None:
    """It works in the neighbour's motion frame: the same scene seen from an observer that faced
    another way at the sample's start (positions, headings and the light turned, the body-frame
    proximity rays unchanged) gets the same forecast, turned."""
    w = _trained_like(4)
    x = _batch(seed=5)
    x[:, :, :2] += np.linspace(0, 0.3, model.OBSERVED)[None, :, None]  # a clear direction of motion
    a = 0.7
    turned = x.copy()
    turned[:, :, 0:2] = _turn(x[:, :, 0:2], a)
    for c in (0, 2, 4, 7, 10, 13, 24):  # own_xy, own_heading, the 4 slots' x, y, light
        turned[:, :, 2 + c:4 + c] = _turn(x[:, :, 2 + c:4 + c], a)
    p = model.Predictor("context")
    np.testing.assert_allclose(p.predict(w, turned), _turn(p.predict(w, x), a), atol=2e-5)


def test_windows_need_the_context_and_put_it_after_the_track() -> None:
    rng = np.random.default_rng(2)
    ctx = rng.normal(size=(CONTEXT_STEPS, CONTEXT_FEATURES)).astype(CONTEXT_DTYPE)
    s = Sample(0, 1, 10, rng.normal(size=(100, 2)), context=ctx)
    x, y = model.windows([s], width=model.input_width("context"))
    assert x.shape == (1, model.OBSERVED, 28) and y.shape == (1, model.PREDICTED, 2)
    np.testing.assert_array_equal(x[0, :, 2:], ctx)
    np.testing.assert_array_equal(x[0, :, :2], s.xy[:32].astype(np.float32))
    with pytest.raises(ValueError, match="record_context = true"):
        model.windows([Sample(0, 1, 10, s.xy)], width=28)
