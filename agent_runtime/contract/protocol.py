"""The messages and result files of a run, stated once.

Between the processes of a run travel, on agent i's key ``z/<i>`` (a fixed
binary layout, below): stage values (``StageMessage``), the barrier hello (a
stage message of step ``HELLO_STEP``), aborts (``AbortMessage``), and with
open membership the five ``MemberKind`` messages drop, join, offer, answer
and wait (``MemberMessage``); on ``telemetry/<i>`` telemetry batches
(``TelemetryBatch``) and on ``event/<i>`` typed events (``Event``), both
msgpack maps; the design of one agent (design process -> agent, msgpack on
stdout: ``pack_design``); and the result files the launcher reads
(``AgentResult``, ``MonitorSummary``, JSON).  Key expressions are built in
``keys.py``, the run folder's file names and its small files (the ready
file, ``agents.json``) are in ``run_folder.py``, the design-cache files in
``design_file.py``; this module holds the payloads.

Every message carries the same header: the schema version, the run, the
scenario digest, the sender id, the sender's *incarnation* (a random number
drawn once per process: two processes claiming the same id show up as two
incarnations) and a *sequence number* counting the messages the process has
sent on that key (0, 1, 2, ...), so a receiver sees a replay or a second
writer as a sequence that does not increase.

The lockstep's messages on ``z/<i>`` (four per step per agent: the hot path)
have a fixed binary layout, little-endian (``STAGE_HEADER``)::

    magic "CZ" | version u8 | type u8 (1 stage, 2 abort) | run hash 8 B | digest 8 B
    | sender u32 | incarnation u64 | sequence u64 | step i64 | stage u8 | m u8 | m x f64

(the run hash is the first 8 bytes of sha256 of the run id; the digest is the
scenario digest's 8 bytes).  A stage with step ``HELLO_STEP`` = -1 and m = 0 is
a barrier hello.  An abort (the sender stops, and says why, before it leaves)
puts a ``FaultKind`` code in the stage byte and the culprit (or -1) in the
step field's place after the step.  Everything else is a msgpack map with the
header ``{"v", "run", "dig", "from", "inc", "seq", "typ"}`` and, by type:

=========  =============================================================
type       body
=========  =============================================================
telemetry  ``k0`` first step (``HELLO_STEP``: hello), ``t`` [K],
           ``y``, ``z``, ``u`` [K*m], ``V``, ``gv`` [K] or None
event      ``kind`` an ``EventKind``, ``k`` step, ``t`` time, ``text``,
           ``neighbour`` id or None, ``fault`` a ``FaultKind`` or None,
           ``report`` text or None
=========  =============================================================

Decoders check everything and raise ``WireError`` carrying a ``Reject``
reason; receivers count by reason and never by message text.  The text of a
rejection is bounded: it never renders more than a few elements of whatever
arrived.
"""
from __future__ import annotations

import enum
import functools
import hashlib
import json
import math
import os
import reprlib
import struct
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, NamedTuple

import msgpack

from agent_runtime.core.errors import ConsensusError, WireError
from agent_runtime.system.files import write_json_atomic

SCHEMA_VERSION = 2
HELLO_STEP = -1  # barrier messages: "I am here and can reach you"
MAX_ID = 2**31 - 1  # agent ids travel as msgpack ints; the scenario check enforces this bound

#: Payload limits, checked before decoding: nothing larger is ever unpacked.
MAX_STAGE_BYTES = 4096
MAX_EVENT_BYTES = 256 * 1024
MAX_TELEMETRY_BYTES_PER_ROW = 512


class Reject(enum.StrEnum):
    """Why an arriving message was refused (receivers count by these)."""

    TOO_LARGE = "too large"
    MALFORMED = "malformed"
    SCHEMA = "schema version"
    RUN = "run id"
    DIGEST = "scenario digest"
    SENDER_KEY = "sender does not match the key"
    INCARNATION = "another incarnation"  # a second process claims the sender's id, or an injector
    UNKNOWN_SENDER = "not an agent of this scenario"
    NOT_NEIGHBOUR = "not an in-neighbour"
    TYPE = "unexpected message type"
    FIELD = "bad field"
    NON_FINITE = "non-finite value"
    OUT_OF_RANGE = "out of range"
    STALE = "stale step"
    AHEAD = "too far ahead"
    DUPLICATE = "duplicate"
    SEQUENCE = "sequence number"
    OVERLAP = "overlapping telemetry"
    FLOOD = "flood"
    REJOIN = "rejoin without TLS"  # a new process on a departed agent's key, and nothing proves it is that agent


