"""`vdse view`: a real `vdse view` process fed over loopback Zenoh, read by a headless WebSocket client
(vdse.wsclient, on the `websockets` package: not the SDK that serves). Every wait has a timeout."""
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest

pytest.importorskip("foxglove", reason="vdse view is an extra: pip install -e '.[view]'")
pytest.importorskip("websockets", reason="the test client needs websockets: pip install -e '.[view]'")

import zenoh  # noqa: E402

from services.common import schema as wire  # noqa: E402
from services.common.zconfig import free_ports  # noqa: E402
from vdse.liveview import health_schema  # noqa: E402
from vdse.pipeline.testing import Mesh, wait_until  # noqa: E402
from vdse.recording import schemas  # noqa: E402
from vdse.wsclient import FoxgloveClient  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
LAYOUT = REPO / "deploy" / "foxglove" / "vdse-layout.json"


def _paths(node):
    """Every message path of a layout (Plot series, state transitions, raw messages)."""
    if isinstance(node, dict):
        for k, v in node.items():
            if k in ("value", "topicPath") and isinstance(v, str) and v.startswith("/"):
                yield v
            else:
                yield from _paths(v)
    elif isinstance(node, list):
        for v in node:
            yield from _paths(v)


def test_layout_is_generated_and_every_path_names_a_schema_field():
    sys.path.insert(0, str(LAYOUT.parent))
    import make_layout
    assert LAYOUT.read_text() == make_layout.layout_json("ego"), "run python deploy/foxglove/make_layout.py"
    layout = json.loads(LAYOUT.read_text())
    known = {t: schemas.topic_schema(t) for t in wire.TOPICS}
    known["health"] = health_schema()
    known["alive"] = schemas.ALIVE_SCHEMA
    known["diagnostics"] = schemas.DIAGNOSTICS_SCHEMA
    paths = list(_paths(layout))
    assert len(paths) > 40
    for p in paths:
        assert p.startswith("/vdse/ego/"), p
        topic, _, field = p[len("/vdse/ego/"):].partition(".")
        assert topic in known, p
        node = known[topic]
        for part in filter(None, field.split(".")):
            node = node["properties"][part]          # KeyError: the layout names a field no message has
    fields = {p.split(".", 1)[1] for p in paths if "." in p}
    assert {"vx", "true_vx", "mu_lo_fl", "mu_hi_rr", "mu_valid_fl", "true_mu_rr", "alive.state_ckf"} <= fields


@pytest.fixture
def view():
    mesh = Mesh(["test", "view"])
    for _ in range(3):
        # free_ports releases the port it found; a zenoh listener on port 0 can be given it before vdse view
        # binds it (seen once on a fresh clone: "Failed to bind port: Address already in use"): then another port
        port = free_ports(1)[0]
        proc = subprocess.Popen([sys.executable, "-m", "vdse.cli", "view", "--port", str(port), "--health-s",
                                 "0.3", "--vehicle-id", "*", *mesh.args("view")], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
        if not _port_taken_at_start(proc, port):
            break
    try:
        with zenoh.open(mesh.config("test")) as session:
            yield session, proc, port
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=20)


def _port_taken_at_start(proc, port) -> bool:
    """Wait until ``port`` accepts a connection (True: no) or ``proc`` exits; True if it exited because the
    port was taken by then (anything else is the test's to see)."""
    import socket
    end = time.monotonic() + 60
    while time.monotonic() < end and proc.poll() is None:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return False
        except OSError:
            time.sleep(0.1)
    if proc.poll() is None:
        return False
    _, err = proc.communicate()
    if "Address already in use" in err:
        return True
    raise AssertionError(err)


def connect(port, proc):
    end = time.monotonic() + 30
    while True:
        assert proc.poll() is None, proc.communicate()
        try:
            return FoxgloveClient(f"ws://127.0.0.1:{port}", timeout=2.0)
        except ConnectionError:
            if time.monotonic() > end:
                raise
            time.sleep(0.2)


def state(k):
    f = {**wire.synthetic_inputs(["state"]), "t": 1e-3 * k, "vx": 10.0 + k / 3, "mu_lo_fl": 0.4}
    return wire.encode("state", f, seq=k, stage="state_ckf", run="r1")


