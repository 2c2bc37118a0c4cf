"""End to end: a run whose disk fills up stops, says which file, and hangs nobody.

The recording's trajectories.dat is a link to /dev/full (every write fails with ENOSPC, as on a
full disk); it is written by the world's background writer thread, the path where a failed write
could otherwise be lost unseen.
"""

from __future__ import annotations

import os
import re

from flowfl import rundir
from tests.helpers import dump_logs, small_learning_config, start_run, write_config


def test_a_full_disk_stops_the_run_naming_the_file_and_the_robots_exit_cleanly(tmp_path):
    # Nothing learns: the world's writer is what fails (a learning run's end is the tests below).
    cfg = write_config(tmp_path / "run.toml", small_learning_config("full-disk").replace('mode = "flowfl"', 'mode = "none"'))
    out = tmp_path / "out"
    out.mkdir()
    os.symlink("/dev/full", out / rundir.TRAJECTORIES)
    run = start_run(cfg, out, "--steps", "800")
    code = run.wait(timeout=180)
    said = run.output()
    world_log = (out / "logs" / "world.log").read_text()
    assert code == 1, f"{said}\n{dump_logs(out)}"
    errors = [line for line in said.splitlines() if " ERROR " in line]
    assert len(errors) == 1 and "trajectories.dat: cannot write: No space left on device" in errors[0], said
    assert "Free space and run again" in errors[0] and "logs/world.log" in errors[0]
    assert "Traceback" not in said + world_log, world_log
    # Every robot was told the run is over (exit 0), none saw its world vanish.
    exits = re.findall(r"robot (\d+) exited with code (\d+)", said)
    assert sorted(int(r) for r, _ in exits) == list(range(6)) and {c for _, c in exits} == {"0"}, said
    # The world stopped early and left no summary: nothing takes this recording for a whole one.
    assert not (out / rundir.WORLD_JSON).exists()
    last = int((out / rundir.POSES).read_text().splitlines()[-1].split()[0])
    assert last < 799, "the world went on writing after its disk filled"


def _fill_at_the_end(tmp_path, name: str, full: str, mode: str = "flowfl"):
    """Run a short swarm in `mode` whose end-of-run file `full` (relative to the run directory) is
    written on a full disk (its temporary file is a link to /dev/full); the run directory, and
    what `flowfl up` said, with every process's log after it. The run must fail with exit 1, with
    no traceback anywhere, and `flowfl up` must name the file's process and its log."""
    cfg = write_config(tmp_path / "run.toml", small_learning_config(name).replace('mode = "flowfl"', f'mode = "{mode}"'))
    out = tmp_path / "out"
    (out / full).parent.mkdir(parents=True)
    os.symlink("/dev/full", f"{out / full}.tmp")
    run = start_run(cfg, out, "--steps", "600")
    code = run.wait(timeout=180)
    said, logs = run.output(), dump_logs(out)
    assert code == 1, f"{said}\n{logs}"
    assert "Traceback" not in said + logs, logs
    assert "the run's files are not all written" in said and "run finished" not in said, said
    assert not (out / full).exists() and not os.path.lexists(f"{out / full}.tmp")
    return out, said


def test_a_full_disk_at_the_end_fails_the_run_naming_the_robot_and_its_file(tmp_path):
    """The disk fills as robot 2 writes its summary at the run's end: robot 2 says which file and
    exits 1, the other robots' files, the world's and the vote's are written, and `flowfl up`
    fails naming robot 2 and its log (before: a traceback in robot-2.log and a run said finished)."""
    out, said = _fill_at_the_end(tmp_path, "full-end", rundir.agent_json(2))
    robot_log = (out / "logs" / "robot-2.log").read_text()
    assert f"robot 2: {out / rundir.agent_json(2)}: cannot write: No space left on device" in robot_log, robot_log
    assert re.search(r"ERROR .*robot 2 failed \(exit code 1\): see \S*logs/robot-2\.log", said), said
    assert all((out / rundir.agent_json(r)).exists() for r in (0, 1, 3, 4, 5))
    assert (out / rundir.WORLD_JSON).exists() and (out / rundir.FINAL_MODEL).exists()


def test_a_full_disk_under_the_fl_servers_files_fails_the_run_naming_them(tmp_path):
    out, said = _fill_at_the_end(tmp_path, "full-server", rundir.SERVER_JSON, mode="fl")
    server_log = (out / "logs" / "server.log").read_text()
    assert f"server: {out / rundir.SERVER_JSON}: cannot write: No space left on device" in server_log, server_log
    assert re.search(r"ERROR .*server failed \(exit code 1\): see \S*logs/server\.log", said), said
    assert all((out / rundir.agent_json(r)).exists() for r in range(6))
