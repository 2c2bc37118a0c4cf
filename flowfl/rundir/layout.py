"""The run directory's layout: every file's name, and `RunDir`, which opens a directory and reads its files.

`RunDir(path)` checks that `path` is a run directory (it has a `run.toml`) and says in one line
what is missing when an accessor needs a file the run did not leave.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from flowfl.errors import RunDirError
from flowfl.rundir.base import PathArg
from flowfl.rundir.context import read_contexts, with_contexts
from flowfl.rundir.csvfile import read_rounds
from flowfl.rundir.dat import read_comm_graph, read_trajectories
from flowfl.rundir.models import ModelFile, read_model
from flowfl.rundir.readings import read_readings
from flowfl.rundir.records import (
    AgentSummary,
    CentralizedSummary,
    WorldSummary,
    read_agent,
    read_centralized,
    read_world,
)
from flowfl.wire.messages import RoundRecord, Sample, Step

if TYPE_CHECKING:
    from flowfl.config import Config

#: The files of a run directory, grouped by the module that writes and reads them.
TRAJECTORIES = "trajectories.dat"  # dat
CONTEXT = "context.bin"  # context
COMM_GRAPH = "comm_graph.dat"  # dat
POSES = "poses.dat"  # dat
READINGS = "readings.bin"  # readings
RUN_TOML = "run.toml"  # tomlfile
ROUNDS = "rounds.csv"  # csvfile
WORLD_JSON = "world.json"  # records
AGENTS = "agents"  # records (robot-N.json) and models (robot-N-model.npz)
PROCESSES_JSON = "processes.json"  # records
SERVER_JSON = "server.json"  # records
CENTRALIZED_JSON = "centralized.json"  # records
EVAL_JSON = "eval.json"  # records
FINAL_MODEL = "final_model.npz"  # models
CENTRALIZED_MODEL = "centralized_model.npz"  # models
PREDICTIONS = "predictions.npz"  # predictions


def agent_json(rid: int) -> str:
    """Path of robot `rid`'s summary inside the run directory."""
    return f"{AGENTS}/robot-{rid}.json"


def agent_model(rid: int) -> str:
    """Path of robot `rid`'s final model inside the run directory."""
    return f"{AGENTS}/robot-{rid}-model.npz"


#: Why a file is missing, said when an accessor needs it.
_MISSING = {
    TRAJECTORIES: "the run recorded nothing",
    CONTEXT: "the run did not record its samples' context: record it again with [run] record_context = true",
    WORLD_JSON: "the run did not finish (the world writes it when the run ends)",
    ROUNDS: "the run never stepped (the world writes it from the first step, empty without learning)",
    COMM_GRAPH: "the run recorded no communication graph",
    POSES: "the run recorded no poses",
    READINGS: "the run did not record its robots' sensor readings: record it again with [run] record_context = true",
}


class RunDir:
    """A run directory: its files by name, each read through the readers of its file family.

    Opening one checks only that it is a directory with a `run.toml`; each accessor says in one
    line (`RunDirError`) what is missing, e.g. "X has no trajectories.dat: the run recorded nothing".
    """

    def __init__(self, path: PathArg) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise RunDirError(f"not a flowfl run directory: {self.path} does not exist")
        if not self.path.is_dir():
            raise RunDirError(f"not a flowfl run directory: {self.path} is not a directory")
        if not (self.path / RUN_TOML).is_file():
            raise RunDirError(f"not a flowfl run directory: no {RUN_TOML} in {self.path}")

    def __repr__(self) -> str:
        return f"RunDir({os.fspath(self.path)!r})"

    def file(self, name: str) -> Path:
        """Path of file `name` in the run directory (it may not exist)."""
        return self.path / name

    def has(self, name: str) -> bool:
        """Whether the run directory holds file `name`."""
        return (self.path / name).exists()

    def require(self, name: str) -> Path:
        """Path of file `name`, or RunDirError saying that it is missing and what that means."""
        p = self.path / name
        if not p.exists():
            why = _MISSING.get(name)
            raise RunDirError(f"{self.path} has no {name}" + (f": {why}" if why else ""))
        return p

    def config(self) -> Config:
        """The run's resolved configuration."""
        from flowfl import config

        return config.load(self.require(RUN_TOML))

    def world(self) -> WorldSummary:
        """The world's summary (`world.json`)."""
        return read_world(self.require(WORLD_JSON))

    def steps(self) -> int:
        """Control steps the run simulated (from `world.json`)."""
        return self.world().steps

    def samples(self, context: bool = False) -> list[Sample]:
        """Every recorded sample (`trajectories.dat`); `context`: each with its context (`context.bin`)."""
        samples = read_trajectories(self.require(TRAJECTORIES))
        return with_contexts(samples, self.contexts()) if context else samples

    def contexts(self) -> dict[tuple[int, int, int], np.ndarray]:
        """(observer, neighbour, start) -> the sample's context (`context.bin`)."""
        return read_contexts(self.require(CONTEXT))

    def readings(self) -> tuple[np.ndarray, np.ndarray]:
        """(steps, every robot's proximity and light readings at each step) (`readings.bin`)."""
        return read_readings(self.require(READINGS))

    def rounds(self) -> list[RoundRecord]:
        """Every round record (`rounds.csv`)."""
        return read_rounds(self.require(ROUNDS))

    def comm_graph(self) -> dict[Step, np.ndarray]:
        """The communication graph (`comm_graph.dat`)."""
        return read_comm_graph(self.require(COMM_GRAPH))

    def agents(self) -> list[AgentSummary]:
        """The robots' summaries (`agents/robot-N.json`), by robot id."""
        paths = [p for p in (self.path / AGENTS).glob("robot-*.json") if p.stem.split("-")[-1].isdigit()]
        return sorted((read_agent(p) for p in paths), key=lambda a: a.robot)

    def final_model(self) -> ModelFile | None:
        """The swarm's final model (`final_model.npz`), None if the run left none."""
        return read_model(self.path / FINAL_MODEL) if self.has(FINAL_MODEL) else None

    def models(self) -> dict[str, ModelFile]:
        """Every model file at the top of the run directory (`*_model.npz`), by file stem."""
        return {p.stem: read_model(p) for p in sorted(self.path.glob("*_model.npz"))}

    def centralized(self) -> CentralizedSummary | None:
        """The centralized baseline's account (`centralized.json`), None if there is none."""
        return read_centralized(self.path / CENTRALIZED_JSON) if self.has(CENTRALIZED_JSON) else None
