"""`flowfl export`: a real run's final model run by a fresh interpreter that cannot import flowfl,
its dataset read back with pyarrow, and the one-line refusals of bad input."""

from __future__ import annotations

import importlib.metadata
import json
import shutil
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest

from flowfl import cli, rundir
from flowfl.analysis.evaluate import period_of, split_samples
from flowfl.learning import timesplit
from flowfl.learning.model import OBSERVED, PREDICTED, Predictor, windows
from tests.helpers import ROOT, dump_logs, flowfl

#: It reads shared recordings (tests/e2e/conftest.py): one xdist worker runs all their readers.
pytestmark = pytest.mark.xdist_group("recordings")

#: Run by a fresh interpreter: flowfl (and the repository's other packages) cannot be imported,
#: so the model file alone, with torch, must give the forecast.
CHILD = r"""
import json, sys
for name in ("flowfl", "world", "agent", "tools", "tests"):
    sys.modules[name] = None  # `import flowfl` raises ImportError from here on
try:
    import flowfl  # noqa: F401
    blocked = False
except ImportError:
    blocked = True
import numpy as np
import torch

model_path, x_path, out_path = sys.argv[1:4]
extra = {"flowfl.json": ""}
forecast = torch.jit.load(model_path, _extra_files=extra)
x = torch.from_numpy(np.load(x_path))
y = forecast(x)
np.save(out_path, y.numpy())
one = forecast(x[:1].double())  # float64 in: cast to float32, as flowfl's Predictor does
try:
    forecast(x[:, :20])
    refused = None
except Exception as exc:  # TorchScript re-raises the module's ValueError as a RuntimeError
    refused = str(exc).strip().splitlines()[-1]
json.dump({"blocked": blocked, "meta": json.loads(extra["flowfl.json"]), "shape": list(y.shape),
           "dtype": str(y.dtype), "one": one.numpy().tolist(), "refused": refused,
           "loaded": sorted(m for m in sys.modules if m.split(".")[0] in ("flowfl", "world", "agent")
                            and sys.modules[m] is not None)}, sys.stdout)
"""


def _flowfl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(flowfl(*args), capture_output=True, text=True, cwd=ROOT, timeout=180)


