"""Read a run back from its .rrd file: tidy tables for tests, CSV and Parquet.

Only the file is used (``rr.chunk.RrdReader``), never the writer's memory, so
this works on any recording written by :mod:`viewer.recording`, old ones
included.  Entity paths are those documented in :mod:`viewer.entities`; the
tidy table's schema (columns, order, 1-based channels, units) is
:mod:`viewer.table`'s.

Damaged files.  rerun 0.41's reader is all or nothing: on a truncated file
``RrdReader(path)`` itself raises (its store scan hits the cut message), and on
a file with garbage in the middle ``stream()`` raises at the bad chunk and
then ends.  So a file that does not read cleanly is salvaged here: its message
frames (``RRF2`` file header, then 16-byte headers ``kind: u64, length: u64``)
are walked up to the first one that is cut off or malformed, those complete
messages are copied to a temporary file, and that is streamed up to the first
chunk that does not decode.  Everything after the first damage is dropped, so
the salvaged table is a *prefix* of the undamaged one: per agent, rows up to
the last time at which every one of its series (y, z, e, |y - z|, u and, if it
logs them, V and gamma) was read, the values bit for bit.  The walk comes first
because rerun 0.41 ends a stream silently (an ERROR log line, no exception) at
a message header that is garbage.

Limits.  The format has no checksums: garbage inside a chunk's compressed
literals decodes without error into wrong values and goes unnoticed (11 of 60
random 64-byte overwrites of a test recording).  The static data (reports,
run facts, colours) go through rerun's batcher and may land after the first
chunks: in a real run they came first, in the tests' one-second recordings
they sit at the very end.  A file cut before them has agents named "agent i"
without colours and no average, and an agent that has no V rows yet is taken
to log V when another agent does.

Two ways in:

* ``read_table(path) -> ReadbackResult`` always salvages and says so
  (``damaged``, ``damage``, ``warning``, rows and last t per agent);
  ``export`` is built on it and is what ``consensus export`` calls;
* the plain readers (``read_trajectories``, ``read_events``, ...) raise
  ``DamagedRecordingError`` on a damaged file unless given ``salvage=True``,
  so no caller gets part of a run without asking for it.

A missing file, a directory or a file that is not an .rrd raise
``RecordingNotFoundError`` / ``NotARecordingError`` (both ``ConsensusError``).
"""
from __future__ import annotations

import math
import re
import struct
import tempfile
import warnings
from collections import defaultdict
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import pyarrow as pa
import rerun as rr

from agent_runtime.contract.exit_codes import ExitCode
from agent_runtime.core.errors import ConsensusError, raise_if
from agent_runtime.system.outputs import Output, output_problems

from .entities import (ABSTRACTION, ERROR, EVENTS, GRAPH, INPUT, NET_MAX_ERROR, NET_SUM_DRIFT, OUTPUTS, REPORTS, RUN,
                       SIMULATION, SWITCHES, TIMELINE, TRACKING)
from .table import COLUMNS, Table, empty_table, logs_simulation_function, write_csv, write_parquet

TRAJECTORY_COLUMNS = COLUMNS  # the one schema, see viewer.table
_SCALARS = "Scalars:scalars"
_ROW_ID = "rerun.controls.RowId"  # a TUID: time-ordered bytes
_AGENT_RE = re.compile(r"^/outputs/agent_(\d+)$")

#: ``consensus export`` / ``plot`` exit code when the output was written from a damaged
#: recording (like an INCOMPLETE monitor run); 0 = complete, 2 = nothing written.
EXIT_DAMAGED = ExitCode.FAILED


class RecordingNotFoundError(ConsensusError, FileNotFoundError):
    """The recording path does not exist."""


class NotARecordingError(ConsensusError):
    """The path is a directory, or a file that is not a Rerun .rrd recording."""


class DamagedRecordingError(ConsensusError):
    """The recording is truncated or corrupt (and the caller did not ask to salvage it)."""


# --------------------------------------------------------------------------- loading


@dataclass
class _Entity:
    """Everything stored under one entity path."""

    temporal: list[tuple[np.ndarray, pa.RecordBatch]] = field(default_factory=list)  # (t_ns, batch)
    static: list[pa.RecordBatch] = field(default_factory=list)
    rows: int = 0
    static_rows: int = 0


