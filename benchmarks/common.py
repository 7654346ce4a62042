"""Shared helpers for the benchmark scripts in this directory.

Every benchmark is a plain script (``python benchmarks/<name>.py``) that acts
as a *driver*: it spawns one worker process per agent (usually the same
script again with ``--worker <json>``), waits for them, collects one JSON
result per worker, prints a table and writes ``benchmarks/results/<name>.json``.

Public API (keep it small; the runtime benchmark reuses it):

Driver side
    make_parser(description)          argparse parser with --quick and --out
    free_ports(n)                     n distinct free TCP ports on 127.0.0.1
    wait_port(port, timeout, proc=None)  block until a server accepts on 127.0.0.1:port
    WorkerPool()                      context manager owning child processes:
        .spawn(argv, name=None)       start a process (own session / process group)
        .spawn_worker(script, cfg)    start ``python script --worker <json cfg>``
        .wait(procs, timeout, tick=f) wait for them, return their results (list of dict);
                                      f() is called every tick_every s meanwhile (e.g. CPU sampling)
        .kill_all()                   SIGTERM then SIGKILL every live child (also on exit)
    run_workers(script, cfgs, timeout)  spawn + wait in one call
    run_main(main)                    Ctrl-C -> exit 130, WorkerError -> exit 1 (children killed)
    write_results(name, data, out)    write JSON (with environment metadata), return Path
    print_table(rows, columns)        fixed-width table on stdout
    summarize(values) / median(values) / percentile(values, p)

The runtime (``consensus run``)
    consensus_argv()                  the ``consensus`` command of this interpreter's environment
    pids_with(tag)                    pids whose command line contains tag (reads /proc)
    reap_leftovers(tag)               SIGKILL those by pid; return their pids

CPU and load (/proc)
    proc_cpu_s(pid)                   user + sys CPU seconds of a whole process (all its threads)
    children(pid) / descendants(pid)  pids right below / anywhere below pid (/proc/<pid>/task/*/children)
    CpuWindows()                      per-process CPU over a window each process opens itself
    MachineCpu()                      snapshot; .foreign(later) = CPU used by processes not ours
    wait_for_load(max_load, max_wait) hold until the 1-minute load average is <= max_load (bounded)

Worker side
    worker_setup(deadline_s)          hard deadline (SIGALRM) + die with the parent
    emit_result(dict)                 hand the result to the driver (one stdout line)
    rss_kb(pid=None)                  {"vmrss_kb", "vmhwm_kb"} from /proc/<pid>/status

Zenoh
    zenoh_endpoint(port)              "tcp/127.0.0.1:<port>"
    zenoh_config(...)                 zenoh.Config with explicit mode/listen/connect/scouting

Failure semantics: a worker that exits non-zero, prints no result, or outlives
the timeout makes ``wait`` raise ``WorkerError`` (with the tail of its stderr);
every child is killed before the exception propagates. Children run in their
own session, so a Ctrl-C reaches only the driver, which then kills them.
"""

from __future__ import annotations

import argparse
import atexit
import ctypes
import datetime as _dt
import json
import math
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from agent_runtime.system.files import write_json_atomic
from agent_runtime.system.processes import stop_process_groups

BENCH_DIR = Path(__file__).resolve().parent
RESULTS_DIR = BENCH_DIR / "results"
RESULT_PREFIX = "BENCH_RESULT "


class WorkerError(RuntimeError):
    """A worker failed, timed out or produced no result."""


# --------------------------------------------------------------------------
# argparse / output
# --------------------------------------------------------------------------

def make_parser(description: str) -> argparse.ArgumentParser:
    """Parser with the options shared by every benchmark.

    --quick      small run for development / CI (seconds, not minutes)
    --out PATH   where to write the JSON (default benchmarks/results/<name>.json)
    --worker CFG internal: run as a worker with this JSON config
    """
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--quick", action="store_true", help="small, fast run")
    p.add_argument("--out", type=Path, default=None,
                   help="JSON output path (default: benchmarks/results/<name>.json)")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    return p


