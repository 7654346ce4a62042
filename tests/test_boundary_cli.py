"""Validate at the boundary, before anything starts: run ids, output paths, run sizes; one-line errors.

(The launcher's verdict on what a run left behind is tested in test_verdict.py.)

Every case runs the real ``consensus`` command and checks that it refuses at once (exit code 2), says
what was wrong in one message without a traceback, and started or wrote nothing.
"""
from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from tests.procs import SCENARIOS, consensus, paper_variant

PAPER = SCENARIOS / "paper.toml"


def refused(*args: str, cwd: Path) -> str:
    proc = subprocess.run(consensus(*args), capture_output=True, text=True, timeout=60, cwd=cwd)
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    return proc.stderr


@pytest.mark.parametrize("run_id", ["a/b", "**", "../../x", "$*", "a#b", "a//b", "*", "../../escape-dir",
                                    "x" * 5000, ".hidden"])
def test_a_bad_run_id_is_refused_before_anything_starts(tmp_path, run_id):
    runs = tmp_path / "runs"
    err = refused("run", str(PAPER), "--run-id", run_id, "--runs-dir", str(runs), cwd=tmp_path)
    assert "--run-id: run id" in err and len(err) < 400, err
    assert not runs.exists() and not (tmp_path.parent / "escape-dir").exists()
    for command in (["agent", str(PAPER), "--id", "1"], ["monitor", str(PAPER)]):
        err = refused(*command, "--run-id", run_id, cwd=tmp_path)
        assert "--run-id: run id" in err


def test_out_never_overwrites_silently_never_the_scenario_and_is_checked_first(tmp_path):
    scen = paper_variant(tmp_path / "s.toml", t_final="1.0")
    before = scen.read_bytes()
    existing = tmp_path / "old.rrd"
    existing.write_bytes(b"precious")
    runs = tmp_path / "runs"
    assert "exists; pass --force" in refused("run", str(scen), "--out", str(existing), "--runs-dir", str(runs),
                                             cwd=tmp_path)
    assert existing.read_bytes() == b"precious"
    assert "is the scenario file itself" in refused("run", str(scen), "--out", str(scen), "--force",
                                                    "--runs-dir", str(runs), cwd=tmp_path)
    assert scen.read_bytes() == before
    assert "is a directory" in refused("run", str(scen), "--out", str(tmp_path), "--runs-dir", str(runs),
                                       cwd=tmp_path)
    assert "not writable" in refused("run", str(scen), "--out", "/proc/self/x.rrd", "--runs-dir", str(runs),
                                     cwd=tmp_path)
    assert not runs.exists(), "nothing started"


def test_a_run_too_large_is_refused_with_its_figures_before_allocating(tmp_path):
    scen = paper_variant(tmp_path / "tiny-h.toml", h="1e-8")
    for command in ("simulate", "run", "monitor"):
        err = refused(command, str(scen), cwd=tmp_path)
        assert "--allow-large" in err and "GiB" in err and "steps" in err, err
