"""The default Rerun layout embedded in every recording (``rerun.blueprint``).

Opening an .rrd with no further clicks tells the convergence story:

* left, large: the outputs y_i with the average as a grey reference line, and
  next to it the errors on a log scale (``log10 |e_i|`` series, since rerun 0.41
  has no log axis; the signed e_i sit in a second tab); both carry a vertical
  mark at every switch of the communication graph;
* left, below: the abstraction states z_i, the tracking errors |y_i - z_i|,
  the inputs u_i and the simulation function V_i with gamma(|v_i|) on a log10
  scale (only when some agent runs state feedback; V_i(0) would flatten the
  rest of a linear plot);
* timing async: below, the mass in flight (sent, not yet taken in), 0 after the flush; each agent's rows
  at its own times k h_i on the one timeline;
* right: the communication graph with the agents on a circle in their
  colours and the active graph's name as a caption (scrub time to see which
  graph was active; the weights are in the next tab), the run events, and the
  run / per-agent design reports.

The drift of sum z (round-off by design) gets no panel: its largest value is a
line of the run report and its series stay in the file.  The time cursor
follows the newest data, so a finished file opens at its end and a live run
scrolls along.

Views select entities by quantity (``/outputs/**`` ...), so the layout does
not depend on the number of agents except for the report tabs.
"""
from __future__ import annotations

from collections.abc import Sequence

import rerun.blueprint as rrb
from rerun.blueprint.archetypes import TimeAxis
from rerun.encodings import TimeRange, TimeRangeBoundary

from .entities import (ABSTRACTION, ERROR, EVENTS, GRAPH, GRAPH_CAPTION_OFFSET, GRAPH_INFO, INPUT, LOG10_ERROR,
                       LOG10_SIMULATION, NET_IN_FLIGHT, NET_LOG10_IN_FLIGHT, NET_LOG10_MAX_ERROR, NET_MAX_ERROR,
                       OUTPUTS, REPORTS, RUN, SIMULATION, SWITCH_ON_ERROR, SWITCH_ON_LOG10_ERROR, SWITCH_ON_OUTPUTS,
                       TIMELINE, TRACKING, AgentInfo, agent_entity, graph_radius)

# Legends only where there is room; colours are the same everywhere, so the
# outputs' legend names every agent for all views.
_NO_LEGEND = rrb.PlotLegend(visible=False)
MAX_LEGEND_SERIES = 12


#: Room after t_final on the time axes, as a fraction of it: the last tick's label
#: ("+30s") is cut off at the plot's edge otherwise.
TIME_AXIS_MARGIN = 0.06


def _series(name: str, contents: list[str], *, legend: bool = False, axis_x: TimeAxis | None = None) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(
        name=name,
        origin="/",
        contents=contents,
        plot_legend=rrb.PlotLegend(corner="RightTop", visible=True) if legend else _NO_LEGEND,
        axis_x=axis_x,
    )


def _time_axis(t_final: float | None) -> TimeAxis | None:
    """The whole run, 0 .. t_final plus a margin; None (the viewer's default) when t_final is unknown."""
    if t_final is None or not t_final > 0:
        return None
    end = TimeRangeBoundary.absolute(seconds=float(t_final) * (1.0 + TIME_AXIS_MARGIN))
    return TimeAxis(view_range=TimeRange(start=TimeRangeBoundary.absolute(seconds=0.0), end=end))