def add_peer_options(p: argparse.ArgumentParser) -> None:
    """The options every peer lockstep script shares (lockstep_helics, lockstep_mosaik, lockstep_dora)."""
    p.add_argument("--ns", default=None, help="comma-separated N (default 4,16 quick; 4,16,32 full)")
    p.add_argument("--topologies", default="ring")
    p.add_argument("--rounds", type=int, default=None)
    p.add_argument("--degree", type=int, default=2)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--repeat", type=int, default=None, help="trials per case (default 1 quick, 3 full)")
    p.add_argument("--timeout", type=float, default=None, help="per-trial timeout in seconds")


def peer_ns(args: argparse.Namespace) -> tuple[list[int], int]:
    """(N values, trials per case) of a peer script's command line."""
    ns = [int(x) for x in (args.ns or ("4,16" if args.quick else "4,16,32")).split(",")]
    return ns, args.repeat or (1 if args.quick else 3)


def median_trial(trials: list[dict], load: float | None = None) -> dict:
    """The trial with the median rounds/s, annotated with every trial's rate (and the load before them)."""
    ordered = sorted(trials, key=lambda t: t["rounds_per_s"])
    best = dict(ordered[(len(ordered) - 1) // 2])
    best["rounds_per_s_repeats"] = [t["rounds_per_s"] for t in trials]
    best["trials"] = len(trials)
    if load is not None:
        best["loadavg_before"] = load
    return best


def run_peer_cases(args: argparse.Namespace, trial: Callable[[int, str, int], dict],
                   default_rounds: Callable[[int, bool], int], row_of: Callable[[dict], dict[str, Any]],
                   keep_going: bool = False, failures: list | None = None) -> tuple[list[dict], list[dict]]:
    """The cases of a peer script: for each N and topology, ``trial(n, topology, rounds)`` repeated, the median
    kept; returns (cases, table rows: the common columns, then ``row_of(case)``).  With ``keep_going`` a failed
    trial is recorded in ``failures`` and the next one runs."""
    ns, repeat = peer_ns(args)
    cases, rows = [], []
    for n in ns:
        for topo in args.topologies.split(","):
            rounds = args.rounds or default_rounds(n, args.quick)
            load = os.getloadavg()[0]
            trials = []
            for _ in range(repeat):
                try:
                    trials.append(trial(n, topo, rounds))
                except WorkerError as e:
                    if not keep_going:
                        raise
                    failures.append({"n": n, "topology": topo, "error": str(e)[-3000:]})
                    print(f"  N={n:3d} {topo}: trial FAILED: {str(e).splitlines()[0][:200]}", flush=True)
            if not trials:
                continue
            c = median_trial(trials, load)
            cases.append(c)
            print_peer_case(n, topo, rounds, c)
            rows.append({"N": n, "topology": topo, "rounds": rounds, "rounds/s": c["rounds_per_s"],
                         "rk4_steps/s": c["rounds_per_s"] / 4, **row_of(c)})
    return cases, rows


def print_peer_case(n: int, topology: str, rounds: int, case: dict) -> None:
    """One line per measured case of a peer script."""
    load = case.get("loadavg_before")
    print(f"  N={n:3d} {topology}: {case['rounds_per_s']:8.1f} rounds/s ({rounds} rounds; trials "
          + " ".join(f"{x:.0f}" for x in case["rounds_per_s_repeats"])
          + f"; startup {case['startup_s_max']:.1f}s" + (f"; load {load:.2f})" if load is not None else ")"),
          flush=True)


def env_info() -> dict[str, Any]:
    """Machine / software facts stored next to every result."""
    info: dict[str, Any] = {
        "timestamp": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "loadavg_at_write": os.getloadavg(),
    }
    for mod in ("zenoh", "msgpack", "numpy", "helics", "mosaik", "dora"):
        try:
            from importlib.metadata import version
            dist = {"zenoh": "eclipse-zenoh", "dora": "dora-rs"}.get(mod, mod)
            info[f"{mod}_version"] = version(dist)
        except Exception:
            pass
    return info


def write_results(name: str, data: dict[str, Any], out: Path | None = None) -> Path:
    """Write ``{"benchmark": name, "env": ..., **data}`` as JSON; return the path."""
    path = Path(out) if out is not None else RESULTS_DIR / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"benchmark": name, "env": env_info(), **data}
    return write_json_atomic(path, doc, indent=2, default=_json_default)


def _json_default(o: Any) -> Any:
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def print_table(rows: Sequence[dict[str, Any]], columns: Sequence[str] | None = None,
                title: str | None = None) -> None:
    """Print dict rows as a fixed-width table (floats get 4 significant digits)."""
    if not rows:
        print("(no rows)")
        return
    columns = list(columns or rows[0].keys())

    def fmt(v: Any) -> str:
        if isinstance(v, float):
            if v != v:
                return "nan"
            return f"{v:.4g}" if abs(v) < 1e5 else f"{v:.0f}"
        return "" if v is None else str(v)

    cells = [[fmt(r.get(c)) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[k]) for row in cells)) for k, c in enumerate(columns)]
    if title:
        print(title)
    print("  ".join(c.rjust(w) for c, w in zip(columns, widths)))
    print("  ".join("-" * w for w in widths))
    for row in cells:
        print("  ".join(v.rjust(w) for v, w in zip(row, widths)))
    sys.stdout.flush()


