"""The Python API: build a scenario in code, run the reference, run the processes, read the recording.

    from agent_runtime import api

    spec = api.scenario("scenarios/paper.toml")          # or a dict with the TOML file's tables
    ref = api.simulate(spec)                             # in process: ref.y, ref.z, ref.error()
    quick = api.simulate(spec, fast=True)                # one matrix per step: ~100x faster, equal up to round-off
    run = api.run(spec, t_final=5.0)                     # agent processes over Zenoh, mutual TLS
    assert run.ok, run.summary
    run.verdict.checks                                   # every check: kind, name, figures, failures
    table = api.read_recording(run.recording)            # dict of arrays: t, agent, channel, y, z, e, u, ...

Everything here is a thin layer over the modules the command line uses
(``core.scenario``, ``core.agent_designs``, ``core.network``, ``launch.launcher``,
``launch.verdict``, ``viewer.readback``): the same checks, the same numbers, the same verdict.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from agent_runtime.contract import keys
from agent_runtime.contract.exit_codes import ExitCode
from agent_runtime.contract.protocol import AgentResult, MonitorSummary
from agent_runtime.contract.run_folder import DEFAULT_RUNS_DIR, RunFolder
from agent_runtime.contract.run_options import RunOptions, faults_of, lockstep_refusals
from agent_runtime.core.errors import ConsensusError, raise_if
from agent_runtime.core.scenario import ScenarioSpec, load_scenario, save_scenario, scenario_from_dict
from agent_runtime.launch.verdict import Verdict
from agent_runtime.system.outputs import Output, output_problems

__all__ = ["RunReport", "design", "read_recording", "run", "scenario", "simulate"]


def scenario(source: ScenarioSpec | Mapping[str, Any] | str | Path, *, controller: str | None = None,
             t_final: float | None = None, timing: str | None = None) -> ScenarioSpec:
    """A checked scenario from a file (TOML or JSON), a bundled scenario's name (``"paper"``: a file of that
    name wins), a dict of the file's tables, or a spec.

    Every problem is reported at once in one ``ScenarioError``, exactly as for a file.
    """
    if isinstance(source, ScenarioSpec):
        if controller is None and t_final is None and timing is None:
            return source
        source = source.raw
    if isinstance(source, Mapping):
        raw = dict(source)
        if controller is not None:
            raw["controller"] = controller
            raw["agents"] = [{k: v for k, v in a.items() if k != "controller"} if isinstance(a, Mapping) else a
                             for a in raw.get("agents", [])]
        if t_final is not None:
            raw["t_final"] = t_final
        if timing is not None:
            raw["timing"] = timing
        return scenario_from_dict(raw, source=str(raw.get("name", "<scenario>")))
    from agent_runtime.core.bundled import resolve_scenario

    return load_scenario(resolve_scenario(str(source)), controller=controller, t_final=t_final, timing=timing)


def design(spec: ScenarioSpec):
    """Every agent's design: ``{id: (LocalDynamics, report text)}`` (what ``consensus design`` prints)."""
    from agent_runtime.core.agent_designs import design_network

    return design_network(spec)


def simulate(spec: ScenarioSpec, fast: bool = False):
    """The in-process reference (the lockstep kernel every agent runs): a ``network.NetworkResult``.

    ``fast=True``: ``fast_reference.simulate_fast``, one matrix per RK4 step for the
    whole network, equal to the exact mode up to round-off, not bit for bit (the
    runtime is checked against the exact mode).
    """
    from agent_runtime.core.agent_designs import dynamics_of

    if fast:
        from agent_runtime.core.fast_reference import simulate_fast as reference
    else:
        from agent_runtime.core.network import simulate as reference
    return reference(spec, dynamics_of(spec))


