"""Watching a run live: the viewer sinks are checked before any agent starts, a served run says where to look,
and a real viewer receives the run while it goes.

The live tests (marker ``viewer``) drive real viewers: the native one, headless, through
``rerun.experimental.ViewerClient`` (its state lists the recording's timeline range; it saves its own
frame), and the web viewer in headless Debian chromium driven by Playwright (``apt-get install -y
chromium``; ``pip install playwright``; Playwright's own browser download is not needed).  They skip
with the reason when the native viewer cannot render here (tests/conftest.py's session probe) or when
chromium or Playwright is missing.  Software rendering on two busy cores lags tens of seconds behind
the run, so the runs are paced slowly (``--realtime-factor``), every wait is generous, nothing is timed,
and a run is interrupted once the check has passed.

``CONSENSUS_LIVE_SHOTS=DIR`` also leaves the mid-run screenshots in DIR as ``live-native-viewer.png``
and ``live-web-viewer.png`` (how docs/ got them), taken a little later in the run.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import urllib.request
from pathlib import Path

import pytest

from agent_runtime.contract.protocol import MonitorStatus, MonitorSummary
from agent_runtime.contract.run_folder import RunFolder
from agent_runtime.core.errors import ConsensusError
from agent_runtime.core.scenario import load_scenario
from agent_runtime.system.processes import stop_process_groups
from tests.procs import SCENARIOS, Watch, consensus, free_port, poll_until, wait_for, wait_listening, wait_running
from tests.shots import AGENT_PIXELS, agent_pixels, drawn, not_blank
from viewer.sinks import (DEFAULT_CONNECT_URL, ViewerSinks, add_viewer_arguments, check_sinks, parse_grpc_url,
                          sinks_from_args, tcp_problem, viewer_argv, web_viewer_url)

PAPER = SCENARIOS / "paper.toml"
ASYNC = SCENARIOS / "async.toml"
SHOTS = os.environ.get("CONSENSUS_LIVE_SHOTS")
URL_LINE = re.compile(r"^live viewer: open (http://\S+)$", re.M)
CHROMIUM_ARGS = ["--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--ignore-gpu-blocklist"]
RUN_ID = "live"
LATER = 1000  # steps: the kept screenshots (CONSENSUS_LIVE_SHOTS) are taken this much further into the run


class Launcher:
    """``consensus run`` in the background (run id RUN_ID); its stderr collected line by line as it comes."""

    def __init__(self, tmp: Path, *args: str, env: dict[str, str] | None = None, scenario: Path = PAPER) -> None:
        self.runs = tmp / "runs"
        self.run_dir = self.runs / RUN_ID
        self.scenario = scenario
        self.ids = load_scenario(scenario).ids
        self.proc = subprocess.Popen(consensus("run", str(scenario), "--runs-dir", str(self.runs), "--run-id", RUN_ID,
                                               *args),
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                                     text=True, cwd=tmp, env=env, start_new_session=True)
        self.lines: list[str] = []
        self.stdout = ""
        self._err = threading.Thread(target=self._read_stderr, daemon=True)
        self._err.start()
        self._out = threading.Thread(target=self._read_stdout, daemon=True)
        self._out.start()

    def _read_stderr(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    def _read_stdout(self) -> None:
        self.stdout = self.proc.stdout.read()

    @property
    def stderr(self) -> str:
        return "\n".join(self.lines)

    def url(self, timeout: float = 120) -> str:
        """The live viewer's URL, as the launcher prints it for the user: the only place that names the web page
        (its port is the server's choice), and what the served-run tests are about."""
        def printed() -> str | None:
            if (m := URL_LINE.search(self.stderr)) is not None:
                return m.group(1)
            if self.proc.poll() is not None:
                self._err.join(5)  # what it printed before it exited
                m = URL_LINE.search(self.stderr)
                return m.group(1) if m else "exited"
            return None
        url = wait_for(printed, lambda: f"the live viewer's URL; stderr:\n{self.stderr}", timeout)
        assert url != "exited", f"the launcher exited first; stderr:\n{self.stderr}"
        return url

    def wait_running(self, timeout: float = 180) -> None:
        """Until every agent has passed the start barrier (its result file says so)."""
        wait_running(self.run_dir, self.ids, timeout, alive={"consensus run": self.proc})

    def watch(self) -> Watch:
        """The run's telemetry, with the launcher's certificate from the run's own bundle (secure by default)."""
        return Watch.secure(load_scenario(self.scenario), RUN_ID, self.run_dir / "secure")

    def wait(self, timeout: float) -> int:
        code = self.proc.wait(timeout=timeout)
        self._err.join(10)
        self._out.join(10)
        return code

    def interrupt(self) -> int:
        self.proc.send_signal(signal.SIGINT)  # the launcher stops its children, then exits 130
        return self.wait(60)

    def kill(self) -> None:
        stop_process_groups([self.proc], term=False)  # children die with it (PR_SET_PDEATHSIG)


def agent_statuses(run_dir: Path) -> list[str]:
    return [json.loads(p.read_text()).get("status", "?") for p in sorted(run_dir.glob("agent-*.json"))]


def still_running(launcher: Launcher) -> bool:
    """The launcher runs, every agent says it steps, and the monitor has not summed up."""
    statuses = agent_statuses(launcher.run_dir)
    return (launcher.proc.poll() is None and len(statuses) == len(launcher.ids) and set(statuses) == {"running"}
            and not RunFolder.at(launcher.run_dir).monitor_summary.exists())


def a_little_later(run: Launcher) -> None:
    """Until the run has gone LATER steps further than now (or is over): for the kept screenshots."""
    with run.watch() as watch:
        wait_for(lambda: max(watch.step(i) for i in run.ids) >= 0, "a step of the run", 120, alive={"run": run.proc})
        target = max(watch.step(i) for i in run.ids) + LATER
        poll_until(lambda: min(watch.step(i) for i in run.ids) >= target or not still_running(run), 600)


def _kept(src: Path, name: str) -> None:
    if SHOTS:
        Path(SHOTS).mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, Path(SHOTS) / name)


