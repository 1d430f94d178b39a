"""Access: the multi-host config with authentication and access control (deploy/secure/).

Credentials (random passwords) and, for the mTLS variant, a CA and certificates (``openssl`` CLI) are made
by ``deploy/secure/make_credentials.py`` in a temporary folder. The router (deploy/router.py with the
generated router.json5: usrpwd dictionary + access_control, default deny) serves the stages, each
authenticated as its own user. Shown, with real processes over loopback:

* the lockstep pipeline runs through it (every seq, same numbers as the replay);
* puts by authenticated but unauthorised sessions (the monitor user on every key, mu_sp on sensors,
  tire_force_rls on mu, ...) reach no stage: every counter of every stage is unchanged, and a third session
  subscribed to vdse/** sees none of them; the same put by the sensor source does reach the stages;
* a session without credentials, with a wrong password, or (mTLS) without a client certificate cannot
  connect;
* forged control answers from second, unauthorised identities -- a liveliness token, stats answers, a
  resume seed -- are not seen, with a control from the identity that may give them
  (``test_forged_liveliness_stats_and_seed_are_not_accepted``);
* reads are per role and the sensor source is scoped to its vehicle ids
  (``test_reads_are_per_role_and_the_sensor_source_is_scoped_to_its_vehicles``).
"""
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest
import zenoh

from services.common.zconfig import free_ports
from services.common import schema
from services.common.logformat import MEASURED, read_log
from vdse.pipeline import supervisor
from vdse.pipeline.recorder import Recorder
from vdse.pipeline.status import collect
from vdse.pipeline.testing import max_abs_diff, replay_columns, short_log, wait_alive

ROOT = Path(__file__).resolve().parents[1]
SECURE = ROOT / "deploy" / "secure"
sys.path.insert(0, str(SECURE))
import make_credentials  # noqa: E402

STAGES = ("tire_force_rls", "state_ckf", "mu_sp")


def _conf(path, **over):
    c = zenoh.Config.from_file(str(path))
    c.insert_json5("connect/timeout_ms", "3000")
    c.insert_json5("connect/exit_on_failure", "true")
    for k, v in over.items():
        c.insert_json5(k.replace("__", "/"), json.dumps(v))
    return c


def _cannot_connect(conf) -> bool:
    try:
        s = zenoh.open(conf)
    except Exception:  # noqa: BLE001 - zenoh.ZError: unable to connect
        return True
    s.close()
    return False


def _snapshot(session):
    end = time.monotonic() + 20      # a stats reply can miss one query's timeout on a loaded host: retry
    while True:
        st = collect(session, "ego", 2.0).get("ego", {})
        if all("processed" in st.get(s, {}) for s in STAGES) or time.monotonic() > end:
            break
    return {s: {k: st[s].get(k) for k in ("received", "processed", "published", "rejected", "counters")}
            for s in STAGES}


