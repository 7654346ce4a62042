"""``python -m agent_runtime.cli.fork_server [SCENARIO [CONTROLLER|- [T_FINAL|-]]]``: the launcher's fork server.

See ``launch/forks.py``.

Not a subcommand: it must configure no logging and parse nothing before it
forks; each child runs its own ``consensus`` command line (``cli.main``).
"""
from __future__ import annotations

import sys


def run_child(argv: list[str]) -> int:
    from agent_runtime.cli import main

    return main(argv)


if __name__ == "__main__":
    from agent_runtime.launch.forks import serve

    sys.exit(serve(run_child, sys.argv[1:]))
