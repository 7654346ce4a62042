"""Where a recording goes (file, spawned viewer, running viewer, served web viewer), and whether it can.

The ``--viewer`` flags are defined here once for every entry point, following
Rerun's own ``rr.script_add_args`` (save, spawn, connect, serve).  No rerun
import: every command builds its parser with these flags, an agent process
must not pay for rerun, and the launcher checks the sinks (:func:`check_sinks`)
before any agent starts.

Ports: a native viewer listens on 9876 (Rerun's convention: ``spawn`` starts
one there or reuses the one already there, ``connect`` goes there by default).
A served run's gRPC server defaults to the next port, 9877, so that it is never
mistaken for a native viewer, and its web viewer to 9090; either moves to a
free port when taken (``viewer/server.py``).
"""
from __future__ import annotations

import argparse
import math
import os
import shutil
import socket
import sys
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote, urlsplit

from agent_runtime.contract.run_folder import DEFAULT_RUNS_DIR, RunFolder
from agent_runtime.core.errors import ConsensusError, ViewerError, raise_if

NATIVE_VIEWER_PORT = 9876  # rr.spawn / `rerun` / the default of --viewer connect
SERVE_GRPC_PORT = 9877
WEB_VIEWER_PORT = 9090
DEFAULT_CONNECT_URL = f"rerun+http://127.0.0.1:{NATIVE_VIEWER_PORT}/proxy"
DEFAULT_SERVE_HOST = "127.0.0.1"
DEFAULT_SERVE_LINGER = 60.0  # s a served run stays reachable after it ended (Ctrl-C ends it sooner)
CONNECT_CHECK_TIMEOUT = 3.0  # s for the TCP check of a viewer's address
VIEWER_MODES = ("save", "spawn", "connect", "serve")
_GRPC_SCHEMES = {"rerun": 443, "rerun+https": 443, "rerun+http": 80}


@dataclass(frozen=True)
class ViewerSinks:
    """Where the recording goes; several at once are allowed.

    ``serve`` hosts the run for browsers: a ``rerun --serve-web`` process
    (``viewer/server.py``) on ``serve_host``, with the gRPC server on
    ``serve_port`` and the web viewer on ``web_port`` (None: the defaults, or
    free ports when those are taken), kept ``serve_linger`` seconds after the
    run.  ``serve_url`` names a server that is already up (``consensus run``
    starts it and hands its URL to the monitor); the recording then streams
    there instead of starting one.
    """

    save: str | None  # .rrd path, or None
    spawn: bool  # start a native viewer (or reuse the one on 9876) and stream to it
    connect: str | None  # gRPC URL of an already running viewer, or None
    serve: bool  # host a gRPC server plus the web viewer
    serve_host: str = DEFAULT_SERVE_HOST
    serve_port: int | None = None
    web_port: int | None = None
    serve_linger: float = DEFAULT_SERVE_LINGER
    serve_url: str | None = None

    def any(self) -> bool:
        return bool(self.save or self.spawn or self.connect or self.serve)

    def live(self) -> bool:
        """A viewer watches while the run goes (not only a file)."""
        return bool(self.spawn or self.connect or self.serve)


