"""A start that forks: one fork server imports the agent's code once and forks every agent process.

Starting an agent by exec costs each process its own interpreter start and
imports (numpy, zenoh, the agent package): about 0.5-1 s of CPU
each, which 256 agents on two cores pay one after the other.  The fork server
(``consensus fork-server``, started by the launcher before anything of the run
exists) pays it once and forks a child per agent, which then parses its own
command line and runs exactly as ``consensus agent`` would.

What a child must not inherit, and how it does not (tests/test_forks.py checks each):

* a Zenoh session or runtime thread: the server opens none (``import zenoh``
  starts no thread; numpy's BLAS thread is not carried over a fork and the
  server pins BLAS to one thread before numpy is imported);
* a certificate, key or random state: the server is started before the
  launcher makes the run's security bundle and never reads it (it imports
  the modules that check one, ``ssl`` among them, and makes no key);
  each child reseeds numpy's global generator from the OS (``random``
  reseeds itself after a fork, OpenSSL's generator too), and the incarnation
  (``protocol.Origin.new``) reads ``os.urandom`` in the child, after the fork;
* signal state: the server's SIGCHLD handler and wake-up fd are reset, every
  signal goes back to the disposition a fresh interpreter gives it (default;
  SIGPIPE and SIGXFSZ ignored, SIGINT raising KeyboardInterrupt) and the signal
  mask is emptied, as after an exec (the agent then blocks its stop signals itself);
* file descriptors: the child's 0 is /dev/null, 1 and 2 its own log, and every
  other descriptor (the server's control pipes, other children's logs) is closed;
* logging: the server configures none; the child's command sets up its own;
* its process group and death: each child leads a session of its own (the
  launcher signals it by group) and gets SIGTERM if the server dies, which
  gets SIGTERM if the launcher dies.

The control channel is one JSON object per line: the launcher writes
``{"name", "argv", "log"}`` on the server's stdin, the server answers
``{"name", "pid"}`` (or ``{"name", "error"}``) and, when a child ends,
``{"pid", "code"}`` (Popen's convention: minus the signal number for a
signal).  :class:`ForkServer` is the launcher's side; a :class:`ForkedChild`
answers ``poll``/``wait``/``pid``/``args`` like a ``subprocess.Popen``.
"""
from __future__ import annotations

import json
import os
import selectors
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

#: how the launcher starts its fork server
SERVER_MODULE = "agent_runtime.cli.fork_server"
STARTED_TIMEOUT = 60.0  # s for the server to answer a fork (it only forks: the child's start is its own)


# --------------------------------------------------------------------------------------------------
# the server: runs in its own process (``consensus fork-server``), single-threaded
# --------------------------------------------------------------------------------------------------

def preload(scenario: str | None = None, controller: str | None = None, t_final: float | None = None) -> None:
    """What every agent imports, imported once here (no session, no thread, no random state drawn), and the
    run's scenario, checked once (``core.scenario.preload_scenario``: a child gets it only if the file is
    unchanged).  A scenario that does not load is left to each child to report, as with exec."""
    import msgpack  # noqa: F401
    import numpy  # noqa: F401
    import zenoh  # noqa: F401

    import agent_runtime.agent.main  # noqa: F401
    import agent_runtime.transport.security  # noqa: F401  (its checks use ssl: the modules only, no bundle yet)
    from agent_runtime.core.errors import ConsensusError
    from agent_runtime.core.scenario import preload_scenario

    if scenario is not None:
        try:
            preload_scenario(scenario, controller=controller, t_final=t_final)
        except ConsensusError:
            pass


