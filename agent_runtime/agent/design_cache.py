"""Identical designs computed once per run, and at most one design process per core.

Each agent designs from its own plant alone (the paper's decentralized
construction); when several agents have the same plant and the same design
options their designs are the same numbers, so a run's agents share a
directory (``RunOptions.design_cache``; the launcher gives ``<run>/designs``):

* ``<key>.design``: the design of one (plant, options), written atomically by
  the first agent that needed it; ``key`` is :func:`design_key`; its format
  is ``contract/design_file.py`` (the closed loop and the report's body,
  which names no agent: each agent titles it with its own name).
* ``<key>.lock``: held (``fcntl.flock``) while that design is computed, so an
  agent with the same key waits for it instead of computing it again.
* ``slots/slot-<i>``: ``os.cpu_count()`` slot files; a design process runs
  only while its agent holds one (:func:`design_slot`), so 64 agents do not
  start 64 design processes on two cores.

A hit is decided by the key alone, and a file is used only after it is
checked: its schema, the SHA-256 of its body, the key it names, and the
plant and options it was made for, compared exactly with the agent's own;
never by the text of its report.  Anything else is refused (logged) and the
design is computed again.  Locks are released by the kernel when a process
dies, so a crashed agent never blocks the others.

The key covers the plant (A, B, C as float64 bits), every ``DesignOptions``
field, the source of the modules that compute a design (stricter than the
package's version, which does not change while one edits the code) and
numpy's version; not the versions of scipy, python-control or cvxpy (asking
importlib.metadata costs about 0.2 s of CPU per process, more than a design):
a directory is meant for one run, which the launcher's ``<run>/designs`` is.
"""
from __future__ import annotations

import errno
import fcntl
import hashlib
import logging
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from agent_runtime.contract.design_file import CACHE_SCHEMA, DesignFile, DesignFileError, canonical, plant_form
from agent_runtime.core.design import titled_report
from agent_runtime.core.design_options import DesignOptions
from agent_runtime.core.errors import ConsensusError
from agent_runtime.core.plant import Plant

log = logging.getLogger("consensus.design_cache")

#: The modules whose code decides a design's numbers, its report or its key.
DESIGN_SOURCES = ("core/design.py", "core/control_law.py", "core/plant.py", "core/design_options.py",
                  "core/agent_designs.py", "agent/design_process.py", "agent/design_cache.py",
                  "contract/design_file.py")
SLOT_DIR = "slots"
POLL_FIRST, POLL_MAX = 0.002, 0.02  # s between tries of a held lock (doubling)


class DesignRefused(ConsensusError):
    """The design process said no (its exit status 2): an answer about the plant, kept like a design.

    ``detail`` is what the design process said, naming the agent it designed for.
    """

    def __init__(self, text: str, detail: str) -> None:
        super().__init__(text)
        self.detail = detail

    @classmethod
    def said(cls, who: str, detail: str) -> "DesignRefused":
        """The refusal of ``who``'s own design (``agent 3``), in the words its design process said."""
        return cls(f"{who}: design failed:\n{detail}", detail)


@dataclass(frozen=True)
class CachedDesign:
    """An agent's design as the cache gives it back.

    ``dynamics`` (``LocalDynamics.to_dict()`` with this agent's id) and
    ``report`` (with this agent's name); ``origin``: the agent whose design
    process computed it; ``computed``: whether that was this call.
    """

    key: str
    dynamics: dict[str, Any]
    report: str
    origin: str
    computed: bool


# ---------------------------------------------------------------------------------------------- the key


_code_digest: str | None = None


def code_digest() -> str:
    """SHA-256 of the source of the modules that compute a design (read once per process)."""
    global _code_digest
    if _code_digest is None:
        h = hashlib.sha256()
        here = Path(__file__).resolve().parent.parent  # the agent_runtime package
        for name in DESIGN_SOURCES:
            h.update(name.encode() + b"\0" + (here / name).read_bytes() + b"\0")
        _code_digest = h.hexdigest()
    return _code_digest


