"""The robustness report (`flowfl.experiments.robustness_report`) from hand-made cells: the grid,
the row a cell gives, and the recommended rule (clean cost under 3%, least bad worst cell)."""

from __future__ import annotations

import json

import pytest

from flowfl.errors import FlowflError
from flowfl.experiments import robustness as rb
from flowfl.experiments import robustness_report as report

ROUNDS_HEADER = ("round,robot_id,role,step_ready,step_quorum_seen,step_shared,step_done,n_samples,val_loss,"
                 "bytes_sent,bytes_received")


def _cell(out, cell, ade, attackers=(), suspects=None, cv=0.05):
    d = cell.dir(out)
    (d / "eval").mkdir(parents=True)
    (d / "eval" / "eval.json").write_text(json.dumps({"predictors": {
        "final_model": {"ade": ade, "fde": 2 * ade}, "constant_velocity": {"ade": cv}, "linear_fit": {"ade": 0.04}}}))
    counts = {str(j): {"judged": 4, "flagged": 4 if j in (suspects or ()) else 0, "drops_contradicted": 0}
              for j in range(15)}
    robots = [{"completed": 100, "reputation": {"robots": counts}} for _ in range(15)]
    (d / "rounds.csv").write_text(ROUNDS_HEADER + "\n" + "1,1,learner,0,0,0,0,20,0.1,0,0\n")
    (d / "replay.json").write_text(json.dumps({"attack": {"kind": cell.attack, "robots": list(attackers)},
                                               "robots": robots, "rounds_completed": 100,
                                               "agreement": {"agreed": True}, "wall_s": 1.0}))


def test_the_grid_holds_every_pair_clean_runs_first():
    cells = rb.grid()
    assert len(cells) == len(set(cells)) == 2 * (5 * (1 + 11 * 2) + (2 + 11 * 3))
    assert all(c.attack == "none" for c in cells[:14]) and {c.setting for c in cells[:14]} == set(rb.SETTINGS)
    assert cells[14].attackers == 3 and cells[14].setting != rb.PAPER_SETTING  # the wide quorum first
    assert {c.rule for c in cells if c.setting != rb.PAPER_SETTING} == set(rb.WIDE_RULES)
    assert {c.attackers for c in cells if c.setting != rb.PAPER_SETTING and c.rule == "fedavg"} == {0, 3}
    c = rb.Cell("avoidance-15", "median", "noise", 3)
    assert c.name == "noise-3of15" and c.sets() == ["learning.aggregate=median", "attack.kind=noise",
                                                    "attack.fraction=0.2"]
    assert c.dir(rb.Path("o")) == rb.Path("o/q0.2-20/avoidance-15/median/noise-3of15")


def test_a_round_has_an_honest_majority_only_with_enough_learners():
    assert not rb.honest_majority(15, 0.2, 3) and rb.honest_majority(15, 0.2, 1)  # 3 learners
    assert rb.honest_majority(15, 0.6, 3) and not rb.honest_majority(15, 0.6, 5)  # 9 learners


def test_the_share_of_rounds_without_an_honest_majority():
    assert abs(rb.no_majority_share(15, 0.2, 3) - 37 / 455) < 1e-12  # 2 or 3 of the 3 learners
    assert rb.no_majority_share(15, 0.6, 3) == 0.0 and rb.no_majority_share(15, 0.2, 0) == 0.0
    assert abs(rb.no_majority_share(15, 0.2, 1) - 0.0) < 1e-12  # 1 of 3 is never half


def test_no_majority_rounds_counts_rounds_at_least_half_attackers(tmp_path):
    lines = [ROUNDS_HEADER]
    for r, learners in ((1, (0, 1, 2)), (2, (1, 2, 3)), (3, (2, 4, 5))):  # attackers 1 and 2
        lines += [f"{r},{j},learner,0,0,0,0,20,0.1,0,0" for j in learners]
        lines += [f"{r},9,observer,0,0,0,0,0,,0,0"]
    (tmp_path / "rounds.csv").write_text("\n".join(lines) + "\n")
    assert rb.no_majority_rounds(tmp_path, {1, 2}) == 2


def test_kept_rows_stand_only_for_the_same_dataset(tmp_path):
    c = rb.Cell("avoidance-15", "median", "noise", 3)
    _cell(tmp_path / "runs", c, 0.03, attackers=(1, 2, 3))
    row = rb.row(c, tmp_path / "runs", "abc")
    rep = tmp_path / "rep"
    rep.mkdir()
    (rep / "results.json").write_text(json.dumps({"rows": [row, {**row, "rule": "fedavg", "dataset_digest": None}]}))
    assert list(report.kept_rows(rep, {"avoidance-15": "abc"})) == [c.key]
    assert report.kept_rows(rep, {"avoidance-15": "other"}) == {}
    rows = report.collect(tmp_path / "elsewhere", [c], report.kept_rows(rep, None))
    assert rows[c]["ade"] == 0.03  # no run directory: the kept row
    (rep / "results.json").write_text("{")
    with pytest.raises(FlowflError, match="results.json"):
        report.kept_rows(rep, None)