def _child(argv: list[str], log: str, run: Callable[[list[str]], int], server: int) -> None:
    """In the forked child: make it look like a fresh exec'd process, then run ``argv``; never returns."""
    code = 1
    try:
        signal.set_wakeup_fd(-1)
        for sig in range(1, signal.NSIG):  # every handler back to its default (SIGKILL/SIGSTOP refuse)
            try:
                signal.signal(sig, signal.SIG_DFL)
            except (OSError, ValueError, RuntimeError):
                pass
        # as a fresh interpreter sets them: SIGPIPE ignored (a write to a closed socket is an error, not a
        # death: with SIG_DFL the first peer that closed its link killed a forked agent at 256 agents), the
        # same for SIGXFSZ, and Ctrl-C as KeyboardInterrupt
        signal.signal(signal.SIGPIPE, signal.SIG_IGN)
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.pthread_sigmask(signal.SIG_SETMASK, set())
        os.setsid()  # its own session and process group: the launcher stops it with its group
        from agent_runtime.system.processes import die_with_parent

        die_with_parent()
        if os.getppid() != server:  # the server died before the death signal was armed: no signal will come
            os._exit(1)
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.closerange(3, _max_fd())  # the control pipes, the selector, anything else of the server
        sys.stdin = open(0, closefd=False)
        sys.stdout = open(1, "w", buffering=1, closefd=False)
        sys.stderr = open(2, "w", buffering=1, closefd=False)
        sys.argv = ["consensus", *argv]
        import logging

        logging.root.handlers.clear()  # the child's command configures its own (the server configures none)
        import numpy as np

        np.random.seed()  # numpy's global generator is not reseeded by a fork (``random``'s is)
        code = run(argv)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:  # noqa: BLE001 - a child must never return into the server's loop
        import traceback

        traceback.print_exc()
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


def _max_fd() -> int:
    try:
        return os.sysconf("SC_OPEN_MAX")
    except (ValueError, OSError):
        return 4096


def serve(run: Callable[[list[str]], int], argv: Sequence[str] = ()) -> int:
    """The server's loop: fork a child per request line on stdin, report pids and exit codes on stdout.

    ``argv``: ``[SCENARIO [CONTROLLER|- [T_FINAL|-]]]``, the scenario to check once for every child.
    Returns when stdin is closed and every child it forked has ended.
    """
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: no BLAS thread to lose over a fork
    args = [None if a == "-" else a for a in argv] + [None] * 3
    preload(args[0], args[1], float(args[2]) if args[2] is not None else None)
    out = sys.stdout
    rd, wr = os.pipe()
    os.set_blocking(wr, False)
    os.set_blocking(rd, False)
    signal.set_wakeup_fd(wr)
    signal.signal(signal.SIGCHLD, lambda *_: None)  # a handler, so that SIGCHLD wakes the selector
    sel = selectors.DefaultSelector()
    sel.register(sys.stdin.fileno(), selectors.EVENT_READ, "in")
    sel.register(rd, selectors.EVENT_READ, "child")
    buf = b""
    server = os.getpid()
    children: set[int] = set()
    stdin_open = True

    def say(obj: dict) -> None:
        out.write(json.dumps(obj) + "\n")
        out.flush()

    def reap() -> None:
        while children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            children.discard(pid)
            say({"pid": pid, "code": os.waitstatus_to_exitcode(status)})

    while stdin_open or children:
        for key, _ in sel.select(timeout=1.0):
            if key.data == "child":
                try:
                    while os.read(rd, 512):
                        pass
                except BlockingIOError:
                    pass
                continue
            chunk = os.read(key.fd, 65536)
            if not chunk:
                stdin_open = False
                sel.unregister(key.fd)
                continue
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                try:
                    req = json.loads(line)
                    name, argv, log = str(req["name"]), [str(a) for a in req["argv"]], str(req["log"])
                except (ValueError, KeyError, TypeError) as exc:
                    say({"name": None, "error": f"malformed request {line[:80]!r}: {exc}"})
                    continue
                out.flush()
                try:
                    pid = os.fork()
                except OSError as exc:
                    say({"name": name, "error": f"fork failed: {exc}"})
                    continue
                if pid == 0:
                    _child(argv, log, run, server)
                children.add(pid)
                say({"name": name, "pid": pid})
        reap()
    return 0


