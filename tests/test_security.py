"""Authenticated sessions and access control (services/security.py, docs/SECURITY.md).

The system tests run the real ``pfc up`` (authentication on, its default) as a
subprocess on loopback and attack it with real Zenoh sessions: no credentials,
another system's credentials, an observer, and a service identity that is not
the one a key belongs to. A fake is proven not to arrive by a legitimate
subscriber that does receive the genuine messages on the same key.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import REPO, dial_only_session, free_port, small_config, wait_until, write_config

# one real system and a dozen CLI processes: minutes on a loaded 2-core machine, not the default 120 s
pytestmark = pytest.mark.timeout(400)

MARK = b"FAKE-from-the-test"
SERVICES = ("bench", "fastloop", "windid", "recorder")


# --------------------------------------------------------------------------- credentials and rules
def test_acl_covers_every_identity_and_zenoh_accepts_it():
    import zenoh

    from services import security

    acl = security.acl_config()
    assert acl["default_permission"] == "deny" and acl["enabled"]
    assert {s["id"] for s in acl["subjects"]} == set(security.IDENTITIES)
    ids = {r["id"] for r in acl["rules"]}
    assert all(set(p["rules"]) <= ids for p in acl["policies"])
    conf = zenoh.Config()
    conf.insert_json5("access_control", json.dumps(acl))  # Zenoh's own schema check
    # only the fast loop may put DM commands, only the bench slopes, the wind ID / operator coefficients
    def putters(key, message="put"):
        """Identities whose ``message`` on ``key`` a session admits (ingress)."""
        allowed = set()
        for p in acl["policies"]:
            for rid in p["rules"]:
                r = next(x for x in acl["rules"] if x["id"] == rid)
                if message in r["messages"] and "ingress" in r["flows"] and key in r["key_exprs"]:
                    allowed.update(p["subjects"])
        return allowed - {"router"}  # a router relays; its clients are checked on its ingress

    assert putters("pfc/*/dm/commands") == {"fastloop"}
    assert putters("pfc/*/wfs/slopes") == {"bench"}
    assert putters("pfc/*/control/coefficients") == {"windid", "operator"}
    # alive/<service> and status/<service> come only from that service
    for svc in ("bench", "fastloop", "windid", "recorder"):
        assert putters(f"pfc/*/alive/{svc}", "liveliness_token") == {svc}
        assert putters(f"pfc/*/status/{svc}", "declare_queryable") == {svc}
        assert putters(f"pfc/*/status/{svc}", "reply") == {svc}
    # control queries only from operators; observers only subscribe to telemetry (and acks)
    assert putters("pfc/*/control/**", "query") == {"operator"}
    observer = next(p for p in acl["policies"] if p["subjects"] == ["observer"])
    subscribes = {k for rid in observer["rules"] for r in acl["rules"] if r["id"] == rid
                  and "declare_subscriber" in r["messages"] and "ingress" in r["flows"] for k in r["key_exprs"]}
    assert subscribes == {"pfc/*/telemetry/**", "pfc/*/control/coefficients/ack"}


def test_credentials_are_private_and_bad_ones_are_named(tmp_path):
    from services import security, transport
    from services.config import ZenohConfig

    d = security.write_credentials(tmp_path / "creds", ["router"])
    assert (d.stat().st_mode & 0o777) == 0o700
    for ident in security.IDENTITIES:
        assert ((d / f"{ident}.json").stat().st_mode & 0o777) == 0o600
    assert ((d / "users.txt").stat().st_mode & 0o777) == 0o600
    users = dict(line.split(":", 1) for line in (d / "users.txt").read_text().split())
    assert set(users) == set(security.IDENTITIES) and len(set(users.values())) == len(users)
    assert security.load_identity(d / "bench.json", expect="bench").user == "bench"

    with pytest.raises(security.SecurityError, match="not empty"):
        security.write_credentials(d)
    with pytest.raises(security.SecurityError, match="does not exist"):
        security.load_identity(d / "nobody.json")
    with pytest.raises(security.SecurityError, match="is for 'observer', this process is 'fastloop'"):
        security.load_identity(d / "observer.json", expect="fastloop")
    os.chmod(d / "operator.json", 0o644)
    with pytest.raises(security.SecurityError, match="readable by other users.*chmod 600"):
        security.load_identity(d / "operator.json")
    odd = tmp_path / "admin.json"
    odd.write_text(json.dumps({**json.loads((d / "bench.json").read_text()), "user": "admin"}))
    os.chmod(odd, 0o600)
    with pytest.raises(security.SecurityError, match="unknown identity 'admin'"):
        security.load_identity(odd)

    # auth is on by default: a session without credentials is an error naming the remedy
    with pytest.raises(security.SecurityError, match="--credentials FILE"):
        transport.zenoh_config(ZenohConfig(), "cli")
    # a service takes its own identity from the set and listens with the dictionary; a client never listens
    zc = transport.zenoh_config(ZenohConfig(credentials_dir=str(d)), "fastloop")
    assert json.loads(zc.get_json("listen/endpoints")) == ["tls/127.0.0.1:7447"]
    assert json.loads(zc.get_json("transport/auth/usrpwd/user")) == "fastloop"
    # a service with a bad file stops at once with the file named, before it builds anything
    os.chmod(d / "bench.json", 0o640)
    cfg = write_config(tmp_path / "svc.toml", {"zenoh": {"credentials_dir": str(d)}})
    r = subprocess.run([sys.executable, "-m", "services.cli", "serve", "bench", "--config", str(cfg)], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and f"{d / 'bench.json'} is readable by other users" in r.stderr, r.stderr
    os.chmod(d / "bench.json", 0o600)
    cli = transport.zenoh_config(ZenohConfig(credentials=str(d / "bench.json")), "cli")
    assert json.loads(cli.get_json("listen/endpoints")) == []
    assert json.loads(cli.get_json("connect/endpoints")) == ["tls/127.0.0.1:7447"]


def test_router_config_file_carries_the_systems_acl():
    """configs/zenoh-router.json5 (zenohd in docker-compose) applies exactly the rules of the services."""
    import zenoh

    from services import security

    conf = zenoh.Config.from_file(str(REPO / "configs" / "zenoh-router.json5"))
    ours = zenoh.Config()
    ours.insert_json5("access_control", json.dumps(security.acl_config()))  # normalised by Zenoh, like the file
    assert json.loads(conf.get_json("access_control")) == json.loads(ours.get_json("access_control"))
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")) == "/run/secrets/pfc/users.txt"


# --------------------------------------------------------------------------- counting refusals
def _zlog(thread: str, level: str, target: str, msg: str) -> bytes:
    """One line as Zenoh 1.10's log formatter writes it (colours included)."""
    return (f"\x1b[2m2026-12-18T01:20:59.018170Z\x1b[0m \x1b[35m{level}\x1b[0m {thread} "
            f"\x1b[2m{target}\x1b[0m\x1b[2m:\x1b[0m {msg}\n").encode()


