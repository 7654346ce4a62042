"""Communication topology for the upper (abstraction) level of the paper.

Graphs and the consensus protocol ctr:abs (:mod:`topology.graph`), switching
schedules after Remark rem:switch (:mod:`topology.schedule`) and ready-made
graphs including the paper's G1/G2 (:mod:`topology.presets`).
Edge (src=j, dst=i) means agent i hears agent j (weight a_ij).
"""
from .graph import (BALANCE_RTOL, Digraph, Edge, GraphReport, balance_problems, check_graph, connectivity_problems,
                    digraph, left_null_vector, predicted_limit, require_consensus_graph, undirected)
from .presets import complete, paper_g1, paper_g2, paper_schedule, path, random_balanced, ring, star
from .schedule import (STEP_RTOL, Schedule, ScheduleReport, ScheduleSteps, at_times, check_schedule, fixed, periodic,
                       require_schedule)

__all__ = [
    "BALANCE_RTOL",
    "STEP_RTOL",
    "Digraph",
    "Edge",
    "GraphReport",
    "Schedule",
    "ScheduleReport",
    "ScheduleSteps",
    "at_times",
    "balance_problems",
    "check_graph",
    "check_schedule",
    "complete",
    "connectivity_problems",
    "digraph",
    "fixed",
    "left_null_vector",
    "paper_g1",
    "paper_g2",
    "paper_schedule",
    "path",
    "periodic",
    "predicted_limit",
    "random_balanced",
    "require_consensus_graph",
    "require_schedule",
    "ring",
    "star",
    "undirected",
]
