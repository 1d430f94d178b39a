"""What a stage needs of the bus, behind one small interface: :class:`ZenohTransport` on a zenoh.Session, and
:class:`FakeTransport` for tests and benches (records what is put and declared, delivers samples by hand).

A stage subscribes (with a callback, or with a channel it drains in poll mode), declares a data publisher
per vehicle (msgpack, reliable, blocking on congestion: :func:`data_publisher`), puts diagnostics, declares
liveliness tokens and queryables, and queries the latest outputs at start (:meth:`Transport.get`).
Received samples are handed over as they come (``sample.key_expr``, ``sample.payload`` with ``len`` and
``to_bytes()``); queries are wrapped in a :class:`Request` (its key, its parameters, ``reply(key, payload)``).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Protocol

import zenoh

from services.common import schema


def intersects(a: str, b: str) -> bool:
    """Whether the key expressions ``a`` and ``b`` share a key (``vdse/*/mu`` and ``vdse/ego/mu`` do)."""
    return zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))


def data_publisher(session: zenoh.Session, key_expr: str, realtime: bool = False):
    """A data publisher: msgpack encoding, reliable; on a full queue to a peer it blocks (lockstep: back-
    pressure, nothing is lost) or, in real time, drops that peer's message after Zenoh's
    ``congestion_control/drop/wait_before_drop`` (1 ms), so a hung subscriber never holds its source or its
    siblings back; what it misses is counted ``lost`` downstream (the sequence gap).

    Parameters
    ----------
    session : zenoh.Session
        The session to declare it on.
    key_expr : str
        Its key, e.g. ``vdse/ego/mu``.
    realtime : bool
        Drop instead of blocking on congestion.

    Returns
    -------
    zenoh.Publisher
    """
    cc = zenoh.CongestionControl.DROP if realtime else zenoh.CongestionControl.BLOCK
    return session.declare_publisher(key_expr, encoding=zenoh.Encoding(schema.ENCODING),
                                     congestion_control=cc, reliability=zenoh.Reliability.RELIABLE)


@dataclass
class Request:
    """A query to a stage's queryable.

    Parameters
    ----------
    key : str
        The queried key expression (may hold ``*``).
    params : mapping
        Its parameters (``summary``, ``from``/``to``, ``offset``/``limit``), by name; ``get`` is all that is used.
    reply : callable
        ``reply(key, payload)``: one reply (msgpack encoding).
    """
    key: str
    params: Mapping[str, str]
    reply: Callable[[str, bytes], None]


class Transport(Protocol):
    """The bus as a stage uses it. Everything declared has ``undeclare()``."""

    def subscribe(self, key: str, callback: Callable[[Any], None]) -> Any:
        """Subscribe ``key``; ``callback(sample)`` runs in the transport's threads."""

    def subscribe_channel(self, key: str, capacity: int, ring: bool) -> Any:
        """Subscribe ``key`` into a channel of ``capacity`` samples (``ring``: drop the oldest when full, else
        block the sender); the result has ``try_recv()`` (a sample or None)."""

    def publisher(self, key: str) -> Any:
        """A data publisher on ``key`` (:func:`data_publisher`); it has ``put(payload)``."""

    def put(self, key: str, payload: bytes) -> None:
        """Put one msgpack ``payload`` on ``key`` (diagnostics)."""

    def token(self, key: str) -> Any:
        """Declare the liveliness token ``key``."""

    def queryable(self, key: str, handler: Callable[[Request], None]) -> Any:
        """Answer the queries on ``key`` with ``handler(request)``."""

    def get(self, key: str, timeout: float) -> list[tuple[str, bytes]]:
        """Query ``key``: the (key, payload) of the replies that came within ``timeout`` s."""


class ZenohTransport:
    """:class:`Transport` on an open zenoh.Session (which its owner closes).

    Parameters
    ----------
    session : zenoh.Session
    realtime : bool
        Its data publishers drop on congestion instead of blocking (:func:`data_publisher`).
    """

    def __init__(self, session: zenoh.Session, realtime: bool = False):
        self.session = session
        self.realtime = realtime
        self._encoding = zenoh.Encoding(schema.ENCODING)

    def subscribe(self, key, callback):
        return self.session.declare_subscriber(key, callback)

    def subscribe_channel(self, key, capacity, ring):
        channel = zenoh.handlers.RingChannel if ring else zenoh.handlers.FifoChannel
        return self.session.declare_subscriber(key, channel(capacity))

    def publisher(self, key):
        return data_publisher(self.session, key, self.realtime)

    def put(self, key, payload):
        self.session.put(key, payload, encoding=self._encoding)

    def token(self, key):
        return self.session.liveliness().declare_token(key)

    def queryable(self, key, handler):
        enc = self._encoding

        def on_query(query: zenoh.Query) -> None:
            handler(Request(str(query.key_expr), query.parameters,
                            lambda k, payload: query.reply(k, payload, encoding=enc)))
        return self.session.declare_queryable(key, on_query)

    def get(self, key, timeout):
        return [(str(r.ok.key_expr), r.ok.payload.to_bytes()) for r in self.session.get(key, timeout=timeout)
                if r.ok is not None]


# -- the fake ---------------------------------------------------------------------------------------------
class _Payload:
    """Enough of zenoh.ZBytes: ``len`` and ``to_bytes()``."""

    def __init__(self, data: bytes):
        self._data = bytes(data)

    def __len__(self):
        return len(self._data)

    def to_bytes(self) -> bytes:
        return bytes(bytearray(self._data))         # a new object on every call, as zenoh.ZBytes gives


class FakeSample:
    """A received sample as :class:`FakeTransport` delivers it (``key_expr``; ``payload`` with ``len`` and
    ``to_bytes()``).

    Parameters
    ----------
    key : str
    data : bytes
    """

    def __init__(self, key: str, data: bytes):
        self.key_expr = key
        self.payload = _Payload(data)


class _Declared:
    """Something a :class:`FakeTransport` declared: listed in its table under ``key`` until undeclared."""

    def __init__(self, table: dict, key: str, **attrs):
        self.key, self._table = key, table
        self.__dict__.update(attrs)
        table[key] = self

    def undeclare(self) -> None:
        if self._table.get(self.key) is self:
            del self._table[self.key]


class FakePublisher(_Declared):
    """A data publisher of :class:`FakeTransport`: what it put is in ``sent`` (and the transport's ``outputs``)."""

    def __init__(self, transport: FakeTransport, key: str):
        super().__init__(transport.publishers, key)
        self.sent: list[bytes] = []
        self._outputs = transport.outputs

    def put(self, payload: bytes) -> None:
        self.sent.append(payload)
        self._outputs.append((self.key, payload))


class FakeChannel(_Declared):
    """A subscriber channel of :class:`FakeTransport` (poll mode): ``try_recv()`` as zenoh's."""

    def __init__(self, transport: FakeTransport, key: str, capacity: int, ring: bool):
        super().__init__(transport.subscribers, key)
        self.capacity, self.ring = capacity, ring
        self._q: deque = deque()

    def push(self, sample) -> None:
        if len(self._q) >= self.capacity and self.ring:
            self._q.popleft()
        self._q.append(sample)

    def try_recv(self):
        try:
            return self._q.popleft()
        except IndexError:
            return None


class FakeTransport:
    """A :class:`Transport` without a network, for tests and benches.

    Parameters
    ----------
    replies : mapping of str to list of bytes, optional
        What :meth:`get` answers: key -> payloads (every key that intersects the queried one replies).

    Attributes
    ----------
    outputs : list of (str, bytes)
        Every payload put by a data publisher, in order.
    puts : list of (str, bytes)
        Every :meth:`put` (diagnostics), in order.
    publishers, tokens, queryables, subscribers : dict
        What is declared now, by key (undeclared ones are removed).
    gets : list of str
        The keys queried with :meth:`get`.
    """

    def __init__(self, replies: Mapping[str, list[bytes]] | None = None):
        self.replies = dict(replies or {})
        self.outputs: list[tuple[str, bytes]] = []
        self.puts: list[tuple[str, bytes]] = []
        self.publishers: dict[str, FakePublisher] = {}
        self.tokens: dict[str, Any] = {}
        self.queryables: dict[str, Any] = {}
        self.subscribers: dict[str, Any] = {}
        self.gets: list[str] = []

    # what a stage calls
    def subscribe(self, key, callback):
        return _Declared(self.subscribers, key, callback=callback)

    def subscribe_channel(self, key, capacity, ring):
        return FakeChannel(self, key, capacity, ring)

    def publisher(self, key):
        return FakePublisher(self, key)

    def put(self, key, payload):
        self.puts.append((key, payload))

    def token(self, key):
        return _Declared(self.tokens, key)

    def queryable(self, key, handler):
        return _Declared(self.queryables, key, handler=handler)

    def get(self, key, timeout):
        self.gets.append(key)
        return [(k, p) for k, payloads in self.replies.items() if intersects(k, key) for p in payloads]

    # what a test calls
    def deliver(self, key: str, payload: bytes) -> int:
        """Deliver one sample on ``key`` to every subscriber of it, in this thread: a callback runs now, a
        channel queues it. Returns the number of subscribers reached."""
        sample = FakeSample(key, payload)
        n = 0
        for sub_key, sub in list(self.subscribers.items()):
            if intersects(sub_key, key):
                if isinstance(sub, FakeChannel):
                    sub.push(sample)
                else:
                    sub.callback(sample)
                n += 1
        return n

    def query(self, key: str, params: Mapping[str, str] | None = None) -> list[tuple[str, bytes]]:
        """Query ``key`` (with ``params``) on the declared queryables: the (key, payload) replies."""
        out: list[tuple[str, bytes]] = []
        for qkey, q in list(self.queryables.items()):
            if intersects(qkey, key):
                q.handler(Request(key, dict(params or {}), lambda k, p: out.append((k, p))))
        return out
