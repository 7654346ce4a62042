"""The design-cache file: one agent's design as the agents of a run share it (``agent/design_cache.py``).

``<cache>/<key>.design`` is msgpack: an envelope ``{"v", "typ", "key", "body",
"sha256"}`` around the body ``{"plant", "options", "origin", "dynamics",
"report_body", "error"}``.  ``plant`` and ``options`` are the exact canonical
forms the design was made for (:func:`plant_form`, :func:`canonical`: numbers
as their float64/complex128 bits); ``origin`` names the agent whose design
process computed it; then either the design (``dynamics``:
``LocalDynamics.to_dict()`` without the agent id, and ``report_body``: the
report without its header, which names no agent) or the design process's
refusal (``error``).

:meth:`DesignFile.from_bytes` checks the schema, the SHA-256 of the body and
every field's type, and raises ``DesignFileError`` saying what is wrong; what
the file was made for (key, plant, options) is for the cache to compare.
"""
from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from agent_runtime.core.design_options import DesignOptions
from agent_runtime.core.errors import ConsensusError
from agent_runtime.core.plant import Plant
from agent_runtime.system.files import write_atomic

CACHE_SCHEMA = 2  # 2: the report's body instead of the whole report (a hit never reads a report's text)
FILE_TYPE = "design-cache"


class DesignFileError(ConsensusError):
    """A design-cache file that is not one of this schema, or is damaged."""


def canonical(value: Any, where: str) -> Any:
    """A msgpack-able, exact and deterministic form of one option value (numbers as float64/complex128 bits)."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return [type(value).__name__] + [[f.name, canonical(getattr(value, f.name), f"{where}.{f.name}")]
                                         for f in dataclasses.fields(value)]
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.dtype.kind not in "biufc":
        raise TypeError(f"design key: {where} = {value!r} ({type(value).__name__}) has no canonical form")
    arr = np.ascontiguousarray(arr, dtype=np.complex128 if arr.dtype.kind == "c" else np.float64)
    return [arr.dtype.str, list(arr.shape), arr.tobytes()]


def plant_form(plant: Plant) -> list[Any]:
    """The plant's matrices A, B, C in canonical form (its name is not part of it)."""
    return [canonical(getattr(plant, name), f"plant.{name}") for name in ("A", "B", "C")]


@dataclass(frozen=True)
class DesignFile:
    """One cached design (or refusal) and what it was made for."""

    key: str
    plant: list[Any]  # plant_form of the plant it was made for
    options: Any  # canonical(DesignOptions) it was made for
    origin: str  # the agent whose design process computed it
    dynamics: dict[str, Any] | None = None
    report_body: str | None = None
    error: str | None = None  # the design process's refusal, kept like a design

    @classmethod
    def made(cls, key: str, plant: Plant, options: DesignOptions, origin: str, *,
             dynamics: dict[str, Any] | None = None, report_body: str | None = None,
             error: str | None = None) -> "DesignFile":
        return cls(key=key, plant=plant_form(plant), options=canonical(options, "options"), origin=origin,
                   dynamics=dynamics, report_body=report_body, error=error)

    def to_bytes(self) -> bytes:
        body = msgpack.packb({"plant": self.plant, "options": self.options, "origin": self.origin,
                              "dynamics": self.dynamics, "report_body": self.report_body, "error": self.error})
        return msgpack.packb({"v": CACHE_SCHEMA, "typ": FILE_TYPE, "key": self.key, "body": body,
                              "sha256": hashlib.sha256(body).hexdigest()})

    def write(self, path: str | Path) -> None:
        write_atomic(path, self.to_bytes())  # a reader sees the old file or the whole new one

    @classmethod
    def from_bytes(cls, data: bytes) -> "DesignFile":
        try:
            outer = msgpack.unpackb(data)
        except Exception as exc:  # msgpack raises several types for truncated or garbled data
            raise DesignFileError(f"not a cache file ({type(exc).__name__})") from None
        if not isinstance(outer, dict) or outer.get("typ") != FILE_TYPE or outer.get("v") != CACHE_SCHEMA:
            raise DesignFileError(f"not a design cache file of schema {CACHE_SCHEMA}")
        body_bytes = outer.get("body")
        if not isinstance(body_bytes, bytes) or hashlib.sha256(body_bytes).hexdigest() != outer.get("sha256"):
            raise DesignFileError("its body does not match its SHA-256 (corrupted)")
        try:
            body = msgpack.unpackb(body_bytes)
        except Exception as exc:
            raise DesignFileError(f"its body is not readable ({type(exc).__name__})") from None
        if not isinstance(body, dict):
            raise DesignFileError("its body is not a map")
        problems = []
        if not isinstance(outer.get("key"), str):
            problems.append("it names no key")
        if not isinstance(body.get("origin"), str):
            problems.append("it names no origin")
        if not isinstance(body.get("plant"), list):
            problems.append("it names no plant")
        if body.get("error") is not None:
            if not isinstance(body["error"], str):
                problems.append("its error is not a text")
        else:
            if not isinstance(body.get("dynamics"), dict):
                problems.append("its dynamics are not a map")
            if not isinstance(body.get("report_body"), str):
                problems.append("it has no report")
        if problems:
            raise DesignFileError("; ".join(problems))
        return cls(key=outer["key"], plant=body["plant"], options=body.get("options"), origin=body["origin"],
                   dynamics=body.get("dynamics"), report_body=body.get("report_body"), error=body.get("error"))

    @classmethod
    def read(cls, path: str | Path) -> "DesignFile | None":
        """The file at ``path``; None if there is none; ``DesignFileError`` if it cannot be used."""
        try:
            data = Path(path).read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise DesignFileError(f"unreadable ({exc})") from None
        return cls.from_bytes(data)


__all__ = ["CACHE_SCHEMA", "DesignFile", "DesignFileError", "canonical", "plant_form"]
