"""The one ``njit`` of the project: every compiled kernel is declared with :func:`njit`.

Kernels are compiled by numba (a required dependency) with IEEE arithmetic (``fastmath=False``: no
reassociation, no fused multiply-add contraction, so a kernel gives the same bits inlined or not) and numpy's
error model (``x / 0`` gives inf or nan instead of raising). ``NUMBA_DISABLE_JIT=1`` runs the same code as
plain Python, for debugging; :data:`COMPILED` says which is in use.

The compile cache is correct across edits. numba's file cache checks only the source file of the function
it compiles, so a kernel that calls a function of another module would keep its old machine code after that
callee changed (numba docs, "Caching limitations"). Here the cache key of every kernel carries a hash of its
own module's source and, transitively, of every project module that module imports (found from its
``import`` statements, so constants imported from another module count too): an edit anywhere in that
closure compiles anew instead of loading stale code. The hash is put into the kernel's ``__qualname__``,
which numba uses to name its cache entry.
"""
from __future__ import annotations

import hashlib
import importlib.util
import os
import re
import sys
from functools import lru_cache
from pathlib import Path

import numba
import numpy as np

#: True when the kernels are compiled (False under ``NUMBA_DISABLE_JIT=1``).
COMPILED = not numba.config.DISABLE_JIT

#: Top-level packages of the project whose modules enter the cache key.
PROJECT_PACKAGES = ("services", "vdse")

_OPTIONS = dict(cache=True, fastmath=False, error_model="numpy")


def _module_file(name: str) -> Path | None:
    """The source file of module ``name``, without importing it (None when it is not a project module)."""
    if name.split(".")[0] not in PROJECT_PACKAGES:
        return None
    mod = sys.modules.get(name)
    origin = getattr(mod, "__file__", None)
    if origin is None:
        try:
            spec = importlib.util.find_spec(name)
        except (ImportError, ValueError):
            return None
        origin = spec.origin if spec is not None else None
    return Path(origin) if origin and origin.endswith(".py") else None


#: ``import a.b, c`` and ``from .x import (y, z)`` statements (parenthesised names may span lines). A text scan,
#: not a parse: ~20x faster at start-up, and what it may over-match (an import written in a docstring) only
#: makes the hash cover one more module, never one less.
_IMPORT_RE = re.compile(r"^[ \t]*(?:from[ \t]+(\.*[\w.]*)[ \t]+import[ \t]+(\([^)]*\)|[^\n#;]*)"
                        r"|import[ \t]+([^\n#;]*))", re.M)


def _imports(name: str, source: str) -> set[str]:
    """The project modules that module ``name`` imports (absolute and relative imports, any nesting)."""
    path = _module_file(name)
    package = name if path is not None and path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for frm, names, plain in _IMPORT_RE.findall(source):
        if plain:
            out.update(n.split()[0] for n in plain.split(",") if n.strip())
            continue
        base = frm.lstrip(".")
        level = len(frm) - len(base)
        if level:
            parts = package.split(".")
            parts = parts[: len(parts) - level + 1]
            base = ".".join(parts + ([base] if base else []))
        out.add(base)
        out.update(f"{base}.{n.split()[0]}" for n in names.strip("()").replace("\\\n", " ").split(",")
                   if n.strip())                                 # `from pkg import module`
    return {m for m in out if m and _module_file(m) is not None}


@lru_cache(maxsize=None)
def source_hash(name: str) -> str:
    """Hash of module ``name``'s source and of every project module it imports, transitively."""
    seen: dict[str, bytes] = {}
    todo = [name]
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        path = _module_file(m)
        if path is None:
            continue
        data = path.read_bytes()
        seen[m] = data
        todo.extend(_imports(m, data.decode("utf-8")))
    h = hashlib.sha1()
    for m in sorted(seen):
        h.update(m.encode() + b"\0" + hashlib.sha1(seen[m]).digest())
    return h.hexdigest()[:12]


def njit(fn=None, **options):
    """Compile ``fn`` as a kernel (use as ``@njit`` or ``@njit(inline="always")``).

    Parameters
    ----------
    fn : callable, optional
        The Python function; numba-compilable code.
    **options
        Further numba options (``inline``); ``cache``, ``fastmath`` and ``error_model`` are fixed.

    Returns
    -------
    numba dispatcher
        The compiled function (plain Python under ``NUMBA_DISABLE_JIT=1``).
    """
    if fn is None:
        return lambda f: njit(f, **options)
    if COMPILED and os.environ.get("VDSE_JIT_CACHE", "1") != "0":
        fn.__qualname__ = f"{fn.__qualname__}_{source_hash(fn.__module__)}"
    opts = dict(_OPTIONS)
    opts.update(options)
    if os.environ.get("VDSE_JIT_CACHE", "1") == "0":
        opts["cache"] = False
    return numba.njit(**opts)(fn)


def ufunc(kernel, nargs: int):
    """Kernel ``kernel`` of ``nargs`` float arguments as a numpy ufunc (the same code, broadcast over arrays).

    The ufunc is built on its first call: building it (compiling, or loading from the cache, its
    element-wise loop) takes a few tenths of a second, which a stage process that never calls it must not
    pay before it serves.

    Parameters
    ----------
    kernel : numba dispatcher
        A scalar kernel made by :func:`njit`.
    nargs : int
        Its number of float64 arguments.

    Returns
    -------
    callable
        Called as a ufunc (``np.vectorize`` of the plain function under ``NUMBA_DISABLE_JIT=1``).
    """
    return _LazyUfunc(getattr(kernel, "py_func", kernel), nargs)


class _LazyUfunc:
    """A numpy ufunc of a scalar function, built on the first call (see :func:`ufunc`)."""

    def __init__(self, fn, nargs: int):
        self._fn, self._nargs, self._ufunc = fn, nargs, None
        self.__doc__, self.__name__ = fn.__doc__, fn.__name__

    def __call__(self, *args, **kwargs):
        if self._ufunc is None:
            if not COMPILED:
                self._ufunc = np.vectorize(self._fn, otypes=[float])
            else:
                self._ufunc = numba.vectorize([f"f8({', '.join(['f8'] * self._nargs)})"],
                                              cache=os.environ.get("VDSE_JIT_CACHE", "1") != "0")(self._fn)
        return self._ufunc(*args, **kwargs)
