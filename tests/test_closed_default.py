"""Closed by default (issue 18, item 7): a process started with no zenoh flags listens on loopback only.

* ``test_flagless_processes_listen_on_loopback_only``: a stage (tire_force_rls) and ``vdse-sensor-sim``
  started with **no zenoh flag and no config file**; every TCP socket they listen on (``ss -ltnp``) is
  bound to 127.0.0.1; a TCP connect and a Zenoh session to the same port on this machine's non-loopback
  address are refused. Control: a stage started with ``--listen tcp/0.0.0.0:P`` is reached through that
  address (its liveliness token is seen) and printed the "beyond loopback without authentication" warning.
* ``test_flagless_stage_unreachable_from_another_namespace`` (needs root and ``ip``): the same stage in a
  network namespace joined to this one by a veth pair (another "host"): nothing reaches it through the
  veth address; the control stage in that namespace with ``--listen tcp/0.0.0.0:P`` is reached.
"""
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from services.common.zconfig import free_ports
from vdse.pipeline import supervisor
from vdse.pipeline.testing import wait_alive

ROOT = Path(__file__).resolve().parents[1]
TAG = f"{os.getpid() % 100000}"


def _listening(pid: int, netns: str | None = None, timeout: float = 60.0) -> list[tuple[str, int]]:
    """(address, port) of every TCP socket process ``pid`` listens on, once it listens on any."""
    cmd = (["ip", "netns", "exec", netns] if netns else []) + ["ss", "-ltnpH"]
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=30).stdout
        socks = []
        for line in out.splitlines():
            if f"pid={pid}," in line:
                local = line.split()[3]
                addr, _, port = local.rpartition(":")
                socks.append((addr.strip("[]"), int(port)))
        if socks:
            return socks
        time.sleep(0.2)
    return []


def _non_loopback_ipv4() -> str | None:
    out = subprocess.run(["ip", "-4", "-o", "addr"], capture_output=True, text=True).stdout if shutil.which("ip") else ""
    for m in re.finditer(r"inet (\d+\.\d+\.\d+\.\d+)/", out):
        if not m.group(1).startswith("127."):
            return m.group(1)
    return None


def _tcp_refused(addr: str, port: int) -> bool:
    try:
        with socket.create_connection((addr, port), timeout=2):
            return False
    except OSError:
        return True


def _client(addr: str, port: int) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/{addr}:{port}"]))
    c.insert_json5("connect/timeout_ms", "2000")
    c.insert_json5("connect/exit_on_failure", "true")
    c.insert_json5("scouting/multicast/enabled", "false")
    return c


def _zenoh_refused(addr: str, port: int) -> bool:
    try:
        s = zenoh.open(_client(addr, port))
    except Exception:  # noqa: BLE001 - zenoh.ZError: unable to connect
        return True
    s.close()
    return False


def _check(procs, addr, netns=None):
    """Flagless processes: loopback sockets only, unreachable through ``addr``."""
    for p in procs:
        socks = _listening(p.popen.pid, netns)
        assert socks, f"{p.name} listens on nothing: {p.tail()}"
        assert all(a == "127.0.0.1" for a, _ in socks), (p.name, socks)
        for _, port in socks:
            assert _tcp_refused(addr, port), f"{p.name}: {addr}:{port} accepted a TCP connection"
            assert _zenoh_refused(addr, port), f"{p.name}: a zenoh session connected through {addr}:{port}"


def _control(proc, addr, port, netns=None):
    socks = _listening(proc.popen.pid, netns)
    assert ("0.0.0.0", port) in socks, socks
    with zenoh.open(_client(addr, port)) as s:
        assert wait_alive(s, "ego", ["mu_sp"], 30), proc.tail()
    end = time.monotonic() + 10
    while "beyond loopback" not in proc.tail(50) and time.monotonic() < end:
        time.sleep(0.2)
    assert "warning: listening on tcp/0.0.0.0:" in proc.tail(50), proc.tail()


def test_flagless_processes_listen_on_loopback_only(tmp_path):
    addr = _non_loopback_ipv4()
    if addr is None or shutil.which("ss") is None:
        pytest.skip("needs a non-loopback IPv4 address on this machine and the `ss` command")
    logs = tmp_path / "logs"
    (port,) = free_ports(1)
    procs = []
    try:
        procs = [supervisor.start("tire_force_rls", [], logs),
                 supervisor.start("sensor_sim", ["--wait-for", "nobody", "--wait-timeout", "120"], logs)]
        control = supervisor.start("mu_sp", ["--listen", f"tcp/0.0.0.0:{port}"], logs)
        procs.append(control)
        _check(procs[:2], addr)
        _control(control, addr, port)
        assert all(p.alive() for p in procs), [p.tail() for p in procs]
    finally:
        supervisor.stop_all(procs)


