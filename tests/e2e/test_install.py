"""A non-editable install runs the smoke run from a folder that holds no source tree.

The project's files (tracked and new ones, as `git ls-files` lists them) are copied out, built
into a wheel and installed with pip into a fresh target folder T, without byte-compiling. The
run then uses this venv's interpreter (torch, zenoh, rerun from the venv) with PYTHONPATH=T and
its working directory in an empty folder, as `flowfl up compose/smoke.toml`: the config comes
from the shipped copy inside the package, and the byte code the run's processes leave in T
shows that they imported flowfl, world and agent from there.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import ROOT, Run, free_port

#: Its tests share a module fixture: one xdist worker runs them all.
pytestmark = pytest.mark.xdist_group("installed-wheel")

STEPS = 600


def _pip(*args: str, cwd: Path) -> None:
    res = subprocess.run([sys.executable, "-m", "pip", *args], cwd=cwd, capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, f"pip {' '.join(args)}:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """T: flowfl installed from a wheel of the working tree."""
    base = tmp_path_factory.mktemp("install")
    src = base / "src"
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, capture_output=True,
                           check=True, timeout=60).stdout.decode().split("\0")
    for name in filter(None, files):
        if (ROOT / name).is_file():
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, src / name)
    _pip("wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(base / "dist"), ".", cwd=src)
    (wheel,) = (base / "dist").glob("flowfl-*.whl")
    target = base / "T"
    _pip("install", "--no-deps", "--no-index", "--no-compile", "-q", "--target", str(target), str(wheel), cwd=base)
    return target


def _env(target: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONDONTWRITEBYTECODE", "PYTHONSAFEPATH")}
    env["PYTHONPATH"] = str(target)
    return env


def test_the_wheel_ships_the_code_and_the_configs(installed: Path):
    for pkg in ("flowfl", "world", "agent"):
        assert (installed / pkg / "__init__.py").exists(), pkg
    shipped = {p.name for p in (installed / "flowfl" / "compose").glob("*.toml")}
    assert shipped == {p.name for p in (ROOT / "compose").glob("*.toml")}
    assert not (installed / "compose").exists()  # inside the package, not a top-level folder
    assert not (installed / "tools").exists()  # run from the source tree, never installed


def test_an_installed_flowfl_runs_the_smoke_run_from_anywhere(installed: Path, tmp_path: Path):
    here = tmp_path / "elsewhere"
    here.mkdir()
    env = _env(installed)
    probe = ("import json, flowfl, world, agent, flowfl.cli\n"
             "from flowfl import config\n"
             "print(json.dumps([m.__file__ for m in (flowfl, world, agent, flowfl.cli)]"
             " + [str(config.find_config(a)) for a in ('compose/smoke.toml', 'smoke')]))\n")
    res = subprocess.run([sys.executable, "-c", probe], cwd=here, env=env, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    paths = [Path(p) for p in json.loads(res.stdout)]
    assert all(p.is_relative_to(installed) for p in paths), paths
    assert paths[-1] == paths[-2] == installed / "flowfl" / "compose" / "smoke.toml"

    out = here / "run"
    logf = open(tmp_path / "launcher.out", "wb")  # noqa: SIM115 - closed below
    proc = subprocess.Popen([sys.executable, "-m", "flowfl.cli", "up", "compose/smoke.toml", "--steps", str(STEPS),
                             "--no-progress", "--viewer", "none", "--out", "run",
                             "--listen", f"tcp/127.0.0.1:{free_port()}"],
                            cwd=here, env=env, stdout=logf, stderr=subprocess.STDOUT, start_new_session=True)
    run = Run(proc, out, "")
    try:
        code = run.wait(300)
    finally:
        logf.close()
    text = (tmp_path / "launcher.out").read_text(errors="replace")
    assert code == 0, text
    assert (out / "final_model.npz").exists(), text
    assert "steps = 600" in (out / "run.toml").read_text()
    # The run's own processes compiled what they imported from T (the probe above imported none of
    # these): the launcher, the world, the robots.
    for module in ("flowfl/procs/launch", "world/main", "agent/robot"):
        folder, _, name = module.rpartition("/")
        assert list((installed / folder / "__pycache__").glob(f"{name}.*.pyc")), f"{module} was not imported from T"
