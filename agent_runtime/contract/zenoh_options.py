"""How one process joins the Zenoh network, as options: the same flags on every command that opens a session.

``ZenohOptions`` holds only what was asked for (None: not given); the
session's configuration is built from them in layers by
``agent_runtime.transport.zenoh_session`` (the base, the role's entries, these
flags, then ``--zenoh-cfg``).  Pure: no zenoh import, so every process's
options can be parsed, compared and turned back into a child's argv.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass, replace

DEFAULT_PORT = 7447  # zenoh's own default port: where a router of this runtime listens unless told
DEFAULT_ROUTER = f"tcp/127.0.0.1:{DEFAULT_PORT}"
LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"
MODES = ("peer", "client", "router")


@dataclass(frozen=True)
class ZenohOptions:
    """How one process joins the Zenoh network: only what was asked for; None means "not given"."""

    config_file: str | None = None
    mode: str | None = None
    connect: tuple[str, ...] | None = None
    listen: tuple[str, ...] | None = None
    multicast: bool | None = None
    settings: tuple[tuple[str, str], ...] = ()  # (key, JSON5 value), applied last

    def override(self, **changes) -> "ZenohOptions":
        """These options with some layer-3 values replaced (e.g. the launcher's router endpoint)."""
        return replace(self, **changes)

    def effective_mode(self) -> str:
        return self.mode or ("client" if self.config_file is None else "(from the config file)")

    def to_args(self) -> list[str]:
        """The command-line flags that reproduce these options in a child process."""
        args: list[str] = []
        if self.config_file:
            args += ["--zenoh-config", self.config_file]
        if self.mode:
            args += ["--mode", self.mode]
        for e in self.connect or ():
            args += ["--connect", e]
        for e in self.listen or ():
            args += ["--listen", e]
        if self.multicast is not None:
            args += ["--multicast" if self.multicast else "--no-multicast"]
        for key, value in self.settings:
            args += ["--zenoh-cfg", f"{key}={value}"]
        return args

    def describe(self) -> str:
        parts = [f"mode {self.effective_mode()}"]
        if self.connect is not None:
            parts.append(f"connect {list(self.connect)}")
        if self.listen is not None:
            parts.append(f"listen {list(self.listen)}")
        if self.config_file:
            parts.append(f"config {self.config_file}")
        return ", ".join(parts)


def _setting(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=JSON5, e.g. transport/shared_memory/enabled=false; "
                                         f"found {text!r}")
    return key.strip(), value


def add_zenoh_arguments(parser: argparse.ArgumentParser, *, default_mode: str = "client") -> None:
    """The Zenoh flags, the same on every command that opens a session."""
    g = parser.add_argument_group("zenoh (layered: --zenoh-config FILE, then these flags, then --zenoh-cfg)")
    g.add_argument("--zenoh-config", metavar="FILE",
                   help="a zenoh JSON5 config file: the base of the session's configuration "
                        f"(without it: a client of {DEFAULT_ROUTER}, multicast scouting off)")
    g.add_argument("--mode", choices=MODES, default=None,
                   help=f"zenoh session mode (default: {default_mode}, or the config file's)")
    g.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"endpoint to connect to, repeatable (default: {DEFAULT_ROUTER} for clients and peers, "
                        "or the config file's)")
    g.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on, repeatable (default: tcp/127.0.0.1:0 for peers, "
                        f"{DEFAULT_ROUTER} for a router, none for clients; or the config file's)")
    g.add_argument("--multicast", action=argparse.BooleanOptionalAction, default=None,
                   help="multicast scouting (default: off, or the config file's)")
    g.add_argument("--zenoh-cfg", action="append", type=_setting, default=None, metavar="KEY=JSON5",
                   help="set any zenoh config key, applied last, repeatable "
                        "(e.g. --zenoh-cfg 'transport/link/tx/batch_size=8192')")
    parser.set_defaults(_zenoh_default_mode=default_mode)


def options_from_args(args: argparse.Namespace) -> ZenohOptions:
    """Only what the user gave; defaults are filled in by :func:`make_config`."""
    mode = args.mode
    if mode is None and args.zenoh_config is None:
        mode = getattr(args, "_zenoh_default_mode", None)
    return ZenohOptions(config_file=args.zenoh_config, mode=mode,
                        connect=tuple(args.connect) if args.connect else None,
                        listen=tuple(args.listen) if args.listen else None,
                        multicast=args.multicast, settings=tuple(args.zenoh_cfg or ()))