class FaultKind(enum.StrEnum):
    """Why an agent stopped before its last step."""

    DIED = "died"  # an in-neighbour's token disappeared before its final message
    SILENT = "silent"  # no stage value within the stage timeout
    CONFLICT = "conflict"  # two different messages for one slot, or two incarnations of one id
    ABORTED = "aborted"  # an in-neighbour stopped and said why
    DIGEST = "digest"  # another scenario on the same run id
    BARRIER = "barrier timeout"
    FLOOD = "flood"  # so much junk on a key that real messages could not get through
    STOPPED = "stopped"  # SIGTERM / SIGINT
    TRANSPORT = "transport"  # the Zenoh session could not open or broke
    LEFT = "left"  # open membership: the agent left at a step it announced (abort message: that step)
    DROPPED = "dropped"  # open membership: its neighbours dropped it (it went silent)


#: FaultKind <-> its one-byte code in an abort message: fixed on the wire, never derived from the enum's order
FAULT_CODES: dict[FaultKind, int] = {FaultKind.DIED: 1, FaultKind.SILENT: 2, FaultKind.CONFLICT: 3,
                                     FaultKind.ABORTED: 4, FaultKind.DIGEST: 5, FaultKind.BARRIER: 6,
                                     FaultKind.FLOOD: 7, FaultKind.STOPPED: 8, FaultKind.TRANSPORT: 9,
                                     FaultKind.LEFT: 10, FaultKind.DROPPED: 11}
FAULT_OF_CODE: dict[int, FaultKind] = {n: kind for kind, n in FAULT_CODES.items()}

class MemberKind(enum.StrEnum):
    """Open-membership messages on ``z/<i>`` (docs/membership.md); ``MEMBER_CODES`` gives each its type byte."""

    DROP = "drop"  # i dropped ``target`` at (step, stage): it was silent
    JOIN = "join"  # i wants in
    OFFER = "offer"  # i offers ``target`` an edge from ``step``
    ANSWER = "answer"  # i accepts (stage byte 1) or declines (0) ``target``'s offer of ``step``
    WAIT = "wait"  # i still waits for ``target``'s (step, stage)


STAGE_MAGIC = b"CZ"
STAGE_TYPE, ABORT_TYPE = 1, 2
#: open membership: the same header, then the target agent (i64); each kind's type byte, fixed on the wire
MEMBER_CODES: dict[MemberKind, int] = {MemberKind.DROP: 3, MemberKind.JOIN: 4, MemberKind.OFFER: 5,
                                       MemberKind.ANSWER: 6, MemberKind.WAIT: 7}
MEMBER_TYPES: dict[int, MemberKind] = {code: kind for kind, code in MEMBER_CODES.items()}
#: magic, version, type, run hash, digest, sender, incarnation, sequence, step, stage (or fault code), m
STAGE_HEADER = struct.Struct("<2sBB8s8sIQQqBB")
STAGE_HEADER_SIZE = STAGE_HEADER.size
_CULPRIT = struct.Struct("<q")
_FLOATS = [struct.Struct(f"<{m}d") for m in range(256)]
#: a whole stage message of m values (header and values in one pack: it is sent four times per step)
_STAGE_OF = [struct.Struct(STAGE_HEADER.format + f"{m}d") for m in range(256)]


class EventKind(enum.StrEnum):
    """What an event says; the monitor, the launcher and the tests read this, not the text."""

    STARTED = "started"  # carries the design report
    DONE = "done"
    FAULT = "fault"  # carries ``fault`` and ``neighbour``
    STOPPED = "stopped"
    WARNING = "warning"
    REJECTED = "rejected"  # first rejection of one reason (later ones are only counted)
    MONITOR_LOST = "monitor lost"
    SWITCH = "switch"  # logged by the monitor itself when the graph changes
    LEFT = "left"  # membership: an agent left the run
    JOINED = "joined"  # membership: an agent joined the run
    RECORDING = "recording"  # the monitor's verdict on its recording


class MonitorStatus(enum.StrEnum):
    """Where the monitor is, as its summary file says."""

    RUNNING = "running"
    COMPLETE = "complete"  # every step of every agent recorded exactly once, no conflict, nothing rejected
    REJECTED = "rejected"  # every step is in, but it refused messages: not clean (``rejected`` says which)
    INCOMPLETE = "incomplete"  # it ended with rows missing or conflicting (``rows``, ``conflicts`` say which)
    FAILED = "failed"  # an error stopped it (``error`` says what: a viewer that cannot attach, a barrier timeout)