@dataclass(frozen=True)
class Damage:
    """Where a recording stops being readable."""

    offset: int  # first byte not used: the start of the first unreadable message
    size: int  # file size in bytes
    reason: str

    def __str__(self) -> str:
        return self.reason


@dataclass(frozen=True)
class _Frame:
    offset: int
    kind: int
    length: int
    store: str | None  # "recording" / "blueprint" for chunk messages

    @property
    def end(self) -> int:
        return self.offset + _FRAME_HEADER + self.length


MAGIC = b"RRF2"
_FILE_HEADER = 12  # FourCC, version (4 bytes), encoding options (4 bytes)
_FRAME_HEADER = 16  # kind: u64, payload length: u64 (little endian)
_END, _STORE_INFO, _CHUNK, _ACTIVATE = 0, 1, 2, 3
_STORE_KINDS = {1: "recording", 2: "blueprint"}


def check_recording_path(path: str | Path) -> Path:
    """``path`` if it names an .rrd file; one-line errors for a missing path, a folder, another file."""
    p = Path(path)
    if not p.exists():
        raise RecordingNotFoundError(f"no such recording: {p} (expected an .rrd file)")
    if p.is_dir():
        raise NotARecordingError(f"{p}: expected an .rrd file, found a directory")
    try:
        with p.open("rb") as f:
            head = f.read(len(MAGIC))
    except OSError as exc:
        raise NotARecordingError(f"{p}: cannot be read ({exc.strerror or exc})") from exc
    if head != MAGIC:
        found = "an empty file" if not head else f"a file starting with {head!r}"
        raise NotARecordingError(f"{p}: expected a Rerun recording (an .rrd file starting with {MAGIC!r}), "
                                 f"found {found}")
    return p


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    value = shift = 0
    while pos < len(buf):
        b = buf[pos]
        value |= (b & 0x7F) << shift
        pos += 1
        if not b & 0x80:
            return value, pos
        shift += 7
    raise IndexError


def _store_of(payload_head: bytes) -> str | None:
    """Store kind of a chunk message: its protobuf opens with store_id {kind, ...}."""
    try:
        if payload_head[0] != 0x0A:  # field 1, length-delimited: store_id
            return None
        _, pos = _varint(payload_head, 1)
        if payload_head[pos] != 0x08:  # field 1 of StoreId, varint: kind
            return None
        kind, _ = _varint(payload_head, pos + 1)
    except IndexError:
        return None
    return _STORE_KINDS.get(kind)


def _walk(f: BinaryIO, size: int) -> tuple[list[_Frame], Damage | None]:
    """The message frames up to the end marker or the first cut-off / malformed one."""
    frames: list[_Frame] = []
    off = _FILE_HEADER
    if size < _FILE_HEADER:
        return frames, Damage(0, size, f"truncated at byte {size}, inside the {_FILE_HEADER}-byte file header")
    while off < size:
        f.seek(off)
        head = f.read(_FRAME_HEADER)
        if head[:4] == MAGIC and len(head) >= _FILE_HEADER:  # a concatenated stream: skip its header
            off += _FILE_HEADER
            continue
        if len(head) < _FRAME_HEADER:
            return frames, Damage(off, size, f"truncated at byte {size}, inside the header of the message "
                                             f"at byte {off}")
        kind, length = struct.unpack("<QQ", head)
        if kind > _ACTIVATE:
            return frames, Damage(off, size, f"garbage at byte {off}: a message header of unknown kind {kind}")
        if length > size:
            return frames, Damage(off, size, f"garbage at byte {off}: a message header claims {length} bytes, "
                                             f"more than the whole file")
        if off + _FRAME_HEADER + length > size:
            what = "the footer (an index only: every message before it is complete)" if kind == _END else "the message"
            return frames, Damage(off, size, f"truncated at byte {size}, inside {what} at byte {off} that needs "
                                             f"{_FRAME_HEADER + length} bytes")
        store = _store_of(f.read(min(length, 64))) if kind == _CHUNK else None
        frames.append(_Frame(off, int(kind), int(length), store))
        off += _FRAME_HEADER + length
        if kind == _END:
            break  # what follows is the footer's manifest
    return frames, None


