"""``consensus export RUN.rrd``: the recording as a tidy CSV / Parquet table."""
from __future__ import annotations

import sys


def cmd_export(args) -> int:
    from viewer.readback import export

    result = export(args.recording, csv=args.csv, parquet=args.parquet)
    for path in result.written:
        print(f"wrote {path}")
    if result.warning:
        print(f"warning: {result.warning}", file=sys.stderr)
    return result.exit_code


def register(command, common) -> None:
    """Add the subcommand: ``command(name, **kw)`` makes its subparser, ``common`` holds the shared flags."""
    p = command("export", help="a recording as a tidy table (t, agent, y, z, e, ...)",
                description="Write the recording's tidy table, one row per (t, agent, channel), the same columns "
                            "as simulate --csv. A truncated or damaged recording is salvaged: the rows before the "
                            "damage are written and a warning on stderr says how many and up to which t. Exit code "
                            "0: complete; 1: written from a damaged recording; 2: nothing written (bad path, not "
                            "an .rrd, nothing readable).")
    p.add_argument("recording", help="a .rrd file written by the monitor")
    p.add_argument("--csv", metavar="FILE", help="write the table as CSV")
    p.add_argument("--parquet", metavar="FILE", help="write the table as Parquet")
    p.set_defaults(func=cmd_export)
