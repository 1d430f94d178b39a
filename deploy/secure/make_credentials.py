#!/usr/bin/env python3
"""Make the credentials and per-user configs of the secured multi-host deployment.

    python deploy/secure/make_credentials.py --out DIR [--router-endpoint tcp/HOST:7447]
                                             [--vehicles ID[,ID...]] [--tls] [--router-host HOST]

Writes to DIR (mode 0700, files 0600):

* ``credentials.txt`` -- ``user:password`` per line, random passwords, for the router's
  ``transport/auth/usrpwd/dictionary_file``;
* ``router.json5``    -- ``deploy/secure/router.json5`` with the router's password, the absolute path
  of ``credentials.txt`` and the sensor source's keys for each of ``--vehicles`` (access control: see
  that file);
* one client config per user, named after the unit/console script that uses it (systemd
  ``vdse-stage@%i`` reads ``DIR/%i.json5``): ``sensor-sim.json5`` (user sensor_source),
  ``tire-force-rls.json5``, ``state-ckf.json5``, ``mu-sp.json5``, ``monitor.json5`` (vdse status, record,
  view), each ``deploy/secure/client.json5`` with its user/password and the router endpoint.

``--tls`` also makes a CA, a router certificate (CN and SAN = ``--router-host``) and one client
certificate per user (CN = user name) with the ``openssl`` command, switches the endpoints to
``tls/...``, turns on mutual TLS (``transport/link/tls``) and binds each access-control subject to both
the user name and the certificate's common name: Zenoh checks the certificate and the password
separately (a session with one user's certificate and another user's password still opens), but such a
session matches no subject and is denied every message (``default_permission: deny``).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import secrets
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
USERS = ("sensor_source", "tire_force_rls", "state_ckf", "mu_sp", "monitor")
#: the client config file of each user: the console script / systemd instance that uses it
FILES = {"sensor_source": "sensor-sim", "tire_force_rls": "tire-force-rls", "state_ckf": "state-ckf",
         "mu_sp": "mu-sp", "monitor": "monitor"}
_VEHICLE_ID = re.compile(r"^[^/*$?#\s]+$")


def scope_vehicles(text: str, vehicles) -> str:
    """Each ``"...VEHICLE..."`` string of the router template -> one string per vehicle id."""
    vehicles = list(vehicles)
    bad = [v for v in vehicles if not _VEHICLE_ID.match(v)]
    if not vehicles or bad:
        raise ValueError(f"--vehicles: one or more vehicle ids, each one key chunk (no '/', '*', '$', '?', '#'"
                         f" or blank): {bad or vehicles}")
    return re.sub(r'"([^"]*)VEHICLE([^"]*)"',
                  lambda m: ", ".join(json.dumps(m.group(1) + v + m.group(2)) for v in vehicles), text)


def bind_certificates(text: str, router_cn: str) -> str:
    """Add ``cert_common_names`` to every subject of the router template: the user's own name (the CN of
    the certificate make_certs gives it); the router's is ``router_cn``."""
    def sub(m):
        user = m.group(2)
        cn = router_cn if user == "router" else user
        return f'{m.group(1)}, cert_common_names: [{json.dumps(cn)}]'
    out, n = re.subn(r'(\{ id: "[^"]+", usernames: \["([^"]+)"\])', sub, text)
    assert n >= len(USERS) + 1, "template changed: cannot bind the subjects to certificates"
    return out


def _write(path: Path, text: str) -> None:
    path.write_text(text)
    os.chmod(path, 0o600)


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, text=True)


def make_certs(out: Path, router_host: str, users=USERS) -> dict[str, Path]:
    """CA + router cert (CN/SAN router_host) + a client cert per user (CN = user), with the openssl CLI."""
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
             "-days", "3650", "-subj", "/CN=vdse-ca", cwd=out)
    san = f"IP:{router_host}" if router_host.replace(".", "").isdigit() else f"DNS:{router_host}"

    def leaf(name: str, cn: str, ext: str):
        _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr",
                 "-subj", f"/CN={cn}", cwd=out)
        (out / f"{name}.ext").write_text(ext)
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
                 "-out", f"{name}.pem", "-days", "825", "-sha256", "-extfile", f"{name}.ext", cwd=out)
        os.chmod(out / f"{name}.key", 0o600)

    leaf("router", router_host, f"subjectAltName={san}\nextendedKeyUsage=serverAuth,clientAuth\n")
    for u in users:
        leaf(u, u, f"subjectAltName=DNS:{u}\nextendedKeyUsage=clientAuth\n")
    return {"ca": out / "ca.pem"}