def _stream(path: Path) -> list[Any]:
    # A file without a footer is legal (the legacy layout): no warning for it.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return list(rr.chunk.RrdReader(path).stream())


def _recording_chunks(frames: list[_Frame]) -> list[_Frame]:
    return [fr for fr in frames if fr.kind == _CHUNK and fr.store != "blueprint"]


def _salvage(p: Path, size: int, frames: list[_Frame], damage: Damage | None,
             first_error: str) -> tuple[list[Any], Damage]:
    """Chunks of the readable prefix of a damaged file, and where it stops being readable."""
    body = [fr for fr in frames if fr.kind != _END]
    rec_chunks = _recording_chunks(body)
    if damage is None and not rec_chunks:
        raise NotARecordingError(f"{p}: expected the chunks of a run, found no recording in the file ({first_error})")
    stop = body[-1].end if body else _FILE_HEADER
    chunks: list[Any] = []
    with tempfile.TemporaryDirectory(prefix="rrd-salvage-") as tmp_dir:
        tmp = Path(tmp_dir) / "prefix.rrd"
        with p.open("rb") as src, tmp.open("wb") as out:
            _copy(src, out, stop)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                for ch in rr.chunk.RrdReader(tmp).stream():
                    chunks.append(ch)
        except Exception as exc:  # the bindings raise plain RuntimeError/ValueError
            if len(chunks) < len(rec_chunks):
                bad = rec_chunks[len(chunks)]
                return chunks, Damage(bad.offset, size, f"unreadable chunk at byte {bad.offset} of {size}: "
                                                        f"{_clean(exc, tmp)}")
            if damage is None:
                return chunks, Damage(stop, size, f"unreadable at byte {stop} of {size}: {_clean(exc, tmp)}")
    if damage is not None:
        return chunks, damage
    if len(chunks) < len(rec_chunks):
        bad = rec_chunks[len(chunks)]
        return chunks, Damage(bad.offset, size, f"the reader stops at the chunk at byte {bad.offset} of {size}")
    end = next((fr.offset for fr in frames if fr.kind == _END), stop)  # every chunk read: the footer failed
    return chunks, Damage(end, size, f"unreadable footer at byte {end} of {size}: {first_error}")


def _copy(src: BinaryIO, dst: BinaryIO, n: int) -> None:
    while n > 0:
        buf = src.read(min(n, 1 << 20))
        if not buf:
            break
        dst.write(buf)
        n -= len(buf)


def _clean(exc: Exception, path: Path) -> str:
    """The bindings' message without their 'Failed to read RRD file at <path>:' prefix."""
    return str(exc).replace(f"Failed to read RRD file at {path}: ", "").strip()


@dataclass
class _Loaded:
    path: Path
    entities: dict[str, _Entity]
    damage: Damage | None


def _read(path: str | Path) -> _Loaded:
    p = check_recording_path(path)
    size = p.stat().st_size
    # The frame walk comes first: rerun 0.41 ends a stream *silently* (an ERROR log
    # line, no exception) at a message header that is garbage.
    with p.open("rb") as f:
        frames, damage = _walk(f, size)
    first_error = ""
    if damage is None:
        try:
            chunks = _stream(p)
        except Exception as exc:  # corrupt inside a message: keep what is readable
            first_error = _clean(exc, p)
        else:
            expected = len(_recording_chunks(frames))
            if len(chunks) == expected:
                return _index(p, chunks, None)
            first_error = f"the reader returned {len(chunks)} of {expected} chunks"
    chunks, damage = _salvage(p, size, frames, damage, first_error)
    return _index(p, chunks, damage)


def _index(p: Path, chunks: list[Any], damage: Damage | None) -> _Loaded:
    out: dict[str, _Entity] = defaultdict(_Entity)
    for ch in chunks:
        ent = out[ch.entity_path]
        batch = ch.to_record_batch()
        if ch.is_static:
            ent.static.append(batch)
            ent.static_rows += batch.num_rows
        elif TIMELINE in batch.schema.names:
            t = batch.column(TIMELINE).cast(pa.int64()).to_numpy(zero_copy_only=False)
            ent.temporal.append((t, batch))
            ent.rows += batch.num_rows
        else:
            ent.rows += batch.num_rows  # another timeline only: counted, not read
    return _Loaded(p, dict(out), damage)


