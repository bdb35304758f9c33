"""`pfc up` end to end: real processes, real Zenoh peer network on loopback."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
import time

import pytest

from conftest import REPO, dial_only_session, free_port, small_config, wait_until, write_config


def _children_of(pid: int) -> list[int]:
    """Live descendants of ``pid`` (from /proc), to prove nothing is left behind."""
    kids = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            kids.append(int(d))
    return kids


@pytest.mark.timeout(180)
def test_pfc_up_runs_the_story_prints_a_summary_exits_0_and_leaves_nothing(tmp_path):
    cfg = small_config(free_port(), loop=f"up{time.monotonic_ns() % 10**8}",
                       windid={"frames": 512, "segment_length": 128, "interval_s": 0.5})
    path = write_config(tmp_path / "up.toml", cfg)
    out = tmp_path / "up.h5"
    p = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "up", "--config", str(path), "--duration", "20", "--record", str(out)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(p.stdout), daemon=True)
    reader.start()
    pids: set[int] = set()
    windid_nice: set[int] = set()
    reached: set[str] | None = None
    deadline = time.monotonic() + 150
    while p.poll() is None and time.monotonic() < deadline:
        clients = next((ln for ln in list(lines) if "clients: --connect" in ln), None)
        if reached is None and clients is not None:
            reached = _reached_by_dialling(clients)
        for q in _children_of(p.pid):
            pids.add(q)
            try:
                if "serve\0windid" in open(f"/proc/{q}/cmdline").read():
                    windid_nice.add(os.getpriority(os.PRIO_PROCESS, q))
            except OSError:
                pass
        time.sleep(0.5)
    if p.poll() is None:
        p.kill()
        pytest.fail("pfc up did not finish")
    reader.join(10)
    text = "".join(lines)
    assert p.returncode == 0, text
    # a client dialling what the clients line names reaches every service, with no link left to
    # gossip (which tries once and, on a loaded machine, has left the bench unreachable for a run)
    assert reached == {"bench", "fastloop", "windid", "recorder"}, (reached, text)
    assert len(pids) >= 4, f"expected bench, fast loop, wind ID and recorder processes, saw {pids}"
    # every child (and the wind ID's worker) is gone
    left = [q for q in pids if os.path.exists(f"/proc/{q}") and open(f"/proc/{q}/stat").read().split()[2] != "Z"]
    assert not left, f"processes left behind: {left}\n{text}"
    # the summary
    assert "RMS residual" in text and "before swap" in text
    assert "identified wind: v = (+0.2" in text, text
    # the wind ID swaps PFC in, and again at each later identification it publishes: how many
    # fit in the run depends on the machine's speed, that at least one did and PFC runs does not
    m = re.search(r"swaps applied: (\d+) \(first at frame \d+\); now pfc v\d+", text)
    assert m and int(m.group(1)) >= 1, text
    assert "frames lost: 0" in text, text
    assert "CRASHED" not in text
    # the wind ID runs niced from its start: its start-up does not take the CPU frame 0 waits for
    assert windid_nice and min(windid_nice) >= 10, windid_nice
    # the recording closed cleanly at shutdown
    from services.recording import open_recording

    rec = open_recording(out)
    assert len(rec.frames["residual"]) > 500
    assert rec.coefficients, "the coefficient set that came into force is in the recording"
    # and the summary says what the file holds, read back from it after the recorder stopped
    m = re.search(rf"recording: {re.escape(str(out.resolve()))} \(rows: (.*?)(; no frame missing)?\)\n", text)
    assert m, text
    assert f"residual {len(rec.frames['residual'])}" in m[1] and f"pol {len(rec.frames['pol'])}" in m[1], text
    holes = any(g[:, 1].sum() for name, g in rec.gaps.items() if "." not in name and name != "coefficient_version")
    assert (m[2] is None) == holes == ("RECORDING GAPS" in text), text


def _reached_by_dialling(clients_line: str) -> set[str]:
    """The services a gossip-free session sees alive when it dials only the clients line's endpoints."""
    from services import transport, wire
    from services.config import ZenohConfig

    m = re.search(r"clients: ((?:--connect \S+ )+)--loop (\S+)", clients_line)
    assert m, clients_line
    zcfg = ZenohConfig(auth="off", loop=m[2], connect=re.findall(r"--connect (\S+)", m[1]))
    wanted = {"bench", "fastloop", "windid", "recorder"}
    with dial_only_session(zcfg) as session:
        transport.wait_for_alive(session, wire.Keys(zcfg.loop), wanted, 15)
        return transport.alive_services(session, wire.Keys(zcfg.loop), 1.0)


