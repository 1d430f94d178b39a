"""JSON schemas of the recorded topics, generated from the wire schema (:mod:`services.common.schema`).

Each MCAP channel of a vdse topic uses the ``json`` message encoding and a ``jsonschema`` schema named
``vdse.<topic>``: one property per field of :data:`~services.common.schema.FIELDS` with its type, range,
unit and description, the envelope fields (``seq``, ``schema``, ``stage``, ``run``, ``impl``), and the
required list of the wire. Fields other stages may add beside the wire schema (the friction interval
``mu_lo_*``/``mu_hi_*``, the state's ``*_std``) are declared as optional numbers (see :data:`OPTIONAL`),
so that a viewer knows them; any other extra field is allowed (``additionalProperties``), as on the wire.

Floats are written as the shortest text that reads back to the same double (msgspec's JSON encoder, as
``repr``), so a recording keeps every value bit for bit (``tests/test_mcap.py`` checks it).
"""
from __future__ import annotations

import json
import math
from typing import Any, Mapping

import msgspec

from services.common import schema as wire
from services.common.logformat import per_wheel

#: JSON Schema dialect of the generated schemas (Foxglove and Lichtblick read draft 2020-12 and 07 alike).
DIALECT = "https://json-schema.org/draft/2020-12/schema"

#: Fields that stages may send beside the wire schema, declared optional (topic -> ((name, unit, doc), ...)).
#: A field that the wire schema lists itself is taken from there instead.
OPTIONAL: dict[str, tuple[tuple[str, str, str], ...]] = {
    "mu": tuple((n, "-", "lower bound of the 90 % interval of the peak friction coefficient")
                for n in per_wheel("mu_lo"))
    + tuple((n, "-", "upper bound of the 90 % interval of the peak friction coefficient") for n in per_wheel("mu_hi")),
    "state": (("vx_std", "m/s", "standard deviation of vx (from cov)"),
              ("vy_std", "m/s", "standard deviation of vy (from cov)"),
              ("yaw_rate_std", "rad/s", "standard deviation of yaw_rate (from cov)"),
              ("cov_vx_vy", "m^2/s^2", "covariance of vx and vy (from cov)"),
              ("cov_vx_yaw_rate", "m/s rad/s", "covariance of vx and yaw_rate (from cov)"),
              ("cov_vy_yaw_rate", "m/s rad/s", "covariance of vy and yaw_rate (from cov)")),
}

#: Schema of the liveliness channel ``/vdse/<id>/alive``: one message per token that appears or goes.
ALIVE_SCHEMA: dict[str, Any] = {
    "$schema": DIALECT, "title": "vdse.alive", "type": "object",
    "description": "a stage's liveliness token vdse/<id>/alive/<stage> appeared (alive) or went away",
    "properties": {
        "key": {"type": "string", "description": "the liveliness key"},
        "vehicle": {"type": "string", "description": "vehicle id"},
        "stage": {"type": "string", "description": "stage name"},
        "alive": {"type": "boolean", "description": "true: the token appeared; false: it went away"},
        "alive_count": {"type": "integer", "minimum": 0,
                        "description": "the vehicle's stages alive after this change"},
    },
    "required": ["key", "vehicle", "stage", "alive", "alive_count"],
    "additionalProperties": False,
}

#: Schema of a diagnostics channel (``vdse/<id>/diagnostics[/...]``): a map, whatever its fields.
DIAGNOSTICS_SCHEMA: dict[str, Any] = {
    "$schema": DIALECT, "title": "vdse.diagnostics", "type": "object",
    "description": "a diagnostics message of the bus (a msgpack map, as JSON); undecodable payloads as "
                   "{\"raw_hex\": ...}",
    "additionalProperties": True,
}


def _number(lo, hi, unit: str, doc: str) -> dict[str, Any]:
    p: dict[str, Any] = {"type": "number"}
    if lo is not None:
        p["minimum"] = float(lo)
    if hi is not None:
        p["maximum"] = float(hi)
    if unit:
        p["unit"] = unit
    desc = doc or ""
    if unit and unit != "-":
        desc = f"{desc} [{unit}]".strip()
    if desc:
        p["description"] = desc
    return p


def _property(f: wire.Field) -> dict[str, Any]:
    if f.kind == "float":
        return _number(f.lo, f.hi, f.unit, f.doc)
    if f.kind == "floats9":
        return {"type": "array", "minItems": 9, "maxItems": 9, "items": _number(f.lo, f.hi, "", ""),
                "description": f.doc}
    if f.kind == "int":
        p: dict[str, Any] = {"type": "integer", "description": f.doc}
        if f.lo is not None:
            p["minimum"] = int(f.lo)
        return p
    return {"type": "string", "description": f.doc}


def topic_schema(topic: str, required: bool = True) -> dict[str, Any]:
    """The JSON schema of ``topic``'s messages.

    Parameters
    ----------
    topic : str
        One of :data:`services.common.schema.TOPICS`.
    required : bool
        List the wire's required fields as required (default). False for files made from CSV files that
        lack some of them (`vdse export` of estimates.csv has no ``cov``): those fields stay declared.

    Returns
    -------
    dict
        A JSON schema (draft 2020-12) of an object.
    """
    if topic not in wire.FIELDS:
        raise ValueError(f"unknown topic {topic!r}; expected one of {', '.join(wire.TOPICS)}")
    props: dict[str, Any] = {}
    req: list[str] = []
    for f in wire.FIELDS[topic] + wire.ENVELOPE_FIELDS:
        props[f.name] = _property(f)
        if f.required:
            req.append(f.name)
    props["schema"]["const"] = wire.SCHEMA_VERSION
    for name, unit, doc in OPTIONAL.get(topic, ()):
        if name not in props:
            props[name] = {**_number(None, None, unit, doc), "type": ["number", "null"]}
    return {"$schema": DIALECT, "title": f"vdse.{topic}", "type": "object",
            "description": f"vdse topic '{topic}' (produced by {wire.PRODUCER[topic]}), schema version "
                           f"{wire.SCHEMA_VERSION}; fields as in docs/pipeline.md, SI units, ISO axes",
            "properties": props, "required": req if required else ["seq", "t"], "additionalProperties": True}


def schema_bytes(s: Mapping[str, Any]) -> bytes:
    """A schema as the bytes of an MCAP schema record.

    Parameters
    ----------
    s : Mapping
        A JSON schema.

    Returns
    -------
    bytes
        Compact JSON, keys in their order.
    """
    return json.dumps(s, separators=(",", ":"), allow_nan=False).encode()


_ENC = msgspec.json.Encoder()


def encode_message(msg: Mapping[str, Any]) -> bytes:
    """A decoded message as JSON bytes; every float as the shortest text that reads back to the same double.

    Parameters
    ----------
    msg : Mapping
        A decoded message (str keys; numbers, strings, lists).

    Returns
    -------
    bytes
        JSON. Non-finite floats (only possible in fields outside the wire schema) become ``null``.
    """
    try:
        return _ENC.encode(msg)
    except (TypeError, OverflowError):
        return _ENC.encode(jsonable(msg))


def jsonable(obj: Any) -> Any:
    """Any decoded msgpack value as a JSON-able value.

    Parameters
    ----------
    obj : object
        A value as msgpack decodes it.

    Returns
    -------
    object
        The same with bytes as hex strings, non-string keys as strings, non-finite floats as None.
    """
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return bytes(obj).hex()
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    return str(obj)
