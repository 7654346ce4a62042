"""The viewer processes a run starts: the served web viewer, and a spawned native viewer.

``--viewer serve`` is a ``rerun --serve-web`` process that hosts one run for browsers.

A process of its own rather than a sink inside the monitor's recording:

* it binds the address asked for (``--serve-host``, loopback by default): the
  SDK's ``serve_web_viewer`` binds 0.0.0.0 whatever one asks, and tells no
  port it picked;
* it outlives the recording: the monitor finishes its ``.rrd`` (footer and
  all) when the run ends, while the server keeps what it buffered (Rerun's
  1 GiB default; static data is never dropped) for viewers that come late,
  until the linger is over or Ctrl-C;
* a port clash is its exit status and a retry on free ports, never a lost
  monitor.

No rerun import: the launcher starts the server first thing, before the
router, the monitor and the agents, so the URL it prints works at once.

``--viewer spawn`` does what ``rr.spawn`` does (reuse the viewer already on
port 9876, else start one, detached, so its window outlives the run), but
keeps the viewer's first words: a viewer that cannot open a window says why
in one line instead of a flush that times out half a minute later.
"""
from __future__ import annotations

import math
import os
import re
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path

from agent_runtime.core.errors import ViewerError
from agent_runtime.system.processes import die_with_parent, stop_process_groups
from viewer.sinks import (NATIVE_VIEWER_PORT, SERVE_GRPC_PORT, WEB_VIEWER_PORT, ViewerSinks, bind_problem, grpc_url,
                          rerun_executable, tcp_problem, url_host, web_viewer_url)

START_TIMEOUT = 30.0  # s for the server to listen on both ports (2 busy cores)
SPAWN_TIMEOUT = 30.0  # s for a spawned native viewer to listen (software rendering starts slowly)
STOP_TIMEOUT = 5.0
ATTEMPTS = 4  # picked ports can be taken between the pick and the bind (another run starting at once)
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_SOURCE = re.compile(r"\s+at \S+\.rs:\d+(?::\d+)?")  # where in rerun's sources: noise for a user
_LOOPBACK = ("127.0.0.1", "localhost", "::1")


def _free_port(host: str) -> int:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _pick(host: str, given: int | None, default: int, avoid: set[int]) -> int:
    """The port asked for; else the default when it is free; else one the OS says is free."""
    if given is not None:
        return given
    if default not in avoid and bind_problem(host, default) is None:
        return default
    while (port := _free_port(host)) in avoid:
        pass
    return port


def _listening_ports(pid: int) -> set[int] | None:
    """The TCP ports that process ``pid`` (or a child of it) listens on, from Linux's /proc; None elsewhere."""
    try:
        pids = [pid] + [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except (OSError, ValueError):
        return None
    inodes: set[str] = set()
    for p in pids:
        try:
            fds = os.listdir(f"/proc/{p}/fd")
        except OSError:
            continue
        for fd in fds:
            try:
                target = os.readlink(f"/proc/{p}/fd/{fd}")
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[len("socket:["):-1])
    ports: set[int] = set()
    for table in ("tcp", "tcp6"):
        try:
            rows = Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            f = row.split()
            if len(f) > 9 and f[3] == "0A" and f[9] in inodes:  # 0A: LISTEN
                ports.add(int(f[1].rsplit(":", 1)[1], 16))
    return ports


def _last_words(log: str) -> str:
    """The last error (or warning) line of a rerun log, without its timestamp and source path."""
    lines = [_SOURCE.sub("", ln.strip()) for ln in _ANSI.sub("", log).splitlines() if ln.strip()]
    for ln in reversed(lines):
        if "error" in ln.lower() or " warn " in ln.lower():
            return ln.split(": ", 1)[-1] if ln.startswith("20") else ln
    return lines[-1] if lines else "no output"