def _port(text: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 65535:
        raise argparse.ArgumentTypeError(f"expected a TCP port 1..65535, got {text!r}")
    return int(text)


def _linger(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not v >= 0:  # NaN too
        raise argparse.ArgumentTypeError(f"expected seconds >= 0 (or inf: until Ctrl-C), got {text!r}")
    return v


def add_viewer_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--viewer`` (repeatable) and the options of each sink to a CLI."""
    g = parser.add_argument_group("viewer (Rerun)")
    g.add_argument(
        "--viewer",
        action="append",
        choices=VIEWER_MODES,
        default=None,
        help="where the recording goes; repeat for several (default: save). save = .rrd file; spawn = native "
        f"viewer (needs a display; reuses one already on port {NATIVE_VIEWER_PORT}); connect = a running viewer "
        "(--connect-url); serve = a web viewer for a browser: prints the URL that opens this run, serves from "
        "before the start until --serve-linger after the end, and saves the .rrd too unless --no-save",
    )
    g.add_argument("--out", metavar="FILE", default=None, help="the .rrd file for save (default: runs/<run-id>.rrd)")
    g.add_argument("--no-save", action="store_true", help="with --viewer serve: keep no .rrd file")
    g.add_argument(
        "--connect-url",
        metavar="URL",
        default=None,
        help=f"gRPC URL for --viewer connect (default: {DEFAULT_CONNECT_URL})",
    )
    g.add_argument("--serve-host", metavar="HOST", default=None,
                   help=f"address --viewer serve binds (default: {DEFAULT_SERVE_HOST}, this machine only; "
                        "0.0.0.0 lets other machines watch, and read, the run)")
    g.add_argument("--serve-port", metavar="PORT", type=_port, default=None,
                   help=f"gRPC port of --viewer serve (default: {SERVE_GRPC_PORT}, or a free one when taken)")
    g.add_argument("--web-port", metavar="PORT", type=_port, default=None,
                   help=f"web viewer port of --viewer serve (default: {WEB_VIEWER_PORT}, or a free one when taken)")
    g.add_argument("--serve-linger", metavar="S", type=_linger, default=None,
                   help=f"seconds --viewer serve keeps serving after the run (default: {DEFAULT_SERVE_LINGER:g}; "
                        "Ctrl-C stops sooner; inf: until Ctrl-C)")
    # consensus run starts the server itself and tells its monitor where it is
    g.add_argument("--serve-url", metavar="URL", default=None, help=argparse.SUPPRESS)


def sinks_from_args(args: argparse.Namespace, run_id: str, default_dir: str | Path = DEFAULT_RUNS_DIR) -> ViewerSinks:
    """Turn parsed ``add_viewer_arguments`` options into a :class:`ViewerSinks`; every misuse at once."""
    modes = list(getattr(args, "viewer", None) or ["save"])
    out = getattr(args, "out", None)
    url = getattr(args, "connect_url", None)
    no_save = bool(getattr(args, "no_save", False))
    serve_opts = {flag: getattr(args, dest, None) for flag, dest in
                  (("--serve-host", "serve_host"), ("--serve-port", "serve_port"), ("--web-port", "web_port"),
                   ("--serve-linger", "serve_linger"), ("--serve-url", "serve_url"))}
    serve = "serve" in modes
    save = "save" in modes or (serve and not no_save)  # a served run keeps its file unless told not to
    problems = []
    if no_save and "save" in modes:
        problems.append("--no-save contradicts --viewer save")
    elif no_save and not serve:
        problems.append("--no-save is only for --viewer serve (which saves by default)")
    if out and not save:
        problems.append("--out is given but nothing is saved (add --viewer save, or drop --no-save)")
    if url and "connect" not in modes:
        problems.append("--connect-url is given but --viewer connect is not selected")
    given = [flag for flag, v in serve_opts.items() if v is not None]
    if given and not serve:
        problems.append(f"{', '.join(given)} given but --viewer serve is not selected")
    port, web = serve_opts["--serve-port"], serve_opts["--web-port"]
    if port is not None and port == web:
        problems.append(f"--serve-port and --web-port are both {port}")
    if serve and "spawn" in modes and port == NATIVE_VIEWER_PORT:
        problems.append(f"--serve-port {port} is the port of the native viewer that --viewer spawn starts")
    for what, u in (("--connect-url", url), ("--serve-url", serve_opts["--serve-url"])):
        if u:
            try:
                parse_grpc_url(u)
            except ConsensusError as err:
                problems.append(f"{what}: {err}")
    raise_if(problems, ConsensusError, header="viewer options" if len(problems) > 1 else None)
    linger = serve_opts["--serve-linger"]
    return ViewerSinks(
        save=(out or str(RunFolder(Path(default_dir), run_id).recording)) if save else None,
        spawn="spawn" in modes,
        connect=(url or DEFAULT_CONNECT_URL) if "connect" in modes else None,
        serve=serve,
        serve_host=serve_opts["--serve-host"] or DEFAULT_SERVE_HOST,
        serve_port=port,
        web_port=web,
        serve_linger=DEFAULT_SERVE_LINGER if linger is None else linger,
        serve_url=serve_opts["--serve-url"],
    )


def viewer_argv(s: ViewerSinks) -> list[str]:
    """The flags that give another process (the monitor) these sinks: the inverse of :func:`sinks_from_args`."""
    argv: list[str] = []
    if s.save:
        argv += ["--viewer", "save", "--out", s.save]
    if s.spawn:
        argv += ["--viewer", "spawn"]
    if s.connect:
        argv += ["--viewer", "connect", "--connect-url", s.connect]
    if s.serve:
        argv += ["--viewer", "serve", "--serve-host", s.serve_host, "--serve-linger", f"{s.serve_linger!r}"]
        if s.save is None:
            argv += ["--no-save"]
        if s.serve_port is not None:
            argv += ["--serve-port", str(s.serve_port)]
        if s.web_port is not None:
            argv += ["--web-port", str(s.web_port)]
        if s.serve_url:
            argv += ["--serve-url", s.serve_url]
    return argv


# --------------------------------------------------------------------------- addresses


def parse_grpc_url(url: str) -> tuple[str, int]:
    """(host, port) of a Rerun gRPC URL such as ``rerun+http://127.0.0.1:9876/proxy``."""
    try:
        u = urlsplit(url)
        port = u.port
    except ValueError as exc:
        raise ConsensusError(f"{url!r} is not a URL ({exc})") from None
    if u.scheme not in _GRPC_SCHEMES or not u.hostname or u.path != "/proxy":
        raise ConsensusError(f"{url!r} is not a Rerun gRPC URL: expected rerun+http://HOST:PORT/proxy "
                             "(or rerun:// / rerun+https://)")
    return u.hostname, port or _GRPC_SCHEMES[u.scheme]


def url_host(host: str) -> str:
    """The host to put in a URL for a server bound to ``host``: loopback for the wildcard addresses."""
    if host in ("", "0.0.0.0"):
        return "127.0.0.1"
    if host == "::":
        return "[::1]"
    return f"[{host}]" if ":" in host else host


def grpc_url(host: str, port: int) -> str:
    return f"rerun+http://{url_host(host)}:{port}/proxy"


def web_viewer_url(host: str, web_port: int, grpc: str) -> str:
    """The page that opens the run at ``grpc`` in the web viewer (not the bare welcome page)."""
    return f"http://{url_host(host)}:{web_port}/?url={quote(grpc, safe=':/')}"


def tcp_problem(host: str, port: int, timeout: float = CONNECT_CHECK_TIMEOUT) -> str | None:
    """Why nothing answers a TCP connect to host:port, or None if something listens there."""
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return None
    except ConnectionRefusedError:
        return "connection refused"
    except TimeoutError:
        return f"no answer within {timeout:g} s"
    except OSError as exc:
        return exc.strerror or str(exc)


def bind_problem(host: str, port: int) -> str | None:
    """Why a server could not listen on host:port now, or None if it could (port 0: any port)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server does: TIME_WAIT is no clash
            s.bind((host, port))
            s.listen(1)
        return None
    except OSError as exc:
        return exc.strerror or str(exc)


def display_problem() -> str | None:
    """Why a native viewer cannot open a window here, or None."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "DISPLAY and WAYLAND_DISPLAY are unset"
    return None


def rerun_executable() -> str | None:
    """The viewer binary shipped with rerun-sdk (run directly: no Python wrapper between), else ``rerun`` on PATH."""
    try:
        from importlib.util import find_spec

        spec = find_spec("rerun_cli")
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.origin:
        exe = Path(spec.origin).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
        if exe.is_file() and os.access(exe, os.X_OK):
            return str(exe)
    return shutil.which("rerun")


# --------------------------------------------------------------------------- the check before the run


def check_sinks(s: ViewerSinks) -> None:
    """Refuse, before any agent starts, a viewer sink that cannot work; every problem at once, one line each.

    spawn: a display and the ``rerun`` executable; connect (and a given
    serve URL): something listens at the URL's host and port; serve: the
    executable, and the address and any port given explicitly are free
    (default ports that are taken are replaced by free ones when the server
    starts).  Raises :class:`ViewerError`.
    """
    problems = []
    exe = rerun_executable()
    if s.spawn:
        if (why := display_problem()) is not None:
            problems.append(f"--viewer spawn needs a display ({why}): use --viewer serve and a browser, or "
                            "--viewer save and open the .rrd later with `rerun FILE`")
        elif exe is None:
            problems.append("--viewer spawn: no `rerun` executable (it comes with rerun-sdk)")
    for what, url in (("--viewer connect", s.connect), ("--viewer serve", s.serve_url if s.serve else None)):
        if not url or (s.spawn and url == DEFAULT_CONNECT_URL):  # spawn starts that viewer itself
            continue
        host, port = parse_grpc_url(url)
        if (why := tcp_problem(host, port)) is not None:
            hint = ("start a viewer first (`rerun`), or use --viewer spawn or --viewer serve"
                    if what == "--viewer connect" else "the run's server is gone")
            problems.append(f"{what}: no Rerun viewer listens at {url} ({why}): {hint}")
    if s.serve and not s.serve_url:
        if exe is None:
            problems.append("--viewer serve: no `rerun` executable (it comes with rerun-sdk)")
        if (why := bind_problem(s.serve_host, 0)) is not None:
            problems.append(f"--serve-host {s.serve_host}: cannot listen there ({why})")
        else:
            for flag, port in (("--serve-port", s.serve_port), ("--web-port", s.web_port)):
                if port is not None and (why := bind_problem(s.serve_host, port)) is not None:
                    problems.append(f"{flag} {port}: cannot listen on {s.serve_host}:{port} ({why}); "
                                    f"leave {flag} out to get a free port")
    raise_if(problems, ViewerError, header="viewer" if len(problems) > 1 else None)
