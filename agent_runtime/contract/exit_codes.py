"""Exit codes: what every process of a run says with its status, stated once.

The launcher (its verdict), the CLI (``cli/__init__.py`` maps exceptions to
them), the agent, the monitor and the design process return these; the
launcher, the agent (of its design process) and the tests read them back.
"""
from __future__ import annotations

import enum


class ExitCode(enum.IntEnum):
    OK = 0  # done: every check passed
    FAILED = 1  # the run's verdict failed (the summary says why), the monitor's recording is incomplete, or an
    # export or plot was drawn from a damaged recording
    INVALID = 2  # refused input: a scenario, an option, a path; nothing was started
    FAULT = 3  # an agent had to stop (the message names the neighbour and the cause)
    TRANSPORT = 4  # no Zenoh session could be opened, or it broke
    INTERRUPTED = 130  # SIGINT / SIGTERM