ACL = "zenoh::net::routing::interceptor::access_control"
OBS_ZID, FL_ZID = "c11d89c6ff96e0c8f1fa5cabb06afdeb", "b87d048f2b1488e3e941b4e3e4446e53"


def _subject(ident: str, zid: str) -> str:
    return f"{zid} on Interface(lo)+CertCommonName({ident})+Username({ident})+Transport(Tls)+{zid}"


def test_refusal_counter_counts_dropped_messages_and_refused_links_not_cache_decisions():
    """The parser of services/refusals.py on the lines Zenoh 1.10.2 writes: when the ACL caches the
    permissions of a key it decides all nine message types, most of them "unauthorized" — those
    are not refusals; a cached or uncached decision about a message is; allowed ones are dropped
    from the log, everything else passes through, a line split across two chunks included."""
    from services.refusals import RefusalCounter, directives

    assert directives("off") == ""
    assert "access_control" not in directives("links") and f"{ACL}=trace" in directives("all")
    with pytest.raises(ValueError):
        directives("most")
    c = RefusalCounter()
    key = "pfc/up-1/dm/commands"
    labels = ["Query", "Reply", "Put", "Delete", "Declare/Undeclare Subscriber", "Declare/Undeclare Queryable",
              "Declare/Undeclare Liveliness Token", "Liveliness Query", "Declare Liveliness Subscriber"]
    cache = [_zlog("ThreadId(01)", "TRACE", ACL, f"ACL (ingress): caching permissions for `{key}` ...")]
    for lab in labels:
        verdict = "is authorized to" if lab == "Put" else "is unauthorized to"
        cache.append(_zlog("ThreadId(01)", "TRACE", ACL, f"{_subject('fastloop', FL_ZID)} {verdict} {lab} (ingress) on {key}"))
    # the observer's own cache block, on another thread, interleaved with the fast loop's
    obs_cache = [_zlog("rx-1 ThreadId(10)", "TRACE", ACL, f"ACL (ingress): caching permissions for `{key}` ...")]
    obs_cache += [_zlog("rx-1 ThreadId(10)", "TRACE", ACL, f"{_subject('observer', OBS_ZID)} is unauthorized to "
                        f"{lab} (ingress) on {key}") for lab in labels]
    mixed = [x for pair in zip(cache, obs_cache) for x in pair] + cache[len(obs_cache):]
    allowed = _zlog("rx-0 ThreadId(09)", "TRACE", ACL, f"Using cached result: {FL_ZID} is authorized to Put (ingress) on {key}")
    cached_deny = _zlog("rx-0 ThreadId(09)", "TRACE", ACL,
                        f"Using cached result: {OBS_ZID} is unauthorized to Put (ingress) on {key}")
    uncached_deny = _zlog("rx-1 ThreadId(10)", "TRACE", ACL, f"{_subject('observer', OBS_ZID)} is unauthorized to "
                          "Query (ingress) on pfc/up-1/control/gain")
    tls = _zlog("acc-0 ThreadId(05)", " WARN", "zenoh_link_tls::unicast",
                "received fatal alert: DecryptError. Hint: increase the system open file limit.")
    pwd = _zlog("acc-0 ThreadId(05)", "DEBUG", "zenoh_transport::unicast::establishment::accept",
                "UsrPwd extension - Recv OpenSyn. Invalid password. at usrpwd.rs:424.")
    other = _zlog("ThreadId(01)", "DEBUG", ACL, "Access control is enabled")
    text = b"".join(mixed) + allowed * 5 + cached_deny * 3 + uncached_deny + tls * 2 + pwd + other + b"print()\n"
    out = c.feed(text[:1000]) + c.feed(text[1000:]) + c.flush()
    assert c.snapshot() == {"acl:observer:Put:dm/commands": 3, "acl:observer:Query:control/gain": 1,
                            "link:tls": 2, "link:usrpwd": 1}
    assert c.total() == 7
    # the refusals and everything that is not an ACL decision reach the log; allowed decisions do not
    assert out == cached_deny * 3 + uncached_deny + tls * 2 + pwd + other + b"print()\n"
    # the common chunk with refusals = "all": admitted messages only, dropped unparsed, the rest kept
    assert c.feed(allowed * 50 + b"print()\n" + allowed) == b"print()\n" and c.total() == 7
    # a chunk without any refusal target is passed on as it is, without being split
    assert c.feed(b"plain text, no newline yet") == b"plain text, no newline yet"
    # the map is bounded: a sender choosing new keys lands in one bucket
    for i in range(100):
        c.feed(_zlog("rx-1 ThreadId(10)", "TRACE", ACL, f"{_subject('observer', OBS_ZID)} is unauthorized to "
                     f"Declare Subscriber (ingress) on pfc/up-1/x{i}"))
    assert len(c.snapshot()) == c.max_keys + 1 and c.snapshot()["acl:(other keys)"] == 100 - (c.max_keys - 4)


