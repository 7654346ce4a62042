"""``consensus router``: a Zenoh router for agents on several machines (one per site with ``--site``)."""
from __future__ import annotations

import sys
from pathlib import Path

from agent_runtime.cli.common import warn_insecure
from agent_runtime.contract.exit_codes import ExitCode
from agent_runtime.contract.run_options import add_run_arguments
from agent_runtime.contract.zenoh_options import add_zenoh_arguments, options_from_args
from agent_runtime.core.errors import ConsensusError

#: s between looks at the links to the other sites' routers while some are missing
LINK_POLL = 0.02


def await_other_routers(session, others: int, linked_file: str | None) -> None:
    """Block until this router is linked to ``others`` other routers; then say so (and write ``linked_file``).

    Each site's router dials the earlier sites' routers, and one that was not listening yet again after a
    retry period (zenoh's default about 2 s; ``layout.DIAL_RETRY`` 50 ms, doubling). Until then the traffic
    between two sites goes round through a third, and when the direct link comes up the routes change under
    it: stage values in flight arrived twice or never (2026-12-24, three sites on loopback, 14 of 38 runs).
    So agents start on a router network that is complete.  (A router keeps zenoh's scouting delay: its open
    returns 0.5 s after its links came up, so the routes between them have settled too.)
    """
    import time

    shown = -1
    while (n := len(list(session.info.routers_zid()))) < others:
        if n != shown:
            print(f"linked to {n} of the {others} other sites' routers; waiting for the rest", file=sys.stderr,
                  flush=True)
            shown = n
        time.sleep(LINK_POLL)
    print(f"linked to the routers of every other site ({others})", file=sys.stderr, flush=True)
    if linked_file:
        Path(linked_file).write_text(f"{others}\n")


def cmd_router(args) -> int:
    import time

    from agent_runtime.transport.zenoh_session import open_session, router_capacity

    opts = options_from_args(args)
    role_entries = ()
    others = 0  # the other sites' routers this one links to
    if args.secure:
        from agent_runtime.transport.security import load_bundle

        bundle = load_bundle(Path(args.secure), roles=())  # the layout first: which router this one is
        lay = bundle.layout
        if args.site is None and not lay.single:
            raise ConsensusError(f"the bundle {bundle.directory} has one router per site: say which with --site "
                                 f"({', '.join(s.name for s in lay.sites)})")
        role = lay.router(lay.site_named(args.site) if args.site else lay.sites[0])
        others = len(lay.sites) - 1
        bundle = load_bundle(bundle.directory, roles=[role])  # its own files: every other process checks its own
        role_entries = bundle.config_entries(role, listen=list(opts.listen or ()), connect=list(opts.connect or ()))
        role_entries = (*router_capacity(len(bundle.roles)), *role_entries)  # every role of the bundle may dial it
    else:
        if args.site:
            raise ConsensusError("--site names a router of a secure bundle: it needs --secure DIR")
        warn_insecure(args, "router")
    session = open_session(opts.override(listen=None, connect=None) if args.secure else opts, role_entries)
    print(f"zenoh router ({opts.describe()}) running; Ctrl-C to stop", file=sys.stderr, flush=True)
    try:
        if others:
            await_other_routers(session, others, args.linked_file)
        elif args.linked_file:
            Path(args.linked_file).write_text("0\n")  # one router: nothing to link to
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    return ExitCode.OK


def register(command, common) -> None:
    """Add the subcommand: ``command(name, **kw)`` makes its subparser, ``common`` holds the shared flags."""
    p = command("router", help="a Zenoh router (agents on other machines connect to it)",
                description="A Zenoh router for a run across machines. With --secure DIR it takes its certificate, "
                            "endpoints and access-control policy from a bundle of `consensus secure init`; with one "
                            "router per site, --site NAME says which (it links to the other sites' routers).")
    add_run_arguments(p, ["secure"])
    p.add_argument("--site", metavar="NAME", help="with a bundle of several sites: run this site's router")
    p.add_argument("--linked-file", metavar="PATH",
                   help="write this file once the router is linked to every other site's router (the launcher "
                        "starts the agents after it; the log says so either way)")
    add_zenoh_arguments(p, default_mode="router")
    p.set_defaults(func=cmd_router)