def _damaged_error(loaded: _Loaded) -> DamagedRecordingError:
    return DamagedRecordingError(f"{loaded.path} is damaged ({loaded.damage}); read_table() or "
                                 f"`consensus export` recover the readable part")


def _load(path: str | Path, salvage: bool = False) -> dict[str, _Entity]:
    loaded = _read(path)
    if loaded.damage is not None and not salvage:
        raise _damaged_error(loaded)
    return loaded.entities


def _static_value(ent: _Entity | None, column: str) -> Any:
    """Last logged static value of ``column`` (a one-element list unwrapped).

    "Last" by row id, as the viewer decides: the batcher may write a later
    static chunk before an earlier one.
    """
    if ent is None:
        return None
    value, newest = None, b""
    for b in ent.static:
        if column in b.schema.names:
            row_ids = b.column(_ROW_ID).to_pylist() if _ROW_ID in b.schema.names else [b""] * b.num_rows
            for rid, v in zip(row_ids, b.column(column).to_pylist()):
                if v is not None and bytes(rid or b"") >= newest:
                    value, newest = v, bytes(rid or b"")
    if isinstance(value, list) and len(value) == 1:
        return value[0]
    return value


def _scalars(ent: _Entity | None) -> tuple[np.ndarray, np.ndarray]:
    """(t_ns (K,), values (K, m)) of a Scalars entity, sorted by time; m = 0 if empty."""
    ts: list[np.ndarray] = []
    vs: list[np.ndarray] = []
    m = 0
    for t, b in ent.temporal if ent else []:
        if _SCALARS not in b.schema.names:
            continue
        col = b.column(_SCALARS)
        valid = np.asarray(col.is_valid().to_numpy(zero_copy_only=False), dtype=bool)
        if not valid.any():
            continue
        col = col.filter(pa.array(valid))
        lengths = col.value_lengths().to_numpy(zero_copy_only=False)
        width = int(lengths.max())
        if not np.all(lengths == width):
            raise ConsensusError("a Scalars entity changes its number of values over time")
        m = m or width
        flat = col.flatten().to_numpy(zero_copy_only=False).astype(float)
        ts.append(t[valid])
        vs.append(flat.reshape(-1, width))
    if not ts:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 0))
    t_all = np.concatenate(ts)
    v_all = np.concatenate(vs)
    order = np.argsort(t_all, kind="stable")
    return t_all[order], v_all[order]


def _align(t_base: np.ndarray, t: np.ndarray, v: np.ndarray, m: int) -> np.ndarray:
    """Values of (t, v) at the times t_base (exact ns match, last write wins), else NaN."""
    out = np.full((t_base.shape[0], m), np.nan)
    if t.size == 0 or v.shape[1] == 0:
        return out
    # keep the last occurrence of each time
    rev_t = t[::-1]
    uniq, idx = np.unique(rev_t, return_index=True)
    vals = v[::-1][idx]
    pos = np.searchsorted(uniq, t_base)
    pos_c = np.clip(pos, 0, len(uniq) - 1)
    hit = uniq[pos_c] == t_base
    width = min(m, vals.shape[1])
    out[hit, :width] = vals[pos_c[hit], :width]
    return out


def _agent_ids(data: dict[str, _Entity]) -> list[int]:
    ids = {int(mt.group(1)) for path in data if (mt := _AGENT_RE.match(path))}
    return sorted(ids)


# --------------------------------------------------------------------------- public readers


@dataclass(frozen=True)
class ReadbackResult:
    """The tidy table of a recording and whether it is all of it.

    ``rows_per_agent`` and ``t_last`` cover every agent the recording names
    (0 rows and no t for an agent with nothing readable).  ``warning`` is one
    line for a human when ``damaged``, else None.
    """

    path: Path
    table: Table
    damage: Damage | None
    rows_per_agent: Mapping[int, int]
    t_last: Mapping[int, float | None]
    warning: str | None

    @property
    def damaged(self) -> bool:
        return self.damage is not None

    @property
    def n_rows(self) -> int:
        return len(self.table["t"])


