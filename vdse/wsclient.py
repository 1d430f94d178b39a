"""A minimal headless client of the Foxglove WebSocket protocol (the tests and bench/view_latency.py).

It speaks what Foxglove's app sends to `vdse view`: subprotocol ``foxglove.sdk.v1`` (the SDK's name of
ws-protocol v1); JSON ``serverInfo`` / ``advertise`` / ``unadvertise`` from the server, ``subscribe`` from
the client; binary Message Data frames (opcode 0x01, uint32 subscription id, uint64 log time, payload;
little-endian). Runs its asyncio loop in a thread of its own; needs the ``websockets`` package
(``pip install -e '.[view]'``).
"""
from __future__ import annotations

import asyncio
import json
import queue
import struct
import threading
import time

SUBPROTOCOL = "foxglove.sdk.v1"
_HEAD = struct.Struct("<BIQ")


class FoxgloveClient:
    """Connect to ``url``, record the advertised channels, subscribe on request, queue the messages.

    Parameters
    ----------
    url : str
        e.g. ``ws://127.0.0.1:8765``.
    timeout : float
        Seconds to wait for the connection.

    Attributes
    ----------
    channels : dict
        topic -> the channel's advertisement (``id``, ``encoding``, ``schemaName``, ``schema``, ...).
    messages : queue.Queue
        (topic, log_time [ns], receive time [s, time.time()], payload bytes) of the subscribed channels.
    """

    def __init__(self, url: str, timeout: float = 10.0):
        import websockets  # noqa: F401 - fail here, not in the thread
        self.url = url
        self.channels: dict[str, dict] = {}
        self.server_info: dict | None = None
        self.messages: queue.Queue = queue.Queue()
        self._subs: dict[int, str] = {}
        self._next_id = 1
        self._loop = asyncio.new_event_loop()
        self._ws = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="foxglove-client", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout) or self._error is not None:
            raise ConnectionError(f"cannot connect to {url}: {self._error}")

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main())
        except BaseException as e:  # noqa: BLE001 - reported to the caller
            self._error = e
            self._ready.set()
        finally:
            self._loop.close()

    async def _main(self) -> None:
        import websockets
        async with websockets.connect(self.url, subprotocols=[SUBPROTOCOL], max_size=None) as ws:
            self._ws = ws
            self._ready.set()
            async for m in ws:
                now = time.time()
                if isinstance(m, str):
                    d = json.loads(m)
                    op = d.get("op")
                    with self._lock:
                        if op == "serverInfo":
                            self.server_info = d
                        elif op == "advertise":
                            for c in d.get("channels", []):
                                self.channels[c["topic"]] = c
                        elif op == "unadvertise":
                            gone = set(d.get("channelIds", []))
                            self.channels = {t: c for t, c in self.channels.items() if c["id"] not in gone}
                elif m and m[0] == 1:
                    _, sid, log_time = _HEAD.unpack_from(m)
                    self.messages.put((self._subs.get(sid, "?"), log_time, now, bytes(m[_HEAD.size:])))

    def wait_channel(self, topic: str, timeout: float = 10.0) -> dict:
        """The advertisement of ``topic``, once it came (TimeoutError otherwise)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._lock:
                c = self.channels.get(topic)
            if c is not None:
                return c
            time.sleep(0.02)
        raise TimeoutError(f"no channel {topic!r} advertised within {timeout} s; have {sorted(self.channels)}")

    def subscribe(self, *topics: str) -> None:
        """Subscribe to advertised ``topics`` (each must have been advertised)."""
        subs = []
        with self._lock:
            for t in topics:
                sid = self._next_id
                self._next_id += 1
                self._subs[sid] = t
                subs.append({"id": sid, "channelId": self.channels[t]["id"]})
        fut = asyncio.run_coroutine_threadsafe(self._ws.send(json.dumps({"op": "subscribe", "subscriptions": subs})),
                                               self._loop)
        fut.result(10.0)

    def take(self, n: int, timeout: float) -> list:
        """Up to ``n`` queued messages, waiting at most ``timeout`` s in all."""
        out = []
        end = time.monotonic() + timeout
        while len(out) < n:
            left = end - time.monotonic()
            if left <= 0:
                break
            try:
                out.append(self.messages.get(timeout=min(left, 0.1)))
            except queue.Empty:
                pass
        return out

    def close(self) -> None:
        """Close the connection and stop the thread."""
        if self._ws is not None and self._loop.is_running():
            try:
                asyncio.run_coroutine_threadsafe(self._ws.close(), self._loop).result(5.0)
            except Exception:  # noqa: BLE001
                pass
        self._thread.join(5.0)