def test_a_dataset_digest_covers_what_a_replay_reads(tmp_path):
    (tmp_path / "trajectories.dat").write_bytes(b"a" * 10)
    (tmp_path / "comm_graph.dat").write_bytes(b"b")
    d0 = rb.dataset_digest(tmp_path)
    (tmp_path / "comm_graph.dat").write_bytes(b"c")
    assert rb.dataset_digest(tmp_path) != d0 and len(d0) == 16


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
    paper = rb.PAPER_SETTING
    assert best == (paper, "median")
    assert abs(stats[(paper, "clip")]["cost"] - 1 / 3) < 1e-9 and stats[(paper, "fedavg")]["within"] == 0
    assert stats[(paper, "median")]["within"] == 1 and stats[(paper, "median")]["below_cv"] == 1
    r = rows[rb.Cell(d, "fedavg", "noise", 3)]
    assert r["caught"] == 1.0 and r["false_suspects"] == 1.0  # robot 7 named by each of 12 honest replicas
    text = report.write(tmp_path, tmp_path / "rep", rb.grid()).read_text()
    assert "| median at (0.2, 20) **(least bad)** |" in text and "10 of 300 cells done" in text
    assert "No defence meets the targets" in text  # not every attack cell run
    text = report.write(tmp_path, tmp_path / "rep", cells).read_text()
    # 1.08x of its clean ADE and below CV in every cell of the grid given: it meets the targets
    assert "Recommended: **median at (0.2, 20)**" in text
    assert json.loads((tmp_path / "rep" / "results.json").read_text())["recommended"] == "median at (0.2, 20)"


def test_the_report_says_so_when_no_rule_meets_the_targets(tmp_path):
    d = "flocking-15"
    cells = []
    for rule in rb.RULES:
        c0, c1 = rb.Cell(d, rule, "none", 0), rb.Cell(d, rule, "poison_shift", 3)
        _cell(tmp_path, c0, 0.030)
        _cell(tmp_path, c1, 0.040 if rule == "balance" else 0.3)  # 1.33x at best
        cells += [c0, c1]
    text = report.write(tmp_path, tmp_path / "rep", cells).read_text()
    assert "**No defence meets the targets**" in text and "Least bad so far: **balance at (0.2, 20)**" in text
    assert "Recommended:" not in text


def test_forgery_and_live_results_come_back_from_results_json(tmp_path):
    rep, out = tmp_path / "rep", tmp_path / "runs"
    rep.mkdir()
    forge = {"dataset": "avoidance-15", "forged_sent": 5, "refused": [1, 2], "same_model": True, "same_rounds": True,
             "dataset_digest": "abc"}
    live = {"attack": "noise", "final_round": 3, "same_model": True, "same_rounds": True, "acts": {}}
    (rep / "results.json").write_text(json.dumps({"rows": [], "forge": [forge, {**forge, "dataset": "flocking-15"}],
                                                  "live": [live]}))
    assert report.restore_checks(rep, out, {"avoidance-15": "abc", "flocking-15": "other"}) == 2
    assert json.loads((out / "forge" / "avoidance-15.json").read_text()) == forge
    assert not (out / "forge" / "flocking-15.json").exists()  # another dataset: run again
    text = report.write(out, rep, []).read_text()
    assert "| avoidance-15 | 5 | 1-2 | True | True |" in text and "| noise | 3 | True | True | - |" in text
    held = json.loads((rep / "results.json").read_text())
    assert held["forge"] == [forge] and held["live"] == [live]


def test_a_defence_is_a_rule_at_a_setting_costed_against_fedavg_at_the_papers(tmp_path):
    d, wide = "avoidance-15", rb.SETTINGS[1]
    cells = [rb.Cell(d, "fedavg", "none", 0), rb.Cell(d, "median", "none", 0), rb.Cell(d, "median", "alie", 3),
             rb.Cell(d, "median", "none", 0, wide), rb.Cell(d, "median", "alie", 3, wide)]
    for c, ade in zip(cells, (0.030, 0.030, 0.060, 0.0305, 0.031), strict=True):
        _cell(tmp_path, c, ade, attackers=(1, 2, 3) if c.attackers else ())
    best, stats = report.recommend(report.collect(tmp_path, cells), [d])
    assert best == (wide, "median")  # 1.02x of its clean ADE, where the paper's setting gives 2x
    assert abs(stats[(wide, "median")]["cost"] - 0.0305 / 0.030 + 1) < 1e-12  # against FedAvg at (0.2, 20)
    text = report.write(tmp_path, tmp_path / "rep", cells).read_text()
    assert "| median at (0.6, 60) **(recommended)** |" in text and "Recommended: **median at (0.6, 60)**" in text


def test_a_table_shows_only_the_rules_the_grid_runs_at_that_setting_and_count(tmp_path):
    # FedAvg at (0.6, 60) is the reference at 3 attackers only: its 1-attacker column would stay empty
    _cell(tmp_path, rb.Cell("avoidance-15", "fedavg", "none", 0), 0.03)
    text = report.write(tmp_path, tmp_path / "rep", rb.grid()).read_text()
    wide = rb.SETTINGS[1]
    one = text.split(f"### 1 of 15 attackers at (q_F, quota) = {wide}")[1].split("###")[0]
    three = text.split(f"### 3 of 15 attackers at (q_F, quota) = {wide}")[1].split("###")[0]
    assert "| attack | median |" in one and "fedavg" not in one
    assert "| attack | fedavg | median |" in three
