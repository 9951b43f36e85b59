"""The wheel works outside the repository (issue 25): ``python -m build`` makes a wheel and an sdist; the wheel,
installed with its dependencies into a fresh venv in a temporary folder, runs the commands from that folder, its
example files copied out with ``canloop examples``, and every room and every shipped file is in it.

Slow (a build and a venv with numpy, scipy, dask, ...: about a minute with pip's cache warm), so marked ``wheel``
(``-m 'not wheel'`` leaves it out). pip resolves the dependencies from the index this machine is configured with
(pip's own configuration, untouched here) and reuses the wheels in pip's cache.
"""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

import pytest

from canloop.shipped import SHIPPED, shipped_files

ROOT = Path(__file__).resolve().parents[1]

pytestmark = [pytest.mark.wheel, pytest.mark.timeout(900)]


def _run(cmd, cwd, env=None, timeout=600):
    done = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, f"{cmd} exited {done.returncode}\nstdout:\n{done.stdout}\nstderr:\n{done.stderr}"
    return done


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """(wheel, sdist) built from this checkout into a temporary folder."""
    dist = tmp_path_factory.mktemp("dist")
    _run([sys.executable, "-m", "build", "--outdir", str(dist), str(ROOT)], cwd=dist)
    wheels, sdists = sorted(dist.glob("canloop-*.whl")), sorted(dist.glob("canloop-*.tar.gz"))
    assert len(wheels) == 1 and len(sdists) == 1, sorted(p.name for p in dist.iterdir())
    return wheels[0], sdists[0]


@pytest.fixture(scope="module")
def installed(built, tmp_path_factory):
    """(the venv's bin folder, a work folder away from the checkout, its environment)."""
    base = tmp_path_factory.mktemp("installed")
    assert ROOT not in base.parents
    venv = base / "venv"
    _run([sys.executable, "-m", "venv", str(venv)], cwd=base)
    bin_dir = venv / "bin"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    env["PATH"] = f"{bin_dir}{os.pathsep}{env.get('PATH', '')}"
    env["CANLOOP_RUNS_DIR"] = str(base / "work" / "runs")
    # --no-compile: the commands below compile what they import; the rest of scipy, dask, ... is never run here
    _run([str(bin_dir / "python"), "-m", "pip", "install", "--quiet", "--no-compile", str(built[0])], cwd=base, env=env,
         timeout=900)
    work = base / "work"
    work.mkdir()
    return bin_dir, work, env


def test_the_wheel_holds_every_room_and_every_shipped_file(built):
    wheel, sdist = built
    names = set(zipfile.ZipFile(wheel).namelist())
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    for package, folder in config["package-dir"].items():
        sources = sorted((ROOT / folder).glob("*.py"))
        assert sources, f"{folder}/ (package {package}) has no module"
        for source in sources:
            assert f"{package.replace('.', '/')}/{source.name}" in names, f"{folder}/{source.name} not in the wheel"
    # every folder of a room that is a package (cli/commands, ...) is listed, so its modules are in the wheel
    for package, folder in config["package-dir"].items():
        for init in (ROOT / folder).rglob("__init__.py"):
            sub = ".".join([package, *init.parent.relative_to(ROOT / folder).parts])
            assert sub in config["packages"], f"{init.parent} is a package but {sub} is not in pyproject's packages"
    for name in SHIPPED:
        for path in shipped_files(name):
            inside = f"canloop/{name}/{path.relative_to(ROOT / name).as_posix()}"
            assert inside in names, f"{inside} (shipped {name}) is not in the wheel"
    metadata = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert "Author: canloop developers" in metadata
    assert "Project-URL: Documentation, " in metadata
    assert sdist.name == wheel.name.split("-py3")[0] + ".tar.gz"


def test_the_installed_wheel_runs_the_commands_outside_the_checkout(installed):
    bin_dir, work, env = installed
    canloop = str(bin_dir / "canloop")
    where = _run([str(bin_dir / "python"), "-c",
                  "import canloop, canloop.config.loop as l; print(canloop.__file__); print(l.LOOPS_DIR)"],
                 cwd=work, env=env).stdout.split()
    for path in where:  # the package and its data come from the venv, not from the checkout
        assert Path(path).resolve().is_relative_to((bin_dir.parent).resolve()), where

    version = _run([canloop, "--version"], cwd=work, env=env).stdout
    from canloop import __version__

    assert version.strip() == f"canloop {__version__}"
    helped = " ".join(_run([canloop, "--help"], cwd=work, env=env).stdout.split())
    assert "docs/ in the canloop repository" in helped and "installed: https://" in helped

    # the same numbers as this checkout's own run (the simulation is deterministic)
    sim = _run([canloop, "sim"], cwd=work, env=env).stdout
    here = subprocess.run([sys.executable, "-m", "canloop", "sim"], capture_output=True, text=True, cwd=ROOT)
    assert sim == here.stdout and "ISE (sampled, 13-38 s): " in sim

    table = _run([canloop, "table", "--seeds", "2"], cwd=work, env=env).stdout
    here = subprocess.run([sys.executable, "-m", "canloop", "table", "--seeds", "2", "--workers", "1"],
                          capture_output=True, text=True, cwd=ROOT)
    assert table == here.stdout and "paper's second Table 1" in table

    copied = _run([canloop, "examples", "ex"], cwd=work, env=env)
    assert (work / "ex" / "sweeps" / "smoke.toml").is_file() and (work / "ex" / "loops" / "paper.toml").is_file()
    again = subprocess.run([canloop, "examples", "ex"], cwd=work, env=env, capture_output=True, text=True)
    assert again.returncode == 2 and len(again.stderr.strip().splitlines()) == 1 and "overwrit" in again.stderr
    assert "Traceback" not in copied.stderr + again.stderr

    _run([canloop, "sweep", "ex/sweeps/smoke.toml", "--seeds", "2", "--workers", "1", "--out", "smoke.parquet"],
         cwd=work, env=env)
    import pyarrow.parquet as pq

    rows = pq.read_table(work / "smoke.parquet").num_rows
    # smoke.toml: models 1, 2 x references square, step:2 x (rd100, invgam and the normal grid's reachable cells)
    # x 2 seeds, plus one ref row per model and reference
    assert rows >= 2 * 2 * 2 * 2 + 4, rows

    _run([canloop, "sim", "--record", "run.mcap"], cwd=work, env=env)
    cost = _run([canloop, "cost", "--delay", "rd100", "--controller", "run.mcap"], cwd=work, env=env).stdout
    assert "E[ISE]" in cost and "stable      mean-square: yes" in cost, cost
