"""Named memory layouts for the compiled kernels: numpy record types generated from the config dataclasses
and from the wire schema's field names, so no kernel reads a hand-numbered slot.

Every field is float64 (flags are 0.0/1.0, a ``str`` config choice is its index in the field's ``choices``):
a record is then a plain float64 buffer under a name for each part, which numba reads as ``rec.name`` and
which converts to and from the wire's maps without per-field type dispatch.

* :func:`config_dtype` / :func:`pack_config`: a kernel's parameters from one or more config dataclasses;
* :class:`WireLayout`: a record of wire fields (per-wheel names ``X_fl .. X_rr`` as one field ``X`` of
  shape (4,), a list of 9 as shape (9,)), with :meth:`WireLayout.pack` (map -> record) and
  :meth:`WireLayout.unpack` (record -> map);
* :func:`new_record`: a zeroed record (a ``np.recarray`` under ``NUMBA_DISABLE_JIT=1``, where plain Python
  needs attribute access to the fields);
* :func:`as_record` and :class:`KernelStep`: a stage core's call of its kernel on the float64 buffers of its
  records. numba types a float64 array argument from a cached fingerprint, but a record argument through
  its dtype each call (~3 us a record); so the core passes the buffers and the kernel's adapter views each
  one as its record (``as_record(buf, STATE)``), which the kernel reads by field name as before.
"""
from __future__ import annotations

import dataclasses
import struct
from operator import itemgetter
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from .jit import COMPILED, njit
from .params import WHEELS

F8 = np.float64


def _field_spec(name: str, value: Any, meta: Mapping) -> tuple:
    if dataclasses.is_dataclass(value):
        return (name, config_dtype(type(value)))
    if isinstance(value, tuple):
        return (name, F8, (len(value),))
    if isinstance(value, str):
        if not meta.get("choices"):
            raise TypeError(f"config field {name!r}: a str field needs metadata 'choices' to be packed")
        return (name, F8)
    if isinstance(value, (bool, int, float)):
        return (name, F8)
    raise TypeError(f"config field {name!r} of type {type(value).__name__} cannot be packed")


def config_dtype(*classes, extra: Sequence[str | tuple] = ()) -> np.dtype:
    """The record type of one or more config dataclasses (their fields in order) plus ``extra`` fields.

    Parameters
    ----------
    *classes : dataclass types
        Each field becomes a record field: float, int and bool -> float64; a tuple of n numbers -> (n,);
        a str with ``choices`` metadata -> float64 (its index); a nested dataclass -> a nested record.
    extra : sequence of str, (name, shape) or (name, dtype) tuples
        Derived values the kernel needs beside the config (e.g. a slip stiffness computed at start-up), or
        nested records (e.g. the vehicle's).

    Returns
    -------
    numpy.dtype
        A structured dtype of float64 fields.
    """
    specs = []
    for cls in classes:
        default = cls()
        for f in dataclasses.fields(cls):
            specs.append(_field_spec(f.name, getattr(default, f.name), f.metadata))
    for e in extra:
        if isinstance(e, str):
            specs.append((e, F8))
        elif isinstance(e[1], np.dtype):
            specs.append((e[0], e[1]))
        else:
            specs.append((e[0], F8, e[1]))
    return np.dtype(specs)


def new_record(dtype: np.dtype, n: int | None = None) -> np.ndarray:
    """A zeroed record array of shape (1,) (or (n,)): what kernels take as parameters, states and I/O.

    Parameters
    ----------
    dtype : numpy.dtype
        The record type.
    n : int, optional
        Number of records (vehicles); default one.

    Returns
    -------
    numpy.ndarray
        Shape (1,) or (n,); a ``np.recarray`` view when the kernels run uncompiled.
    """
    arr = np.zeros(1 if n is None else n, dtype)
    return arr if COMPILED else arr.view(np.recarray)


def as_kernel_arg(arr: np.ndarray) -> np.ndarray:
    """``arr`` as a kernel takes it: a plain structured array compiled (fast argument typing), a recarray
    uncompiled (attribute access)."""
    if COMPILED:
        return arr.view(np.ndarray) if isinstance(arr, np.recarray) else arr
    return arr if isinstance(arr, np.recarray) else arr.view(np.recarray)


