"""MCAP files of vdse topics: the writer, the reader of a sensor log, and the recovery of a truncated file.

Layout of a file (the same for `vdse record`, `vdse run --mcap` and `vdse export`):

- one channel per Zenoh key, its topic the key with a leading slash (``/vdse/ego/state``), message
  encoding ``json``, schema ``vdse.<topic>`` (encoding ``jsonschema``, :mod:`.schemas`); channel
  metadata ``key``, ``vehicle``, ``kind`` (the vdse topic, ``alive`` or ``diagnostics``);
- liveliness changes on ``/vdse/<id>/alive`` (schema ``vdse.alive``), diagnostics on their own key;
- ``log_time``: when the message was received (ns since the Unix epoch; `vdse export`: the sample time);
  ``publish_time``: the message's own ``t`` in ns; ``sequence``: its ``seq`` (mod 2^32, MCAP's width);
- chunks compressed with zstd, closed every ``flush_s`` seconds (and at ``chunk_size``): a writer that is
  killed leaves every closed chunk readable, and :func:`recover` writes them into a complete file.
"""
from __future__ import annotations

import io
import json
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping

from services.common import schema as wire
from services.common.logformat import MEASURED, TRUTH, LogError

from . import schemas

#: What `pip` installs for this module (the error message of :func:`require_mcap` names it).
EXTRA = "pip install -e '.[mcap]'"
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
MAX_CHANNELS = 65535        # MCAP channel ids are uint16 (0 is not used)
KINDS = wire.TOPICS + ("alive", "diagnostics")


class McapMissing(ImportError):
    """The optional `mcap` package is not installed."""


def require_mcap():
    """Import the `mcap` package.

    Returns
    -------
    module
        ``mcap``.

    Raises
    ------
    McapMissing
        It is not installed (the message names the extra to install).
    """
    try:
        import mcap  # noqa: F401
        import mcap.reader  # noqa: F401
        import mcap.writer  # noqa: F401
    except ModuleNotFoundError as e:
        raise McapMissing(f"MCAP support needs the 'mcap' package ({EXTRA}): {e}") from None
    return mcap


def topic_of(key: str) -> str:
    """A Zenoh key as an MCAP topic.

    Parameters
    ----------
    key : str
        e.g. ``vdse/ego/state``.

    Returns
    -------
    str
        e.g. ``/vdse/ego/state``.
    """
    return "/" + key.lstrip("/")


def ns(t: float) -> int:
    """A time in seconds as whole nanoseconds in MCAP's uint64 range.

    Parameters
    ----------
    t : float
        [s]

    Returns
    -------
    int
        [ns], rounded; negative and non-finite times give 0.
    """
    try:
        v = int(round(float(t) * 1e9))
    except (ValueError, OverflowError):
        return 0
    return min(max(v, 0), 2**64 - 1)


def _library() -> str:
    try:
        from importlib.metadata import version
        return f"vdse {version('vdse')}, mcap {version('mcap')}"
    except Exception:  # noqa: BLE001 - informational only
        return "vdse"