def design_key(plant: Plant, options: DesignOptions) -> str:
    """The cache key of (plant, options): SHA-256 of their exact bits, the design code and numpy's version.

    The plant's name is not part of it: two agents with the same matrices share a key.
    """
    material = [CACHE_SCHEMA, code_digest(), np.__version__, plant_form(plant), canonical(options, "options")]
    return hashlib.sha256(msgpack.packb(material)).hexdigest()


# ---------------------------------------------------------------------------------------------- locks


def _try_lock(fd: int) -> bool:
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except OSError as exc:
        if exc.errno in (errno.EAGAIN, errno.EACCES):
            return False
        raise


def _open_lock_file(path: Path) -> int:
    return os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)


def _pause(delay: float, deadline: float) -> float:
    time.sleep(max(0.0, min(delay, deadline - time.monotonic())))
    return min(2 * delay, POLL_MAX)


@contextmanager
def _exclusive(path: Path, deadline: float, waiting_for: str) -> Iterator[None]:
    """Hold ``flock(path)``; polled (a few ms) so that the wait has a deadline."""
    fd = _open_lock_file(path)
    try:
        delay = POLL_FIRST
        while not _try_lock(fd):
            if time.monotonic() >= deadline:
                raise ConsensusError(f"{waiting_for}: still held after the timeout ({path})")
            delay = _pause(delay, deadline)
        yield
    finally:
        os.close(fd)  # closing the descriptor releases the lock


def slot_count() -> int:
    """How many design processes may run at once: one per core this process may use (<= ``os.cpu_count()``)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no affinity on this platform
        return max(1, os.cpu_count() or 1)


@contextmanager
def design_slot(directory: str | os.PathLike, slots: int | None = None, *, timeout: float,
                who: str = "a design") -> Iterator[int]:
    """Hold one of ``slots`` (default :func:`slot_count`) slot files of ``directory``: a counting semaphore.

    Yields the slot's index.  Every process that uses the same directory and
    the same count is admitted at most ``slots`` at a time; a slot is free
    again when its holder leaves the block or dies.
    """
    k = slots if slots is not None else slot_count()
    if k < 1:
        raise ValueError(f"design slots: expected at least 1, found {k}")
    folder = Path(directory) / SLOT_DIR
    folder.mkdir(parents=True, exist_ok=True)
    fds = [_open_lock_file(folder / f"slot-{i}") for i in range(k)]
    held: int | None = None
    try:
        deadline = time.monotonic() + timeout
        delay = POLL_FIRST
        start = os.getpid() % k  # spread the first tries over the slots
        while held is None:
            for off in range(k):
                i = (start + off) % k
                if _try_lock(fds[i]):
                    held = i
                    break
            else:
                if time.monotonic() >= deadline:
                    raise ConsensusError(f"{who}: no design slot became free within {timeout:g} s (at most {k} "
                                         f"design processes at once, in {folder})")
                delay = _pause(delay, deadline)
        yield held
    finally:
        for fd in fds:
            os.close(fd)


# ---------------------------------------------------------------------------------------------- entries


def _same_dynamics_frame(dyn: dict[str, Any], plant: Plant, options: DesignOptions) -> str | None:
    """Why the stored dynamics cannot be this plant's closed loop, or None."""
    try:
        C = np.asarray(dyn["C"], dtype=float)
        if (dyn["n"], dyn["m"], dyn["controller"]) != (plant.n, plant.m, options.controller):
            return (f"its dynamics have n, m, controller = {dyn['n']}, {dyn['m']}, {dyn['controller']!r}, expected "
                    f"{plant.n}, {plant.m}, {options.controller!r}")
        if C.shape != plant.C.shape or not np.array_equal(C, plant.C):
            return "its dynamics have another output matrix C"
    except (KeyError, TypeError, ValueError) as exc:
        return f"its dynamics are malformed ({exc!r})"
    return None


