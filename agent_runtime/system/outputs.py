"""Every file or folder a command will write, really tried before the command starts its work.

Permission bits do not answer "can I write there?": root passes every ``os.access`` check, and
``/proc`` or ``/sys`` refuse files whatever the bits say.  So each output is tried the way the
writers use it: the missing folders are created, a file is created (``O_EXCL``, a name nobody
uses) in the folder that will hold the output and removed again, an existing output file is opened
for writing (without truncating it), and whatever this check created is removed.  What cannot be
written is one line naming the option, the path, what was expected and what was found.

This module imports nothing of ours (it is on the lowest floor): it returns the problems as text
and each entry point raises them in its own error family, all at once.
"""
from __future__ import annotations

import os
import secrets
import stat
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Output:
    """One path a command will write.

    ``what`` names it for the user (the option, e.g. ``"--csv"``).  ``folder``: a folder the
    command creates and fills (a run's folder), else a file.  ``keep``: an existing file is
    refused, with this hint (e.g. ``"pass --force to overwrite it"``); None: it is overwritten.
    """

    path: str | Path
    what: str
    folder: bool = False
    keep: str | None = None


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a named pipe"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "something that is not a regular file"


def _try_folder(folder: Path, label: str) -> str | None:
    """Create ``folder`` (and its missing parents) and a file in it, then remove all that was created."""
    base = folder
    missing: list[Path] = []
    while not base.exists() and base != base.parent:
        missing.append(base)
        base = base.parent
    if not base.is_dir():
        return f"{label}: expected {base} to be a folder, found a file"
    created: list[Path] = []
    try:
        for d in reversed(missing):
            try:
                d.mkdir()
            except FileExistsError:  # made by someone else meanwhile: fine, not ours to remove
                continue
            except OSError as exc:
                return f"{label}: cannot create its folder {d} ({exc.strerror or exc})"
            created.append(d)
        probe = folder / f".probe-{os.getpid()}-{secrets.token_hex(4)}"
        try:
            fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except OSError as exc:
            return f"{label}: its folder {folder} is not writable (creating a file there failed: " \
                   f"{exc.strerror or exc})"
        os.close(fd)
        os.unlink(probe)
        return None
    finally:
        for d in reversed(created):
            try:
                d.rmdir()
            except OSError:
                pass


def _file_problem(o: Output, p: Path) -> str | None:
    label = f"{o.what} {p}"
    try:
        st = p.stat()
    except FileNotFoundError:
        st = None
    except OSError as exc:  # e.g. a path through a file: ENOTDIR
        st = None
        if not isinstance(exc, NotADirectoryError):
            return f"{label}: cannot look at it ({exc.strerror or exc})"
    if st is not None and stat.S_ISDIR(st.st_mode):
        return f"{label}: expected a file to write, found a directory"
    if st is not None and not stat.S_ISREG(st.st_mode):
        return f"{label}: expected a regular file to write, found {_kind(st.st_mode)}"
    if st is not None and o.keep is not None:
        return f"{label}: exists; {o.keep}"
    problem = _try_folder(p.parent if str(p.parent) else Path("."), label)
    if problem is None and st is not None:
        try:  # the writer opens it for writing: try that too, without truncating it
            os.close(os.open(p, os.O_WRONLY))
        except OSError as exc:
            return f"{label}: exists and cannot be written ({exc.strerror or exc})"
    return problem


def _folder_problem(o: Output, p: Path) -> str | None:
    label = f"{o.what} {p}"
    if p.exists() and not p.is_dir():
        return f"{label}: expected a folder, found a file"
    return _try_folder(p, label)


def output_problems(outputs: Iterable[Output], *, inputs: Mapping[str | Path, str] | None = None) -> list[str]:
    """What is wrong with each output (empty: every one can be written), one line per problem.

    ``inputs`` maps files the command reads to what they are (``"the scenario file itself"``): an
    output that is one of them is refused, and so is one path given for two outputs.
    """
    protected = {}
    for path, description in (inputs or {}).items():
        if str(path) and Path(path).exists():
            protected[Path(path).resolve()] = description
    problems: list[str] = []
    seen: dict[Path, str] = {}
    for o in outputs:
        if o.path is None:
            continue
        if str(o.path) == "":
            problems.append(f"{o.what}: expected a {'folder' if o.folder else 'file'} name, found an empty string")
            continue
        p = Path(o.path)
        where = p.resolve()
        if where in protected:
            problems.append(f"{o.what} {p}: expected a new file, found {protected[where]}")
            continue
        if where in seen:
            problems.append(f"{o.what} {p}: the same file as {seen[where]}")
            continue
        seen[where] = o.what
        problem = _folder_problem(o, p) if o.folder else _file_problem(o, p)
        if problem is not None:
            problems.append(problem)
    return problems


__all__ = ["Output", "output_problems"]
