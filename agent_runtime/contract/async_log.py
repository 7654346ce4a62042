"""An asynchronous agent's step log: what it computed and which neighbour values it used, for the replay.

Agent i writes ``RunFolder.async_log(i)`` as it goes, one entry per event, each with one
``os.write`` before the message it produced is published: so even an agent killed with SIGKILL
leaves every entry whose message anyone can have used (a torn last entry is dropped on reading).
Binary, little-endian::

    header:  magic "CZAL" | version u8 | agent u32 | incarnation u64 | size u16 | m u8
    entry:   kind u8 (0 initial state, 1 step, 2 settle) | n u16 | n x (sender u32 | incarnation u64 | seq u64)
             | then the state after it (size x f64) for kinds 0 and 1, or z after it (m x f64) for a settle

The launcher reads every agent's log (``read_async_log``), rebuilds each agent's ``AsyncRecord``
and replays the whole network from the records alone (``core/async_replay.py``): the states the
replay computes must equal the logged ones bit for bit.
"""
from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agent_runtime.core.async_flows import AsyncRecord, Used
from agent_runtime.core.errors import ConsensusError

MAGIC = b"CZAL"
VERSION = 1
INITIAL, STEP, SETTLE = 0, 1, 2
_HEADER = struct.Struct("<4sBIQHB")
_ENTRY = struct.Struct("<BH")
_USED = struct.Struct("<IQQ")


class AsyncLogWriter:
    """Appends entries to one agent's log, each with a single unbuffered write."""

    def __init__(self, path: str | Path, agent: int, incarnation: int, size: int, m: int) -> None:
        self.size, self.m = size, m
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.write(self._fd, _HEADER.pack(MAGIC, VERSION, agent, incarnation, size, m))
        self._state = struct.Struct(f"<{size}d")
        self._z = struct.Struct(f"<{m}d")

    def _entry(self, kind: int, used: Used, values: bytes) -> None:
        os.write(self._fd, b"".join([_ENTRY.pack(kind, len(used)), *(_USED.pack(*u) for u in used), values]))

    def initial(self, s: np.ndarray) -> None:
        self._entry(INITIAL, (), self._state.pack(*s))

    def step(self, used: Used, s: np.ndarray) -> None:
        self._entry(STEP, used, self._state.pack(*s))

    def settle(self, used: Used, z) -> None:
        self._entry(SETTLE, used, self._z.pack(*z))

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


@dataclass(frozen=True)
class AsyncLog:
    """One agent's log as read back."""

    agent: int
    incarnation: int
    states: np.ndarray  # (steps + 1, size): the initial state, then the state after each step
    settle_z: tuple[tuple[float, ...], ...]  # z after each settle
    record: AsyncRecord
    torn: bool  # the last entry was cut short (the process died while writing it): dropped

    @property
    def final_z(self) -> tuple[float, ...] | None:
        """z at the end: after the last settle, else that of the last state (the caller slices it)."""
        return self.settle_z[-1] if self.settle_z else None


def read_async_log(path: str | Path) -> AsyncLog:
    """Agent i's log; one ``ConsensusError`` naming the file for anything but a torn last entry."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ConsensusError(f"{path}: no step log ({exc.strerror or exc})") from None
    if len(data) < _HEADER.size:
        raise ConsensusError(f"{path}: not a step log ({len(data)} bytes)")
    magic, version, agent, inc, size, m = _HEADER.unpack_from(data)
    if magic != MAGIC or version != VERSION:
        raise ConsensusError(f"{path}: not a step log of version {VERSION} (found {magic!r} version {version})")
    states: list[tuple[float, ...]] = []
    settles: list[tuple[float, ...]] = []
    rec = AsyncRecord(agent)
    state, zf = struct.Struct(f"<{size}d"), struct.Struct(f"<{m}d")
    at, torn = _HEADER.size, False
    while at < len(data):
        if at + _ENTRY.size > len(data):
            torn = True
            break
        kind, n = _ENTRY.unpack_from(data, at)
        values = zf if kind == SETTLE else state
        end = at + _ENTRY.size + n * _USED.size + values.size
        if kind not in (INITIAL, STEP, SETTLE) or (kind == INITIAL and (n or states)) or (kind != INITIAL and
                                                                                          not states):
            raise ConsensusError(f"{path}: entry at byte {at} of kind {kind} out of place")
        if end > len(data):
            torn = True
            break
        used = tuple(_USED.unpack_from(data, at + _ENTRY.size + r * _USED.size) for r in range(n))
        vals = values.unpack_from(data, end - values.size)
        if kind == SETTLE:
            rec.settles.append(used)
            settles.append(vals)
        else:
            if kind == STEP:
                if settles:
                    raise ConsensusError(f"{path}: a step after a settle at byte {at}")
                rec.steps.append(used)
            states.append(vals)
        at = end
    if not states:
        raise ConsensusError(f"{path}: the step log of agent {agent} holds no initial state")
    return AsyncLog(agent=agent, incarnation=inc, states=np.array(states, dtype=float), settle_z=tuple(settles),
                    record=rec, torn=torn)


__all__ = ["AsyncLog", "AsyncLogWriter", "read_async_log"]