def test_refusal_counter_counts_a_refused_redial_not_a_peer_that_is_not_listening_yet():
    """A configured endpoint that closes our handshake (a second link to a peer already linked to
    us, which Zenoh re-dials every second) is counted as ``link:redial``; the connection refused
    by a peer that does not listen yet (start-up) is not; both lines reach the log."""
    from services.refusals import RefusalCounter, directives

    assert "zenoh::net::runtime::orchestrator=debug" in directives("links")
    orch = "zenoh::net::runtime::orchestrator"
    refused = _zlog("net-2 ThreadId(11)", "DEBUG", orch,
                    "Unable to connect to configured peer tls/127.0.0.1:53051! Received a close message (reason "
                    "INVALID) in response to an OpenSyn on: TransportLinkUnicast { link: Link { src: "
                    "tls/127.0.0.1:49292, dst: tls/127.0.0.1:53051 } }. Retry in 1s.")
    not_yet = _zlog("net-0 ThreadId(04)", "DEBUG", orch,
                    "Unable to connect to configured peer tls/127.0.0.1:46949! Can not create a new TLS link "
                    "bound to IpAddress 127.0.0.1:46949: Connection refused (os error 111). Retry in 75ms.")
    c = RefusalCounter()
    out = c.feed(not_yet * 4 + refused * 3) + c.flush()
    assert c.snapshot() == {"link:redial": 3}
    assert out == not_yet * 4 + refused * 3


