"""Recorder measurements at a real frame rate: completeness, memory, and file size per option.

``python benchmarks/recording.py run --seconds 60 --out DIR`` starts the fast loop, the recorder
(``--output``, every stream incl. ``wfs_slopes`` and ``dm_commands``) and a free-running bench
at ``--rate`` Hz on configs/paper.toml, samples the recorder's RSS once a second, and prints the
rows, gaps and rejects per stream (from the file and from the recorder's status) and RSS start/end.

``python benchmarks/recording.py feed --seconds 90`` runs the recorder alone against a 1 kHz
publisher in this process that never drops (``CongestionControl.BLOCK``): every gap is then the
recorder's, and a recorder that cannot keep up shows as a publisher slower than ``--rate``.

``python benchmarks/recording.py sizes FILE`` re-encodes every stream of a recording with each
precision/compression option and prints MB per second of telemetry per stream and in total.

Results go into docs/RECORDING.md; nothing here is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _procinfo import cpu_s as _cpu_s, free_port as _free_port, rss_mb as _rss_mb, start_cli  # noqa: E402

STREAMS = ["residual", "pol", "timing", "wfs_slopes", "dm_commands"]
OPTIONS = [("double", "none"), ("single", "none"), ("single", "lzf"), ("single", "gzip"), ("double", "gzip")]


def run(rate: float, seconds: float, out: Path, precision: str, compression: str, streams: list[str]) -> dict:
    from services import transport, wire
    from services.config import dump_config_toml, load_config
    from services.recording import open_recording

    out.mkdir(parents=True, exist_ok=True)
    d = tomllib.loads((REPO / "configs" / "paper.toml").read_text())
    d.setdefault("system", {})["frame_rate_hz"] = float(rate)
    d.setdefault("bench", {})["clock"] = "free"
    port = _free_port()
    d["zenoh"] = {"loop": f"recbench{os.getpid()}", "mode": "peer", "hub": "fastloop",
                  "hub_listen": [f"tcp/127.0.0.1:{port}"], "connect": [f"tcp/127.0.0.1:{port}"],
                  # the recorder's write path is measured here; loop_latency.py measures with auth on
                  "multicast_scouting": False, "auth": "off"}
    d["recorder"] = {"streams": streams, "precision": precision, "compression": compression}
    cfg_path = out / "recording_bench.toml"
    cfg_path.write_text(dump_config_toml(d))
    cfg = load_config(cfg_path)
    keys = wire.Keys(cfg.zenoh.loop)
    h5 = out / f"rec_{precision}_{compression}.h5"
    procs = []

    def start(*args, name):
        return start_cli(procs, out / f"{name}.log", *args, name=name)

    start("serve", "fastloop", "--config", str(cfg_path), name="fastloop")
    rec = start("serve", "recorder", "--config", str(cfg_path), "--output", str(h5), name="recorder")
    session = None
    rss: list[tuple[float, float]] = []
    try:
        session = transport.open_session(cfg.zenoh, "recbench", hub=False)
        if not transport.wait_for_alive(session, keys, ["fastloop", "recorder"], timeout_s=60):
            raise RuntimeError(f"services did not come up; logs in {out}")
        frames = int(rate * seconds)
        bench = start("serve", "bench", "--config", str(cfg_path), "--frames", str(frames), "--wait-for",
                      "fastloop,recorder", name="bench")
        t0 = time.monotonic()
        while bench.poll() is None and time.monotonic() - t0 < seconds + 120:
            r = _rss_mb(rec.pid)
            if r is not None:
                rss.append((time.monotonic() - t0, r))
            time.sleep(1.0)
        # let the recorder drain its FIFOs: wait until its stream counters stop moving
        prev = None
        for _ in range(120):
            st = transport.get_status(session, keys, "recorder", 3.0).get("recorder", {})
            cur = {k: v.get("received") for k, v in st.get("streams", {}).items()}
            if cur == prev:
                break
            prev = cur
            time.sleep(1.0)
        all_status = transport.get_status(session, keys, "*", 3.0)
        status = all_status.get("recorder", {})
        loop = {k: all_status.get("fastloop", {}).get(k) for k in
                ("frames", "frames_lost", "frames_skipped", "telemetry_dropped")}
        cpu_s = _cpu_s(rec.pid)
    finally:
        if session is not None:
            session.close()
        for _, p in reversed(procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
    r = open_recording(h5)
    per = {}
    for name in r.streams:
        fr = r.frames[name]
        per[name] = {"rows": int(fr.size), "first": int(fr[0]) if fr.size else None,
                     "last": int(fr[-1]) if fr.size else None,
                     "missing_in_span": int(fr[-1] - fr[0] + 1 - fr.size) if fr.size else None,
                     "gaps_in_file": int(r.gaps[name].shape[0]),
                     "frames_in_gaps": int(r.gaps[name][:, 1].sum()) if r.gaps[name].size else 0}
    keep = ("recording_frames_dropped", "recording_gaps", "recording_frames_rejected", "recording_failures",
            "recording_last_error", "streams", "last_recording")
    return {"file": str(h5), "fastloop": loop, "recorder_cpu_s": cpu_s, "bench_log_tail": (out / "bench.log").read_text().splitlines()[-2:], "file_mb": round(h5.stat().st_size / 1e6, 1), "state": r.metadata.get("state"),
            "streams": per, "status": {k: status.get(k) for k in keep},
            "rss_mb_start": rss[min(2, len(rss) - 1)][1] if rss else None,
            "rss_mb_end": rss[-1][1] if rss else None, "rss_mb_max": max(v for _, v in rss) if rss else None,
            "rss_samples": [(round(t), round(v, 1)) for t, v in rss[:: max(1, len(rss) // 12)]]}


def feed(rate: float, seconds: float, out: Path, precision: str, compression: str) -> dict:
    """The recorder alone against a 1 kHz publisher that never drops (``CongestionControl.BLOCK``).

    Telemetry shaped like the fast loop's (residual and timing per frame, POL in blocks of 8) is
    published from this process; a recorder that cannot keep up slows the publisher (reported
    as its achieved rate) instead of losing frames, so every gap in the file is the recorder's.
    """
    import zenoh

    from services import transport, wire
    from services.config import dump_config_toml, load_config
    from services.recording import open_recording

    out.mkdir(parents=True, exist_ok=True)
    port = _free_port()
    n = 36
    d = {"system": {"grid_size": n, "pupil_diameter_subap": float(n), "frame_rate_hz": float(rate)},
         "zenoh": {"loop": f"recfeed{os.getpid()}", "mode": "peer", "hub": "feeder",
                   "hub_listen": [f"tcp/127.0.0.1:{port}"], "connect": [f"tcp/127.0.0.1:{port}"],
                   # a feeder stands in for the telemetry publisher: no identity of its own, so unsecured
                   "multicast_scouting": False, "auth": "off"},
         "recorder": {"precision": precision, "compression": compression}}
    cfg_path = out / "feed.toml"
    cfg_path.write_text(dump_config_toml(d))
    cfg = load_config(cfg_path)
    keys = wire.Keys(cfg.zenoh.loop)
    frames = int(rate * seconds)
    h5 = out / f"feed_{precision}_{compression}.h5"
    session = transport.open_session(cfg.zenoh, "feeder", hub=True)
    log = open(out / "recorder.log", "wb")
    rec = subprocess.Popen([sys.executable, "-m", "services.cli", "serve", "recorder", "--config", str(cfg_path),
                            "--output", str(h5), "--frames", str(frames)], stdout=log, stderr=subprocess.STDOUT,
                           cwd=REPO, start_new_session=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    log.close()
    samples = []
    try:
        if not transport.wait_for_alive(session, keys, ["recorder"], timeout_s=60):
            raise RuntimeError(f"recorder did not come up; log in {out}")
        pubs = {s: session.declare_publisher(keys.telemetry(s), congestion_control=zenoh.CongestionControl.BLOCK,
                                             reliability=zenoh.Reliability.RELIABLE) for s in ("residual", "pol", "timing")}
        rng = np.random.default_rng(0)
        base = (rng.standard_normal((64, n, n // 2 + 1)) + 1j * rng.standard_normal((64, n, n // 2 + 1))).astype(np.complex64)
        period = 1.0 / rate
        t0 = time.perf_counter()
        blk_f, blk_m = [], []
        next_sample = t0
        for f in range(frames):
            m = base[f % 64]
            pubs["residual"].put(wire.encode_telemetry("residual", f, controller="integrator", arrays={"modes": m},
                                                       rms_nm=1.0))
            pubs["timing"].put(wire.encode_telemetry("timing", f, controller="integrator", step_us=100.0,
                                                     recv_to_publish_us=200.0))
            blk_f.append(f)
            blk_m.append(m)
            if len(blk_f) == 8:
                pubs["pol"].put(wire.encode_telemetry_block("pol", np.array(blk_f), controller="integrator",
                                                            arrays={"modes": np.stack(blk_m)},
                                                            per_frame_fields={"rms_nm": np.ones(8)}))
                blk_f, blk_m = [], []
            now = time.perf_counter()
            if now >= next_sample:
                st = transport.get_status(session, keys, "recorder", 1.0).get("recorder", {}) if f else {}
                lag = {k: v.get("lag_s") for k, v in st.get("streams", {}).items()}
                samples.append((round(now - t0, 1), f, _rss_mb(rec.pid), lag))
                next_sample += 10.0
            sleep = t0 + (f + 1) * period - time.perf_counter()
            if sleep > 0:
                time.sleep(sleep)
        t_pub = time.perf_counter() - t0
        deadline = time.monotonic() + 120
        while rec.poll() is None and time.monotonic() < deadline:
            st = transport.get_status(session, keys, "recorder", 1.0).get("recorder", {})
            if st.get("last_recording", {}).get("state") in ("done", "failed"):
                break
            time.sleep(0.5)
        samples.append(("end", frames, _rss_mb(rec.pid), None))
        status = {k: st.get(k) for k in ("recording_frames_dropped", "recording_gaps", "recording_frames_rejected",
                                         "recording_failures")}
        cpu = _cpu_s(rec.pid)
    finally:
        if rec.poll() is None:
            rec.terminate()
            try:
                rec.wait(15)
            except subprocess.TimeoutExpired:
                rec.kill()
                rec.wait(5)
        session.close()
    r = open_recording(h5)
    return {"published_frames": frames, "publish_rate_hz": round(frames / t_pub, 1),
            "recorder_cpu_s": cpu, "state": r.metadata.get("state"),
            "rows": {k: int(v.size) for k, v in r.frames.items()},
            "gaps_in_file": {k: int(v.shape[0]) for k, v in r.gaps.items()},
            "status": status, "samples_t_frame_rss_mb_lag_s": samples}


def sizes(path: Path, chunk_frames: int = 256) -> dict:
    """MB/s per stream for each option, by re-encoding the recording's own data."""
    import h5py

    from services.recording import RecordingWriter, open_recording, single_precision

    rec = open_recording(path)
    rate = float(rec.config().system.frame_rate_hz)
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        for precision, compression in OPTIONS:
            decl = {}
            for name in rec.streams:
                dt = rec.data[name].dtype
                is_fields = name.endswith(".fields") or name in ("timing", "coefficient_version")
                if not is_fields and precision == "single":
                    dt = single_precision(dt)  # "double" keeps the wire's dtype, as the recorder does
                decl[name] = (rec.data[name].shape[1:], dt)
            f = Path(tmp) / f"{precision}_{compression}.h5"
            t0 = time.process_time()
            w = RecordingWriter(f, rec.config_toml, "sizes", decl, chunk_frames=chunk_frames,
                                compression=compression, swmr=True)
            for name in rec.streams:
                w.append_block(name, rec.frames[name], rec.data[name])
            w.close()
            write_s = time.process_time() - t0  # CPU, not wall: the machine is shared
            per = {}
            with h5py.File(f, "r") as h:
                for name in rec.streams:
                    g = h["telemetry"][name]
                    nbytes = g["data"].id.get_storage_size() + g["frame"].id.get_storage_size()
                    n = max(1, g["data"].shape[0])
                    per[name] = round(nbytes / n * rate / 1e6, 3)
            out[f"{precision}/{compression}"] = {"mb_per_s": per, "total_mb_per_s": round(sum(per.values()), 2),
                                                 "write_cpu_s_per_s": round(write_s / (
                                                     rec.frames[rec.streams[0]].size / rate), 3)}
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--rate", type=float, default=1000.0)
    r.add_argument("--seconds", type=float, default=60.0)
    r.add_argument("--out", type=Path, default=Path("/tmp/pfc_recording_bench"))
    r.add_argument("--precision", default="single")
    r.add_argument("--compression", default="none")
    r.add_argument("--streams", nargs="+", default=STREAMS)
    fd = sub.add_parser("feed")
    fd.add_argument("--rate", type=float, default=1000.0)
    fd.add_argument("--seconds", type=float, default=90.0)
    fd.add_argument("--out", type=Path, default=Path("/tmp/pfc_recording_feed"))
    fd.add_argument("--precision", default="single")
    fd.add_argument("--compression", default="none")
    s = sub.add_parser("sizes")
    s.add_argument("file", type=Path)
    a = p.parse_args()
    if a.cmd == "run":
        res = run(a.rate, a.seconds, a.out, a.precision, a.compression, a.streams)
    elif a.cmd == "feed":
        res = feed(a.rate, a.seconds, a.out, a.precision, a.compression)
    else:
        res = sizes(a.file)
    print(json.dumps(res, indent=1, default=str).replace("\n   ", " "))
    return 0


if __name__ == "__main__":
    sys.exit(main())
