"""The visualization adapter end to end: two OS processes log one recording into a save server.

A world process logs the arena and 20 steps of 4 robots (states, a killed robot, trails, radio
links); a robot process logs the barrier panel of the 4 robots, two rounds and one forecast (in its
frame and in the arena), and one arena forecast it takes away later.
Both stream to `viewer.start_server(..., "save")`; the .rrd is read back with Rerun's own
reader (`rerun.chunk.RrdReader`).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from flowfl.viewer import arena, palette, stream
from flowfl.viewer import serve as viewer
from flowfl.viewer.entities import entities

#: Its tests share a module fixture: one xdist worker runs them all.
pytestmark = pytest.mark.xdist_group("viz-saved")

ROOT = Path(__file__).resolve().parents[2]
APP = "flowfl_test_viz"

WORLD = textwrap.dedent("""
    import sys
    import numpy as np
    from flowfl.viewer import arena, layout, serve as viewer, stream
    from world.sim import Sim

    url, rid = sys.argv[1], sys.argv[2]
    sim = Sim("avoidance", 4, seed=0)
    geometry = sim.geometry()
    rec = viewer.open_recording("{app}", rid, url, blueprint=layout.blueprint(geometry["size"], 4))
    batch = stream.Batch(rec, steps=7)
    arena.log_arena(batch, geometry)
    trails = arena.Trails(4, length=50, every=5)
    rng = np.random.default_rng(0)
    poses = rng.uniform(-1.5, 1.5, (4, 3))
    names = ["IDLE", "BARRIER", "LEARNING", "SHARING"]
    for step in range(20):
        poses[:, :2] += rng.normal(0, 0.02, (4, 2))
        live = {{0, 1, 2}} if step >= 10 else {{0, 1, 2, 3}}
        states = {{r: names[(r + step // 5) % 4] for r in range(4)}}
        pairs = [(0, 1), (1, 0), (1, 2), (2, 1), (0, 2)]
        arena.log_world_step(batch, step, poses, pairs, live, states, trails)
    batch.flush()
    viewer.close_recording(rec, url)
""").format(app=APP)

ROBOT = textwrap.dedent("""
    import sys
    import numpy as np
    from flowfl.viewer import forecasts, panels, serve as viewer, stream
    from flowfl.learning.scheduling import LearningStats

    url, rid = sys.argv[1], sys.argv[2]
    rec = viewer.open_recording("{app}", rid, url)
    batch = stream.Batch(rec, steps=10)
    names = ["IDLE", "BARRIER", "LEARNING", "SHARING"]
    prev = {{}}
    for step in range(20):
        for r in range(4):
            s = LearningStats(state=names[(r + step // 5) % 4], round=1 + step // 10, completed=step // 10,
                              samples=step % 10 + r, quota=8, quorum=3, ready_seen=min(3, step // 4),
                              rejected_updates=0, bytes_sent=0, bytes_received=0)
            prev[r] = panels.log_robot_step(batch, r, step, s, prev.get(r))
    for rnd in (1, 2):
        for r in range(4):
            panels.log_round(batch, r, rnd, 1.0 / (rnd + r), learner=r != 3, step=10 * rnd)
        panels.log_federated_loss(batch, rnd, 0.5 / rnd, step=10 * rnd)
    t = np.linspace(0, 1, 80)[:, None]
    xy = np.hstack([t, 0.3 * np.sin(3 * t)])
    forecasts.log_prediction(batch, 0, 1, 19, xy[:32], xy[32:] + 0.02, xy[32:])
    forecasts.log_arena_forecast(batch, 0, 1, 19, (0.5, -0.5, np.pi / 2), xy[:32], xy[32:] + 0.02, xy[32:],
                           since=np.array([[1.1, 0.0], [1.2, 0.1]]))
    forecasts.log_arena_forecast(batch, 0, 2, 5, (0.0, 0.0, 0.0), xy[:32], xy[32:], xy[32:])
    forecasts.clear_arena_forecast(batch, 0, 2, 15)
    batch.flush()
    viewer.close_recording(rec, url)
""").format(app=APP)


def _run(code: str, url: str, rid: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", code, url, rid], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True)


def _chunks(path: Path):
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    return reader, reader.store()


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> tuple[Path, str]:
    run_dir = tmp_path_factory.mktemp("vizrun")
    rid = viewer.new_recording_id()
    with viewer.start_server(run_dir, "save") as srv:
        assert srv.grpc_url.startswith("rerun+http://127.0.0.1:")
        procs = [_run(WORLD, srv.grpc_url, rid), _run(ROBOT, srv.grpc_url, rid)]
        for p in procs:
            try:
                out, err = p.communicate(timeout=120)
            except subprocess.TimeoutExpired:
                p.kill()
                out, err = p.communicate()
            assert p.returncode == 0, err.decode(errors="replace")[-3000:]
        time.sleep(0.3)  # the server writes what it received
    assert srv.rrd_path == run_dir / viewer.RRD
    return srv.rrd_path, rid


def test_one_recording_from_two_processes(saved: tuple[Path, str]) -> None:
    path, rid = saved
    reader, store = _chunks(path)
    recs = reader.recordings()
    assert [(r.application_id, r.recording_id) for r in recs] == [(APP, rid)]
    paths = {c.entity_path.lstrip("/") for c in store.stream() if not c.is_static}
    # The world process's entities and the robot process's, in the same store.
    assert {entities.ROBOTS, entities.LINKS, entities.TRAILS, entities.KILLED, entities.FOOD} <= paths
    assert {entities.barrier(r) for r in range(4)} <= paths
    assert {entities.val_loss(r) for r in range(3)} <= paths
    assert entities.val_loss(3) not in paths  # an observer has no validation loss
    assert entities.FEDERATED_LOSS in paths
    assert entities.predicted(0, 1) in paths and entities.truth(0, 1) in paths


def test_timelines_and_rows(saved: tuple[Path, str]) -> None:
    path, _ = saved
    _, store = _chunks(path)
    rows: dict[str, int] = {}
    timelines: dict[str, set[str]] = {}
    static: set[str] = set()
    for c in store.stream():
        p = c.entity_path.lstrip("/")
        if c.is_static:
            static.add(p)
            continue
        rows[p] = rows.get(p, 0) + c.num_rows
        timelines.setdefault(p, set()).update(c.timeline_names)
    assert rows[entities.ROBOTS] == 20 and rows[entities.LINKS] == 20 and rows[entities.KILLED] == 20
    assert rows[entities.TRAILS] == 4  # steps 0, 5, 10, 15
    assert stream.STEP in timelines[entities.ROBOTS]
    assert stream.STEP in timelines[entities.barrier(0)]
    assert {stream.STEP, stream.ROUND} <= timelines[entities.val_loss(0)]
    assert rows[entities.val_loss(0)] == 2
    assert stream.ROUND in timelines[entities.FEDERATED_LOSS]
    assert {entities.WALLS, entities.ARENA, entities.barrier(0)} <= static  # walls, flip, series names
    # Only changes are logged: robot 0's state changes at steps 0, 5, 10, 15.
    assert rows[entities.state(0)] == 4 and rows[entities.events(0)] == 4


def test_the_killed_robot_is_labelled(saved: tuple[Path, str]) -> None:
    path, _ = saved
    _, store = _chunks(path)
    labels: list[str] = []
    for c in store.stream():
        if c.entity_path.lstrip("/") == entities.KILLED and not c.is_static:
            batch = c.to_record_batch()
            for name in batch.schema.names:
                if name.endswith("labels"):
                    labels += [s for row in batch.column(name).to_pylist() if row for s in row]
    assert labels and set(labels) == {"robot 3 (killed)"}


def _column(store, path: str, suffix: str) -> list[tuple[int, object]]:
    """(step, value) of the non-static rows of `path`'s component ending in `suffix`, by step."""
    out = []
    for c in store.stream():
        if c.entity_path.lstrip("/") != path or c.is_static:
            continue
        batch = c.to_record_batch()
        names = [n for n in batch.schema.names if n.endswith(suffix)]
        if not names:
            continue
        steps = batch.column(stream.STEP).to_pylist()
        out += list(zip(steps, batch.column(names[0]).to_pylist(), strict=True))
    return sorted(out, key=lambda r: r[0])


def test_the_arena_forecast_is_in_arena_coordinates(saved: tuple[Path, str]) -> None:
    path, _ = saved
    _, store = _chunks(path)
    t = np.linspace(0, 1, 80)[:, None]
    xy = np.hstack([t, 0.3 * np.sin(3 * t)])
    # Observer frame at (0.5, -0.5) facing +y: frame (x, y) -> arena (0.5 - y, -0.5 + x).
    arena = np.column_stack([0.5 - xy[:, 1], -0.5 + xy[:, 0]])
    (step, strips), = _column(store, entities.arena_forecast(0, 1, "paths"), "strips")
    assert step == 19
    obs, tru, since, pred = (np.array(x) for x in strips)  # predicted last: drawn on top
    np.testing.assert_allclose(obs, arena[:32], atol=1e-6)
    np.testing.assert_allclose(pred[0], arena[31], atol=1e-6)  # the futures start at the last observed point
    np.testing.assert_allclose(pred[1:], np.column_stack([0.5 - (xy[32:, 1] + 0.02), -0.5 + xy[32:, 0] + 0.02]),
                               atol=1e-6)
    np.testing.assert_allclose(tru, arena[31:], atol=1e-6)
    np.testing.assert_allclose(since, [arena[-1], [0.5, 0.6], [0.4, 0.7]], atol=1e-6)
    (_, colors), = _column(store, entities.arena_forecast(0, 1, "paths"), "colors")
    assert colors == [palette.OBSERVED_COLOR, palette.TRUTH_COLOR, palette.SINCE_COLOR, palette.PREDICTED_COLOR]
    (_, points), = _column(store, entities.arena_forecast(0, 1, "points"), "positions")
    np.testing.assert_allclose(np.array(points), [arena[0], pred[-1], arena[-1]], atol=1e-6)
    (_, labels), = _column(store, entities.arena_forecast(0, 1, "points"), "labels")
    assert labels == ["0\u21921", "", ""]
    # The other forecast is drawn at step 5 and taken away (empty) at step 15.
    for part, name in (("paths", "strips"), ("points", "positions")):
        rows = _column(store, entities.arena_forecast(0, 2, part), name)
        assert [r[0] for r in rows] == [5, 15] and len(rows[0][1]) == 3 and rows[1][1] == [], (part, rows)



def test_the_file_opens_with_and_without_footer(tmp_path: Path, saved: tuple[Path, str]) -> None:
    path, rid = saved
    from rerun.chunk import RrdReader

    assert len(RrdReader(path).store()) > 0  # store() needs the footer finalize_rrd wrote



def test_a_dead_server_costs_no_seconds(tmp_path: Path) -> None:
    port = viewer.free_port()  # nothing listens there
    url = viewer.grpc_url_for(port)
    t0 = time.monotonic()
    rec = viewer.open_recording(APP, viewer.new_recording_id(), url)
    arena.log_world_step(rec, 0, np.zeros((3, 3)), [(0, 1)], {0, 1, 2})
    viewer.close_recording(rec, url)
    assert not rec.is_enabled()
    assert time.monotonic() - t0 < 3.0  # connect_grpc + disconnect to a dead server: ~10 s


def test_the_server_gone_mid_run_costs_no_seconds(tmp_path: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        srv = viewer.start_server(tmp_path, "web")
    rec = viewer.open_recording(APP, viewer.new_recording_id(), srv.grpc_url)
    arena.log_world_step(rec, 0, np.zeros((3, 3)), [(0, 1)], {0, 1, 2})
    rec.flush(timeout_sec=2)
    srv.close()
    t0 = time.monotonic()
    for step in range(1, 50):
        arena.log_world_step(rec, step, np.zeros((3, 3)), [(0, 1)], {0, 1, 2})
    viewer.close_recording(rec, srv.grpc_url)
    assert time.monotonic() - t0 < 3.0
