"""The scenarios that ship with the package, found by name: ``consensus run paper`` from any directory.

They are package data, ``agent_runtime/scenarios/`` (in a checkout a link to the top-level
``scenarios/``, so the README's ``consensus run scenarios/paper.toml`` works as before; a wheel holds
the files themselves), with the JSON Schema ``scenario.schema.json`` beside them.

A scenario argument is a path first: a file of that name wins, always.  Only when no such file
exists does a bare name (no folder in it; ``paper`` or ``paper.toml``) mean the bundled scenario.
"""
from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path

SCHEMA_FILE = "scenario.schema.json"


def bundled_dir() -> Path:
    """Where the bundled scenarios are (a real folder: the package is installed unpacked)."""
    return Path(str(resources.files("agent_runtime").joinpath("scenarios")))


def bundled_scenarios() -> dict[str, Path]:
    """Name (the file's stem) -> path of every bundled scenario, sorted by name."""
    folder = bundled_dir()
    if not folder.is_dir():
        return {}
    return {p.stem: p for p in sorted(folder.glob("*.toml"), key=lambda p: p.stem)}


def _bare(arg: str) -> bool:
    return bool(arg) and "/" not in arg and arg not in (".", "..")


def resolve_scenario(arg: str) -> str:
    """``arg`` itself when it names a file (or is not a bare name); else the bundled scenario it names, if any.

    An unknown bare name is returned unchanged: loading it says it cannot be read and lists the
    bundled names (``missing_hint``).
    """
    if not _bare(arg) or Path(arg).exists():
        return arg
    found = bundled_scenarios().get(arg.removesuffix(".toml"))
    return str(found) if found is not None else arg


def missing_hint(arg: str) -> str:
    """For a scenario argument that names no file: the bundled names, when it looks like one."""
    if not _bare(str(arg)):
        return ""
    names = ", ".join(bundled_scenarios()) or "none"
    return f"; no bundled scenario has that name either (`consensus scenarios` lists them: {names})"


def description(path: Path) -> str:
    """The first line of a scenario's ``description`` (or what is wrong with the file)."""
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        return f"(unreadable: {exc})"
    text = raw.get("description")
    if not isinstance(text, str) or not text.strip():
        return "(no description)"
    return text.strip().splitlines()[0]


__all__ = ["SCHEMA_FILE", "bundled_dir", "bundled_scenarios", "description", "missing_hint", "resolve_scenario"]
