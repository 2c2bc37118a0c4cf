"""`flowfl evaluate` end to end on real run directories, and its one-line refusals of bad input."""

from __future__ import annotations

import json
import math
import shutil
import subprocess

import numpy as np
import pytest

from flowfl import cli, rundir
from flowfl.analysis import metrics, rounds, table2
from flowfl.learning import timesplit
from flowfl.learning.barrier import quorum_for
from flowfl.learning.model import OBSERVED, PREDICTED, initial_weights
from tests.e2e.conftest import FLOWFL_STEPS as STEPS
from tests.helpers import ROOT, dump_logs, flowfl

#: It reads shared recordings (tests/e2e/conftest.py): one xdist worker runs all their readers.
pytestmark = pytest.mark.xdist_group("recordings")

PNGS = ("loss.png", "round_timing.png", "barrier.png", "trajectories.png")


@pytest.fixture(scope="module")
def runs(flowfl_run, plain_run):
    """Two real runs (tests/e2e/conftest.py): one that learns, one that only records (another seed)."""
    return flowfl_run, plain_run


def _evaluate(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(flowfl("evaluate", *args), capture_output=True, text=True, cwd=ROOT, timeout=120)


def _test_samples(run_dir):
    steps = rundir.read_world(run_dir / rundir.WORLD_JSON).steps
    start = timesplit.test_start(steps)
    return [s for s in rundir.read_trajectories(run_dir / rundir.TRAJECTORIES)
            if s.start >= start and len(s.xy) >= OBSERVED + PREDICTED], start


def test_evaluate_a_learning_run(runs, tmp_path) -> None:
    learn, _ = runs
    out = tmp_path / "eval"
    done = _evaluate(str(learn), "--out", str(out))
    assert done.returncode == 0, done.stderr + dump_logs(learn)
    assert "final_model" in done.stdout and "constant_velocity" in done.stdout and "zero_velocity" in done.stdout

    report = json.loads((out / rundir.EVAL_JSON).read_text())
    test, start = _test_samples(learn)
    assert report["test_period"]["start_step"] == start == math.ceil(0.8 * STEPS)
    assert report["n_test"] == len(test) > 0 and report["no_model"] is None
    assert set(report["predictors"]) == {"final_model", "constant_velocity", "linear_fit", "zero_velocity"}
    for e in report["predictors"].values():
        assert e["n"] == len(test)
        assert all(math.isfinite(e[f]) and e[f] >= 0 for f in ("ade", "ade_std", "fde", "fde_std"))
    final = rundir.read_model(learn / rundir.FINAL_MODEL)
    assert report["predictors"]["final_model"]["round"] == final.round >= 1
    assert 1 <= report["cv_k"] == report["predictors"]["constant_velocity"]["k"] <= OBSERVED - 1

    # predictions.npz holds every test sample; the errors recomputed from it are eval.json's.
    p = rundir.read_predictions(out / rundir.PREDICTIONS)
    assert p.observed.shape == (len(test), OBSERVED, 2) and p.true.shape == (len(test), PREDICTED, 2)
    assert sorted(zip(p.observer.tolist(), p.neighbour.tolist(), p.start.tolist(), strict=True)) == \
        sorted((s.observer, s.neighbour, s.start) for s in test)
    for name, e in report["predictors"].items():
        assert metrics.ade(p.predicted[name], p.true).mean == pytest.approx(e["ade"], rel=1e-5)
        assert metrics.fde(p.predicted[name], p.true).mean == pytest.approx(e["fde"], rel=1e-5)
    assert np.allclose(p.predicted["zero_velocity"], p.observed[:, -1:, :])

    # Rounds: the federated loss of every complete round, as rounds.csv gives it (Eq. 2).
    summaries = rounds.summarize(rundir.read_rounds(learn / rundir.ROUNDS), quorum_for(0.5, 6))
    complete = [s for s in summaries if s.step_first_done >= 0]
    assert [r["round"] for r in report["rounds"]] == [s.round for s in complete] and complete
    assert [r["federated_loss"] for r in report["rounds"]] == pytest.approx([s.federated_loss for s in complete])
    steps_done = [r["step_done"] for r in report["rounds"]]
    assert [r["interval_s"] for r in report["rounds"]] == pytest.approx(
        np.diff(steps_done, prepend=0) / 10)
    assert all(r["hop_diameter"] is None or r["hop_diameter"] >= 1 for r in report["rounds"])
    stop = metrics.stopping_round([s.federated_loss for s in complete])
    assert report["stopping"] == (None if stop is None else {
        "round": complete[stop].round, "step": complete[stop].step_first_done,
        "time_s": complete[stop].step_first_done / 10})
    assert report["round_timing"]["interval_mean_s"] > 0

    for png in PNGS:
        data = (out / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, png


def test_evaluate_on_another_runs_test_period_and_a_run_without_model(runs, tmp_path, capsys) -> None:
    learn, plain = runs
    assert cli.main(["evaluate", str(learn), "--test", str(plain), "--out", str(tmp_path / "cross")]) == 0
    report = json.loads((tmp_path / "cross" / rundir.EVAL_JSON).read_text())
    test, _ = _test_samples(plain)
    assert report["test_run_dir"] == str(plain) and report["n_test"] == len(test)
    assert report["predictors"]["final_model"]["n"] == len(test)

    assert cli.main(["evaluate", str(plain), "--out", str(tmp_path / "plain")]) == 0
    assert "no model: the run did not learn" in capsys.readouterr().out
    report = json.loads((tmp_path / "plain" / rundir.EVAL_JSON).read_text())
    assert set(report["predictors"]) == {"constant_velocity", "linear_fit", "zero_velocity"}
    assert report["rounds"] == [] and report["stopping"] is None
    for png in PNGS:
        assert (tmp_path / "plain" / png).exists()


def _copy(run_dir, tmp_path, name: str):
    dest = tmp_path / name
    shutil.copytree(run_dir, dest, ignore=shutil.ignore_patterns("logs", "eval*"))
    return dest


def _bad_runs(learn, tmp_path):
    """(directory, expected message) pairs of bad input."""
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("not a run")
    no_traj = _copy(learn, tmp_path, "no-traj")
    (no_traj / rundir.TRAJECTORIES).unlink()
    unfinished = _copy(learn, tmp_path, "unfinished")
    (unfinished / rundir.WORLD_JSON).unlink()
    nan = _copy(learn, tmp_path, "nan")
    w = initial_weights(1)
    w[3] = np.nan
    np.savez(nan / rundir.FINAL_MODEL, weights=w, round=2, hidden=16)
    shape = _copy(learn, tmp_path, "shape")
    np.savez(shape / rundir.FINAL_MODEL, weights=initial_weights(1)[:-5], round=2, hidden=16)
    missing = _copy(learn, tmp_path, "missing")
    np.savez(missing / rundir.FINAL_MODEL, weights=initial_weights(1), round=2)
    return [
        (tmp_path / "nowhere", f"not a flowfl run directory: {tmp_path / 'nowhere'} does not exist"),
        (foreign, f"not a flowfl run directory: no run.toml in {foreign}"),
        (no_traj, f"{no_traj} has no trajectories.dat: the run recorded nothing"),
        (unfinished, f"{unfinished} has no world.json: the run did not finish"),
        (nan, "final_model.npz: 1 of 2912 weights are NaN or infinite"),
        (shape, "final_model.npz: weights have 2907 values, a 'paper' model with hidden 16 has 2912"),
        (missing, "final_model.npz: missing field 'hidden'"),
    ]


def test_bad_input_is_one_line_and_exit_2(runs, tmp_path, capsys) -> None:
    learn, _ = runs
    for path, message in _bad_runs(learn, tmp_path):
        code = cli.main(["evaluate", str(path), "--out", str(tmp_path / "never")])
        err = capsys.readouterr().err.strip()
        assert code == 2, (path, err)
        assert message in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "never" / rundir.EVAL_JSON).exists()
    # As a real command: one line on stderr, no traceback.
    done = _evaluate(str(tmp_path / "nan"))
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and "NaN or infinite" in done.stderr
    # --test pointing at a foreign directory is refused the same way.
    code = cli.main(["evaluate", str(learn), "--test", str(tmp_path / "foreign")])
    assert code == 2 and "no run.toml in" in capsys.readouterr().err


def _strict(text: str):
    """Parse stdout as one RFC 8259 JSON document (NaN and infinities refused, nothing else around it)."""
    def refuse(name: str):
        raise AssertionError(f"{name} on stdout: not JSON")

    return json.loads(text, parse_constant=refuse)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(flowfl(*args), capture_output=True, text=True, cwd=ROOT, timeout=120)


def test_json_outputs_of_rounds_dataset_stats_and_evaluate(runs, tmp_path, capsys) -> None:
    """`--json` on `flowfl rounds`, `dataset stats` and `evaluate`: strict JSON alone on stdout, the
    same figures as the tables and the files."""
    learn, plain = runs
    cfg = rundir.RunDir(learn).config()

    done = _cli("rounds", str(learn), "--json")
    assert done.returncode == 0, done.stderr
    doc = _strict(done.stdout)
    summaries = rounds.summarize(rundir.read_rounds(learn / rundir.ROUNDS), quorum_for(cfg.learning.q_f, 6))
    assert doc["note"] is None and doc["learning_mode"] == "flowfl" and doc["quorum"] == quorum_for(0.5, 6)
    assert [r["round"] for r in doc["rounds"]] == [s.round for s in summaries] and summaries
    first = doc["rounds"][0]
    assert first["learners"] == list(summaries[0].learners) and first["n_samples"] == summaries[0].n_samples
    assert first["federated_loss"] == pytest.approx(summaries[0].federated_loss)
    assert first["barrier_times"] == list(summaries[0].barrier_times) and first["hop_diameter"] >= 1
    times = [t for s in summaries for t in s.barrier_times]
    assert doc["barrier"]["n"] == len(times) and doc["barrier"]["max"] == max(times)
    table = _cli("rounds", str(learn)).stdout
    assert f"{first['federated_loss']:.5f}" in table  # the table shows the same rounds
    none = _strict(_cli("rounds", str(plain), "--json").stdout)
    assert none["rounds"] == [] and "a run without learning" in none["note"]

    done = _cli("dataset", "stats", str(learn), "--json")
    assert done.returncode == 0, done.stderr
    doc = _strict(done.stdout)
    st = table2.dataset_stats(rundir.read_trajectories(learn / rundir.TRAJECTORIES), robots=6, total_steps=STEPS)
    assert doc["dataset"] == "avoidance" and doc["robots"] == 6 and doc["samples"] == st.samples > 0
    assert doc["per_robot"] == list(st.per_robot) and doc["per_robot_mean"] == pytest.approx(st.per_robot_mean)
    # 2,500 steps hold no complete 10-minute window: the per-window figures are NaN, written as null.
    assert doc["windows"] == 0 and doc["per_window_mean"] is None and doc["per_window_stdev"] is None

    out = tmp_path / "eval"
    capsys.readouterr()
    assert cli.main(["evaluate", str(learn), "--out", str(out), "--json"]) == 0  # as the console script
    doc = _strict(capsys.readouterr().out)
    assert doc["out"] == str(out)
    assert {k: v for k, v in doc.items() if k != "out"} == _strict((out / rundir.EVAL_JSON).read_text())
    assert doc["predictors"]["final_model"]["n"] == doc["n_test"] > 0 and doc["rounds"]
