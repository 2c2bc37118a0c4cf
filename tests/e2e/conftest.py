"""The e2e tier's shared recordings: real `flowfl up` runs made once per test session, on first
use, each read by several tests that keep their own assertions.

A recording is a finished run directory; no test writes into one (they write beside it, in their
own `tmp_path`, or copy it first). Each fixture says which tests read it. What a recording holds
is chosen so that every feature its readers check is on in it at once: the features do not
interfere with each other's checks (each reader compares the live run with replays of the same
recording that differ in its own feature only).
"""

from __future__ import annotations

import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.helpers import (
    ROOT,
    finished_run,
    flowfl,
    replay_into,
    small_learning_config,
    write_config,
)

SMOKE = ROOT / "compose" / "smoke.toml"


def _sets(*pairs: str) -> list[str]:
    return [a for p in pairs for a in ("--set", p)]


#: The Flow-FL recording: 6 robots of avoidance, 2,500 steps, quota 8, q_F 0.5, with context.
FLOWFL_STEPS = 2500
FLOWFL = small_learning_config("flowfl").replace("seed = 11\n", "seed = 11\nrecord_context = true\n")


@pytest.fixture(scope="session")
def flowfl_run(tmp_path_factory) -> Path:
    """Serverless Flow-FL, the paper's model, unsigned: the faithful default. Read by
    test_flowfl (replicas agree, learning), test_replay (replay equals live), test_evaluate and
    test_export (the learning run they score and export)."""
    base = tmp_path_factory.mktemp("flowfl-run")
    return finished_run(write_config(base / "flowfl.toml", FLOWFL), base / "run", timeout=400).out


#: FL with a server: compose/smoke.toml, quota 6, q_F 0.4 (quorum 3), 2 steps of link latency.
FL_LATENCY = 2
FL_ARGS = ("--steps", "1800", *_sets('learning.mode="fl"', f"learning.server_latency_steps={FL_LATENCY}",
                                     "learning.quota=6", "learning.q_f=0.4"))


@pytest.fixture(scope="session")
def fl_run(tmp_path_factory) -> Path:
    """FL with a real server process, the paper's model. Read by test_fl (the server's FIFO,
    latency, rounds.csv) and test_replay (replay equals live)."""
    base = tmp_path_factory.mktemp("fl-run")
    return finished_run(SMOKE, base / "run", *FL_ARGS, timeout=400).out


#: Every optional learning feature of the serverless mode at once, each checked by its own test.
FLOWFL_FEATURES = ("learning.model=context", "run.record_context=true", "learning.sign_entries=true",
                   "learning.compress=int8", "learning.relay=pruned", "learning.aggregate=trimmed_mean",
                   "learning.trim=0.34")


@pytest.fixture(scope="session")
def flowfl_features_run(tmp_path_factory) -> Path:
    """Flow-FL on compose/smoke.toml, 3,000 steps, with the context model, signed entries, int8
    updates, the pruned relay and the trimmed mean (trim 0.34 drops one value at each end of the
    3-4 updates of a smoke round). Read by test_signed_entries, test_cheaper_updates,
    test_robust_aggregation and test_context_model."""
    base = tmp_path_factory.mktemp("flowfl-features")
    return finished_run(SMOKE, base / "run", "--steps", "3000", *_sets(*FLOWFL_FEATURES), timeout=400).out


FL_FEATURES = ('learning.mode="fl"', "learning.model=context", "run.record_context=true",
               "learning.sign_entries=true", "learning.compress=float16", "learning.aggregate=median")


@pytest.fixture(scope="session")
def fl_features_run(tmp_path_factory) -> Path:
    """FL with a server on compose/smoke.toml, 2,000 steps (two rounds close before the test split),
    with the context model, signed updates, float16 updates and the median. Read by
    test_signed_entries, test_cheaper_updates, test_robust_aggregation and test_context_model."""
    base = tmp_path_factory.mktemp("fl-features")
    return finished_run(SMOKE, base / "run", "--steps", "2000", *_sets(*FL_FEATURES), timeout=400).out


