"""flowfl sweep on a tiny recorded dataset: every step runs and shows its progress, a rerun skips them, the
report has the tables and the chart, and results.csv / results.json hold the same figures."""

from __future__ import annotations

import json
import subprocess

import pytest

from flowfl.experiments import results
from tests.e2e.conftest import PLAIN_STEPS
from tests.helpers import flowfl

#: It reads shared recordings (tests/e2e/conftest.py): one xdist worker runs all their readers.
pytestmark = pytest.mark.xdist_group("recordings")


def strict_json(text: str):
    """Parse RFC 8259 JSON: NaN and the infinities are refused."""
    def refuse(name: str):
        raise AssertionError(f"{name} in a JSON file")

    return json.loads(text, parse_constant=refuse)


def test_sweep_runs_every_mode_resumes_and_reports(tiny_sweep):
    """The shared sweep of the plain recording (tests/e2e/conftest.py)."""
    stderr, args = tiny_sweep.stderr, tiny_sweep.args
    assert "5 steps run, 0 already done, 0 failed" in stderr
    cells = tiny_sweep.cells / "avoidance-6"
    flowfl_eval = json.loads((cells / "flowfl-q0.5-quota6-paper" / "eval" / "eval.json").read_text())
    fl_eval = json.loads((cells / "fl-q0.5-quota6-paper" / "eval" / "eval.json").read_text())
    cen = json.loads((cells / "flowfl-q0.5-quota6-paper" / "centralized.json").read_text())
    # --set reaches every replay, and so the centralized baseline, which trains from the cell's config.
    for mode in ("flowfl", "fl"):
        assert "lr_decay_rounds = 3" in (cells / f"{mode}-q0.5-quota6-paper" / "run.toml").read_text()
    # The centralized baseline trains for as many epochs as the Flow-FL replay had rounds.
    assert cen["epochs"] == len(flowfl_eval["rounds"]) >= 1
    assert {"final_model", "constant_velocity", "zero_velocity"} <= set(flowfl_eval["predictors"])
    assert any("centralized" in name for name in flowfl_eval["predictors"])
    assert fl_eval["learning_mode"] == "fl" and fl_eval["predictors"]["final_model"]["n"] > 0

    report = (tiny_sweep.reports / "tiny" / "report.md").read_text()
    for heading in ("Table II", "Table III", "Table IV", "flowfl sweep --name tiny"):
        assert heading in report
    assert "| ADE (m) | Flow-FL |" in report and "| ADE (m) | constant velocity |" in report

    # Each running step's own progress reached the sweep: its last step (or epoch) and rounds.
    assert "flowfl-q0.5-quota6-paper replay: done in" in stderr and f"(step {PLAIN_STEPS}/{PLAIN_STEPS}, " in stderr
    assert "centralized-paper (1 cells): done in" in stderr and f"(epoch {cen['epochs']}/{cen['epochs']})" in stderr
    assert not list((tiny_sweep.cells / "logs").glob("*.status.json"))

    # results.csv and results.json beside report.md: the same figures as the report and the cells' files.
    reports = tiny_sweep.reports / "tiny"
    rows = results.read_csv(reports / results.CSV)
    doc = strict_json((reports / results.JSON).read_text())
    assert len(doc["rows"]) == len(rows) and list(rows[0]) == list(results.COLUMNS) == doc["columns"]
    assert {(r["dataset"], r["K"], r["model"], r["q_F"], r["quota"]) for r in rows} == {("avoidance", "6", "paper",
                                                                                          "0.5", "6")}

    def one(mode: str, metric: str, predictor: str | None = None) -> dict:
        [r] = [r for r in rows if r["mode"] == mode and r["metric"] == metric
               and predictor in (None, r["predictor"])]
        return r

    for label, mode, predictor, ev, name in (
            ("Flow-FL", "flowfl", None, flowfl_eval, "final_model"), ("FL", "fl", None, fl_eval, "final_model"),
            ("C", "centralized", None, flowfl_eval, next(n for n in flowfl_eval["predictors"] if "centralized" in n)),
            ("constant velocity", "none", "constant_velocity", flowfl_eval, "constant_velocity"),
            ("least-squares line", "none", "linear_fit", flowfl_eval, "linear_fit"),
            ("zero velocity", "none", "zero_velocity", flowfl_eval, "zero_velocity")):
        for metric in ("ade", "fde"):
            r = one(mode, metric, predictor)
            e = ev["predictors"][name]
            assert (float(r["value"]), float(r["std"]), int(r["n"])) == (e[metric], e[f"{metric}_std"], e["n"])
            assert f"| {metric.upper()} (m) | {label} | {float(r['value']):.3f} ± {float(r['std']):.3f} |" in report
    for label, mode, ev in (("Flow-FL", "flowfl", flowfl_eval), ("FL", "fl", fl_eval)):
        loss = one(mode, "val_loss")
        assert float(loss["value"]) == ev["final_federated_loss"]
        assert f"| validation loss | {label} | {float(loss['value']):.4f} |" in report
        assert int(one(mode, "rounds")["value"]) == len(ev["rounds"])
        assert f"| rounds | {label} | {len(ev['rounds'])} |" in report
    assert int(one("centralized", "epochs")["value"]) == cen["epochs"]
    chart = "table4-avoidance-6-paper.png"
    assert f"]({chart})" in report and (reports / chart).read_bytes()[:4] == b"\x89PNG"
    # Every JSON the sweep's steps wrote is strict (NaN as null).
    written = [*tiny_sweep.cells.rglob("*.json")]
    assert {p.name for p in written} >= {"eval.json", "replay.json", "centralized.json"}
    for path in written:
        strict_json(path.read_text())

    again = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "0 steps run, 5 already done" in again.stderr


def test_sweep_refuses_bad_arguments(tmp_path):
    for extra, expect in ((["--behaviors", "dancing"], "unknown behaviour"),
                          (["--settings", "0.2-20"], "q_F:quota"),
                          (["--models", "huge"], "unknown model"),
                          (["--robots", "x"], "integers"),
                          (["--set", "run.steps=5"], "only [learning] and [attack] fields")):
        p = subprocess.run(flowfl("sweep", "--out", str(tmp_path), "--report-dir", str(tmp_path), "--no-record",
                                  *extra), capture_output=True, text=True, timeout=60)
        assert p.returncode == 2 and expect in p.stderr and "Traceback" not in p.stderr, p.stderr