if COMPILED:
    @njit
    def as_record(buf, dtype):
        """The record of type ``dtype`` over the float64 buffer ``buf`` (a view: writing a field writes ``buf``).

        Parameters
        ----------
        buf : (dtype.itemsize // 8,) float64 array
            C-contiguous.
        dtype : numpy.dtype
            A record type of float64 fields (a module constant in a kernel).

        Returns
        -------
        record
            ``buf.view(dtype)[0]`` (an ``np.record`` of a recarray view under ``NUMBA_DISABLE_JIT=1``).
        """
        return buf.view(dtype)[0]
else:
    def as_record(buf, dtype):  # noqa: D103 - the same function uncompiled (attribute access needs np.record)
        return buf.view(dtype).view(np.recarray)[0]


def _fill(rec, cfg) -> None:
    for f in dataclasses.fields(cfg):
        if f.name not in rec.dtype.names:
            continue
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            _fill(rec[f.name], v)
        elif isinstance(v, str):
            rec[f.name] = float(f.metadata["choices"].index(v))
        else:
            rec[f.name] = v


def pack_config(dtype: np.dtype, *configs, **extra) -> np.ndarray:
    """A parameter record of ``dtype`` filled from config instances and derived ``extra`` values.

    Parameters
    ----------
    dtype : numpy.dtype
        From :func:`config_dtype`.
    *configs : dataclass instances
        Their fields fill the record fields of the same name.
    **extra : float or array
        Derived values, by record field name.

    Returns
    -------
    numpy.ndarray
        Shape (1,).
    """
    rec = np.zeros(1, dtype)
    for cfg in configs:
        _fill(rec[0], cfg)
    for k, v in extra.items():
        if k not in dtype.names:
            raise KeyError(f"{k!r} is not a field of the parameter record ({', '.join(dtype.names)})")
        rec[0][k] = v
    return as_kernel_arg(rec)


def choice_index(cls, name: str, value: str) -> float:
    """The float code a kernel compares a str choice with: ``choice_index(FrictionConfig, "block3_rule", "paper")``."""
    meta = {f.name: f.metadata for f in dataclasses.fields(cls)}[name]
    return float(meta["choices"].index(value))


def _getter(keys: Sequence[str]) -> Callable[[Mapping], tuple]:
    """``m -> tuple(m[k] for k in keys)`` (KeyError for a missing key), by :func:`operator.itemgetter`."""
    if len(keys) == 1:
        get1 = itemgetter(keys[0])
        return lambda m: (get1(m),)
    return itemgetter(*keys) if keys else (lambda m: ())