# --------------------------------------------------------------------------------------------------
# the launcher's side
# --------------------------------------------------------------------------------------------------

class ForkedChild:
    """A child of the fork server, seen like a ``subprocess.Popen`` (pid, args, poll, wait, returncode)."""

    def __init__(self, server: ForkServer, pid: int, args: list[str]) -> None:
        self._server = server
        self.pid = pid
        self.args = args
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            self.returncode = self._server.code_of(self.pid)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._server.changed:
            while self.poll() is None:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise subprocess.TimeoutExpired(self.args, timeout)
                self._server.changed.wait(timeout=0.5 if left is None else min(left, 0.5))
        assert self.returncode is not None
        return self.returncode


class ForkServer:
    """The launcher's handle on its fork server: ``fork(name, argv, log)`` starts an agent process."""

    def __init__(self, log_path: Path, argv: Sequence[str] | None = None, *, scenario: str | None = None,
                 controller: str | None = None, t_final: float | None = None) -> None:
        from agent_runtime.contract.run_options import module_argv
        from agent_runtime.system.processes import die_with_parent

        if argv is None:
            argv = module_argv(SERVER_MODULE)
            if scenario is not None:
                argv += [scenario, controller or "-", repr(t_final) if t_final is not None else "-"]
        with open(log_path, "wb") as logf:
            self.proc = subprocess.Popen(list(argv), stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=logf,
                                         preexec_fn=die_with_parent, start_new_session=True)
        self.argv = tuple(argv)
        self.log_path = log_path
        self.changed = threading.Condition()
        self._codes: dict[int, int] = {}
        self._answers: dict[str, dict] = {}
        self._reader = threading.Thread(target=self._read, name="fork-server", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for raw in self.proc.stdout:
            try:
                msg = json.loads(raw)
            except ValueError:
                continue
            with self.changed:
                if msg.get("code") is not None:  # a child's exit, by its field
                    self._codes[int(msg["pid"])] = int(msg["code"])
                elif msg.get("name") is not None:
                    self._answers[msg["name"]] = msg
                self.changed.notify_all()
        with self.changed:
            self.changed.notify_all()

    def code_of(self, pid: int) -> int | None:
        with self.changed:
            if pid in self._codes:
                return self._codes[pid]
            if self.proc.poll() is not None and not self._reader.is_alive():
                return -signal.SIGKILL  # the server is gone: its children died with it (PDEATHSIG)
            return None

    def fork(self, name: str, cmd: Sequence[str], log_path: Path) -> ForkedChild:
        """Fork the child that ``cmd`` (``consensus_argv``: ``python -P -m agent_runtime.cli COMMAND ...``) would
        exec, logging to a file."""
        from agent_runtime.contract.run_options import CLI_MODULE, module_argv

        assert self.proc.stdin is not None
        head = module_argv(CLI_MODULE)
        if list(cmd[1:len(head)]) != head[1:]:
            raise ValueError(f"the fork server runs consensus commands only, not {list(cmd[:len(head)])}")
        line = json.dumps({"name": name, "argv": list(cmd[len(head):]), "log": str(log_path)}) + "\n"
        try:
            self.proc.stdin.write(line.encode())
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError) as exc:
            raise OSError(f"the fork server stopped (see {self.log_path}): {exc}") from None
        deadline = time.monotonic() + STARTED_TIMEOUT
        with self.changed:
            while name not in self._answers:
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    raise OSError(f"the fork server did not start {name} (see {self.log_path})")
                self.changed.wait(timeout=0.5)
            answer = self._answers.pop(name)
        if "pid" not in answer:
            raise OSError(f"the fork server did not start {name}: {answer.get('error')}")
        return ForkedChild(self, int(answer["pid"]), list(cmd))

    def close(self, timeout: float = 5.0) -> None:
        """No more forks: the server leaves once its children ended (they end with the run)."""
        try:
            if self.proc.stdin is not None:
                self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
