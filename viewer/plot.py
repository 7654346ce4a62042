"""The paper's figure fig:simu from recordings: outputs of all agents vs time.

One panel per .rrd (typically one run under ctr:state and one under
ctr:output), the average as a dashed line, agent colours as in the recording.
matplotlib is an optional extra and is imported only when plotting.

``plot_figure`` (what ``consensus plot`` calls) draws the readable part of a
damaged recording and returns a warning for it; ``plot_outputs`` refuses a
damaged recording.  Both check the output path (and its image format) before
reading any recording.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agent_runtime.contract.exit_codes import ExitCode
from agent_runtime.core.errors import ConsensusError

from . import readback

_CONTROLLER_TITLES = {
    "state": "state feedback (ctr:state)",
    "output": "dynamic output feedback (ctr:output)",
    "static": "static output feedback (thm:static-output)",
}


def controller_title(kinds: Sequence[str | None]) -> str:
    """A panel title naming the controller(s) found in a recording."""
    uniq = sorted({k for k in kinds if k})
    if not uniq:
        return "controller unknown"
    if len(uniq) == 1:
        return _CONTROLLER_TITLES.get(uniq[0], uniq[0])
    return "mixed controllers: " + ", ".join(_CONTROLLER_TITLES.get(k, k) for k in uniq)


@dataclass(frozen=True)
class PlotResult:
    """The figure written, and one warning per damaged recording it was drawn from."""

    path: Path
    warnings: tuple[str, ...]

    @property
    def exit_code(self) -> int:
        """0 when every recording was complete, ``readback.EXIT_DAMAGED`` otherwise."""
        return readback.EXIT_DAMAGED if self.warnings else ExitCode.OK


def plot_outputs(recordings: Sequence[str | Path], out_png: str | Path, titles: Sequence[str] | None = None) -> Path:
    """Draw fig:simu: one panel per recording with every agent's outputs and the average.

    A damaged recording raises ``readback.DamagedRecordingError`` (``plot_figure`` salvages).
    """
    return _plot(recordings, out_png, titles, salvage=False).path


def plot_figure(recordings: Sequence[str | Path], out_png: str | Path,
                titles: Sequence[str] | None = None) -> PlotResult:
    """``consensus plot``: like ``plot_outputs``, drawing what is readable of a damaged recording."""
    return _plot(recordings, out_png, titles, salvage=True)


def _plot(recordings: Sequence[str | Path], out_png: str | Path, titles: Sequence[str] | None,
          salvage: bool) -> PlotResult:
    if not recordings:
        raise ConsensusError("plot_outputs needs at least one recording")
    if titles is not None and len(titles) != len(recordings):
        raise ConsensusError(f"{len(titles)} titles for {len(recordings)} recordings")
    readback.check_outputs(list(recordings), [(out_png, "figure")])
    try:
        # Figure + Agg canvas directly: no pyplot global state, no display needed.
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise ConsensusError("plot_outputs needs matplotlib (the optional 'plot' extra): pip install matplotlib") from exc

    n = len(recordings)
    fig = Figure(figsize=(5.2 * n, 3.8), dpi=150, constrained_layout=True)
    canvas = FigureCanvasAgg(fig)
    out = Path(out_png)
    fmt = out.suffix.lstrip(".").lower()
    supported = canvas.get_supported_filetypes()
    if fmt not in supported:
        raise ConsensusError(f"figure {out}: expected an image file name ending in one of "
                             f"{', '.join('.' + k for k in sorted(supported))}, found {out.suffix or 'no suffix'!r}")
    # Every recording opens (exists, is an .rrd) before the slow part starts.
    problems = []
    for path in recordings:
        try:
            readback.check_recording_path(path)
        except ConsensusError as err:
            problems.extend(err.problems)
    if problems:
        raise ConsensusError(problems)
    warnings: list[str] = []
    axes = fig.subplots(1, n, squeeze=False)[0]
    for k, (path, ax) in enumerate(zip(recordings, axes)):
        result = readback.read_table(path)
        if result.damaged and not salvage:
            raise readback.DamagedRecordingError(f"{result.warning}; `consensus plot` draws the readable part")
        if result.warning:
            warnings.append(result.warning)
        tr = result.table
        agents = readback.read_agents(path, salvage=salvage)
        info = readback.read_run_info(path, salvage=salvage)
        if tr["t"].size == 0:
            raise ConsensusError(f"{path}: the recording holds no agent outputs"
                                 + (f" ({result.warning})" if result.warning else ""))
        multi = int(tr["channel"].max()) > 1
        for a in agents:
            for c in np.unique(tr["channel"][tr["agent"] == a["id"]]):
                sel = (tr["agent"] == a["id"]) & (tr["channel"] == c)
                cols = a["colors"] or [(80, 80, 80)]
                rgb = np.asarray(cols[min(int(c) - 1, len(cols) - 1)]) / 255.0
                label = f"{a['name']} · y{int(c)}" if multi else a["name"]
                ax.plot(tr["t"][sel], tr["y"][sel], color=rgb, lw=1.4, label=label)
        avg = info["average"]
        avg_label = info["average_label"] or "average"
        for c, v in enumerate(avg):
            ax.axhline(
                v,
                color="0.35",
                ls="--",
                lw=1.2,
                label=f"{avg_label} = {v:.4g}" if c == 0 or not multi else None,
                zorder=3,  # on top: the curves converge onto it
            )
        title = titles[k] if titles is not None else controller_title([a["controller"] for a in agents])
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("time t [s]")
        ax.set_ylabel("outputs $y_i(t)$")
        ax.set_xlim(float(tr["t"].min()), float(tr["t"].max()))
        ax.grid(True, alpha=0.3)
        if sum(len(np.unique(tr["channel"][tr["agent"] == a["id"]])) for a in agents) <= 12:
            ax.legend(fontsize=7, loc="best", framealpha=0.85)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    return PlotResult(path=out, warnings=tuple(warnings))


__all__ = ["plot_outputs", "plot_figure", "PlotResult", "controller_title"]
