"""The tidy trajectory table: one schema for ``consensus simulate --csv`` and ``consensus export``.

One row per (agent, output channel, step), sorted by agent, then channel, then t:

==============  =====  ==========================================================
column          type   meaning (units)
==============  =====  ==========================================================
``t``           float  time in s, on the recording's 1 ns grid: round(k h 1e9) / 1e9
``agent``       int    agent id as in the scenario
``channel``     int    output channel, 1-based (channel c holds y_c, z_c, e_c, u_c)
``y``           float  output y_i,c (the plant's output units)
``z``           float  abstraction state z_i,c (output units)
``e``           float  y_i,c - target_c (output units; target Ave(y(0)) or weighted)
``track_error`` float  |y_i,c - z_i,c| (output units)
``u``           float  plant input u_i,c (the plant's input units)
``V``           float  simulation function V_i of lem:ab:integrator (per agent, the
                       same on every channel row); NaN where not logged
``gamma_v``     float  gamma(|v_i|), its ISS gain; NaN where not logged
==============  =====  ==========================================================

Missing values are NaN (``nan`` in CSV).  V and gamma(|v|) are logged by the
agents whose controller has a simulation function (``logs_simulation_function``),
NaN for the others.  CSV floats are written as ``repr`` (the shortest string
that reads back to the same double), so a CSV round trip is exact.

This module needs only numpy (pyarrow for Parquet), so ``consensus simulate``
stays light.
"""
from __future__ import annotations

import csv
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from agent_runtime.core.errors import ConsensusError
from agent_runtime.system.files import replacing

if TYPE_CHECKING:  # only attributes are used: no scipy import for the CLI
    from agent_runtime.core.control_law import LocalDynamics
    from agent_runtime.core.network import NetworkResult


@dataclass(frozen=True)
class Column:
    """One column of the tidy table."""

    name: str
    dtype: str  # "int" | "float"
    unit: str
    meaning: str


SCHEMA: tuple[Column, ...] = (
    Column("t", "float", "s", "time on the recording's 1 ns grid"),
    Column("agent", "int", "", "agent id"),
    Column("channel", "int", "", "output channel, 1-based"),
    Column("y", "float", "output", "output y"),
    Column("z", "float", "output", "abstraction state z"),
    Column("e", "float", "output", "y - target"),
    Column("track_error", "float", "output", "|y - z|"),
    Column("u", "float", "input", "plant input u"),
    Column("V", "float", "", "simulation function V (lem:ab:integrator), NaN if not logged"),
    Column("gamma_v", "float", "", "gamma(|v|), NaN if not logged"),
)
COLUMNS: tuple[str, ...] = tuple(c.name for c in SCHEMA)
INT_COLUMNS = frozenset(c.name for c in SCHEMA if c.dtype == "int")

Table = dict[str, np.ndarray]


def logs_simulation_function(controller: str) -> bool:
    """Whether an agent under ``controller`` sends V and gamma(|v|) with its telemetry.

    Mirrors ``agent._TelemetryBuffer``: every controller but the observer-based
    ctr:output (whose V would need the unmeasured x) sends them.
    """
    return controller != "output"


def time_grid(t: np.ndarray) -> np.ndarray:
    """Seconds as the recording stores and reads them back: integer ns, divided by 1e9."""
    return np.rint(np.asarray(t, dtype=float) * 1e9).astype(np.int64) / 1e9


def empty_table() -> Table:
    return {c: np.zeros(0, dtype=np.int64 if c in INT_COLUMNS else float) for c in COLUMNS}


def sort_table(table: Mapping[str, np.ndarray]) -> Table:
    """Rows ordered by (agent, channel, t), columns in schema order."""
    order = np.lexsort((table["t"], table["channel"], table["agent"]))
    return {c: np.asarray(table[c])[order] for c in COLUMNS}


def check_table(table: Mapping[str, np.ndarray]) -> None:
    """Every schema column present, one length for all."""
    problems = [f"column {c!r} is missing" for c in COLUMNS if c not in table]
    lengths = {c: len(table[c]) for c in COLUMNS if c in table}
    if len(set(lengths.values())) > 1:
        problems.append(f"columns have different lengths: {lengths}")
    if problems:
        raise ConsensusError(problems, header="not a tidy trajectory table")


