"""``consensus plot RUN.rrd ...``: the paper's figure fig:simu as a PNG."""
from __future__ import annotations

import sys


def cmd_plot(args) -> int:
    from viewer.plot import plot_figure

    result = plot_figure(args.recordings, args.output)
    print(f"wrote {result.path}")
    for warning in result.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    return result.exit_code


def register(command, common) -> None:
    """Add the subcommand: ``command(name, **kw)`` makes its subparser, ``common`` holds the shared flags."""
    p = command("plot", help="the paper's figure fig:simu from one or more recordings",
                description="Draw fig:simu, one panel per recording. A damaged recording is drawn up to the "
                            "damage with a warning on stderr; exit code 0: complete, 1: drawn from a damaged "
                            "recording, 2: nothing written.")
    p.add_argument("recordings", nargs="+", help=".rrd files, one panel each (e.g. ctr:state and ctr:output)")
    p.add_argument("-o", "--output", required=True, metavar="FIG.png", help="the PNG to write")
    p.set_defaults(func=cmd_plot)