# --------------------------------------------------------------------------- the options


def _parse(*argv: str) -> ViewerSinks:
    parser = argparse.ArgumentParser()
    add_viewer_arguments(parser)
    return sinks_from_args(parser.parse_args(list(argv)), "r1", default_dir="somewhere")


def test_serve_keeps_a_file_by_default_and_the_options_round_trip() -> None:
    s = _parse("--viewer", "serve")
    assert s.serve and s.save == str(Path("somewhere") / "r1.rrd") and s.serve_host == "127.0.0.1"
    assert s.serve_port is None and s.web_port is None and s.serve_linger == 60.0
    s = _parse("--viewer", "serve", "--no-save", "--serve-host", "0.0.0.0", "--serve-port", "7000", "--web-port",
               "7001", "--serve-linger", "inf", "--viewer", "connect", "--connect-url", "rerun+http://h:1/proxy")
    assert s.save is None and s.serve_host == "0.0.0.0" and (s.serve_port, s.web_port) == (7000, 7001)
    assert s.serve_linger == float("inf") and s.connect == "rerun+http://h:1/proxy"
    parser = argparse.ArgumentParser()
    add_viewer_arguments(parser)
    assert sinks_from_args(parser.parse_args(viewer_argv(s)), "r1") == s  # what the monitor is given


def test_viewer_option_misuse_is_listed_at_once() -> None:
    with pytest.raises(ConsensusError) as err:
        _parse("--viewer", "save", "--no-save", "--serve-port", "7000", "--connect-url", "http://x/")
    text = str(err.value)
    assert "--no-save contradicts --viewer save" in text
    assert "--serve-port given but --viewer serve is not selected" in text
    assert "--connect-url is given but --viewer connect is not selected" in text
    assert "not a Rerun gRPC URL" in text
    with pytest.raises(ConsensusError, match="both 7000"):
        _parse("--viewer", "serve", "--serve-port", "7000", "--web-port", "7000")
    with pytest.raises(SystemExit):
        _parse("--viewer", "serve", "--serve-linger", "-1")


def test_urls() -> None:
    assert parse_grpc_url(DEFAULT_CONNECT_URL) == ("127.0.0.1", 9876)
    assert parse_grpc_url("rerun://example.org/proxy") == ("example.org", 443)
    with pytest.raises(ConsensusError):
        parse_grpc_url("rerun+http://127.0.0.1:9876/")
    # the page that opens this run, not the bare welcome page; loopback for a wildcard bind
    assert (web_viewer_url("0.0.0.0", 9090, "rerun+http://127.0.0.1:9877/proxy")
            == "http://127.0.0.1:9090/?url=rerun%2Bhttp://127.0.0.1:9877/proxy")


