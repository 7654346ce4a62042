"""Identical designs computed once per run, and at most one design process per core.

Each agent designs from its own plant alone (the paper's decentralized
construction); when several agents have the same plant and the same design
options their designs are the same numbers, so a run's agents share a
directory (``RunOptions.design_cache``; the launcher gives ``<run>/designs``):

* ``<key>.design``: the design of one (plant, options), written atomically by
  the first agent that needed it; ``key`` is :func:`design_key`.
* ``<key>.lock``: held (``fcntl.flock``) while that design is computed, so an
  agent with the same key waits for it instead of computing it again.
* ``slots/slot-<i>``: ``os.cpu_count()`` slot files; a design process runs
  only while its agent holds one (:func:`design_slot`), so 64 agents do not
  start 64 design processes on two cores.

A file is used only after it is checked: its schema, the key it names, the
SHA-256 of its body, and the plant and options it was made for, compared
exactly with the agent's own.  Anything else is refused (logged) and the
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

import dataclasses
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

from agent_runtime.core.design import relabel_report
from agent_runtime.core.design_options import DesignOptions
from agent_runtime.core.errors import ConsensusError
from agent_runtime.core.plant import Plant
from agent_runtime.system.files import write_atomic  # a reader sees the old file or the whole new one

log = logging.getLogger("consensus.design_cache")

CACHE_SCHEMA = 1
#: The modules whose code decides a design's numbers or its report.
DESIGN_SOURCES = ("core/design.py", "core/control_law.py", "core/plant.py", "core/design_options.py",
                  "core/agent_designs.py", "agent/design_process.py", "agent/design_cache.py")
SLOT_DIR = "slots"
POLL_FIRST, POLL_MAX = 0.002, 0.02  # s between tries of a held lock (doubling)


class DesignRefused(ConsensusError):
    """The design process said no (its exit status 2): an answer about the plant, kept like a design.

    ``detail`` is what the design process said, naming the agent it designed for.
    """

    def __init__(self, text: str, detail: str) -> None:
        super().__init__(text)
        self.detail = detail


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


def _canonical(value: Any, where: str) -> Any:
    """A msgpack-able, exact and deterministic form of one option value (numbers as float64/complex128 bits)."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return [type(value).__name__] + [[f.name, _canonical(getattr(value, f.name), f"{where}.{f.name}")]
                                         for f in dataclasses.fields(value)]
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.dtype.kind not in "biufc":
        raise TypeError(f"design key: {where} = {value!r} ({type(value).__name__}) has no canonical form")
    arr = np.ascontiguousarray(arr, dtype=np.complex128 if arr.dtype.kind == "c" else np.float64)
    return [arr.dtype.str, list(arr.shape), arr.tobytes()]


def _plant_form(plant: Plant) -> list[Any]:
    return [_canonical(getattr(plant, name), f"plant.{name}") for name in ("A", "B", "C")]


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
    material = [CACHE_SCHEMA, code_digest(), np.__version__, _plant_form(plant), _canonical(options, "options")]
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


def _entry_bytes(key: str, plant: Plant, options: DesignOptions, origin: str, dynamics: dict[str, Any] | None,
                 report: str | None, error: str | None) -> bytes:
    body = msgpack.packb({"plant": _plant_form(plant), "options": _canonical(options, "options"),
                          "origin": origin, "dynamics": dynamics, "report": report, "error": error})
    return msgpack.packb({"v": CACHE_SCHEMA, "typ": "design-cache", "key": key, "body": body,
                          "sha256": hashlib.sha256(body).hexdigest()})


def _same_dynamics_frame(dyn: Any, plant: Plant, options: DesignOptions) -> str | None:
    """Why the stored dynamics cannot be this plant's closed loop, or None."""
    if not isinstance(dyn, dict):
        return "its dynamics are not a map"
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