class AgentStatus(enum.StrEnum):
    STARTING = "starting"
    RUNNING = "running"
    DONE = "done"
    LEFT = "left"  # open membership: it left the run as planned (its numbers up to then are good)
    FAULT = "fault"
    STOPPED = "stopped"
    INVALID = "invalid"  # the scenario or the design was refused before the start


_brief = reprlib.Repr()
_brief.maxlist = _brief.maxtuple = _brief.maxdict = 4
_brief.maxstring = _brief.maxother = 40
_brief.maxlevel = 2


def brief(value: Any) -> str:
    """A bounded rendering of anything that arrived (never the whole of a huge list)."""
    return _brief.repr(value)


ROWS_SHOWN = 8  # agents whose row count a line names before it says how many more
IDS_SHOWN = 12  # agent ids a line names before it says how many more


def ids_text(ids: Iterable[int]) -> str:
    """Agent ids for a line of text, in order: up to ``IDS_SHOWN`` of them, then how many more."""
    ordered = sorted(ids)
    if len(ordered) <= IDS_SHOWN:
        return str(ordered)
    return "[" + ", ".join(map(str, ordered[:IDS_SHOWN])) + f", ... {len(ordered) - IDS_SHOWN} more]"


def rows_text(rows: Mapping[str, object]) -> str:
    """Rows per agent for a terminal line: every agent up to ``ROWS_SHOWN``, then the rest grouped by count.

    A 256-agent run printed all 256 pairs on one line, the monitor's log and the verdict each.
    """
    if len(rows) <= ROWS_SHOWN:
        return str(rows)
    shown = dict(list(rows.items())[:ROWS_SHOWN])
    rest = Counter(list(rows.values())[ROWS_SHOWN:])
    more = ", ".join(f"{k} more with {n}" for n, k in sorted(rest.items()))
    return str(shown)[:-1] + f", ... {more}}}"


@dataclass(frozen=True)
class Envelope:
    """What every message of a run carries: run id and scenario digest."""

    run: str
    digest: str

    @functools.cached_property
    def run_hash(self) -> bytes:
        """The run id as the binary layout carries it: the first 8 bytes of its sha256."""
        return hashlib.sha256(self.run.encode()).digest()[:8]

    @functools.cached_property
    def digest_bytes(self) -> bytes:
        """The scenario digest (16 hex digits) as 8 bytes; a digest of another form hashes to 8 bytes."""
        try:
            raw = bytes.fromhex(self.digest)
        except ValueError:
            raw = b""
        return raw if len(raw) == 8 else hashlib.sha256(self.digest.encode()).digest()[:8]


@dataclass(frozen=True)
class Origin:
    """Who sends: agent id (0 for the monitor), incarnation, and a per-key sequence counter."""

    sender: int
    incarnation: int

    @staticmethod
    def new(sender: int) -> "Origin":
        return Origin(sender, int.from_bytes(os.urandom(6), "big"))


# ---------------------------------------------------------------------------- messages


class StageMessage(NamedTuple):
    """A stage value (or, at ``HELLO_STEP``, the barrier hello) as it came off the wire, checked.

    Immutable like the other messages, but a named tuple: one is built for every stage of every
    step of every in-neighbour, and a frozen dataclass's ``__init__`` costs three times as much."""

    sender: int
    incarnation: int
    seq: int
    step: int
    stage: int
    z: tuple[float, ...]

    @property
    def is_hello(self) -> bool:
        return self.step == HELLO_STEP


@dataclass(frozen=True, slots=True)
class AbortMessage:
    """The sender stops at ``step`` because of ``fault`` (naming ``culprit`` if any)."""

    sender: int
    incarnation: int
    seq: int
    step: int
    fault: FaultKind
    culprit: int | None


@dataclass(frozen=True, slots=True)
class MemberMessage:
    """Open membership on ``z/<i>``: ``drop`` (i dropped ``target`` at (step, stage)), ``join`` (i wants
    in), ``offer`` (i offers ``target`` an edge from ``step``), ``answer`` (i accepts, stage = 1, or
    declines, stage = 0, ``target``'s offer of ``step``), ``wait`` (i still waits for ``target``'s
    (step, stage): i's own out-neighbours hold off dropping i, so only the silent one is dropped)."""

    sender: int
    incarnation: int
    seq: int
    kind: MemberKind
    step: int
    stage: int
    target: int

    @property
    def accepted(self) -> bool:
        """An ``answer``: did the sender accept the offer (the stage byte carries the flag on the wire)?"""
        return self.stage == 1


@dataclass(frozen=True, slots=True)
class TelemetryBatch:
    sender: int
    incarnation: int
    seq: int
    k0: int
    t: list[float]
    y: list[float]
    z: list[float]
    u: list[float]
    V: list[float] | None
    gv: list[float] | None

    @property
    def rows(self) -> int:
        return len(self.t)

    @property
    def is_hello(self) -> bool:
        return self.k0 == HELLO_STEP


