"""What a screenshot of the viewer shows: how many pixels of each agent's colour, and whether it is blank."""
from __future__ import annotations

from pathlib import Path

import numpy as np

AGENT_PIXELS = 300  # pixels of one agent's colour: line plots and graph nodes drawn, not the UI's accents


def agent_pixels(png: Path, tol: int = 30) -> list[int]:
    """How many pixels show each of the four agents' colours (within ``tol`` per channel)."""
    from PIL import Image

    from viewer.recording import agent_color

    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    return [int((np.abs(img - np.array(agent_color(i))).max(axis=2) <= tol).sum()) for i in range(1, 5)]


def drawn(png: Path) -> bool:
    """Every agent's data is drawn in the screenshot ``png`` (it exists and shows each colour enough)."""
    return png.exists() and min(agent_pixels(png)) >= AGENT_PIXELS


def not_blank(png: Path) -> float:
    from PIL import Image

    return float(np.asarray(Image.open(png).convert("L"), dtype=float).std())
