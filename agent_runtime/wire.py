"""The wire format: msgpack maps with a schema version, checked on arrival.

Stage message (key ``z/<i>``)::

    {"v": 1, "run": str, "dig": str, "from": int, "k": int, "s": int, "z": [float, ...]}

``k`` is the RK4 step, ``s`` the stage (0..3), ``z`` the stage value of z_i
(m numbers).  Telemetry (key ``telemetry/<i>``)::

    {"v": 1, "run", "dig", "from", "k0": first step, "t": [K], "y": [K*m], "z": [K*m],
     "u": [K*m], "V": [K] | None, "gv": [K] | None}

Event (key ``event/<i>``)::

    {"v": 1, "run", "dig", "from", "k": step, "t": time, "level": str, "text": str}

Everything that arrives is checked against what the receiver expects; a bad
message raises ``WireError`` with one reason, which the receiver counts and
logs; it never enters the computation.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import msgpack

from agent_runtime.errors import WireError

SCHEMA_VERSION = 1


@dataclass(frozen=True)
class Envelope:
    """What every message carries: run id and scenario digest."""

    run: str
    digest: str


def pack_stage(env: Envelope, sender: int, step: int, stage: int, z: Sequence[float]) -> bytes:
    return msgpack.packb({"v": SCHEMA_VERSION, "run": env.run, "dig": env.digest, "from": sender,
                          "k": step, "s": stage, "z": list(z)})


def _unpack(payload: bytes) -> dict[str, Any]:
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise WireError(f"malformed msgpack ({type(exc).__name__})") from None
    if not isinstance(msg, dict):
        raise WireError(f"expected a msgpack map, found {type(msg).__name__}")
    return msg


def _check_envelope(msg: dict[str, Any], env: Envelope) -> None:
    version = msg.get("v")
    if version != SCHEMA_VERSION:
        raise WireError(f"schema version {version!r}, expected {SCHEMA_VERSION}")
    if msg.get("run") != env.run:
        raise WireError(f"run id {msg.get('run')!r}, expected {env.run!r}")
    if msg.get("dig") != env.digest:
        raise WireError(f"scenario digest {msg.get('dig')!r}, expected {env.digest!r} "
                        "(the sender runs a different scenario)")


def _check_sender(msg: dict[str, Any], key_sender: int, allowed, not_allowed: str) -> int:
    """The sender must be one we may hear from, and the one whose key the message came on."""
    sender = _int(msg, "from")
    if sender not in allowed:
        raise WireError(f"sender {sender} {not_allowed}")
    if sender != key_sender:
        raise WireError(f"sender {sender} does not match the key of agent {key_sender}")
    return sender


def _int(msg: dict[str, Any], key: str) -> int:
    val = msg.get(key)
    if isinstance(val, bool) or not isinstance(val, int):
        raise WireError(f"field {key!r} must be an integer, found {val!r}")
    return val


def _floats(msg: dict[str, Any], key: str, length: int | None) -> list[float]:
    val = msg.get(key)
    if not isinstance(val, list) or not all(isinstance(x, float) for x in val):
        raise WireError(f"field {key!r} must be a list of floats, found {val!r:.60}")
    if length is not None and len(val) != length:
        raise WireError(f"field {key!r} has {len(val)} values, expected {length}")
    if not all(math.isfinite(x) for x in val):
        raise WireError(f"field {key!r} holds non-finite values {val}")
    return val


HELLO_STEP = -1  # barrier messages: "I am here and can reach you"


@dataclass(frozen=True)
class StageMessage:
    sender: int
    step: int
    stage: int
    z: list[float]


def unpack_stage(payload: bytes, env: Envelope, *, key_sender: int, in_neighbours: frozenset[int],
                 m: int) -> StageMessage:
    """Check a message from the subscription on ``z/<key_sender>``.

    The caller compares (step, stage) with what it awaits; a hello of the
    start barrier has step ``HELLO_STEP``.  This runs four times per step
    per neighbour, so the common case is checked inline and the slow,
    explanatory path runs only for a message that fails.
    """
    try:
        msg = msgpack.unpackb(payload)
    except Exception:
        msg = None
    if (type(msg) is dict and msg.get("v") == SCHEMA_VERSION and msg.get("run") == env.run
            and msg.get("dig") == env.digest and msg.get("from") == key_sender and key_sender in in_neighbours):
        k, s, z = msg.get("k"), msg.get("s"), msg.get("z")
        if (type(k) is int and type(s) is int and HELLO_STEP <= k and 0 <= s < 4 and type(z) is list
                and (len(z) == m or k == HELLO_STEP)
                and all(type(x) is float and x - x == 0.0 for x in z)):  # x - x is nan for nan and inf
            return StageMessage(key_sender, k, s, z)
    _explain_stage(payload, env, key_sender, in_neighbours, m)
    raise WireError("invalid stage message")  # pragma: no cover - _explain_stage raises


def _explain_stage(payload: bytes, env: Envelope, key_sender: int, in_neighbours: frozenset[int], m: int) -> None:
    """Raise the ``WireError`` that says why a stage message was refused."""
    msg = _unpack(payload)
    _check_envelope(msg, env)
    _check_sender(msg, key_sender, in_neighbours,
                  f"is not an in-neighbour (in-neighbours: {sorted(in_neighbours)})")
    k, s = _int(msg, "k"), _int(msg, "s")
    if k < HELLO_STEP or not 0 <= s < 4:
        raise WireError(f"step {k} stage {s} out of range")
    _floats(msg, "z", m if k != HELLO_STEP else None)


def pack_telemetry(env: Envelope, sender: int, k0: int, t: list[float], y: list[float], z: list[float],
                   u: list[float], V: list[float] | None, gv: list[float] | None) -> bytes:
    return msgpack.packb({"v": SCHEMA_VERSION, "run": env.run, "dig": env.digest, "from": sender,
                          "k0": k0, "t": t, "y": y, "z": z, "u": u, "V": V, "gv": gv})


@dataclass(frozen=True)
class TelemetryBatch:
    sender: int
    k0: int
    t: list[float]
    y: list[float]
    z: list[float]
    u: list[float]
    V: list[float] | None
    gv: list[float] | None


def unpack_telemetry(payload: bytes, env: Envelope, *, key_sender: int, m_of: dict[int, int]) -> TelemetryBatch:
    msg = _unpack(payload)
    _check_envelope(msg, env)
    sender = _check_sender(msg, key_sender, m_of, "is not an agent of this scenario")
    t = _floats(msg, "t", None)
    m = m_of[sender]
    rows = len(t)
    y, z, u = (_floats(msg, key, rows * m) for key in ("y", "z", "u"))
    V = None if msg.get("V") is None else _floats(msg, "V", rows)
    gv = None if msg.get("gv") is None else _floats(msg, "gv", rows)
    return TelemetryBatch(sender, _int(msg, "k0"), t, y, z, u, V, gv)


def pack_event(env: Envelope, sender: int, step: int, t: float, level: str, text: str) -> bytes:
    return msgpack.packb({"v": SCHEMA_VERSION, "run": env.run, "dig": env.digest, "from": sender,
                          "k": step, "t": t, "level": level, "text": text})


def unpack_event(payload: bytes, env: Envelope) -> dict[str, Any]:
    msg = _unpack(payload)
    _check_envelope(msg, env)
    for key in ("level", "text"):
        if not isinstance(msg.get(key), str):
            raise WireError(f"field {key!r} must be a string")
    return msg