@dataclass(frozen=True, slots=True)
class Event:
    sender: int
    incarnation: int
    seq: int
    kind: EventKind
    step: int
    t: float
    text: str
    neighbour: int | None = None
    fault: FaultKind | None = None
    report: str | None = None


class Writer:
    """Packs the messages of one process on one key: the header and the sequence counter."""

    def __init__(self, env: Envelope, origin: Origin) -> None:
        self.env = env
        self.origin = origin
        self.seq = 0
        self._run_hash, self._digest = env.run_hash, env.digest_bytes
        self._stage_head = STAGE_HEADER

    def _header(self, typ: str) -> dict[str, Any]:
        head = {"v": SCHEMA_VERSION, "run": self.env.run, "dig": self.env.digest, "from": self.origin.sender,
                "inc": self.origin.incarnation, "seq": self.seq, "typ": typ}
        self.seq += 1
        return head

    def stage(self, step: int, stage: int, z: Sequence[float]) -> bytes:
        """A stage value in the fixed binary layout (``STAGE_HEADER`` then m float64)."""
        seq = self.seq
        self.seq += 1
        m = len(z)
        return _STAGE_OF[m].pack(STAGE_MAGIC, SCHEMA_VERSION, STAGE_TYPE, self._run_hash, self._digest,
                                 self.origin.sender, self.origin.incarnation, seq, step, stage, m, *z)

    def hello(self) -> bytes:
        return self.stage(HELLO_STEP, 0, ())

    def abort(self, step: int, fault: FaultKind, culprit: int | None) -> bytes:
        seq = self.seq
        self.seq += 1
        return self._stage_head.pack(STAGE_MAGIC, SCHEMA_VERSION, ABORT_TYPE, self._run_hash, self._digest,
                                     self.origin.sender, self.origin.incarnation, seq, step, FAULT_CODES[fault],
                                     0) + _CULPRIT.pack(-1 if culprit is None else culprit)

    def member(self, kind: MemberKind, step: int, target: int, stage: int = 0) -> bytes:
        """An open-membership message (``MemberMessage``)."""
        seq = self.seq
        self.seq += 1
        return self._stage_head.pack(STAGE_MAGIC, SCHEMA_VERSION, MEMBER_CODES[kind], self._run_hash, self._digest,
                                     self.origin.sender, self.origin.incarnation, seq, step, stage,
                                     0) + _CULPRIT.pack(target)

    def telemetry(self, k0: int, t: list[float], y: list[float], z: list[float], u: list[float],
                  V: list[float] | None, gv: list[float] | None) -> bytes:
        msg = self._header("telemetry")
        msg.update(k0=k0, t=t, y=y, z=z, u=u, V=V, gv=gv)
        return msgpack.packb(msg)

    def telemetry_hello(self) -> bytes:
        return self.telemetry(HELLO_STEP, [], [], [], [], None, None)

    def event(self, kind: EventKind, step: int, t: float, text: str, *, neighbour: int | None = None,
              fault: FaultKind | None = None, report: str | None = None) -> bytes:
        msg = self._header("event")
        msg.update(kind=str(kind), k=step, t=t, text=text, neighbour=neighbour,
                   fault=None if fault is None else str(fault), report=report)
        return msgpack.packb(msg)


# ---------------------------------------------------------------------------- decoding


def _fail(reason: Reject, detail: str) -> WireError:
    return WireError(reason, f"{reason}: {detail}")


def _unpack(payload: bytes, limit: int) -> dict[str, Any]:
    if len(payload) > limit:
        raise _fail(Reject.TOO_LARGE, f"{len(payload)} bytes, at most {limit} expected")
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise _fail(Reject.MALFORMED, f"not msgpack ({type(exc).__name__})") from None
    if type(msg) is not dict:
        raise _fail(Reject.MALFORMED, f"expected a msgpack map, found {type(msg).__name__}")
    return msg


def _int(msg: Mapping[str, Any], key: str, lo: int | None = None, hi: int | None = None) -> int:
    val = msg.get(key)
    if type(val) is not int:
        raise _fail(Reject.FIELD, f"field {key!r} must be an integer, found {brief(val)}")
    if (lo is not None and val < lo) or (hi is not None and val > hi):
        raise _fail(Reject.OUT_OF_RANGE, f"field {key!r} = {val}, expected {lo}..{hi}")
    return val


def _opt_int(msg: Mapping[str, Any], key: str) -> int | None:
    return None if msg.get(key) is None else _int(msg, key, 0, MAX_ID)