def _t_max(ent: _Entity | None) -> int | None:
    t, _ = _scalars(ent)
    return int(t.max()) if t.size else None


def _logs_v(data: dict[str, _Entity], aid: int) -> bool | None:
    """Whether agent ``aid`` logs V and gamma: seen, or known from its report; None if unknown."""
    sim = f"{SIMULATION}/agent_{aid}"
    if f"{sim}/V" in data or f"{sim}/gamma" in data:
        return True
    controller = _static_value(data.get(f"{REPORTS}/agent_{aid}"), "controller")
    return logs_simulation_function(controller) if controller else None


def _agent_cut(data: dict[str, _Entity], aid: int, v_default: bool) -> int | None:
    """Last t (ns) up to which every series of agent ``aid`` was read; None if one is missing.

    Used on salvaged data only: the writer sends each series in time order, so
    a file prefix holds every row of a series up to its last one read.  The
    static data (reports, so the controller) may come after the damage; without
    them an agent without V rows is taken to log V when another agent does
    (``v_default``): one run, one kind of controller, mostly.
    """
    series = [f"{base}/agent_{aid}" for base in (OUTPUTS, ABSTRACTION, ERROR, TRACKING, INPUT)]
    logs_v = _logs_v(data, aid)
    if logs_v or (logs_v is None and v_default):
        series += [f"{SIMULATION}/agent_{aid}/V", f"{SIMULATION}/agent_{aid}/gamma"]
    lasts = [_t_max(data.get(e)) for e in series]
    return None if any(x is None for x in lasts) else min(lasts)  # type: ignore[type-var]


def _trajectories(data: dict[str, _Entity], salvaged: bool) -> Table:
    cols: dict[str, list[np.ndarray]] = {c: [] for c in TRAJECTORY_COLUMNS}
    v_default = any(_logs_v(data, aid) for aid in _agent_ids(data))
    for aid in _agent_ids(data):
        t, Y = _scalars(data.get(f"{OUTPUTS}/agent_{aid}"))
        if salvaged:
            cut = _agent_cut(data, aid, v_default)
            keep = t <= cut if cut is not None else np.zeros(t.shape, dtype=bool)
            t, Y = t[keep], Y[keep]
        if t.size == 0:
            continue
        m = Y.shape[1]

        def aligned(entity: str, width: int, _t: np.ndarray = t) -> np.ndarray:
            tt, vv = _scalars(data.get(entity))
            return _align(_t, tt, vv, width)

        Z = aligned(f"{ABSTRACTION}/agent_{aid}", m)
        E = aligned(f"{ERROR}/agent_{aid}", m)
        TR = aligned(f"{TRACKING}/agent_{aid}", m)
        U = aligned(f"{INPUT}/agent_{aid}", m)
        V = aligned(f"{SIMULATION}/agent_{aid}/V", 1)[:, 0]
        G = aligned(f"{SIMULATION}/agent_{aid}/gamma", 1)[:, 0]
        for c in range(m):
            cols["t"].append(t / 1e9)
            cols["agent"].append(np.full(t.shape, aid, dtype=np.int64))
            cols["channel"].append(np.full(t.shape, c + 1, dtype=np.int64))
            cols["y"].append(Y[:, c])
            cols["z"].append(Z[:, c])
            cols["e"].append(E[:, c])
            cols["track_error"].append(TR[:, c])
            cols["u"].append(U[:, c])
            cols["V"].append(V)
            cols["gamma_v"].append(G)
    if not cols["t"]:
        return empty_table()
    table = {c: np.concatenate(v) for c, v in cols.items()}
    order = np.lexsort((table["t"], table["channel"], table["agent"]))
    return {c: v[order] for c, v in table.items()}


def _declared_agents(data: dict[str, _Entity]) -> list[int]:
    reports = {int(mt.group(1)) for p in data if (mt := re.match(rf"^{REPORTS}/agent_(\d+)$", p))}
    return sorted(reports | set(_agent_ids(data)))


def _range(values: list[int]) -> str:
    lo, hi = min(values), max(values)
    return f"{lo}" if lo == hi else f"{lo} to {hi}"