#: A recording without learning: 6 robots of avoidance, 1,800 steps, seed 4.
PLAIN_STEPS = 1800
PLAIN = f"""
[run]
name = "plain"
behavior = "avoidance"
robots = 6
steps = {PLAIN_STEPS}
seed = 4
"""


@pytest.fixture(scope="session")
def plain_run(tmp_path_factory) -> Path:
    """Robots move and record, nothing learns. Read by test_sweep and test_sweep_cluster (the
    dataset they sweep) and test_evaluate (another run's test period; a run without a model)."""
    base = tmp_path_factory.mktemp("plain-run")
    return finished_run(write_config(base / "plain.toml", PLAIN), base / "run", timeout=300).out


@pytest.fixture(scope="session")
def flowfl_features_replay(flowfl_features_run, tmp_path_factory) -> Path:
    """`flowfl replay` of the Flow-FL feature recording, nothing changed: it must equal the live run."""
    return replay_into(flowfl_features_run, tmp_path_factory.mktemp("flowfl-features-replay") / "same", real=True)


@pytest.fixture(scope="session")
def fl_features_replay(fl_features_run, tmp_path_factory) -> Path:
    """`flowfl replay` of the FL feature recording, nothing changed: it must equal the live run."""
    return replay_into(fl_features_run, tmp_path_factory.mktemp("fl-features-replay") / "same", real=True)


def tiny_sweep_args(datasets: Path, cells: Path, reports: Path, *extra: str) -> list[str]:
    """The command of the one-setting, one-model sweep of the plain recording (`extra` appended)."""
    return flowfl("sweep", "--name", "tiny", "--robots", "6", "--settings", "0.5:6", "--models", "paper",
                  "--datasets", str(datasets), "--out", str(cells), "--report-dir", str(reports), "--no-record",
                  "--set", "learning.lr_decay_rounds=3", *extra)


@dataclass(frozen=True)
class Sweep:
    """A finished `flowfl sweep` of the plain recording (as dataset avoidance-6): what it was run
    with and what it said."""

    datasets: Path
    cells: Path
    reports: Path
    args: list[str]
    stderr: str


@pytest.fixture(scope="session")
def tiny_sweep(plain_run, tmp_path_factory) -> Sweep:
    """The whole sweep (Flow-FL and FL replays, the centralized baseline, evaluations, the report)
    run once, a step per core. Read by test_sweep (its files, its resume) and
    test_sweep_cluster (the cells a cluster sweep must equal byte for byte)."""
    base = tmp_path_factory.mktemp("sweep")
    datasets = base / "datasets"
    datasets.mkdir()
    (datasets / "avoidance-6").symlink_to(plain_run)
    args = tiny_sweep_args(datasets, base / "cells", base / "reports")
    p = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return Sweep(datasets, base / "cells", base / "reports", args, p.stderr)


#: Eight robots that learn with Flow-FL, epochs of 40 steps, 4,000 steps (test_faults_learning's
#: fault-free run: [radio] beacon_period 1, seed 3, no line of sight).
K8_ROBOTS, K8_STEPS = 8, 4000
K8_LEARNING = """
[clock]
suspend_after_s = 2.0

[learning]
mode = "flowfl"
quota = 8
q_f = 0.5
epoch_steps = 40
"""


def k8_config(name: str, steps: int = K8_STEPS, extra: str = "") -> str:
    """The eight-robot learning config, named `name`, with `extra` appended (e.g. a [faults] section)."""
    return f"""
[run]
name = "{name}"
behavior = "avoidance"
robots = {K8_ROBOTS}
steps = {steps}
seed = 3

[radio]
beacon_period = 1
{K8_LEARNING}{extra}"""


@pytest.fixture(scope="session")
def k8_run(tmp_path_factory) -> Path:
    """The eight-robot learning run without faults. Read by test_faults_learning (which robot is a
    learner or ready when, for the faulty run of the same seed to kill; the fault-free rate of
    rounds) and test_membership_replay (the recording its replays inject faults into)."""
    base = tmp_path_factory.mktemp("k8-run")
    return finished_run(write_config(base / "clean.toml", k8_config("clean")), base / "run", timeout=400).out
