"""An installed package runs its own example: the bundled scenarios and their JSON Schema ship in the wheel.

The wheel is built from this checkout (``pip wheel``, not editable) and installed with ``--no-deps`` into a
fresh virtual environment in a temporary folder; the dependencies (zenoh, numpy, rerun, ...) come from the
environment running the tests, added to the new one's path by a ``.pth`` line (a folder named in a ``.pth``
file is put on the path, its own ``.pth`` files are not run: this checkout's editable install stays out).
Every command runs from a folder that holds no scenario, so only the installed package can answer.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

pytestmark = [pytest.mark.processes, pytest.mark.timeout(600)]


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(the new environment's bin folder, a folder with nothing in it) after `pip install <wheel>`."""
    tmp = tmp_path_factory.mktemp("wheel")
    # A copy of the checkout (links kept): the build writes build/ beside the sources, not into this checkout,
    # and nothing left there by an earlier build can slip into the wheel.
    src = tmp / "src"
    shutil.copytree(ROOT, src, symlinks=True, ignore=shutil.ignore_patterns(
        ".git", "build", "runs", "*.egg-info", "__pycache__", ".pytest_cache", ".hypothesis", "*.rrd"))
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", str(src), "-w", str(tmp)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    (wheel,) = tmp.glob("consensus_runtime-*.whl")
    env_dir = tmp / "venv"
    venv.create(env_dir, with_pip=True)
    bin_dir = env_dir / "bin"
    py = bin_dir / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    Path(site, "test-dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    proc = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    elsewhere = tmp / "elsewhere"
    elsewhere.mkdir()
    return bin_dir, elsewhere


def run_in(installed, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    bin_dir, cwd = installed
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PATH"] = f"{bin_dir}{os.pathsep}{env.get('PATH', '')}"
    return subprocess.run([str(bin_dir / "consensus"), *args], capture_output=True, text=True, timeout=timeout,
                          cwd=cwd, env=env)


def test_the_installed_package_is_the_wheel_not_this_checkout(installed):
    bin_dir, cwd = installed
    where = subprocess.run([str(bin_dir / "python"), "-c", "import agent_runtime, agent_runtime.core.bundled as b; "
                            "print(agent_runtime.__file__); print(b.bundled_dir())"],
                           capture_output=True, text=True, cwd=cwd, check=True).stdout.split()
    assert all(Path(p).resolve().is_relative_to(bin_dir.parent.resolve()) for p in where), where
    folder = Path(where[1])
    assert not folder.is_symlink() and (folder / "scenario.schema.json").is_file()
    shipped = sorted(p.name for p in folder.glob("*.toml"))
    assert shipped == sorted(p.name for p in (ROOT / "scenarios").glob("*.toml"))
    for name in shipped:  # the files themselves, byte for byte
        assert (folder / name).read_bytes() == (ROOT / "scenarios" / name).read_bytes(), name


def test_consensus_scenarios_lists_each_with_the_first_line_of_its_description(installed):
    proc = run_in(installed, "scenarios")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    expected = {}
    for path in sorted((ROOT / "scenarios").glob("*.toml")):
        expected[path.stem] = tomllib.loads(path.read_text())["description"].strip().splitlines()[0]
    listed = {ln.split()[0]: ln.split(None, 1)[1] for ln in lines[:len(expected)]}
    assert listed == expected
    assert f"{len(expected)} scenarios in " in proc.stdout and "scenario.schema.json" in proc.stdout


def test_simulate_and_run_paper_by_name_from_any_directory(installed):
    proc = run_in(installed, "simulate", "paper", "--t-final", "1.0")
    assert proc.returncode == 0, proc.stderr
    assert "in-process reference: paper, 4 agents, 100 RK4 steps" in proc.stdout
    proc = run_in(installed, "run", "paper", "--t-final", "0.5", "--run-id", "installed", timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "(identical)" in proc.stdout and "FAILED" not in proc.stdout
    assert (installed[1] / "runs" / "installed.rrd").is_file()


def test_a_real_file_wins_over_a_bundled_name(installed, tmp_path):
    bin_dir, cwd = installed
    mine = (ROOT / "scenarios" / "weighted.toml").read_text()
    (cwd / "paper").write_text(mine)  # a file called paper: that is what `paper` means here
    try:
        proc = run_in(installed, "simulate", "paper", "--t-final", "0.1")
    finally:
        (cwd / "paper").unlink()
    assert proc.returncode == 0, proc.stderr
    assert "in-process reference: weighted" in proc.stdout
    proc = run_in(installed, "simulate", "no-such-scenario")
    assert proc.returncode == 2 and "no bundled scenario has that name either" in proc.stderr
    assert "paper" in proc.stderr and "Traceback" not in proc.stderr
