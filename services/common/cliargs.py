"""Command-line checks shared by the vdse commands: input and output paths, numbers, help text.

Every check runs before any work and turns a user's mistake into one line naming the option, the path
and the problem (exit code 2 in the CLI), never a traceback:

* the ``type=`` callables (:func:`input_file`, :func:`output_dir`, :func:`output_file`,
  :func:`number`, :func:`integer`, :func:`scenario`) run while argparse parses, have no side effect, and
  raise ``argparse.ArgumentTypeError`` (argparse prints "argument --out: ...");
* :func:`probe_dir` and :func:`probe_file` run after every input is known to be good: they check that
  the output folder (or the output file's folder) can be created and written (a probe file written and
  deleted; the folders they had to create removed again), raising :class:`PathError`.

This module sits in services/common/ (the bottom package) so that `vdse simulate`, whose code lives in
services/sensor_sim/, uses the same checks as the commands in vdse/.
"""
from __future__ import annotations

import argparse
import codecs
import math
import os
import re
import tempfile
from pathlib import Path

from .params import ConfigError

#: what one read of the UTF-8 check takes
_CHUNK = 1 << 20


class PathError(ConfigError):
    """An input or output path the command cannot use (a folder for a file, unwritable, not text, ...)."""


def _os_problem(e: OSError) -> str:
    """The reason of an OSError in words, without Python's ``[Errno N]`` prefix."""
    return e.strerror.lower() if e.strerror else str(e)


def text_problem(path: str | Path) -> str | None:
    """Why ``path`` (an existing, readable file) is not UTF-8 text, or None when it is.

    Parameters
    ----------
    path : str or Path
        The file to check; it is read in chunks of 1 MiB.

    Returns
    -------
    str or None
        E.g. ``"not a text file: byte 0xff at offset 1 is not UTF-8"``; None for UTF-8 text.
    """
    dec = codecs.getincrementaldecoder("utf-8")()
    offset = 0
    with open(path, "rb") as fh:
        while True:
            chunk = fh.read(_CHUNK)
            try:
                dec.decode(chunk, final=not chunk)
            except UnicodeDecodeError as e:
                bad = chunk[e.start] if e.start < len(chunk) else 0
                return f"not a text file: byte 0x{bad:02x} at offset {offset + e.start} is not UTF-8"
            if not chunk:
                return None
            if b"\x00" in chunk:
                return f"not a text file: NUL byte at offset {offset + chunk.index(0)}"
            offset += len(chunk)


def input_problem(path: str | Path, text: bool = True) -> str | None:
    """Why ``path`` cannot be read as an input file, or None when it can.

    Parameters
    ----------
    path : str or Path
        The input file.
    text : bool
        Also require UTF-8 text (a CSV log, a TOML file).

    Returns
    -------
    str or None
        The problem in a few words ("no such file", "is a folder, not a file", "permission denied",
        "not a text file: ..."), or None.
    """
    p = Path(path)
    if str(path) == "":
        return "empty path"
    try:
        if p.is_dir():
            return "is a folder, not a file"
        if not p.exists():
            parent = next((a for a in p.parents if a.exists()), None)
            if parent is not None and not parent.is_dir():
                return f"no such file ({parent} is a file, not a folder)"
            return "no such file"
        if not p.is_file():
            return "not a regular file"
        with open(p, "rb") as fh:
            fh.read(1)
        return text_problem(p) if text else None
    except OSError as e:
        return _os_problem(e)


def _output_problem(path: Path, want_dir: bool) -> str | None:
    """The checks of an output path that need no write: the path and its nearest existing ancestor."""
    if str(path) == "":
        return "empty path"
    try:
        if path.exists():
            if want_dir and not path.is_dir():
                return "is an existing file, not a folder"
            if not want_dir and path.is_dir():
                return "is an existing folder, not a file"
        anc = next((a for a in path.parents if a.exists()), None)
        if anc is not None and not anc.is_dir():
            return f"{anc} is a file, not a folder"
    except OSError as e:
        return _os_problem(e)
    return None


