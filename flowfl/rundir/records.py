"""The run's JSON records, each a typed record with its writer and reader.

- `world.json` (`WorldSummary`): the world's account, written when the run ends (steps done,
  speed, membership changes, dropped input, radio counters).
- `agents/robot-N.json` (`AgentSummary`): each robot's account, written when its process ends.
- `processes.json` (`Processes`): pids and the router endpoint, written by the launcher.
- `server.json` (mode fl): the FL server's account, written when it ends: its quorum, the
  READY order, every round (learners, start/done steps, updates used, federated loss), the
  rejected updates per reason (`write_server` / `read_server`).
- `centralized.json` (`CentralizedSummary`): the centralized baseline's per-epoch losses.
- `eval.json`: what `flowfl evaluate` measured (`write_eval`).

Every file is written atomically (aside, then renamed) as strict JSON (`flowfl.jsonio`: NaN and
infinities as null); readers raise `RunDirError` naming the file and the missing or mistyped
field.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flowfl import jsonio
from flowfl.errors import RunDirError
from flowfl.rundir.base import PathArg, whole_file


def _write_json(path: PathArg, data: Any) -> None:
    """Write `data` as indented strict JSON (NaN and infinities as null), atomically; a WriteError
    names a file the disk could not take."""
    with whole_file(path) as tmp:
        tmp.write_text(jsonio.dumps(data, 1) + "\n", encoding="utf-8")


def _read_json_object(path: PathArg) -> dict[str, Any]:
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RunDirError("no such file", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RunDirError(f"cannot read: {exc}", path) from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise RunDirError(f"not valid JSON ({exc.msg} at line {exc.lineno})", path) from None
    if not isinstance(data, dict):
        raise RunDirError(f"expected a JSON object, got {type(data).__name__}", path)
    return data


def _field(path: PathArg, data: Mapping[str, Any], name: str, kind: type | tuple[type, ...]) -> Any:
    """Return `data[name]`, or raise RunDirError if it is missing or not of `kind`."""
    if name not in data:
        raise RunDirError(f"missing field {name!r}", path)
    v = data[name]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if not isinstance(v, kinds) or (isinstance(v, bool) and bool not in kinds):  # JSON true is no int
        raise RunDirError(f"field {name!r} is {v!r}, expected {' or '.join(k.__name__ for k in kinds)}", path)
    return v


def _number(path: PathArg, data: Mapping[str, Any], name: str) -> float:
    """Return `data[name]` as a float, null (how `_write_json` writes NaN) as NaN."""
    if data.get(name, 0) is None:
        return math.nan
    return float(_field(path, data, name, (int, float)))


@dataclass(frozen=True)
class WorldSummary:
    """`world.json`: what the world process did, written once when the run ends."""

    steps: int
    """Control steps simulated (fewer than run.toml's if the run was stopped early)."""
    wall_s: float
    steps_per_s: float
    samples: int
    """Samples written to trajectories.dat."""
    rounds: int
    """Learning rounds the world saw reported."""
    live_at_end: tuple[int, ...]
    membership: tuple[tuple[int, int, str], ...] = ()
    """(step, robot, "up" | "down") events."""
    late_commands: int = 0
    missed_answers: int = 0
    dropped: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    radio: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    link: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """Mode fl: the infrastructure link to the FL server (latency, packets and bytes each way,
    drops, the server's up/down events); empty otherwise."""
    faults: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """Lockstep under faults: robots suspended from the step barrier and taken back (counts and
    (step, robot, "suspended" | "resumed") events), steps of radio partition."""
    step_time_s: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """Where the world's step loop spent its time: phase -> {"wall": s, "cpu": s} over the run
    (the world's main thread; "collect" is mostly waiting for the robots' answers)."""


def write_world(path: PathArg, w: WorldSummary) -> None:
    """Write a `world.json`."""
    data = dataclasses.asdict(w)
    data["live_at_end"] = list(w.live_at_end)
    data["membership"] = [list(e) for e in w.membership]
    _write_json(path, data)


def read_world(path: PathArg) -> WorldSummary:
    """Read a `world.json`; RunDirError names a missing or mistyped field."""
    d = _read_json_object(path)
    steps = _field(path, d, "steps", int)
    if steps < 0:
        raise RunDirError(f"field 'steps' is {steps}, expected >= 0", path)
    try:
        membership = tuple((int(s), int(r), str(e)) for s, r, e in d.get("membership", []))
        live = tuple(int(r) for r in _field(path, d, "live_at_end", list))
    except (TypeError, ValueError):
        raise RunDirError("field 'membership' or 'live_at_end' is malformed", path) from None
    return WorldSummary(
        steps=steps, wall_s=_number(path, d, "wall_s"), steps_per_s=_number(path, d, "steps_per_s"),
        samples=_field(path, d, "samples", int), rounds=_field(path, d, "rounds", int),
        live_at_end=live, membership=membership,
        late_commands=int(d.get("late_commands", 0)), missed_answers=int(d.get("missed_answers", 0)),
        dropped=dict(d.get("dropped") or {}), radio=dict(d.get("radio") or {}),
        link=dict(d.get("link") or {}), faults=dict(d.get("faults") or {}),
        step_time_s=dict(d.get("step_time_s") or {}),
    )


@dataclass(frozen=True)
class AgentSummary:
    """`agents/robot-N.json`: one robot's account of the run, written when its process ends."""

    robot: int
    last_step: int
    views: int
    samples: int
    dropped: Mapping[str, Any]
    learning: Mapping[str, Any] | None = None
    """The learning tier's final state (`final_round`, `final_digest`, `rounds`, ...); None without."""
    extra: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """Every other counter of the robot (packets heard per sender, recorder stats, ...)."""

    @property
    def final_round(self) -> int | None:
        """The newest round this robot's replica completed (None without learning)."""
        return None if self.learning is None else int(self.learning["final_round"])

    @property
    def final_digest(self) -> str | None:
        """Digest of the weights of `final_round` (None without learning)."""
        return None if self.learning is None else str(self.learning["final_digest"])

    @classmethod
    def of(cls, summary: Mapping[str, Any]) -> AgentSummary:
        """Build from a robot's flat summary dict (the keys of `AgentSummary`, anything else extra)."""
        known = {"robot", "last_step", "views", "samples", "dropped", "learning"}
        return cls(int(summary["robot"]), int(summary["last_step"]), int(summary["views"]),
                   int(summary["samples"]), dict(summary.get("dropped") or {}), summary.get("learning"),
                   {k: v for k, v in summary.items() if k not in known})


def write_agent(path: PathArg, a: AgentSummary) -> None:
    """Write a robot's `agents/robot-N.json` (flat: the extra counters beside the fields)."""
    data: dict[str, Any] = {"robot": a.robot, "last_step": a.last_step, "views": a.views,
                            "samples": a.samples, **a.extra, "dropped": dict(a.dropped)}
    if a.learning is not None:
        data["learning"] = a.learning
    _write_json(path, data)


def read_agent(path: PathArg) -> AgentSummary:
    """Read a robot's summary; RunDirError names a missing or mistyped field."""
    d = _read_json_object(path)
    learning = d.get("learning")
    if learning is not None:
        if not isinstance(learning, dict):
            raise RunDirError("field 'learning' is not an object", path)
        _field(path, learning, "final_round", int)
        _field(path, learning, "final_digest", str)
    return AgentSummary(
        robot=_field(path, d, "robot", int), last_step=_field(path, d, "last_step", int),
        views=_field(path, d, "views", int), samples=_field(path, d, "samples", int),
        dropped=dict(_field(path, d, "dropped", dict)), learning=learning,
        extra={k: v for k, v in d.items()
               if k not in ("robot", "last_step", "views", "samples", "dropped", "learning")},
    )


@dataclass(frozen=True)
class Processes:
    """`processes.json`: the pids of a run's processes and its router endpoint (fault injection)."""

    endpoint: str
    launcher: int
    pids: Mapping[str, int]
    """Process name (router, world, template, ...) -> pid."""
    robots: Mapping[int, int]
    """Robot id -> pid."""
    viewer: int | None = None
    viewer_url: str | None = None
    viewer_grpc: str | None = None


#: Fields every server.json has (flowfl.learning.fl_server.FLServer.summary).
SERVER_FIELDS = {"k": int, "quorum": int, "completed": int, "final_round": int, "ready_order": list,
                 "rounds": list, "rejected": dict, "rejected_total": int}


def write_server(path: PathArg, data: Mapping[str, Any]) -> None:
    """Write a `server.json` (mode fl), checked as `read_server` checks it."""
    for name, kind in SERVER_FIELDS.items():
        _field(path, data, name, kind)
    _write_json(path, dict(data))


def read_server(path: PathArg) -> dict[str, Any]:
    """Read a `server.json`; RunDirError names a missing or mistyped field."""
    d = _read_json_object(path)
    for name, kind in SERVER_FIELDS.items():
        _field(path, d, name, kind)
    return d


def write_processes(path: PathArg, p: Processes) -> None:
    """Write a `processes.json` (flat: one key per process, robots as a table by id)."""
    data: dict[str, Any] = {"endpoint": p.endpoint, "launcher": p.launcher, **p.pids,
                            "robots": {str(k): v for k, v in sorted(p.robots.items())}}
    if (p.viewer, p.viewer_url, p.viewer_grpc) != (None, None, None):
        data.update(viewer=p.viewer, viewer_url=p.viewer_url, viewer_grpc=p.viewer_grpc)
    _write_json(path, data)


def read_processes(path: PathArg) -> Processes:
    """Read a `processes.json`."""
    d = _read_json_object(path)
    robots = _field(path, d, "robots", dict)
    try:
        table = {int(k): int(v) for k, v in robots.items()}
    except (TypeError, ValueError):
        raise RunDirError("field 'robots' is not a table of robot id -> pid", path) from None
    viewer_keys = ("viewer", "viewer_url", "viewer_grpc")
    pids = {k: v for k, v in d.items()
            if k not in ("endpoint", "launcher", "robots", *viewer_keys) and isinstance(v, int)}
    return Processes(_field(path, d, "endpoint", str), _field(path, d, "launcher", int), pids, table,
                     d.get("viewer"), d.get("viewer_url"), d.get("viewer_grpc"))


@dataclass(frozen=True)
class CentralizedSummary:
    """`centralized.json`: the centralized baseline's training account (one entry per epoch)."""

    epochs: int
    val_loss: tuple[float, ...]
    """Validation MSE after each epoch (NaN for none)."""
    train_loss: tuple[float, ...] = ()
    n_train: int = 0
    n_val: int = 0
    model: str = "paper"
    """Forecaster kind trained (`flowfl.config.LEARNING_MODELS`)."""
    wall_s: float = 0.0
    """Wall time of the training, seconds."""
    batches_per_epoch: int = 0
    """Minibatch steps per epoch (0: one pass over the training samples)."""
    rounds: int = 0
    """Completed rounds of the federated run this baseline stands beside (0: not known). The
    epochs equal them unless the minibatch-step budget `max_steps` cut them short."""
    max_steps: int = 0
    """Minibatch-step budget the epochs were capped by (0: none)."""

    @property
    def capped(self) -> bool:
        """True if the step budget stopped training before `rounds` epochs."""
        return 0 < self.epochs < self.rounds


def write_centralized(path: PathArg, c: CentralizedSummary) -> None:
    """Write a `centralized.json` (NaN losses as null)."""
    _write_json(path, {"epochs": c.epochs, "val_loss": c.val_loss, "train_loss": c.train_loss,
                       "n_train": c.n_train, "n_val": c.n_val, "model": c.model, "wall_s": c.wall_s,
                       "batches_per_epoch": c.batches_per_epoch, "rounds": c.rounds, "max_steps": c.max_steps})


def read_centralized(path: PathArg) -> CentralizedSummary:
    """Read a `centralized.json`."""
    d = _read_json_object(path)

    def nums(name: str, required: bool) -> tuple[float, ...]:
        xs = _field(path, d, name, list) if required else d.get(name, [])
        try:
            return tuple(math.nan if x is None else float(x) for x in xs)
        except (TypeError, ValueError):
            raise RunDirError(f"field {name!r} is not a list of numbers", path) from None

    return CentralizedSummary(_field(path, d, "epochs", int), nums("val_loss", True), nums("train_loss", False),
                              int(d.get("n_train", 0)), int(d.get("n_val", 0)), str(d.get("model", "paper")),
                              float(d.get("wall_s", 0.0)), int(d.get("batches_per_epoch", 0)),
                              int(d.get("rounds", 0)), int(d.get("max_steps", 0)))


def write_eval(path: PathArg, report: Mapping[str, Any]) -> None:
    """Write an `eval.json` (NaN and infinities as null)."""
    _write_json(path, report)
