"""A full disk (/dev/full: every write fails with ENOSPC) gives a RunDirError naming the file,
from the run directory's writers and from the world's background writer thread."""

from __future__ import annotations

import numpy as np
import pytest

from flowfl import rundir
from flowfl.errors import RunDirError
from flowfl.rundir.base import TextWriter
from world.main import Background

FULL = "/dev/full"


class Lines(TextWriter):
    """The smallest writer of one item at a time, as the background thread drives them."""

    def write(self, line: str) -> None:
        self._put(line + "\n")


def test_a_writer_on_a_full_disk_names_its_file_at_flush_and_close():
    w = rundir.PoseWriter(FULL)
    w.write(0, np.zeros((3, 3)))  # buffered: nothing reaches the disk yet
    with pytest.raises(RunDirError, match=r"^/dev/full: cannot write: No space left on device; is its disk full"):
        w.flush()
    with pytest.raises(RunDirError, match="/dev/full: cannot write"):
        w.close()  # the rows still buffered fail again, and the file is closed all the same
    w.close()  # idempotent once closed


def test_a_write_larger_than_the_buffer_fails_at_the_write():
    w = rundir.ReadingsWriter(FULL, robots=2)
    big = np.zeros((2, 8)), np.zeros((2, 2))
    with pytest.raises(RunDirError, match="/dev/full"):
        for step in range(200_000):  # 1 MiB of records fills the buffer
            w.write(step, *big)
    with pytest.raises(RunDirError):
        w.close()


def test_the_background_writer_hands_its_error_to_the_worlds_thread():
    bg = Background(Lines(FULL))
    bg.write("0 1 2")
    bg.flush()  # fails on the writer's thread
    bg._thread.join(timeout=10)
    assert isinstance(bg.error, RunDirError)
    with pytest.raises(RunDirError, match="/dev/full: cannot write"):
        bg.write("1 2 3")
    with pytest.raises(RunDirError):
        bg.__exit__(None, None, None)


def _full_beside(path) -> None:
    """Make the temporary file a whole-file writer writes beside `path` a link to /dev/full."""
    import os

    os.symlink(FULL, f"{path}.tmp")


#: A server.json's fields, as `rundir.write_server` checks them.
SERVER = {name: kind() for name, kind in rundir.SERVER_FIELDS.items()}
WHOLE = {
    "agents/robot-N.json": lambda p: rundir.write_agent(p, rundir.AgentSummary(2, 10, 10, 3, {})),
    "model.npz": lambda p: rundir.write_model(p, rundir.ModelFile(np.zeros(3, np.float32), 1, 16, "paper"),
                                              check_shape=False),
    "run.toml": lambda p: rundir.write_run_toml(p, {"run": {"name": "x"}}),
    "server.json": lambda p: rundir.write_server(p, SERVER),
}


@pytest.mark.parametrize("name", sorted(WHOLE))
def test_a_whole_file_on_a_full_disk_is_not_written_and_what_it_held_stands(tmp_path, name):
    from flowfl.errors import WriteError

    path = tmp_path / name.replace("/", "-")
    path.write_bytes(b"held before")
    _full_beside(path)
    with pytest.raises(WriteError, match=rf"{path.name}: cannot write: No space left on device; is its disk full\? "
                                         r"Free space and run again \(it was not written; what it held before stands\)"):
        WHOLE[name](path)
    assert path.read_bytes() == b"held before"
    assert not (tmp_path / f"{path.name}.tmp").exists(), "the temporary file (here the link) is removed"
    WHOLE[name](path)  # with room again, it is written whole
    assert path.read_bytes() != b"held before"
