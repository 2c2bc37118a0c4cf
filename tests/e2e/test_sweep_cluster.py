"""flowfl sweep --cluster on a real Dask cluster the test starts (`dask scheduler`, two `dask worker`
processes, each with its nanny): the same cells as the sweep on this machine (the shared one,
tests/e2e/conftest.py), byte for byte, even though a worker is killed while it runs a replay (the
scheduler runs the step again elsewhere); a scheduler that is not there is a clear error."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from flowfl.wire.transport import free_port
from tests.e2e.conftest import tiny_sweep_args
from tests.helpers import flowfl
from tools.bench_sweep import digests

#: It reads shared recordings (tests/e2e/conftest.py): one xdist worker runs all their readers.
pytestmark = pytest.mark.xdist_group("recordings")

pytest.importorskip("distributed")

def children(pid: int) -> list[int]:
    """The child processes of `pid`, started by any of its threads."""
    out = []
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children") as f:
                out += [int(x) for x in f.read().split()]
    except OSError:
        pass
    return out


def cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def test_a_sweep_on_a_dask_cluster_equals_the_local_sweep_despite_a_killed_worker(tiny_sweep, tmp_path):
    def sweep(cells: str, *extra: str) -> subprocess.Popen:
        return subprocess.Popen(tiny_sweep_args(tiny_sweep.datasets, tmp_path / cells, tmp_path / "reports", *extra),
                                stderr=subprocess.PIPE, text=True)

    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                               "--port", str(port), "--no-dashboard"], env=env,
                              stdout=subprocess.DEVNULL, stderr=open(tmp_path / "scheduler.log", "w"))]
    try:
        for i in range(2):
            procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address,
                                           "--nthreads", "1", "--no-dashboard", "--name", f"w{i}"], env=env,
                                          cwd=tmp_path, stdout=subprocess.DEVNULL,
                                          stderr=open(tmp_path / f"worker{i}.log", "w")))
        t = time.monotonic()
        while sum("Registered to" in (tmp_path / f"worker{i}.log").read_text() for i in range(2)) < 2:
            assert time.monotonic() - t < 120, [(tmp_path / f"worker{i}.log").read_text()[-2000:] for i in range(2)]
            time.sleep(0.2)
        p = sweep("cluster", "--cluster", address)
        # Kill the worker process (not its nanny) that runs the first replay, while it runs.
        killed = None
        t = time.monotonic()
        while killed is None and p.poll() is None and time.monotonic() - t < 300:
            for nanny in procs[1:]:
                for worker in children(nanny.pid):
                    for step in children(worker):
                        if " replay " in cmdline(step):
                            os.kill(worker, signal.SIGKILL)
                            killed = (worker, step)
            time.sleep(0.05)
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-3000:]
        assert killed is not None, "no replay was seen running on a worker"
        time.sleep(0.5)
        assert not os.path.exists(f"/proc/{killed[1]}") or "zombie" in open(f"/proc/{killed[1]}/status").read().lower(), \
            "the killed worker's step outlived it"
        assert "5 steps run, 0 already done, 0 failed" in err, err[-3000:]
    finally:
        for proc in reversed(procs):
            proc.terminate()
        for proc in procs:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
    a, b = digests(tiny_sweep.cells), digests(tmp_path / "cluster")  # the benchmark's comparison
    assert len(a) == 9 and a == b, (a, b)
    print(f"\ncluster sweep: worker pid {killed[0]} killed while it ran replay pid {killed[1]}; "
          f"{len(a)} cell files identical to the local sweep")


def test_an_unreachable_cluster_is_a_clear_error(tmp_path):
    p = subprocess.run(flowfl("sweep", "--out", str(tmp_path / "c"), "--datasets", str(tmp_path / "d"),
                              "--report-dir", str(tmp_path), "--no-record", "--cluster",
                              f"tcp://127.0.0.1:{free_port()}", "--cluster-timeout", "3"), capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "cannot reach the Dask scheduler" in p.stderr and "Traceback" not in p.stderr, p.stderr
