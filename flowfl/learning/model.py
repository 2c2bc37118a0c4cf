"""The trajectory forecasters: the paper's (Section IV-A, "ML model architecture") and ours.

Three built-in kinds (`MODELS`, chosen by `[learning] model`; a plug-in's `package.module:name` is
built the same way, `flowfl.learning.plugins.ForecasterFactory`), all mapping the 32 observed
absolute positions of a neighbour (in the observer's frame fixed at the sample's start) to its 48
next absolute positions, trained with MSE on positions and RMSProp:

- "paper" (`Forecaster`): the paper's architecture, below.
- "delta" (`DeltaForecaster`): the same LSTM + dense budget fed scaled per-step displacements,
  predicting a correction on top of the constant-velocity extrapolation; see its docstring.
- "context" (`ContextForecaster`): the delta model's recipe in the neighbour's own motion frame,
  with what the observer sensed at each observed step (`flowfl.wire.context`) beside the track.

Paper model: one LSTM layer (16 units, no returned sequences: only the last hidden state) over the 32
observed (x, y) positions of a neighbour, dropout 0.2, and a dense layer to 96 values reshaped to
48 predicted (x, y) positions. MSE loss, RMSProp. Each learner trains one local epoch per round on
its own samples, split in time 80/20 into training and validation (Section V, "Dataset split").

Weights travel as one flat float32 vector in the order of `WeightSpec` (`weight_spec(kind,
hidden)`; the two kinds have different sizes); `initial_weights` gives the common starting point
every robot derives from a shared seed, `Trainer` turns (global weights, local samples) into
(new weights, training loss), and `Predictor` forecasts absolute positions with either kind.
The local-epoch recipe around `Trainer` (split, batches per epoch, seeds) is in
`flowfl.learning.training`.

Departures from the authors' TensorFlow scripts, on purpose:
- No masking layer: the scripts mask the value -10 for padding, but a recorded sample is always
  complete (an interrupted trajectory is dropped), so there is nothing to mask.
- torch's LSTM has two bias vectors per gate where Keras has one, so the flat vector holds 2,912
  values (hidden 16) instead of Keras's 2,848. The model computes the same function family.
- Initial weights follow Keras's defaults (Glorot-uniform input and dense kernels, orthogonal
  recurrent kernel, zero biases with forget-gate bias 1), drawn with numpy so that they do not
  depend on torch's random streams.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from flowfl.config import LEARNING_MODELS, is_plugin_path
from flowfl.learning.plugins import build_forecaster, plugin_initial_weights
from flowfl.wire.context import CONTEXT_FEATURES, LIGHT, OTHERS, OWN_HEADING, OWN_XY, PROXIMITY
from flowfl.wire.context import NEIGHBOURS as CONTEXT_NEIGHBOURS
from flowfl.wire.messages import N_PROXIMITY, Sample

#: Observed steps fed to the LSTM (3.2 s at 10 steps per second).
OBSERVED = 32
#: Predicted steps (4.8 s).
PREDICTED = 48
#: Defaults of the paper's text (the released scripts used 32 LSTM units).
HIDDEN = 16
DROPOUT = 0.2
#: Keras's RMSprop defaults, which the scripts used (`optimizer='rmsprop'`).
LEARNING_RATE = 1e-3
RMSPROP_RHO = 0.9
RMSPROP_EPSILON = 1e-7
BATCH_SIZE = 32


#: Column slices of the context part of a context model's input (the context's own columns).
OTHERS_COLS, OWN_XY_COLS, OWN_HEADING_COLS, PROXIMITY_COLS, LIGHT_COLS = OTHERS, OWN_XY, OWN_HEADING, PROXIMITY, LIGHT

#: Forecaster kinds (`[learning] model`).
MODELS = LEARNING_MODELS


def check_kind(kind: str) -> str:
    """Return `kind` if it is one of MODELS or a plug-in's dotted path, else raise ValueError."""
    if kind not in MODELS and not is_plugin_path(kind):
        raise ValueError(f"unknown model kind {kind!r}, expected one of {', '.join(MODELS)} "
                         "or a plug-in's package.module:name")
    return kind