def test_pfc_up_reports_a_bad_config_without_starting_anything(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[system]\ngrid_size = 15\n")
    r = subprocess.run([sys.executable, "-m", "services.cli", "up", "--config", str(bad), "--duration", "1"],
                       cwd=REPO, capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert "grid_size" in r.stderr


@pytest.mark.parametrize("where", ["missing/run.h5", "."])
def test_pfc_up_refuses_a_recording_path_it_cannot_write_before_starting_anything(tmp_path, where):
    path = write_config(tmp_path / "up.toml", small_config(free_port()))
    r = subprocess.run([sys.executable, "-m", "services.cli", "up", "--config", str(path), "--duration", "1",
                        "--record", str(tmp_path / where)], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stdout + r.stderr
    assert ("does not exist" if "missing" in where else "is a directory") in r.stderr
    assert "bench[" not in r.stdout  # nothing was launched


@pytest.mark.timeout(120)
def test_a_recording_that_cannot_start_is_called_out_in_the_summary(tmp_path):
    # /proc takes no new files, even from root: the recorder's file cannot be created
    target = f"/proc/pfc-test-{os.getpid()}.h5"
    cfg = small_config(free_port(), loop=f"upf{time.monotonic_ns() % 10**8}")
    path = write_config(tmp_path / "up.toml", cfg)
    r = subprocess.run([sys.executable, "-m", "services.cli", "up", "--config", str(path), "--duration", "6",
                        "--record", target, "--quiet"], cwd=REPO, capture_output=True, text=True, timeout=110)
    text = r.stdout + r.stderr
    assert r.returncode == 0, text  # the loop itself ran: a failed recording is reported, not fatal
    line = next((ln for ln in text.splitlines() if "RECORDING FAILED" in ln), "")
    assert target in line and "cannot create" in line, text
    assert "(no file either)" in line, line  # the reason once, not again for the failed-recording file
    assert "  recording: " not in text


def _completeness(path, state="done", error="", rows=None, missing=None, gaps=None):
    from services.recording import RecordingCompleteness

    rows = rows if rows is not None else {"pol": 100, "pol.fields": 100, "residual": 10, "coefficient_version": 10}
    return RecordingCompleteness(path, state, error, rows, missing or {k: 0 for k in rows}, gaps or {k: 0 for k in rows})


def test_the_summary_says_what_the_recording_holds_and_calls_out_gaps_and_failures(tmp_path):
    from services.up import UpSummary

    def lines(**kw):
        return "\n".join(UpSummary(record_path=str(tmp_path / "r.h5"), **kw).lines())

    whole = lines(recordings=[_completeness(tmp_path / "r.h5")])
    assert f"recording: {tmp_path / 'r.h5'} (rows: pol 100, residual 10; no frame missing)" in whole
    assert "RECORDING" not in whole and "TELEMETRY DROPPED" not in whole

    holes = lines(frames_lost=3, telemetry_dropped=7, recordings=[_completeness(
        tmp_path / "r.h5", missing={"pol": 12, "pol.fields": 12, "residual": 0}, gaps={"pol": 4, "pol.fields": 4})])
    assert "RECORDING GAPS: frames missing from the file: pol 12 in 4 gaps (the frames the loop lost among them)" in holes
    assert "no frame missing" not in holes and "residual 0 in" not in holes
    assert "TELEMETRY DROPPED: 7 records" in holes
    assert "frames lost: 3\n" in holes  # no share without the bench's counts
    counted = lines(frames=970, frames_lost=30, bench_counts={"in_time": 950, "late": 20, "missing": 30})
    assert "frames lost: 30 (3.00 % of the 1000 the bench published) (bench: in_time 950" in counted

    failed = lines(recordings=[_completeness(tmp_path / "r.h5", state="failed", error="disk full", rows={})])
    assert f"RECORDING FAILED: {tmp_path / 'r.h5'}: disk full (rows: none)" in failed
    cut = lines(recordings=[_completeness(tmp_path / "r.h5", state="unclosed")])
    assert "RECORDING NOT CLOSED" in cut and "readable up to its last flush" in cut
    absent = lines(recorder_error="x.h5: open failed", recordings=["no readable recording: recording not found: x.h5"])
    assert "RECORDING FAILED: no readable recording: recording not found: x.h5; the recorder said: x.h5: open failed" in absent
    # a restarted recorder's second file gets a line of its own
    two = lines(recordings=[_completeness(tmp_path / "r.h5"), _completeness(tmp_path / "r.restart1.h5")])
    assert two.count("no frame missing") == 2 and "r.restart1.h5" in two


def test_each_restart_of_the_recorder_writes_a_file_named_after_the_first(tmp_path):
    from pathlib import Path

    from services.up import Child, _recording_files, first_recording_path, restart_recording_path

    first = Path("/data/run.h5")
    names = [restart_recording_path(first, k) for k in (1, 2, 3)]
    assert [p.name for p in names] == ["run.restart1.h5", "run.restart2.h5", "run.restart3.h5"]
    assert all(first_recording_path(p) == first for p in [first, *names])
    rec = Child("recorder", ["--output", str(first)], tmp_path / "r.log")
    rec.restarts = 2
    assert _recording_files([rec], str(first)) == [first, *names[:2]]


def test_bench_wait_for_names_an_unknown_service_and_starts_nothing(tmp_path):
    # unsecured, so that the only error is the one under test (with auth on, missing credentials come first)
    path = write_config(tmp_path / "open.toml", {"zenoh": {"auth": "off"}})
    r = subprocess.run(
        [sys.executable, "-m", "services.cli", "serve", "bench", "--config", str(path), "--wait-for", "fastloop,recordr"],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )
    assert r.returncode == 2
    assert "unknown service(s) recordr" in r.stderr and "recorder" in r.stderr


def test_own_network_gives_each_run_its_own_port_and_loop_and_honours_fixed_ones():
    import socket

    from services.config import PfcConfig, load_config_text
    from services.up import PortInUse, own_network

    cfg, ep = own_network(PfcConfig())
    assert cfg.zenoh.loop == f"up-{os.getpid()}"
    assert cfg.zenoh.hub_listen == [ep] and cfg.zenoh.connect == [ep] and ep != "tcp/127.0.0.1:7447"
    port = free_port()
    fixed = load_config_text(f'[zenoh]\nloop = "mine"\nhub_listen = ["tcp/127.0.0.1:{port}"]\n')
    cfg3, ep3 = own_network(fixed)
    assert (cfg3.zenoh.loop, ep3) == ("mine", f"tcp/127.0.0.1:{port}")
    assert own_network(PfcConfig(), loop="other", port=port)[0].zenoh.loop == "other"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        with pytest.raises(PortInUse, match=f"port {taken}"):
            own_network(PfcConfig(), port=taken)
    client = load_config_text('[zenoh]\nmode = "client"\nhub_listen = []\nconnect = ["tcp/router:7447"]\n')
    cfg4, ep4 = own_network(client)
    assert ep4 == "tcp/router:7447" and cfg4.zenoh.connect == ["tcp/router:7447"]
    assert cfg4.zenoh.service_listen == {}


def test_each_pair_of_processes_is_linked_by_one_dial_never_by_gossip_alone():
    """pfc up gives the telemetry publisher and each service but the hub a port of its own; a listed
    process dials the ones listed before it, every other process (observer, dashboard, commands)
    dials them all, so each pair that needs a link has exactly one dialler."""
    import json

    from services import transport
    from services.config import PfcConfig
    from services.up import own_network

    cfg, hub = own_network(PfcConfig(zenoh={"auth": "off"}), services=("bench", "fastloop", "windid", "recorder"))
    own = cfg.zenoh.service_listen
    assert list(own) == [transport.TELEMETRY_SESSION, "bench", "windid", "recorder"]  # not the hub
    ports = [hub] + [e for eps in own.values() for e in eps]
    assert all(e.startswith("tcp/127.0.0.1:") for e in ports) and len(set(ports)) == len(ports)

    def endpoints(service):
        conf = transport.zenoh_config(cfg.zenoh, service)
        return json.loads(conf.get_json("listen/endpoints")), json.loads(conf.get_json("connect/endpoints"))

    (tel,), (bench,), (windid,), (recorder,) = own.values()
    assert endpoints("fastloop") == ([hub], [])  # the hub dials nobody: everyone dials it
    assert endpoints(transport.TELEMETRY_SESSION) == ([tel], [hub])
    assert endpoints("bench") == ([bench], [hub, tel])
    assert endpoints("windid") == ([windid], [hub, tel, bench])
    assert endpoints("recorder") == ([recorder], [hub, tel, bench, windid])
    for observer in ("up", "view", "cli"):
        listen, connect = endpoints(observer)
        assert connect == [hub, tel, bench, windid, recorder] and not set(listen) & set(ports), observer
    dialled = [(a, b) for a in own for b in own if a != b and own[b][0] in endpoints(a)[1]]
    assert len(dialled) == len(set(map(frozenset, dialled)))  # no pair dialled from both ends
    # nor opened a second time from what gossip names: the refused second link of a peer that also
    # dials is re-dialled by Zenoh every second for the whole run (a TLS handshake on the frame path)
    for process in ("fastloop", transport.TELEMETRY_SESSION, "bench", "windid", "recorder", "up", "view"):
        conf = transport.zenoh_config(cfg.zenoh, process)
        assert json.loads(conf.get_json("scouting/gossip/autoconnect")) == {"router": [], "peer": [], "client": []}
    # a run without a recorder gives it no port (nobody dials an endpoint that never answers)
    assert "recorder" not in own_network(PfcConfig(zenoh={"auth": "off"}))[0].zenoh.service_listen
    # without the field (a hand-written peer network) nothing changes: the links are learnt by gossip
    plain = PfcConfig(zenoh={"auth": "off"}).zenoh
    assert json.loads(transport.zenoh_config(plain, "windid").get_json("connect/endpoints")) == plain.connect
    # (Zenoh's default autoconnect, which dials every peer gossip names)
    assert json.loads(transport.zenoh_config(plain, "windid").get_json("scouting/gossip/autoconnect")) is None


def test_the_hub_cannot_also_take_a_port_of_its_own():
    from services.config import ConfigError, load_config_text

    with pytest.raises(ConfigError, match="service_listen.*hub"):
        load_config_text('[zenoh]\nhub = "fastloop"\nservice_listen = { fastloop = ["tcp/127.0.0.1:9000"] }\n')


def test_status_of_a_process_this_run_did_not_launch_is_foreign(system_config, procs):
    from services import transport, wire
    from services.up import _Observer

    path, cfg = system_config
    p = procs.start("serve", "fastloop", "--config", str(path), name="fastloop")
    obs = _Observer(cfg, own_pids={"fastloop": p.pid + 1_000_000})
    try:
        assert transport.wait_for_alive(obs.session, wire.Keys(cfg.zenoh.loop), ["fastloop"], 30)
        # each status query waits 0.5 s (the status line's pace): on a loaded machine one can go unanswered
        wait_until(lambda: obs.status("fastloop") == {} and obs.foreign(), 30, what="the foreign status reply")
        assert obs.foreign() == [f"fastloop status from pid {p.pid}"]
        obs.own_pids["fastloop"] = p.pid
        wait_until(lambda: obs.status("fastloop").get("pid") == p.pid, 30, what="our own status reply")
    finally:
        obs.close()