def _str(msg: Mapping[str, Any], key: str, *, optional: bool = False) -> str | None:
    val = msg.get(key)
    if val is None and optional:
        return None
    if type(val) is not str:
        raise _fail(Reject.FIELD, f"field {key!r} must be a string, found {brief(val)}")
    return val


def _enum(msg: Mapping[str, Any], key: str, cls: type[enum.StrEnum], *, optional: bool = False):
    val = _str(msg, key, optional=optional)
    if val is None:
        return None
    try:
        return cls(val)
    except ValueError:
        raise _fail(Reject.FIELD, f"field {key!r} = {brief(val)} is not one of {[str(m) for m in cls]}") from None


def _floats(msg: Mapping[str, Any], key: str, length: int | None) -> list[float]:
    val = msg.get(key)
    if type(val) is not list:
        raise _fail(Reject.FIELD, f"field {key!r} must be a list of floats, found {brief(val)}")
    if length is not None and len(val) != length:
        raise _fail(Reject.FIELD, f"field {key!r} has {len(val)} values, expected {length}")
    for x in val:
        if type(x) is not float:
            raise _fail(Reject.FIELD, f"field {key!r} must hold floats, found {brief(x)}")
        if not math.isfinite(x):
            raise _fail(Reject.NON_FINITE, f"field {key!r} holds {x}")
    return val


def _header(msg: Mapping[str, Any], env: Envelope, key_sender: int, typ: str | tuple[str, ...]) -> tuple[int, int]:
    """Check the common header; return (incarnation, seq)."""
    if msg.get("v") != SCHEMA_VERSION:
        raise _fail(Reject.SCHEMA, f"{brief(msg.get('v'))}, expected {SCHEMA_VERSION}")
    if msg.get("run") != env.run:
        raise _fail(Reject.RUN, f"{brief(msg.get('run'))}, expected {env.run!r}")
    if msg.get("dig") != env.digest:
        raise _fail(Reject.DIGEST, f"{brief(msg.get('dig'))}, expected {env.digest!r} "
                    "(the sender runs a different scenario or options)")
    sender = msg.get("from")
    if sender != key_sender or type(sender) is not int:
        raise _fail(Reject.SENDER_KEY, f"sender {brief(sender)} on the key of agent {key_sender}")
    allowed = (typ,) if isinstance(typ, str) else typ
    if msg.get("typ") not in allowed:
        raise _fail(Reject.TYPE, f"{brief(msg.get('typ'))} on this key, expected {' or '.join(allowed)}")
    return _int(msg, "inc", 0), _int(msg, "seq", 0)


def decode_z(payload: bytes, env: Envelope, *, key_sender: int,
             m: int) -> StageMessage | AbortMessage | MemberMessage:
    """A message from the subscription on ``z/<key_sender>``: a stage value, a hello, or an abort.

    This runs four times per step per neighbour: the common case is one
    ``struct`` unpack and a few comparisons; the explanatory path runs only
    for a message that fails.
    """
    if len(payload) == STAGE_HEADER_SIZE + 8 * m or len(payload) == STAGE_HEADER_SIZE:
        magic, ver, typ, run, dig, sender, inc, seq, k, s, mm = STAGE_HEADER.unpack_from(payload)
        if (magic == STAGE_MAGIC and ver == SCHEMA_VERSION and typ == STAGE_TYPE and sender == key_sender
                and run == env.run_hash and dig == env.digest_bytes and 0 <= s < 4
                and ((k >= 0 and mm == m) or (k == HELLO_STEP and mm == 0))):
            z = _FLOATS[mm].unpack_from(payload, STAGE_HEADER_SIZE)
            if (z[0] - z[0] == 0.0) if mm == 1 else all(x - x == 0.0 for x in z):  # x - x: nan for nan, inf
                return StageMessage(key_sender, inc, seq, k, s, z)
    return _explain_z(payload, env, key_sender, m)


def checked_header(payload: bytes, env: Envelope, key_sender: int) -> tuple:
    """The binary header of a message on ``z/<key_sender>`` (its size and magic checked by the caller), or
    the ``WireError`` for another schema, run, scenario or sender: what every message type is checked for."""
    header = STAGE_HEADER.unpack_from(payload)
    _magic, ver, _typ, run, dig, sender = header[:6]
    if ver != SCHEMA_VERSION:
        raise _fail(Reject.SCHEMA, f"{ver}, expected {SCHEMA_VERSION}")
    if run != env.run_hash:
        raise _fail(Reject.RUN, f"a message of another run (run hash {run.hex()}), expected {env.run!r}")
    if dig != env.digest_bytes:
        raise _fail(Reject.DIGEST, f"{dig.hex()}, expected {env.digest!r} (the sender runs a different scenario "
                    "or options)")
    if sender != key_sender:
        raise _fail(Reject.SENDER_KEY, f"sender {sender} on the key of agent {key_sender}")
    return header


