"""The real Rerun viewer, headless: can it render here, and a PNG of what a user sees.

The viewer runs without a GPU or a display as long as some Vulkan adapter
exists (Debian's mesa-vulkan-drivers gives a software one, llvmpipe).  Without
one, rerun 0.41 falls back to OpenGL and panics on its first frame ("Failed to
get render context").  :class:`HeadlessViewer` starts the viewer itself, with
its log captured in a temporary file, so that such a failure becomes one
:class:`ViewerUnavailable` line instead of a Rust backtrace on the terminal
and a "transport error" from the client.

``rerun --headless FILE --screenshot-to`` fires before the chunks are fetched,
so the viewer-control API (``rerun.experimental.ViewerClient``) is used to
wait for the data first.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

from agent_runtime.core.errors import ConsensusError, ViewerError, ViewerUnavailable, raise_if
from agent_runtime.system.outputs import Output, output_problems
from agent_runtime.system.processes import free_port, stop_process_groups

#: Seconds for the viewer to start and answer its first request (llvmpipe on 2 busy cores is slow).
START_TIMEOUT = 60.0
STOP_TIMEOUT = 5.0
NO_ADAPTER = "no usable graphics adapter: install mesa-vulkan-drivers"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

# What rerun 0.41 writes when no graphics path works: the OpenGL fallback's panic,
# and wgpu's words when no adapter exists at all (e.g. with --renderer vulkan).
_GRAPHICS_FAILURE_TEXTS = (
    "failed to get render context",
    "failed to create render state",
    "no graphics adapter",
    "no wgpu adapter",
    "no suitable adapter",
    "failed to find an appropriate adapter",
)
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_PANIC = re.compile(r"panicked at '(?P<msg>[^\n]*)'|panicked at [^\n]*:\n(?P<msg2>[^\n]+)")
_ADAPTER = re.compile(r'backend: (?P<backend>\w+), device_type: (?P<device>\w+), name: "(?P<name>[^"]*)"')


def graphics_failure_in_log(log: str) -> str | None:
    """What the viewer's own log says went wrong with graphics, or None if it names no such failure.

    Reading text on purpose: rerun 0.41 reports a missing or unusable adapter
    only as a panic message.  Its exit status (102) is the same for every panic,
    and the client sees just a dropped connection, so the log is the only
    signal that tells "no graphics here" from a bug in the viewer.
    """
    text = _ANSI.sub("", log)
    if not any(s in text.lower() for s in _GRAPHICS_FAILURE_TEXTS):
        return None
    seen = []
    if (a := _ADAPTER.search(text)) is not None:
        seen.append(f"the viewer got {a['name']} on backend {a['backend']}")
    if (p := _PANIC.search(text)) is not None:
        seen.append(f"stopped: {p['msg'] or p['msg2']}")
    return " and ".join(seen) or "the viewer's log names a graphics failure"


def _last_words(log: str) -> str:
    """The panic message, else the last non-empty line of a viewer log."""
    text = _ANSI.sub("", log)
    if (p := _PANIC.search(text)) is not None:
        return f"it stopped: {p['msg'] or p['msg2']}"
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return lines[-1] if lines else "no output"


class HeadlessViewer:
    """A headless ``rerun`` viewer process that we own, and a ``ViewerClient`` connected to it.

    Its output goes to a temporary file (read when it fails, never shown);
    its process group is killed on :meth:`close`.  Every failure is a
    :class:`ViewerUnavailable` (this machine cannot run it) or a
    :class:`ViewerError` (it crashed or did not answer), one line each.
    """

    def __init__(self, *, window_size: tuple[int, int] | None = None, timeout: float = START_TIMEOUT) -> None:
        exe = shutil.which("rerun")
        if exe is None:
            raise ViewerUnavailable("no `rerun` executable on PATH: install rerun-sdk in this environment")
        port = free_port()
        self.url = f"rerun+http://127.0.0.1:{port}/proxy"
        cmd = [exe, "--headless", "--port", str(port), "--hide-welcome-screen"]
        if window_size is not None:
            cmd += ["--window-size", f"{window_size[0]}x{window_size[1]}"]
        env = dict(os.environ, RERUN_ANALYTICS="0", RERUN_APP_ONLY="true", NO_COLOR="1")
        self._log = tempfile.TemporaryFile()
        # Own session: the `rerun` entry point starts the viewer binary as a child, and
        # close() must take both down.
        self._proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
                                      env=env, start_new_session=True)
        try:
            self.client = self._connect(timeout)
        except BaseException:
            self.close()
            raise

    def _connect(self, timeout: float) -> Any:
        from rerun.experimental import ViewerClient

        deadline = time.monotonic() + timeout
        while True:
            if self._proc.poll() is not None:
                raise self._failure()
            try:
                client = ViewerClient.connect(self.url)
                client.get_state()
                return client
            except (ConnectionError, TimeoutError):
                pass  # not listening yet, or it just died: poll() tells
            if time.monotonic() >= deadline:
                raise ViewerError(f"the Rerun viewer did not answer on {self.url} within {timeout:g} s")
            time.sleep(0.2)

    def _failure(self) -> ViewerError:
        """The error for a viewer process that has exited."""
        self._log.seek(0)
        log = self._log.read().decode(errors="replace")
        seen = graphics_failure_in_log(log)
        if seen is not None:
            return ViewerUnavailable(f"{NO_ADAPTER} ({seen})")
        return ViewerError(f"the Rerun viewer exited with status {self._proc.returncode} ({_last_words(log)})")

    def call(self, method: str, *args: Any) -> Any:
        """``client.<method>(*args)``; if the viewer died meanwhile, say why instead of "transport error"."""
        try:
            return getattr(self.client, method)(*args)
        except Exception:
            try:
                self._proc.wait(timeout=2.0)  # the connection drops a moment before the exit
            except subprocess.TimeoutExpired:
                raise  # still running: the error is the client's own
            raise self._failure() from None

    def close(self) -> None:
        """Stop the viewer and its launcher (SIGTERM, then SIGKILL). Idempotent."""
        stop_process_groups([self._proc], STOP_TIMEOUT)
        self._log.close()

    def __enter__(self) -> HeadlessViewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def probe_viewer(*, timeout: float = START_TIMEOUT) -> str | None:
    """Why the real viewer cannot render on this machine, or None if it can.

    Starts a headless viewer and has it render one frame into a PNG.  Only
    what this machine lacks is returned as a reason (no usable graphics
    adapter, no ``rerun`` executable); a viewer that crashes for another
    reason or does not answer raises :class:`ViewerError`.
    """
    try:
        with HeadlessViewer(timeout=timeout) as viewer:
            png = viewer.call("take_screenshot")
    except ViewerUnavailable as exc:
        return str(exc)
    if not bytes(png).startswith(PNG_MAGIC):
        raise ViewerError(f"the Rerun viewer's screenshot is not a PNG (starts with {bytes(png)[:8]!r})")
    return None


def screenshot(recording: str | Path, out_png: str | Path, *, window_size: tuple[int, int] | None = None,
               settle: float = 3.0, timeout: float = 60.0) -> list[str]:
    """Save a screenshot of ``recording`` to ``out_png``; return the names of the views shown.

    ``window_size`` is the viewer's size in logical points (``None``: its default).
    Raises :class:`ViewerUnavailable` when this machine cannot run the viewer,
    :class:`ViewerError` when it fails or a view reports a problem.
    """
    rec = Path(recording)
    problems = [] if rec.is_file() else [f"no such recording: {rec}"]
    problems += output_problems([Output(out_png, "screenshot")], inputs={rec: "the recording that is to be shown"})
    raise_if(problems, ConsensusError)  # before the viewer starts: it would fail after its slow start
    out_png = Path(out_png).resolve()  # the viewer process writes it
    with HeadlessViewer(window_size=window_size) as viewer:
        viewer.call("open", str(rec))
        deadline = time.monotonic() + timeout
        while viewer.call("get_state").loading and time.monotonic() < deadline:
            time.sleep(0.25)
        time.sleep(settle)  # chunks are fetched on demand once the views ask for them
        state = viewer.call("get_state")
        broken = {v.name: v.reports for v in state.views if v.reports}
        if broken:
            raise ViewerError([f"view {name!r}: {reports}" for name, reports in broken.items()],
                              header=f"{rec}: the viewer reports problems")
        viewer.call("save_screenshot", str(out_png))
        return [v.name for v in state.views]


__all__ = ["HeadlessViewer", "probe_viewer", "screenshot", "graphics_failure_in_log", "NO_ADAPTER", "START_TIMEOUT"]