@pytest.mark.parametrize("tls", [False, True], ids=["usrpwd", "usrpwd+mtls"])
def test_secured_router_auth_and_acl(tls, tmp_path):
    if tls and shutil.which("openssl") is None:
        pytest.skip("openssl CLI not installed: cannot make the test certificates")
    (port,) = free_ports(1)
    proto = "tls" if tls else "tcp"
    cfg = make_credentials.make(tmp_path / "secure", f"tcp/127.0.0.1:{port}", tls=tls, router_host="127.0.0.1")
    rlog = open(tmp_path / "router.log", "wb")
    router = subprocess.Popen([sys.executable, str(ROOT / "deploy" / "router.py"), "--config", str(cfg["router"]),
                               "--listen", f"{proto}/127.0.0.1:{port}"], stdout=rlog, stderr=subprocess.STDOUT)
    log = short_log(tmp_path / "log.csv", duration=0.8)
    n = len(read_log(log)["t"])
    logs = tmp_path / "logs"
    procs = []
    try:
        procs = [supervisor.start(s, ["--config", str(cfg[s])], logs) for s in STAGES]
        with zenoh.open(_conf(cfg["monitor"])) as session, zenoh.open(_conf(cfg["monitor"])) as watcher:
            seen = []
            wsub = watcher.declare_subscriber("vdse/**", lambda s: seen.append((str(s.key_expr), s.payload.to_bytes())))
            rec = Recorder(session)
            try:
                assert wait_alive(session, "ego", STAGES, 60), [p.tail() for p in procs]
                sim = supervisor.start("sensor_sim", ["--config", str(cfg["sensor_source"]), "--log", str(log),
                                                      "--wait-for", "tire_force_rls,state_ckf,mu_sp,recorder"], logs)
                procs.append(sim)
                assert sim.popen.wait(120) == 0, sim.tail()
                assert rec.wait_complete(n, 15), f"gaps: {rec.gaps(n)}"
                assert max(max_abs_diff(rec.estimates(), replay_columns(rec.log_columns())).values()) <= 1e-9
                time.sleep(0.5)
                before = _snapshot(session)
                assert any(k == "vdse/ego/state" for k, _ in seen), "the watcher saw nothing"
                seen.clear()
                # -- unauthorised puts ---------------------------------------------------------------
                row = {c: float(read_log(log)[c][0]) for c in MEASURED}
                evil_sensors = msgpack.packb({**row, "seq": 0, "schema": 1, "stage": "intruder", "run": "evil"})
                intruders = {"monitor": ["sensors", "tire_force", "state", "mu", "truth"],
                             "mu_sp": ["sensors", "tire_force", "state"],
                             "tire_force_rls": ["sensors", "state", "mu"],
                             "state_ckf": ["sensors", "tire_force", "mu"]}
                for user, topics in intruders.items():
                    with zenoh.open(_conf(cfg[user])) as s:
                        time.sleep(0.3)          # declarations routed
                        for t in topics:
                            for payload in (evil_sensors, b"\xc1garbage", msgpack.packb([1, 2])):
                                s.put(f"vdse/ego/{t}", payload)
                        time.sleep(0.3)
                time.sleep(1.0)
                after = _snapshot(session)
                assert after == before, {s: (before[s], after[s]) for s in STAGES if before[s] != after[s]}
                assert seen == [], seen[:5]
                # -- control: the sensor source may put sensors, and it reaches the stages ------------
                with zenoh.open(_conf(cfg["sensor_source"])) as s:
                    time.sleep(0.3)
                    s.put("vdse/ego/sensors", evil_sensors)
                    time.sleep(0.3)
                ok = lambda: _snapshot(session)["tire_force_rls"]["received"].get("sensors", 0) \
                    == before["tire_force_rls"]["received"]["sensors"] + 1  # noqa: E731
                end = time.monotonic() + 10
                while not ok() and time.monotonic() < end:
                    time.sleep(0.2)
                assert ok(), "the sensor source's put did not reach tire_force_rls"
            finally:
                rec.close()
                wsub.undeclare()
        # -- unauthenticated sessions cannot connect -------------------------------------------------
        no_auth = _conf(cfg["monitor"], transport__auth__usrpwd__user=None, transport__auth__usrpwd__password=None)
        assert _cannot_connect(no_auth), "a session without credentials connected"
        assert _cannot_connect(_conf(cfg["monitor"], transport__auth__usrpwd__password="wrong")), "wrong password"
        assert _cannot_connect(_conf(cfg["monitor"], transport__auth__usrpwd__user="nobody",
                                     transport__auth__usrpwd__password="x")), "unknown user connected"
        if tls:
            no_cert = _conf(cfg["monitor"], transport__link__tls__connect_private_key=None,
                            transport__link__tls__connect_certificate=None)
            assert _cannot_connect(no_cert), "a session without a client certificate connected"
            plain = _conf(cfg["monitor"], connect__endpoints=[f"tcp/127.0.0.1:{port}"])
            assert _cannot_connect(plain), "a plain-TCP session connected to the TLS router"
        # and a legitimate one still can
        assert not _cannot_connect(_conf(cfg["monitor"]))
    finally:
        supervisor.stop_all(procs)
        router.terminate()
        try:
            router.wait(5)
        except subprocess.TimeoutExpired:
            router.kill()
            router.wait(5)
        rlog.close()


# ----------------------------------------------------------------------------- forged control answers
FORGED_SEQ = 777777


def _forged(topic: str, impl: str) -> bytes:
    floats, lists, _ = schema._NAMES[topic]
    fields = {n: (0.9 if n.startswith("mu_") else 0.0) for n in floats}
    fields.update({n: [0.0] * 9 for n in lists})
    if topic == "state":
        fields["vx"] = 40.0          # on a 10 m/s road: what the forged seed did
    return schema.encode(topic, fields, seq=FORGED_SEQ, stage="forger", run="forged", impl=impl)