# --------------------------------------------------------------------------
# statistics
# --------------------------------------------------------------------------

def percentile(values: Iterable[float], p: float) -> float:
    """p-th percentile (0..100), linear interpolation between order statistics."""
    xs = sorted(values)
    if not xs:
        return math.nan
    k = (len(xs) - 1) * p / 100.0
    lo, hi = math.floor(k), math.ceil(k)
    return xs[lo] + (xs[hi] - xs[lo]) * (k - lo)


def median(values: Iterable[float]) -> float:
    return percentile(values, 50.0)


def summarize(values: Iterable[float]) -> dict[str, float]:
    """n, mean, min, p10, median, p90, p99, max of a sample."""
    xs = sorted(values)
    if not xs:
        return {"n": 0}
    return {
        "n": len(xs),
        "mean": sum(xs) / len(xs),
        "min": xs[0],
        "p10": percentile(xs, 10),
        "median": percentile(xs, 50),
        "p90": percentile(xs, 90),
        "p99": percentile(xs, 99),
        "max": xs[-1],
    }


# --------------------------------------------------------------------------
# ports and zenoh configuration
# --------------------------------------------------------------------------

def free_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """n distinct TCP ports that were free a moment ago (bind to port 0).

    All sockets are held open until every port is chosen, so the n ports are
    distinct. Another process may still grab one before the worker binds it;
    that is rare on loopback and shows up as a worker error.
    """
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((host, 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def wait_port(port: int, timeout: float = 20.0, host: str = "127.0.0.1",
              proc: "Proc | None" = None) -> None:
    """Block until something accepts TCP connections on host:port.

    Raises WorkerError on timeout, or at once if ``proc`` (the process that
    should open the port) has exited.
    """
    end = time.monotonic() + timeout
    while True:
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return
        except OSError:
            pass
        if proc is not None and proc.popen.poll() is not None:
            raise WorkerError(f"{proc.name} exited ({proc.popen.returncode}) before listening "
                              f"on {port}:\n{proc.stderr_tail()}")
        if time.monotonic() > end:
            raise WorkerError(f"nothing listening on {host}:{port} after {timeout:.0f}s")
        time.sleep(0.02)


def zenoh_endpoint(port: int, host: str = "127.0.0.1") -> str:
    return f"tcp/{host}:{port}"


def zenoh_config(mode: str = "peer", listen: Sequence[str] = (), connect: Sequence[str] = (),
                 gossip: bool = False, multicast: bool = False,
                 extra: dict[str, Any] | None = None):
    """A ``zenoh.Config`` with everything that matters set explicitly.

    mode      "peer" | "client" | "router"
    listen    endpoints such as ``zenoh_endpoint(port)``; empty = listen nowhere
              (clients) -- a peer must listen somewhere for others to reach it
    connect   endpoints to connect to
    gossip    gossip scouting (lets peers behind a router discover and link
              directly; needed since zenoh 1.9 peers no longer relay)
    multicast multicast scouting (off: benchmarks must not see other people's
              sessions on the machine)
    connect/retry is set to 50 ms initial (zenoh's default is 1 s), so
    agents that start before their peers listen link up quickly.
    extra     {json5 path: python value} inserted last, e.g.
              {"transport/unicast/lowlatency": True}
    """
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    c.insert_json5("scouting/gossip/enabled", json.dumps(bool(gossip)))
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    # retry unreachable connect endpoints quickly: agents start in any order
    c.insert_json5("connect/retry", json.dumps(
        {"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 2}))
    for key, value in (extra or {}).items():
        c.insert_json5(key, json.dumps(value))
    return c


# --------------------------------------------------------------------------
# worker side
# --------------------------------------------------------------------------

_PR_SET_PDEATHSIG = 1


def worker_setup(deadline_s: float) -> None:
    """Call first thing in a worker.

    * SIGALRM after ``deadline_s`` with the default action: the kernel ends
      the process even if Python is blocked inside a native call (a zenoh
      ``recv()``, a HELICS time request) that never returns.
    * PR_SET_PDEATHSIG=SIGKILL: the worker dies if the driver dies.
    * SIGTERM -> immediate exit without Python cleanup (the driver sends it).
    """
    signal.signal(signal.SIGALRM, signal.SIG_DFL)
    signal.alarm(max(1, int(math.ceil(deadline_s))))
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except Exception:
        pass
    if os.getppid() == 1:  # the driver is already gone
        os._exit(3)


def emit_result(result: dict[str, Any]) -> None:
    """Hand a JSON-serialisable dict to the driver (one line on stdout)."""
    sys.stdout.write(RESULT_PREFIX + json.dumps(result, default=_json_default) + "\n")
    sys.stdout.flush()


def rss_kb(pid: int | None = None) -> dict[str, int]:
    """Resident set size now (VmRSS) and its peak (VmHWM), in kB, from /proc."""
    out = {"vmrss_kb": -1, "vmhwm_kb": -1}
    try:
        with open(f"/proc/{pid or 'self'}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    out["vmrss_kb"] = int(line.split()[1])
                elif line.startswith("VmHWM:"):
                    out["vmhwm_kb"] = int(line.split()[1])
    except OSError:
        pass
    return out


def env_running(code: Path) -> dict[str, str]:
    """This process's environment with the checkout ``code`` first on ``PYTHONPATH`` (an A/B of versions)."""
    return {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(code), os.environ.get("PYTHONPATH")) if p)}


def consensus_argv() -> list[str]:
    """The ``consensus`` command next to this interpreter (the venv's script), else ``python -m``."""
    exe = Path(sys.executable).with_name("consensus")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "agent_runtime.cli"]


def pids_with(tag: str) -> list[int]:
    """Processes whose command line contains ``tag`` (a unique run id or folder), this one excluded.

    A zombie's command line reads empty, so only processes that still run are found."""
    me, out = os.getpid(), []
    for d in os.listdir("/proc"):
        if not d.isdigit() or int(d) == me:
            continue
        try:
            with open(f"/proc/{d}/cmdline", "rb") as f:
                if tag.encode() in f.read():
                    out.append(int(d))
        except OSError:
            pass
    return out


def reap_leftovers(tag: str) -> list[int]:
    """Kill (by pid) any process still carrying ``tag``; return their pids."""
    left = pids_with(tag)
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
    return left


def children(pid: int) -> list[int]:
    """pid's child processes via /proc/<pid>/task/*/children (a child belongs to the thread that forked it)."""
    out: list[int] = []
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for t in tasks:
        try:
            with open(f"/proc/{pid}/task/{t}/children") as f:
                out.extend(int(x) for x in f.read().split())
        except OSError:
            continue
    return out


def descendants(pid: int) -> list[int]:
    """pid's descendants, children first (no psutil needed)."""
    out, todo = [], [pid]
    while todo:
        kids = children(todo.pop())
        out.extend(kids)
        todo.extend(kids)
    return out


_CLK_TCK = os.sysconf("SC_CLK_TCK")


def proc_cpu_s(pid: int) -> float | None:
    """utime + stime of process ``pid`` (every thread of it) in seconds, from /proc/<pid>/stat; None if gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            raw = f.read()
    except OSError:
        return None
    fields = raw[raw.rindex(")") + 2:].split()  # the command name may hold spaces and parentheses
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK


class CpuWindows:
    """CPU of labelled processes, each over its own window, sampled from /proc.

    ``sample(label, pid, started)`` is called on every tick: the window of
    ``label`` opens at the first sample with ``started`` true and ends at the
    last sample taken while the process still existed. ``result()`` gives
    {label: {"cpu_s", "window_s"}} for the windows with two samples or more.
    The resolution is the tick (0.25 s by default): the window misses at most
    one tick of CPU at each end.
    """

    def __init__(self) -> None:
        self.first: dict[Any, tuple[float, float]] = {}
        self.last: dict[Any, tuple[float, float]] = {}

    def sample(self, label: Any, pid: int, started: bool = True) -> None:
        if not started and label not in self.first:
            return
        cpu = proc_cpu_s(pid)
        if cpu is None:
            return
        now = time.monotonic()
        self.first.setdefault(label, (now, cpu))
        self.last[label] = (now, cpu)

    def opened_at(self, label: Any) -> float | None:
        return self.first[label][0] if label in self.first else None

    def result(self) -> dict[Any, dict[str, float]]:
        out = {}
        for label, (t0, c0) in self.first.items():
            t1, c1 = self.last[label]
            if t1 > t0:
                out[label] = {"cpu_s": c1 - c0, "window_s": t1 - t0}
        return out


def _machine_busy_s() -> float | None:
    """CPU seconds the whole machine has been busy since boot (every CPU; /proc/stat, idle and iowait excluded)."""
    try:
        with open("/proc/stat") as f:
            parts = f.readline().split()
    except OSError:
        return None
    vals = [int(x) for x in parts[1:]]
    # user nice system idle iowait irq softirq steal [guest guest_nice: already inside user/nice]
    return (sum(vals[:8]) - vals[3] - vals[4]) / _CLK_TCK


class MachineCpu:
    """A snapshot of the machine's busy CPU and of ours (this process + its reaped descendants).

    ``foreign(later)`` is the CPU that processes outside this benchmark used
    between the two snapshots: other people's work on a shared machine. It
    counts a descendant only once it has been reaped (its CPU then moves into
    our ``children`` times), so call it after every child of the case exited.
    """

    def __init__(self) -> None:
        t = os.times()
        self.t = time.monotonic()
        self.machine = _machine_busy_s()
        self.ours = t.user + t.system + t.children_user + t.children_system

    def foreign(self, later: "MachineCpu") -> dict[str, float | None]:
        if self.machine is None or later.machine is None:
            return {"foreign_cpu_s": None, "foreign_cpu_share": None}
        wall = max(later.t - self.t, 1e-9)
        foreign = max(0.0, (later.machine - self.machine) - (later.ours - self.ours))
        return {"foreign_cpu_s": foreign, "foreign_cpu_share": foreign / (wall * (os.cpu_count() or 1)),
                "ours_cpu_s": later.ours - self.ours}


def procs_running() -> int | None:
    """Runnable tasks right now (the 4th field of /proc/loadavg, before the slash), this process included."""
    try:
        with open("/proc/loadavg") as f:
            return int(f.read().split()[3].split("/")[0])
    except (OSError, ValueError, IndexError):
        return None


def wait_for_load(max_load: float, max_wait: float, poll: float = 2.0) -> dict[str, Any]:
    """Hold until the 1-minute load average is at most ``max_load``, for at most ``max_wait`` seconds.

    Returns what happened: ``load_first`` (at the call), ``load_start`` (when
    it returned), ``waited_s`` and ``gate``: "ok" (low at once), "dropped"
    (it fell within the bound) or "never_dropped" (the bound passed first;
    the caller goes on at ``load_start``). The 1-minute figure decays with a
    60 s time constant, so it still counts the previous case's processes for
    a minute or two after they are gone.
    """
    t0 = time.monotonic()
    first = os.getloadavg()[0]
    load = first
    while load > max_load and time.monotonic() - t0 < max_wait:
        time.sleep(min(poll, max(0.0, max_wait - (time.monotonic() - t0))) or 0.01)
        load = os.getloadavg()[0]
    gate = "ok" if first <= max_load else ("dropped" if load <= max_load else "never_dropped")
    return {"load_first": first, "load_start": load, "waited_s": time.monotonic() - t0, "gate": gate,
            "loadavg_start": list(os.getloadavg()), "procs_running_start": procs_running()}


# --------------------------------------------------------------------------
# driver side
# --------------------------------------------------------------------------

class Proc:
    """One child process: Popen + its name and captured output files."""

    def __init__(self, popen: subprocess.Popen, name: str, stdout_path: Path, stderr_path: Path):
        self.popen = popen
        self.name = name
        self.stdout_path = stdout_path
        self.stderr_path = stderr_path
        self.peak_rss_kb = 0  # max over samples of the process tree's VmRSS sum

    @property
    def pid(self) -> int:
        return self.popen.pid

    def stderr_tail(self, n: int = 2000) -> str:
        try:
            return self.stderr_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""

    def stdout_text(self) -> str:
        try:
            return self.stdout_path.read_text(errors="replace")
        except OSError:
            return ""

    def result(self) -> dict[str, Any] | None:
        for line in reversed(self.stdout_text().splitlines()):
            if line.startswith(RESULT_PREFIX):
                return json.loads(line[len(RESULT_PREFIX):])
        return None

    def sample_rss(self) -> None:
        pids = [self.pid] + descendants(self.pid)
        total = sum(max(0, rss_kb(p)["vmrss_kb"]) for p in pids)
        self.peak_rss_kb = max(self.peak_rss_kb, total)


class WorkerPool:
    """Owns child processes; kills whatever is still alive on exit.

    Children get their own session (process group), stdout/stderr go to files
    in a private temporary directory (no pipe can fill up and block a child).
    ``kill_all`` signals the whole group, so grandchildren (e.g. the binary
    behind the ``helics_broker`` wrapper) go too. Every child also gets
    PR_SET_PDEATHSIG=SIGKILL, so none outlives a driver killed with SIGKILL.
    """

    _live: "set[WorkerPool]" = set()

    def __init__(self, python: str | None = None):
        self.python = python or sys.executable
        self.procs: list[Proc] = []
        self._tmp = tempfile.TemporaryDirectory(prefix="bench-")
        self._count = 0

    def __enter__(self) -> "WorkerPool":
        WorkerPool._live.add(self)
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.kill_all()
        WorkerPool._live.discard(self)
        self._tmp.cleanup()

    def spawn(self, argv: Sequence[str], name: str | None = None,
              env: dict[str, str] | None = None, cwd: str | Path | None = None) -> Proc:
        """Start ``argv`` in its own session; output captured to files."""
        self._count += 1
        name = name or f"proc{self._count}"
        d = Path(self._tmp.name)
        out_path, err_path = d / f"{self._count}.out", d / f"{self._count}.err"
        full_env = dict(os.environ)
        full_env.setdefault("PYTHONUNBUFFERED", "1")
        if env:
            full_env.update(env)
        with open(out_path, "wb") as out, open(err_path, "wb") as err:
            popen = subprocess.Popen(list(argv), stdin=subprocess.DEVNULL, stdout=out, stderr=err,
                                     env=full_env, cwd=cwd, start_new_session=True,
                                     preexec_fn=_die_with_parent)
        proc = Proc(popen, name, out_path, err_path)
        self.procs.append(proc)
        return proc

    def spawn_worker(self, script: str | Path, cfg: dict[str, Any], name: str | None = None,
                     env: dict[str, str] | None = None) -> Proc:
        """Start ``python <script> --worker '<json cfg>'``."""
        return self.spawn([self.python, str(script), "--worker", json.dumps(cfg)], name=name, env=env)

    def wait(self, procs: Sequence[Proc] | None = None, timeout: float = 60.0,
             sample_rss_every: float = 0.0, require_result: bool = True,
             tick: Callable[[], None] | None = None, tick_every: float = 0.25) -> list[dict[str, Any]]:
        """Wait until every proc exits; return their results in order.

        Raises WorkerError (after killing every child of the pool) if one fails,
        exits without a result, or the timeout passes. With sample_rss_every > 0
        every live child of the pool (not only ``procs``) has its process-tree
        RSS sampled and the peak kept in ``proc.peak_rss_kb`` (useful for
        processes that print no result, such as a broker or a router).
        ``tick()`` is called every ``tick_every`` seconds while waiting (and
        once more after the last proc exited), e.g. to sample CPU from /proc.
        """
        procs = list(self.procs if procs is None else procs)
        deadline = time.monotonic() + timeout
        next_sample = next_tick = 0.0
        pending = list(procs)
        try:
            while pending:
                now = time.monotonic()
                if sample_rss_every > 0 and now >= next_sample:
                    for p in self.procs:  # all live children, e.g. a broker too
                        if p.popen.poll() is None:
                            p.sample_rss()
                    next_sample = now + sample_rss_every
                if tick is not None and now >= next_tick:
                    tick()
                    next_tick = now + tick_every
                still = []
                for p in pending:
                    rc = p.popen.poll()
                    if rc is None:
                        still.append(p)
                    elif rc != 0:
                        raise WorkerError(f"{p.name} exited with code {rc}:\n{p.stderr_tail()}")
                pending = still
                if pending and now > deadline:
                    names = ", ".join(p.name for p in pending[:8])
                    tails = "\n".join(f"--- {p.name}:\n{p.stderr_tail(600)}" for p in pending[:2])
                    raise WorkerError(f"timeout after {timeout:.0f}s; still running: {names}\n{tails}")
                if pending:
                    time.sleep(0.02)
            if tick is not None:
                tick()
            results = []
            for p in procs:
                r = p.result()
                if r is None and require_result:
                    raise WorkerError(f"{p.name} printed no result:\n{p.stderr_tail()}")
                results.append(r if r is not None else {})
            return results
        except BaseException:
            self.kill_all()
            raise

    def kill_all(self, grace: float = 2.0) -> None:
        """SIGTERM every live child's process group, then SIGKILL after ``grace``."""
        # group members may outlive the leader: always KILL the group (sweep)
        stop_process_groups([p.popen for p in self.procs], grace, sweep=True)


def _die_with_parent() -> None:
    """preexec_fn: the child gets SIGKILL when the driver dies, even by SIGKILL.

    Covers children that are not our Python workers (e.g. helics_broker).
    The driver spawns from its main thread only, which is what PDEATHSIG
    tracks.
    """
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except Exception:
        pass


def run_workers(script: str | Path, cfgs: Sequence[dict[str, Any]], timeout: float,
                names: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Spawn one ``script --worker cfg`` per cfg, wait, return their results."""
    with WorkerPool() as pool:
        for k, cfg in enumerate(cfgs):
            pool.spawn_worker(script, cfg, name=(names[k] if names else f"worker{k}"))
        return pool.wait(timeout=timeout)


def run_main(main) -> None:
    """Run a driver's ``main()``: Ctrl-C -> exit 130, WorkerError -> exit 1 with
    the message; the children are already dead in both cases."""
    try:
        main()
    except KeyboardInterrupt:
        _cleanup_at_exit()
        sys.stderr.write("\ninterrupted; worker processes killed\n")
        raise SystemExit(130)
    except WorkerError as e:
        _cleanup_at_exit()
        sys.stderr.write(f"\nbenchmark failed: {e}\n")
        raise SystemExit(1)


def _cleanup_at_exit() -> None:
    for pool in list(WorkerPool._live):
        try:
            pool.close()
        except Exception:
            pass


def _sigterm_to_exit(signum, frame):  # driver: run finally blocks and atexit
    sys.stderr.write(f"\n{signal.Signals(signum).name}: killing worker processes\n")
    raise SystemExit(128 + signum)


atexit.register(_cleanup_at_exit)
if __name__ != "__main__":
    try:
        if signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:
            signal.signal(signal.SIGTERM, _sigterm_to_exit)
        signal.signal(signal.SIGHUP, _sigterm_to_exit)
    except ValueError:  # not in the main thread
        pass