# ------------------------------------------------------------------------------ argparse type= callables
def input_file(text: bool = True, what: str = "file"):
    """An argparse ``type=``: an existing, readable file (UTF-8 text unless ``text`` is False).

    Parameters
    ----------
    text : bool
        Require UTF-8 text.
    what : str
        What the file should be, for the message (e.g. "CSV log", "TOML file").

    Returns
    -------
    callable
        ``str -> str`` raising ``argparse.ArgumentTypeError``.
    """
    def check(value: str) -> str:
        problem = input_problem(value, text)
        if problem:
            hint = f" (expected a {what})" if problem.startswith(("is a folder", "not a")) else ""
            raise argparse.ArgumentTypeError(f"{value}: {problem}{hint}")
        return value
    check.__name__ = what
    return check


def output_dir(value: str) -> str:
    """An argparse ``type=``: a folder to write into (existing or not; not an existing file)."""
    problem = _output_problem(Path(value), want_dir=True)
    if problem:
        raise argparse.ArgumentTypeError(f"{value}: {problem}")
    return value


def output_file(value: str) -> str:
    """An argparse ``type=``: a file to write (existing or not; not an existing folder)."""
    problem = _output_problem(Path(value), want_dir=False)
    if problem:
        raise argparse.ArgumentTypeError(f"{value}: {problem}")
    return value


def scenario(value: str) -> str:
    """An argparse ``type=``: a shipped scenario name (checked later) or a scenario TOML file."""
    if value.endswith(".toml") or "/" in value or os.sep in value or Path(value).exists():
        return input_file(True, "scenario TOML file")(value)
    return value


def number(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False, unit: str = ""):
    """An argparse ``type=``: a finite float within [lo, hi] (lo excluded when ``lo_open``).

    Parameters
    ----------
    lo, hi : float or None
        Bounds (None: unbounded).
    lo_open : bool
        Exclude ``lo`` itself (e.g. "> 0").
    unit : str
        Unit named in the message.

    Returns
    -------
    callable
        ``str -> float`` raising ``argparse.ArgumentTypeError``.
    """
    u = f" {unit}" if unit else ""

    def check(value: str) -> float:
        try:
            v = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {value!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be finite, got {value!r}")
        if lo is not None and (v < lo or (lo_open and v == lo)):
            rng = f"> {lo:g}{u}" if lo_open else f">= {lo:g}{u}"
            raise argparse.ArgumentTypeError(f"must be {rng}" + (f" and <= {hi:g}{u}" if hi is not None else "")
                                             + f", got {value}")
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"must be <= {hi:g}{u}, got {value}")
        return v
    check.__name__ = "number"
    return check


def integer(lo: int | None = None, hi: int | None = None):
    """An argparse ``type=``: an integer within [lo, hi].

    Parameters
    ----------
    lo, hi : int or None
        Inclusive bounds (None: unbounded).

    Returns
    -------
    callable
        ``str -> int`` raising ``argparse.ArgumentTypeError``.
    """
    def check(value: str) -> int:
        try:
            v = int(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {value!r}") from None
        if lo is not None and v < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {v}")
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"must be <= {hi}, got {v}")
        return v
    check.__name__ = "integer"
    return check


#: the simulator's and the pipeline's rate range [Hz] (services/sensor_sim/core.py checks the same)
rate = number(1.0, 10000.0, unit="Hz")
seed = integer(0, 2**63 - 1)
jobs = integer(1, 256)

_BAD_ID = re.compile(r"[/*$?#\s]")


def vehicle_id(value: str) -> str:
    """An argparse ``type=``: one vehicle id (a key chunk: no '/', '*', '$', '?', '#' or blank)."""
    if not value or _BAD_ID.search(value):
        raise argparse.ArgumentTypeError(f"{value!r}: a vehicle id is one key chunk: not empty, no '/', '*', "
                                         "'$', '?', '#' or blank")
    return value


