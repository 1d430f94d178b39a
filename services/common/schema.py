"""The wire schema of the pipeline, defined once (documented in docs/pipeline.md).

Every message is a msgpack map (encoding ``application/msgpack``) published on
``vdse/<vehicle-id>/<topic>``. Field names are the log format's column names (:mod:`services.common.logformat`):
measured names on ``sensors``, ``true_*`` on ``truth``, estimate names on the stage outputs. Every
message also carries the envelope fields

===========  ======  ==========================================================================
``seq``      int     sample index (>= 0), the join key between topics
``t``        float   sample time [s]
``schema``   int     :data:`SCHEMA_VERSION`
``stage``    str     producing stage (``sensor_sim``, ``tire_force_rls``, ``state_ckf``, ``mu_sp``)
``run``      str     optional: id of the run (chosen by the source, copied downstream)
``impl``     str     optional: implementation of the producing stage (e.g. ``mu_sp:ss``)
``src``      str     optional: the producing process (random per process; tells two copies of a stage apart)
===========  ======  ==========================================================================

``seq`` is at most :data:`MAX_SEQ` (2^63 - 1: a signed 64-bit integer everywhere, so ``seq + 1`` and the
stats stay encodable). A payload longer than :data:`MAX_PAYLOAD` of its topic is rejected (``too_large``)
by :func:`check_size` before it is decoded (the stages call it in Zenoh's callback thread).

A message that does not fit is rejected with :class:`SchemaError`; its ``reason`` is one of
:data:`REASONS` and is what the stages count (``rejected`` counters). Unknown extra fields are allowed
(at most ``MAX_EXTRA_FIELDS``) and ignored. Decoding never raises anything but :class:`SchemaError`.

The codec is msgspec's msgpack decoder and encoder (C): for our maps ~2.5x faster to decode and ~3.5x to
encode than msgpack-python, the same bytes out and the same Python objects in (`bench/codec.py`); any
msgpack implementation reads and writes the wire format.
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from typing import Annotated, Any, Mapping, Union

import msgspec

from .logformat import MEASURED, TRUTH, per_wheel

SCHEMA_VERSION = 1
ENCODING = "application/msgpack"
_DECODER = msgspec.msgpack.Decoder(dict[str, Any])   # a map with str keys; values as msgpack-python gives them
_ANY_DECODER = msgspec.msgpack.Decoder()             # what a rejected payload is (for its reason)
_ENCODER = msgspec.msgpack.Encoder()     # float -> float64, int -> the smallest int, str -> str

#: Reasons a message is rejected (the keys of the ``rejected`` counters).
REASONS = ("malformed", "not_a_map", "bad_version", "missing_field", "wrong_type", "not_finite",
           "out_of_range")

#: Reasons found before decoding (:func:`check_size`); counted in the same ``rejected`` counters.
SIZE_REASONS = ("too_large",)

TOPICS = ("sensors", "truth", "tire_force", "state", "mu")

#: Envelope fields other than ``t`` (``t`` is listed in every topic's fields).
ENVELOPE = ("seq", "schema", "stage", "run", "impl", "src")

#: The largest ``seq`` accepted (int64).
MAX_SEQ = 2**63 - 1

#: topic -> the largest payload accepted [bytes]: about 10x the largest valid message (with every optional
#: field, long ``run``/``impl``/``src`` strings and a few extra fields: 335 B sensors, 706 B truth, 346 B
#: tire_force, 749 B state, 438 B mu). What a stage buffers per message is bounded by it.
MAX_PAYLOAD = {"sensors": 4096, "truth": 8192, "tire_force": 4096, "state": 8192, "mu": 4096}
MAX_PAYLOAD_OTHER = 8192     # any other topic (diagnostics, a topic another implementation adds) [bytes]
#: Unknown fields a message may carry beyond its topic's and the envelope's (the shipped stages send none):
#: a decoded field takes ~100 B in memory against ~6 B on the wire, so without a count cap an 8 KB payload
#: of small extra fields decoded to ~75 KB, and a stage's buffers of them to ~150 MB per topic and vehicle.
MAX_EXTRA_FIELDS = 32


def max_payload(topic: str) -> int:
    """The largest payload accepted on ``topic`` [bytes] (:data:`MAX_PAYLOAD`, else ``MAX_PAYLOAD_OTHER``).

    Parameters
    ----------
    topic : str

    Returns
    -------
    int
    """
    return MAX_PAYLOAD.get(topic, MAX_PAYLOAD_OTHER)


@dataclass(frozen=True)
class Field:
    name: str
    kind: str = "float"          # "float" | "floats9" (list of 9 floats) | "int" | "str"
    lo: float | None = None
    hi: float | None = None
    required: bool = True
    unit: str = ""
    doc: str = ""


def _f(name, lo=None, hi=None, unit="", doc=""):
    return Field(name, "float", lo, hi, True, unit, doc)


def _opt(name, lo=None, hi=None, unit="", doc=""):
    """An optional float field: what a stage adds to its topic beyond the first schema, so that another
    implementation of the stage that does not send it stays compatible (consumers fall back)."""
    return Field(name, "float", lo, hi, False, unit, doc)


_BIG = 1e6  # generous sanity bound for estimates that have no physical limit worth checking

_SENSOR_RANGES = {
    "t": (None, None, "s", "sample time"),
    "steer": (-1.0, 1.0, "rad", "front road-wheel angle"),
    "ax": (-50.0, 50.0, "m/s^2", "longitudinal acceleration"),
    "ay": (-50.0, 50.0, "m/s^2", "lateral acceleration"),
    "yaw_rate": (-5.0, 5.0, "rad/s", "yaw rate"),
}
for _w in per_wheel("omega"):
    _SENSOR_RANGES[_w] = (-5.0, 1000.0, "rad/s", "wheel spin rate")
for _w in per_wheel("torque"):
    _SENSOR_RANGES[_w] = (-5000.0, 5000.0, "N m", "wheel torque (drive - brake)")

SENSORS = tuple(_f(n, *_SENSOR_RANGES[n]) for n in MEASURED)

TRUTH_FIELDS = (_f("t", unit="s"),) + tuple(_f(n, doc="simulator truth") for n in TRUTH)

_FLAG = (0.0, 1.0)

TIRE_FORCE = (_f("t", unit="s"),
              *(_f(n, -_BIG, _BIG, "N", "longitudinal tire force (RLS)") for n in per_wheel("fx")),
              *(_f(n, -_BIG, _BIG, "N", "vertical load") for n in per_wheel("fz")),
              *(_opt(n, 0.0, _BIG, "N", "standard deviation of the longitudinal tire force") for n in per_wheel("fx_std")),
              _opt("recovering", *_FLAG, "-", "1.0 while the estimate settles after an input gap"))

STATE = (_f("t", unit="s"),
         _f("vx", -150.0, 150.0, "m/s", "longitudinal velocity"),
         _f("vy", -150.0, 150.0, "m/s", "lateral velocity"),
         _f("yaw_rate", -10.0, 10.0, "rad/s", "yaw rate (filtered)"),
         _f("beta", -math.pi, math.pi, "rad", "sideslip angle"),
         *(_f(n, -_BIG, _BIG, "N", "longitudinal tire force") for n in per_wheel("fx")),
         *(_f(n, -_BIG, _BIG, "N", "lateral tire force (model, not a log column)") for n in per_wheel("fy")),
         *(_f(n, -_BIG, _BIG, "N", "vertical load") for n in per_wheel("fz")),
         *(_f(n, -_BIG, _BIG, "-", "slip ratio") for n in per_wheel("slip")),
         *(_f(n, -_BIG, _BIG, "rad", "slip angle") for n in per_wheel("alpha")),
         Field("cov", "floats9", -_BIG, _BIG, True, "", "row-major 3x3 covariance of [vx, vy, r]"),
         *(_opt(n, 0.0, _BIG, "N", "standard deviation of the longitudinal tire force") for n in per_wheel("fx_std")),
         _opt("low_speed", *_FLAG, "-", "1.0 below the speed where v_y, beta, slips and slip angles are held"),
         _opt("ay", -50.0, 50.0, "m/s^2", "the measured lateral acceleration of this sample (the axles' side force)"),
         _opt("recovering", *_FLAG, "-", "1.0 while the estimate settles after an input gap"),
         _opt("nis", 0.0, _BIG, "-", "normalised innovation squared of this update (chi-square with nis_dof degrees)"),
         _opt("nis_dof", 0.0, 10.0, "-", "number of measurement rows of this update"),
         _opt("yaw_rate_offset", -0.5, 0.5, "rad/s", "the gyro's offset as the filter knows it (the gyro reads yaw_rate + this)"),
         _opt("yaw_rate_offset_std", 0.0, 0.5, "rad/s", "standard deviation of yaw_rate_offset (0: not estimated, taken as 0)"),
         _opt("ax_bias", -2.5, 2.5, "m/s^2", "the longitudinal accelerometer's bias as the filter knows it, the road's grade in it (a_x reads the car's acceleration + this; +-2.5: a 25 % grade)"),
         _opt("ax_bias_std", 0.0, 2.5, "m/s^2", "standard deviation of ax_bias (0: not estimated)"))

MU = (_f("t", unit="s"),
      *(_f(n, 0.0, 5.0, "-", "peak friction coefficient, best estimate") for n in per_wheel("mu")),
      *(_opt(n, 0.0, 5.0, "-", "lower end of the 90 % interval of the peak friction") for n in per_wheel("mu_lo")),
      *(_opt(n, 0.0, 5.0, "-", "upper end of the 90 % interval of the peak friction") for n in per_wheel("mu_hi")),
      *(_f(n, *_FLAG, "-", "1.0 when the interval is narrower than the configured width") for n in per_wheel("mu_valid")),
      _opt("recovering", *_FLAG, "-", "1.0 while the estimate settles after an input gap"))

ENVELOPE_FIELDS = (Field("seq", "int", 0, MAX_SEQ, True, "", "sample index"),
                   Field("schema", "int", None, None, True, "", "schema version"),
                   Field("stage", "str", required=True, doc="producing stage"),
                   Field("run", "str", required=False, doc="run id"),
                   Field("impl", "str", required=False, doc="implementation of the producing stage"),
                   Field("src", "str", required=False, doc="producing process (random per process)"))

#: topic -> payload fields (envelope fields are added to all)
FIELDS: dict[str, tuple[Field, ...]] = {
    "sensors": SENSORS, "truth": TRUTH_FIELDS, "tire_force": TIRE_FORCE, "state": STATE, "mu": MU,
}

#: topic -> producing stage
PRODUCER = {"sensors": "sensor_sim", "truth": "sensor_sim", "tire_force": "tire_force_rls",
            "state": "state_ckf", "mu": "mu_sp"}

STAGES = ("sensor_sim", "tire_force_rls", "state_ckf", "mu_sp")


def key(vehicle_id: str, topic: str) -> str:
    return f"vdse/{vehicle_id}/{topic}"


def alive_key(vehicle_id: str, stage: str) -> str:
    return f"vdse/{vehicle_id}/alive/{stage}"


def stats_key(vehicle_id: str, stage: str) -> str:
    return f"vdse/{vehicle_id}/stats/{stage}"


#: key -> vehicle id, :func:`vehicle_of`'s memo of str keys (a stage asks it several times per message): at
#: most _VEHICLE_OF_KEYS keys of at most _VEHICLE_OF_KEY_LEN characters, emptied when full
_VEHICLE_OF: dict[str, str] = {}
_VEHICLE_OF_KEYS = 4096
_VEHICLE_OF_KEY_LEN = 128


def vehicle_of(key_expr: str) -> str:
    """``vdse/<id>/...`` -> ``<id>`` (any other key: "")."""
    vid = _VEHICLE_OF.get(key_expr) if key_expr.__class__ is str else None
    if vid is None:
        parts = str(key_expr).split("/")
        vid = parts[1] if len(parts) > 2 and parts[0] == "vdse" else ""
        if key_expr.__class__ is str and len(key_expr) <= _VEHICLE_OF_KEY_LEN:
            if len(_VEHICLE_OF) >= _VEHICLE_OF_KEYS:
                _VEHICLE_OF.clear()
            _VEHICLE_OF[key_expr] = vid
    return vid


class SchemaError(ValueError):
    def __init__(self, reason: str, detail: str = "", field: str | None = None):
        assert reason in REASONS or reason in SIZE_REASONS, reason
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.field = field
        self.detail = detail


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_field(f: Field, v: Any) -> Any:
    if f.kind == "str":
        if not isinstance(v, str):
            raise SchemaError("wrong_type", f"field '{f.name}' must be a string, got {type(v).__name__}", f.name)
        return v
    if f.kind == "int":
        if isinstance(v, bool) or not isinstance(v, int):
            raise SchemaError("wrong_type", f"field '{f.name}' must be an integer, got {type(v).__name__}", f.name)
        if f.lo is not None and v < f.lo:
            raise SchemaError("out_of_range", f"field '{f.name}' = {v} < {f.lo}", f.name)
        if f.hi is not None and v > f.hi:
            raise SchemaError("out_of_range", f"field '{f.name}' = {v} > {f.hi}", f.name)
        return v
    if f.kind == "floats9":
        if not isinstance(v, (list, tuple)) or len(v) != 9:
            raise SchemaError("wrong_type", f"field '{f.name}' must be a list of 9 numbers", f.name)
        out = [_check_float(f, x) for x in v]
        return out
    return _check_float(f, v)


def _check_float(f: Field, v: Any) -> float:
    if not _is_number(v):
        raise SchemaError("wrong_type", f"field '{f.name}' must be a number, got {type(v).__name__}", f.name)
    x = float(v)
    if not math.isfinite(x):
        raise SchemaError("not_finite", f"field '{f.name}' = {x}", f.name)
    if (f.lo is not None and x < f.lo) or (f.hi is not None and x > f.hi):
        raise SchemaError("out_of_range", f"field '{f.name}' = {x} outside [{f.lo}, {f.hi}]", f.name)
    return x


def _full_validate(topic: str, msg: Any) -> dict:
    """Field-by-field check: the reference, and the path that names what is wrong."""
    if not isinstance(msg, Mapping):
        raise SchemaError("not_a_map", f"payload is a {type(msg).__name__}, not a map")
    if "schema" not in msg:
        raise SchemaError("missing_field", "field 'schema' is missing", "schema")
    if isinstance(msg["schema"], bool) or msg["schema"] != SCHEMA_VERSION:
        raise SchemaError("bad_version", f"schema {msg['schema']!r}, expected {SCHEMA_VERSION}", "schema")
    if len(msg) > _MAX_FIELDS[topic]:
        raise SchemaError("too_large", f"{len(msg)} fields, at most {_MAX_FIELDS[topic]} accepted (the topic's, "
                          f"the envelope's and {MAX_EXTRA_FIELDS} others)")
    _scan(topic, msg)       # raises what the loop below would raise, several times faster (a flood of garbage)
    out = dict(msg)
    for f in ENVELOPE_FIELDS + FIELDS[topic]:
        if f.name not in msg:
            if f.required:
                raise SchemaError("missing_field", f"field '{f.name}' is missing", f.name)
            continue
        out[f.name] = _check_field(f, msg[f.name])
    return out


def _scan(topic: str, msg: Mapping) -> None:
    """Raise the error :func:`_full_validate`'s loop would raise first, if any: a float already in range is
    passed over inline, every other value goes through :func:`_check_field` (the same order, the same
    error)."""
    for name, f, lo, hi in _SCAN[topic]:
        if name not in msg:
            if f.required:
                raise SchemaError("missing_field", f"field '{name}' is missing", name)
            continue
        v = msg[name]
        if lo is not None and v.__class__ is float and lo <= v <= hi:
            continue
        _check_field(f, v)


def _bounds(f: Field) -> tuple[str, float, float]:
    """(name, lo, hi) with open bounds as +-max float: inf and NaN then fail ``lo <= x <= hi`` too."""
    big = sys.float_info.max
    return (f.name, -big if f.lo is None else float(f.lo), big if f.hi is None else float(f.hi))


#: topic -> (required float fields as (name, lo, hi), floats9 fields as (name, lo, hi), optional float fields
#: as (name, lo, hi)) for :func:`_fast_ok`
_FAST = {t: (tuple(_bounds(f) for f in flds if f.kind == "float" and f.required),
             tuple(_bounds(f) for f in flds if f.kind == "floats9"),
             tuple(_bounds(f) for f in flds if f.kind == "float" and not f.required))
         for t, flds in FIELDS.items()}
assert all(f.kind in ("float", "floats9") for flds in FIELDS.values() for f in flds)
assert all(f.required for flds in FIELDS.values() for f in flds if f.kind == "floats9")
#: topic -> (names of required float fields, names of floats9 fields, names of optional float fields), for
#: :func:`make_message`
_NAMES = {t: tuple(tuple(b[0] for b in part) for part in parts) for t, parts in _FAST.items()}


def _typed_decoder(topic: str) -> msgspec.msgpack.Decoder:
    """A msgspec decoder of ``topic``'s message as a Struct built from :data:`FIELDS`: every float in its
    bounds (open bounds as +-max float, so NaN and inf fail), ``cov`` a list of 9 such floats, ``seq`` an
    int >= 0, ``schema`` an int, ``stage`` a str, ``run``/``impl`` a str or absent, no other field. What
    it accepts, :func:`_full_validate` accepts with the same result (ints taken as floats, as there); what
    it refuses goes to the untyped path, which names the reason (and passes unknown fields through)."""
    floats, lists, optional = _FAST[topic]
    f64 = lambda lo, hi: Annotated[float, msgspec.Meta(ge=lo, le=hi)]  # noqa: E731
    fields = [(n, f64(lo, hi)) for n, lo, hi in floats]
    fields += [(n, Annotated[list[f64(lo, hi)], msgspec.Meta(min_length=9, max_length=9)]) for n, lo, hi in lists]
    fields += [("seq", Annotated[int, msgspec.Meta(ge=0, le=MAX_SEQ)]), ("schema", int), ("stage", str)]
    fields += [(n, Union[f64(lo, hi), msgspec.UnsetType], msgspec.UNSET) for n, lo, hi in optional]
    fields += [("run", Union[str, msgspec.UnsetType], msgspec.UNSET),
               ("impl", Union[str, msgspec.UnsetType], msgspec.UNSET),
               ("src", Union[str, msgspec.UnsetType], msgspec.UNSET)]
    struct = msgspec.defstruct(f"{topic.title().replace('_', '')}Message", fields, forbid_unknown_fields=True)
    return msgspec.msgpack.Decoder(struct)


_TYPED = {t: _typed_decoder(t) for t in FIELDS}
#: topic -> (name, field, lo, hi) in _full_validate's order; lo/hi only for plain float fields (else None)
_SCAN = {t: tuple((f.name, f) + (_bounds(f)[1:] if f.kind == "float" else (None, None))
                  for f in ENVELOPE_FIELDS + FIELDS[t]) for t in FIELDS}
#: topic -> the most fields a message may have (its topic's, the envelope's and MAX_EXTRA_FIELDS)
_MAX_FIELDS = {t: len(FIELDS[t]) + len(ENVELOPE) + MAX_EXTRA_FIELDS for t in FIELDS}
_UNSET = msgspec.UNSET
_MAP_FIRST = frozenset(range(0x80, 0x90)) | {0xDE, 0xDF}    # the first byte of a msgpack map


def _fast_ok(topic: str, msg: Any) -> bool:
    """True when ``msg`` certainly passes :func:`_full_validate` unchanged (every number already a float
    in range, envelope well typed). False means "not sure": the full check then decides and says why.

    One loop over precomputed bounds instead of a type dispatch per field. :func:`decode` uses it for
    messages the typed decoder refused (e.g. ones with extra fields); :func:`validate` for decoded maps."""
    if type(msg) is not dict or len(msg) > _MAX_FIELDS[topic]:
        return False
    get = msg.get
    seq = get("seq")
    if type(seq) is not int or seq < 0 or seq > MAX_SEQ or get("schema") != SCHEMA_VERSION or type(get("schema")) is not int \
            or type(get("stage")) is not str:
        return False
    run = get("run", "")
    impl = get("impl", "")
    if type(run) is not str or type(impl) is not str or type(get("src", "")) is not str:
        return False
    floats, lists, optional = _FAST[topic]
    try:
        for name, lo, hi in floats:
            v = msg[name]
            if v.__class__ is not float or not lo <= v <= hi:
                return False
        for name, lo, hi in optional:
            v = get(name, 0.0)
            if v.__class__ is not float or not lo <= v <= hi:
                return False
        for name, lo, hi in lists:
            v = msg[name]
            if v.__class__ is not list or len(v) != 9:
                return False
            for x in v:
                if x.__class__ is not float or not lo <= x <= hi:
                    return False
    except KeyError:
        return False
    return True


def validate(topic: str, msg: Any) -> dict:
    """Check a decoded message against the schema of ``topic``; returns a clean copy (floats as float)."""
    if _fast_ok(topic, msg):
        return dict(msg)
    return _full_validate(topic, msg)


def check_size(topic: str, payload) -> None:
    """Raise ``SchemaError("too_large")`` when ``payload`` is longer than :data:`MAX_PAYLOAD` of ``topic``."""
    n = len(payload)
    if n > MAX_PAYLOAD.get(topic, MAX_PAYLOAD_OTHER):
        raise SchemaError("too_large", f"payload of {n} bytes, at most {max_payload(topic)} accepted")


#: The map of a typed decoder's struct, in its fields' order, the optional fields that were absent (``UNSET``)
#: left out: :func:`msgspec.to_builtins` (the struct's values are floats, ints, strs and a list of floats, which
#: it gives back as they are; the list as a new one).
_typed_to_map = msgspec.to_builtins


def decode_valid(topic: str, payload: bytes) -> dict | None:
    """The message when ``payload`` is certainly valid (the typed decoder, C, takes it: what the shipped
    stages and the simulator send), else None: then :func:`decode` decides (it may still accept it, e.g.
    with extra fields) and names the reason. Never raises. The cheap first look at an input (a flood of
    garbage costs a C decode attempt per message here)."""
    try:
        obj = _TYPED[topic].decode(payload)
    except Exception:  # noqa: BLE001
        return None
    if obj.schema != SCHEMA_VERSION:
        return None
    return _typed_to_map(obj)


def decode(topic: str, payload: bytes) -> dict:
    """Decode and validate a payload; raises only :class:`SchemaError`.

    The typed decoder (:func:`_typed_decoder`, C) decodes and checks a well-formed message at once; a
    message it refuses (bad input, or unknown extra fields) takes the untyped path below."""
    if not payload or payload[0] not in _MAP_FIRST:
        # not a map (a message always is): another msgpack value, or not msgpack (one C decode tells)
        try:
            other = _ANY_DECODER.decode(payload)
        except Exception as e:  # noqa: BLE001 - any decoding problem is 'malformed'
            raise SchemaError("malformed", f"not msgpack: {type(e).__name__}: {e}") from None
        raise SchemaError("not_a_map", f"payload is a {type(other).__name__}, not a map")
    try:
        obj = _TYPED[topic].decode(payload)
    except Exception:  # noqa: BLE001 - not certainly valid: the untyped path decides and says why
        pass
    else:
        if obj.schema == SCHEMA_VERSION:
            return _typed_to_map(obj)
    try:
        msg = _DECODER.decode(payload)
    except Exception:  # noqa: BLE001 - not a map with string keys, or not msgpack: find out which
        try:
            msg = _ANY_DECODER.decode(payload)
        except Exception as e:  # noqa: BLE001 - any decoding problem is 'malformed'
            raise SchemaError("malformed", f"not msgpack: {type(e).__name__}: {e}") from None
        if isinstance(msg, dict):
            raise SchemaError("malformed", "map keys must be strings") from None
        return _full_validate(topic, msg)       # another msgpack value: not_a_map
    if _fast_ok(topic, msg):
        return msg          # freshly decoded: nobody else holds it, no copy needed
    return _full_validate(topic, msg)


def make_message(topic: str, fields: Mapping[str, Any], *, seq: int, stage: str,
                 run: str | None = None, impl: str | None = None, src: str | None = None) -> dict:
    """Build a message dict of ``topic`` from ``fields``.

    Required schema fields must be there (KeyError otherwise), optional ones are taken when there; extra
    numeric fields a core outputs are passed through unchecked (a downstream core may use them), other
    extras are dropped."""
    floats, lists, optional = _NAMES[topic]
    msg: dict[str, Any] = {n: float(fields[n]) for n in floats}
    for n in lists:
        msg[n] = [float(x) for x in fields[n]]
    for n in optional:
        if n in fields:
            msg[n] = float(fields[n])
    if len(fields) > len(msg):
        for k in fields.keys() - msg.keys():
            v = fields[k]
            if isinstance(v, (int, float)) and not isinstance(v, bool) and k not in ENVELOPE:
                msg[k] = float(v)
    msg["seq"] = int(seq)
    msg["schema"] = SCHEMA_VERSION
    msg["stage"] = stage
    if run is not None:
        msg["run"] = str(run)
    if impl is not None:
        msg["impl"] = str(impl)
    if src is not None:
        msg["src"] = str(src)
    return msg


def new_src() -> str:
    """A fresh ``src`` for a producing process: host, pid and 6 random hex digits (a restarted process on
    the same pid gets another one)."""
    import os
    import secrets
    import socket
    return f"{socket.gethostname()}:{os.getpid()}:{secrets.token_hex(3)}"


def _output_struct(topic: str) -> type:
    """The message of ``topic`` as :func:`make_message` builds it, as a msgspec Struct for :func:`encode`: its
    fields in that order (the required floats, the lists of floats, the optional floats, the envelope; an
    optional one ``UNSET``, so left out, until given), no other field."""
    floats, lists, optional = _NAMES[topic]
    fields = [(n, float) for n in floats] + [(n, list[float]) for n in lists]
    fields += [(n, Union[float, msgspec.UnsetType], msgspec.UNSET) for n in optional]
    fields += [("seq", int, 0), ("schema", int, SCHEMA_VERSION), ("stage", str, "")]
    fields += [(n, Union[str, msgspec.UnsetType], msgspec.UNSET) for n in ("run", "impl", "src")]
    return msgspec.defstruct(f"{topic.title().replace('_', '')}Output", fields, forbid_unknown_fields=True)


_OUTPUT = {t: _output_struct(t) for t in FIELDS}
_convert = msgspec.convert


def encode(topic: str, fields: Mapping[str, Any], *, seq: int, stage: str,
           run: str | None = None, impl: str | None = None, src: str | None = None) -> bytes:
    """Encode a message of ``topic`` (float64 for every float: exact round trip).

    The bytes of :func:`make_message`'s message. A dict of the topic's fields only, every number a float or
    an int (what the stage cores output), is converted into the topic's :func:`_output_struct` by msgspec
    (C), the envelope set on it, and encoded from it; any other map (with other fields, bools, numpy
    scalars, ...: anything msgspec's conversion refuses) goes through :func:`make_message`."""
    typ = _OUTPUT.get(topic) if fields.__class__ is dict else None
    if typ is not None:
        try:
            msg = _convert(fields, typ)
        except msgspec.ValidationError:
            pass
        else:
            msg.seq = int(seq)
            msg.schema = SCHEMA_VERSION
            msg.stage = stage
            msg.run = _UNSET if run is None else str(run)
            msg.impl = _UNSET if impl is None else str(impl)
            msg.src = _UNSET if src is None else str(src)
            return _ENCODER.encode(msg)
    msg = make_message(topic, fields, seq=seq, stage=stage, run=run, impl=impl, src=src)
    return _ENCODER.encode(msg)


def _benign(name: str) -> Any:
    if name == "cov":
        return [0.01, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.01]
    if name.startswith("omega"):
        return 30.0
    if name.startswith("fz"):
        return 4000.0
    if name == "vx":
        return 10.0
    if name.startswith("mu_valid"):
        return 0.0
    if name.startswith("mu_lo"):
        return 0.1
    if name.startswith("mu_hi"):
        return 1.2
    if name.startswith("mu"):
        return 0.85
    if name.startswith("fx_std"):
        return 50.0
    return 0.0


def synthetic_inputs(topics, extra_fields=()) -> dict:
    """A schema-valid payload of each of ``topics`` merged (as a stage's core gets it) plus ``extra_fields``:
    a car rolling straight at ~10 m/s on a dry road. For warming up a core before real data flows."""
    out = {f.name: _benign(f.name) for t in topics for f in FIELDS[t]}
    out.update({n: _benign(n) for n in extra_fields or ()})
    return out


def payload_fields(msg: Mapping[str, Any]) -> dict:
    """A message without its envelope (what a core gets)."""
    return {k: v for k, v in msg.items() if k not in ENVELOPE}


def schema_table_markdown() -> str:
    """The schema as a markdown table (docs/pipeline.md is generated from / checked against this)."""
    lines = ["| topic | field | type | range | unit |", "|---|---|---|---|---|"]
    for topic, flds in FIELDS.items():
        for f in flds:
            rng = "" if f.lo is None and f.hi is None else f"[{'' if f.lo is None else f.lo}, {'' if f.hi is None else f.hi}]"
            lines.append(f"| {topic} | `{f.name}` | {f.kind} | {rng} | {f.unit} |")
    for f in ENVELOPE_FIELDS:
        lines.append(f"| (all) | `{f.name}` | {f.kind}{'' if f.required else ' (optional)'} | | |")
    return "\n".join(lines)