class Forger:
    """A session that claims to be mu_sp (liveliness token), answers the stats query of mu_sp and of
    tire_force_rls with forged counters, and answers seed queries on vdse/ego/state and vdse/ego/mu with a
    forged resume seed (state_ckf's impl, vx = 40 m/s, seq FORGED_SEQ). ``stats``: the stages whose
    stats it forges (never the forger's own: answering for itself is its right)."""

    def __init__(self, conf, name, stats=("mu_sp", "tire_force_rls")):
        self.name = name
        self.session = zenoh.open(conf)
        s = self.session
        self.objs = [s.liveliness().declare_token("vdse/ego/alive/mu_sp")]
        for stage in stats:
            key = schema.stats_key("ego", stage)
            payload = msgpack.packb({"forged": name, "processed": 10**9, "impl": "forged"})
            self.objs.append(s.declare_queryable(key, lambda q, k=key, p=payload: q.reply(k, p)))
        for topic in ("state", "mu"):
            key = schema.key("ego", topic)
            payload = _forged(topic, "state_ckf:asrckf" if topic == "state" else "mu_sp:sp")
            self.objs.append(s.declare_queryable(key, lambda q, k=key, p=payload: q.reply(k, p)))

    def close(self):
        for o in self.objs:
            o.undeclare()
        self.session.close()


def _alive(session):
    return {str(r.ok.key_expr) for r in session.liveliness().get("vdse/ego/alive/*", timeout=1.0) if r.ok is not None}


def _stats_replies(session):
    out = []
    # every reply, not one per key (the default consolidation would hide a forged reply behind a real one)
    for r in session.get("vdse/ego/stats/*", timeout=1.5, consolidation=zenoh.ConsolidationMode.NONE):
        if r.ok is not None:
            out.append((str(r.ok.key_expr), msgpack.unpackb(r.ok.payload.to_bytes(), raw=False)))
    return out


def _start_ckf_and_read_seed(cfg, logs, tag):
    """Start state_ckf (a restart), wait for its token, stop it; the log line of the seeds it took."""
    p = supervisor.start("state_ckf", ["--config", str(cfg["state_ckf"])], logs / tag)
    try:
        with zenoh.open(_conf(cfg["monitor"])) as s:
            assert wait_alive(s, "ego", ["state_ckf"], 60), p.tail()
    finally:
        supervisor.stop_all([p])
    return [ln for ln in p.tail(200).splitlines() if "resuming vehicle" in ln]


@pytest.mark.parametrize("tls", [False, True], ids=["usrpwd", "usrpwd+mtls"])
def test_forged_liveliness_stats_and_seed_are_not_accepted(tls, tmp_path):
    """Second, unauthorised identities forge a liveliness token of mu_sp (which is not running), stats
    answers of mu_sp and tire_force_rls, and a resume seed for state_ckf. Forgers: ``monitor``
    (authenticated, read-only), ``tire_force_rls`` (a stage claiming another stage's keys) and, with mTLS,
    a session holding tire_force_rls's certificate with mu_sp's password (a certificate not bound to
    that user). None of it is seen: no mu_sp token, no forged stats reply, `vdse-sensor-sim --wait-for
    mu_sp` does not start, a restarted state_ckf takes no seed. Control: the same forgeries made with
    mu_sp's own credentials (its token, its own stats key, a seed on its input key ``state``) are seen,
    and its stats answer on tire_force_rls's key is still not."""
    if tls and shutil.which("openssl") is None:
        pytest.skip("openssl CLI not installed: cannot make the test certificates")
    (port,) = free_ports(1)
    proto = "tls" if tls else "tcp"
    cfg = make_credentials.make(tmp_path / "secure", f"tcp/127.0.0.1:{port}", tls=tls, router_host="127.0.0.1")
    rlog = open(tmp_path / "router.log", "wb")
    router = subprocess.Popen([sys.executable, str(ROOT / "deploy" / "router.py"), "--config", str(cfg["router"]),
                               "--listen", f"{proto}/127.0.0.1:{port}"], stdout=rlog, stderr=subprocess.STDOUT)
    logs = tmp_path / "logs"
    procs = []
    forgers = []
    try:
        procs = [supervisor.start("tire_force_rls", ["--config", str(cfg["tire_force_rls"])], logs)]
        with zenoh.open(_conf(cfg["monitor"])) as mon:
            assert wait_alive(mon, "ego", ["tire_force_rls"], 60), procs[0].tail()
            forgers = [Forger(_conf(cfg["monitor"]), "monitor"), Forger(_conf(cfg["tire_force_rls"]), "rls", ("mu_sp", "state_ckf"))]
            if tls:
                sec = tmp_path / "secure"
                forgers.append(Forger(_conf(cfg["mu_sp"], transport__link__tls__connect_private_key=str(sec / "tire_force_rls.key"),
                                            transport__link__tls__connect_certificate=str(sec / "tire_force_rls.pem")),
                                      "rls-cert+mu_sp-password"))
            time.sleep(1.0)                  # declarations routed (or refused)
            seen_tokens = []
            lsub = mon.liveliness().declare_subscriber("vdse/ego/alive/mu_sp", lambda s: seen_tokens.append(s.kind),
                                                       history=True)
            time.sleep(0.5)
            alive = _alive(mon)
            replies = _stats_replies(mon)
            assert "vdse/ego/alive/mu_sp" not in alive, alive
            assert seen_tokens == [], seen_tokens
            assert [k for k, d in replies if "forged" in d] == [], replies
            assert any(k == "vdse/ego/stats/tire_force_rls" and "forged" not in d for k, d in replies), replies
            sim = supervisor.start("sensor_sim", ["--config", str(cfg["sensor_source"]), "--max-samples", "10",
                                                  "--wait-for", "mu_sp", "--wait-timeout", "3"], logs)
            assert sim.popen.wait(60) == 4, sim.tail()          # "stages not alive after 3 s"
            assert _start_ckf_and_read_seed(cfg, logs, "forged") == []
            for f in forgers:
                f.close()
            forgers = []
            # -- control: mu_sp's own credentials may give these answers --------------------------------
            forgers = [Forger(_conf(cfg["mu_sp"]), "mu_sp")]
            time.sleep(1.0)
            assert "vdse/ego/alive/mu_sp" in _alive(mon)
            replies = _stats_replies(mon)
            assert [k for k, d in replies if "forged" in d] == ["vdse/ego/stats/mu_sp"], replies
            lines = _start_ckf_and_read_seed(cfg, logs, "control")
            assert lines and f"state seq {FORGED_SEQ}" in lines[-1], lines
            lsub.undeclare()
    finally:
        for f in forgers:
            f.close()
        supervisor.stop_all(procs)
        router.terminate()
        try:
            router.wait(5)
        except subprocess.TimeoutExpired:
            router.kill()
            router.wait(5)
        rlog.close()


