"""The robustness report (`flowfl.experiments.robustness_report`) from hand-made cells: the grid,
the row a cell gives, and the recommended rule (clean cost under 3%, least bad worst cell)."""

from __future__ import annotations

import json

from flowfl.experiments import robustness as rb
from flowfl.experiments import robustness_report as report


def _cell(out, cell, ade, attackers=(), suspects=None, cv=0.05):
    d = cell.dir(out)
    (d / "eval").mkdir(parents=True)
    (d / "eval" / "eval.json").write_text(json.dumps({"predictors": {
        "final_model": {"ade": ade, "fde": 2 * ade}, "constant_velocity": {"ade": cv}, "linear_fit": {"ade": 0.04}}}))
    counts = {str(j): {"judged": 4, "flagged": 4 if j in (suspects or ()) else 0, "drops_contradicted": 0}
              for j in range(15)}
    robots = [{"completed": 100, "reputation": {"robots": counts}} for _ in range(15)]
    (d / "replay.json").write_text(json.dumps({"attack": {"kind": cell.attack, "robots": list(attackers)},
                                               "robots": robots, "rounds_completed": 100,
                                               "agreement": {"agreed": True}, "wall_s": 1.0}))


def test_the_grid_holds_every_pair_clean_runs_first():
    cells = rb.grid()
    assert len(cells) == 2 * 5 * (1 + 11 * 2)
    assert all(c.attack == "none" for c in cells[:10])
    assert cells[10].attackers == 3
    c = rb.Cell("avoidance-15", "median", "noise", 3)
    assert c.name == "noise-3of15" and c.sets() == ["learning.aggregate=median", "attack.kind=noise",
                                                    "attack.fraction=0.2"]


def test_the_recommended_rule_is_cheap_when_clean_and_least_bad_when_attacked(tmp_path):
    d = "avoidance-15"
    ades = {"fedavg": (0.030, 0.060), "median": (0.0305, 0.033), "trimmed_mean": (0.0302, 0.036),
            "clip": (0.040, 0.031), "balance": (0.031, 0.045)}  # clip: 33% dearer when clean
    cells = []
    for rule, (clean, attacked) in ades.items():
        c0, c1 = rb.Cell(d, rule, "none", 0), rb.Cell(d, rule, "noise", 3)
        _cell(tmp_path, c0, clean)
        _cell(tmp_path, c1, attacked, attackers=(1, 2, 3), suspects=[1, 2, 3, 7])
        cells += [c0, c1]
    rows = report.collect(tmp_path, cells)
    best, stats = report.recommend(rows, [d])
    assert best == "median"
    assert abs(stats["clip"]["cost"] - 1 / 3) < 1e-9 and stats["fedavg"]["within"] == 0
    assert stats["median"]["within"] == 1 and stats["median"]["below_cv"] == 1
    r = rows[rb.Cell(d, "fedavg", "noise", 3)]
    assert r["caught"] == 1.0 and r["false_suspects"] == 1.0  # robot 7 named by each of 12 honest replicas
    path = report.write(tmp_path, tmp_path / "rep", rb.grid())
    text = path.read_text()
    assert "| median **(least bad)** |" in text and "10 of 230 cells done" in text
    assert "Recommended: **median**" in text  # 1.08x of its clean ADE and below CV: it meets the targets


def test_the_report_says_so_when_no_rule_meets_the_targets(tmp_path):
    d = "flocking-15"
    cells = []
    for rule in rb.RULES:
        c0, c1 = rb.Cell(d, rule, "none", 0), rb.Cell(d, rule, "poison_shift", 3)
        _cell(tmp_path, c0, 0.030)
        _cell(tmp_path, c1, 0.040 if rule == "balance" else 0.3)  # 1.33x at best
        cells += [c0, c1]
    text = report.write(tmp_path, tmp_path / "rep", cells).read_text()
    assert "**No rule meets the targets**" in text and "Least bad so far: **balance**" in text
    assert "Recommended:" not in text
