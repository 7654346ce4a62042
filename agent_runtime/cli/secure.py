"""``consensus secure init SCENARIO DIR``: certificates and configs for a secure run across machines."""
from __future__ import annotations

from pathlib import Path

from agent_runtime.cli.common import check_writable, default_run_id, run_id_arg, run_id_of, scenario_arg
from agent_runtime.contract.exit_codes import ExitCode
from agent_runtime.contract.zenoh_options import DEFAULT_PORT
from agent_runtime.system.outputs import Output


def cmd_secure_init(args) -> int:
    from agent_runtime.core.errors import ConsensusError
    from agent_runtime.transport.security import SecurityError, check_hosts, secure_init

    run_id = run_id_of(args, default_run_id(args))
    check_writable([Output(args.directory, "bundle directory", folder=True)], args.scenario)
    try:  # first, before the scenario is designed: one line naming every bad host
        hosts = check_hosts(args.host or ("127.0.0.1", "localhost"))
    except SecurityError as exc:
        raise ConsensusError(f"--host: {exc}") from None
    bundle = secure_init(args.scenario, Path(args.directory), run_id=run_id, hosts=hosts)
    print(f"wrote a secure bundle for run {run_id!r} to {bundle.directory}: a CA, one certificate and one zenoh "
          f"config per process ({', '.join(bundle.roles)}); key files are readable by you only.")
    print(f"  router endpoint: {', '.join(bundle.router_endpoints)}; certificate names: {', '.join(hosts)}")
    print(f"  use it with: consensus router --secure {bundle.directory} --listen tls/0.0.0.0:{DEFAULT_PORT}")
    print(f"               consensus agent {args.scenario} --id I --run-id {run_id} --secure DIR "
          f"--connect tls/<router host>:{DEFAULT_PORT}")
    return ExitCode.OK


def register(command, common) -> None:
    """Add the subcommand: ``command(name, **kw)`` makes its subparser, ``common`` holds the shared flags."""
    p = command("secure", help="certificates and configs for a secure run across machines")
    secure = p.add_subparsers(dest="secure_command", required=True, metavar="ACTION")
    p = secure.add_parser("init", parents=[common], help="write a CA, one certificate and one config per process",
                          description="Write a secure bundle for SCENARIO: a certificate authority, one certificate "
                                      "per process (router, monitor, launcher, each agent; the identity in the common "
                                      "name), and one zenoh config per process with mutual TLS and the run's "
                                      "default-deny access-control policy. Copy the bundle to every machine.")
    scenario_arg(p)
    p.add_argument("directory", help="an empty or new directory for the bundle")
    run_id_arg(p, "default: the scenario file's stem; the policy names it")
    p.add_argument("--host", action="append", default=None, metavar="HOST",
                   help="a name or address the router is reached at, repeatable (default: 127.0.0.1 and "
                        "localhost): an IP address clients can connect to or a DNS name (an internationalised one "
                        "is IDNA-encoded); the first is the endpoint clients connect to")
    p.set_defaults(func=cmd_secure_init)