# --------------------------------------------------------------------------- a real system
class _System:
    """A `pfc up` subprocess (auth on) and what it printed for clients."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        cfg = small_config(free_port(), loop=f"sec{os.getpid()}")
        del cfg["zenoh"]["auth"]  # the default: on
        # always subscribed to the POL: listening in bursts (the default), the wind ID is not a
        # subscriber of telemetry/pol between bursts, and its Zenoh then never sees (nor counts) a
        # message put there (seen: 1 run in 6 with the observer's puts between two bursts)
        cfg["windid"] = {"interval_s": 2.0, "frames": 512, "listening": "continuous"}
        # every refusal counted, ACL drops included (the default counts refused links only: the ACL
        # part costs CPU on every admitted message, docs/SECURITY.md); a 500 Hz N = 16 loop affords it
        cfg["zenoh"]["refusals"] = "all"
        self.config = write_config(tmp / "sec.toml", cfg)
        self.out = tmp / "up.out"
        with open(self.out, "wb") as f:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "services.cli", "up", "--config", str(self.config), "--duration", "0",
                 "--quiet", "--logs", str(tmp / "logs"), "--record", str(tmp / "run.h5")],
                cwd=REPO, stdout=f, stderr=subprocess.STDOUT, start_new_session=True,
                env=dict(os.environ, PYTHONUNBUFFERED="1"),
            )
        line = wait_until(self._clients_line, timeout_s=120, what=lambda: f"pfc up's client line:\n{self.text()}")
        m = re.search(r"clients: ((?:--connect \S+ )+)--loop (\S+) --credentials (\S+)", line)
        # the hub, then the telemetry publisher and each service (all dialled, as pfc up's observer does)
        self.endpoints = m[1].replace("--connect", "").split()
        self.endpoint, self.loop, self.operator = self.endpoints[0], m[2], m[3]
        self.creds = Path(self.operator).parent
        self.observer = str(self.creds / "observer.json")

    def text(self) -> str:
        return self.out.read_text(errors="replace")

    def _clients_line(self):
        if self.proc.poll() is not None:
            pytest.fail(f"pfc up exited with {self.proc.returncode}:\n{self.text()}")
        return next((ln for ln in self.text().splitlines() if "clients: --connect" in ln), None)

    def zcfg(self, credentials: str | None, **kw):
        from services.config import ZenohConfig

        return ZenohConfig(loop=self.loop, connect=list(self.endpoints), credentials=credentials, **kw)

    def pfc(self, *args: str, credentials: str | None = None, timeout: float = 60) -> subprocess.CompletedProcess:
        env = {k: v for k, v in os.environ.items() if k not in ("PFC_CONNECT", "PFC_LOOP", "PFC_CREDENTIALS")}
        env.update(PFC_CONNECT=",".join(self.endpoints), PFC_LOOP=self.loop)
        if credentials:
            env["PFC_CREDENTIALS"] = credentials
        return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=REPO, env=env,
                              capture_output=True, text=True, timeout=timeout)

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGINT)  # pfc up stops its children by pid, then exits
            try:
                self.proc.wait(40)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
                pytest.fail(f"pfc up did not stop on SIGINT:\n{self.text()}")


@pytest.fixture
def system(tmp_path):
    s = _System(tmp_path)
    try:
        from services import transport, wire

        # frames flowing, seen by an operator: the secured system works, and every service is
        # reached by dialling the endpoints the clients line names (no link left to gossip)
        with dial_only_session(s.zcfg(s.operator)) as session:
            transport.require_link(session, s.zcfg(s.operator), 30)
            assert transport.wait_for_alive(session, wire.Keys(s.loop), SERVICES, 60), s.text()
        yield s
    finally:
        s.stop()
    assert s.proc.returncode == 0, s.text()
    # the summary says what Zenoh refused each service (the observer's puts on dm/commands at the bench)
    summary = next((ln for ln in s.text().splitlines() if "refused by Zenoh" in ln), "")
    assert "bench " in summary and "acl:observer:Put:dm/commands" in summary and "[all]" in summary, s.text()
    # no service re-dialled, once a second, a peer that refused a second link for the run (the
    # handshakes of docs/ARCHITECTURE.md: dozens per pair in a run this long); a link that drops on
    # a loaded machine may be refused a few times until the stale one times out
    redials = sum(int(n) for n in re.findall(r"link:redial (\d+)", summary))
    assert redials <= 5, s.text()


def _status(session, loop, service):
    from services import transport, wire

    return transport.get_status(session, wire.Keys(loop), service, 3.0).get(service, {})


def _a_session_without_the_systems_credentials_is_refused(system, tmp_path):
    from services import transport, wire

    keys = wire.Keys(system.loop)
    # no credentials at all: plain tcp to the TLS port (Zenoh opens the session, it never links)
    plain = system.zcfg(None, auth="off").model_copy(update={"connect": [system.endpoint.replace("tls/", "tcp/")]})
    with transport.open_session(plain, "pytest") as s:
        with pytest.raises(transport.TransportError, match="no Zenoh link"):
            transport.require_link(s, plain, 3.0)
        assert transport.alive_services(s, keys, 1.0) == set()
    # valid-looking credentials of another system (its own CA and passwords)
    from services.security import write_credentials

    other = write_credentials(tmp_path / "other")
    with transport.open_session(system.zcfg(str(other / "operator.json")), "pytest") as s:
        with pytest.raises(transport.TransportError, match="credentials were refused"):
            transport.require_link(s, system.zcfg(str(other / "operator.json")), 3.0)
        assert transport.alive_services(s, keys, 1.0) == set()
    # the CLI says why instead of reporting an empty system
    r = system.pfc("status", "--timeout", "3", credentials=str(other / "operator.json"))
    assert r.returncode == 1 and "credentials were refused" in r.stderr, r.stdout + r.stderr
    r = system.pfc("status", "--timeout", "3")
    assert r.returncode == 2 and "no credentials were given" in r.stderr, r.stdout + r.stderr
    # the operator's file works
    r = system.pfc("status", credentials=system.operator)
    assert r.returncode == 0 and "alive bench, fastloop, recorder, windid" in r.stdout, r.stdout + r.stderr


def _an_observer_reads_telemetry_and_status_but_cannot_command(system):
    from services import transport, wire

    keys = wire.Keys(system.loop)
    with transport.open_session(system.zcfg(system.observer), "pytest") as s:
        transport.require_link(s, system.zcfg(system.observer), 10)
        sub = transport.ring_subscriber(s, keys.telemetry("residual"), capacity=64)
        got = wait_until(lambda: sub.try_recv(), timeout_s=30, what="residual telemetry for the observer")
        assert wire.decode_telemetry(got.payload, "residual").frame >= 0
        assert set(SERVICES) <= transport.alive_services(s, keys, 1.0)
        before = _status(s, system.loop, "fastloop")
        assert before.get("state") == "running"

    for argv in (("swap", "dc-lqg"), ("set", "gain", "0.1"), ("loop", "open"), ("auto", "off"),
                 ("record", "--frames", "10", "--timeout", "3", str(system.tmp / "obs.h5"))):
        r = system.pfc(*argv, "--timeout", "3", credentials=system.observer) if argv[0] != "record" else \
            system.pfc(*argv, credentials=system.observer)
        assert r.returncode != 0 and "applied" not in r.stdout, (argv, r.stdout, r.stderr)
        assert "no reply" in r.stderr or "no recorder answered" in r.stderr, (argv, r.stdout, r.stderr)

    with transport.open_session(system.zcfg(system.operator), "pytest") as s:
        transport.require_link(s, system.zcfg(system.operator), 10)
        after = _status(s, system.loop, "fastloop")
        # nothing the observer asked for happened: same controller pin, loop closed, no swap logged
        assert after["loop_closed"] is True
        assert after.get("auto") == before.get("auto")
        assert [w for w in after.get("swaps", []) if w.get("what") != "coefficients"] == \
               [w for w in before.get("swaps", []) if w.get("what") != "coefficients"]
        assert not (system.tmp / "obs.h5").exists()
        # the operator may: the same requests with rights are answered and taken
        r = system.pfc("set", "leak", "0.99", credentials=system.operator)
        assert r.returncode == 0 and "applied: leak" in r.stdout, r.stdout + r.stderr
        r = system.pfc("record", "--frames", "10", "--timeout", "60", str(system.tmp / "op.h5"),
                       credentials=system.operator)
        # pfc up --record keeps the recorder busy: its refusal is an answer, which the observer never got
        assert "refused: busy" in r.stderr or (r.returncode == 0 and (system.tmp / "op.h5").is_file()), \
            r.stdout + r.stderr


def _fake_commands_status_and_liveliness_from_a_non_role_identity_reach_nobody(system):
    """An observer and the wind ID's identity put on the frame-path keys and fake the services'
    liveliness tokens and status. Two listening sessions of the system (as a service and `pfc up`
    are) that the attackers are directly linked to — checked, so the ACL is what stops the fakes —
    receive the genuine messages and none of the fakes; the services count no rejected input."""
    import zenoh

    from services import transport, wire

    keys = wire.Keys(system.loop)
    trusted = system.zcfg(None, credentials_dir=str(system.creds), peer_listen=["tcp/127.0.0.1:0"])
    # the recorder's identity may subscribe to the raw keys; "up" is pfc up's own (observer) session
    with transport.open_session(trusted, "recorder", hub=False) as watcher, \
            transport.open_session(trusted, "up", hub=False) as checker:
        subs = {k: transport.ring_subscriber(watcher, k, capacity=4096)
                for k in (keys.commands, keys.slopes, keys.coefficients)}
        wait_until(lambda: subs[keys.commands].try_recv() and subs[keys.slopes].try_recv(), timeout_s=30,
                   what="genuine slopes and commands at the listening watcher")

        last: dict = {}

        def counters():
            last.update({n: _status(checker, system.loop, n).get("rejected_total") for n in SERVICES})
            return dict(last) if None not in last.values() else None

        # A status reply needs a direct link from the checker to each service (a peer does not
        # forward between two others); the checker dials each service's endpoint, and a niced slow
        # service completes the handshake when it gets the CPU (on a loaded 2-core machine: over
        # 30 s). Their liveliness tokens say the link is there; then each status query is answered
        # by the service's control thread.
        assert transport.wait_for_alive(checker, keys, SERVICES, 120), \
            f"the checker sees alive {sorted(transport.alive_services(checker, keys, 1.0))}, not all of {SERVICES}"
        base = wait_until(counters, timeout_s=90, what=lambda: f"every service's status (rejected_total), got {last}")
        attackers = []
        try:
            for ident in ("observer", "windid"):
                cfg = system.zcfg(str(system.creds / f"{ident}.json"))
                s = transport.open_session(cfg, "pytest")
                attackers.append(s)
                transport.require_link(s, cfg, 10)
            obs, wind = attackers
            zids = {str(s.info.zid()) for s in attackers}

            def linked():
                return all(zids <= {str(z) for z in t.info.peers_zid()} for t in (watcher, checker))

            wait_until(linked, timeout_s=30, what="the attackers linked directly to the watcher and the checker")
            # tokens of services that do not run here: a duplicate of a live service's token is merged
            # with it by Zenoh and would only show once the service died (the rules forbid both)
            fakes = [obs.liveliness().declare_token(keys.alive("telemetry")),
                     wind.liveliness().declare_token(keys.alive("view"))]
            for who, n in ((obs, "fastloop"), (obs, "recorder"), (obs, "telemetry"), (wind, "view")):
                fakes.append(who.declare_queryable(keys.status(n), lambda q, n=n: q.reply(
                    keys.status(n), wire.encode_status(n, {"state": "FAKE", "pid": 1}))))
            time.sleep(1.0)
            for _ in range(50):
                for k in (keys.commands, keys.slopes, keys.coefficients):
                    obs.put(k, MARK)
                for k in (keys.commands, keys.slopes):  # the wind ID's identity may put coefficients, not these
                    wind.put(k, MARK)
                time.sleep(0.02)
            time.sleep(1.0)

            seen: dict[str, list[bytes]] = {}
            for k, sub in subs.items():
                seen[k] = []
                while (smp := sub.try_recv()) is not None:
                    seen[k].append(smp.payload.to_bytes())
            assert not any(MARK in p for ps in seen.values() for p in ps), {k: len(v) for k, v in seen.items()}
            assert seen[keys.commands] and seen[keys.slopes]  # the genuine streams went on meanwhile

            tokens = [str(r.ok.key_expr) for r in checker.liveliness().get(keys.alive_all, timeout=1.0) if r.ok]
            # one token per genuine service, none of the fakes
            assert sorted(tokens) == sorted(keys.alive(n) for n in SERVICES), tokens
            # every reply, not one per key: a fake beside a genuine status must not hide behind it
            replies = [r.ok for r in checker.get(keys.status_all, timeout=3.0,
                                                  consolidation=zenoh.ConsolidationMode.NONE) if r.ok]
            states = [wire.decode_status(r.payload) for r in replies]
            assert not any(st.get("state") == "FAKE" for st in states), states
            assert sorted(wire.Keys.last_segment(r.key_expr) for r in replies) == sorted(SERVICES)
            # had one fake reached the bench, the fast loop or the recorder, its wire checks would count it
            assert counters() == base
            for f in fakes:
                f.undeclare()
        finally:
            for s in attackers:
                try:
                    s.close()
                except zenoh.ZError:
                    pass


def _refused(session, loop) -> dict[str, dict]:
    """``service -> status`` of every service, once each answers (a status is small and cheap)."""
    got: dict[str, dict] = {}

    def every():
        for n in SERVICES:
            if n not in got:
                st = _status(session, loop, n)
                if "refused" in st:
                    got[n] = st
        return dict(got) if len(got) == len(SERVICES) else None

    return wait_until(every, timeout_s=90, what=lambda: f"the refusal counters of {SERVICES}, got {sorted(got)}")


def _every_refusal_is_counted_where_it_happens(system, tmp_path):
    """Each session counts what its Zenoh refused (services/refusals.py): an observer's puts on
    the frame-path keys and its control queries, exactly, at every service that drops them; a
    stranger's refused links (one count per attempt: Zenoh retries); nothing for legitimate traffic."""
    from services import transport, wire

    keys = wire.Keys(system.loop)
    with transport.open_session(system.zcfg(system.operator), "pytest") as op:
        transport.require_link(op, system.zcfg(system.operator), 30)
        first = _refused(op, system.loop)
        assert all(st["refusals"] == "all" for st in first.values()), {n: st["refusals"] for n, st in first.items()}
        # the system ran, frames flowing, status asked, and nobody was refused anything (a re-dial
        # refused after a link dropped on a loaded machine is the link's business: the teardown
        # bounds those)
        assert {n: {k: v for k, v in st["refused"].items() if k != "link:redial"} for n, st in first.items()} \
            == {n: {} for n in SERVICES}
        zids = {n: st["zid"] for n, st in first.items()}

        n_put, n_query = 20, 5
        cfg = system.zcfg(system.observer, peer_listen=["tcp/127.0.0.1:0"])
        with transport.open_session(cfg, "pytest") as obs:
            transport.require_link(obs, cfg, 10)
            # linked to every service directly (gossip), so each message reaches each subscriber once
            wait_until(lambda: set(zids.values()) <= {str(z) for z in obs.info.peers_zid()}, timeout_s=60,
                       what=lambda: f"the observer linked to every service {zids}")
            pub = obs.declare_publisher(keys.commands)
            wait_until(lambda: pub.matching_status.matching, timeout_s=30, what="a subscriber of dm/commands")
            time.sleep(1.0)  # the services' declarations are all in after the links
            for i in range(n_put):
                pub.put(MARK)  # a declared key: Zenoh's cached decision
                for k in (keys.slopes, keys.coefficients, keys.telemetry("pol")):
                    obs.put(k, MARK)  # undeclared keys: a decision each time
            for _ in range(n_query):
                assert [r for r in obs.get(keys.control("gain"), payload=b"0.5", timeout=1.0) if r.ok] == []
            pub.undeclare()

        def counted():
            now = _refused(op, system.loop)
            # each at every session subscribed to the key (the recorder records telemetry, not the
            # raw frame keys, in this system), once per message
            want = {
                ("bench", "acl:observer:Put:dm/commands"): n_put,
                ("fastloop", "acl:observer:Put:wfs/slopes"): n_put,
                ("fastloop", "acl:observer:Put:control/coefficients"): n_put,
                ("recorder", "acl:observer:Put:control/coefficients"): n_put,
                ("windid", "acl:observer:Put:telemetry/pol"): n_put,
                ("fastloop", "acl:observer:Query:control/gain"): n_query,
            }
            got = {k: now[k[0]]["refused"].get(k[1], 0) for k in want}
            return now if got == want else None

        last = wait_until(counted, timeout_s=30, what=lambda: f"the observer's refusals counted: "
                          f"{ {n: st['refused'] for n, st in _refused(op, system.loop).items()} }")
        # and nothing else: only the observer's messages, each counted exactly (the recorder's
        # telemetry/pol too if it records that stream), totals that add up
        for n, st in last.items():
            assert all(k.startswith("acl:observer:") for k in st["refused"]), (n, st["refused"])
            assert all(v == (n_query if ":Query:" in k else n_put) for k, v in st["refused"].items()), (n, st)
            assert st["refused_total"] == sum(st["refused"].values())

        # strangers at the hub (the service listening on the endpoint clients are given): no TLS at
        # all, another system's CA, this system's CA with a wrong password
        from services.config import load_config
        from services.security import write_credentials

        hub = load_config(str(system.config)).zenoh.hub
        assert hub in SERVICES

        other = write_credentials(tmp_path / "stranger")
        bad = json.loads(Path(system.observer).read_text())
        bad["password"] = "not-the-password"
        badf = tmp_path / "bad.json"
        badf.write_text(json.dumps(bad))
        os.chmod(badf, 0o600)
        plain = system.zcfg(None, auth="off").model_copy(update={"connect": [system.endpoint.replace("tls/", "tcp/")]})
        for zc in (plain, system.zcfg(str(other / "operator.json")), system.zcfg(str(badf))):
            with transport.open_session(zc, "pytest") as s:
                with pytest.raises(transport.TransportError):
                    transport.require_link(s, zc, 2.0)

        def strangers():
            got = _refused(op, system.loop)[hub]["refused"]
            # at least one per stranger (each redials while its session is open)
            return got if got.get("link:tls", 0) >= 2 and got.get("link:usrpwd", 0) >= 1 else None

        wait_until(strangers, timeout_s=30, what=lambda: f"the strangers' links counted at the hub, {hub}: "
                   f"{_refused(op, system.loop)[hub]['refused']}")


