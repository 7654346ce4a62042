"""Writing a file so that a reader never sees half of it: one home for the atomic write.

Every process of a run reads files other processes write (results, summaries,
the ready file, cached designs, tables): each is written beside its target
under a temporary name and renamed over it (``os.replace`` is atomic on one
file system), so a reader finds the old file, the whole new one, or none.
"""
from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


def _temporary(path: Path) -> Path:
    # hidden, and per process: two writers of one target never share a temporary file
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


@contextmanager
def replacing(path: str | os.PathLike, *, mode: int | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``, on failure it is removed.

    For writers that need a path of their own (a CSV writer, Parquet); ``mode``
    sets the file's permissions before it becomes visible.
    """
    dest = Path(path)
    tmp = _temporary(dest)
    try:
        yield tmp
        if mode is not None:
            os.chmod(tmp, mode)
        os.replace(tmp, dest)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_atomic(path: str | os.PathLike, data: bytes | str, *, mode: int | None = None) -> Path:
    """Write ``data`` (text as UTF-8) to ``path`` atomically; return the path."""
    with replacing(path, mode=mode) as tmp:
        if isinstance(data, str):
            tmp.write_text(data, encoding="utf-8")
        else:
            tmp.write_bytes(data)
    return Path(path)


def write_json_atomic(path: str | os.PathLike, payload: Any, *, indent: int | None = 1, **dumps: Any) -> Path:
    """``payload`` as JSON, written atomically (``dumps`` go to ``json.dumps``, e.g. ``default=``)."""
    return write_atomic(path, json.dumps(payload, indent=indent, **dumps) + ("\n" if indent is not None else ""))


__all__ = ["replacing", "write_atomic", "write_json_atomic"]
