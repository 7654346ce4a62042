"""``consensus secure init SCENARIO DIR``: certificates and configs for a secure run across machines."""
from __future__ import annotations

import argparse
from pathlib import Path

from agent_runtime.cli.common import check_writable, default_run_id, run_id_arg, run_id_of, scenario_arg
from agent_runtime.contract.exit_codes import ExitCode
from agent_runtime.system.outputs import Output


def _site(text: str):
    from agent_runtime.transport.layout import parse_site

    try:
        return parse_site(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def cmd_secure_init(args) -> int:
    from agent_runtime.core.errors import ConsensusError
    from agent_runtime.transport.security import SecurityError, check_hosts, secure_init

    run_id = run_id_of(args, default_run_id(args))
    check_writable([Output(args.directory, "bundle directory", folder=True)], args.scenario)
    try:  # first, before the scenario is designed: one line naming every bad host
        hosts = check_hosts(args.host or ("127.0.0.1", "localhost"))
    except SecurityError as exc:
        raise ConsensusError(f"--host: {exc}") from None
    bundle = secure_init(args.scenario, Path(args.directory), run_id=run_id, hosts=hosts, sites=tuple(args.site or ()),
                         monitor_site=args.monitor_site, direct_port=args.direct_port)
    lay = bundle.layout
    print(f"wrote a secure bundle for run {run_id!r} to {bundle.directory}: a CA, one certificate and one zenoh "
          f"config per process ({', '.join(bundle.roles)}), a direct-session config per agent; key files are "
          "readable by you only.")
    for s in lay.sites:
        where = f" (site {s.name}: agents {_ranges(s.agents)}" + (", the monitor" if s.name == lay.monitor_site
                                                                   else "") + ")"
        flag = "" if lay.single else f" --site {s.name}"
        print(f"  router{where if not lay.single else ''}: consensus router --secure {bundle.directory}{flag}"
              f"   (listens on {', '.join(lay.endpoints(s))})")
    print(f"  agents: consensus agent {args.scenario} --id I --run-id {run_id} --secure DIR [--links direct]")
    print(f"  monitor: consensus monitor {args.scenario} --run-id {run_id} --secure DIR --out FILE.rrd")
    return ExitCode.OK


def _ranges(ids) -> str:
    out, run = [], []
    for i in sorted(ids):
        if run and i == run[-1] + 1:
            run.append(i)
            continue
        if run:
            out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
        run = [i]
    if run:
        out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
    return ",".join(out)


def register(command, common) -> None:
    """Add the subcommand: ``command(name, **kw)`` makes its subparser, ``common`` holds the shared flags."""
    from agent_runtime.transport.layout import DEFAULT_DIRECT_PORT

    p = command("secure", help="certificates and configs for a secure run across machines")
    secure = p.add_subparsers(dest="secure_command", required=True, metavar="ACTION")
    p = secure.add_parser("init", parents=[common], help="write a CA, one certificate and one config per process",
                          description="Write a secure bundle for SCENARIO: a certificate authority, one certificate "
                                      "per process (each router, the monitor, the launcher, each agent; the identity "
                                      "in the common name), and one zenoh config per process with mutual TLS and "
                                      "that process's own default-deny access-control policy (each agent also gets "
                                      "one for its direct session). Copy the bundle to every machine.")
    scenario_arg(p)
    p.add_argument("directory", help="an empty or new directory for the bundle")
    run_id_arg(p, "default: the scenario file's stem; the policy names it")
    p.add_argument("--host", action="append", default=None, metavar="HOST",
                   help="one router: a name or address it is reached at, repeatable (default: 127.0.0.1 and "
                        "localhost): an IP address clients can connect to or a DNS name (an internationalised one "
                        "is IDNA-encoded); the first is the endpoint clients connect to")
    p.add_argument("--site", action="append", type=_site, default=None, metavar="NAME=HOST[,HOST...][:PORT]:IDS",
                   help="one router per site, repeatable: the site's name, the host names or addresses its router "
                        "(and its agents' direct listeners) are reached at, the router's port (default 7447), and "
                        "its agents as ids and ranges, e.g. --site west=10.0.1.1:1-8 --site east=10.0.2.1:9-16; "
                        "every agent on exactly one site; replaces --host")
    p.add_argument("--monitor-site", metavar="NAME", help="the site of the monitor and the launcher "
                                                          "(default: the first --site)")
    p.add_argument("--direct-port", type=int, default=DEFAULT_DIRECT_PORT, metavar="PORT",
                   help="agents' direct sessions (--links direct) listen on PORT + k on their site's first host, "
                        "for the k-th agent in id order (default %(default)s)")
    p.set_defaults(func=cmd_secure_init)