class Forecaster(nn.Module):
    """The paper's model: LSTM + dense, (N, observed, 2) positions -> (N, predicted, 2) positions."""

    KIND = "paper"
    INPUTS = 2

    def __init__(
        self,
        hidden: int = HIDDEN,
        dropout: float = DROPOUT,
        observed: int = OBSERVED,
        predicted: int = PREDICTED,
    ) -> None:
        super().__init__()
        if hidden < 1 or observed < 2 or predicted < 1:
            raise ValueError("hidden and predicted must be positive, observed at least 2")
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {dropout}")
        self.hidden = hidden
        self.dropout = dropout
        self.observed = observed
        self.predicted = predicted
        self.lstm = nn.LSTM(input_size=self.INPUTS, hidden_size=hidden, batch_first=True)
        self.dense = nn.Linear(hidden, predicted * 2)

    def forward(self, x: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Predict; in training mode draw the dropout mask from `generator` (global RNG if None)."""
        return self.dense(self._encode(x, generator)).reshape(-1, self.predicted, 2)

    def _encode(self, features: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        """The LSTM's last hidden state, with dropout in training mode.

        Dropout is written out rather than taken from `nn.Dropout` so that its mask comes from
        an explicit generator: a seeded epoch then repeats exactly without touching torch's
        global random state.
        """
        _, (h, _) = self.lstm(features)
        last = h[-1]
        if self.training and self.dropout > 0.0:
            keep = 1.0 - self.dropout
            mask = torch.rand(last.shape, generator=generator, dtype=last.dtype) < keep
            last = last * mask / keep
        return last


#: DeltaForecaster: metres per unit of its displacement inputs (a neighbour moves ~1-2 cm/step).
DISPLACEMENT_SCALE = 0.02
#: DeltaForecaster: metres per unit of its position inputs (positions relative to the last one).
POSITION_SCALE = 0.2
#: DeltaForecaster: metres per unit of its dense outputs (corrections on constant velocity).
CORRECTION_SCALE = 0.1
#: DeltaForecaster: observed steps its straight-line fit uses (chosen on avoidance training data:
#: ADE of the bare line 0.0446 m over 12 steps, 0.0366 over 24, 0.0380 over 32).
FIT_STEPS = 24


class DeltaForecaster(Forecaster):
    """Our forecaster: displacements in, a correction on a fitted constant velocity out.

    The inputs are, per observed step after the first, the step's displacement and the position
    relative to the last observed one, each scaled to O(1) (`DISPLACEMENT_SCALE`,
    `POSITION_SCALE`): translation-free, so the LSTM learns motion rather than where in the
    frame the neighbour happens to be. The output is a constant-velocity extrapolation plus the
    dense layer's correction times `CORRECTION_SCALE` at each predicted step. The extrapolation
    is a least-squares straight line through the last `FIT_STEPS` observed positions (a fixed
    linear smoother, no weights): observations are noisy, and on the avoidance training data
    this line forecasts better than any mean-displacement velocity anchored at the noisy last
    position. The dense layer starts at zero, so the untrained model is that line, and the loss
    stays the MSE on absolute positions (metres^2).

    4 inputs instead of 2: 3,040 weights for hidden 16 (the paper's model has 2,912).
    """

    KIND = "delta"
    INPUTS = 4

    def forward(self, x: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Predict absolute positions from absolute observed positions."""
        return self._on_the_line(x, self.dense(self._encode(self._track_features(x), generator)))

    @staticmethod
    def _track_features(track: torch.Tensor) -> torch.Tensor:
        """The LSTM's inputs: each step's displacement and its position relative to the last one, scaled."""
        last = track[:, -1:, :]
        step = track[:, 1:] - track[:, :-1]
        return torch.cat([step / DISPLACEMENT_SCALE, (track[:, 1:] - last) / POSITION_SCALE], dim=2)

    def _on_the_line(self, track: torch.Tensor, dense_out: torch.Tensor) -> torch.Tensor:
        """The fitted line through the track's last points, plus the dense layer's correction."""
        correction = dense_out.reshape(-1, self.predicted, 2)
        anchor_w, velocity_w = _line_fit(min(FIT_STEPS, self.observed), track.dtype)
        tail = track[:, -anchor_w.shape[0]:, :]
        anchor = torch.einsum("t,ntc->nc", anchor_w, tail)
        velocity = torch.einsum("t,ntc->nc", velocity_w, tail)
        ahead = torch.arange(1, self.predicted + 1, dtype=track.dtype).reshape(1, -1, 1)
        return anchor[:, None, :] + ahead * velocity[:, None, :] + CORRECTION_SCALE * correction


#: ContextForecaster: width of its neighbour and sensor encodings.
CONTEXT_HIDDEN = 16


class ContextForecaster(DeltaForecaster):
    """The delta model plus what the observer sensed (`flowfl.wire.context`): kind "context".

    Input: per observed step the tracked robot's position (2 columns, as every kind) followed by
    the sample's context row (`CONTEXT_FEATURES` columns), so X is (N, observed, 2 + 26).

    Everything is first turned into the neighbour's *motion frame*: x along the velocity of the
    least-squares line through its last `FIT_STEPS` points (the delta model's line), y to its left.
    An obstacle on the left then looks the same whichever way the observer faced at the sample's
    start, so the small network need not learn every rotation of every situation; its output is a
    correction in that frame, turned back and added to the line. Per observed step after the
    first, the LSTM reads:
    - the track: the step's displacement and its position relative to the last one (the delta
      model's features, 4 values);
    - the other neighbours at that step (`CONTEXT_NEIGHBOURS` slots): each one's position relative
      to the tracked robot at that step and its distance, through one shared layer
      (`CONTEXT_HIDDEN`, tanh), averaged over the slots that hold a robot (zero when none does):
      a set, so the slots' order does not matter;
    - the observer's own sensing at that step: its position relative to the tracked robot, its
      displacement, its heading, its proximity rays and its light vector, through one layer
      (`CONTEXT_HIDDEN`, tanh).
    The dense layer maps the last hidden state to the correction, and starts at zero, so the
    untrained model is the delta model's line. The information ablation (`reports/context/`) feeds
    the same model context with parts zeroed, not a different model.
    """

    KIND = "context"
    WIDTH = 2 + CONTEXT_FEATURES
    INPUTS = 4 + 2 * CONTEXT_HIDDEN

    def __init__(self, hidden: int = HIDDEN, dropout: float = DROPOUT, observed: int = OBSERVED,
                 predicted: int = PREDICTED) -> None:
        super().__init__(hidden, dropout, observed, predicted)
        self.neighbour = nn.Linear(3, CONTEXT_HIDDEN)
        self.own = nn.Linear(2 + 2 + 2 + N_PROXIMITY + 2, CONTEXT_HIDDEN)

    def forward(self, x: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        track, ctx = x[..., :2], x[..., 2:]
        n, steps = x.shape[0], x.shape[1]
        anchor_w, velocity_w = _line_fit(min(FIT_STEPS, self.observed), track.dtype)
        velocity = torch.einsum("t,ntc->nc", velocity_w, track[:, -anchor_w.shape[0]:, :])
        speed = velocity.norm(dim=1, keepdim=True)
        still = speed < 1e-6
        u = torch.where(still, torch.tensor([1.0, 0.0], dtype=x.dtype), velocity / speed.clamp(min=1e-6))
        ux, uy = u[:, 0].reshape(n, 1, 1), u[:, 1].reshape(n, 1, 1)

        def turn(v: torch.Tensor) -> torch.Tensor:  # (n, ..., 2) sample frame -> motion frame
            shape = v.shape
            v = v.reshape(n, -1, 2)
            return torch.stack([v[..., 0] * ux[:, :, 0] + v[..., 1] * uy[:, :, 0],
                                -v[..., 0] * uy[:, :, 0] + v[..., 1] * ux[:, :, 0]], dim=-1).reshape(shape)

        t = turn(track)
        feats = [self._track_features(t)]  # (n, steps - 1, 4)
        slots = ctx[:, 1:, OTHERS_COLS].reshape(n, steps - 1, CONTEXT_NEIGHBOURS, 3)
        rel = turn(slots[..., :2] - track[:, 1:, None, :]) / POSITION_SCALE
        present = slots[..., 2:]
        enc = torch.tanh(self.neighbour(torch.cat([rel, rel.norm(dim=-1, keepdim=True)], dim=-1))) * present
        feats.append(enc.sum(dim=2) / present.sum(dim=2).clamp(min=1.0))
        own_xy = ctx[..., OWN_XY_COLS]
        own = torch.cat([turn(own_xy[:, 1:] - track[:, 1:]) / POSITION_SCALE,
                         turn(own_xy[:, 1:] - own_xy[:, :-1]) / DISPLACEMENT_SCALE,
                         turn(ctx[:, 1:, OWN_HEADING_COLS]), ctx[:, 1:, PROXIMITY_COLS],
                         turn(ctx[:, 1:, LIGHT_COLS])], dim=2)
        feats.append(torch.tanh(self.own(own)))
        corr = CORRECTION_SCALE * self.dense(self._encode(torch.cat(feats, dim=2), generator)).reshape(
            n, self.predicted, 2)
        back = torch.stack([corr[..., 0] * ux[:, :, 0] - corr[..., 1] * uy[:, :, 0],
                            corr[..., 0] * uy[:, :, 0] + corr[..., 1] * ux[:, :, 0]], dim=-1)
        anchor = torch.einsum("t,ntc->nc", anchor_w, track[:, -anchor_w.shape[0]:, :])
        ahead = torch.arange(1, self.predicted + 1, dtype=track.dtype).reshape(1, -1, 1)
        return anchor[:, None, :] + ahead * velocity[:, None, :] + back


@cache
def _line_fit(n: int, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Weights giving a least-squares line's value at the last of `n` points, and its slope.

    Constants, made once per (n, dtype) and only read afterwards (they were recomputed on every
    forward pass, about 5% of a replay). Made outside inference mode, so that a first call from
    `Trainer.evaluate` does not give training an inference tensor.
    """
    with torch.inference_mode(False):
        t = torch.arange(n, dtype=torch.float64)
        centred = t - t.mean()
        slope = centred / (centred**2).sum()
        at_last = 1.0 / n + centred[-1] * slope
        return at_last.to(dtype), slope.to(dtype)


def build(
    kind: str = "paper",
    hidden: int = HIDDEN,
    dropout: float = DROPOUT,
    predicted: int = PREDICTED,
) -> nn.Module:
    """Build a forecaster of `kind` (one of MODELS, or a plug-in: `plugins.build_forecaster`)."""
    return build_forecaster(check_kind(kind), hidden=hidden, dropout=dropout, predicted=predicted, observed=OBSERVED)


@dataclass(frozen=True)
class WeightSpec:
    """Names and shapes of the parameters, in the order they sit in a flat weight vector."""

    names: tuple[str, ...]
    shapes: tuple[tuple[int, ...], ...]
    kind: str = "paper"

    @property
    def size(self) -> int:
        """Total number of values in a flat vector."""
        return sum(math.prod(s) for s in self.shapes)

    @classmethod
    def of(cls, model: nn.Module) -> WeightSpec:
        """Read the spec of a model."""
        params = list(model.named_parameters())
        return cls(tuple(n for n, _ in params), tuple(tuple(p.shape) for _, p in params),
                   getattr(model, "KIND", "paper"))

    def check(self, flat: np.ndarray) -> None:
        """Raise ValueError unless `flat` is a 1-D vector of `size` values."""
        if flat.ndim != 1 or flat.size != self.size:
            of = ""  # a plug-in's shapes are its own
            if self.kind in MODELS:
                of = f" with hidden {self.shapes[1][1] if len(self.shapes) > 1 else '?'}"
            raise ValueError(
                f"flat weights have shape {flat.shape} ({flat.size} values), a {self.kind!r} model{of} has {self.size}"
            )


@cache
def weight_spec(kind: str = "paper", hidden: int = HIDDEN, predicted: int = PREDICTED) -> WeightSpec:
    """Return the spec of a forecaster of `kind` (2,912 values for the paper's defaults)."""
    return WeightSpec.of(build(kind, hidden=hidden, predicted=predicted))


def flatten(model: nn.Module) -> np.ndarray:
    """Copy a model's parameters into one flat float32 vector (order: `WeightSpec.of(model)`)."""
    with torch.no_grad():
        parts = [p.detach().reshape(-1).numpy() for p in model.parameters()]
    return np.concatenate(parts).astype(np.float32, copy=False)


def load_flat(model: nn.Module, flat: np.ndarray, spec: WeightSpec | None = None) -> None:
    """Copy a flat vector into a model's parameters; raise ValueError if its size is wrong.

    `spec` is the model's `WeightSpec` if the caller holds it (read from the model otherwise).
    """
    flat = np.asarray(flat)
    (spec or WeightSpec.of(model)).check(flat)
    source = np.ascontiguousarray(flat, dtype=np.float32)
    if not source.flags.writeable:  # e.g. decoded from received bytes: torch wants its own copy
        source = source.copy()
    source = torch.from_numpy(source)
    offset = 0
    with torch.no_grad():
        for p in model.parameters():
            n = p.numel()
            p.copy_(source[offset : offset + n].reshape(p.shape))
            offset += n


def initial_weights(
    seed: int, hidden: int = HIDDEN, predicted: int = PREDICTED, *, kind: str = "paper"
) -> np.ndarray:
    """Draw the common initial flat weights from `seed` (numpy only: same seed, same bits).

    Keras's default initialisation, which the authors' model started from: Glorot-uniform
    kernels, an orthogonal recurrent kernel, zero biases except 1 on the forget gate (carried by
    `bias_ih`; `bias_hh` stays 0). torch's gate order (input, forget, cell, output) is Keras's.
    The delta model's dense layer starts at zero (its untrained forecast is constant velocity).
    A plug-in's weights: `flowfl.learning.plugins.plugin_initial_weights`.
    """
    rng = np.random.default_rng(seed)
    spec = weight_spec(kind, hidden, predicted)
    if kind not in MODELS:
        return plugin_initial_weights(rng, spec.shapes)
    parts: dict[str, np.ndarray] = {}
    for name, shape in zip(spec.names, spec.shapes, strict=True):
        if name == "lstm.weight_hh_l0":
            parts[name] = _orthogonal(rng, shape)
        elif name.endswith("weight_ih_l0") or name == "dense.weight":
            fan_out, fan_in = shape
            limit = math.sqrt(6.0 / (fan_in + fan_out))
            parts[name] = rng.uniform(-limit, limit, size=shape)
        else:
            parts[name] = np.zeros(shape)
    parts["lstm.bias_ih_l0"][hidden : 2 * hidden] = 1.0
    for name in ("neighbour.weight", "own.weight"):  # the context model's encoders: Glorot-uniform
        if name in parts:
            fan_out, fan_in = parts[name].shape
            parts[name] = rng.uniform(-math.sqrt(6.0 / (fan_in + fan_out)), math.sqrt(6.0 / (fan_in + fan_out)),
                                      size=parts[name].shape)
    if kind in ("delta", "context"):
        parts["dense.weight"][:] = 0.0
    if kind == "context":  # the context's LSTM inputs start at zero: it starts as a model of the track alone
        parts["lstm.weight_ih_l0"][:, DeltaForecaster.INPUTS:] = 0.0
    flat = np.concatenate([parts[n].reshape(-1) for n in spec.names]).astype(np.float32)
    spec.check(flat)
    return flat


def _orthogonal(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Draw a matrix with orthonormal columns (rows >= columns), as Keras's Orthogonal does."""
    rows, cols = shape
    a = rng.standard_normal((max(rows, cols), min(rows, cols)))
    q, r = np.linalg.qr(a)
    q = q * np.sign(np.diag(r))
    return q if rows >= cols else q.T


def input_width(kind: str) -> int:
    """Columns per observed step of a `kind` model's input: 2 (x, y), or 2 + the context's for "context"."""
    return ContextForecaster.WIDTH if kind == "context" else 2


def windows(
    samples: Sequence[Sample], observed: int = OBSERVED, predicted: int = PREDICTED, *, width: int = 2
) -> tuple[np.ndarray, np.ndarray]:
    """Cut each sample into model input X = xy[:32] and target Y = xy[32:80] (float32).

    One window per sample, taken from its start, as the authors' scripts do: the sample is
    expressed in the observer's frame fixed at its first step, so the observed part is the part
    closest in time to that frame, and one window per trajectory keeps a learner's sample count
    n_k (the FedAvg weight) equal to its number of trajectories. A 100-step sample leaves its
    last 20 steps unused. Raise ValueError for a sample shorter than observed + predicted (80).
    """
    need = observed + predicted
    xs, ys = [], []
    for s in samples:
        xy = np.asarray(s.xy)
        if xy.ndim != 2 or xy.shape[1] != 2:
            raise ValueError(f"sample xy must have shape (length, 2), got {xy.shape}")
        if xy.shape[0] < need:
            raise ValueError(f"sample has {xy.shape[0]} steps, a window needs {need}")
        if width == 2:
            xs.append(xy[:observed])
        else:  # the context model: each observed step's position, then that step's context row
            if s.context is None:
                raise ValueError(f"sample of robot {s.observer} (neighbour {s.neighbour}, step {s.start}) has no "
                                 "context: the model 'context' needs a run recorded with [run] record_context = true")
            if s.context.shape != (observed, width - 2):
                raise ValueError(f"sample context has shape {s.context.shape}, this model reads {(observed, width - 2)}")
            xs.append(np.concatenate([xy[:observed].astype(np.float32), s.context], axis=1))
        ys.append(xy[observed:need])
    if not xs:
        return np.zeros((0, observed, width), np.float32), np.zeros((0, predicted, 2), np.float32)
    return np.stack(xs).astype(np.float32), np.stack(ys).astype(np.float32)


def split(
    samples: Sequence[Sample], train_fraction: float = 0.8
) -> tuple[list[Sample], list[Sample]]:
    """Split a learner's samples in time: the first 80% train, the last 20% validate.

    Samples are ordered by start step (stable for ties). The training part holds
    round(train_fraction * n) samples (half up), as the scripts did; with the default fraction a
    learner with one or two samples trains on all of them and has no validation sample.
    """
    if not 0.0 <= train_fraction <= 1.0:
        raise ValueError(f"train_fraction must be in [0, 1], got {train_fraction}")
    ordered = sorted(samples, key=lambda s: s.start)
    n_train = math.floor(len(ordered) * train_fraction + 0.5)
    return ordered[:n_train], ordered[n_train:]


class Trainer:
    """One robot's local learner: one model and one RMSProp instance, reused every round.

    Not thread-safe: use one Trainer per thread. Creating one sets torch to one intra-op thread
    for the whole process (one thread per robot).

    The RMSProp state (running mean of squared gradients) is reset at the start of every
    `train_epoch`: a FedAvg client starts each round from the global weights with a fresh
    optimizer, as the authors' scripts did (a new compiled Keras model per round). Carrying the
    state over would tie a robot's update to its own past rounds, which the aggregate erased.

    `seed` is the robot's own stream (e.g. derived from its id); together with `epoch_seed` it
    fixes the shuffle and the dropout masks of an epoch, so (seed, epoch_seed, weights, data)
    gives bit-identical new weights in any process.
    """

    def __init__(
        self,
        kind: str = "paper",
        hidden: int = HIDDEN,
        lr: float = LEARNING_RATE,
        batch_size: int = BATCH_SIZE,
        seed: int = 0,
        *,
        dropout: float = DROPOUT,
        steps: int | None = None,
    ) -> None:
        """Build a `kind` model; `steps` minibatch steps per epoch if given, else one pass.

        The authors' scripts ran `steps_per_epoch=len(train)` steps over a repeating dataset,
        i.e. many passes per "epoch"; `steps=None` is the paper's one local epoch.
        """
        if batch_size < 1:
            raise ValueError(f"batch_size must be positive, got {batch_size}")
        if seed < 0:
            raise ValueError(f"seed must be non-negative, got {seed}")
        if steps is not None and steps < 1:
            raise ValueError(f"steps must be positive or None, got {steps}")
        torch.set_num_threads(1)
        self.kind = check_kind(kind)
        self.hidden = hidden
        self.lr = lr
        self.batch_size = batch_size
        self.seed = seed
        self.steps = steps
        self.model = build(kind, hidden=hidden, dropout=dropout)
        self.spec = WeightSpec.of(self.model)
        self._params = list(self.model.parameters())
        self._square_avg = [torch.zeros_like(p) for p in self._params]

    def train_epoch(
        self, weights_flat: np.ndarray, train_X: np.ndarray, train_Y: np.ndarray, epoch_seed: int,
        steps: int | None = None, lr: float | None = None,
    ) -> tuple[np.ndarray, float]:
        """Train one local epoch from `weights_flat`; return the new flat weights and the loss.

        `steps` overrides the Trainer's minibatch steps for this epoch (None keeps it), `lr` its
        learning rate (None keeps it).

        The loss is the sample-weighted mean of the minibatch MSEs seen during the epoch (in
        training mode, with dropout), as Keras reports it. Raise ValueError on empty data.
        """
        x, y = self._tensors(train_X, train_Y)
        n = x.shape[0]
        if n == 0:
            raise ValueError("cannot train on zero samples")
        if epoch_seed < 0:
            raise ValueError(f"epoch_seed must be non-negative, got {epoch_seed}")
        load_flat(self.model, weights_flat, self.spec)
        params, square_avg = self._params, self._square_avg
        for s in square_avg:  # a fresh optimizer state every epoch
            s.zero_()
        rng = np.random.default_rng([self.seed, epoch_seed])
        generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
        self.model.train()
        if steps is not None and steps < 1:
            raise ValueError(f"steps must be positive or None, got {steps}")
        losses, sizes = [], []
        for idx in self._batches(rng, n, self.steps if steps is None else steps):
            batch = torch.from_numpy(idx)
            xb, yb = x.index_select(0, batch), y.index_select(0, batch)
            for p in params:
                p.grad = None
            loss = F.mse_loss(self.model(xb, generator=generator), yb)
            loss.backward()
            _rmsprop_step(params, square_avg, self.lr if lr is None else lr)
            losses.append(loss.detach())
            sizes.append(len(idx))
        total, seen = 0.0, 0
        for value, size in zip(torch.stack(losses).tolist(), sizes, strict=True):
            total += value * size
            seen += size
        return flatten(self.model), total / seen

    def evaluate(self, weights_flat: np.ndarray, X: np.ndarray, Y: np.ndarray) -> float:
        """Return the MSE of `weights_flat` on (X, Y) in eval mode (NaN when there is no sample)."""
        x, y = self._tensors(X, Y)
        if x.shape[0] == 0:
            return float("nan")
        load_flat(self.model, weights_flat, self.spec)
        self.model.eval()
        with torch.inference_mode():
            return float(F.mse_loss(self.model(x), y).item())

    def _batches(self, rng: np.random.Generator, n: int, steps: int | None) -> list[np.ndarray]:
        """Index batches of one epoch: seeded shuffled passes, cut to `steps` if set."""
        passes = 1 if steps is None else math.ceil(steps / math.ceil(n / self.batch_size))
        batches: list[np.ndarray] = []
        for _ in range(passes):
            order = rng.permutation(n)
            batches.extend(order[i : i + self.batch_size] for i in range(0, n, self.batch_size))
        return batches if steps is None else batches[:steps]

    def _input(self, X: np.ndarray) -> torch.Tensor:
        x = np.asarray(X, dtype=np.float32)
        width = getattr(self.model, "WIDTH", 2)
        if x.ndim != 3 or x.shape[1] != self.model.observed or x.shape[2] != width:
            raise ValueError(f"X must have shape (N, {self.model.observed}, {width}), got {x.shape}")
        return torch.from_numpy(np.ascontiguousarray(x))

    def _tensors(self, X: np.ndarray, Y: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        x = self._input(X)
        y = np.asarray(Y, dtype=np.float32)
        expected = (x.shape[0], self.model.predicted, 2)
        if y.shape != expected:
            raise ValueError(f"Y must have shape {expected}, got {y.shape}")
        return x, torch.from_numpy(np.ascontiguousarray(y))


def _rmsprop_step(params: list[nn.Parameter], square_avg: list[torch.Tensor], lr: float) -> None:
    """One RMSProp step (rho `RMSPROP_RHO`, epsilon `RMSPROP_EPSILON`, no momentum, not centred).

    torch.optim.RMSprop's update, the same tensor operations in the same order (its foreach
    implementation; the per-tensor one runs the same kernels), without the optimizer's per-step
    Python bookkeeping: s = rho * s + (1 - rho) * g * g; p -= lr * g / (sqrt(s) + epsilon).
    The weights are bit-identical (tests/unit/test_model.py compares them with torch's).
    """
    with torch.no_grad():
        grads = [p.grad for p in params]
        torch._foreach_mul_(square_avg, RMSPROP_RHO)
        torch._foreach_addcmul_(square_avg, grads, grads, value=1 - RMSPROP_RHO)
        avg = torch._foreach_sqrt(square_avg)
        torch._foreach_add_(avg, RMSPROP_EPSILON)
        torch._foreach_addcdiv_(params, grads, avg, value=-lr)


class Predictor:
    """Inference only, with its own model instance (usable beside a Trainer's thread)."""

    def __init__(self, kind: str = "paper", hidden: int = HIDDEN) -> None:
        self.kind = check_kind(kind)
        self.model = build(kind, hidden=hidden)
        self.model.eval()

    def predict(self, weights_flat: np.ndarray, X: np.ndarray) -> np.ndarray:
        """Predict (N, 48, 2) float32 absolute positions from (N, 32, 2) observed positions."""
        x = np.asarray(X, dtype=np.float32)
        width = getattr(self.model, "WIDTH", 2)
        if x.ndim != 3 or x.shape[1] != self.model.observed or x.shape[2] != width:
            raise ValueError(f"X must have shape (N, {self.model.observed}, {width}), got {x.shape}")
        load_flat(self.model, weights_flat)
        with torch.inference_mode():
            return self.model(torch.from_numpy(np.ascontiguousarray(x))).numpy().copy()
