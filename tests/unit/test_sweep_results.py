"""The sweep's tidy results (rows from the cells' files), the report drawn from them, the Table IV
chart, the loss plot's windowed average, and the running step's progress line."""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest

from flowfl import rundir
from flowfl.analysis import metrics, plots
from flowfl.experiments import report, results, status
from flowfl.experiments.plan import Cell, Plan
from flowfl.experiments.runner import _Live, step_line

BASE = {"constant_velocity": (0.30, 0.10), "linear_fit": (0.25, 0.09), "zero_velocity": (0.50, 0.20)}


def _entry(ade: float, std: float, n: int = 40, **info) -> dict:
    return {"ade": ade, "ade_std": std, "fde": 2 * ade, "fde_std": 2 * std, "n": n, **info}


def _eval(mode: str, ade: float, losses: list[float], central: bool) -> dict:
    rounds = [{"round": i + 1, "federated_loss": v, "step_done": 100 * (i + 1), "interval_s": 10.0,
               "barrier_times": [i, i + 2]} for i, v in enumerate(losses)]
    predictors = {"final_model": _entry(ade, ade / 2, kind="model")}
    if central:
        predictors["centralized_model"] = _entry(ade * 0.9, 0.01, kind="model")
    predictors |= {name: _entry(a, s, kind="baseline", k=3) for name, (a, s) in BASE.items()}
    return {"learning_mode": mode, "predictors": predictors, "rounds": rounds,
            "final_federated_loss": losses[-1] if losses else None,
            "stopping": {"round": 5, "step": 500, "time_s": 50.0} if len(losses) > 5 else None,
            "round_timing": {"interval_mean_s": 10.0, "interval_std_s": 1.5, "barrier_mean_steps": 3.5}}


@pytest.fixture
def swept(tmp_path) -> Plan:
    """A K = 60 grid of two settings: the first with every file, the second with none."""
    plan = Plan(out=tmp_path / "cells", datasets=tmp_path / "datasets", robots=(60,),
                settings=((0.2, 20), (0.6, 60)), models=("paper",))
    cell = plan.cells[0]
    for mode, ade, losses in (("flowfl", 0.12, [0.9, 0.5, 0.4, math.nan, 0.35, 0.34, 0.34]), ("fl", 0.11, [0.8, 0.6])):
        d = plan.cell_dir(cell, mode) / "eval"
        d.mkdir(parents=True)
        rundir.write_eval(d / rundir.EVAL_JSON, _eval(mode, ade, losses, central=mode == "flowfl"))
    rundir.write_centralized(plan.cell_dir(cell, "flowfl") / rundir.CENTRALIZED_JSON,
                             rundir.CentralizedSummary(5, (0.3, 0.2, 0.1, math.nan, 0.05), rounds=7))
    return plan


def test_rows_hold_every_figure_of_a_cell_and_none_of_a_missing_one(swept: Plan) -> None:
    got = results.collect(swept)
    first, second = swept.cells
    assert {(r.q_F, r.quota) for r in got.rows} == {(0.2, 20)}
    assert sorted(got.missing) == sorted(f"avoidance-60/{second.name(m)}/{f}" for m, f in
                                         (("flowfl", "eval/eval.json"), ("fl", "eval/eval.json"),
                                          ("flowfl", "centralized.json")))
    keys = {(r.mode, r.predictor, r.metric) for r in got.rows}
    convergence = {"val_loss", "rounds", "stopping_round", "stopping_time_s", "round_interval_s", "barrier_steps"}
    assert keys == ({(m, "final_model", x) for m in ("flowfl", "fl") for x in {"ade", "fde"} | convergence}
                    | {("centralized", "centralized_model", x) for x in ("ade", "fde", "val_loss", "epochs", "rounds")}
                    | {("none", b, x) for b in BASE for x in ("ade", "fde")})
    assert len(keys) == len(got.rows)  # one row per key

    ade = got.find(first, "flowfl", "ade")
    assert (ade.value, ade.std, ade.n, ade.unit) == (0.12, 0.06, 40, "m")
    assert ade.source == f"avoidance-60/{first.name('flowfl')}/eval/eval.json"
    assert (ade.dataset, ade.K, ade.model) == ("avoidance", 60, "paper")
    cv = got.find(first, "none", "fde", "constant_velocity")
    assert (cv.value, cv.std) == (0.60, 0.20)
    assert got.value(first, "centralized", "ade") == pytest.approx(0.108)
    # C's loss is its last finite epoch's; its epochs and the rounds they were matched to.
    assert got.value(first, "centralized", "val_loss") == 0.05
    assert (got.value(first, "centralized", "epochs"), got.value(first, "centralized", "rounds")) == (5, 7)
    assert got.value(first, "flowfl", "val_loss") == 0.34 and got.value(first, "flowfl", "rounds") == 7
    assert got.value(first, "fl", "stopping_round") is None  # the loss never settled: a row, no value
    assert got.value(first, "flowfl", "stopping_time_s") == 50.0
    barrier = got.find(first, "flowfl", "barrier_steps")
    times = [t for i in range(7) for t in (i, i + 2)]
    assert (barrier.value, barrier.std, barrier.n) == (3.5, pytest.approx(np.std(times)), len(times))
    interval = got.find(first, "fl", "round_interval_s")
    assert (interval.value, interval.std, interval.n) == (10.0, 1.5, 2)


