"""The paper's figure fig:simu from recordings: outputs of all agents vs time.

One panel per .rrd (typically one run under ctr:state and one under
ctr:output), the average as a dashed line, agent colours as in the recording.
matplotlib is an optional extra and is imported only when plotting.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from agent_runtime.errors import ConsensusError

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


def plot_outputs(recordings: Sequence[str | Path], out_png: str | Path, titles: Sequence[str] | None = None) -> Path:
    """Draw fig:simu: one panel per recording with every agent's outputs and the average."""
    if not recordings:
        raise ConsensusError("plot_outputs needs at least one recording")
    if titles is not None and len(titles) != len(recordings):
        raise ConsensusError(f"{len(titles)} titles for {len(recordings)} recordings")
    try:
        # Figure + Agg canvas directly: no pyplot global state, no display needed.
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise ConsensusError("plot_outputs needs matplotlib (the optional 'plot' extra): pip install matplotlib") from exc

    n = len(recordings)
    fig = Figure(figsize=(5.2 * n, 3.8), dpi=150, constrained_layout=True)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, n, squeeze=False)[0]
    for k, (path, ax) in enumerate(zip(recordings, axes)):
        tr = readback.read_trajectories(path)
        agents = readback.read_agents(path)
        info = readback.read_run_info(path)
        if tr["t"].size == 0:
            raise ConsensusError(f"{path}: the recording holds no agent outputs")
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
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    return out


__all__ = ["plot_outputs", "controller_title"]