class WireLayout:
    """A record of wire fields, and its conversion to and from the wire's maps.

    Parameters
    ----------
    fields : iterable of (name, size)
        ``size`` 0: a scalar field ``name``; 4: the per-wheel fields ``name_fl .. name_rr`` as one field
        ``name`` of shape (4,); any other n: a list field ``name`` of n numbers.
    optional : mapping, optional
        Fields that a map may lack, with the default value used then; each adds a flag field
        ``has_<name>`` (1.0 when the map had it).
    """

    def __init__(self, fields: Iterable[tuple[str, int]], optional: Mapping[str, float] | None = None):
        self.fields = tuple(fields)
        self.optional = dict(optional or {})
        specs = []
        for name, size in self.fields:
            specs.append((name, F8) if size == 0 else (name, F8, (size,)))
        specs += [(f"has_{name}", F8) for name in self.optional]
        self.dtype = np.dtype(specs)
        self.width = self.dtype.itemsize // 8
        # flat order of the float64 buffer: (wire key, size); size 0 scalar, 4 wheels, n list
        self._keys: list[tuple[str, int, str]] = []
        for name, size in self.fields:
            if size == 0:
                self._keys.append((name, 0, name))
            elif size == 4:
                self._keys += [(f"{name}_{w}", 0, name) for w in WHEELS]
            else:
                self._keys.append((name, size, name))
        self.names = tuple(k for k, _, _ in self._keys)
        sizes = dict(self.fields)
        self._flags = [f"{n}_{WHEELS[0]}" if sizes[n] == 4 else n for n in self.optional]
        # the flat slots of each wire key in order (scalars and lists), then the flags: every slot once
        self._lists = []            # (index among the keys, slot, size) of the list fields
        i = 0
        for j, (key, size, _) in enumerate(self._keys):
            if size:
                self._lists.append((j, i, size))
            i += size or 1
        assert i + len(self._flags) == self.width
        # unpack_buffer: per list field, the slots of the scalars before it and its own; then the rest
        self._runs: list[tuple[slice, slice]] = []
        k = 0
        for _, slot, size in self._lists:
            self._runs.append((slice(k, slot), slice(slot, slot + size)))
            k = slot + size
        self._rest = slice(k, None)
        self._get = _getter([key for key, _, _ in self._keys])
        self._struct = struct.Struct(f"={self.width}d")     # packs / unpacks the whole buffer at once
        opt = self.optional
        self._defaults = {key: [opt[name]] * size if size else opt[name] for key, size, name in self._keys
                          if name in opt}

    @classmethod
    def of_fields(cls, field_names: Iterable[str], optional: Mapping[str, float] | None = None) -> "WireLayout":
        """The layout of wire field names in order, the per-wheel ``X_fl .. X_rr`` grouped as ``X``;
        a name listed as ``"cov:9"`` is a list field of 9 numbers."""
        out: list[tuple[str, int]] = []
        names = list(field_names)
        i = 0
        while i < len(names):
            n = names[i]
            if ":" in n:
                base, size = n.split(":")
                out.append((base, int(size)))
                i += 1
                continue
            base = n[: -len(WHEELS[0]) - 1] if n.endswith(f"_{WHEELS[0]}") else None
            if base is not None and names[i:i + 4] == [f"{base}_{w}" for w in WHEELS]:
                out.append((base, 4))
                i += 4
            else:
                out.append((n, 0))
                i += 1
        return cls(out, optional)

    def new(self) -> np.ndarray:
        """A zeroed record of this layout, shape (1,)."""
        return new_record(self.dtype)

    def pack(self, m: Mapping[str, Any]) -> np.ndarray:
        """The record of map ``m`` (shape (1,)); a missing field other than an optional one raises KeyError."""
        buf = np.empty(self.width)
        self.pack_into(m, buf)
        return as_kernel_arg(buf.view(self.dtype))

    def pack_into(self, m: Mapping[str, Any], buf: np.ndarray) -> None:
        """Map ``m`` into the float64 buffer of a record of this layout (every slot is written).

        Parameters
        ----------
        m : mapping
            Wire keys -> numbers (a sequence for a list field); an optional field may be missing (its
            default is used and its flag is 0), any other missing one raises KeyError.
        buf : (width,) float64 array
            The record's buffer.
        """
        flags = [1.0 if first in m else 0.0 for first in self._flags]
        try:
            vals = self._get(m if all(flags) else {**self._defaults, **m})
        except KeyError:            # an optional field that lacks a wheel other than its flag's
            if not (all(flags) and self._defaults):
                raise
            vals = self._get({**self._defaults, **m})
        if self._lists:
            parts, k = [], 0
            for j, _, _ in self._lists:
                parts += vals[k:j]
                parts += vals[j]
                k = j + 1
            parts += vals[k:]
            vals = parts
        try:
            self._struct.pack_into(buf, 0, *vals, *flags)
        except struct.error:        # not all floats, or a list of another length: numpy's conversion
            buf[:] = np.array([*vals, *flags], dtype=F8)     # (its result, or its error)

    def unpack(self, rec: np.ndarray, into: dict | None = None) -> dict:
        """The map of record ``rec`` (shape (1,)): wire keys -> float (list of floats for a list field)."""
        return self.unpack_buffer(np.frombuffer(rec, F8), into)

    def unpack_buffer(self, buf: np.ndarray, into: dict | None = None) -> dict:
        """The map of a record's float64 buffer: wire keys -> float (list of floats for a list field).

        Parameters
        ----------
        buf : (width,) float64 array
            The record's buffer.
        into : dict, optional
            Fill this dict (default: a new one).

        Returns
        -------
        dict
            In the order of :attr:`names`.
        """
        flat = self._struct.unpack_from(buf)
        if self._runs:
            vals = []
            for scalars, lst in self._runs:
                vals += flat[scalars]
                vals.append(list(flat[lst]))
            vals += flat[self._rest]
        else:
            vals = flat
        if into is None:
            return dict(zip(self.names, vals))
        into.update(zip(self.names, vals))
        return into


