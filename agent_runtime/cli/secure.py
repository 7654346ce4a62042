"""``consensus secure init SCENARIO DIR``: certificates and configs for a secure run across machines."""
from __future__ import annotations

from pathlib import Path

from agent_runtime.cli.common import default_run_id, run_id_arg, run_id_of
from agent_runtime.contract.exit_codes import ExitCode
from agent_runtime.contract.zenoh_options import DEFAULT_PORT


def cmd_secure_init(args) -> int:
    from agent_runtime.transport.security import secure_init

    run_id = run_id_of(args, default_run_id(args))
    bundle = secure_init(args.scenario, Path(args.directory), run_id=run_id, hosts=tuple(args.host or ("127.0.0.1", "localhost")))
    print(f"wrote a secure bundle for run {run_id!r} to {bundle.directory}: a CA, one certificate and one zenoh "
          f"config per process ({', '.join(bundle.roles)}); key files are readable by you only.")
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
    p.add_argument("scenario", help="a scenario TOML file")
    p.add_argument("directory", help="an empty or new directory for the bundle")
    run_id_arg(p, "default: the scenario file's stem; the policy names it")
    p.add_argument("--host", action="append", default=None, metavar="HOST",
                   help="a name or address the router is reached at, repeatable (default: 127.0.0.1 and localhost)")
    p.set_defaults(func=cmd_secure_init)
