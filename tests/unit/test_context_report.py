"""`flowfl context`'s plan (the sweep's grid plus the ablation rows) and its report's tables and verdicts."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from flowfl import jsonio
from flowfl.config import Config
from flowfl.experiments import ablation, context, results
from flowfl.experiments.plan import Cell
from flowfl.rundir import write_run_toml


def _plan(tmp_path: Path, record: bool = True) -> context.ContextPlan:
    return context.ContextPlan(out=tmp_path / "out", datasets=tmp_path / "ds", behaviors=("avoidance",),
                               robots=(15,), settings=context.SETTINGS, models=context.MODELS, record=record,
                               ablation_steps=123)


def test_the_plan_records_with_context_and_runs_the_four_rows_after_the_recording(tmp_path: Path) -> None:
    steps, missing = _plan(tmp_path).all_steps()
    assert not missing
    record = steps[0]
    assert record.label == "record avoidance-15" and "run.record_context=true" in record.cmd
    rows = [s for s in steps if "/ablation-" in s.label]
    assert [s.label for s in rows] == [f"avoidance-15/ablation-{r}" for r in context.ROWS]
    for s, r in zip(rows, context.ROWS, strict=True):
        assert s.after == (record.label,)
        assert s.cmd[s.cmd.index("--row") + 1] == r and s.cmd[s.cmd.index("--max-steps") + 1] == "123"
        assert s.done == [tmp_path / "out" / "avoidance-15" / f"ablation-{r}" / ablation.ABLATION_JSON]
    # 2 settings x 2 models: a Flow-FL and an FL replay and an evaluation each, a centralized per model
    assert sum(s.label.endswith(" replay") for s in steps) == 8
    assert sum("centralized-" in s.label for s in steps) == 2
    # Without recording and without the dataset: no cell and no ablation row.
    steps, missing = _plan(tmp_path, record=False).all_steps()
    assert steps == [] and len(missing) == 1


def _rows(cell: Cell, mode: str, ade: float) -> list[results.Row]:
    return [results.Row(cell.behavior, cell.robots, cell.model, mode, cell.q_f, cell.quota, "x", m, v)
            for m, v in (("ade", ade), ("fde", 2 * ade))]


def test_the_report_says_which_target_is_met_and_what_the_oracle_says(tmp_path: Path) -> None:
    plan = _plan(tmp_path)
    rows: list[results.Row] = []
    for q, n in context.SETTINGS:
        d, c = Cell("avoidance", 15, q, n, "delta"), Cell("avoidance", 15, q, n, "context")
        rows += [dataclasses.replace(r, predictor="linear_fit") for r in _rows(d, "none", 0.040)]
        rows += [dataclasses.replace(r, predictor="constant_velocity") for r in _rows(d, "none", 0.050)]
        rows += _rows(d, "flowfl", 0.038) + _rows(d, "fl", 0.038) + _rows(d, "centralized", 0.036)
        # (0.2, 20): 0.032 / 0.040 = 0.80, met; (0.6, 60): 0.036 / 0.040 = 0.90, missed
        f = 0.032 if (q, n) == (0.2, 20) else 0.036
        rows += _rows(c, "flowfl", f) + _rows(c, "fl", f) + _rows(c, "centralized", 0.031)
    for row, ade in (("track", 0.039), ("neighbours", 0.038), ("sensors", 0.035), ("oracle", 0.030)):
        a = ablation.Ablation("avoidance-15", row, 5, 500, 100, 30, ade, 2 * ade, (0.1,), 1.0)
        d = plan.ablation_dir("avoidance", 15, row)
        d.mkdir(parents=True)
        jsonio.write(d / ablation.ABLATION_JSON, dataclasses.asdict(a))
    ds = tmp_path / "ds" / "avoidance-15"
    ds.mkdir(parents=True)
    write_run_toml(ds / "run.toml", Config().replace("sensing", noise=0.02).to_dict())
    rows += context.ablation_rows(plan)
    text = "\n".join(context.report_sections(plan, results.Collected(rows), tmp_path))
    assert "ADE 0.0251 m against the recorded one" in text and "(0.020 m per axis)" in text
    assert (tmp_path / "ablation-avoidance-15.png").stat().st_size > 1000
    assert "![information ablation, avoidance, K = 15](ablation-avoidance-15.png)" in text
    assert "| context | 0.0320 / 0.0640 | 0.0320 / 0.0640 | 0.0310 / 0.0620 |" in text
    assert "| (d) oracle: the tracked robot's ground truth | 0.0300 | 0.0600 | 0.750 | 5 (500) |" in text
    lines = [ln for ln in text.splitlines() if ln.startswith("- **avoidance-15")]
    assert "context / line 0.800 (target <= 0.85: met)" in lines[0] and "oracle" not in lines[0]
    assert "Flow-FL / C 1.032 (target <= 1.10: met; C / line 0.775)" in lines[0] and "(not worse)" in lines[0]
    assert "context / line 0.900 (target <= 0.85: missed)" in lines[1]
    # its C (0.031 m, 0.775 of the line) is below the target: the federated training is what falls short
    assert ("Why: the oracle reaches 0.750 of the line, the observer's whole context 0.775 at best (centralized): "
            "what the observer senses is enough when trained centrally; the federated training falls short") in lines[1]


def test_a_row_whose_file_is_not_here_is_kept_from_the_earlier_results_json(tmp_path: Path) -> None:
    plan = _plan(tmp_path)
    d = plan.ablation_dir("avoidance", 15, "oracle")
    d.mkdir(parents=True)
    a = ablation.Ablation("avoidance-15", "oracle", 5, 500, 100, 30, 0.02, 0.04, (0.1,), 1.0)
    jsonio.write(d / ablation.ABLATION_JSON, dataclasses.asdict(a))
    res, carried = context.collect(plan)
    assert carried == [] and {r.predictor for r in res.rows} == {"ablation_oracle"}
    assert res.missing  # the cells are not run
    earlier = tmp_path / "results.json"
    results.write_json(earlier, res.rows, "flowfl context")
    assert results.read_json(earlier) == res.rows
    (d / ablation.ABLATION_JSON).unlink()  # another machine: nothing of avoidance-15 here
    res2, carried = context.collect(plan, earlier)
    assert carried == ["avoidance-15"] and res2.rows == res.rows and res2.missing == res.missing
    text = "\n".join(context.report_sections(plan, res2, None, carried))
    assert "Some rows of avoidance-15 come from this report's results.json" in text
    assert "| (d) oracle: the tracked robot's ground truth | 0.0200 | 0.0400 | - | 5 (500) |" in text


def test_steps_whose_rows_the_report_already_holds_are_not_run_again(tmp_path: Path) -> None:
    plan = _plan(tmp_path)
    steps, _ = plan.all_steps()
    outputs = {str(p.relative_to(plan.out)) for s in steps for p in s.done if p.is_relative_to(plan.out)
               and not p.name == "replay.json"}
    plan.carried = frozenset(outputs)
    assert plan.all_steps()[0] == []  # everything carried: not even the recording
    fl_eval = "avoidance-15/fl-q0.6-quota60-context/eval/eval.json"
    plan.carried = frozenset(outputs - {fl_eval})
    left = [s.label for s in plan.all_steps()[0]]
    assert left == ["record avoidance-15", "avoidance-15/fl-q0.6-quota60-context replay",
                    "avoidance-15/fl-q0.6-quota60-context evaluate"]
    oracle = "avoidance-15/ablation-oracle/ablation.json"
    plan.carried = frozenset(outputs - {oracle})
    assert [s.label for s in plan.all_steps()[0]] == ["record avoidance-15", "avoidance-15/ablation-oracle"]