def read_entry(path: Path, key: str, plant: Plant, options: DesignOptions) -> tuple[DesignFile | None, str | None]:
    """The checked cache file: ``(file, None)``, ``(None, None)`` if there is none, or ``(None, why)``.

    It is this (plant, options)'s design when it names this key and was made for exactly this
    plant and these options; its report's text decides nothing.
    """
    try:
        entry = DesignFile.read(path)
    except DesignFileError as err:
        return None, str(err)
    if entry is None:
        return None, None
    if entry.key != key:
        return None, f"it names key {entry.key[:16]}..., expected {key[:16]}..."
    if entry.plant != plant_form(plant):
        return None, "it was made for another plant"
    if entry.options != canonical(options, "options"):
        return None, "it was made for other design options"
    if entry.error is None and (why := _same_dynamics_frame(entry.dynamics, plant, options)) is not None:
        return None, why
    return entry, None


def _for_agent(key: str, entry: DesignFile, agent_id: int, label: str, controller: str) -> CachedDesign:
    """The stored design given to this agent (its id, its name on the report); a stored refusal raises."""
    if entry.error is not None:
        if entry.origin == label:  # made for this agent (the designs ahead)
            raise DesignRefused.said(label, entry.error)
        raise DesignRefused(f"{label}: design failed: the same plant and design options as {entry.origin}, whose "
                            f"design failed:\n{entry.error}", entry.error)
    return CachedDesign(key=key, dynamics={**entry.dynamics, "agent_id": agent_id},
                        report=titled_report(label, controller, entry.report_body), origin=entry.origin,
                        computed=False)


def cached_design(directory: str | os.PathLike, agent_id: int, plant: Plant, options: DesignOptions,
                  compute: Callable[[], tuple[dict[str, Any], str]], *, timeout: float,
                  slots: int | None = None) -> CachedDesign:
    """This agent's design: from ``directory`` if an agent with the same plant and options made it, else computed.

    ``compute()`` returns ``(LocalDynamics.to_dict(), report body)`` for this
    agent (it runs the design process; ``design.report_body``) and is called at
    most once, holding the key's lock and a design slot.  A ``DesignRefused`` it raises is stored
    too (agents with the same key get the same answer) and re-raised.
    ``timeout`` bounds each wait (for the key's lock, for a slot).
    """
    label = plant.label

    def computed() -> tuple[dict[str, Any], str]:
        try:
            return compute()
        except OSError as exc:  # not the cache's fault: say so
            raise ConsensusError(f"{label}: the design process could not run: {exc}") from None

    try:
        return _cached_design(Path(directory), agent_id, label, plant, options, computed, timeout, slots)
    except OSError as exc:
        raise ConsensusError(f"{label}: the design cache {directory} is not usable: {exc}") from None


def _cached_design(folder: Path, agent_id: int, label: str, plant: Plant, options: DesignOptions,
                   compute: Callable[[], tuple[dict[str, Any], str]], timeout: float,
                   slots: int | None) -> CachedDesign:
    folder.mkdir(parents=True, exist_ok=True)
    key = design_key(plant, options)
    path = folder / f"{key}.design"
    entry, _ = read_entry(path, key, plant, options)  # without the lock: a file is replaced whole, never rewritten
    if entry is not None:
        return _for_agent(key, entry, agent_id, label, options.controller)
    deadline = time.monotonic() + timeout
    with _exclusive(folder / f"{key}.lock", deadline,
                    f"{label}: waited {timeout:g} s for another agent's design of the same plant"):
        entry, why = read_entry(path, key, plant, options)
        if entry is not None:
            return _for_agent(key, entry, agent_id, label, options.controller)
        if why is not None:
            log.warning("%s: refused the cached design %s: %s; computing it again", label, path, why)
        with design_slot(folder, slots, timeout=max(0.0, deadline - time.monotonic()), who=label):
            try:
                dynamics, body = compute()
            except DesignRefused as err:
                DesignFile.made(key, plant, options, label, error=err.detail).write(path)
                raise
        stored = {k: v for k, v in dynamics.items() if k != "agent_id"}
        DesignFile.made(key, plant, options, label, dynamics=stored, report_body=body).write(path)
    return CachedDesign(key=key, dynamics=dict(dynamics), report=titled_report(label, options.controller, body),
                        origin=label, computed=True)
