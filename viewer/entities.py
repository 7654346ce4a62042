"""The recording schema: where each quantity of a run lives in the .rrd.

Shared by the writer (``recording.py``), the default layout (``blueprint.py``)
and the reader (``readback.py``), so none of them imports another for a name.
No rerun import: this is plain data.

Everything is on one timeline, ``sim_time`` (a *duration*, seconds).  Entity
paths put the quantity first, then the agent, so that one view can take
``/<quantity>/**`` whatever the number of agents:

==========================================  =====================================================
``/run``                                    static: run summary (TextDocument + values)
``/reports/agent_<i>``                      static: design report, controller kind, m
``/outputs/agent_<i>``                      y_i           (Scalars, m values per row)
``/outputs/average``                        the target average (constant reference)
``/outputs/target/agent_<i>``               open membership: the average of agent i's component then
``/abstraction/agent_<i>``                  z_i
``/error/agent_<i>``                        e_i = y_i - average (signed)
``/log10_abs_error/agent_<i>``              log10 |e_i|   (see "log scale" below)
``/tracking_error/agent_<i>``               |y_i - z_i|
``/input/agent_<i>``                        u_i
``/simulation_function/agent_<i>/V``        V_i of Lemma lem:ab:integrator (state feedback)
``/simulation_function/agent_<i>/gamma``    gamma(|v_i|), its ISS gain
``/log10_simulation_function/agent_<i>/…``  log10 of both (V_i(0) dwarfs the rest on a linear axis)
``/network/max_abs_error``                  max_i |e_i|
``/network/log10_max_abs_error``            log10 max_i |e_i|
``/network/sum_drift``                      sum_i w_i z_i(t) - sum_i w_i z_i(0)
``/network/log10_abs_sum_drift``            log10 of its absolute value (round-off level)
``/switches/outputs``                       a vertical mark at every graph switch, per plot:
``/switches/error``                         rows (t, low), (t, high), (t, NaN) draw a segment
``/switches/log10_error``                   spanning the plot; NaN ends it
``/graph``                                  GraphNodes (agents + a caption node) + GraphEdges +
                                            the weights as values
``/graph_info``                             TextDocument: the active graph as a table
``/events``                                 TextLog: start, switch, faults, end
==========================================  =====================================================

Log scale: rerun 0.41's ``TimeSeriesView`` has no logarithmic axis
(``ScalarAxis`` only offers ``range`` and ``zoom_lock``; upstream issue
rerun-io/rerun#6773 is open), so the recording also logs ``log10 |x|`` as
separate, explicitly named series.  ``|x| = 0`` is clamped to
``10**LOG10_FLOOR`` so the series never holds ``-inf``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TIMELINE = "sim_time"
RUN = "/run"
REPORTS = "/reports"
OUTPUTS = "/outputs"
AVERAGE = "/outputs/average"
TARGET = "/outputs/target"  # open membership: agent_<i> is the average of its component then
ABSTRACTION = "/abstraction"
ERROR = "/error"
LOG10_ERROR = "/log10_abs_error"
TRACKING = "/tracking_error"
INPUT = "/input"
SIMULATION = "/simulation_function"
LOG10_SIMULATION = "/log10_simulation_function"
NETWORK = "/network"
NET_MAX_ERROR = "/network/max_abs_error"
NET_LOG10_MAX_ERROR = "/network/log10_max_abs_error"
NET_SUM_DRIFT = "/network/sum_drift"
NET_LOG10_SUM_DRIFT = "/network/log10_abs_sum_drift"
#: timing async: the mass sent and not yet taken in, (sum w_i z_i(0) - sum w_i z_i) / sum w_i |z_i(0)| (0 after the flush)
NET_IN_FLIGHT = "/network/mass_in_flight"
NET_LOG10_IN_FLIGHT = "/network/log10_abs_mass_in_flight"
SWITCHES = "/switches"
SWITCH_ON_OUTPUTS = "/switches/outputs"
SWITCH_ON_ERROR = "/switches/error"
SWITCH_ON_LOG10_ERROR = "/switches/log10_error"
GRAPH = "/graph"
GRAPH_INFO = "/graph_info"
EVENTS = "/events"

#: Node id of the caption (the active graph's name) among the agents' nodes in /graph.
GRAPH_CAPTION_NODE = "graph"
GRAPH_RADIUS = 100.0  # smallest radius of the nodes' circle (graph view units)
GRAPH_CAPTION_OFFSET = 55.0  # the caption sits this far above the circle

#: log10 of the smallest |x| shown; exact zeros land here instead of -inf.
LOG10_FLOOR = -16.0

CONTROLLERS = ("state", "output", "static")


@dataclass(frozen=True)
class AgentInfo:
    """Static facts about one agent, known before the run starts."""

    id: int  # 1..N
    name: str  # "agent 1"
    m: int  # number of outputs (1 = SISO; MIMO channels are separate series)
    controller: str  # "state" | "output" | "static"
    report: str  # multi-line design report text


def agent_entity(base: str, agent_id: int) -> str:
    """Entity path of one agent under a quantity, e.g. ``/outputs/agent_3``."""
    return f"{base}/agent_{agent_id}"


def graph_radius(n: int) -> float:
    """Circle radius that keeps neighbouring nodes about 60 units apart."""
    return max(GRAPH_RADIUS, 60.0 * n / (2 * math.pi))


def circle_positions(n: int, radius: float | None = None) -> np.ndarray:
    """Node positions on a circle: agent 1 at the top, then clockwise (y points down)."""
    radius = graph_radius(n) if radius is None else radius
    k = np.arange(n)
    theta = -math.pi / 2 + 2 * math.pi * k / max(n, 1)
    return np.stack([radius * np.cos(theta), radius * np.sin(theta)], axis=1)


def caption_position(n: int) -> tuple[float, float]:
    """Where the caption node goes: centred above the circle of ``n`` agents."""
    return (0.0, -(graph_radius(n) + GRAPH_CAPTION_OFFSET))
