"""The sweep's results as data: one tidy row per (dataset, K, model, mode, q_F, quota, predictor, metric).

`collect(plan)` reads the files a sweep's cells leave (each cell's `eval/eval.json`, the Flow-FL
cell's `centralized.json`) into `Row`s; `flowfl.experiments.report` renders Tables III and IV,
the targets and the Table IV chart from these rows and nothing else, and writes them beside
`report.md` as `results.csv` and `results.json`, so the tables and the data cannot disagree.

Columns (the CSV's header and the keys of each object in results.json's "rows", in this order):

| column | meaning |
| --- | --- |
| dataset | the behaviour the dataset was recorded with (`avoidance`, `flocking`, ...) |
| K | robots in the swarm |
| model | forecaster kind (`paper`, `delta`) |
| mode | `flowfl`, `fl`, `centralized`; `none` for the kinematic baselines, which learn nothing |
| q_F, quota | the cell's setting (a baseline's rows repeat per cell: same test set, same numbers) |
| predictor | `final_model` (Flow-FL, FL), `centralized_model` (C), `constant_velocity`, `linear_fit`, `zero_velocity` |
| metric | see below |
| value | the figure; empty (CSV) or null (JSON) where the cell's file has none (NaN, a loss that never settled) |
| std | its population standard deviation where there is one, else empty / null |
| n | how many values `value` and `std` are over where that is known (test samples, rounds, learner-rounds) |
| unit | `m`, `m^2` (MSE of positions), `round`, `epoch`, `s`, `step` |
| source | the file the row was read from, relative to the sweep's directory |

Metrics: `ade`, `fde` (Eq. 6, 7, on the test period; std and n over the test samples) for every
predictor; for the learning modes `val_loss` (the final federated validation loss, Eq. 2; for C
the last finite validation loss of its epochs), `rounds` (completed; for C the rounds its epochs
were matched to), `stopping_round` and `stopping_time_s` (the 5-round windowed average rule,
`flowfl.analysis.metrics.stopping_round`; null if the loss never settled), `round_interval_s`
(time between rounds, with std and n = rounds), `barrier_steps` (mean barrier time over every
learner of every round, with std and n = learner-rounds); for C `epochs`. A cell whose file is
missing has no rows (the report shows "-" and lists the file).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flowfl import jsonio, rundir
from flowfl.experiments.plan import Cell, Plan

CSV = "results.csv"
JSON = "results.json"
COLUMNS = ("dataset", "K", "model", "mode", "q_F", "quota", "predictor", "metric", "value", "std", "n", "unit",
           "source")
#: The learning modes, in the tables' order, and the baselines' mode.
MODES = ("centralized", "fl", "flowfl")
BASELINE = "none"
#: The kinematic baselines of `flowfl evaluate`, in the tables' order.
BASELINES = ("constant_velocity", "linear_fit", "zero_velocity")
FINAL_MODEL = Path(rundir.FINAL_MODEL).stem
CENTRALIZED_MODEL = Path(rundir.CENTRALIZED_MODEL).stem


@dataclass(frozen=True)
class Row:
    """One figure of a sweep (see the module docstring for the columns)."""

    dataset: str
    K: int  # noqa: N815 - the paper's name
    model: str
    mode: str
    q_F: float  # noqa: N815 - the paper's name
    quota: int
    predictor: str
    metric: str
    value: float | int | None
    std: float | None = None
    n: int | None = None
    unit: str = ""
    source: str = ""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class Collected:
    """What `collect` found: the rows, and the files it looked for and did not find."""

    rows: list[Row]
    missing: list[str] = field(default_factory=list)

    def find(self, cell: Cell, mode: str, metric: str, predictor: str | None = None) -> Row | None:
        """The row of `cell`'s `mode` and `metric` (of `predictor`; None: the mode's one predictor)."""
        for r in self.rows:
            if (r.dataset, r.K, r.model, r.q_F, r.quota, r.mode, r.metric) == \
                    (cell.behavior, cell.robots, cell.model, cell.q_f, cell.quota, mode, metric) \
                    and predictor in (None, r.predictor):
                return r
        return None

    def value(self, cell: Cell, mode: str, metric: str, predictor: str | None = None) -> float | int | None:
        r = self.find(cell, mode, metric, predictor)
        return None if r is None else r.value


def _load(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _num(v: Any) -> float | int | None:
    """A finite number (an int stays one), or None (missing, null, NaN)."""
    if v is None or isinstance(v, bool):
        return None
    if isinstance(v, int):
        return v
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _int(v: Any) -> int | None:
    x = _num(v)
    return None if x is None else int(x)


def eval_rows(cell: Cell, mode: str, ev: dict[str, Any], source: str) -> list[Row]:
    """The rows of one cell's eval.json: `mode`'s model; in the Flow-FL cell also C's and the baselines'.

    The baselines are scored on the test set alone, the same in every mode's eval.json; they
    are taken from the Flow-FL cell's, as is C (`flowfl evaluate` scores the centralized model
    in the directory it was trained into, the Flow-FL cell).
    """
    def row(mode_: str, predictor: str, metric: str, value: Any, std: Any = None, n: Any = None,
            unit: str = "") -> Row:
        return Row(cell.behavior, cell.robots, cell.model, mode_, cell.q_f, cell.quota, predictor, metric,
                   _num(value), _num(std), _int(n), unit, source)

    out: list[Row] = []
    predictors = ev.get("predictors") or {}

    def scores(mode_: str, name: str) -> None:
        e = predictors.get(name)
        if isinstance(e, dict):
            out.extend(row(mode_, name, m, e.get(m), e.get(f"{m}_std"), e.get("n"), "m") for m in ("ade", "fde"))

    scores(mode, FINAL_MODEL)
    if mode == "flowfl":
        central = next((name for name in predictors if "centralized" in name), None)
        if central is not None:
            scores("centralized", central)
        for name in BASELINES:
            scores(BASELINE, name)
    rounds = ev.get("rounds") or []
    stopping = ev.get("stopping") or {}
    timing = ev.get("round_timing") or {}
    barrier = [t for r in rounds for t in (r.get("barrier_times") or []) if _num(t) is not None]
    out += [
        row(mode, FINAL_MODEL, "val_loss", ev.get("final_federated_loss"), unit="m^2"),
        row(mode, FINAL_MODEL, "rounds", len(rounds), unit="round"),
        row(mode, FINAL_MODEL, "stopping_round", stopping.get("round"), unit="round"),
        row(mode, FINAL_MODEL, "stopping_time_s", stopping.get("time_s"), unit="s"),
        row(mode, FINAL_MODEL, "round_interval_s", timing.get("interval_mean_s"), timing.get("interval_std_s"),
            len(rounds) if rounds else None, unit="s"),
        row(mode, FINAL_MODEL, "barrier_steps", timing.get("barrier_mean_steps"),
            float(np.std(barrier)) if barrier else None, len(barrier) if barrier else None, unit="step"),
    ]
    return out


def centralized_rows(cell: Cell, central: dict[str, Any], source: str) -> list[Row]:
    """The rows of a cell's centralized.json: final validation loss, epochs, the rounds they match."""
    losses = [x for x in (_num(v) for v in central.get("val_loss") or []) if x is not None]

    def row(metric: str, value: Any, unit: str) -> Row:
        return Row(cell.behavior, cell.robots, cell.model, "centralized", cell.q_f, cell.quota, CENTRALIZED_MODEL,
                   metric, _num(value), None, None, unit, source)

    return [row("val_loss", losses[-1] if losses else None, "m^2"), row("epochs", central.get("epochs"), "epoch"),
            row("rounds", central.get("rounds") or None, "round")]


