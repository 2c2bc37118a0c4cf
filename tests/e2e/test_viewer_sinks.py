"""Where `flowfl up` sends its recording: `--viewer connect [URL]`, `--viewer save PATH`, fixed web ports.

The viewer that is "already open" in the connect test is a real Rerun gRPC server the test starts
(`rerun --serve-grpc --save FILE`, as `serve.start_server(..., "save")` runs it): whatever the
run's processes send it lands in FILE, which is read back with Rerun's own reader.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from flowfl.viewer import serve as viewer
from flowfl.viewer.viz import entities
from tests.helpers import dump_logs, free_port

STEPS = 800
CONFIG = f"""
[run]
name = "sinks"
behavior = "avoidance"
robots = 4
steps = {STEPS}
seed = 4

[learning]
mode = "flowfl"
quota = 5
q_f = 0.5

[viewer]
forecast_every = 1
"""
#: 200 steps, nothing learns: what these runs check is where the recording goes.
SHORT = CONFIG.replace(f"steps = {STEPS}", "steps = 200").replace('mode = "flowfl"', 'mode = "none"')


def _rows(path: Path) -> dict[str, int]:
    """Rows per entity path of the recording at `path` (one recording, application flowfl)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    assert [r.application_id for r in reader.recordings()] == ["flowfl"]
    rows: dict[str, int] = {}
    for chunk in reader.store().stream():
        p = chunk.entity_path.lstrip("/")
        rows[p] = rows.get(p, 0) + chunk.num_rows
    return rows


def test_connect_sends_the_world_and_the_robots_to_a_viewer_already_open(run_factory, tmp_path):
    srv = viewer.start_server(tmp_path / "users-viewer", "save")
    try:
        run = run_factory(CONFIG, "connected", "--viewer", "connect", srv.grpc_url)
        run.check(300)
        time.sleep(0.5)  # the server writes what it received
    finally:
        srv.close()
    procs = run.processes()
    assert procs.get("viewer") is None and procs["viewer_grpc"] == srv.grpc_url  # no server of its own
    assert not (run.out / viewer.RRD).exists() and not (run.out / "logs" / "viewer.log").exists()
    rows = _rows(srv.rrd_path)
    # The viewer feed: the world's frames, every step.
    assert rows[entities.ROBOTS] == STEPS and rows[entities.LINKS] == STEPS
    # Every robot process: its barrier panel; the forecasters: forecasts of their neighbours.
    for r in range(4):
        assert rows.get(entities.barrier(r), 0) >= 1, f"robot {r} sent nothing\n{dump_logs(run.out)}"
    forecasts = [p for p in rows if p.startswith(entities.PREDICTIONS + "/")]
    assert any(p.endswith("/predicted") for p in forecasts), sorted(rows)


def test_connect_to_nothing_warns_once_and_the_run_goes_on(run_factory):
    url = viewer.grpc_url_for(free_port())  # nothing listens there
    run = run_factory(SHORT, "nobody", "--viewer", "connect", url)
    run.check(300)
    out = run.output()
    assert out.count("no Rerun viewer answers at " + url) == 1, out
    assert json.loads((run.out / "world.json").read_text())["steps"] == 200
    # No process of the run tried the dead URL (each would have said so in its log).
    logs = {f.name: f.read_text() for f in (run.out / "logs").glob("*.log")}
    assert "world.log" in logs and not [n for n, text in logs.items() if "does not answer" in text]
    assert "viewer-feed.log" not in logs
    assert json.loads((run.out / "processes.json").read_text()).get("viewer_grpc") is None


def test_save_path_writes_the_recording_where_asked(run_factory, tmp_path):
    target = tmp_path / "recordings" / "mine.rrd"
    run = run_factory(SHORT, "elsewhere", "--viewer", "save", str(target))
    run.check(300)
    assert target.exists() and not (run.out / viewer.RRD).exists()
    assert _rows(target)[entities.ROBOTS] == 200  # finalized: RrdReader.store() opens it
    assert f'save_path = "{target}"' in (run.out / "run.toml").read_text()
    assert f"flowfl view {target}" in run.output()


def test_web_mode_uses_the_configured_ports(run_factory):
    g, w = free_port(), free_port()
    while w == g:
        w = free_port()
    run = run_factory(SHORT, "webports", "--viewer", "web",
                      "--set", f"viewer.grpc_port={g}", "--set", f"viewer.web_port={w}")
    run.check(300)
    procs = run.processes()
    assert procs["viewer_grpc"] == f"rerun+http://127.0.0.1:{g}/proxy"
    assert procs["viewer_url"].startswith(f"http://127.0.0.1:{w}/?url=")