@pytest.mark.slow  # ~60-80 s inside the parallel run (a whole secured `pfc up`): run by .ci/run after the suite
def test_secured_pfc_up_refuses_strangers_limits_observers_and_drops_fakes(system, tmp_path):
    """One real `pfc up` (a system costs half a minute on a loaded 2-core machine), three properties:

    * every refusal is counted by the service whose Zenoh refused it, legitimate traffic by none;
    * a session without the system's credentials is refused, and the CLI says so;
    * an observer reads telemetry and status and cannot swap, set, loop, auto or record;
    * fake commands, slopes, coefficients, liveliness tokens and status replies from identities
      without the role reach nobody, not even sessions they are directly linked to.
    """
    _every_refusal_is_counted_where_it_happens(system, tmp_path)
    _a_session_without_the_systems_credentials_is_refused(system, tmp_path)
    _an_observer_reads_telemetry_and_status_but_cannot_command(system)
    _fake_commands_status_and_liveliness_from_a_non_role_identity_reach_nobody(system)


# --------------------------------------------------------------------------- TLS through a router
def test_tls_router_admits_the_systems_clients_and_refuses_one_without_the_ca(tmp_path, procs):
    import zenoh

    from services import security, transport, wire
    from services.config import ZenohConfig

    creds = tmp_path / "creds"
    r = subprocess.run([sys.executable, "-m", "services.cli", "credentials", str(creds), "--host", "127.0.0.1"],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    router = procs.start("router", "--listen", ep, "--credentials-dir", str(creds), name="router")
    wait_until(lambda: "router ready" in procs.log("router") or router.poll() is not None, timeout_s=30,
               what="router ready")
    assert router.poll() is None, procs.log("router")
    keys = wire.Keys("tlsrouter")

    def client(ident: str):
        zc = ZenohConfig(loop="tlsrouter", mode="client", hub_listen=[], connect=[ep],
                         credentials=str(creds / f"{ident}.json"))
        return transport.open_session(zc, "pytest", timeout_s=20)

    with client("telemetry") as pub, client("observer") as obs, client("bench") as bench:
        # the observer reads telemetry through the router; the bench hears no fake command from it
        sub = transport.ring_subscriber(obs, keys.telemetry("residual"), capacity=64)
        cmds = transport.ring_subscriber(bench, keys.commands, capacity=64)
        time.sleep(1.0)
        for i in range(20):
            pub.put(keys.telemetry("residual"), b"genuine %d" % i)
            obs.put(keys.commands, MARK)
            time.sleep(0.02)
        wait_until(lambda: sub.try_recv(), timeout_s=10, what="telemetry through the TLS router")
        time.sleep(0.5)
        assert cmds.try_recv() is None

    # a client without the system's CA (and certificate) cannot link: client mode fails to open
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    op = security.load_identity(creds / "operator.json")
    conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": op.user, "password": op.password}))
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf).close()
    # nor one with the CA but no client certificate (mutual TLS)
    import base64

    conf.insert_json5("transport/link/tls/root_ca_certificate_base64",
                      json.dumps(base64.b64encode(op.ca_pem.encode()).decode()))
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf).close()


def test_pfc_router_listens_on_loopback_and_asks_for_credentials():
    from services.router import DEFAULT_LISTEN, DEFAULT_LISTEN_OPEN

    assert DEFAULT_LISTEN == "tls/127.0.0.1:7447" and DEFAULT_LISTEN_OPEN == "tcp/127.0.0.1:7447"
    r = subprocess.run([sys.executable, "-m", "services.cli", "router", "--duration", "1"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--credentials-dir" in r.stderr, r.stdout + r.stderr