class McapLog:
    """Write vdse messages into an MCAP file.

    Parameters
    ----------
    path : str or Path
        The file to write (overwritten).
    flush_s : float
        Close the open chunk and flush the file at least this often [s] (what a killed writer can lose).
    chunk_size : int
        Close a chunk once it holds this many bytes (before compression).
    relaxed : iterable of str
        Topics whose schemas require only ``seq`` and ``t`` (for files made from CSV files that lack some
        wire fields, e.g. the state's ``cov`` in estimates.csv; see :func:`.schemas.topic_schema`).
    metadata : Mapping[str, str], optional
        A metadata record ``vdse`` written at the start (e.g. the command line).

    Notes
    -----
    Not thread-safe: one thread writes (the recorder's writer thread).
    """

    def __init__(self, path: str | Path, *, flush_s: float = 0.5, chunk_size: int = 256 * 1024,
                 relaxed=(), metadata: Mapping[str, str] | None = None):
        require_mcap()
        from mcap.writer import CompressionType, Writer
        self.path = Path(path)
        self.flush_s = float(flush_s)
        self.relaxed = frozenset(relaxed)
        self._fh = open(self.path, "wb")
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile="", library=_library())
        if metadata:
            self._w.add_metadata("vdse", {str(k): str(v) for k, v in metadata.items()})
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        #: kind -> messages written
        self.written: Counter[str] = Counter()
        #: reason -> messages not written (``too_many_channels``)
        self.dropped: Counter[str] = Counter()
        self._last_flush = time.monotonic()
        self.closed = False

    def _schema_id(self, kind: str) -> int:
        sid = self._schema_ids.get(kind)
        if sid is None:
            if kind == "alive":
                s = schemas.ALIVE_SCHEMA
            elif kind == "diagnostics":
                s = schemas.DIAGNOSTICS_SCHEMA
            else:
                s = schemas.topic_schema(kind, kind not in self.relaxed)
            sid = self._schema_ids[kind] = self._w.register_schema(s["title"], SCHEMA_ENCODING, schemas.schema_bytes(s))
        return sid

    def channel(self, key: str, kind: str) -> int | None:
        """The channel id of Zenoh key ``key`` (registered on first use); None when MCAP has no id left.

        Parameters
        ----------
        key : str
            The Zenoh key (``vdse/<id>/<topic>``; for liveliness ``vdse/<id>/alive``).
        kind : str
            One of :data:`KINDS`.

        Returns
        -------
        int or None
        """
        cid = self._channels.get(key)
        if cid is None:
            if kind not in KINDS:
                raise ValueError(f"unknown kind {kind!r}; expected one of {', '.join(KINDS)}")
            if len(self._channels) >= MAX_CHANNELS:
                return None
            cid = self._channels[key] = self._w.register_channel(
                topic_of(key), MESSAGE_ENCODING, self._schema_id(kind),
                {"key": key, "vehicle": wire.vehicle_of(key), "kind": kind})
        return cid

    def write(self, key: str, kind: str, data: bytes, log_time: int, publish_time: int, sequence: int = 0) -> bool:
        """Write one JSON message on ``key``'s channel; False (counted in :attr:`dropped`) if it has none.

        Parameters
        ----------
        key, kind : str
            As for :meth:`channel`.
        data : bytes
            The message as JSON (:func:`.schemas.encode_message`).
        log_time, publish_time : int
            [ns] receive time and the message's own time.
        sequence : int
            The message's seq (taken mod 2^32).

        Returns
        -------
        bool
        """
        cid = self.channel(key, kind)
        if cid is None:
            self.dropped["too_many_channels"] += 1
            return False
        self._w.add_message(cid, log_time, data, publish_time, sequence & 0xFFFFFFFF)
        self.written[kind] += 1
        return True

    def write_message(self, key: str, topic: str, msg: Mapping[str, Any], log_time: int | None = None) -> bool:
        """Write a decoded message of vdse ``topic`` (its ``t`` as publish time, its ``seq`` as sequence).

        Parameters
        ----------
        key : str
            Zenoh key of the message.
        topic : str
            One of :data:`services.common.schema.TOPICS`.
        msg : Mapping
            The decoded message (with its envelope).
        log_time : int, optional
            [ns] receive time; default: the message's ``t``.

        Returns
        -------
        bool
        """
        pt = ns(msg.get("t", 0.0))
        return self.write(key, topic, schemas.encode_message(msg), pt if log_time is None else log_time, pt,
                          int(msg.get("seq", 0)))

    def maybe_flush(self, now: float | None = None) -> None:
        """Close the open chunk and flush the file if the last flush is ``flush_s`` old."""
        now = time.monotonic() if now is None else now
        if now - self._last_flush >= self.flush_s:
            self.flush()
            self._last_flush = now

    def flush(self) -> None:
        """Close the open chunk and flush the file to the OS."""
        self._w.flush()

    def close(self) -> None:
        """Write the summary (indexes, statistics) and close the file. Idempotent."""
        if self.closed:
            return
        self.closed = True
        try:
            self._w.finish()
        finally:
            self._fh.close()

    def __enter__(self) -> "McapLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- reading ---------------------------------------------------------------------------------------------

@dataclass
class Record:
    """One message read from a file."""
    topic: str          # MCAP topic, e.g. /vdse/ego/state
    kind: str           # vdse topic, "alive" or "diagnostics" (channel metadata; else the topic's last part)
    key: str            # Zenoh key
    log_time: int
    publish_time: int
    sequence: int
    msg: Any            # the decoded JSON