def _explain_z(payload: bytes, env: Envelope, key_sender: int,
               m: int) -> StageMessage | AbortMessage | MemberMessage:
    """Decode a message that missed the fast path: an abort, or the ``WireError`` that says what is wrong."""
    if len(payload) > MAX_STAGE_BYTES:
        raise _fail(Reject.TOO_LARGE, f"{len(payload)} bytes, at most {MAX_STAGE_BYTES} expected")
    if len(payload) < STAGE_HEADER_SIZE or payload[:2] != STAGE_MAGIC:
        raise _fail(Reject.MALFORMED, f"{len(payload)} bytes that are not a stage message "
                    f"(starting {brief(bytes(payload[:8]))})")
    magic, ver, typ, run, dig, sender, inc, seq, k, s, mm = checked_header(payload, env, key_sender)
    if typ == ABORT_TYPE:
        if len(payload) != STAGE_HEADER_SIZE + _CULPRIT.size or s not in FAULT_OF_CODE:
            raise _fail(Reject.FIELD, f"an abort of {len(payload)} bytes with fault code {s}")
        (culprit,) = _CULPRIT.unpack_from(payload, STAGE_HEADER_SIZE)
        if not -1 <= culprit <= MAX_ID:
            raise _fail(Reject.OUT_OF_RANGE, f"culprit {culprit}")
        return AbortMessage(key_sender, inc, seq, k, FAULT_OF_CODE[s], None if culprit < 0 else culprit)
    if typ in MEMBER_TYPES:
        if len(payload) != STAGE_HEADER_SIZE + _CULPRIT.size or not 0 <= s < 4:
            raise _fail(Reject.FIELD, f"a {MEMBER_TYPES[typ]} message of {len(payload)} bytes, stage {s}")
        (target,) = _CULPRIT.unpack_from(payload, STAGE_HEADER_SIZE)
        if not 0 <= target <= MAX_ID or k < HELLO_STEP:
            raise _fail(Reject.OUT_OF_RANGE, f"a {MEMBER_TYPES[typ]} message for agent {target} at step {k}")
        return MemberMessage(key_sender, inc, seq, MEMBER_TYPES[typ], k, s, target)
    if typ != STAGE_TYPE:
        raise _fail(Reject.TYPE, f"{typ} on this key, expected {STAGE_TYPE} (stage) or {ABORT_TYPE} (abort)")
    if k < HELLO_STEP or not 0 <= s < 4:
        raise _fail(Reject.OUT_OF_RANGE, f"step {k} stage {s}")
    want = 0 if k == HELLO_STEP else m
    if mm != want or len(payload) != STAGE_HEADER_SIZE + 8 * mm:
        raise _fail(Reject.FIELD, f"{mm} values in {len(payload)} bytes, expected {want} values")
    z = _FLOATS[mm].unpack_from(payload, STAGE_HEADER_SIZE)
    bad = [x for x in z if not math.isfinite(x)]
    if bad:
        raise _fail(Reject.NON_FINITE, f"the values hold {bad[0]}")
    return StageMessage(key_sender, inc, seq, k, s, z)  # pragma: no cover - the fast path took it


def decode_telemetry(payload: bytes, env: Envelope, *, key_sender: int, m: int, max_rows: int) -> TelemetryBatch:
    msg = _unpack(payload, 1024 + MAX_TELEMETRY_BYTES_PER_ROW * max(1, max_rows) * max(1, m))
    inc, seq = _header(msg, env, key_sender, "telemetry")
    k0 = _int(msg, "k0", HELLO_STEP)
    t = _floats(msg, "t", None)
    rows = len(t)
    if rows > max_rows:
        raise _fail(Reject.OUT_OF_RANGE, f"{rows} rows in one batch, at most {max_rows} expected")
    if (k0 == HELLO_STEP) != (rows == 0):
        raise _fail(Reject.FIELD, f"k0 = {k0} with {rows} rows (a hello has k0 = -1 and no rows)")
    y, z, u = (_floats(msg, key, rows * m) for key in ("y", "z", "u"))
    V = None if msg.get("V") is None else _floats(msg, "V", rows)
    gv = None if msg.get("gv") is None else _floats(msg, "gv", rows)
    return TelemetryBatch(key_sender, inc, seq, k0, t, y, z, u, V, gv)