def _ids_text(ids: list[int]) -> str:
    """1, 2, 3, 5 -> '1-3, 5'."""
    runs: list[list[int]] = []
    for i in sorted(ids):
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs)


def _salvage_warning(loaded: _Loaded, rows: Mapping[int, int], steps: Mapping[int, int],
                     t_last: Mapping[int, float | None]) -> str:
    head = f"{loaded.path} is damaged ({loaded.damage})"
    with_rows = [a for a in rows if rows[a] > 0]
    if not with_rows:
        return f"{head}: no agent rows are readable before the damage"
    n_agents = _static_value(loaded.entities.get(RUN), "n_agents")
    total = max(len(rows), int(n_agents) if n_agents is not None else 0)
    r = [rows[a] for a in with_rows]
    n = [steps[a] for a in with_rows]
    ts = {a: float(t_last[a]) for a in with_rows}  # type: ignore[arg-type]
    lo, hi = min(ts.values()), max(ts.values())
    t_text = f"t = {lo:g}" if lo == hi else f"t = {lo:g} (agent {min(ts, key=ts.__getitem__)}) to {hi:g}"
    msg = f"{head}: recovered {_range(r)} rows per agent"
    if r != n:
        msg += f" ({_range(n)} steps)"
    if len(with_rows) < total:
        msg += f" for agent{'s' if len(with_rows) > 1 else ''} {_ids_text(with_rows)}"
        msg += f" of {total}" if n_agents is not None else f" (none for {_ids_text([a for a in rows if not rows[a]])})"
    return msg + f" up to {t_text}"


def read_table(path: str | Path) -> ReadbackResult:
    """The tidy per-step table, salvaged from a damaged file (see the module docstring).

    Sorted by (agent, channel, t).  Never raises for damage; raises
    ``ConsensusError`` only when the path is not a recording at all.
    """
    loaded = _read(path)
    data = loaded.entities
    table = _trajectories(data, salvaged=loaded.damage is not None)
    rows: dict[int, int] = {}
    steps: dict[int, int] = {}
    t_last: dict[int, float | None] = {}
    for aid in _declared_agents(data):
        sel = table["agent"] == aid
        rows[aid] = int(sel.sum())
        steps[aid] = int(np.unique(table["t"][sel]).size)
        t_last[aid] = float(table["t"][sel].max()) if rows[aid] else None
    warning = _salvage_warning(loaded, rows, steps, t_last) if loaded.damage is not None else None
    return ReadbackResult(path=loaded.path, table=table, damage=loaded.damage, rows_per_agent=rows,
                          t_last=t_last, warning=warning)


def read_trajectories(path: str | Path, *, salvage: bool = False) -> Table:
    """The tidy per-step table, sorted by (agent, channel, t).

    A damaged file raises ``DamagedRecordingError`` unless ``salvage`` (then the
    readable prefix, as ``read_table(path).table``).
    """
    result = read_table(path)
    if result.damaged and not salvage:
        raise DamagedRecordingError(f"{result.warning}; pass salvage=True (or use read_table) to use it")
    return result.table


def read_network(path: str | Path, *, salvage: bool = False) -> dict[str, np.ndarray]:
    """Network-wide series: ``t``, ``max_abs_error``, ``sum_drift`` (NaN where absent)."""
    data = _load(path, salvage)
    t, mx = _scalars(data.get(NET_MAX_ERROR))
    td, dr = _scalars(data.get(NET_SUM_DRIFT))
    base = np.union1d(t, td)
    return {
        "t": base / 1e9,
        "max_abs_error": _align(base, t, mx, 1)[:, 0],
        "sum_drift": _align(base, td, dr, 1)[:, 0],
    }


