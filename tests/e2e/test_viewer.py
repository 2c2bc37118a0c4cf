"""`flowfl up --viewer save`: the world and every robot process log into one recording (.rrd),
which `flowfl view` serves."""

from __future__ import annotations

import pytest

from flowfl.viewer import serve as viewer
from flowfl.viewer.viz import ROUND, STEP, entities

#: Its tests share a module fixture: one xdist worker runs them all.
pytestmark = pytest.mark.xdist_group("viewer-saved")

CONFIG = """
[run]
name = "saved"
behavior = "avoidance"
robots = 4
steps = 1500
seed = 4

[learning]
mode = "flowfl"
quota = 5
q_f = 0.5

[viewer]
forecast_every = 2
"""


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """One run with `--viewer save`: its run directory."""
    from tests.helpers import finished_run, write_config

    base = tmp_path_factory.mktemp("saved")
    return finished_run(write_config(base / "saved.toml", CONFIG), base / "saved", "--viewer", "save").out


def test_a_saved_run_holds_the_swarm_the_barrier_panel_and_the_losses(saved):
    from rerun.chunk import RrdReader

    path = saved / viewer.RRD
    reader = RrdReader(path)
    recordings = reader.recordings()
    assert len(recordings) == 1 and recordings[0].application_id == "flowfl"
    rows: dict[str, int] = {}
    timelines: dict[str, set[str]] = {}
    for chunk in reader.store().stream():
        p = chunk.entity_path.lstrip("/")
        rows[p] = rows.get(p, 0) + chunk.num_rows
        timelines.setdefault(p, set()).update(chunk.timeline_names)
    # The world's entities, on the step timeline, every step.
    assert rows[entities.ROBOTS] == 1500 and rows[entities.LINKS] == 1500
    assert STEP in timelines[entities.ROBOTS] and entities.WALLS in rows
    # Every robot process's barrier panel and state, on the step timeline.
    for r in range(4):
        assert STEP in timelines[entities.barrier(r)], f"robot {r}'s barrier panel is missing"
        assert rows[entities.state(r)] >= 3, f"robot {r} never changed state"
    # Rounds: per-robot validation loss and the federated loss on both timelines.
    assert {ROUND, STEP} <= timelines[entities.FEDERATED_LOSS]
    assert rows[entities.FEDERATED_LOSS] >= 2
    assert any(ROUND in timelines.get(entities.val_loss(r), set()) for r in range(4))
    # Forecasts of observed neighbours: observed, predicted and true steps.
    forecasts = [p for p in rows if p.startswith(entities.PREDICTIONS + "/")]
    assert any(p.endswith("/predicted") for p in forecasts) and any(p.endswith("/truth") for p in forecasts)


def test_flowfl_view_serves_a_saved_run(saved):
    import re
    import signal
    import subprocess
    import time
    import urllib.request

    from tests.helpers import ROOT, flowfl

    proc = subprocess.Popen(flowfl("view", str(saved)), cwd=ROOT, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        url = None
        t_end = time.monotonic() + 60
        while url is None and time.monotonic() < t_end:
            line = proc.stderr.readline()
            m = re.search(r"open (http://127\.0\.0\.1:\d+/\S*)", line)
            url = m.group(1) if m else None
        assert url, "flowfl view printed no viewer address"
        with urllib.request.urlopen(url.split("?")[0], timeout=10) as page:
            assert page.status == 200 and b"rerun" in page.read().lower()
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