def make(out: Path, router_endpoint: str, tls: bool = False, router_host: str = "127.0.0.1",
         users=USERS, vehicles=("ego",)) -> dict[str, Path]:
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    pw = {u: secrets.token_urlsafe(18) for u in ("router",) + tuple(users)}
    _write(out / "credentials.txt", "".join(f"{u}:{p}\n" for u, p in pw.items()))
    if tls:
        make_certs(out, router_host, users)
        router_endpoint = "tls/" + router_endpoint.split("/", 1)[1]
    router = scope_vehicles((HERE / "router.json5").read_text(), vehicles)
    if tls:
        router = bind_certificates(router, router_host)
    router = router.replace('"CHANGE_ME_ROUTER_PASSWORD"', json.dumps(pw["router"]))
    router = router.replace('dictionary_file: "credentials.txt"', f'dictionary_file: {json.dumps(str(out / "credentials.txt"))}')
    listen = "tls/0.0.0.0:" + router_endpoint.rsplit(":", 1)[1] if tls else "tcp/0.0.0.0:" + router_endpoint.rsplit(":", 1)[1]
    router = router.replace('endpoints: ["tcp/0.0.0.0:7447"]', f"endpoints: [{json.dumps(listen)}]")
    if tls:
        router = _add_tls(router, {"root_ca_certificate": out / "ca.pem", "listen_private_key": out / "router.key",
                                   "listen_certificate": out / "router.pem", "enable_mtls": True,
                                   "connect_private_key": out / "router.key", "connect_certificate": out / "router.pem"})
    _write(out / "router.json5", router)
    paths = {"router": out / "router.json5", "credentials": out / "credentials.txt"}
    client = (HERE / "client.json5").read_text()
    for u in users:
        c = client.replace('"tcp/ROUTER_HOST:7447"', json.dumps(router_endpoint))
        c = c.replace('user: "USER"', f"user: {json.dumps(u)}").replace('password: "PASSWORD"',
                                                                      f"password: {json.dumps(pw[u])}")
        if tls:
            c = _add_tls(c, {"root_ca_certificate": out / "ca.pem", "enable_mtls": True,
                             "connect_private_key": out / f"{u}.key", "connect_certificate": out / f"{u}.pem"})
        path = out / f"{FILES.get(u, u)}.json5"
        _write(path, c)
        paths[u] = path
    return paths


def _add_tls(text: str, tls: dict) -> str:
    """Insert ``transport/link/tls`` into a config text made from our templates (``link: { tx: ... }``)."""
    body = ", ".join(f"{k}: {json.dumps(v if isinstance(v, bool) else str(v))}" for k, v in tls.items())
    old = "link: { tx: { lease: 600, keep_alive: 4 } },"
    assert old in text, "template changed: cannot place transport/link/tls"
    return text.replace(old, f"link: {{ tx: {{ lease: 600, keep_alive: 4 }}, tls: {{ {body} }} }},")


def cli(argv=None) -> int:
    p = argparse.ArgumentParser(prog="make_credentials.py", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="output folder (created, mode 0700)")
    p.add_argument("--router-endpoint", default="tcp/ROUTER_HOST:7447", help="endpoint the clients connect to")
    p.add_argument("--tls", action="store_true", help="also make certificates (openssl) and use mutual TLS")
    p.add_argument("--router-host", default="127.0.0.1", help="router host name/IP for its certificate")
    p.add_argument("--vehicles", default="ego", metavar="ID[,ID...]",
                   help="the vehicle ids the sensor source may publish for (default: ego)")
    a = p.parse_args(argv)
    try:
        paths = make(Path(a.out), a.router_endpoint, a.tls, a.router_host,
                     vehicles=[v for v in a.vehicles.split(",") if v])
    except ValueError as e:
        p.error(str(e))
    for k, v in paths.items():
        print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(cli())