def topic_layout(topic: str) -> WireLayout:
    """The :class:`WireLayout` of a wire topic's payload fields, in the order of ``schema.FIELDS``.

    Parameters
    ----------
    topic : str
        One of ``schema.TOPICS``.

    Returns
    -------
    WireLayout
    """
    from .schema import FIELDS
    names = [f"{f.name}:9" if f.kind == "floats9" else f.name for f in FIELDS[topic]]
    return WireLayout.of_fields(names)


def columns_to_records(layout: WireLayout, columns: Mapping[str, np.ndarray]) -> np.ndarray:
    """A record array (n,) of ``layout`` from log columns (one array per wire name; optional fields may be
    absent, their flag is then 0).

    Parameters
    ----------
    layout : WireLayout
    columns : mapping of str to (n,) arrays

    Returns
    -------
    numpy.ndarray
        Shape (n,), for a kernel that loops over samples.
    """
    n = len(next(iter(columns.values())))
    arr = np.zeros(n, layout.dtype)
    sizes = dict(layout.fields)
    for name, size in layout.fields:
        keys = [f"{name}_{w}" for w in WHEELS] if size == 4 else [name]
        if name in layout.optional and keys[0] not in columns:
            arr[name] = layout.optional[name]
            continue
        if size == 4:
            arr[name] = np.stack([np.asarray(columns[k], dtype=F8) for k in keys], axis=-1)
        else:
            arr[name] = np.asarray(columns[name], dtype=F8) if size == 0 else np.asarray(columns[name], dtype=F8)
    for name in layout.optional:
        first = f"{name}_{WHEELS[0]}" if sizes[name] == 4 else name
        arr[f"has_{name}"] = 1.0 if first in columns else 0.0
    return as_kernel_arg(arr)


def records_to_columns(layout: WireLayout, arr: np.ndarray) -> dict[str, np.ndarray]:
    """Log columns (one array per wire name) of a record array of ``layout``.

    Parameters
    ----------
    layout : WireLayout
    arr : numpy.ndarray
        Shape (n,).

    Returns
    -------
    dict of str to (n,) arrays (a list field gives an (n, size) array)
    """
    arr = np.asarray(arr)
    out: dict[str, np.ndarray] = {}
    for name, size in layout.fields:
        if size == 4:
            for j, w in enumerate(WHEELS):
                out[f"{name}_{w}"] = np.ascontiguousarray(arr[name][:, j])
        else:
            out[name] = np.array(arr[name])
    return out


class KernelStep:
    """A stage core's ``step(state, inputs) -> (new_state, outputs)`` around its kernel, on float64 buffers.

    The kernel's adapter ``on_buffers(params, state, inputs, outputs)`` takes the records' float64 buffers
    and calls the kernel on their records (:func:`as_record`). Per call: the state's buffer is copied (the
    caller's state is not modified; the copy is the new state), the input map is packed into a buffer held
    here, the outputs are written into another one held here (zeroed first, as a new record would be) and
    unpacked into a new dict.

    Parameters
    ----------
    on_buffers : callable
        The kernel's adapter, in place on the state buffer.
    params : numpy.ndarray
        The stage's parameter record (shape (1,)); read at each call (a view of its buffer).
    inputs, outputs : WireLayout
        Of the kernel's input and output records.
    """

    def __init__(self, on_buffers: Callable, params: np.ndarray, inputs: WireLayout, outputs: WireLayout):
        self.on_buffers = on_buffers
        self.params = params
        self._params_buf = np.frombuffer(params, F8)
        self.inputs, self.outputs = inputs, outputs
        self._in = np.zeros(inputs.width)
        self._out = np.zeros(outputs.width)

    def __call__(self, state: np.ndarray, inputs: Mapping[str, Any]) -> tuple[np.ndarray, dict]:
        """One step.

        Parameters
        ----------
        state : numpy.ndarray
            The stage's state record (shape (1,)); not modified.
        inputs : mapping
            The input message's fields.

        Returns
        -------
        (numpy.ndarray, dict)
            The new state (a record of the state's type, shape (1,); a recarray uncompiled) and the output
            message's fields.
        """
        buf = np.frombuffer(state, F8).copy()       # (a view of a record type checks more, ~3 us)
        self.inputs.pack_into(inputs, self._in)
        out = self._out
        out.fill(0.0)
        self.on_buffers(self._params_buf, buf, self._in, out)
        return as_kernel_arg(np.frombuffer(buf, state.dtype)), self.outputs.unpack_buffer(out)