def test_an_eval_without_a_number_gives_rows_without_values(tmp_path) -> None:
    cell = Cell("avoidance", 15, 0.2, 20, "delta")
    rows = results.eval_rows(cell, "fl", {"predictors": {"final_model": {"ade": None, "n": 0}},
                                          "final_federated_loss": None, "rounds": []}, "x")
    by = {r.metric: r for r in rows}
    assert by["ade"].value is None and by["val_loss"].value is None and by["rounds"].value == 0
    assert by["round_interval_s"].n is None and by["barrier_steps"].std is None


def test_report_tables_chart_and_data_files_agree(swept: Plan, tmp_path) -> None:
    dest = tmp_path / "report"
    path = report.write(swept, dest, "flowfl sweep --test")
    text = path.read_text()
    got = results.collect(swept)
    first = swept.cells[0]
    # Table IV: each cell of the first setting is its row's value ± std; the missing setting "-".
    flowfl_ade = got.find(first, "flowfl", "ade")
    assert f"| ADE (m) | Flow-FL | {flowfl_ade.value:.3f} ± {flowfl_ade.std:.3f} | - |" in text
    assert "| FDE (m) | zero velocity | 1.000 ± 0.400 | - |" in text
    assert "| *paper* | *Flow-FL* | *0.08 ± 0.03* | *0.10 ± 0.04* |" in text  # K = 60, paper model
    assert "| validation loss | C | 0.0500 | - |" in text and "| rounds | Flow-FL | 7 | - |" in text
    assert "| epochs | C | 5* (of 7) | - |" in text
    assert f"cut at N epochs by the budget of {swept.centralized_max_steps:,} minibatch steps." in text
    # The data files hold the same rows.
    csv_rows = results.read_csv(dest / results.CSV)
    assert [tuple(r.values()) for r in csv_rows][0] == results.COLUMNS or csv_rows[0].keys() == set(results.COLUMNS)
    assert len(csv_rows) == len(got.rows)
    assert [float(r["value"]) if r["value"] else None for r in csv_rows] == [r.value for r in got.rows]
    doc = json.loads((dest / results.JSON).read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    assert doc["columns"] == list(results.COLUMNS) and doc["command"] == "flowfl sweep --test"
    assert doc["rows"] == [r.as_dict() for r in got.rows]
    chart = "table4-avoidance-60-paper.png"
    assert f"]({chart})" in text and (dest / chart).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "[results.csv](results.csv)" in text


def test_no_chart_without_a_score(tmp_path) -> None:
    plan = Plan(out=tmp_path / "cells", datasets=tmp_path / "ds", settings=((0.2, 20),), models=("paper",))
    res = results.collect(plan)
    assert not res.rows and not report.table4_chart(plan, res, "avoidance", 15, "paper", tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_loss_series_is_the_stopping_rules_windowed_average() -> None:
    losses = [1.0, 0.5, 0.3, None, 0.25, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2]
    rounds = [{"round": i + 1, "federated_loss": v} for i, v in enumerate(losses)]
    s = plots.loss_series(rounds)
    as_floats = [math.nan if v is None else v for v in losses]
    assert s.rounds == list(range(1, 12)) and np.array_equal(s.loss, as_floats, equal_nan=True)
    assert s.average_rounds == list(range(metrics.STOP_WINDOW, 12))
    np.testing.assert_allclose(s.average, metrics.windowed_average(as_floats, metrics.STOP_WINDOW))
    assert s.average[-1] == pytest.approx(0.2)
    assert math.isnan(s.average[0])  # round 4 had no loss: every window holding it has none
    # The stopping round is the first plotted average within the threshold of the one before.
    stop = metrics.stopping_round(as_floats)
    i = s.average_rounds.index(stop + 1)
    assert abs(s.average[i] - s.average[i - 1]) < metrics.STOP_THRESHOLD
    assert all(not abs(a - b) < metrics.STOP_THRESHOLD for a, b in zip(s.average[:i - 1], s.average[1:i],
                                                                        strict=True))
    assert plots.loss_series(rounds[:3]).average == [] and plots.loss_series(rounds[:3]).average_rounds == []


def test_loss_curves_draw_the_windowed_average(tmp_path, monkeypatch) -> None:
    drawn = {}

    def keep(fig, path):
        drawn["lines"] = {ln.get_label(): (list(ln.get_xdata()), list(ln.get_ydata())) for ln in fig.axes[0].lines}
        return path

    monkeypatch.setattr(plots, "_save", keep)
    losses = [0.9, 0.5, 0.4, 0.35, 0.3, 0.3, 0.3]
    plots.loss_curves(tmp_path / "loss.png", {"behavior": "avoidance", "robots": 6, "learning_mode": "flowfl",
                                              "rounds": [{"round": i + 1, "federated_loss": v}
                                                         for i, v in enumerate(losses)],
                                              "stopping": None, "centralized": None})
    [label] = [k for k in drawn["lines"] if "windowed average" in k]
    x, y = drawn["lines"][label]
    assert x == [5, 6, 7] and y == pytest.approx(metrics.windowed_average(losses).tolist())


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_publisher_writes_at_most_once_a_second_and_the_end(tmp_path) -> None:
    path = tmp_path / "s.json"
    clock = _Clock()
    pub = status.Publisher("replay", path, clock)
    pub.publish(1, 1800, rounds=0)
    assert not path.exists()  # the first second is the start-up's
    clock.t += 1.0
    pub.publish(600, 1800, rounds=2)
    assert status.read(path) == status.Status("replay", 600, 1800, 1.0, rounds=2)
    clock.t += 0.5
    pub.publish(900, 1800, rounds=3)
    assert status.read(path).done == 600
    pub.close()
    assert status.read(path) == status.Status("replay", 900, 1800, 1.5, rounds=3, final=True)
    status.Publisher("replay", None).publish(1, 2, final=True)  # no sweep: nothing, no error
    path.write_text("{not json")
    assert status.read(path) is None and status.read(tmp_path / "none.json") is None


@pytest.mark.parametrize("width", [79, 60])
def test_a_cell_line_fits_and_keeps_the_step_and_eta(width: int) -> None:
    name = "flocking-60/flowfl-q0.2-quota20-paper replay"
    line = step_line(status.Status("replay", 25_000, 50_000, 600.0, rounds=40), "[12/40] ", name, width)
    assert len(line) <= width and "step 25000/50000" in line and "ETA 600 s" in line and line.startswith("[12/40] ")
    assert line.split(":")[0].endswith("paper replay")  # the name loses its start, never its setting
    full = step_line(status.Status("replay", 25_000, 50_000, 600.0, rounds=40), "[12/40] ", name)
    assert full.startswith(f"[12/40] {name}: step 25000/50000") and "rounds 40" in full and "4x real time" in full
    cen = step_line(status.Status("centralized", 3, 280, 30.0, train_loss=0.01, val_loss=0.02), "[2/9] ",
                      "avoidance-60/centralized-paper (4 cells)", width)
    assert len(cen) <= width and "epoch 3/280" in cen and "ETA 2770 s" in cen
    narrow = step_line(status.Status("replay", 25_000, 50_000, 600.0, rounds=40), "[12/40] ", name, 45)
    assert len(narrow) <= 45 and narrow.endswith("paper replay: step 25000/50000")
    # A recording (`flowfl up`, kind "run") is drawn as a replay is; with no learning it has no rounds.
    rec = step_line(status.Status("run", 10_000, 50_000, 500.0), "[1/13] ", "flocking-60 record")
    assert rec.startswith("[1/13] flocking-60 record: step 10000/50000") and "ETA 2000 s" in rec
    assert "rounds" not in rec
    learning = step_line(status.Status("run", 10_000, 50_000, 500.0, rounds=7), "[1/13] ", "flocking-60 record")
    assert "rounds 7" in learning


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_live_line_in_place_on_a_terminal_and_tenths_elsewhere(monkeypatch) -> None:
    monkeypatch.setenv("COLUMNS", "80")
    term = _Terminal()
    live = _Live(term, True, "[3/12] ", "avoidance-15/flowfl-q0.2-quota20-paper replay", "sweep ETA 40 min")
    live.show(None, 3.0)
    live.show(status.Status("replay", 20_000, 50_000, 100.0, rounds=6), 101.0)
    live.finish(status.Status("replay", 50_000, 50_000, 250.0, rounds=15, final=True), 251.0)
    drawn = term.getvalue().split("\r")[1:]
    assert drawn[0].startswith("[3/12] avoidance-15/flowfl-q0.2-quota20-paper replay  running 3 s")
    assert "step 20000/50000" in drawn[1] and "ETA 150 s" in drawn[1]
    assert drawn[-1].startswith("[3/12] ...") and "-quota20-paper replay: done in 4 min" in drawn[-1]
    assert drawn[-1].endswith("  (step 50000/50000, 15 rounds)\x1b[K\n")
    assert all(len(d.removesuffix("\n").removesuffix("\x1b[K")) <= 79 for d in drawn)

    plain = io.StringIO()
    live = _Live(plain, False, "sweep [3/12] ", "avoidance-15/flowfl-q0.2-quota20-paper replay", "")
    for done in (1000, 4000, 5000, 6000, 12_000):
        live.show(status.Status("replay", done, 50_000, 10.0, rounds=1), 10.0)
    live.show(None, 5.0)
    lines = plain.getvalue().splitlines()
    assert [ln.split("step ")[1].split()[0] for ln in lines] == ["5000/50000", "12000/50000"]  # 10%, 20%


def test_every_step_of_the_plan_needs_only_steps_before_it(tmp_path) -> None:
    """The order `-j 1` runs (the plan's) is one `-j N` may run: each step after what it needs; a
    replay needs its dataset's recording, a centralized baseline its model's Flow-FL replays, an
    evaluation its cell's replay (and, for Flow-FL, the baseline)."""
    plan = Plan(out=tmp_path / "cells", datasets=tmp_path / "datasets", behaviors=("avoidance", "flocking"),
                robots=(15,), settings=((0.2, 20), (0.6, 60)), models=("paper", "delta"))
    steps, missing = plan.all_steps()
    assert not missing
    seen: set[str] = set()
    for s in steps:
        assert set(s.after) <= seen, (s.label, s.after)
        seen.add(s.label)
    by = {s.label: s for s in steps}
    assert by["avoidance-15/flowfl-q0.2-quota20-paper replay"].after == ("record avoidance-15",)
    assert by["flocking-15/centralized-delta (2 cells)"].after == (
        "flocking-15/flowfl-q0.2-quota20-delta replay", "flocking-15/flowfl-q0.6-quota60-delta replay")
    assert by["avoidance-15/flowfl-q0.6-quota60-delta evaluate"].after == (
        "avoidance-15/flowfl-q0.6-quota60-delta replay", "avoidance-15/centralized-delta (2 cells)")
    assert by["avoidance-15/fl-q0.2-quota20-paper evaluate"].after == ("avoidance-15/fl-q0.2-quota20-paper replay",)
    # Nothing of flocking waits for avoidance: the datasets run side by side.
    assert not [s for s in steps if s.label.startswith("flocking") and any(a.startswith("avoid") or
                                                                          "avoidance" in a for a in s.after)]


def test_the_centralized_budget_is_the_plans_and_zero_is_none(tmp_path) -> None:
    def central(plan: Plan) -> list[str]:
        return next(s.cmd for s in plan.all_steps()[0] if "centralized" in s.label)

    kw = dict(out=tmp_path / "c", datasets=tmp_path / "d", settings=((0.2, 20),), models=("delta",))
    assert central(Plan(**kw))[-2:] == ["--max-steps", "400000"]
    assert "--max-steps" not in central(Plan(**kw, centralized_max_steps=0))
    assert central(Plan(**kw, centralized_max_steps=5))[-2:] == ["--max-steps", "5"]
    # The report says the plan's budget, not the default.
    text = report.write(Plan(**kw, centralized_max_steps=60000), tmp_path / "r", "flowfl sweep").read_text()
    assert "by the budget of 60,000 minibatch steps" in text and "400,000" not in text