def read_graph_log(path: str | Path, *, salvage: bool = False) -> list[tuple[float, str, list[tuple[int, int, float]]]]:
    """Every logged graph: ``(t, label, [(j, i, a_ij), ...])`` in time order."""
    ent = _load(path, salvage).get(GRAPH)
    out: list[tuple[int, int, str, list[tuple[int, int, float]]]] = []
    seq = 0
    for t, b in ent.temporal if ent else []:
        rows = b.to_pylist()
        for k, row in enumerate(rows):
            label = row.get("graph_label")
            edges_raw = row.get("GraphEdges:edges")
            if label is None and edges_raw is None:
                continue  # a row holding something else
            label = label[0] if isinstance(label, list) and label else (label or "")
            src, dst, w = row.get("edge_src"), row.get("edge_dst"), row.get("edge_weight")
            if src is not None and dst is not None and w is not None and len(src) == len(dst) == len(w):
                edges = [(int(j), int(i), float(a)) for j, i, a in zip(src, dst, w)]
            else:
                # Written without weights (or with none at all): keep the arrows.
                edges = [(int(e["first"]), int(e["second"]), math.nan) for e in edges_raw or []]
            out.append((int(t[k]), seq, str(label), edges))
            seq += 1
    out.sort(key=lambda r: (r[0], r[1]))
    return [(tn / 1e9, label, edges) for tn, _, label, edges in out]


def read_events(path: str | Path, *, salvage: bool = False) -> list[tuple[float, str, str]]:
    """Run events ``(t, level, text)`` in time order."""
    ent = _load(path, salvage).get(EVENTS)
    out: list[tuple[int, int, str, str]] = []
    seq = 0
    for t, b in ent.temporal if ent else []:
        if "TextLog:text" not in b.schema.names:
            continue
        texts = b.column("TextLog:text").to_pylist()
        levels = b.column("TextLog:level").to_pylist() if "TextLog:level" in b.schema.names else [None] * len(texts)
        for k, (txt, lvl) in enumerate(zip(texts, levels)):
            if txt is None:
                continue
            out.append((int(t[k]), seq, (lvl or ["INFO"])[0], txt[0]))
            seq += 1
    out.sort(key=lambda r: (r[0], r[1]))
    return [(tn / 1e9, lvl, txt) for tn, _, lvl, txt in out]


def read_switches(path: str | Path, *, salvage: bool = False) -> list[tuple[float, str]]:
    """Every switch marked with ``Recording.log_switch``: ``(t, name of the new graph)`` in time order."""
    ent = _load(path, salvage).get(SWITCHES)
    out: list[tuple[int, int, str]] = []
    seq = 0
    for t, b in ent.temporal if ent else []:
        if "to_graph" not in b.schema.names:
            continue
        for k, name in enumerate(b.column("to_graph").to_pylist()):
            if name is None:
                continue
            out.append((int(t[k]), seq, name[0] if isinstance(name, list) else name))
            seq += 1
    out.sort(key=lambda r: (r[0], r[1]))
    return [(tn / 1e9, name) for tn, _, name in out]


def read_agents(path: str | Path, *, salvage: bool = False) -> list[dict[str, Any]]:
    """Static facts per agent: id, name, m, controller, report, colors [(r, g, b), ...]."""
    data = _load(path, salvage)
    agents = []
    for aid in _declared_agents(data):
        rep = data.get(f"{REPORTS}/agent_{aid}")
        packed = _static_value(data.get(f"{OUTPUTS}/agent_{aid}"), "SeriesLines:colors")
        if packed is not None and not isinstance(packed, list):
            packed = [packed]
        colors = [((c >> 24) & 255, (c >> 16) & 255, (c >> 8) & 255) for c in packed or []]
        m = _static_value(rep, "m")
        agents.append(
            {
                "id": aid,
                "name": _static_value(rep, "name") or f"agent {aid}",
                "m": int(m) if m is not None else None,
                "controller": _static_value(rep, "controller"),
                "report": _static_value(rep, "report"),
                "colors": colors,
            }
        )
    return agents


def read_run_info(path: str | Path, *, salvage: bool = False) -> dict[str, Any]:
    """Static run facts: run_id, scenario, average (np.ndarray), average_label, n_agents."""
    ent = _load(path, salvage).get(RUN)
    avg = _static_value(ent, "average")
    if avg is not None and not isinstance(avg, list):
        avg = [avg]
    n = _static_value(ent, "n_agents")
    return {
        "run_id": _static_value(ent, "run_id"),
        "scenario": _static_value(ent, "scenario"),
        "average": np.asarray(avg if avg is not None else [], dtype=float),
        "average_label": _static_value(ent, "average_label"),
        "n_agents": int(n) if n is not None else None,
    }