def test_check_sinks_names_every_sink_that_cannot_work(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is Linux-only")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        dead = f"rerun+http://127.0.0.1:{free_port()}/proxy"
        sinks = ViewerSinks(save=None, spawn=True, connect=dead, serve=True, web_port=port)
        with pytest.raises(ConsensusError) as err:
            check_sinks(sinks)
        text = str(err.value)
        assert "--viewer spawn needs a display" in text
        assert f"no Rerun viewer listens at {dead} (connection refused)" in text
        assert f"--web-port {port}: cannot listen on 127.0.0.1:{port}" in text
        check_sinks(ViewerSinks(save=None, spawn=False, connect=f"rerun+http://127.0.0.1:{port}/proxy", serve=False))


# --------------------------------------------------------------------------- refused before any agent starts


def _run_fails(tmp_path: Path, *args: str, env: dict[str, str] | None = None) -> str:
    """``consensus run`` refused: exit 2, one line on the terminal, and no process of the run started."""
    r = subprocess.run(consensus("run", str(PAPER), "--runs-dir", str(tmp_path / "runs"), *args), cwd=tmp_path,
                       capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert not list(tmp_path.rglob("agent-*")) and not list(tmp_path.rglob("monitor.*")), "a process was started"
    return lines[0]


def test_connect_with_no_viewer_listening_fails_before_any_agent_starts(tmp_path: Path) -> None:
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    line = _run_fails(tmp_path, "--viewer", "connect", "--connect-url", url)
    assert url in line and "connection refused" in line


def test_spawn_without_a_display_fails_before_any_agent_starts(tmp_path: Path) -> None:
    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is Linux-only")
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    line = _run_fails(tmp_path, "--viewer", "spawn", env=env)
    assert "--viewer spawn needs a display" in line and "--viewer serve" in line


def test_a_native_viewer_that_cannot_open_a_window_fails_before_any_agent_starts(tmp_path: Path) -> None:
    """A display is set but no X server answers there: the monitor's start says what the viewer said."""
    if not sys.platform.startswith("linux"):
        pytest.skip("X displays are Linux-only here")
    if tcp_problem("127.0.0.1", 9876, timeout=1.0) is None:
        pytest.skip("a viewer already listens on 9876: --viewer spawn would reuse it")
    env = {k: v for k, v in os.environ.items() if k != "WAYLAND_DISPLAY"}
    env["DISPLAY"] = ":97"  # no X server there
    r = subprocess.run(consensus("run", str(PAPER), "--runs-dir", str(tmp_path / "runs"), "--viewer", "spawn"),
                       cwd=tmp_path, capture_output=True, text=True, timeout=180, env=env)
    assert r.returncode == 2, r.stderr
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1 and "--viewer spawn: the native viewer did not start" in errors[0], r.stderr
    assert "X server" in errors[0] and "no agent was started" in errors[0]
    assert not list(tmp_path.rglob("agent-*.log")), "an agent was started"
    summary = json.loads(next(tmp_path.rglob("monitor.json")).read_text())
    assert "the native viewer did not start" in summary["viewer_error"]
    # the launcher's words are the monitor's, read from its summary (not from its log)
    assert summary["status"] == "failed" and errors[0].startswith(f"error: {summary['error']} (no agent was started")


def test_a_serve_port_that_is_taken_fails_before_any_agent_starts(tmp_path: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        line = _run_fails(tmp_path, "--viewer", "serve", "--serve-port", str(port))
    assert f"--serve-port {port}" in line and "in use" in line.lower()


def test_the_monitor_alone_checks_its_viewer_too(tmp_path: Path) -> None:
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    summary = tmp_path / "monitor.json"
    summary.write_text("a summary of an earlier run")  # must not speak for this one
    r = subprocess.run(consensus("monitor", str(PAPER), "--viewer", "connect", "--connect-url", url,
                                 "--summary", str(summary)), cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1 and url in errors[0] and "connection refused" in errors[0], r.stderr
    failed = MonitorSummary.read(summary)  # what stopped it is in its summary, in the same words
    assert failed.status is MonitorStatus.FAILED and errors[0] == f"error: {failed.error}" and not failed.complete


# --------------------------------------------------------------------------- served runs, for real


@pytest.mark.processes
@pytest.mark.timeout(400)
def test_two_served_runs_at_once_get_their_own_ports_serve_from_the_start_and_both_complete(tmp_path: Path) -> None:
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
    runs = [Launcher(tmp_path / name, "--t-final", "3", "--viewer", "serve", "--serve-linger", "3")
            for name in ("a", "b")]
    try:
        urls = [r.url() for r in runs]
        ports = [(int(m[1]), int(m[2])) for m in (re.search(r":(\d+)/\?url=.*:(\d+)/proxy$", u) for u in urls)]
        assert len({p for pair in ports for p in pair}) == 4, f"ports shared between two runs: {urls}"
        for url in urls:  # the web viewer answers at once, before the agents exist
            with urllib.request.urlopen(url, timeout=30) as page:
                assert page.status == 200 and b"<html" in page.read(4096).lower()
        codes = [r.wait(300) for r in runs]
    finally:
        for r in runs:
            r.kill()
    assert codes == [0, 0], [r.stderr + r.stdout for r in runs]
    for r, (web, grpc) in zip(runs, ports):
        text = r.stderr
        # the URL came first, the agents after; the server outlived the run by the linger
        assert text.index("live viewer: open") < text.index(" agent processes + monitor")
        assert "serving from now until 3 s after the run" in text
        assert re.search(r"^serving run \S+ at http://127\.0\.0\.1:\d+/\?url=\S+ for 3 s", text, re.M)
        assert "viewer server stopped after 3 s" in text
        assert "recording " in r.stdout and ": complete" in r.stdout  # the .rrd, kept by default
        assert len(list(r.runs.glob("*.rrd"))) == 1
        for port in (web, grpc):
            assert tcp_problem("127.0.0.1", port, timeout=1.0) is not None, f"port {port} still served"


@pytest.mark.processes
@pytest.mark.timeout(400)
def test_an_async_run_is_served_as_a_lockstep_run_is_from_the_start_and_its_file_is_complete(tmp_path: Path) -> None:
    run = Launcher(tmp_path, "--t-final", "2", "--viewer", "serve", "--serve-linger", "2", scenario=ASYNC)
    try:
        url = run.url()
        with urllib.request.urlopen(url, timeout=30) as page:  # before the agents exist
            assert page.status == 200 and b"<html" in page.read(4096).lower()
        code = run.wait(300)
    finally:
        run.kill()
    text = run.stderr
    assert code == 0, text + run.stdout
    assert text.index("live viewer: open") < text.index(" agent processes + monitor")
    assert "viewer server stopped after 2 s" in text
    summary = MonitorSummary.read(RunFolder.at(run.run_dir).monitor_summary)
    assert summary.status is MonitorStatus.COMPLETE and summary.viewer_error is None, summary
    spec = load_scenario(ASYNC, t_final=2.0)
    assert summary.rows == {str(i): spec.n_steps_of(i) + 1 for i in spec.ids}  # each agent's own steps, once
    assert "bit-identical" in run.stdout and ": complete" in run.stdout


@pytest.mark.processes
@pytest.mark.timeout(300)
def test_a_viewer_that_goes_away_during_the_run_fails_the_run_and_the_file_stays_complete(tmp_path: Path) -> None:
    from viewer.sinks import rerun_executable

    exe = rerun_executable()
    if exe is None:
        pytest.skip("no rerun executable")
    port = free_port()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    # a gRPC proxy stands in for a viewer: it takes the recording like one, and needs no graphics
    proxy = subprocess.Popen([exe, "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    run = None
    try:
        wait_listening(port, proxy, "the gRPC proxy")
        run = Launcher(tmp_path, "--t-final", "8", "--realtime-factor", "1", "--viewer", "connect",
                       "--connect-url", url, "--viewer", "save")
        run_dir = run.run_dir
        run.wait_running()
        os.killpg(proxy.pid, signal.SIGKILL)  # the viewer goes away while the agents step
        proxy.wait()
        code = run.wait(240)
    finally:
        if proxy.poll() is None:
            os.killpg(proxy.pid, signal.SIGKILL)
            proxy.wait()
        if run is not None:
            run.kill()
    assert code == 1, run.stdout
    summary = json.loads(RunFolder.at(run_dir).monitor_summary.read_text())
    assert summary["complete"] and url in (summary["viewer_error"] or ""), summary
    assert re.search(r"^FAILED:\n(  .*\n)*  viewer: the live viewer \(" + re.escape(url), run.stdout, re.M), run.stdout


# --------------------------------------------------------------------------- a real viewer, mid-run


@pytest.mark.viewer
@pytest.mark.processes
@pytest.mark.timeout(600)
def test_the_native_viewer_shows_the_run_while_it_goes(tmp_path: Path) -> None:
    from viewer.screenshot import HeadlessViewer

    with HeadlessViewer(window_size=(1400, 900)) as viewer:
        run = Launcher(tmp_path, "--realtime-factor", "0.5", "--viewer", "connect", "--connect-url", viewer.url)
        try:
            alive = {"consensus run": run.proc}

            def step_in_viewer():  # the recording's sim_time range, once it holds a step after 0 while the run goes
                for rec in viewer.call("get_state").recordings:
                    sim = [t for t in rec.timelines if t.name == "sim_time" and t.end is not None and t.end > 0]
                    if sim and still_running(run):
                        return sim[0]
                return None
            seen = wait_for(step_in_viewer, lambda: f"a step in the viewer while the run goes; stderr:\n{run.stderr}",
                            300, period=0.5, alive=alive)
            assert seen.start == 0  # step 0 is there: the viewer got the run from its start
            shot = tmp_path / "native.png"
            # no state says a frame with the data was drawn: its frames, saved until every agent's colour shows
            wait_for(lambda: viewer.call("save_screenshot", str(shot)) or drawn(shot),
                     lambda: f"every agent drawn; pixels {agent_pixels(shot) if shot.exists() else None}", 300,
                     period=1.0, alive=alive)
            assert still_running(run), "the screenshot was taken after the run had finished"
            state = viewer.call("get_state")
            assert {v.name for v in state.views} >= {"outputs y_i and the average (grey)"}, [v.name for v in state.views]
            assert not [v.reports for v in state.views if v.reports]
            assert not_blank(shot) > 10 and min(agent_pixels(shot)) >= AGENT_PIXELS, agent_pixels(shot)
            if SHOTS:
                a_little_later(run)
                if still_running(run):
                    viewer.call("save_screenshot", str(shot))
                _kept(shot, "live-native-viewer.png")
            assert run.interrupt() == 130
        finally:
            run.kill()
    assert "interrupted: stopping every agent and the monitor" in run.stderr


@pytest.mark.viewer
@pytest.mark.processes
@pytest.mark.timeout(600)
@pytest.mark.parametrize("scenario", [PAPER, ASYNC], ids=["lockstep", "async"])
def test_the_web_viewer_in_a_browser_shows_the_served_run_while_it_goes(tmp_path: Path, scenario: Path) -> None:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.skip("no chromium executable (Debian: apt-get install -y chromium)")
    try:
        from playwright.sync_api import Error as PlaywrightError
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install playwright)")
    # async: 20 s of 16 agents at 0.25 ended (CI, loaded) before the browser's GPU process let a capture
    # through; the test interrupts the run once the page shows it, so a slower pace costs only when needed
    pace = "0.25" if scenario == PAPER else "0.1"
    run = Launcher(tmp_path, "--realtime-factor", pace, "--viewer", "serve", "--serve-linger", "0",
                   scenario=scenario)
    try:
        url = run.url()
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=exe, headless=True, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport={"width": 1400, "height": 900}, color_scheme="dark")
                page.goto(url, wait_until="commit", timeout=120_000)  # the page opens while the agents design
                shot = tmp_path / "web.png"

                capture_errors: list[str] = []

                def shown() -> bool:  # the page's pixels: the browser says nothing else of what it drew
                    try:
                        page.screenshot(path=str(shot), timeout=120_000)
                    except PlaywrightError as err:
                        # a busy or restarting GPU process refuses one capture ("Unable to capture
                        # screenshot", seen on CI): not drawn yet, the next try says
                        capture_errors.append(str(err).splitlines()[0])
                        return False
                    return drawn(shot) and still_running(run)
                wait_for(shown, lambda: f"every agent drawn in the page; pixels "
                         f"{agent_pixels(shot) if shot.exists() else None}; failed captures {capture_errors[-3:]}",
                         400, period=3, alive={"consensus run": run.proc})
                assert not_blank(shot) > 10
                if SHOTS:
                    a_little_later(run)
                    if still_running(run):
                        page.screenshot(path=str(shot), timeout=120_000)
                    _kept(shot, "live-web-viewer.png" if scenario == PAPER else "live-web-viewer-async.png")
            finally:
                browser.close()
        assert run.interrupt() == 130
    finally:
        run.kill()
