"""Model files: `agents/robot-N-model.npz`, `final_model.npz`, `centralized_model.npz`.

A model file (`ModelFile`) holds `weights` (flat float32), `round`, `hidden` and `model` (the
forecaster kind, one of `flowfl.config.LEARNING_MODELS` or a plug-in's dotted path, "paper" when
absent). Writer and reader
refuse NaN or infinite weights and, unless told not to, a size that does not fit the kind.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from flowfl.config import LEARNING_MODELS, is_plugin_path
from flowfl.errors import ConfigError, RunDirError
from flowfl.rundir.base import PathArg, whole_file


@dataclass(frozen=True)
class ModelFile:
    """A forecaster's flat weights and how to rebuild it (`flowfl.learning.model`)."""

    weights: np.ndarray
    """Flat float32 weight vector, in the order of the model's `WeightSpec`."""
    round: int
    """Learning round (or centralized epoch) the weights are the result of; 0 = initial."""
    hidden: int
    """LSTM hidden size."""
    model: str = "paper"
    """Forecaster kind, one of `flowfl.config.LEARNING_MODELS` or a plug-in's package.module:name."""


def _weight_count(path: PathArg, kind: str, hidden: int) -> int:
    """Number of flat weights of a forecaster of this kind and hidden size."""
    from flowfl.learning import model

    try:
        return model.weight_spec(kind=kind, hidden=hidden).size
    except ConfigError as exc:  # a plug-in that does not import here
        raise RunDirError(f"cannot rebuild the model: {exc}", path) from None
    except Exception as exc:  # a plug-in's factory that fails here
        raise RunDirError(f"cannot rebuild the {kind!r} model ({type(exc).__name__}: {exc})", path) from None


def _check_model(path: PathArg, m: ModelFile, shape: bool = True) -> None:
    if m.model not in LEARNING_MODELS and not is_plugin_path(m.model):
        raise RunDirError(f"model kind {m.model!r} is not one of {', '.join(LEARNING_MODELS)} "
                          "nor a plug-in's package.module:name", path)
    if m.hidden < 1:
        raise RunDirError(f"hidden is {m.hidden}, expected >= 1", path)
    if m.round < 0:
        raise RunDirError(f"round is {m.round}, expected >= 0", path)
    w = m.weights
    if w.ndim != 1 or not np.issubdtype(w.dtype, np.floating):
        raise RunDirError(f"weights have shape {w.shape} and dtype {w.dtype}, expected a flat float vector", path)
    need = _weight_count(path, m.model, m.hidden) if shape else w.size
    if w.size != need:
        raise RunDirError(f"weights have {w.size} values, a {m.model!r} model with hidden {m.hidden} has {need}",
                          path)
    bad = int(np.count_nonzero(~np.isfinite(w)))
    if bad:
        raise RunDirError(f"{bad} of {w.size} weights are NaN or infinite", path)


def write_model(path: PathArg, m: ModelFile, *, check_shape: bool = True) -> None:
    """Write a model file (checked as `read_model` checks it), atomically."""
    _check_model(path, m, check_shape)
    with whole_file(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, weights=np.asarray(m.weights, dtype=np.float32), round=np.int64(m.round),
                 hidden=np.int64(m.hidden), model=np.str_(m.model))


def read_model(path: PathArg, *, check_shape: bool = True) -> ModelFile:
    """Read a model file; refuse a missing field, NaN/inf weights or a wrong shape for its kind.

    `check_shape=False` skips the size check, which builds the model (imports torch): for the
    final-model vote (`flowfl.analysis.vote`) over files the robots wrote, which `write_model`
    checked.
    """
    try:
        with np.load(path, allow_pickle=False) as z:
            fields = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise RunDirError("no such file", path) from None
    except (OSError, ValueError, EOFError) as exc:
        raise RunDirError(f"not an npz model file ({exc})", path) from None
    for name in ("weights", "round", "hidden"):
        if name not in fields:
            raise RunDirError(f"missing field {name!r} (fields: {', '.join(sorted(fields)) or 'none'})", path)
    scalars = {}
    for name in ("round", "hidden"):
        v = fields[name]
        if v.shape != () or not np.issubdtype(v.dtype, np.integer):
            raise RunDirError(f"field {name!r} is not an integer scalar (shape {v.shape}, dtype {v.dtype})", path)
        scalars[name] = int(v)
    kind = "paper"
    if "model" in fields:
        v = fields["model"]
        if v.shape != () or v.dtype.kind not in "US":
            raise RunDirError(f"field 'model' is not a string (shape {v.shape}, dtype {v.dtype})", path)
        kind = str(v.item().decode() if isinstance(v.item(), bytes) else v.item())
    m = ModelFile(np.asarray(fields["weights"]), scalars["round"], scalars["hidden"], kind)
    _check_model(path, m, check_shape)
    return dataclasses.replace(m, weights=m.weights.astype(np.float32, copy=False))
