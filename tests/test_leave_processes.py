"""``consensus leave`` signals an agent of a running run, and never whatever process holds a pid now.

Real processes: a real ``consensus run`` writes its agents file (pid, start time, boot id, command line
of each agent) and removes it when the run ends; a launcher killed with SIGKILL cannot, so its stale
file stays, and an unrelated process stands in for a process that got a recorded pid after the run.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from agent_runtime.system.processes import process_identity
from tests.procs import SCENARIOS, consensus, paper_variant

pytestmark = [pytest.mark.processes, pytest.mark.timeout(240)]

RING = SCENARIOS / "membership-ring.toml"


def leave(tmp_path: Path, run_id: str, agent: int) -> subprocess.CompletedProcess:
    return subprocess.run(consensus("leave", run_id, "--id", str(agent), "--runs-dir", str(tmp_path)),
                          capture_output=True, text=True, timeout=60)


def refused(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in proc.stderr, proc.stderr
    assert "asked agent" not in proc.stdout
    return lines[0]


def wait_for_file(path: Path, run: subprocess.Popen, timeout: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            pass
        assert run.poll() is None, run.communicate()
        assert time.monotonic() < deadline, f"{path} never appeared"
        time.sleep(0.05)


def wait_gone(pids, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while any(process_identity(p) is not None for p in pids):
        assert time.monotonic() < deadline, f"agents {pids} still running"
        time.sleep(0.05)


def untouched(p: subprocess.Popen) -> None:
    """Alive, and no signal pending for it (one sent but not yet acted on would show here)."""
    assert p.poll() is None, "the unrelated process was signalled"
    status = dict(line.split(":", 1) for line in Path(f"/proc/{p.pid}/status").read_text().splitlines() if ":" in line)
    assert int(status["SigPnd"], 16) == 0 and int(status["ShdPnd"], 16) == 0, (status["SigPnd"], status["ShdPnd"])


def test_a_run_that_ended_leaves_no_agents_file_behind(tmp_path):
    scen = paper_variant(tmp_path / "short.toml", t_final="0.5")
    proc = subprocess.run(consensus("run", str(scen), "--run-id", "short", "--runs-dir", str(tmp_path)),
                          capture_output=True, text=True, timeout=200, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (tmp_path / "short" / "summary.txt").is_file() and not (tmp_path / "short" / "agents.json").exists()
    assert "no agents file: run 'short' is not running" in refused(leave(tmp_path, "short", 1))


def test_a_stale_agents_file_never_signals_an_unrelated_process(tmp_path):
    run = subprocess.Popen(consensus("run", str(RING), "--runs-dir", str(tmp_path), "--run-id", "stale",
                                     "--realtime-factor", "2"),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                           start_new_session=True)
    stranger = None
    try:
        path = tmp_path / "stale" / "agents.json"
        record = wait_for_file(path, run)
        assert record["run_id"] == "stale" and sorted(record["agents"]) == [str(i) for i in range(1, 7)]
        one = record["agents"]["1"]
        assert "agent" in one["argv"] and "--run-id" in one["argv"], one
        os.kill(run.pid, signal.SIGKILL)  # a launcher that cannot clean up: its agents die with it (PDEATHSIG)
        run.wait()
        wait_gone([a["pid"] for a in record["agents"].values()])
        assert path.exists(), "the stale file this test is about"
        assert f"pid {one['pid']} is not running" in refused(leave(tmp_path, "stale", 1))

        stranger = subprocess.Popen(["sleep", "300"], start_new_session=True)
        while (them := process_identity(stranger.pid)).argv != ("sleep", "300"):  # until its exec is done
            assert stranger.poll() is None

        def stale_with(entry: dict) -> str:
            path.write_text(json.dumps(record | {"agents": record["agents"] | {"1": entry}}))
            line = refused(leave(tmp_path, "stale", 1))
            untouched(stranger)
            assert "nothing was signalled" in line, line
            return line

        # its pid went to another process: another start time
        assert "is another process now" in stale_with(one | {"pid": stranger.pid})
        # even with its start time copied: another command line
        assert "not the recorded command line" in stale_with(one | {"pid": stranger.pid, "start": them.start})
        # a record that describes the unrelated process itself: not an agent of this run
        assert "is not agent 1 of run 'stale'" in stale_with(them.to_json())
        # an agents file of the old format (bare pids) is never trusted
        path.write_text(json.dumps({"1": stranger.pid}))
        assert "not a record of agent processes of schema" in refused(leave(tmp_path, "stale", 1))
        untouched(stranger)
    finally:
        for p in (stranger, run):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