def has_blueprint(path: str | Path) -> bool:
    """Whether the file embeds a (default) blueprint."""
    p = check_recording_path(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return len(rr.chunk.RrdReader(p).blueprints()) > 0
    except Exception as exc:  # the bindings raise plain RuntimeError
        raise DamagedRecordingError(f"{p} is damaged: {_clean(exc, p)}") from exc


def entity_row_counts(path: str | Path, *, include_static: bool = False, salvage: bool = False) -> dict[str, int]:
    """Rows per entity path on the timelines (plus static rows if asked).

    Entities that hold only static data appear only with ``include_static``.
    """
    counts = {}
    for p, ent in _load(path, salvage).items():
        n = ent.rows + (ent.static_rows if include_static else 0)
        if ent.rows or include_static:
            counts[p] = n
    return counts


# --------------------------------------------------------------------------- export


@dataclass(frozen=True)
class ExportResult:
    """What ``export`` wrote, from what."""

    readback: ReadbackResult
    written: tuple[Path, ...]

    @property
    def warning(self) -> str | None:
        return self.readback.warning

    @property
    def exit_code(self) -> int:
        """0 for a complete recording, ``EXIT_DAMAGED`` when written from a salvaged one."""
        return EXIT_DAMAGED if self.readback.damaged else ExitCode.OK


def check_outputs(recordings: list[str | Path], outputs: list[tuple[str | Path, str]]) -> None:
    """Every output really writable (``system.outputs``), none twice, none a recording that is to be read.

    Checked before anything is read; every problem at once.
    """
    raise_if(output_problems([Output(out, what) for out, what in outputs],
                             inputs={r: "the recording that is to be read" for r in recordings}), ConsensusError)


def export(recording: str | Path, *, csv: str | Path | None = None,
           parquet: str | Path | None = None) -> ExportResult:
    """``consensus export``: the tidy table as CSV and/or Parquet, salvaged from a damaged file.

    The output paths are checked before the recording is read.  Raises
    ``ConsensusError`` when there is nothing to write (no output asked for, or a
    damaged file with no readable row).
    """
    outputs = [(o, what) for o, what in ((csv, "--csv"), (parquet, "--parquet")) if o]
    if not outputs:
        raise ConsensusError("consensus export: give --csv FILE and/or --parquet FILE")
    check_outputs([recording], outputs)
    result = read_table(recording)
    if result.damaged and result.n_rows == 0:
        raise DamagedRecordingError(f"{result.warning}: nothing written")
    written = []
    for out, what, write in ((csv, "--csv", write_csv), (parquet, "--parquet", write_parquet)):
        if not out:
            continue
        try:
            written.append(write(result.table, out))
        except OSError as exc:  # tried before, so only what changed since (a full disk): one line all the same
            raise ConsensusError(f"{what} {out}: writing it failed ({exc.strerror or exc})") from None
    return ExportResult(readback=result, written=tuple(written))


def export_csv(path: str | Path, out_csv: str | Path) -> Path:
    """Write the tidy trajectory table as CSV (``viewer.table.write_csv``); a damaged file raises."""
    check_outputs([path], [(out_csv, "CSV output")])
    return write_csv(read_trajectories(path), out_csv)


def export_parquet(path: str | Path, out: str | Path) -> Path:
    """Write the tidy trajectory table as Parquet; a damaged file raises."""
    check_outputs([path], [(out, "Parquet output")])
    return write_parquet(read_trajectories(path), out)


__all__ = [
    "TRAJECTORY_COLUMNS",
    "EXIT_DAMAGED",
    "RecordingNotFoundError",
    "NotARecordingError",
    "DamagedRecordingError",
    "Damage",
    "ReadbackResult",
    "ExportResult",
    "read_table",
    "read_trajectories",
    "read_network",
    "read_graph_log",
    "read_events",
    "read_switches",
    "read_agents",
    "read_run_info",
    "has_blueprint",
    "entity_row_counts",
    "check_recording_path",
    "check_outputs",
    "export",
    "export_csv",
    "export_parquet",
]
