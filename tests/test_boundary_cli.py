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
    assert "found the scenario file itself" in refused("run", str(scen), "--out", str(scen), "--force",
                                                       "--runs-dir", str(runs), cwd=tmp_path)
    assert scen.read_bytes() == before
    assert "found a directory" in refused("run", str(scen), "--out", str(tmp_path), "--runs-dir", str(runs),
                                          cwd=tmp_path)
    assert "not writable" in refused("run", str(scen), "--out", "/proc/self/x.rrd", "--runs-dir", str(runs),
                                     cwd=tmp_path)
    assert not runs.exists(), "nothing started"
    # a monitor started by hand keeps an existing recording too, unless told otherwise
    assert "exists; pass --force" in refused("monitor", str(scen), "--out", str(existing), cwd=tmp_path)
    assert existing.read_bytes() == b"precious"


# /proc and /sys refuse new files whatever the permission bits say, and root passes every os.access check:
# only trying to create a file there tells (the issue: the monitor died 22 s after the start)
UNWRITABLE = ["/proc/x.rrd", "/sys/x.rrd", "/proc/new-folder/x.rrd", "/sys/kernel/x.rrd"]


@pytest.mark.parametrize("out", UNWRITABLE)
def test_an_out_where_no_file_can_be_created_is_refused_before_any_process_starts(tmp_path, out):
    scen = paper_variant(tmp_path / "s.toml", t_final="1.0")
    runs = tmp_path / "runs"
    err = refused("run", str(scen), "--out", out, "--runs-dir", str(runs), cwd=tmp_path)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: --out {out}: ") and \
        ("is not writable" in lines[0] or "cannot create its folder" in lines[0]), err
    assert not runs.exists(), "nothing started, no run folder made"
    assert not Path(out).exists() and not Path("/proc/new-folder").exists()
    err = refused("monitor", str(scen), "--out", out, cwd=tmp_path)  # by hand: refused at once too
    assert err.startswith(f"error: --out {out}: ") and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("flag, value", [("--runs-dir", "/proc/runs"), ("--runs-dir", "/sys"),
                                         ("--design-cache", "/proc/designs"), ("--design-cache", "/sys/designs")])
def test_every_folder_a_run_writes_is_tried_first(tmp_path, flag, value):
    scen = paper_variant(tmp_path / "s.toml", t_final="1.0")
    args = ["run", str(scen), flag, value, "--out", str(tmp_path / "x.rrd")]
    if flag != "--runs-dir":
        args += ["--runs-dir", str(tmp_path / "runs")]
    err = refused(*args, cwd=tmp_path)
    assert err.startswith(f"error: {flag} {value}") and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "runs").exists() and not (tmp_path / "x.rrd").exists()


def test_an_agent_or_monitor_started_by_hand_tries_its_files_first(tmp_path):
    for command, flag in ((["agent", str(PAPER), "--id", "1"], "--result"), (["monitor", str(PAPER)], "--summary"),
                          (["agent", str(PAPER), "--id", "1"], "--design-cache")):
        err = refused(*command, flag, "/proc/x", cwd=tmp_path)
        assert err.startswith(f"error: {flag} /proc/x: ") and len(err.strip().splitlines()) == 1, err


def test_a_run_too_large_is_refused_with_its_figures_before_allocating(tmp_path):
    scen = paper_variant(tmp_path / "tiny-h.toml", h="1e-8")
    for command in ("simulate", "run", "monitor"):
        err = refused(command, str(scen), cwd=tmp_path)
        assert "--allow-large" in err and "GiB" in err and "steps" in err, err


def test_sites_that_cannot_be_laid_out_are_refused_naming_each_problem_before_anything_starts(tmp_path):
    err = refused("run", str(PAPER), "--sites", "5", "--insecure", "--connect", "tcp/127.0.0.1:9", "--runs-dir",
                  str(tmp_path / "runs"), cwd=tmp_path)
    assert "cannot lay out the sites" in err, err
    assert "--sites needs the secure mode" in err and "drop --insecure" in err, err
    assert "cannot be combined with --connect" in err, err
    assert "--sites 5: expected 1 to 4 (the scenario's agents)" in err, err
    assert not (tmp_path / "runs").exists()  # no run folder, no bundle, no process
    err = refused("run", str(PAPER), "--sites", "two", cwd=tmp_path)
    assert "argument --sites: expected a whole number of sites, 1 or more; got 'two'" in err, err