def read_entry(path: Path, key: str, plant: Plant, options: DesignOptions) -> tuple[dict[str, Any] | None, str | None]:
    """The checked body of a cache file: ``(body, None)``, ``(None, None)`` if there is none, or ``(None, why)``."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None, None
    except OSError as exc:
        return None, f"unreadable ({exc})"
    try:
        outer = msgpack.unpackb(data)
    except Exception as exc:  # msgpack raises several types for truncated or garbled data
        return None, f"not a cache file ({type(exc).__name__})"
    if not isinstance(outer, dict) or outer.get("typ") != "design-cache" or outer.get("v") != CACHE_SCHEMA:
        return None, f"not a design cache file of schema {CACHE_SCHEMA}"
    if outer.get("key") != key:
        return None, f"it names key {str(outer.get('key'))[:16]}..., expected {key[:16]}..."
    body_bytes = outer.get("body")
    if not isinstance(body_bytes, bytes) or hashlib.sha256(body_bytes).hexdigest() != outer.get("sha256"):
        return None, "its body does not match its SHA-256 (corrupted)"
    try:
        body = msgpack.unpackb(body_bytes)
    except Exception as exc:
        return None, f"its body is not readable ({type(exc).__name__})"
    if not isinstance(body, dict):
        return None, "its body is not a map"
    if body.get("plant") != _plant_form(plant):
        return None, "it was made for another plant"
    if body.get("options") != _canonical(options, "options"):
        return None, "it was made for other design options"
    if not isinstance(body.get("origin"), str):
        return None, "it names no origin"
    if body.get("error") is not None:
        return (body, None) if isinstance(body["error"], str) else (None, "its error is not a text")
    why = _same_dynamics_frame(body.get("dynamics"), plant, options)
    if why is None and not isinstance(body.get("report"), str):
        why = "it has no report"
    return (None, why) if why else (body, None)


def _for_agent(key: str, body: dict[str, Any], agent_id: int, label: str, controller: str) -> CachedDesign | str:
    """The stored design given to this agent (its id and its name), or why it cannot be; a stored refusal raises."""
    origin = body["origin"]
    if body.get("error") is not None:
        raise DesignRefused(f"{label}: design failed: the same plant and design options as {origin}, whose design "
                            f"failed:\n{body['error']}", body["error"])
    report = relabel_report(body["report"], controller, origin, label)
    if report is None:
        return f"its report does not start with the header of {origin}"
    return CachedDesign(key=key, dynamics={**body["dynamics"], "agent_id": agent_id}, report=report, origin=origin,
                        computed=False)


def cached_design(directory: str | os.PathLike, agent_id: int, plant: Plant, options: DesignOptions,
                  compute: Callable[[], tuple[dict[str, Any], str]], *, timeout: float,
                  slots: int | None = None) -> CachedDesign:
    """This agent's design: from ``directory`` if an agent with the same plant and options made it, else computed.

    ``compute()`` returns ``(LocalDynamics.to_dict(), report)`` for this agent
    (it runs the design process) and is called at most once, holding the
    key's lock and a design slot.  A ``DesignRefused`` it raises is stored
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

    def use(body: dict[str, Any]) -> CachedDesign | None:
        got = _for_agent(key, body, agent_id, label, options.controller)
        if isinstance(got, str):
            log.warning("%s: refused the cached design %s: %s; computing it again", label, path, got)
            return None
        return got

    body, _ = read_entry(path, key, plant, options)  # without the lock: a file is replaced whole, never rewritten
    if body is not None and (got := use(body)) is not None:
        return got
    deadline = time.monotonic() + timeout
    with _exclusive(folder / f"{key}.lock", deadline,
                    f"{label}: waited {timeout:g} s for another agent's design of the same plant"):
        body, why = read_entry(path, key, plant, options)
        if body is not None and (got := use(body)) is not None:
            return got
        if why is not None:
            log.warning("%s: refused the cached design %s: %s; computing it again", label, path, why)
        with design_slot(folder, slots, timeout=max(0.0, deadline - time.monotonic()), who=label):
            try:
                dynamics, report = compute()
            except DesignRefused as err:
                write_atomic(path, _entry_bytes(key, plant, options, label, None, None, err.detail))
                raise
        stored = {k: v for k, v in dynamics.items() if k != "agent_id"}
        write_atomic(path, _entry_bytes(key, plant, options, label, stored, report, None))
    return CachedDesign(key=key, dynamics=dict(dynamics), report=report, origin=label, computed=True)