def iter_records(path: str | Path, kinds=None) -> Iterator[Record]:
    """The messages of a vdse MCAP file, in file order, JSON decoded.

    Parameters
    ----------
    path : str or Path
        A complete MCAP file (a truncated one: :func:`recover` it first).
    kinds : iterable of str, optional
        Only these kinds (vdse topics, ``alive``, ``diagnostics``).

    Returns
    -------
    iterator of Record

    Raises
    ------
    LogError
        The file is missing, not MCAP, truncated, or holds a message that is not JSON.
    """
    require_mcap()
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    want = set(kinds) if kinds is not None else None
    p = Path(path)
    try:
        fh = open(p, "rb")
    except FileNotFoundError:
        raise LogError(f"{p}: file not found") from None
    with fh:
        try:
            reader = make_reader(fh)
            for sch, ch, m in reader.iter_messages(log_time_order=False):
                kind = ch.metadata.get("kind") or ch.topic.rsplit("/", 1)[-1]
                if want is not None and kind not in want:
                    continue
                if ch.message_encoding != MESSAGE_ENCODING:
                    raise LogError(f"{p}: channel {ch.topic}: message encoding {ch.message_encoding!r}, "
                                   f"expected {MESSAGE_ENCODING!r}")
                try:
                    msg = json.loads(m.data)
                except ValueError as e:
                    raise LogError(f"{p}: channel {ch.topic}, log time {m.log_time}: not JSON: {e}") from None
                yield Record(ch.topic, kind, ch.metadata.get("key") or ch.topic.lstrip("/"), m.log_time,
                             m.publish_time, m.sequence, msg)
        except (McapError, EOFError, ValueError, KeyError) as e:
            if isinstance(e, LogError):
                raise
            raise LogError(f"{p}: not a complete MCAP file ({type(e).__name__}: {e}); a recorder that was "
                           f"killed leaves one: `vdse record --recover {p} --out FIXED.mcap`") from None


@dataclass
class SensorLog:
    """The sensor log of one vehicle and run found in a file (see :func:`read_sensor_log`)."""
    log: dict
    vehicle: str
    run: str | None
    runs: list = field(default_factory=list)         # every run id seen for that vehicle, first first
    duplicates: int = 0
    missing_seqs: list = field(default_factory=list)


def read_sensor_log(path: str | Path, vehicle_id: str | None = None, run: str | None = None) -> SensorLog:
    """The sensors (and truth, when complete) of one vehicle and run of a file, as log columns.

    Parameters
    ----------
    path : str or Path
        A vdse MCAP file.
    vehicle_id : str, optional
        Which vehicle; needed when the file holds more than one.
    run : str, optional
        Which run id; default the first one seen (a file recorded across two runs holds both).

    Returns
    -------
    SensorLog
        ``log``: MEASURED (+ TRUTH) columns as float arrays in seq order, as :func:`read_log` gives a CSV
        file; the first message of each seq counts (a lockstep re-send is a duplicate).

    Raises
    ------
    LogError
        No sensors, several vehicles and none chosen, an unknown run, a message that does not fit the
        wire schema, or a time that does not increase.
    """
    import numpy as np
    p = Path(path)
    by_vehicle: dict[str, dict] = {}
    for rec in iter_records(p, ("sensors", "truth")):
        vid = wire.vehicle_of(rec.key)
        if vehicle_id is not None and vid != vehicle_id:
            continue
        try:
            msg = wire.validate(rec.kind, rec.msg)
        except wire.SchemaError as e:
            raise LogError(f"{p}: {rec.topic}, seq {rec.msg.get('seq') if isinstance(rec.msg, dict) else '?'}: "
                           f"does not fit the schema: {e}") from None
        d = by_vehicle.setdefault(vid, {"runs": [], "sensors": {}, "truth": {}, "dup": 0})
        r = msg.get("run")
        if r not in d["runs"]:
            d["runs"].append(r)
        byseq = d[rec.kind].setdefault(r, {})
        if msg["seq"] in byseq:
            d["dup"] += 1
        else:
            byseq[msg["seq"]] = msg
    if not by_vehicle:
        raise LogError(f"{p}: no sensors messages" + (f" of vehicle {vehicle_id!r}" if vehicle_id else ""))
    if len(by_vehicle) > 1:
        raise LogError(f"{p}: sensors of several vehicles ({', '.join(sorted(by_vehicle))}); a replay reads "
                       f"one vehicle's file (`vdse record --vehicle-id ID`)")
    vid, d = next(iter(by_vehicle.items()))
    if run is None:
        run = next((r for r in d["runs"] if d["sensors"].get(r)), None)
    if run not in d["sensors"]:
        raise LogError(f"{p}: no sensors of run {run!r}; runs: {', '.join(map(str, d['runs']))}")
    sens = d["sensors"][run]
    seqs = sorted(sens)
    cols = {c: np.array([sens[k][c] for k in seqs], dtype=float) for c in MEASURED}
    truth = d["truth"].get(run, {})
    if seqs and all(k in truth for k in seqs):
        for c in TRUTH:
            cols[c] = np.array([truth[k][c] for k in seqs], dtype=float)
    t = cols["t"]
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        raise LogError(f"{p}: sensors seq {seqs[bad[0] + 1]}: time does not increase")
    missing = sorted(set(range(seqs[0], seqs[-1] + 1)) - set(seqs)) if seqs else []
    return SensorLog(cols, vid, run, d["runs"], d["dup"], missing)