def decode_event(payload: bytes, env: Envelope, *, key_sender: int) -> Event:
    msg = _unpack(payload, MAX_EVENT_BYTES)
    inc, seq = _header(msg, env, key_sender, "event")
    t = msg.get("t")
    if type(t) is not float or not math.isfinite(t):
        raise _fail(Reject.FIELD, f"field 't' must be a finite float, found {brief(t)}")
    return Event(key_sender, inc, seq, _enum(msg, "kind", EventKind), _int(msg, "k", HELLO_STEP), t,
                 _str(msg, "text"), neighbour=_opt_int(msg, "neighbour"),
                 fault=_enum(msg, "fault", FaultKind, optional=True), report=_str(msg, "report", optional=True))


# ---------------------------------------------------------------------------- the design of one agent


def pack_design(dynamics: Mapping[str, Any], report_body: str, digest: str) -> bytes:
    """Design process -> agent (stdout of the child process): the closed loop and the report's body
    (``design.report_body``: the agent titles it with its own name)."""
    return msgpack.packb({"v": SCHEMA_VERSION, "typ": "design", "dynamics": dict(dynamics),
                          "report_body": report_body, "dig": digest})


def unpack_design(payload: bytes, digest: str) -> tuple[dict[str, Any], str]:
    """The design process's (dynamics dict, report body); refuses another schema or another scenario's design."""
    msg = _unpack(payload, 64 * 1024 * 1024)
    if msg.get("v") != SCHEMA_VERSION or msg.get("typ") != "design":
        raise _fail(Reject.SCHEMA, f"design payload {brief(msg.get('v'))}/{brief(msg.get('typ'))}, "
                    f"expected {SCHEMA_VERSION}/design")
    if msg.get("dig") != digest:
        raise _fail(Reject.DIGEST, f"design of scenario {brief(msg.get('dig'))}, expected {digest!r}")
    if type(msg.get("dynamics")) is not dict:
        raise _fail(Reject.FIELD, "field 'dynamics' must be a map")
    return msg["dynamics"], _str(msg, "report_body")


# ---------------------------------------------------------------------------- result files (JSON)


def read_json_file(path: str | Path, what: str) -> dict[str, Any]:
    """A result file's JSON map, of this schema version; one ``ConsensusError`` naming the file otherwise."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConsensusError(f"{path}: no {what} (the process left no result)") from None
    except (OSError, ValueError) as exc:
        raise ConsensusError(f"{path}: unreadable {what} ({exc})") from None
    if not isinstance(data, dict) or data.get("v") != SCHEMA_VERSION:
        raise ConsensusError(f"{path}: not a {what} of schema {SCHEMA_VERSION}")
    return data


def _from_dict(cls, data: Mapping[str, Any], path: str | Path, what: str):
    """Build dataclass ``cls`` from JSON, checking every field's presence and basic type."""
    problems = []
    kwargs: dict[str, Any] = {}
    for f in fields(cls):
        if f.name not in data:
            problems.append(f"field {f.name!r} is missing")
            continue
        kwargs[f.name] = data[f.name]
    if problems:
        raise ConsensusError(problems, header=f"{path}: malformed {what}")
    return cls(**kwargs)


@dataclass
class AgentResult:
    """What an agent process leaves behind: its status, its last state, its counters."""

    agent: int
    status: AgentStatus = AgentStatus.STARTING
    step: int = 0
    t: float = 0.0
    error: str | None = None
    fault: FaultKind | None = None
    culprit: int | None = None
    final_state: list[float] = field(default_factory=list)
    final_y: list[float] = field(default_factory=list)
    final_z: list[float] = field(default_factory=list)
    rejected: dict[str, int] = field(default_factory=dict)  # Reject value -> count
    conflicts: list[str] = field(default_factory=list)  # every conflicting message, named
    steps_per_second: float | None = None
    launch_to_first_step: float | None = None
    rss_mb: float | None = None
    pss_mb: float | None = None  # proportional set size: forked agents share pages RSS counts in each
    cpu_seconds: float | None = None  # user + sys of this process while stepping
    rounds: int = 0  # exchange rounds done (4 per step)
    #: at the start: who each session was linked to ("router": the router's session, "direct": the direct one)
    links: dict[str, list[str]] = field(default_factory=dict)
    #: open membership: {"first", "last": steps computed, "edges": EdgeBook.records(), "flows": {j: [...]}}
    membership: dict | None = None
    #: timing async: {"h", "steps", "rate", "incarnation", "flushed", "unflushed": {j: size}, "dropped": [j...],
    #: "counters": {name: n}, "links": {j: {name: n}}} (agent/async_loop.py)
    asynchronous: dict | None = None

    def write(self, path: str | Path | None) -> None:
        if path:
            write_json_atomic(path, {"v": SCHEMA_VERSION, **asdict(self)})

    @classmethod
    def read(cls, path: str | Path) -> "AgentResult":
        data = read_json_file(path, "agent result")
        data.pop("v")
        res = _from_dict(cls, data, path, "agent result")
        try:
            res.status = AgentStatus(res.status)
            res.fault = None if res.fault is None else FaultKind(res.fault)
        except ValueError as exc:
            raise ConsensusError(f"{path}: malformed agent result ({exc})") from None
        return res


