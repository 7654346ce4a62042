"""Session-wide facts for the tests.

Whether the real Rerun viewer can render on this machine is decided once per
session, by :func:`viewer.screenshot.probe_viewer` (the same check behind
``consensus screenshot``), and only when a test marked ``viewer`` is about to
run: tests marked ``viewer`` skip with the probe's reason when it cannot.
"""
from __future__ import annotations

import pytest

# The probe's verdict: None = the viewer renders here; str = why it cannot.
# An unexpected failure of the probe is kept as ("error", message) and fails the tests.
_VIEWER = pytest.StashKey[object]()


def _viewer_verdict(config: pytest.Config) -> object:
    if _VIEWER not in config.stash:
        from agent_runtime.core.errors import ViewerError
        from viewer.screenshot import probe_viewer

        try:
            config.stash[_VIEWER] = probe_viewer()
        except ViewerError as exc:
            config.stash[_VIEWER] = ("error", str(exc))
    return config.stash[_VIEWER]


#: The files of real process runs, longest first (their wall times in the suite here: 300-450 s for the
#: first three).  xdist's ``--dist loadfile`` hands whole files to the two workers in collection order,
#: so the long ones go first and the short files fill the tail: in alphabetical order the membership
#: file ran alone on one worker for the last minutes while the other had nothing left.
SLOW_FIRST = ("test_attacks_processes.py", "test_membership_processes.py", "test_netns.py",
              "test_async_processes.py", "test_faults_processes.py", "test_live_viewer.py",
              "test_runtime_processes.py", "test_readback_salvage.py")


def pytest_configure(config: pytest.Config) -> None:
    """Each xdist worker picks listener ports from its own slice (``CONSENSUS_LISTEN_PORTS``, inherited by every
    process a test starts): two workers' runs picked the same direct port in the seconds before an agent bound it
    (CI: "Address already in use")."""
    import os

    from agent_runtime.system.processes import LISTEN_PORTS_ENV, listen_port_range

    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    if not worker.startswith("gw") or LISTEN_PORTS_ENV in os.environ:
        return
    k, count = int(worker[2:]), int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    lo, hi = listen_port_range()
    width = (hi - lo) // count
    os.environ[LISTEN_PORTS_ENV] = f"{lo + k * width}-{lo + (k + 1) * width}"


def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config, items: list[pytest.Item]) -> None:
    rank = {name: k for k, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(SLOW_FIRST)))  # stable: a file's tests as written


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    # tryfirst: skip before the test's fixtures start agent processes for nothing.
    if item.get_closest_marker("viewer") is None:
        return
    verdict = _viewer_verdict(item.config)
    if isinstance(verdict, tuple):
        pytest.fail(f"the viewer probe failed: {verdict[1]}", pytrace=False)
    if verdict is not None:
        pytest.skip(str(verdict))


@pytest.fixture
def net(tmp_path):
    """A router on a free loopback port, listening, and a Procs that kills whatever is left."""
    from tests.procs import Procs, free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs = Procs(tmp_path)
    try:
        procs.start_router(endpoint)
        yield procs, endpoint
    finally:
        procs.kill_all()
