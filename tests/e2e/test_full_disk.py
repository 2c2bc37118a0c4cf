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
    cfg = write_config(tmp_path / "run.toml", small_learning_config("full-disk"))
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
