"""Real-time loop latency: free-running bench, fast loop, wind ID and recorder as processes.

For each frame rate the bench free-runs (it never waits) and timestamps, on
its own monotonic clock, the time from just before it puts the slopes of
frame n to the arrival of the commands computed from frame n; it publishes
those latencies on ``telemetry/bench``. This script collects them, asks the
bench for its in-time/late/missing counts, triggers a controller swap in the
middle of the run (``pfc swap pfc`` over Zenoh) and checks the frames around
it, and writes a JSON summary and a latency histogram PNG.

With ``--floor`` it also runs the bare end-to-end loop of
``benchmarks/e2e_floor.py`` at each rate, in the same invocation, and judges
the project against it (docs/BENCHMARKS.md, "Real-time loop"): in time within
0.5 points of the floor at 1 kHz (1 point at 2 kHz), p50 <= 1.3 x and p99 <=
2 x the floor's, no frame lost by the fast loop, none dropped by the recorder
on the streams it records, no frame late because of a swap (below). Each service's CPU
share and resident memory (start and end of the run) are reported too.

With ``--swaps K`` the operator swaps K times (a train over the run's last
70 %), and every install (the operator's and the wind ID's) is tested against
the run's own background: how many installs had a late frame at offsets 0-2
against how many 3-frame windows away from any install do
(``swap_statistics``, a binomial test, and ``swap_offsets.png``: late frames
by offset from the installs). That tells a swap's own cost from the machine's
stalls, which one swap window cannot.

Usage::

    python benchmarks/loop_latency.py                                  # smoke run: 1 and 2 kHz, 10 s each
    python benchmarks/loop_latency.py --rates 1000 2000 --duration 60 --floor --out results/latency
    python benchmarks/loop_latency.py --rates 1000 --duration 600 --floor   # soak: drift and memory
    python benchmarks/loop_latency.py --rates 1000 --duration 60 --floor --swaps 40   # is a swap hitless?
    python benchmarks/loop_latency.py --rates 1000 --duration 60 --swaps 40 --swap-to integrator pfc
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.config import dump_config_toml  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _procinfo import cpu_s as _cpu_s, free_port as _free_port, rss_growth, rss_mb as _rss_mb, start_cli  # noqa: E402


def _config(base: Path, rate: float, port: int, loop: str, telemetry: dict | None = None,
            overrides: list[str] = ()) -> str:
    d = tomllib.loads(base.read_text())
    d.setdefault("system", {})["frame_rate_hz"] = float(rate)
    d.setdefault("bench", {})["clock"] = "free"
    d.setdefault("windid", {})["interval_s"] = 5.0  # an identification every 5 s, as the conditions say
    # the loop measured is PFC's (the conditions swap PFC in); the judging wind ID of configs/paper.toml
    # would install the slope predictor, a heavier step: `--set windid.judge=true` measures that
    d["windid"]["judge"] = False
    # The fast loop is the hub (the default): it is up before the bench, so every
    # other process can connect and be waited for before frame 0.
    # and, as `pfc up` does, the telemetry publisher and each service listen on a port of their own
    # that the others dial
    d["zenoh"] = {"loop": loop, "mode": "peer", "hub": "fastloop", "hub_listen": [f"tcp/127.0.0.1:{port}"],
                  "connect": [f"tcp/127.0.0.1:{port}"], "multicast_scouting": False,
                  "service_listen": {name: [f"tcp/127.0.0.1:{_free_port()}"]
                                     for name in ("fastloop-telemetry", "bench", "windid", "recorder")}}
    if telemetry:
        d.setdefault("telemetry", {}).update(telemetry)
    for section, key, value in parse_overrides(overrides):  # applied last
        d.setdefault(section, {})[key] = value
    return dump_config_toml(d)


def parse_overrides(items: list[str]) -> list[tuple[str, str, object]]:
    """``section.key=value`` items, each value a TOML value (``fastloop.wait="nap"``, ``windid.judge=true``).

    Raises SystemExit naming the item and what was expected, so a typo stops the script before
    any run rather than after the first one.
    """
    out = []
    for item in items:
        dotted, _, value = item.partition("=")
        section, _, key = dotted.partition(".")
        if not (section and key and value):
            raise SystemExit(f"--set {item!r}: expected section.key=value")
        try:
            out.append((section, key, tomllib.loads(f"v = {value}")["v"]))
        except tomllib.TOMLDecodeError:
            raise SystemExit(f"--set {item!r}: {value!r} is not a TOML value; a string needs quotes, "
                             f"e.g. --set '{dotted}=\"{value}\"'") from None
    return out


def _http_up(port: int, timeout_s: float) -> bool:
    """Whether an HTTP server answers on 127.0.0.1:``port`` within ``timeout_s``."""
    import urllib.request

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2.0):
                return True
        except OSError:
            time.sleep(0.2)
    return False


def swap_frames(frames: int, swaps: int) -> list[int]:
    """The frames after which the operator's ``pfc swap pfc`` requests are sent: one at mid-run, or a
    train of ``swaps`` over the run's last 70 % (after the wind ID's first installs).

    A train's requests are spread evenly, each moved by a random +-40 % of the spacing (seeded):
    evenly spaced at a round period (1 s), they would stay in phase with anything else in the
    system that runs once a second, and its cost would look like theirs.
    """
    if swaps <= 0:
        return []
    if swaps == 1:
        return [frames // 2]
    even = np.linspace(0.3 * frames, 0.95 * frames, swaps)
    spacing = even[1] - even[0]
    jitter = np.random.default_rng(0).uniform(-0.4, 0.4, swaps) * spacing
    jitter[[0, -1]] = np.clip(jitter[[0, -1]], [0.0, -spacing], [spacing, 0.0])  # stay within the 70 %
    return [int(f) for f in even + jitter]


SWAP_OFFSETS = (0, 1, 2)  # a swap's own cost shows in the frames it is installed before, and the next two


def swap_statistics(late_mask: np.ndarray, installs: list[int], skip: int = 0, half_width: int = 50) -> dict:
    """Whether installs make frames late more often than the run's background does.

    ``late_mask[f]`` is True where frame ``f``'s commands did not come back within the period.
    An install *hits* if a frame at offsets :data:`SWAP_OFFSETS` from it is late. The
    background hit probability is the share of all start frames at least ``half_width`` from
    every install (and ``skip`` frames into the run) whose three frames hold a late one:
    counting windows, not late frames, keeps the machine's stalls (a few late frames in a row)
    from looking like independent events. ``p_value`` is the binomial chance of at least the
    observed hits if installs cost nothing; ``excess_hit_probability_upper_95`` bounds what an
    install could cost (Clopper-Pearson on the hits, less the background).

    A swap's cost need not fall on its install's frames (the request is handled, and the
    controller built, on the fast loop's control thread before it): ``window_late_frames`` are
    the late frames within ``half_width`` of the installs, ``window_late_frames_expected`` as
    many of the run's other windows of that width hold on average, and ``window_p_value`` the
    share of 20 000 random draws of as many such windows that hold at least as many.
    """
    from scipy import stats

    n = late_mask.size
    span = len(SWAP_OFFSETS)
    starts = np.arange(skip, max(skip, n - span + 1))
    near = np.zeros(n, dtype=bool)
    for f in installs:
        near[max(0, f - half_width): min(n, f + half_width + span)] = True
    hit_at = np.zeros(n, dtype=bool)
    if n >= span:
        hit_at[: n - span + 1] = np.lib.stride_tricks.sliding_window_view(late_mask, span).any(axis=1)
    background = starts[~near[starts]] if starts.size else starts
    q = float(hit_at[background].mean()) if background.size else float("nan")
    counted = [f for f in installs if 0 <= f <= n - span]
    hits = int(sum(hit_at[f] for f in counted))
    k = len(counted)
    frames_away = np.arange(skip, n)[~near[skip:]]
    out = {"installs": k, "hits_at_offsets_0_to_2": hits, "background_windows": int(background.size),
           "background_late_per_frame": round(float(late_mask[frames_away].mean()), 5) if frames_away.size else None,
           "background_hit_probability": round(q, 5), "expected_hits": round(k * q, 3) if k else 0.0,
           "p_value": None, "excess_hit_probability_upper_95": None,
           # late frames by offset from the installs, -half_width .. +half_width-1, summed over installs
           "late_by_offset": [int(sum(late_mask[f + o] for f in installs if 0 <= f + o < n))
                              for o in range(-half_width, half_width)]}
    # the whole window: late frames in the +-half_width frames of each install against as many of the
    # run's other windows of that size, drawn at random (the stalls' clustering is in the draws)
    width = 2 * half_width
    starts_w = np.arange(skip, n - width + 1, width)
    free = [w for w in starts_w if not near[w: w + width].any()]
    per_window = np.array([late_mask[w: w + width].sum() for w in free])
    in_windows = [int(late_mask[f - half_width: f + half_width].sum()) for f in installs
                  if half_width <= f <= n - half_width]
    out["window_late_frames"] = int(sum(in_windows))
    out["window_late_frames_expected"] = round(len(in_windows) * float(per_window.mean()), 2) if per_window.size else None
    out["window_p_value"] = None
    if in_windows and per_window.size:
        draws = np.random.default_rng(0).choice(per_window, size=(20000, len(in_windows))).sum(axis=1)
        out["window_p_value"] = round(float(np.mean(draws >= sum(in_windows))), 4)
    if k and np.isfinite(q):
        out["p_value"] = round(float(stats.binomtest(hits, k, q, alternative="greater").pvalue), 4) if 0 < q < 1 \
            else (1.0 if hits == 0 or q >= 1 else 0.0)
        upper = float(stats.binomtest(hits, k).proportion_ci(0.95, method="exact").high)
        out["excess_hit_probability_upper_95"] = round(max(0.0, upper - q), 4)
    return out


def measure(base: Path, rate: float, duration_s: float, workdir: Path, swap: bool = True,
            windid: bool = True, recorder: bool = True, telemetry: dict | None = None,
            overrides: list[str] = (), view: bool = False, swaps: int = 1,
            swap_to: tuple[str, ...] = ("pfc",), page: bool = True) -> dict:
    from services import transport, wire
    from services.config import load_config, load_config_text

    port = _free_port()
    workdir.mkdir(parents=True, exist_ok=True)
    cfg_path = workdir / f"latency_{int(rate)}.toml"
    text = _config(base, rate, port, f"lat{int(rate)}-{os.getpid()}", telemetry, overrides)
    if load_config_text(text).zenoh.auth == "on":
        # measured as `pfc up` runs: authenticated TLS links and the ACL (the default)
        from services.security import write_credentials

        creds = write_credentials(workdir / f"credentials_{int(rate)}", overwrite=True)
        text = text.replace("[zenoh]\n", f"[zenoh]\ncredentials_dir = {json.dumps(str(creds))}\n", 1)
    cfg_path.write_text(text)
    cfg = load_config(cfg_path)
    keys = wire.Keys(cfg.zenoh.loop)
    frames = int(rate * duration_s)
    procs = []

    def start(*args, name):
        return start_cli(procs, workdir / f"{name}_{int(rate)}.log", *args, name=name)

    start("serve", "fastloop", "--config", str(cfg_path), name="fastloop")
    others = ["fastloop"]
    if windid:
        start("serve", "windid", "--config", str(cfg_path), name="windid")
        others.append("windid")
    if recorder:
        # records the whole run (residual, pol, timing: the configuration's recorder.streams)
        start("serve", "recorder", "--config", str(cfg_path), "--output", str(workdir / f"rec_{int(rate)}.h5"),
              name="recorder")
        others.append("recorder")
    view_port = None
    if view:
        # the dashboard's server side, as `pfc up --view` runs it (no browser attached). It is a client
        # that never listens, so its liveliness reaches only the sessions it dials (the hub): it is
        # waited for on its HTTP port instead
        view_port = _free_port()
        start("view", "--config", str(cfg_path), "--port", str(view_port), "--no-browser", name="view")
    session = None
    fl_status: dict = {}
    cpu: dict = {}
    run_cores: dict = {}
    rss: dict[str, list[tuple[float, float]]] = {}
    try:
        session = transport.open_session(cfg.zenoh, "bench-client", hub=False)
        if not transport.wait_for_alive(session, keys, others, timeout_s=60):
            missing = sorted(set(others) - transport.alive_services(session, keys, 2.0))
            raise RuntimeError(f"services {missing} of {others} did not come up; logs in {workdir}")
        if view_port is not None:
            if not _http_up(view_port, 60.0):
                raise RuntimeError(f"the dashboard did not answer on port {view_port}; logs in {workdir}")
        if view_port is not None and page:
            # a page attached, as a browser tab on another host would be: the viewer computes its refreshes
            page_log = workdir / f"page_{int(rate)}.log"
            with open(page_log, "wb") as log:
                procs.append(("page", subprocess.Popen(
                    [sys.executable, str(Path(__file__).resolve().parent / "page_client.py"),
                     f"http://localhost:{view_port}/"], stdout=log, stderr=subprocess.STDOUT, cwd=REPO,
                    env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True)))
        st0 = transport.get_status(session, keys, "fastloop", 3.0).get("fastloop", {})
        pids = {name: p.pid for name, p in procs}
        if st0.get("telemetry_publisher_pid"):
            pids["telemetry"] = int(st0["telemetry_publisher_pid"])
        sub = transport.ring_subscriber(session, keys.telemetry("bench"), capacity=4096)
        cpu0 = {name: _cpu_s(pid) for name, pid in pids.items()}
        t_cpu0 = time.monotonic()
        bench = start("serve", "bench", "--config", str(cfg_path), "--frames", str(frames), name="bench")
        pids["bench"] = bench.pid
        lat: dict[int, float] = {}
        swap_replies = []
        early_installs: list[dict] | None = None
        newest = -1
        swap_requests: list[tuple[int, int]] = []
        t_first, f_first = None, 0
        swap_at = swap_frames(frames, swaps if swap else 0)
        t0 = time.monotonic()
        t_rss = 0.0
        bench_cpu = None
        bench_status = None
        while bench.poll() is None and time.monotonic() - t0 < duration_s + 60:
            bench_cpu = _cpu_s(bench.pid) or bench_cpu
            if time.monotonic() - t_rss >= 5.0:
                t_rss = time.monotonic()
                for name, pid in pids.items():
                    v = _rss_mb(pid)
                    if v is not None:
                        rss.setdefault(name, []).append((round(t_rss - t0, 1), v))
            s = sub.try_recv()
            if s is None:
                # the frame now, from the wall clock: the bench's batches of latencies are not a clock to
                # trigger on, since one that spans a stall (its missing frames are not in it) is longer,
                # and so more likely to be the one that crosses a given frame: requests sent on batches
                # would land just after stalls more often than chance
                frame_now = -1 if t_first is None else f_first + (time.monotonic() - t_first) * rate
                if early_installs is None and len(swap_at) > 1 and frame_now > 0.25 * frames:
                    # the status keeps the last 20 installs: the wind ID's, before the train, are kept here
                    early_installs = transport.get_status(session, keys, "fastloop", 3.0).get(
                        "fastloop", {}).get("swaps", [])
                if len(swap_replies) < len(swap_at) and frame_now > swap_at[len(swap_replies)]:
                    kind = swap_to[len(swap_replies) % len(swap_to)]
                    t_sent = time.monotonic()
                    swap_replies.append(transport.request(session, keys, wire.ControllerRequest(controller=kind), 5.0))
                    # the frame (by the wall clock) the request left at, and how long its reply took
                    swap_requests.append((int(frame_now), round(1e3 * (time.monotonic() - t_sent), 2)))
                if bench_status is None and newest > 0.9 * frames:
                    # the bench exits after its last frame: its own figures are asked for before
                    bench_status = transport.get_status(session, keys, "bench", 3.0).get("bench")
                time.sleep(0.005)
                continue
            m = wire.decode_telemetry(s.payload, "bench")
            for f, v in zip(m.arrays["frame"], m.arrays["latency_us"]):
                lat[int(f)] = float(v)
            if m.arrays["frame"].size:
                # a running maximum: max() over the dict, every 5 ms, would cost this process ~1 ms each late in a run
                newest = max(newest, int(m.arrays["frame"].max()))
            if t_first is None and lat:
                t_first, f_first = time.monotonic(), newest
        t_cpu1 = time.monotonic()
        cpu_end = {name: _cpu_s(pid) for name, pid in pids.items() if name != "bench"}
        fl_status = transport.get_status(session, keys, "*", 3.0)
        if bench_status:
            fl_status.setdefault("bench", bench_status)
        cpu = dict(cpu_end)
        cpu["bench"] = bench_cpu
        # cores used while the bench ran (start-up excluded; the bench's own includes its start-up)
        run_cores = {name: round((cpu_end[name] - cpu0[name]) / (t_cpu1 - t_cpu0), 3)
                     for name in cpu_end if cpu_end[name] is not None and cpu0.get(name) is not None}
        if bench_cpu is not None:
            run_cores["bench"] = round(bench_cpu / (t_cpu1 - t_cpu0), 3)
        # the bench exits after --frames; its final counts are in its log line "bench done: {...}"
        bench.wait(30)
        while (s := sub.try_recv()) is not None:
            m = wire.decode_telemetry(s.payload, "bench")
            for f, v in zip(m.arrays["frame"], m.arrays["latency_us"]):
                lat[int(f)] = float(v)
    finally:
        if session is not None:
            session.close()
        for name, p in reversed(procs):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for name, p in procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)
    counts = {}
    for line in (workdir / f"bench_{int(rate)}.log").read_text().splitlines():
        if "bench done:" in line:
            counts = eval(line.split("bench done:", 1)[1].strip(), {"__builtins__": {}})  # noqa: S307 - our own log
    arr = np.array([lat[f] for f in sorted(lat)])
    finite = arr[np.isfinite(arr)]
    period_us = 1e6 / rate
    in_time = counts.get("in_time", int(np.sum(finite < period_us)))
    published = counts.get("published", frames)
    res = {
        "rate_hz": rate,
        "duration_s": duration_s,
        "frames": published,
        "counts": counts,
        "in_time_fraction": in_time / max(1, published),
        "latency_us_p50": float(np.percentile(finite, 50)) if finite.size else None,
        "latency_us_p99": float(np.percentile(finite, 99)) if finite.size else None,
        "latency_us_p999": float(np.percentile(finite, 99.9)) if finite.size else None,
        "latency_samples": int(finite.size),
        "swap": None,
        # CPU seconds per process (with its threads and children) over the whole process life
        "cpu_s": cpu,
        # cores (CPU s per wall s) used by each service while the bench ran
        "cores_during_run": run_cores,
        # resident memory (MB) sampled every 5 s: [(seconds into the run, MB), ...] per process
        "rss_mb": rss,
        # growth after start-up: from the first sample at least a third into the run (or 60 s) to the last
        "rss_growth_mb": rss_growth(rss, min(60.0, duration_s / 3)),
        "services": {
            name: {k: st.get(k) for k in keys_ if k in st}
            for name, st in fl_status.items()
            for keys_ in [("frames", "frames_lost", "frames_unsent", "telemetry_dropped", "telemetry_backlog", "wait", "step_us_p50", "step_us_p99",
                           "recv_to_publish_us_p50", "recv_to_publish_us_p99", "decode_us_p50", "decode_us_p99",
                           "encode_us_p50", "put_us_p50", "put_us_p99", "slopes_transit_us_p50", "slopes_transit_us_p99",
                           "latency_us_p50", "commands_transit_us_p50", "commands_transit_us_p99", "identifications", "last_error",
                           "version", "controller", "state", "streams", "dropped", "rejected", "cpu")]
        },
    }
    in_time_frames = {f for f, v in lat.items() if v < period_us}
    # late frames per window of 100 over the whole run: how often a window with no swap has as many
    # as a swap's (the machine's stalls come in clusters of a few frames, 1-2 per second)
    late_mask = np.ones(published, dtype=bool)
    late_mask[[f for f in in_time_frames if 0 <= f < published]] = False
    per_window = late_mask[: published - published % 100].reshape(-1, 100).sum(axis=1)

    def around(frame: int, half_width: int = 50) -> dict:
        """Frames within +-half_width of a swap whose commands were not back within the period."""
        window = range(max(0, frame - half_width), min(published, frame + half_width))
        late = [f - frame for f in window if f not in in_time_frames]
        # offsets from the swap's first frame: a swap that costs frames shows them at 0..+2, while
        # the run's background rate of late frames scatters them over the window
        return {"frame": frame, "frames": len(window), "late_or_missing": len(late), "late_offsets": late,
                "late_at_offsets_0_to_2": sum(1 for o in late if 0 <= o <= 2),
                "background_late_per_window": round((1 - in_time / max(1, published)) * len(window), 2),
                # the share of the run's 100-frame windows with at least as many late frames
                "background_windows_as_late": (round(float(np.mean(per_window >= len(late))), 3)
                                               if per_window.size else None)}

    operator = [{"applied": r.applied, "reason": r.reason, "controller": swap_to[i % len(swap_to)],
                 "sent_at_frame": swap_requests[i][0], "reply_ms": swap_requests[i][1], **around(r.frame)}
                for i, r in enumerate(swap_replies)]
    # every frame's latency (us; NaN: never came back), for a look at any stretch of the run
    np.save(workdir / f"latency_by_frame_{int(rate)}.npy",
            np.array([lat.get(f, np.nan) for f in range(published)], dtype=np.float32))
    res["swap"] = operator[0] if operator else None
    res["operator_swaps"] = operator
    # every swap the fast loop installed (the operator's and the wind ID's hot swaps; the status keeps the last 20)
    installed = fl_status.get("fastloop", {}).get("swaps", [])
    installed = [w for w in early_installs or [] if w not in installed] + installed
    res["swaps_installed"] = [dict(around(int(w["frame"])), what=w.get("what"), controller=w.get("controller"),
                                   version=w.get("version")) for w in installed if int(w.get("frame", -1)) >= 0]
    install_frames = {r.frame for r in swap_replies if r.applied and r.frame >= 0}
    install_frames |= {w["frame"] for w in res["swaps_installed"]}
    res["swap_statistics"] = swap_statistics(late_mask, sorted(install_frames), skip=int(rate))
    rec = fl_status.get("recorder", {}).get("streams", {})
    recorded = set(cfg.recorder.streams)
    res["recorder_dropped"] = {k: v.get("dropped") for k, v in rec.items() if k in recorded}
    if view and page:
        lines = [ln for ln in (workdir / f"page_{int(rate)}.log").read_text().splitlines() if ln.startswith("page changes")]
        res["page_changes"] = lines[-1] if lines else "no page attached (see the page log)"
    res["_latencies"] = finite
    return res


# --------------------------------------------------------------------------- transport floor
def floor(rate: float, duration_s: float) -> dict:
    """The bare end-to-end loop (benchmarks/e2e_floor.py) at ``rate`` for ``duration_s``, with the
    machine's own stalls (benchmarks/cpu_stalls.py, one real-time probe per CPU) measured meanwhile."""
    import threading

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import cpu_stalls
    import e2e_floor

    probes: dict = {}
    t = threading.Thread(target=lambda: probes.update(r=cpu_stalls.measure(duration_s)), daemon=True)
    t.start()
    res = e2e_floor.measure(rate, duration_s)
    t.join(duration_s + 60)
    if "r" in probes:
        res["cpu_stalls"] = cpu_stalls.summary(probes["r"], [rate])
    return res


def rate_key(run: dict) -> str:
    return f"{run['rate_hz']:.0f}"


VERDICT_POINTS = {1000.0: 0.5, 2000.0: 1.0}  # allowed in-time shortfall against the floor, points


def _no_excess(st: dict) -> bool:
    return all((st.get(k) if st.get(k) is not None else 1.0) >= 0.01 for k in ("p_value", "window_p_value"))


def verdict(run: dict, fl: dict | None) -> dict:
    """Each criterion of docs/BENCHMARKS.md against the floor measured in the same invocation (``all``), and
    the frames the loop's core's own stalls would cost any loop (``frames_lost_by_machine_stalls_expected``)."""
    out: dict = {"frames_lost": run["services"].get("fastloop", {}).get("frames_lost") == 0,
                 "recorder_dropped": all(v == 0 for v in run.get("recorder_dropped", {}).values()),
                 # hitless: the installs make frames late no more often than the machine does without them, at
                 # their own frames (the install and the next two) and over their +-50-frame windows (1 % level)
                 "swaps_no_excess_late": _no_excess(run.get("swap_statistics") or {})}
    if fl:
        points = VERDICT_POINTS.get(run["rate_hz"], 1.0)
        out["in_time"] = 100 * run["in_time_fraction"] >= 100 * fl["in_time_fraction"] - points
        if run["latency_us_p50"] is not None:
            out["p50"] = run["latency_us_p50"] <= 1.3 * fl["latency_us_p50"]
            out["p99"] = run["latency_us_p99"] <= 2.0 * fl["latency_us_p99"]
    out["all"] = all(out.values())
    # not a criterion (the machine makes ~0.5-1 late frames per 100 with no swap): no late frame at all within
    # +-50 frames of any install
    out["swap_windows_without_a_late_frame"] = all(w["late_or_missing"] == 0 for w in run.get("swaps_installed", []))
    # not a criterion: whether the loop lost more frames than its core's stalls (measured beside the
    # floor, scaled to the run) leave waiting for any loop on this machine
    stalls = (fl or {}).get("cpu_stalls") or {}
    cpu = run["services"].get("fastloop", {}).get("cpu")
    if stalls and cpu is not None and str(cpu) in stalls:
        cost = stalls[str(cpu)]["frames_cost"][rate_key(run)] * run["duration_s"] / max(fl["duration_s"], 1e-9)
        out["frames_lost_by_machine_stalls_expected"] = round(cost)
    return out


def histogram(results: list[dict], path: Path, floors: list[dict] | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for r in results:
        lat = r["_latencies"]
        if lat.size:
            ax.hist(np.clip(lat, 0, 3000), bins=np.linspace(0, 3000, 151), histtype="step", log=True,
                    label=f"{r['rate_hz']:.0f} Hz: p50 {r['latency_us_p50']:.0f} us, p99 {r['latency_us_p99']:.0f} us")
    for f in floors or []:
        ax.hist(np.clip(f["_latencies"], 0, 3000), bins=np.linspace(0, 3000, 151), histtype="step", log=True, ls=":",
                label=f"bare floor {f['rate_hz']:.0f} Hz: p50 {f['latency_us_p50']:.0f} us, "
                      f"p99 {f['latency_us_p99']:.0f} us")
    for r in results:
        ax.axvline(1e6 / r["rate_hz"], color="grey", ls="--", lw=0.8)
    ax.set_xlabel("slopes put -> commands back at the bench (us, clipped at 3 ms; dashed: frame period)")
    ax.set_ylabel("frames")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def view_comparison(runs: list[dict]) -> dict:
    """Per rate, the differences (with the viewer minus without) of the pairs of one repeat, with
    the mean and its 95 % interval (Student's t): a cost shows as an interval above zero."""
    from scipy import stats

    out = {}
    for rate in sorted({r["rate_hz"] for r in runs}):
        pairs = []
        for rep in sorted({r.get("repeat", 0) for r in runs}):
            both = {r["view"]: r for r in runs if r["rate_hz"] == rate and r.get("repeat", 0) == rep}
            if set(both) == {False, True}:
                pairs.append((both[False], both[True]))
        if not pairs:
            continue
        diffs = {"in_time_points": [100 * (w["in_time_fraction"] - o["in_time_fraction"]) for o, w in pairs],
                 "p50_us": [w["latency_us_p50"] - o["latency_us_p50"] for o, w in pairs],
                 "p99_us": [w["latency_us_p99"] - o["latency_us_p99"] for o, w in pairs]}
        summary = {}
        for k, v in diffs.items():
            v = np.asarray(v, dtype=float)
            half = float(stats.t.ppf(0.975, v.size - 1) * v.std(ddof=1) / np.sqrt(v.size)) if v.size > 1 else float("nan")
            summary[k] = {"values": [round(float(x), 2) for x in v], "mean": round(float(v.mean()), 2),
                          "ci95": [round(float(v.mean()) - half, 2), round(float(v.mean()) + half, 2)]}
        out[f"{rate:.0f}"] = {"pairs": len(pairs), "differences": summary}
    return out


def swap_offsets_plot(results: list[dict], path: Path) -> None:
    """Late frames by offset from the installs, summed over a run's installs, against the background."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [r for r in results if (r.get("swap_statistics") or {}).get("installs")]
    if not runs:
        return
    fig, axes = plt.subplots(len(runs), 1, figsize=(7, 2.6 * len(runs)), squeeze=False)
    for ax, r in zip(axes[:, 0], runs):
        st = r["swap_statistics"]
        late = np.asarray(st["late_by_offset"])
        offsets = np.arange(late.size) - late.size // 2
        ax.bar(offsets, late, width=1.0, color=["C3" if o in SWAP_OFFSETS else "C0" for o in offsets])
        if st["background_late_per_frame"] is not None:
            ax.axhline(st["background_late_per_frame"] * st["installs"], color="k", ls="--", lw=0.8,
                       label="background: late frames per offset expected")
        ax.set_title(f"{r['rate_hz']:.0f} Hz, {st['installs']} installs: late at offsets 0-2 in "
                     f"{st['hits_at_offsets_0_to_2']} (expected {st['expected_hits']}, p = {st['p_value']})",
                     fontsize=9)
        ax.set_ylabel("late frames")
        ax.legend(fontsize=8)
    axes[-1, 0].set_xlabel("frame offset from the install (red: the install's frame and the next two)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(REPO / "configs" / "paper.toml"))
    ap.add_argument("--rates", type=float, nargs="+", default=[1000.0, 2000.0])
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per rate (the acceptance run: 60)")
    ap.add_argument("--out", default=None, help="directory for latency.json and latency_hist.png")
    ap.add_argument("--no-swap", action="store_true")
    ap.add_argument("--swaps", type=int, default=1,
                    help="operator swaps (pfc swap pfc) per run: 1 at mid-run (default), or a train spread over "
                         "the run's last 70 %% whose late frames are compared with the run's background")
    ap.add_argument("--swap-to", nargs="+", default=["pfc"], metavar="KIND",
                    help="the controllers the operator swaps to, in turn (default: pfc; e.g. --swap-to integrator "
                         "pfc alternates kinds, so the fused PFC frame is switched off and on)")
    ap.add_argument("--no-windid", action="store_true", help="diagnosis only: without the wind ID")
    ap.add_argument("--no-recorder", action="store_true", help="diagnosis only: without the recorder")
    ap.add_argument("--decimation", type=int, default=10,
                    help="telemetry.decimation of residual/commands/timing/state (default 10; POL stays at every "
                         "frame, the wind ID needs it)")
    ap.add_argument("--pol-decimation", type=int, default=None, help="diagnosis only: override telemetry.pol_decimation")
    ap.add_argument("--floor", action="store_true",
                    help="after each rate, run the bare end-to-end loop (benchmarks/e2e_floor.py) at that rate for "
                         "the same duration (at most 60 s) and judge the project against it")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="diagnosis: override a configuration value for every service, value in TOML syntax, "
                         "e.g. --set 'fastloop.wait=\"nap\"' or --set 'scheduling.slow_services=\"nice\"' (repeatable)")
    ap.add_argument("--view", action="store_true",
                    help="also run the dashboard (pfc view, no browser) beside the loop; --view-compare runs "
                         "each rate with and without it")
    ap.add_argument("--view-compare", action="store_true",
                    help="each rate twice: without and with pfc view (a page attached by benchmarks/page_client.py); "
                         "with --repeats, the pairs' differences and their 95 %% interval are printed")
    ap.add_argument("--no-page", action="store_true",
                    help="with --view/--view-compare: the viewer's server alone, no page attached (Bokeh then "
                         "computes no refresh)")
    ap.add_argument("--repeats", type=int, default=1, help="run the whole plan this many times (pairs alternate order)")
    a = ap.parse_args(argv)
    parse_overrides(a.set)  # a bad item stops here, before any run
    tel = {k: v for k, v in (("decimation", a.decimation), ("pol_decimation", a.pol_decimation)) if v} or None
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="pfc-latency-"))
    out.mkdir(parents=True, exist_ok=True)
    results, floors = [], []
    plan = []
    for rep in range(a.repeats):
        for rate in a.rates:
            # compared pairs alternate their order (without-with, then with-without), so a drift of the
            # machine over the invocation does not land on one side
            views = ((False, True) if rep % 2 == 0 else (True, False)) if a.view_compare else (a.view,)
            plan += [(rep, rate, view) for view in views]
    for rep, rate, view in plan:
        workdir = out / (f"repeat{rep}" if a.repeats > 1 else ".") / ("view" if view else ".")
        r = measure(Path(a.config), rate, a.duration, workdir, swap=not a.no_swap, windid=not a.no_windid,
                    recorder=not a.no_recorder, telemetry=tel, overrides=a.set, view=view, swaps=a.swaps,
                    swap_to=tuple(a.swap_to), page=not a.no_page)
        r["view"], r["repeat"] = view, rep
        results.append(r)
        if a.floor:
            floors.append(floor(rate, min(a.duration, 60.0)))
    histogram(results, out / "latency_hist.png", floors)
    swap_offsets_plot(results, out / "swap_offsets.png")
    clean = [{k: v for k, v in r.items() if not k.startswith("_")} for r in results]
    floors = [{k: v for k, v in f.items() if not k.startswith("_")} for f in floors]
    for r, f in zip(clean, floors or [None] * len(clean)):
        r["floor"] = f
        r["verdict"] = verdict(r, f)
    compared = view_comparison(clean) if a.view_compare else None
    (out / "latency.json").write_text(json.dumps({"runs": clean, "floor": floors, "view_compare": compared}, indent=1))
    for r in clean:
        f = r["floor"]
        print(f"{r['rate_hz']:.0f} Hz{' with pfc view' if r.get('view') else ''}, {r['frames']} frames: in time {100 * r['in_time_fraction']:.2f} %, "
              f"p50 {r['latency_us_p50']:.0f} us, p99 {r['latency_us_p99']:.0f} us, p99.9 {r['latency_us_p999']:.0f} us; "
              f"counts {r['counts']}")
        if f:
            print(f"    bare floor, same invocation: in time {100 * f['in_time_fraction']:.2f} %, "
                  f"p50 {f['latency_us_p50']:.0f} us, p99 {f['latency_us_p99']:.0f} us")
            for cpu, st in (f.get("cpu_stalls") or {}).items():
                print(f"    CPU {cpu} meanwhile (a real-time probe): {st['stalls_per_s']} stalls/s over 1 ms, longest "
                      f"{st['longest_us'] / 1e3:.1f} ms, {st['stalled_ms']} ms in all: frames a loop at this rate "
                      f"would find waiting {st['frames_cost'][f'{rate_key(r)}']} (scaled to the run: "
                      f"{round(st['frames_cost'][f'{rate_key(r)}'] * r['duration_s'] / f['duration_s'])})")
        print(f"    verdict: {r['verdict']}")
        print(f"    operator swap: {r['swap']}; swaps installed: {r['swaps_installed']}")
        st = r["swap_statistics"]
        print(f"    installs: {st['installs']}, late at offsets 0-2 in {st['hits_at_offsets_0_to_2']} of them against "
              f"{st['expected_hits']} expected from the background ({100 * st['background_hit_probability']:.2f} % of "
              f"{st['background_windows']} 3-frame windows), p = {st['p_value']}; an install's own chance of a late "
              f"frame < {st['excess_hit_probability_upper_95']} (95 %)")
        print(f"    recorder dropped: {r['recorder_dropped']}")
        print(f"    cores used during the run: {r['cores_during_run']}; RSS growth (MB): {r['rss_growth_mb']}")
        for name, st in r["services"].items():
            print(f"    {name}: {st}")
    for rate, c in (compared or {}).items():
        print(f"{rate} Hz, pfc view attached minus not, {c['pairs']} pairs (95 % interval of the mean difference):")
        for k, d in c["differences"].items():
            print(f"    {k}: {d['values']} -> mean {d['mean']} [{d['ci95'][0]}, {d['ci95'][1]}]")
    print(f"results in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