@dataclass(frozen=True)
class RunReport:
    """What a run left behind, read back from its folder."""

    exit_code: int
    run_id: str
    folder: Path
    recording: Path | None
    results: Mapping[int, AgentResult | str]  # the agent's result, or why there is none
    monitor: MonitorSummary | None
    summary: str
    verdict: Verdict | None = None  # every check of the run (None if it was interrupted)

    @property
    def ok(self) -> bool:
        """Every check of ``consensus run`` passed (exit code 0)."""
        return self.exit_code == ExitCode.OK

    def final_outputs(self) -> np.ndarray:
        """y_i(T) of every agent that finished, one row per agent in id order."""
        return np.array([r.final_y for r in self.results.values() if isinstance(r, AgentResult) and r.final_y])


def run(spec: ScenarioSpec | Mapping[str, Any] | str | Path, *, runs_dir: str | Path = DEFAULT_RUNS_DIR,
        run_id: str | None = None, insecure: bool = False, viewers: Sequence[str] = ("save",),
        out: str | Path | None = None, check_reference: bool = True, progress: bool = False,
        controller: str | None = None, t_final: float | None = None, timing: str | None = None,
        **options: Any) -> RunReport:
    """Run ``spec`` as separate processes, like ``consensus run``; block until it ends.

    ``options`` are ``RunOptions`` fields (``stage_timeout``, ``realtime``,
    ``telemetry``, the asynchronous mode's ``loss``, ``delay_ms`` = "LO:HI", ``clock_drift``,
    ``fault_seed``, ...); ``timing`` overrides the scenario's.  The scenario the processes read is written to the
    run's folder as ``scenario.json``.
    """
    from agent_runtime.core.budget import check_run_budget
    from agent_runtime.launch.launcher import LaunchOptions, launch, new_run_id

    spec = scenario(spec, controller=controller, t_final=t_final, timing=timing)
    check_run_budget(spec, allow_large=bool(options.get("allow_large", False)))
    if spec.is_async:
        faults_of(SimpleNamespace(**options), spec.ids)  # every problem at once, before any process starts
    else:
        raise_if(lockstep_refusals(SimpleNamespace(**options), spec.source), ConsensusError)
    try:
        run_id = keys.check_run_id(run_id or new_run_id(spec.name))
    except ValueError as exc:
        raise ConsensusError(str(exc)) from None
    folder = RunFolder(Path(runs_dir), run_id)
    rrd = str(out) if out else (str(folder.recording) if "save" in viewers else None)
    # tried before any process starts (a monitor that cannot write its file would die after the start)
    raise_if(output_problems([Output(folder.path, "runs_dir", folder=True), Output(rrd, "out")]), ConsensusError)
    folder.path.mkdir(parents=True, exist_ok=True)
    path = save_scenario(spec, folder.scenario)
    viewer_args: list[str] = []
    for v in viewers:
        viewer_args += ["--viewer", v]
    if rrd and "save" in viewers:
        viewer_args += ["--out", rrd]
    opts = LaunchOptions(run=RunOptions(scenario=str(path), run_id=run_id, **options), folder=folder, rrd=rrd,
                         viewer_args=tuple(viewer_args), insecure=insecure, check_reference=check_reference,
                         progress=progress)
    launched = launch(opts, load_scenario(path))
    results: dict[int, AgentResult | str] = {}
    for i in spec.ids:
        try:
            results[i] = AgentResult.read(folder.agent_result(i))
        except ConsensusError as err:
            results[i] = str(err)
    try:
        monitor = MonitorSummary.read(folder.monitor_summary)
    except ConsensusError:
        monitor = None
    return RunReport(exit_code=int(launched.exit_code), run_id=run_id, folder=folder.path,
                     recording=Path(rrd) if rrd else None, results=results, monitor=monitor,
                     summary=folder.summary.read_text() if folder.summary.exists() else "", verdict=launched.verdict)


def read_recording(path: str | Path) -> dict[str, np.ndarray]:
    """The recording as a tidy table of arrays: t, agent, channel, y, z, e, track_error, u, V, gamma_v."""
    from viewer.readback import read_trajectories

    return read_trajectories(path)
