"""The only place that opens Zenoh sessions: one config helper for every command.

Defaults keep everything on loopback with multicast scouting off: a run on
one machine never leaks onto the LAN.  The default topology is a router
(started by ``consensus run`` or ``consensus router``) with every agent and
the monitor as its clients: the router routes every message and liveliness
token, so nothing depends on discovery.  Peers (``--mode peer``) learn each
other's locators through the router's gossip and link directly (one hop
less), but since zenoh 1.9 a peer does not forward data for other peers and
under load a peer was seen to miss another's token for seconds.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"


@dataclass(frozen=True)
class ZenohOptions:
    """How one process joins the Zenoh network."""

    mode: str = "client"
    connect: tuple[str, ...] = (DEFAULT_ROUTER,)
    listen: tuple[str, ...] = (LOOPBACK_ANY_PORT,)
    config_file: str | None = None
    multicast: bool = False
    extra: tuple[tuple[str, str], ...] = field(default=())

    def to_args(self) -> list[str]:
        """The command-line flags that reproduce these options in a child process."""
        args = ["--mode", self.mode]
        for e in self.connect:
            args += ["--connect", e]
        for e in self.listen:
            args += ["--listen", e]
        if self.config_file:
            args += ["--zenoh-config", self.config_file]
        if self.multicast:
            args += ["--multicast"]
        return args


def add_zenoh_arguments(parser: argparse.ArgumentParser, *, default_mode: str = "client") -> None:
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", choices=("peer", "client", "router"), default=default_mode,
                   help=f"zenoh session mode (default: {default_mode})")
    g.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"endpoint to connect to, repeatable (default: {DEFAULT_ROUTER})")
    g.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on, repeatable (default: tcp/127.0.0.1:0 for peers, "
                        "none for clients)")
    g.add_argument("--zenoh-config", metavar="FILE",
                   help="a zenoh JSON5 config file; the flags above override it")
    g.add_argument("--multicast", action="store_true",
                   help="enable multicast scouting (off by default: loopback only)")


def options_from_args(args: argparse.Namespace) -> ZenohOptions:
    mode = args.mode
    connect = tuple(args.connect) if args.connect else ((DEFAULT_ROUTER,) if mode != "router" else ())
    if args.listen:
        listen = tuple(args.listen)
    elif mode == "peer":
        listen = (LOOPBACK_ANY_PORT,)
    elif mode == "router":
        listen = (DEFAULT_ROUTER,)
    else:
        listen = ()
    return ZenohOptions(mode=mode, connect=connect, listen=listen, config_file=args.zenoh_config,
                        multicast=args.multicast)


def make_config(opts: ZenohOptions):
    import zenoh

    conf = zenoh.Config.from_file(opts.config_file) if opts.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(opts.mode))
    conf.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
    conf.insert_json5("listen/endpoints", json.dumps(list(opts.listen)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(opts.multicast))
    for key, value in opts.extra:
        conf.insert_json5(key, value)
    return conf


def open_session(opts: ZenohOptions):
    """Open a session, turning zenoh's terse failures into a message naming the endpoints."""
    import zenoh

    try:
        return zenoh.open(make_config(opts))
    except zenoh.ZError as exc:
        raise ConnectionError(
            f"cannot open a zenoh {opts.mode} session (connect {list(opts.connect)}, "
            f"listen {list(opts.listen)}): {exc}") from None