# --------------------------------------------------------------------------------- write probes
def _probe_in(folder: Path, option: str, shown: Path) -> None:
    """Create ``folder`` (and its missing parents), write and delete a probe file in it, then remove the
    folders it created: a check that fails later leaves nothing behind."""
    created: list[Path] = []
    try:
        missing = [a for a in (folder, *folder.parents) if not a.exists()]
        for d in reversed(missing):
            d.mkdir()
            created.append(d)
        fd, name = tempfile.mkstemp(prefix=".vdse-write-probe-", dir=folder)
        try:
            os.write(fd, b"probe")
        finally:
            os.close(fd)
            os.unlink(name)
    except OSError as e:
        at = str(e.filename) if e.filename else ""
        extra = f" ({at})" if at and at != str(shown) and ".vdse-write-probe-" not in at else ""
        raise PathError(f"{option} {shown}: cannot write there: {_os_problem(e)}{extra}") from None
    finally:
        for d in reversed(created):
            try:
                d.rmdir()
            except OSError:
                pass


def probe_dir(path: str | Path, option: str = "--out") -> Path:
    """Check that the output folder ``path`` can be created (if missing) and written: a probe file is
    written and deleted in it. A folder the probe had to create is removed again, so the command creates
    it when its work starts (``mkdir(parents=True, exist_ok=True)``).

    Parameters
    ----------
    path : str or Path
        The output folder.
    option : str
        The option it came from, for the message.

    Returns
    -------
    Path
        The folder.

    Raises
    ------
    PathError
        When it is a file, cannot be created, or cannot be written.
    """
    p = Path(path)
    problem = _output_problem(p, want_dir=True)
    if problem:
        raise PathError(f"{option} {p}: {problem}")
    _probe_in(p, option, p)
    return p


def probe_file(path: str | Path, option: str = "--out") -> Path:
    """Check that the output file ``path`` can be written: its folder can be created (if missing) and
    written, and an existing file is writable. Nothing is left behind (see :func:`probe_dir`).

    Parameters
    ----------
    path : str or Path
        The output file.
    option : str
        The option it came from, for the message.

    Returns
    -------
    Path
        The file.

    Raises
    ------
    PathError
        When it is a folder, its folder cannot be created or written, or it cannot be overwritten.
    """
    p = Path(path)
    problem = _output_problem(p, want_dir=False)
    if problem:
        raise PathError(f"{option} {p}: {problem}")
    _probe_in(p.parent, option, p)
    if p.exists() and not os.access(p, os.W_OK):
        raise PathError(f"{option} {p}: cannot write there: permission denied")
    return p


def probe_files(folder: str | Path, names, option: str = "--out") -> None:
    """Check that none of the files ``names`` that a command writes into ``folder`` is a folder and
    that the existing ones can be overwritten (call after :func:`probe_dir`).

    Parameters
    ----------
    folder : str or Path
        The output folder.
    names : iterable of str
        The file names the command writes there.
    option : str
        The option the folder came from, for the message.

    Raises
    ------
    PathError
        For the first name that is a folder or a read-only file.
    """
    for n in names:
        p = Path(folder) / n
        if p.is_dir():
            raise PathError(f"{option} {folder}: {p} is a folder, the command writes a file there")
        if p.exists() and not os.access(p, os.W_OK):
            raise PathError(f"{option} {folder}: cannot overwrite {p}: permission denied")


# ---------------------------------------------------------------------------------------- help text
class HelpFormatter(argparse.HelpFormatter):
    """argparse's formatter, with " (default: X)" after every option that has a default and whose help
    does not already say it."""

    def _get_help_string(self, action):
        h = action.help or ""
        if (h and h is not argparse.SUPPRESS and action.option_strings and "default" not in h.lower()
                and not any(action.default is v for v in (None, False, argparse.SUPPRESS)) and action.nargs != 0):
            h += " (default: %(default)s)"
        return h
