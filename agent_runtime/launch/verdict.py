"""The verdict of a run: every check computed once, typed, then rendered as the summary and the exit code.

The checks, in the order the summary shows them:

* ``AGENT``      each agent finished (its result file, its status, its process's exit code);
* ``MESSAGES``   each agent that finished refused nothing and saw no conflict;
* ``COMPONENT``  open membership: each final component reached its own average, its sum kept;
* ``INVARIANT``  otherwise: the invariant sum q_i z_i kept within what round-off explains;
* ``RECORDING``  the monitor's recording holds every step exactly once, it refused nothing, and
                 nothing stopped it (its summary's ``status`` and ``error``);
* ``VIEWER``     the live viewers took the whole run;
* ``REFERENCE``  the final states equal the in-process reference (the same kernel, replaying the
                 run's membership with open membership).

:func:`judge` computes them from what the run left in its folder (:func:`read_run`);
``Verdict.render`` is the summary ``consensus run`` prints and keeps in
``summary.txt``, ``Verdict.exit_code`` its exit code; ``consensus simulate``
shows the same component check (:func:`component_check`) for a scenario's
scheduled joins and leaves, and ``api.RunReport.verdict`` is this object.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agent_runtime.contract.exit_codes import ExitCode
from agent_runtime.contract.protocol import AgentResult, AgentStatus, MonitorStatus, MonitorSummary, rows_text
from agent_runtime.contract.run_folder import RunFolder
from agent_runtime.core import invariant
from agent_runtime.core.errors import ConsensusError
from agent_runtime.core.membership import Plan, component_targets, final_components, plan_from_records
from agent_runtime.core.scenario import ScenarioSpec
from agent_runtime.launch.checks import Check, CheckKind

#: the largest state deviation from the reference that still "agrees" (0 is "identical")
REFERENCE_TOLERANCE = 1e-12
LOG_TAIL_LINES = 3  # lines of a failed agent's log quoted in the summary


@dataclass(frozen=True)
class Verdict:
    """Every check of one run, in the order the summary shows them."""

    header: tuple[str, ...]
    checks: tuple[Check, ...]

    @property
    def ok(self) -> bool:
        return all(c.passed for c in self.checks)

    @property
    def failures(self) -> list[str]:
        return [f for c in self.checks for f in c.failures]

    @property
    def exit_code(self) -> ExitCode:
        return ExitCode.OK if self.ok else ExitCode.FAILED

    def of(self, kind: CheckKind) -> list[Check]:
        return [c for c in self.checks if c.kind is kind]

    def render(self) -> str:
        """The summary as ``consensus run`` prints it."""
        lines = list(self.header) + ["  " + s for c in self.checks for s in c.shown]
        if not self.ok:
            lines.append("FAILED:")
            lines.extend("  " + f for f in self.failures)
        return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- what a run left


@dataclass(frozen=True)
class RunRecord:
    """What the verdict reads: each agent's result (or why there is none), the monitor's summary, exit codes."""

    results: Mapping[int, AgentResult | str]
    monitor: MonitorSummary | str | None = None  # None: no monitor was asked for; a text: why it left no summary
    exit_codes: Mapping[int, int | None] = field(default_factory=dict)  # agent -> its process's exit status
    log_tails: Mapping[int, str] = field(default_factory=dict)  # agent -> the last lines of its log


def _read_result(path) -> AgentResult | str:
    try:
        return AgentResult.read(path)
    except ConsensusError as err:
        return str(err)


def _tail(path, lines: int = LOG_TAIL_LINES) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").strip().splitlines()[-lines:])
    except OSError:
        return ""


def read_run(folder: RunFolder, spec: ScenarioSpec, *, monitor: bool,
             exit_codes: Mapping[int, int | None] | None = None) -> RunRecord:
    """The result files of ``folder`` (and the last lines of the logs of agents that did not finish)."""
    results = {a.id: _read_result(folder.agent_result(a.id)) for a in spec.agents}
    tails = {i: _tail(folder.agent_log(i)) for i, r in results.items()
             if isinstance(r, AgentResult) and r.status != AgentStatus.DONE}
    mon: MonitorSummary | str | None = None
    if monitor:
        try:
            mon = MonitorSummary.read(folder.monitor_summary)
        except ConsensusError as err:
            mon = str(err)
    return RunRecord(results=results, monitor=mon, exit_codes=dict(exit_codes or {}), log_tails=tails)


# ---------------------------------------------------------------------------------------------- the checks


def _reasons(counts: Mapping[str, int]) -> str:
    return ", ".join(f"{n} {r}" for r, n in sorted(counts.items()))


def _agent_checks(spec: ScenarioSpec, folder: RunFolder, record: RunRecord, targets: Mapping[int, np.ndarray],
                  target: np.ndarray) -> list[Check]:
    out: list[Check] = []
    for a in spec.agents:
        r, name, log_path = record.results[a.id], f"agent {a.id}", folder.agent_log(a.id)
        if isinstance(r, str):
            if spec.open_membership:  # a departure is the run going on without it, not a failure
                out.append(Check(CheckKind.AGENT, name, {"status": None},
                                 shown=(f"agent {a.id:>3}: left the run without a result (killed?): {r}",)))
            else:
                out.append(Check(CheckKind.AGENT, name, {"status": None},
                                 failures=(f"agent {a.id}: {r} (see {log_path})",)))
            continue
        figures: dict[str, Any] = {"status": r.status, "step": r.step, "t": r.t, "fault": r.fault,
                                   "culprit": r.culprit, "exit_code": record.exit_codes.get(a.id)}
        if r.status != AgentStatus.DONE:
            if spec.open_membership:
                if r.status == AgentStatus.RUNNING:  # its last word was "running": the process was killed
                    text = f"agent {a.id:>3}: ended without a final result (killed?); its neighbours dropped it"
                else:
                    text = f"agent {a.id:>3}: {r.status} at step {r.step} (t = {r.t:g})" + (
                        f": {r.error}" if r.error else "")
                out.append(Check(CheckKind.AGENT, name, figures, shown=(text,)))
            else:
                tail = record.log_tails.get(a.id, "").replace("\n", "\n      ")
                out.append(Check(CheckKind.AGENT, name, figures, failures=(
                    f"agent {a.id}: {r.status}: {r.error or 'no error text'}\n      log: {log_path}\n      {tail}",)))
            continue
        y = np.array(r.final_y)
        err = float(np.abs(y - targets.get(a.id, target)).max())
        rej = sum(r.rejected.values())
        figures.update(final_y=r.final_y, error=err, steps_per_second=r.steps_per_second, rss_mb=r.rss_mb,
                       pss_mb=r.pss_mb, rejected=dict(r.rejected))
        pss = f" (PSS {r.pss_mb:5.1f})" if r.pss_mb is not None else ""
        line = (f"agent {a.id:>3}: y(T) = {np.array2string(y, precision=6):<16} |e| = {err:.2e}  "
                f"{r.steps_per_second or 0:8.0f} steps/s  {r.rss_mb or 0:5.1f} MB{pss}"
                + (f"  rejected {rej} messages {r.rejected}" if rej else ""))
        code = record.exit_codes.get(a.id)
        exited = () if code in (None, ExitCode.OK) else (
            f"agent {a.id}: its process exited with status {code} after it wrote a done result (see {log_path})",)
        out.append(Check(CheckKind.AGENT, name, figures, shown=(line,), failures=exited))
        problems = [f"agent {a.id}: {c}" for c in r.conflicts]
        if rej:
            problems.append(f"agent {a.id} rejected {rej} messages ({_reasons(r.rejected)}): a spoofing attempt, "
                            "a second process with a run's id, or a misconfigured process on this run id")
        out.append(Check(CheckKind.MESSAGES, f"{name}: messages", {"rejected": rej, "conflicts": len(r.conflicts)},
                         failures=tuple(problems)))
    return out


def component_check(spec: ScenarioSpec, comp: Sequence[int], value: np.ndarray, final_y: Mapping[int, Any],
                    final_z: Mapping[int, Any]) -> Check:
    """One final component (open membership): did every member finish, what is its error, did its sum drift?

    ``final_y``/``final_z``: y_i(T), z_i(T) of the members that finished; ``value``
    the component's own average (``membership.component_targets``).
    """
    members = sorted(comp)
    name = f"component {members}"
    missing = sorted(set(members) - set(final_y))
    if missing:
        return Check(CheckKind.COMPONENT, name, {"members": members, "unfinished": missing},
                     failures=(f"{name}: agents {missing} did not finish",))
    q, y0 = spec.consensus_weights(), spec.initial_outputs()
    idx = [spec.ids.index(i) for i in members]
    z = np.array([final_z[i] for i in members])
    drift = float(invariant.drift(q[idx], z, y0[idx]))
    tol = invariant.drift_tolerance(q[idx], y0[idx])
    worst = max(float(np.abs(np.asarray(final_y[i]) - np.asarray(value)).max()) for i in members)
    figures = {"members": members, "target": np.asarray(value).tolist(), "max_abs_error": worst, "drift": drift,
               "tolerance": tol}
    line = (f"{name}: the average of its own entry values {np.round(value, 6).tolist()}, largest |e_i(T)| = "
            f"{worst:.3e}, drift of its sum {drift:.3e} (tolerance {tol:.1e})")
    failures = () if drift <= tol else (f"{name}: its sum drifted by {drift:.3e}, beyond {tol:.1e}",)
    return Check(CheckKind.COMPONENT, name, figures, shown=(line,), failures=failures)


def component_checks(spec: ScenarioSpec, comps: Iterable[Sequence[int]], final_y: Mapping[int, Any],
                     final_z: Mapping[int, Any]) -> list[Check]:
    comps = [list(c) for c in comps]
    targets = component_targets(spec, comps)
    return [component_check(spec, c, targets[c[0]], final_y, final_z) for c in comps]


def _invariant_check(spec: ScenarioSpec, done: Mapping[int, AgentResult], worst: float) -> Check:
    q, y0 = spec.consensus_weights(), spec.initial_outputs()
    z_final = np.array([done[i].final_z for i in spec.ids])
    drift = float(invariant.drift(q, z_final, y0))
    tol = invariant.drift_tolerance(q, y0)
    line = f"largest |e_i(T)| = {worst:.3e};  drift of sum q_i z_i = {drift:.3e} (tolerance {tol:.1e})"
    failures = () if drift <= tol else (
        f"the invariant sum q_i z_i drifted by {drift:.3e}, beyond the tolerance {tol:.1e} that round-off explains: "
        "the numbers are wrong",)
    return Check(CheckKind.INVARIANT, "invariant sum q_i z_i", {"max_abs_error": worst, "drift": drift,
                                                                "tolerance": tol}, shown=(line,), failures=failures)


def _recording_checks(folder: RunFolder, mon: MonitorSummary | str, where: str, live_viewer: bool) -> list[Check]:
    name = f"recording {where}"
    if isinstance(mon, str):
        return [Check(CheckKind.RECORDING, name, {"complete": False},
                      shown=(f"{name}: the monitor left no summary: the recording may be missing or incomplete",),
                      failures=(f"{name}: the monitor left no summary ({mon}); see {folder.monitor_log}",))]
    failures = []
    if mon.status is MonitorStatus.FAILED:  # what stopped it, in its own words (its summary, never its log)
        failures.append(f"the monitor stopped: {mon.error or 'it gave no reason'} (see {folder.monitor_log})")
    if not mon.complete:
        failures.append(f"{name} is incomplete: rows per agent {mon.short_text()}"
                        + (f"; conflicts: {mon.conflicts}" if mon.conflicts else ""))
    if mon.rejected:
        failures.append(f"the monitor rejected {sum(mon.rejected.values())} messages ({_reasons(mon.rejected)})")
    changes = "".join(f"\n  membership: {change}" for change in mon.membership)
    state = ("INCOMPLETE" if not mon.complete else
             "complete but NOT CLEAN (it rejected messages)" if mon.rejected else "complete")
    line = f"{name}: {state}, rows per agent {rows_text(mon.rows)}{changes}"
    out = [Check(CheckKind.RECORDING, name, {"complete": mon.complete, "clean": mon.clean, "rows": dict(mon.rows),
                                             "expected_rows": mon.expected_rows, "rejected": dict(mon.rejected),
                                             "status": mon.status, "error": mon.error},
                 shown=(line,), failures=tuple(failures))]
    if live_viewer or mon.viewer_error:
        out.append(Check(CheckKind.VIEWER, "viewer", {"error": mon.viewer_error},
                         failures=(f"viewer: {mon.viewer_error}",) if mon.viewer_error else ()))
    return out


def reference_check(spec: ScenarioSpec, done: Mapping[int, AgentResult], plan: Plan | None) -> Check:
    """The final states against the in-process reference (same kernel, in one process).

    With open membership the reference replays the run's membership, edge by edge, from what
    the agents recorded (``plan``, from ``membership.plan_from_records``).
    """
    from agent_runtime.core.agent_designs import dynamics_of
    from agent_runtime.core.network import simulate

    ref = simulate(spec, dynamics_of(spec), plan=plan)
    dev = max(float(np.abs(np.array(done[i].final_state) - ref.final_states[i]).max()) for i in done)
    word = "identical" if dev == 0 else ("agrees" if dev <= REFERENCE_TOLERANCE else "DIFFERS")
    failures = () if dev <= REFERENCE_TOLERANCE else (
        "the final states differ from the in-process reference (same RK4, same arithmetic)",)
    return Check(CheckKind.REFERENCE, "in-process reference", {"deviation": dev, "agents": sorted(done)},
                 shown=(f"in-process reference: largest state deviation {dev:.1e} ({word})",), failures=failures)


def _records(results: Mapping[int, AgentResult | str]) -> dict[int, dict | None]:
    return {i: (r.membership if isinstance(r, AgentResult) else None) for i, r in results.items()}


def judge(spec: ScenarioSpec, folder: RunFolder, record: RunRecord, *, wall: float, controller: str | None = None,
          recording: str | None = None, check_reference: bool = True, live_viewer: bool = False) -> Verdict:
    """Every check of a run, once.  ``recording``: where the .rrd went (None: a live viewer only)."""
    target = spec.target()
    results = record.results
    header = (f"run {folder.run_id} ({spec.name}, {len(spec.agents)} agents, {controller or 'scenario'} controllers"
              + (", timing async" if spec.is_async else "") + f") finished in {wall:.1f} s",
              f"  target {spec.target_label} = {np.array2string(target, precision=6)}")
    if spec.is_async:  # no centralized reference: the flows and the replay (async_checks.py)
        from agent_runtime.launch.async_checks import async_checks, async_targets

        targets = async_targets(spec, results)
        checks = _agent_checks(spec, folder, record, targets, target)
        checks += async_checks(spec, folder, results, targets)
        if record.monitor is not None:
            checks += _recording_checks(folder, record.monitor, recording or "(viewer only)", live_viewer)
        return Verdict(header=header, checks=tuple(checks))
    # open membership: who computed what, edge by edge, from what the agents recorded (once for every check)
    plan = plan_from_records(spec, _records(results)) if spec.open_membership else None
    comps = final_components(spec, plan) if plan is not None else []
    targets = component_targets(spec, comps)
    checks = _agent_checks(spec, folder, record, targets, target)
    finished = {i: r for i, r in results.items() if isinstance(r, AgentResult) and r.status == AgentStatus.DONE}
    # the reference replays what every agent computed: those that finished, and those that left as planned
    computed = {i: r for i, r in results.items()
                if isinstance(r, AgentResult) and (r.status == AgentStatus.DONE
                                                   or (spec.open_membership and r.status == AgentStatus.LEFT))}
    if spec.open_membership:
        checks += component_checks(spec, comps, {i: r.final_y for i, r in finished.items()},
                                   {i: r.final_z for i, r in finished.items()})
    elif len(finished) == len(spec.agents):
        worst = max((c.figures.get("error", 0.0) for c in checks if c.kind is CheckKind.AGENT), default=0.0)
        checks.append(_invariant_check(spec, finished, worst))
    if record.monitor is not None:
        checks += _recording_checks(folder, record.monitor, recording or "(viewer only)", live_viewer)
    if check_reference and (len(computed) == len(spec.agents) or (spec.open_membership and computed)):
        checks.append(reference_check(spec, computed, plan))
    return Verdict(header=header, checks=tuple(checks))


__all__ = ["Check", "CheckKind", "RunRecord", "Verdict", "component_check", "component_checks", "judge", "read_run",
           "reference_check"]