#: events a monitor summary keeps as lines (the recording's text log holds every one)
EVENTS_KEPT = 1000


@dataclass
class MonitorSummary:
    """What the monitor leaves behind: is the recording complete, and what did it refuse."""

    run: str
    complete: bool = False  # every step of every agent exactly once, and no conflict
    clean: bool = False  # complete, and nothing was rejected: the recording holds what the agents sent, only that
    rows: dict[str, int] = field(default_factory=dict)  # agent id -> distinct steps recorded
    expected_rows: int = 0
    expected: dict[str, int] = field(default_factory=dict)  # agent id -> rows its lives call for (joins, leaves, h_i)
    target: list[float] = field(default_factory=list)
    max_abs_error_final: float | None = None
    sum_drift_max: float | None = None
    events: list[str] = field(default_factory=list)  # the first EVENTS_KEPT, one line each
    events_not_kept: int = 0  # events past EVENTS_KEPT: counted, in the recording's log, not in this file
    rejected: dict[str, int] = field(default_factory=dict)  # Reject value -> count
    conflicts: list[str] = field(default_factory=list)
    viewer_error: str | None = None  # a live viewer sink that failed
    status: MonitorStatus = MonitorStatus.RUNNING
    error: str | None = None  # what stopped the monitor (status FAILED), in its own words
    membership: list[str] = field(default_factory=list)  # open membership: who left and joined, when
    components: list[dict] = field(default_factory=list)  # at the end: members, target, largest |e|

    def add_event(self, line: str) -> None:
        """One event's line, kept while fewer than EVENTS_KEPT are (a long run's warnings must not grow the
        monitor without bound), counted after."""
        if len(self.events) < EVENTS_KEPT:
            self.events.append(line)
        else:
            self.events_not_kept += 1

    def write(self, path: str | Path | None) -> None:
        if path:
            write_json_atomic(path, {"v": SCHEMA_VERSION, **asdict(self)})

    def verdict(self) -> str:
        """One phrase: complete, or what is wrong (rows missing, conflicts, messages refused)."""
        if not self.complete:
            return (f"INCOMPLETE (rows per agent {self.short_text()}"
                    + (f"; {len(self.conflicts)} conflicts" if self.conflicts else "") + ")")
        if self.rejected:
            reasons = ", ".join(f"{n} {r}" for r, n in sorted(self.rejected.items()))
            return (f"NOT CLEAN: every step is in, but it rejected {sum(self.rejected.values())} messages "
                    f"({reasons}): a forgery, a second process with an agent's id, or a misconfigured process")
        return "complete"

    def short_text(self) -> str:
        """The agents whose rows are not what their lives call for, with both numbers (all, if none differs)."""
        short = {i: n for i, n in self.rows.items() if n != self.expected.get(i, self.expected_rows)}
        if not short:
            return f"{rows_text(self.rows)} of {self.expected_rows}"
        if not self.expected:
            return f"{rows_text(short)} of {self.expected_rows}"
        return rows_text({i: f"{n} of {self.expected.get(i, self.expected_rows)}" for i, n in short.items()})

    @classmethod
    def read(cls, path: str | Path) -> "MonitorSummary":
        data = read_json_file(path, "monitor summary")
        data.pop("v")
        summary = _from_dict(cls, data, path, "monitor summary")
        problems = []
        try:
            summary.status = MonitorStatus(summary.status)
        except ValueError:
            problems.append(f"status {brief(summary.status)} is not one of {[str(s) for s in MonitorStatus]}")
        for name in ("error", "viewer_error"):
            if getattr(summary, name) is not None and not isinstance(getattr(summary, name), str):
                problems.append(f"field {name!r} must be a text or null, found {brief(getattr(summary, name))}")
        if not isinstance(summary.complete, bool):
            problems.append(f"field 'complete' must be true or false, found {brief(summary.complete)}")
        if problems:
            raise ConsensusError(problems, header=f"{path}: malformed monitor summary")
        return summary