def test_reads_are_per_role_and_the_sensor_source_is_scoped_to_its_vehicles(tmp_path):
    """Reads: a sample on vdse/ego/sensors reaches subscribers of tire_force_rls's and monitor's identity,
    not those of mu_sp (which reads only state) or sensor_source (which reads only mu); mu_sp's stats
    query on tire_force_rls gets no answer, monitor's does. Scope: the sensor source (made for
    ``--vehicles ego,car7``) reaches the bus on ego and car7, not on car9."""
    (port,) = free_ports(1)
    cfg = make_credentials.make(tmp_path / "secure", f"tcp/127.0.0.1:{port}", vehicles=("ego", "car7"))
    rlog = open(tmp_path / "router.log", "wb")
    router = subprocess.Popen([sys.executable, str(ROOT / "deploy" / "router.py"), "--config", str(cfg["router"]),
                               "--listen", f"tcp/127.0.0.1:{port}"], stdout=rlog, stderr=subprocess.STDOUT)
    procs = []
    sessions = []
    try:
        procs = [supervisor.start("tire_force_rls", ["--config", str(cfg["tire_force_rls"])], tmp_path / "logs")]
        got = {}
        for user in ("tire_force_rls", "monitor", "mu_sp", "sensor_source"):
            s = zenoh.open(_conf(cfg[user]))
            sessions.append(s)
            got[user] = []
            s.declare_subscriber("vdse/*/sensors", lambda smp, u=user: got[u].append(str(smp.key_expr)))
            if user == "monitor":
                s.declare_subscriber("vdse/**", lambda smp: got.setdefault("monitor_all", []).append(str(smp.key_expr)))
        mon = sessions[1]
        assert wait_alive(mon, "ego", ["tire_force_rls"], 60), procs[0].tail()
        time.sleep(0.5)
        src = zenoh.open(_conf(cfg["sensor_source"]))
        sessions.append(src)
        time.sleep(0.5)
        for vid in ("ego", "car7", "car9"):
            src.put(f"vdse/{vid}/sensors", b"\xc1probe")       # malformed: the stages only count it
        time.sleep(1.5)
        assert sorted(got["tire_force_rls"]) == ["vdse/car7/sensors", "vdse/ego/sensors"], got
        assert sorted(got["monitor"]) == ["vdse/car7/sensors", "vdse/ego/sensors"], got
        assert "vdse/car9/sensors" not in got.get("monitor_all", []), got
        assert got["mu_sp"] == [] and got["sensor_source"] == [], got
        mu = sessions[2]
        assert list(mu.get("vdse/ego/stats/*", timeout=1.5)) == []
        assert [str(r.ok.key_expr) for r in mon.get("vdse/ego/stats/*", timeout=1.5) if r.ok is not None] \
            == ["vdse/ego/stats/tire_force_rls"]
    finally:
        for s in sessions:
            s.close()
        supervisor.stop_all(procs)
        router.terminate()
        try:
            router.wait(5)
        except subprocess.TimeoutExpired:
            router.kill()
            router.wait(5)
        rlog.close()