def read_log_mcap(path: str | Path, vehicle_id: str | None = None) -> dict:
    """The log columns of :func:`read_sensor_log` (what `vdse replay --input FILE.mcap` replays).

    Parameters
    ----------
    path : str or Path
        A vdse MCAP file of one vehicle.
    vehicle_id : str, optional
        Which vehicle, when it holds several.

    Returns
    -------
    dict of str -> ndarray
    """
    return read_sensor_log(path, vehicle_id).log


def is_mcap(path: str | Path) -> bool:
    """Whether ``path`` is an MCAP file.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    bool
        True when it ends in ``.mcap`` or starts with MCAP's magic bytes.
    """
    p = Path(path)
    if p.suffix.lower() == ".mcap":
        return True
    try:
        with open(p, "rb") as fh:
            return fh.read(8) == b"\x89MCAP0\r\n"
    except OSError:
        return False


# -- recovery ----------------------------------------------------------------------------------------------

def recover(src: str | Path, dst: str | Path) -> dict:
    """Copy every complete record of a possibly truncated MCAP file into a complete one.

    A writer that was killed leaves its closed chunks (see :class:`McapLog`'s ``flush_s``) followed by a
    partial record; this reads records in order until the first that is cut off or corrupt and writes
    the schemas, channels, metadata and messages before it into ``dst`` with a summary.

    Parameters
    ----------
    src : str or Path
        The file to read.
    dst : str or Path
        The file to write (overwritten; must differ from ``src``).

    Returns
    -------
    dict
        ``messages`` (copied), ``channels``, ``complete`` (``src`` had its footer), ``stopped_by`` (the
        error that ended the read, or ""), ``last_log_time`` [ns], ``bytes`` (size of ``src``).
    """
    require_mcap()
    from mcap.records import Channel, Footer, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise ValueError("recover: the output must be another file than the input")
    data = src.read_bytes()
    out = {"messages": 0, "channels": 0, "complete": False, "stopped_by": "", "last_log_time": 0,
           "bytes": len(data)}
    with open(dst, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile="", library=_library() + " (recovered)")
        sid: dict[int, int] = {}
        cid: dict[int, int] = {}
        schemas_seen: dict[int, Schema] = {}
        try:
            for rec in StreamReader(io.BytesIO(data), validate_crcs=True).records:
                if isinstance(rec, Schema):
                    schemas_seen[rec.id] = rec
                    if rec.id not in sid:
                        sid[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    if rec.id not in cid:
                        cid[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                         sid.get(rec.schema_id, 0), dict(rec.metadata))
                        out["channels"] += 1
                elif isinstance(rec, Message):
                    if rec.channel_id in cid:
                        w.add_message(cid[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
                        out["messages"] += 1
                        out["last_log_time"] = max(out["last_log_time"], rec.log_time)
                elif isinstance(rec, Metadata):
                    w.add_metadata(rec.name, dict(rec.metadata))
                elif isinstance(rec, Footer):
                    out["complete"] = True
        except Exception as e:  # noqa: BLE001 - any cut-off or corrupt record ends the copy
            out["stopped_by"] = f"{type(e).__name__}: {e}"[:200]
        w.finish()
    return out