@pytest.fixture(scope="module")
def runs(flowfl_run, tmp_path_factory):
    """The shared Flow-FL recording (paper model; tests/e2e/conftest.py) and a replay of it with
    the delta model."""
    delta = tmp_path_factory.mktemp("export") / "delta"
    done = subprocess.run(flowfl("replay", str(flowfl_run), "--model", "delta", "--out", str(delta), "--no-progress"),
                          capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stderr + dump_logs(flowfl_run)
    return {"paper": flowfl_run, "delta": delta}


@pytest.mark.parametrize("kind", ["paper", "delta"])
def test_exported_model_predicts_as_flowfl_in_an_interpreter_without_flowfl(runs, kind, tmp_path):
    run_dir = runs[kind]
    m = rundir.read_model(run_dir / rundir.FINAL_MODEL)
    assert m.model == kind and m.round >= 1
    out = tmp_path / "model" / "forecaster.pt"
    done = _flowfl("export", "model", str(run_dir), "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert f"wrote {out}: TorchScript, {kind!r} forecaster of round {m.round}" in done.stdout
    assert out.is_file() and (tmp_path / "model" / "forecaster.pt.json").is_file()

    rd = rundir.RunDir(run_dir)
    _, test = split_samples(rd.samples(), period_of(rd))
    x, _ = windows(test)
    assert len(x) >= 5, "the run left too few test samples to compare on"
    np.save(tmp_path / "x.npy", x)
    fresh = tmp_path / "elsewhere"  # outside the repository: nothing of it on the path
    fresh.mkdir()
    child = subprocess.run([sys.executable, "-I", "-c", CHILD, str(out), str(tmp_path / "x.npy"),
                            str(tmp_path / "y.npy")], capture_output=True, text=True, cwd=fresh, timeout=120)
    assert child.returncode == 0, child.stderr
    seen = json.loads(child.stdout)
    assert seen["blocked"] and seen["loaded"] == []

    expected = Predictor(kind=m.model, hidden=m.hidden).predict(m.weights, x)
    got = np.load(tmp_path / "y.npy")
    assert seen["shape"] == [len(x), PREDICTED, 2] and seen["dtype"] == "torch.float32"
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5)
    np.testing.assert_allclose(np.array(seen["one"]), expected[:1], rtol=0, atol=1e-5)
    assert np.abs(expected - x[:, -1:, :]).max() > 1e-3  # a forecast that moves: a real model was run
    assert seen["refused"] is not None and f"(B, {OBSERVED}, 2)" in seen["refused"]

    meta = seen["meta"]
    assert meta == json.loads((tmp_path / "model" / "forecaster.pt.json").read_text())
    assert meta["input"]["shape"] == ["B", OBSERVED, 2] and meta["output"]["shape"] == ["B", PREDICTED, 2]
    assert (meta["model"], meta["round"], meta["hidden"]) == (kind, m.round, m.hidden)
    assert meta["units"] == "m" and "observer" in meta["frame"] and meta["time_step_s"] == 0.1
    assert meta["flowfl_version"] == importlib.metadata.version("flowfl")


def test_exported_dataset_reads_back_with_pyarrow_as_flowfls_readers_read_it(runs, tmp_path):
    run_dir = runs["paper"]
    out = tmp_path / "data"
    done = _flowfl("export", "dataset", str(run_dir), "--out", str(out))
    assert done.returncode == 0, done.stderr
    for name in ("trajectories", "poses", "comm_graph"):
        assert f"wrote {out / name}.parquet" in done.stdout

    samples = rundir.read_trajectories(run_dir / rundir.TRAJECTORIES)
    steps = rundir.read_world(run_dir / rundir.WORLD_JSON).steps
    test_start = timesplit.test_start(steps, rundir.RunDir(run_dir).config().learning.train_fraction)
    t = pq.read_table(out / "trajectories.parquet")
    lengths = [len(s.xy) for s in samples]
    assert t.num_rows == sum(lengths) > 0
    col = {name: t.column(name).to_numpy() for name in ("sample", "robot_id", "neighbor_id", "start", "k", "t")}
    assert np.array_equal(col["sample"], np.repeat(np.arange(len(samples)), lengths))
    assert np.array_equal(col["robot_id"], np.repeat([s.observer for s in samples], lengths))
    assert np.array_equal(col["neighbor_id"], np.repeat([s.neighbour for s in samples], lengths))
    assert np.array_equal(col["start"], np.repeat([s.start for s in samples], lengths))
    assert np.array_equal(col["t"], col["start"] + col["k"])
    xy = np.concatenate([s.xy for s in samples])
    assert np.array_equal(t.column("x").to_numpy(), xy[:, 0]) and np.array_equal(t.column("y").to_numpy(), xy[:, 1])
    period = np.array(t.column("period").to_pylist())
    assert np.array_equal(period == "test", np.repeat([s.start >= test_start for s in samples], lengths))
    assert set(period) == {"train", "test"}
    meta = json.loads(t.schema.metadata[b"flowfl"])
    assert (meta["test_start_step"], meta["steps"], meta["train_fraction"]) == (test_start, steps, 0.8)

    pose_steps, poses = rundir.read_poses(run_dir / rundir.POSES)
    p = pq.read_table(out / "poses.parquet")
    k = poses.shape[1]
    assert p.num_rows == len(pose_steps) * k == steps * k
    assert np.array_equal(p.column("t").to_numpy(), np.repeat(pose_steps, k))
    assert np.array_equal(p.column("robot_id").to_numpy(), np.tile(np.arange(k), len(pose_steps)))
    for i, name in enumerate(("x", "y", "theta")):
        assert np.array_equal(p.column(name).to_numpy(), poses[..., i].reshape(-1))

    graph = rundir.read_comm_graph(run_dir / rundir.COMM_GRAPH)
    g = pq.read_table(out / "comm_graph.parquet")
    assert g.num_rows == sum(len(v) for v in graph.values()) > 0
    pairs = np.concatenate([graph[s] for s in sorted(graph)])
    assert np.array_equal(g.column("t").to_numpy(), np.repeat(sorted(graph), [len(graph[s]) for s in sorted(graph)]))
    assert np.array_equal(g.column("robot_id").to_numpy(), pairs[:, 0])
    assert np.array_equal(g.column("neighbor_id").to_numpy(), pairs[:, 1])

    for table in (t, p, g):  # every column says what it holds
        assert all(f.metadata and f.metadata[b"description"] for f in table.schema)
        assert json.loads(table.schema.metadata[b"flowfl"])["test_start_step"] == test_start


def _one_line_exit_2(done: subprocess.CompletedProcess, *expect: str) -> str:
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert done.returncode == 2, done.stderr
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    assert all(e in lines[0] for e in expect), lines[0]
    return lines[0]


def test_export_refuses_bad_input_in_one_line(runs, tmp_path, capsys):
    """In this process (`cli.main`, as the console script calls it); the first as a real command."""

    def export(*args: str) -> subprocess.CompletedProcess:
        code = cli.main(["export", *args])
        return subprocess.CompletedProcess(args, code, "", capsys.readouterr().err)

    run_dir = runs["paper"]
    no_model = tmp_path / "no-model"
    no_model.mkdir()
    for name in (rundir.RUN_TOML, rundir.WORLD_JSON, rundir.TRAJECTORIES):
        shutil.copy(run_dir / name, no_model / name)
    _one_line_exit_2(_flowfl("export", "model", str(no_model)), "has no final_model.npz")  # a real command
    assert not (no_model / "export").exists()

    foreign = tmp_path / "foreign"
    shutil.copytree(no_model, foreign)
    with np.load(run_dir / rundir.FINAL_MODEL) as z:
        np.savez(foreign / rundir.FINAL_MODEL, weights=z["weights"], round=z["round"], hidden=z["hidden"],
                 model=np.str_("transformer"))
    _one_line_exit_2(export("model", str(foreign)), "final_model.npz", "model kind 'transformer'")

    a_file = tmp_path / "a-file"
    a_file.write_text("not a directory")
    _one_line_exit_2(export("model", str(run_dir), "--out", str(a_file / "m.pt")), "is a file")
    _one_line_exit_2(export("dataset", str(run_dir), "--out", str(a_file)), "is a file")
    _one_line_exit_2(export("model", str(run_dir), "--out", str(tmp_path)), "is a directory")
    _one_line_exit_2(export("model", str(tmp_path / "missing")), "does not exist")
    assert a_file.read_text() == "not a directory" and not (run_dir / "export").exists()