def build_blueprint(agents: Sequence[AgentInfo], *, has_simulation_function: bool = True,
                    t_final: float | None = None, asynchronous: bool = False) -> rrb.Blueprint:
    """The default blueprint for a run with these agents (``t_final`` in seconds, if known).

    ``asynchronous`` (timing async): one more panel below, the mass in flight (what was sent and not yet
    taken in, relative to the sum): it is what the cumulative flows keep exact, and it is 0 after the flush.
    """
    ax = _time_axis(t_final)
    # A legend with dozens of entries would cover the plot; hover still names lines.
    n_series = sum(a.m for a in agents)
    outputs = _series("outputs y_i and the average (grey)", [f"{OUTPUTS}/**", SWITCH_ON_OUTPUTS],
                      legend=n_series <= MAX_LEGEND_SERIES, axis_x=ax)
    log_err = _series("log10 |e_i|  (white: max_i |e_i|)",
                      [f"{LOG10_ERROR}/**", NET_LOG10_MAX_ERROR, SWITCH_ON_LOG10_ERROR], axis_x=ax)
    lin_err = _series("e_i = y_i − average", [f"{ERROR}/**", NET_MAX_ERROR, SWITCH_ON_ERROR], axis_x=ax)
    errors = rrb.Tabs(log_err, lin_err, active_tab=0, name="errors")

    lower: list[rrb.View | rrb.Tabs] = [
        _series("abstraction states z_i", [f"{ABSTRACTION}/**"], axis_x=ax),
        _series("tracking error |y_i − z_i|", [f"{TRACKING}/**"], axis_x=ax),
        _series("inputs u_i", [f"{INPUT}/**"], axis_x=ax),
    ]
    if asynchronous:
        lower.append(rrb.Tabs(
            _series("log10 |mass in flight| (relative)", [NET_LOG10_IN_FLIGHT], axis_x=ax),
            _series("mass in flight (relative)", [NET_IN_FLIGHT], axis_x=ax),
            active_tab=0,
            name="mass in flight",
        ))
    if has_simulation_function:
        lower.append(rrb.Tabs(
            _series("log10 V_i, γ(|v_i|)", [f"{LOG10_SIMULATION}/**"], axis_x=ax),
            _series("V_i, γ(|v_i|)", [f"{SIMULATION}/**"], axis_x=ax),
            active_tab=0,
            name="simulation function",
        ))

    n = max(len(agents), 1)
    r = graph_radius(n)
    pad = 40.0  # half a label box and some air around the circle
    graph = rrb.GraphView(
        name="graph (arrow j → i: i hears j)",
        origin=GRAPH,
        visual_bounds=rrb.VisualBounds2D(x_range=(-r - pad, r + pad), y_range=(-r - GRAPH_CAPTION_OFFSET - pad, r + pad)),
        # Positions are given; forces would only drag the circle out of shape.
        force_link=rrb.archetypes.ForceLink(enabled=False),
        force_many_body=rrb.archetypes.ForceManyBody(enabled=False),
        force_position=rrb.archetypes.ForcePosition(enabled=False),
        force_collision_radius=rrb.archetypes.ForceCollisionRadius(enabled=False),
        force_center=rrb.archetypes.ForceCenter(enabled=False),
    )
    graph_info = rrb.TextDocumentView(name="weights a_ij", origin=GRAPH_INFO)
    events = rrb.TextLogView(
        name="run events",
        origin=EVENTS,
        # One entity only: its path column would just repeat "/events".
        columns=rrb.archetypes.TextLogColumns(
            timeline_columns=[rrb.encodings.TimelineColumn(TIMELINE)],
            text_log_columns=[
                rrb.encodings.TextLogColumn("LogLevel"),
                rrb.encodings.TextLogColumn("Body"),
                rrb.encodings.TextLogColumn("EntityPath", visible=False),
            ],
        ),
    )
    reports = rrb.Tabs(
        rrb.TextDocumentView(name="run", origin=RUN),
        *[rrb.TextDocumentView(name=a.name, origin=agent_entity(REPORTS, a.id)) for a in agents],
        active_tab=0,
        name="reports",
    )

    left = rrb.Vertical(
        rrb.Horizontal(outputs, errors, column_shares=[1.0, 1.0]),
        rrb.Horizontal(*lower),
        row_shares=[3.0, 2.0],
    )
    right = rrb.Vertical(
        rrb.Tabs(graph, graph_info, active_tab=0, name="graph"),
        events,
        reports,
        row_shares=[2.2, 1.3, 1.5],
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[3.2, 1.0]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=TIMELINE, play_state="following"),
        auto_views=False,
        collapse_panels=False,
    )


__all__ = ["build_blueprint", "MAX_LEGEND_SERIES"]