def collect(plan: Plan) -> Collected:
    """Every row of the plan's cells, in the plan's order; and the files not there (yet)."""
    got = Collected([])
    for cell in plan.cells:
        for mode in ("flowfl", "fl"):
            d = plan.cell_dir(cell, mode)
            path = d / "eval" / rundir.EVAL_JSON
            ev = _load(path)
            rel = str(path.relative_to(plan.out))
            if ev is None:
                got.missing.append(f"{cell.dataset}/{cell.name(mode)}/eval/{rundir.EVAL_JSON}")
            else:
                got.rows += eval_rows(cell, mode, ev, rel)
            if mode == "flowfl":
                path = d / rundir.CENTRALIZED_JSON
                central = _load(path)
                rel = str(path.relative_to(plan.out))
                if central is None:
                    got.missing.append(f"{cell.dataset}/{cell.name(mode)}/{rundir.CENTRALIZED_JSON}")
                else:
                    got.rows += centralized_rows(cell, central, rel)
    return got


def _csv_value(v: Any) -> str:
    return "" if v is None else repr(v) if isinstance(v, float) else str(v)


def write_csv(path: Path, rows: Iterable[Row]) -> None:
    """results.csv: the header `COLUMNS`, then one line per row; missing values empty."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(COLUMNS)
        for r in rows:
            d = r.as_dict()
            w.writerow([_csv_value(d[c]) for c in COLUMNS])


def write_json(path: Path, rows: Sequence[Row], command: str) -> None:
    """results.json: the command that made the sweep, the column names, and the rows as objects."""
    jsonio.write(path, {"command": command, "columns": list(COLUMNS), "rows": [r.as_dict() for r in rows]})


def read_json(path: Path) -> list[Row]:
    """The rows of a results.json this module wrote (none if there is no such file or it is not one)."""
    data = _load(path)
    out: list[Row] = []
    for r in (data or {}).get("rows") or []:
        try:
            out.append(Row(**{c: r[c] for c in COLUMNS}))
        except (KeyError, TypeError):
            return []
    return out


def read_csv(path: Path) -> list[dict[str, str]]:
    """results.csv's rows as dicts of strings (for tests and quick looks)."""
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))
