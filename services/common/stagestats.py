"""The counters of a stage process and the maps its stats queryable ``vdse/<id>/stats/<stage>`` serves
(`vdse status`): one map per vehicle, ``?summary`` (one per process), and the selection of vehicles by
``?from=A;to=B`` (ids in [A, B]) and ``?offset=N;limit=M`` (a page of the sorted ids)."""
from __future__ import annotations

import os
import time
from collections import Counter
from typing import Mapping

import msgpack


class StageStats:
    """What a stage counts besides its sequencers' counters.

    Parameters
    ----------
    stage, impl : str
        The stage's name and implementation (shown in every map).
    realtime : bool
        The mode (``realtime`` or ``lockstep`` in the maps).
    max_vehicles : int
        The vehicle cap (shown under ``process``).
    src : str
        The process's envelope ``src``.

    Attributes
    ----------
    published, errors : Counter
        Outputs put and core/encode/put errors, by vehicle id.
    rejected : dict of str to Counter
        Rejected inputs by vehicle id and reason.
    process : Counter
        Per process: ``refused_vehicles``, ``evicted``, ``rejected_unknown``, ``suspects_valid``, ``reports``,
        ``inbox_overflow``.
    last_error : str
        The text of the latest error or rejection.
    """

    def __init__(self, stage: str, impl: str, realtime: bool, max_vehicles: int, src: str):
        self.stage, self.impl, self.realtime = stage, impl, realtime
        self.max_vehicles, self.src = max_vehicles, src
        self.published: Counter[str] = Counter()
        self.errors: Counter[str] = Counter()
        self.rejected: dict[str, Counter] = {}
        self.process: Counter[str] = Counter()
        self.last_error = ""
        self.started = time.time()

    def _head(self) -> dict:
        return {"stage": self.stage, "impl": self.impl, "pid": os.getpid(),
                "mode": "realtime" if self.realtime else "lockstep", "uptime": time.time() - self.started}

    def process_map(self, n_vehicles: int) -> dict:
        """The ``process`` map: vehicles served, the cap, ``src`` and the per-process counters."""
        return {"vehicles": n_vehicles, "max_vehicles": self.max_vehicles, "src": self.src, **dict(self.process)}

    def vehicle(self, vid: str, seqr, n_vehicles: int) -> dict:
        """The stats map of vehicle ``vid``.

        Parameters
        ----------
        vid : str
        seqr : VehicleSequencer or None
            Its sequencer (None: not served, or not yet).
        n_vehicles : int
            Vehicles the process serves.

        Returns
        -------
        dict
        """
        d = {"vehicle": vid, **self._head(),
             "received": dict(seqr.received) if seqr else {},
             "processed": seqr.counters.get("processed", 0) if seqr else 0,
             "published": self.published.get(vid, 0),
             "rejected": dict(self.rejected.get(vid, {})),
             "counters": dict(seqr.counters) if seqr else {},
             "errors": self.errors.get(vid, 0),
             "last_error": self.last_error}
        if seqr:
            d.update(seqr.pending())
            d["resumed_from"] = dict(seqr.resumed_from)
        d["process"] = self.process_map(n_vehicles)
        return d

    def summary(self, ids: list[str], sequencers) -> dict:
        """The ``?summary`` map: the vehicles' ids and their counters summed.

        Parameters
        ----------
        ids : list of str
            The vehicle ids to list (sorted).
        sequencers : list of VehicleSequencer
            The vehicles served.

        Returns
        -------
        dict
        """
        counters: Counter = Counter()
        rejected: Counter = Counter()
        for seqr in sequencers:
            counters.update(seqr.counters)
        for c in self.rejected.values():
            rejected.update(c)
        return {**self._head(), "ids": ids, "published": sum(self.published.values()), "counters": dict(counters),
                "rejected": dict(rejected), "errors": sum(self.errors.values()), "process": self.process_map(len(sequencers))}

    def forget(self, vid: str) -> None:
        """Drop the per-vehicle counters of ``vid`` (evicted); ``rejected`` is the caller's (another lock)."""
        self.published.pop(vid, None)
        self.errors.pop(vid, None)


def select(ids: list[str], params: Mapping[str, str]) -> list[str]:
    """The vehicle ids a stats query asks for: ``from``/``to`` (ids in [from, to]), then ``offset``/``limit``.

    Parameters
    ----------
    ids : list of str
        Sorted.
    params : mapping
        The query's parameters (``get`` is used).

    Returns
    -------
    list of str
    """
    lo, hi = params.get("from"), params.get("to")
    if lo is not None or hi is not None:
        ids = [v for v in ids if (lo is None or v >= lo) and (hi is None or v <= hi)]
    offset, limit = params.get("offset"), params.get("limit")
    if offset is not None or limit is not None:
        o = max(0, int(offset or 0))
        ids = ids[o:o + max(0, int(limit))] if limit is not None else ids[o:]
    return ids


def _encodable(obj):
    """``obj`` with every int msgpack cannot hold (beyond 64 bits) as a string."""
    if isinstance(obj, dict):
        return {k: _encodable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_encodable(v) for v in obj]
    if isinstance(obj, int) and not isinstance(obj, bool) and not -2**63 <= obj < 2**64:
        return str(obj)
    return obj


def pack_stats(d: dict) -> bytes:
    """msgpack of a stats map; never fails on an out-of-range integer (it is sent as a string)."""
    try:
        return msgpack.packb(d, use_bin_type=True)
    except (OverflowError, TypeError, ValueError):
        return msgpack.packb(_encodable(d), use_bin_type=True, default=str)
