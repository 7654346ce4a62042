"""``consensus router``: a Zenoh router for agents on several machines."""
from __future__ import annotations

import sys
from pathlib import Path

from agent_runtime.cli.common import warn_insecure
from agent_runtime.contract.exit_codes import ExitCode
from agent_runtime.contract.run_options import add_run_arguments
from agent_runtime.contract.zenoh_options import add_zenoh_arguments, options_from_args


def cmd_router(args) -> int:
    import time

    from agent_runtime.transport.zenoh_session import open_session

    opts = options_from_args(args)
    role_entries = ()
    if args.secure:
        from agent_runtime.transport.security import ROUTER, load_bundle

        role_entries = load_bundle(Path(args.secure)).config_entries(ROUTER, listen=list(opts.listen or ()))
    else:
        warn_insecure(args, "router")
    session = open_session(opts, role_entries)
    print(f"zenoh router ({opts.describe()}) running; Ctrl-C to stop", file=sys.stderr, flush=True)
    try:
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
                description="A Zenoh router for a run across machines. With --secure DIR it takes the router "
                            "certificate and the access-control policy from a bundle of `consensus secure init`.")
    add_run_arguments(p, ["secure"])
    add_zenoh_arguments(p, default_mode="router")
    p.set_defaults(func=cmd_router)