class WebViewerServer:
    """A running ``rerun --serve-web``: ``grpc_url`` takes the recording, ``web_url`` opens it in a browser."""

    def __init__(self, proc: subprocess.Popen, host: str, grpc_port: int, web_port: int, log_path: Path,
                 notes: list[str]) -> None:
        self._proc = proc
        self.host = host
        self.grpc_port = grpc_port
        self.web_port = web_port
        self.log_path = log_path
        self.notes = notes  # which default port was taken and replaced
        self.grpc_url = grpc_url(host, grpc_port)
        self.web_url = web_viewer_url(host, web_port, self.grpc_url)

    @classmethod
    def start(cls, sinks: ViewerSinks, log_path: str | Path, *, timeout: float = START_TIMEOUT) -> WebViewerServer:
        """Start the server for ``sinks`` (serve_host/serve_port/web_port) and wait until it listens on both ports.

        Raises :class:`ViewerError` naming the address and the server's own words.
        """
        exe = rerun_executable()
        if exe is None:
            raise ViewerError("--viewer serve: no `rerun` executable (it comes with rerun-sdk)")
        host, log_path = sinks.serve_host, Path(log_path)
        log_path.parent.mkdir(parents=True, exist_ok=True)
        picked = sinks.serve_port is None or sinks.web_port is None
        for attempt in range(ATTEMPTS):
            grpc = _pick(host, sinks.serve_port, SERVE_GRPC_PORT, {sinks.web_port} - {None})
            web = _pick(host, sinks.web_port, WEB_VIEWER_PORT, {grpc})
            cmd = [exe, "--serve-web", "--bind", host, "--port", str(grpc), "--web-viewer-port", str(web)]
            if host not in _LOOPBACK:  # the page comes from this machine's address, not from localhost
                cmd += ["--cors-allow-origin", f"http://*:{web}"]
            env = dict(os.environ, NO_COLOR="1", RUST_LOG=os.environ.get("RUST_LOG", "info"))
            with open(log_path, "ab") as logf:
                proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=logf, stderr=subprocess.STDOUT,
                                        env=env, start_new_session=True, preexec_fn=die_with_parent)
            notes = [f"{what} {default} was taken: using {port}" for what, default, port, given in
                     (("gRPC port", SERVE_GRPC_PORT, grpc, sinks.serve_port),
                      ("web port", WEB_VIEWER_PORT, web, sinks.web_port)) if given is None and port != default]
            server = cls(proc, host, grpc, web, log_path, notes)
            why = server._wait_listening(timeout)
            if why is None:
                return server
            server.stop()
            words = _last_words(log_path.read_text(errors="replace"))
            if picked and "in use" in words.lower() and attempt + 1 < ATTEMPTS:
                continue  # another process took a picked port meanwhile: pick again
            raise ViewerError(f"--viewer serve: the Rerun server did not start on {host} (gRPC port {grpc}, web port "
                              f"{web}): {why}; it said: {words} (log: {log_path})")
        raise AssertionError("unreachable")

    def _wait_listening(self, timeout: float) -> str | None:
        """None once this server listens on both ports; else why not.

        A port that answers is not enough: another run's server, started a moment
        earlier on the same free-looking port, answers too while this one exits.
        Where /proc tells, the ports must belong to this process.
        """
        target = url_host(self.host).strip("[]")
        ports = {self.grpc_port, self.web_port}
        deadline = time.monotonic() + timeout
        while True:
            if self._proc.poll() is not None:
                return f"it exited with status {self._proc.returncode}"
            owned = _listening_ports(self._proc.pid)
            if owned is not None and ports <= owned:
                return None
            if owned is None and all(tcp_problem(target, p, timeout=1.0) is None for p in ports):
                time.sleep(1.0)  # no /proc: a server that lost a port race exits at once
                if self._proc.poll() is None:
                    return None
            if time.monotonic() > deadline:
                return f"it did not listen within {timeout:g} s"
            time.sleep(0.1)

    def alive(self) -> bool:
        return self._proc.poll() is None

    def lines(self) -> list[str]:
        """What the user is told when the server is up."""
        out = [f"live viewer: open {self.web_url}",
               f"  (native viewer: rerun {self.grpc_url}"
               + (f"; {'; '.join(self.notes)}" if self.notes else "") + ")"]
        if self.host not in _LOOPBACK:
            out.append(f"  bound to {self.host}: from another machine use this machine's address instead of "
                       f"{url_host(self.host)}, in both places; anyone who reaches it can watch the run")
        return out

    def linger(self, seconds: float) -> str:
        """Keep serving for ``seconds`` (inf: until Ctrl-C); return why it ended."""
        deadline = time.monotonic() + seconds if math.isfinite(seconds) else math.inf
        try:
            while time.monotonic() < deadline:
                if not self.alive():
                    return f"the server exited (status {self._proc.returncode}; log: {self.log_path})"
                time.sleep(0.2)
        except KeyboardInterrupt:
            return "stopped (Ctrl-C)"
        return f"stopped after {seconds:g} s"

    def stop(self) -> None:
        """SIGTERM the server's process group, then SIGKILL. Idempotent."""
        stop_process_groups([self._proc], STOP_TIMEOUT)


_spawned: list[tuple[subprocess.Popen, Path]] = []  # viewers this process started (their windows are the user's)


def _failed_start(proc: subprocess.Popen, log: Path, why: str) -> ViewerError:
    words = _last_words(log.read_text(errors="replace")) if log.exists() else "(no log)"
    log.unlink(missing_ok=True)
    return ViewerError(f"--viewer spawn: the native viewer did not start: {why}: {words}")


def spawned_viewer_failure() -> ViewerError | None:
    """Why a viewer this process spawned has exited since, if one has: it may listen first and fail on its
    window after (no X server), and then what the viewer said is the reason the recording was refused."""
    for proc, log in _spawned:
        try:  # a severed connection is the viewer going down: give its exit a moment to show
            proc.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            continue
        if proc.returncode is not None:
            return _failed_start(proc, log, f"it exited (status {proc.returncode})")
    return None


def spawn_native_viewer(port: int = NATIVE_VIEWER_PORT, *, timeout: float = SPAWN_TIMEOUT) -> str:
    """The gRPC URL of a native viewer on ``port``: the one already there, or one started now.

    Raises :class:`ViewerError` with the viewer's own words when it exits or
    does not listen within ``timeout`` seconds.
    """
    url = grpc_url("127.0.0.1", port)
    if tcp_problem("127.0.0.1", port, timeout=1.0) is None:
        return url  # a viewer is there already: the run goes to it, as rr.spawn does
    exe = rerun_executable()
    if exe is None:
        raise ViewerError("--viewer spawn: no `rerun` executable (it comes with rerun-sdk)")
    with tempfile.NamedTemporaryFile(prefix="rerun-viewer-", suffix=".log", delete=False) as log:
        proc = subprocess.Popen([exe, "--port", str(port), "--expect-data-soon"], stdin=subprocess.DEVNULL,
                                stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ, NO_COLOR="1"),
                                start_new_session=True)  # detached: the window is the user's, not the run's
    _spawned.append((proc, Path(log.name)))
    deadline = time.monotonic() + timeout
    while tcp_problem("127.0.0.1", port, timeout=1.0) is not None:
        if proc.poll() is not None or time.monotonic() > deadline:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
                why = f"it did not listen on port {port} within {timeout:g} s"
            else:
                why = f"it exited at once (status {proc.returncode})"
            raise _failed_start(proc, Path(log.name), why)
        time.sleep(0.1)
    return url


__all__ = ["WebViewerServer", "spawn_native_viewer", "spawned_viewer_failure", "START_TIMEOUT", "SPAWN_TIMEOUT"]
