"""The sweep's plan: the grid of cells, where each cell's files go, and the commands of its steps.

Grid: behaviours x K x (q_F, quota) x models, and for each cell three modes: serverless Flow-FL
and FL with a server (replays of the recorded dataset, `flowfl.experiments.replay`), and the
centralized baseline trained for as many epochs as the Flow-FL cell had rounds, within a budget
of minibatch steps (`CENTRALIZED_MAX_STEPS`, `flowfl.experiments.centralized`). Every cell is
then scored on the dataset's test period by `flowfl evaluate`. A dataset is recorded live
(`flowfl up`) only when it is missing. Layout:

    SWEEP_DIR/<behavior>-<K>/<mode>-q<q_F>-quota<quota>-<model>/   replay dir (+ eval/)
    SWEEP_DIR/<behavior>-<K>/flowfl-.../centralized.json            centralized baseline

Nothing here runs a step: `flowfl.experiments.runner` does, `flowfl.experiments.report` reads
what they leave.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from flowfl import config, rundir
from flowfl.analysis import paper
from flowfl.config import LEARNING_MODELS
from flowfl.errors import FlowflError, RunDirError

#: Minibatch-step budget of a centralized baseline (`flowfl centralized --max-steps`). Below it
#: at every K = 15 cell (avoidance-15: 280 epochs x 616 steps = 172,000; flocking-15: 264,000);
#: at K = 60 it caps the ~800 round-matched epochs of ~4,000 steps at 100 (~17 CPU minutes
#: instead of over two hours per model and dataset). See `flowfl.experiments.centralized`.
CENTRALIZED_MAX_STEPS = 400_000


@dataclass(frozen=True)
class Cell:
    """One (dataset, q_F, quota, model) point of the grid."""

    behavior: str
    robots: int
    q_f: float
    quota: int
    model: str

    @property
    def dataset(self) -> str:
        return f"{self.behavior}-{self.robots}"

    def name(self, mode: str) -> str:
        return f"{mode}-q{self.q_f:g}-quota{self.quota}-{self.model}"


class Step(NamedTuple):
    """One `flowfl` command of a sweep and the files that say it is done."""

    label: str
    done: list[Path]
    cmd: list[str]
    after: tuple[str, ...] = ()
    """Labels of the steps that must be done before this one starts (those of the same plan)."""


@dataclass
class Plan:
    """What a sweep does, and where."""

    out: Path
    datasets: Path
    behaviors: Sequence[str] = ("avoidance",)
    robots: Sequence[int] = (15,)
    settings: Sequence[tuple[float, int]] = paper.SETTINGS
    models: Sequence[str] = LEARNING_MODELS
    steps: int | None = None
    """Record missing datasets with this many steps (default: the compose file's 50,000)."""
    record: bool = True
    sets: Sequence[str] = ()
    """`learning.field=value` overrides every replay (and so the centralized baseline) runs with."""
    centralized_max_steps: int = CENTRALIZED_MAX_STEPS
    """The centralized baselines' budget of minibatch steps; 0: none (round-matched in full)."""
    cells: list[Cell] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.cells = [Cell(b, k, q, n, m) for b in self.behaviors for k in self.robots
                      for (q, n) in self.settings for m in self.models]

    def dataset_dir(self, cell: Cell) -> Path:
        return self.datasets / cell.dataset

    def cell_dir(self, cell: Cell, mode: str) -> Path:
        return self.out / cell.dataset / cell.name(mode)

    def all_steps(self) -> tuple[list[Step], list[str]]:
        """Every step of the plan; and one line per dataset not there to replay (its cells are skipped).

        A dataset counts as missing only with `record` off. Per dataset and model: the Flow-FL
        replays of every (q_F, quota), then one centralized training for all of them (each cell
        gets the baseline of its own round count: a prefix of the longest), then the
        evaluations, then the FL replays and theirs.
        """
        out: list[Step] = []
        missing: list[str] = []
        datasets = list(dict.fromkeys((c.behavior, c.robots) for c in self.cells))
        for behavior, k in datasets:
            cells = [c for c in self.cells if (c.behavior, c.robots) == (behavior, k)]
            ds = self.dataset_dir(cells[0])
            if not self.record and (why := _not_a_dataset(ds)):
                missing.append(f"dataset {cells[0].dataset}: {why}: record it (drop --no-record) or point "
                               "--datasets at the directory that holds it")
                continue
            record: tuple[str, ...] = ()
            if self.record:
                cmd = ["up", str(_compose(cells[0])), "--out", str(ds), "--no-progress",
                       "--set", 'learning.mode="none"']
                if any(c.model == "context" for c in cells):  # its samples' context, and the oracle's truth
                    cmd += ["--set", "run.record_context=true"]
                if self.steps:
                    cmd += ["--steps", str(self.steps)]
                out.append(Step(f"record {cells[0].dataset}", [ds / rundir.WORLD_JSON], _flowfl(*cmd)))
                record = (out[-1].label,)
            for m in dict.fromkeys(c.model for c in cells):
                group = [c for c in cells if c.model == m]
                replays = [self._replay(c, "flowfl", ds, record) for c in group]
                out += replays
                dirs = [self.cell_dir(c, "flowfl") for c in group]
                out.append(Step(f"{group[0].dataset}/centralized-{m} ({len(group)} cells)",
                                [d / "centralized.json" for d in dirs],
                                _flowfl("centralized", *map(str, dirs), "--model", m,
                                        *(("--max-steps", str(self.centralized_max_steps))
                                          if self.centralized_max_steps else ())),
                                tuple(r.label for r in replays)))
                central = out[-1].label
                out += [self._evaluate(c, "flowfl", (r.label, central)) for c, r in zip(group, replays, strict=True)]
                for c in group:
                    fl = self._replay(c, "fl", ds, record)
                    out += [fl, self._evaluate(c, "fl", (fl.label,))]
        return out, missing

    def _replay(self, c: Cell, mode: str, ds: Path, after: tuple[str, ...] = ()) -> Step:
        d = self.cell_dir(c, mode)
        return Step(f"{c.dataset}/{c.name(mode)} replay", [d / "replay.json"],
                    _flowfl("replay", str(ds), "--mode", mode, "--q-f", f"{c.q_f:g}", "--quota",
                            str(c.quota), "--model", c.model, "--out", str(d),
                            *(a for item in self.sets for a in ("--set", item))), after)

    def _evaluate(self, c: Cell, mode: str, after: tuple[str, ...] = ()) -> Step:
        d = self.cell_dir(c, mode)
        return Step(f"{c.dataset}/{c.name(mode)} evaluate", [d / "eval" / "eval.json"],
                    _flowfl("evaluate", str(d), "--out", str(d / "eval")), after)


def parse_settings(text: str) -> list[tuple[float, int]]:
    """'0.2:20,0.6:60' -> [(0.2, 20), (0.6, 60)]."""
    out = []
    for part in text.split(","):
        try:
            q, n = part.split(":")
            out.append((float(q), int(n)))
        except ValueError:
            raise FlowflError(f"--settings: expected q_F:quota pairs such as 0.2:20,0.6:60, got {part!r}") from None
    return out


def _flowfl(*args: str) -> list[str]:
    return [sys.executable, "-m", "flowfl.cli", *args]


def _not_a_dataset(ds: Path) -> str | None:
    """Why `ds` cannot be replayed (one line, from `RunDir`), or None if it holds a recording."""
    try:
        rd = rundir.RunDir(ds)
        rd.require(rundir.TRAJECTORIES)
        rd.require(rundir.COMM_GRAPH)
    except RunDirError as exc:
        return str(exc)
    return None


def _compose(cell: Cell) -> Path:
    """The shipped config that records the cell's dataset (compose/<dataset>.toml), in any install."""
    shipped = config.shipped_configs()
    if cell.dataset in shipped:
        return shipped[cell.dataset]
    return (config.compose_dirs() or [Path(config.COMPOSE)])[0] / f"{cell.dataset}.toml"  # `flowfl up` says it is missing
