"""Records what a vehicle's pipeline publishes (sensors, truth, state, mu) and joins it by seq."""
from __future__ import annotations

import threading
import time
from collections import Counter

import numpy as np
import zenoh

from services.common import schema
from services.common.logformat import ESTIMATES, MEASURED, TRUTH

TOPICS = ("sensors", "truth", "state", "mu")


class Recorder:
    """Subscribes ``vdse/<id>/{sensors,truth,state,mu}`` on an open session; keeps the first message of
    each (topic, seq) and of each run id seen first (re-sent duplicates are identical in lockstep)."""

    def __init__(self, session: zenoh.Session, vehicle_id: str = "ego", token: bool = True):
        self.vehicle_id = vehicle_id
        #: run id -> topic -> seq -> message; ``data`` is the run of the first sensors message seen
        self.by_run: dict[str | None, dict[str, dict[int, dict]]] = {}
        self.data: dict[str, dict[int, dict]] = {t: {} for t in TOPICS}
        self.rejected: Counter[str] = Counter()
        self.duplicates: Counter[str] = Counter()
        self.run_id: str | None = None
        self._cv = threading.Condition()
        self._subs = [session.declare_subscriber(schema.key(vehicle_id, t), self._cb(t)) for t in TOPICS]
        self._token = session.liveliness().declare_token(schema.alive_key(vehicle_id, "recorder")) if token else None

    def _cb(self, topic):
        def cb(sample: zenoh.Sample):
            try:
                msg = schema.decode(topic, sample.payload.to_bytes())
            except schema.SchemaError as e:
                with self._cv:
                    self.rejected[e.reason] += 1
                return
            with self._cv:
                run = msg.get("run")
                if topic == "sensors" and self.run_id is None:
                    self.run_id = run
                    self.data = self.by_run.setdefault(run, {t: {} for t in TOPICS})
                seq = int(msg["seq"])
                d = self.by_run.setdefault(run, {t: {} for t in TOPICS})[topic]
                if seq in d:
                    self.duplicates[topic] += 1
                else:
                    d[seq] = msg
                self._cv.notify_all()
        return cb

    def close(self):
        for s in self._subs + ([self._token] if self._token else []):
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001
                pass

    # -- queries -----------------------------------------------------------------------------------
    def count(self, topic: str) -> int:
        with self._cv:
            return len(self.data[topic])

    def max_seq(self, topic: str) -> int:
        with self._cv:
            return max(self.data[topic], default=-1)

    def wait_for(self, pred, timeout: float) -> bool:
        end = time.monotonic() + timeout
        with self._cv:
            while not pred():
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(min(left, 0.1))
            return True

    def wait_complete(self, n: int, timeout: float) -> bool:
        """Wait until state and mu of every seq 0..n-1 are in."""
        return self.wait_for(lambda: all(len(self.data[t]) >= n and all(k in self.data[t] for k in range(n))
                                         for t in ("state", "mu")), timeout)

    def gaps(self, n: int) -> list[int]:
        """Seqs in 0..n-1 with no complete estimate (state and mu)."""
        with self._cv:
            return [k for k in range(n) if k not in self.data["state"] or k not in self.data["mu"]]

    def estimates(self, seqs=None) -> dict[str, np.ndarray]:
        """Columns ESTIMATES (+ ``seq``) joined by seq from the state and mu messages."""
        with self._cv:
            if seqs is None:
                seqs = sorted(set(self.data["state"]) & set(self.data["mu"]))
            states = [self.data["state"][k] for k in seqs]
            mus = [self.data["mu"][k] for k in seqs]
        from vdse.estimator import estimates_from_messages
        cols = estimates_from_messages(states, mus) if seqs else {c: np.array([]) for c in ESTIMATES}
        cols["seq"] = np.array(seqs, dtype=float)
        return cols

    def provenance(self, seqs=None) -> list[dict]:
        with self._cv:
            if seqs is None:
                seqs = sorted(set(self.data["state"]) & set(self.data["mu"]))
            return [{"seq": k, "state_impl": self.data["state"][k].get("impl", ""),
                     "mu_impl": self.data["mu"][k].get("impl", "")} for k in seqs]

    def log_seqs(self) -> list[int]:
        """The seqs of the rows of :meth:`log_columns`, in order (the sensor samples this recorder received)."""
        with self._cv:
            return sorted(self.data["sensors"])

    def log_columns(self) -> dict[str, np.ndarray]:
        """The sensor (+ truth, when complete) log as published (MEASURED [+ TRUTH] columns)."""
        with self._cv:
            seqs = sorted(self.data["sensors"])
            cols = {c: np.array([float(self.data["sensors"][k][c]) for k in seqs]) for c in MEASURED}
            if seqs and all(k in self.data["truth"] for k in seqs):
                for c in TRUTH:
                    cols[c] = np.array([float(self.data["truth"][k][c]) for k in seqs])
        return cols