def _ip(*args, check=True):
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30, check=check)


def test_flagless_stage_unreachable_from_another_namespace(tmp_path):
    if shutil.which("ip") is None or shutil.which("ss") is None:
        pytest.skip("the `ip` and `ss` commands (iproute2) are needed")
    ns, here, there = f"vdseL{TAG}", f"lh{TAG}", f"lt{TAG}"
    r = _ip("netns", "add", ns, check=False)
    if r.returncode != 0:
        pytest.skip(f"cannot create network namespaces here (`ip netns add` failed: {r.stderr.strip()})")
    logs = tmp_path / "logs"
    procs = []
    try:
        _ip("-n", ns, "link", "set", "lo", "up")
        _ip("link", "add", here, "type", "veth", "peer", "name", there)
        _ip("link", "set", there, "netns", ns)
        _ip("addr", "add", "10.78.1.1/24", "dev", here)
        _ip("link", "set", here, "up")
        _ip("-n", ns, "addr", "add", "10.78.1.2/24", "dev", there)
        _ip("-n", ns, "link", "set", there, "up")
        env = dict(os.environ, PYTHONUNBUFFERED="1", OPENBLAS_NUM_THREADS="1")
        logs.mkdir(parents=True)

        def start_in(name, argv):
            path = logs / f"{name}.log"
            with open(path, "ab") as fh:
                p = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", supervisor.MODULES[name],
                                      *argv], stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     env=env, cwd=str(ROOT))
            return supervisor.Proc(name, p, path, argv)
        procs.append(start_in("tire_force_rls", []))
        procs.append(start_in("mu_sp", ["--listen", "tcp/0.0.0.0:7447"]))
        _check(procs[:1], "10.78.1.2", ns)
        _control(procs[1], "10.78.1.2", 7447, ns)
    finally:
        supervisor.stop_all(procs)
        _ip("netns", "del", ns, check=False)
        _ip("link", "del", here, check=False)


def test_shipped_configs_listen_beyond_loopback_only_with_authentication(tmp_path):
    """Every deploy/ config (and every one make_credentials.py writes) that listens beyond loopback
    authenticates who connects; the systemd units use the secure configs."""
    from services.common.zconfig import authenticates_incoming, listen_endpoints, open_listeners
    sys.path.insert(0, str(ROOT / "deploy" / "secure"))
    import make_credentials
    files = sorted((ROOT / "deploy").rglob("*.json5"))
    for tls in (False, True):
        if tls and shutil.which("openssl") is None:
            continue
        made = make_credentials.make(tmp_path / f"s{tls}", "tcp/192.0.2.1:7447", tls=tls, router_host="192.0.2.1")
        files += [made[k] for k in made if k != "credentials"]
    beyond = []
    for f in files:
        conf = zenoh.Config.from_file(str(f))
        assert open_listeners(conf) == [], f
        if any(not e.startswith("tcp/127.0.0.1") for e in listen_endpoints(conf)):
            beyond.append(f.name)
            assert authenticates_incoming(conf), f
    assert "router.json5" in beyond                    # the secure router templates/instances
    units = {p.name: p.read_text() for p in (ROOT / "deploy" / "systemd").glob("*.service")}
    for name, text in units.items():
        cmd = next(ln for ln in text.splitlines() if ln.startswith("ExecStart="))
        assert "--config /etc/vdse/secure/" in cmd, (name, cmd)


def test_listen_beyond_loopback_without_credentials_warns(capsys):
    import argparse
    from services.common.zconfig import add_config_arguments, get_config_from_args
    p = argparse.ArgumentParser()
    add_config_arguments(p)
    for argv, warned in ((["--listen", "tcp/0.0.0.0:7447"], True), (["--listen", "tcp/[::]:0"], True),
                         (["--mode", "router"], False), ([], False), (["--listen", "tcp/127.0.0.1:0"], False),
                         (["--listen", "tcp/0.0.0.0:7447", "--cfg", "transport/auth/usrpwd/dictionary_file:'x.txt'"],
                          False)):
        get_config_from_args(p.parse_args(argv), prog="vdse-test")
        err = capsys.readouterr().err
        assert ("vdse-test: warning: listening on" in err) == warned, (argv, err)