def test_view_serves_the_bus_to_a_websocket_client(view):
    session, proc, port = view
    pub = session.declare_publisher(wire.key("ego", "state"))
    assert wait_until(lambda: pub.matching_status.matching, 30, ())
    client = connect(port, proc)
    try:
        pub.put(state(0))                           # the first message creates (advertises) the channel
        ch = client.wait_channel("/vdse/ego/state")
        assert ch["encoding"] == "json" and ch["schemaName"] == "vdse.state"
        assert ch.get("schemaEncoding") == "jsonschema"
        assert json.loads(ch["schema"]) == schemas.topic_schema("state")
        client.subscribe("/vdse/ego/state")
        time.sleep(0.3)
        t0 = time.time()
        pub.put(b"\x92\x01\x02")                                          # not a map: rejected, not sent
        pub.put(wire._ENCODER.encode({**wire.make_message("state", wire.synthetic_inputs(["state"]), seq=1,
                                                          stage="x"), "vx": 1e9}))   # out of range
        for k in range(1, 101):
            pub.put(state(k))
        got = client.take(100, 20.0)
        assert len(got) == 100 and client.take(1, 0.5) == []
        msgs = [json.loads(p) for _, _, _, p in got]
        assert [m["seq"] for m in msgs] == list(range(1, 101))
        assert [m["vx"] for m in msgs] == [10.0 + k / 3 for k in range(1, 101)]      # exact
        assert all(m["mu_lo_fl"] == 0.4 for m in msgs)                              # extras pass through
        assert all(t0 - 1 < lt / 1e9 < time.time() + 1 for _, lt, _, _ in got)     # receive times
    finally:
        client.close()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=20)
    counts = json.loads(out.strip().splitlines()[-1])
    assert counts["rejected"] == {"not_a_map": 1, "out_of_range": 1} and counts["forwarded"]["state"] == 101


def test_view_health_channel(view):
    session, proc, port = view
    token = session.liveliness().declare_token(wire.alive_key("car9", "state_ckf"))

    def stats(q):
        q.reply("vdse/car9/stats/state_ckf", msgpack.packb({"processed": 7, "published": 6, "rejected": {"malformed": 2},
                                                            "counters": {"lost": 3, "late": 1}}))
    qbl = session.declare_queryable("vdse/car9/stats/state_ckf", stats)
    client = connect(port, proc)
    try:
        client.wait_channel("/vdse/car9/health", 20.0)
        client.wait_channel("/vdse/car9/alive", 20.0)
        client.subscribe("/vdse/car9/health")
        got = client.take(1, 10.0)
        assert got, "no health message"
        h = json.loads(got[0][3])
        import jsonschema
        jsonschema.validate(h, health_schema())
        assert h["vehicle"] == "car9" and h["stages_alive"] == 1 and h["alive"] == {"state_ckf": 1.0}
        assert h["processed"] == {"state_ckf": 7.0} and h["lost"] == {"state_ckf": 3.0}
        assert h["late"] == {"state_ckf": 1.0} and h["rejected"] == {"state_ckf": 2.0}
        token.undeclare()
        assert wait_until(lambda: any(json.loads(m[3])["alive"].get("state_ckf") == 0.0
                                      for m in client.take(1, 0.5)), 15.0, ())
    finally:
        client.close()
        qbl.undeclare()


def test_view_without_the_extra_or_with_a_taken_port_says_why(view):
    session, proc, port = view
    client = connect(port, proc)
    client.close()
    r = subprocess.run([sys.executable, "-m", "vdse.cli", "view", "--port", str(port), "--duration", "1",
                        "--connect", "tcp/127.0.0.1:1"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "cannot start the WebSocket server" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="set_nodelay reads /proc (Linux)")
def test_set_nodelay_turns_nagle_off_on_the_servers_connections():
    """foxglove-sdk 0.30 leaves Nagle on for its clients (a 30-40 ms tail at 1 kHz); vdse view sets TCP_NODELAY
    on its own established connections of the server port, and only those."""
    import socket
    from vdse.liveview import set_nodelay
    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    other = socket.create_server(("127.0.0.1", 0))
    cli, cli2 = socket.create_connection(("127.0.0.1", port)), socket.create_connection(other.getsockname())
    conn, _ = srv.accept()
    conn2, _ = other.accept()
    try:
        assert conn.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 0
        assert set_nodelay(port) == 1
        assert conn.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0
        assert conn2.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 0      # another port: untouched
        assert cli.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 0        # the client's end: untouched
        conn.sendall(b"x")
        assert cli.recv(1) == b"x"                                                # the socket still works
    finally:
        for s in (cli, cli2, conn, conn2, srv, other):
            s.close()
