"""Where a recording goes (file, spawned viewer, running viewer, served web viewer).

The ``--viewer``/``--out``/``--connect-url`` flags are defined here once for
every entry point.  No rerun import: every command builds its parser with
these flags, and an agent process must not pay for rerun.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from agent_runtime.errors import ConsensusError, raise_if

WEB_VIEWER_PORT = 9090
DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"


@dataclass(frozen=True)
class ViewerSinks:
    """Where the recording goes; several at once are allowed."""

    save: str | None  # .rrd path, or None
    spawn: bool  # start a native viewer and stream to it
    connect: str | None  # gRPC URL of an already running viewer, or None
    serve: bool  # host a gRPC server plus the web viewer

    def any(self) -> bool:
        return bool(self.save or self.spawn or self.connect or self.serve)


VIEWER_MODES = ("save", "spawn", "connect", "serve")


def add_viewer_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--viewer`` (repeatable), ``--out`` and ``--connect-url`` to a CLI."""
    g = parser.add_argument_group("viewer (Rerun)")
    g.add_argument(
        "--viewer",
        action="append",
        choices=VIEWER_MODES,
        default=None,
        help="where the recording goes; repeat for several (default: save). "
        "save = .rrd file, spawn = native viewer, connect = running viewer, "
        f"serve = gRPC server + web viewer on http://localhost:{WEB_VIEWER_PORT}",
    )
    g.add_argument("--out", metavar="FILE", default=None, help="the .rrd file for save (default: runs/<run-id>.rrd)")
    g.add_argument(
        "--connect-url",
        metavar="URL",
        default=None,
        help=f"gRPC URL for --viewer connect (default: {DEFAULT_CONNECT_URL})",
    )


def sinks_from_args(args: argparse.Namespace, run_id: str) -> ViewerSinks:
    """Turn parsed ``add_viewer_arguments`` options into a :class:`ViewerSinks`."""
    modes = list(getattr(args, "viewer", None) or ["save"])
    out = getattr(args, "out", None)
    url = getattr(args, "connect_url", None)
    problems = []
    if out and "save" not in modes:
        problems.append("--out is given but --viewer save is not selected")
    if url and "connect" not in modes:
        problems.append("--connect-url is given but --viewer connect is not selected")
    raise_if(problems, ConsensusError, header="viewer options")
    return ViewerSinks(
        save=(out or str(Path("runs") / f"{run_id}.rrd")) if "save" in modes else None,
        spawn="spawn" in modes,
        connect=(url or DEFAULT_CONNECT_URL) if "connect" in modes else None,
        serve="serve" in modes,
    )
