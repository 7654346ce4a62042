"""``consensus screenshot RUN.rrd``: what the Rerun viewer shows, as a PNG (headless)."""
from __future__ import annotations

import argparse

from agent_runtime.contract.exit_codes import ExitCode


def cmd_screenshot(args) -> int:
    from viewer.screenshot import screenshot

    views = screenshot(args.recording, args.output, window_size=args.size)
    print(f"wrote {args.output} ({len(views)} views)")
    return ExitCode.OK


def _window_size(text: str) -> tuple[int, int]:
    w, sep, h = text.lower().partition("x")
    if not (sep and w.isdigit() and h.isdigit() and int(w) > 0 and int(h) > 0):
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 1400x900, got {text!r}")
    return int(w), int(h)


def register(command, common) -> None:
    """Add the subcommand: ``command(name, **kw)`` makes its subparser, ``common`` holds the shared flags."""
    p = command("screenshot", help="a PNG of a recording as the real Rerun viewer shows it (headless)",
                description="Open the recording in a headless Rerun viewer with its default layout, wait for the "
                            "data and save a screenshot (needs a Vulkan adapter; Debian's mesa-vulkan-drivers "
                            "provides a software one).")
    p.add_argument("recording", help="a .rrd file")
    p.add_argument("-o", "--output", required=True, metavar="SHOT.png", help="the PNG to write")
    p.add_argument("--size", type=_window_size, default=(1400, 900), metavar="WxH",
                   help="viewer size in logical points (default: 1400x900)")
    p.set_defaults(func=cmd_screenshot)