def reference_table(result: NetworkResult, dynamics: Mapping[int, LocalDynamics]) -> Table:
    """The tidy table of an in-process reference run, exactly as a recording of that run reads back.

    ``dynamics`` is the mapping given to ``network.simulate``; V and gamma(|v|)
    come from ``LocalDynamics.simulation_value`` / ``gain_of`` at the step
    points (state ``states[i][k]``, consensus input ``v[k]``), like the agents
    compute them.
    """
    k = len(result.t)
    t = time_grid(result.t)
    m = result.y.shape[2]
    parts: dict[str, list[np.ndarray]] = {c: [] for c in COLUMNS}
    e = result.error()
    for n, i in enumerate(result.ids):
        dyn = dynamics[i]
        if logs_simulation_function(dyn.controller):
            s = result.states[i]
            V = np.array([dyn.simulation_value(s[j]) for j in range(k)])
            G = np.array([dyn.gain_of(result.v[j, n]) for j in range(k)])
        else:
            V = G = np.full(k, np.nan)
        for c in range(m):
            y, z = result.y[:, n, c], result.z[:, n, c]
            parts["t"].append(t)
            parts["agent"].append(np.full(k, i, dtype=np.int64))
            parts["channel"].append(np.full(k, c + 1, dtype=np.int64))
            parts["y"].append(y)
            parts["z"].append(z)
            parts["e"].append(e[:, n, c])
            parts["track_error"].append(np.abs(y - z))
            parts["u"].append(result.u[:, n, c])
            parts["V"].append(V)
            parts["gamma_v"].append(G)
    if not parts["t"]:
        return empty_table()
    return sort_table({c: np.concatenate(v) for c, v in parts.items()})


# --------------------------------------------------------------------------- output files




def _rows(table: Mapping[str, np.ndarray]) -> Iterable[list[Any]]:
    cols = [table[c] for c in COLUMNS]
    kinds = [c in INT_COLUMNS for c in COLUMNS]
    for k in range(len(table["t"])):
        yield [int(col[k]) if is_int else repr(float(col[k])) for col, is_int in zip(cols, kinds)]


def write_csv(table: Mapping[str, np.ndarray], out: str | Path) -> Path:
    """The table as CSV: header ``COLUMNS``, floats in round-trip precision, NaN as ``nan``."""
    check_table(table)
    dest = Path(out)
    dest.parent.mkdir(parents=True, exist_ok=True)
    with replacing(dest) as tmp:  # a failed write never leaves half a table behind
        with tmp.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(COLUMNS)
            w.writerows(_rows(table))
    return dest


def write_parquet(table: Mapping[str, np.ndarray], out: str | Path) -> Path:
    """The table as Parquet: the schema's columns, int64 and float64."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    check_table(table)
    dest = Path(out)
    dest.parent.mkdir(parents=True, exist_ok=True)
    with replacing(dest) as tmp:
        pq.write_table(pa.table({c: np.asarray(table[c]) for c in COLUMNS}), str(tmp))
    return dest


def read_csv(path: str | Path) -> Table:
    """A CSV written by ``write_csv`` back as arrays (checks the header)."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows or tuple(rows[0]) != COLUMNS:
        found = rows[0] if rows else "an empty file"
        raise ConsensusError(f"{path}: expected the header {','.join(COLUMNS)}, found {found}")
    body = rows[1:]
    return {
        c: np.array([int(r[j]) if c in INT_COLUMNS else float(r[j]) for r in body],
                    dtype=np.int64 if c in INT_COLUMNS else float)
        for j, c in enumerate(COLUMNS)
    }


__all__ = [
    "Column",
    "SCHEMA",
    "COLUMNS",
    "Table",
    "logs_simulation_function",
    "time_grid",
    "empty_table",
    "sort_table",
    "check_table",
    "reference_table",
    "write_csv",
    "write_parquet",
    "read_csv",
]
