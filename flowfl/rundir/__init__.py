"""The run directory's API: every file a run writes, its format, its writer and its reader.

Callers use this facade (`from flowfl import rundir; rundir.read_world(...)`); the modules
behind it hold one file family each:

- `dat`: `trajectories.dat` (rows `robot_id neighbor_id t x y z`, samples separated by one
  blank line, with a parsed cache beside it), `comm_graph.dat` (rows `t robot_id neighbor_id`)
  and `poses.dat` (rows `t robot_id x y theta`); paper Section IV-B, "Data format", for the
  first two.
- `context`: `context.bin`, each sample's context (what its observer sensed over the observed
  steps, `flowfl.wire.context`), binary records keyed by (observer, neighbour, start).
- `tomlfile`: `run.toml`, the resolved configuration of the run.
- `csvfile`: `rounds.csv`, one row per robot per learning round it took part in or saw
  (`RoundRecord`).
- `records`: the JSON records `world.json` (`WorldSummary`), `agents/robot-N.json`
  (`AgentSummary`), `processes.json` (`Processes`), `server.json` (mode fl, `write_server` /
  `read_server`), `centralized.json` (`CentralizedSummary`) and `eval.json` (`write_eval`).
- `models`: the model files (`ModelFile`) `agents/robot-N-model.npz`, `final_model.npz` and
  `centralized_model.npz`: `weights` (flat float32), `round`, `hidden` and `model` (the
  forecaster kind, "paper" when absent).
- `predictions`: `predictions.npz` (`Predictions`), what `flowfl evaluate` predicted.
- `layout`: every file's name and `RunDir(path)`, which opens a directory and says in one line
  what is missing; `base`: the path type and the buffered text writer the families share.

Which model `final_model.npz` holds (the newest round's aggregate most robots agree on) is
decided by `flowfl.analysis.vote`; in mode fl the FL server writes it. Readers raise
`RunDirError` naming the file (and the line, for text files) and what is wrong.
"""

from __future__ import annotations

from flowfl.rundir.base import PathArg, whole_file
from flowfl.rundir.context import ContextWriter, read_contexts, with_contexts
from flowfl.rundir.csvfile import ROUND_COLUMNS, RoundsWriter, read_rounds
from flowfl.rundir.dat import (
    TRAJECTORY_CACHE_SUFFIX,
    CommGraphWriter,
    PoseWriter,
    TrajectoryWriter,
    iter_trajectories,
    read_comm_graph,
    read_poses,
    read_trajectories,
)
from flowfl.rundir.layout import (
    AGENTS,
    CENTRALIZED_JSON,
    CENTRALIZED_MODEL,
    COMM_GRAPH,
    CONTEXT,
    EVAL_JSON,
    FINAL_MODEL,
    POSES,
    PREDICTIONS,
    PROCESSES_JSON,
    READINGS,
    ROUNDS,
    RUN_TOML,
    SERVER_JSON,
    TRAJECTORIES,
    WORLD_JSON,
    RunDir,
    agent_json,
    agent_model,
)
from flowfl.rundir.models import ModelFile, read_model, write_model
from flowfl.rundir.predictions import Predictions, read_predictions, write_predictions
from flowfl.rundir.readings import ReadingsWriter, read_readings
from flowfl.rundir.records import (
    SERVER_FIELDS,
    AgentSummary,
    CentralizedSummary,
    Processes,
    WorldSummary,
    read_agent,
    read_centralized,
    read_processes,
    read_server,
    read_world,
    write_agent,
    write_centralized,
    write_eval,
    write_processes,
    write_server,
    write_world,
)
from flowfl.rundir.tomlfile import dumps_toml, read_run_toml, write_run_toml

__all__ = [
    "AGENTS",
    "CENTRALIZED_JSON",
    "CENTRALIZED_MODEL",
    "COMM_GRAPH",
    "CONTEXT",
    "READINGS",
    "EVAL_JSON",
    "FINAL_MODEL",
    "POSES",
    "PREDICTIONS",
    "PROCESSES_JSON",
    "ROUNDS",
    "ROUND_COLUMNS",
    "RUN_TOML",
    "SERVER_FIELDS",
    "SERVER_JSON",
    "TRAJECTORIES",
    "TRAJECTORY_CACHE_SUFFIX",
    "WORLD_JSON",
    "AgentSummary",
    "CentralizedSummary",
    "CommGraphWriter",
    "ModelFile",
    "PathArg",
    "PoseWriter",
    "Predictions",
    "Processes",
    "RoundsWriter",
    "RunDir",
    "TrajectoryWriter",
    "WorldSummary",
    "agent_json",
    "agent_model",
    "dumps_toml",
    "iter_trajectories",
    "read_agent",
    "read_centralized",
    "read_comm_graph",
    "read_model",
    "read_poses",
    "read_predictions",
    "read_processes",
    "read_rounds",
    "read_run_toml",
    "read_server",
    "read_trajectories",
    "read_world",
    "write_agent",
    "write_centralized",
    "write_eval",
    "write_model",
    "write_predictions",
    "whole_file",
    "write_processes",
    "write_run_toml",
    "write_server",
    "write_world",
    "ContextWriter",
    "ReadingsWriter",
    "read_readings",
    "read_contexts",
    "with_contexts",
]
