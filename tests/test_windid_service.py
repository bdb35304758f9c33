"""The wind-ID service with the real bench and fast loop, as processes over real Zenoh.

A tiny lockstep system (N=16) with one strong frozen-flow layer starts on the
integrator; the wind ID must find the wind in the POL telemetry by itself,
publish a validated set, and the fast loop must swap it in — the RMS
residual falls. Killing the wind ID then must leave the fast loop running on
that last good set.
"""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

from conftest import free_port, small_config, wait_until, write_config

WIND = (0.25, 0.0)  # subap/frame toward +x


@pytest.fixture
def windy_system(tmp_path):
    from services.config import load_config

    cfg = small_config(
        free_port(), loop=f"wid{time.monotonic_ns() % 10**8}",
        windid={"frames": 512, "segment_length": 128, "interval_s": 0.5, "auto_swap": True},
    )
    cfg["bench"]["atmosphere"].update({"total_rms_nm": 150.0, "plate_length_subap": 96})
    cfg["bench"]["atmosphere"]["layers"] = {}  # replaced below (array of tables)
    path = write_config(tmp_path / "windy.toml", cfg)
    # one layer, written as an array of tables (the conftest writer only does plain tables)
    text = path.read_text().replace("\n[bench.atmosphere.layers]\n", "\n")
    text += f"\n[[bench.atmosphere.layers]]\nvelocity_subap_per_frame = [{WIND[0]}, {WIND[1]}]\npower_fraction = 1.0\n"
    path.write_text(text)
    return path, load_config(path)


@pytest.fixture
def wclient(windy_system):
    """A Zenoh peer session on the windy system's endpoints (closed at teardown)."""
    from services import transport

    session = transport.open_session(windy_system[1].zenoh, "pytest", hub=False)
    yield session
    session.close()


class _Watch:
    """Residual telemetry and acks seen by a client session (drained from rings, no callbacks)."""

    def __init__(self, session, keys):
        from services import transport

        self.res = transport.ring_subscriber(session, keys.telemetry("residual"), capacity=8192)
        self.wind = transport.ring_subscriber(session, keys.telemetry("windid"), capacity=16)
        self.rows: list[tuple[int, float, str, int]] = []
        self.wind_msgs: list = []  # wire.TelemetryMsg

    def drain(self):
        from services import wire

        while (s := self.res.try_recv()) is not None:
            m = wire.decode_telemetry(s.payload, "residual")
            self.rows.append((m.frame, float(m.fields["rms_nm"]), m.controller, m.version))
        while (s := self.wind.try_recv()) is not None:
            self.wind_msgs.append(wire.decode_telemetry(s.payload, "windid"))
        return self.rows


def test_wind_id_hot_swaps_pfc_in_by_itself_and_the_residual_falls(windy_system, procs, wclient):
    zclient = wclient
    from services import transport, wire

    path, cfg = windy_system
    keys = wire.Keys(cfg.zenoh.loop)
    watch = _Watch(zclient, keys)
    procs.start("serve", "bench", "--config", str(path), name="bench")
    procs.start("serve", "fastloop", "--config", str(path), name="fastloop")
    procs.start("serve", "windid", "--config", str(path), name="windid")
    assert transport.wait_for_alive(zclient, keys, ["bench", "fastloop", "windid"], timeout_s=30)

    def swapped():
        rows = watch.drain()
        return any(c == "pfc" and v >= 0 for _, _, c, v in rows)

    wait_until(swapped, timeout_s=60, what="the wind ID's coefficient set in force")
    rows = watch.drain()
    swap_frame = next(f for f, _, c, v in rows if c == "pfc" and v >= 0)
    version = next(v for f, _, c, v in rows if f == swap_frame)
    # let the predictor run for a while
    wait_until(lambda: watch.drain()[-1][0] > swap_frame + 900, timeout_s=60, what="frames after the swap")
    rows = np.array([(f, r) for f, r, _, _ in watch.drain()])
    frames, rms = rows[:, 0], rows[:, 1]
    before = rms[(frames >= 150) & (frames < swap_frame)]
    after = rms[frames >= swap_frame + 200]
    assert before.size > 100 and after.size > 300
    # medians: robust to the transient of a plate reset or wrap
    rms_before = float(np.median(before))
    rms_after = float(np.median(after))

    # the controller and version per frame are consistent: no frame without a controller, versions only increase
    kinds = [(c, v) for _, _, c, v in watch.rows]
    assert kinds[0][0] == "integrator"
    vs = [v for _, v in kinds]
    assert all(b >= a for a, b in zip(vs, vs[1:]))

    # the wind ID says what it found, and found the bench's wind
    wait_until(lambda: watch.drain() is not None and any(m.fields.get("layers") for m in watch.wind_msgs),
               timeout_s=10, what="telemetry/windid with layers")
    msg = next(m for m in watch.wind_msgs if m.fields.get("layers"))
    found = msg.fields
    v0 = found["layers"][0]
    assert abs(v0["vx"] - WIND[0]) < 0.03 and abs(v0["vy"] - WIND[1]) < 0.03, v0
    assert v0["metric"] >= cfg.windid.metric_threshold
    # the metric map travels with the result (checked by decode_telemetry) and peaks at the wind
    metric, mvx, mvy = (msg.arrays[k] for k in wire.WINDID_MAP_ARRAYS)
    assert metric.dtype == np.float32 and max(metric.shape) <= wire.WINDID_MAP_MAX_SIDE
    iy, ix = np.unravel_index(np.nanargmax(metric), metric.shape)
    step = float(mvx[1] - mvx[0])
    assert abs(mvx[ix] - v0["vx"]) <= step and abs(mvy[iy] - v0["vy"]) <= step
    assert isinstance(found["vibrations"], list) and len(found["alias_counts"]) == len(found["layers"])
    st = transport.get_status(zclient, keys, "windid")["windid"]
    # at least the set that went in force; on a slow host a later interval may have published again
    assert st["version_published"] >= version >= 0 and st["identifications"] >= 1, st

    # Killing the wind ID leaves the fast loop running on its last good coefficients.
    wid = next(p for n, p in procs.procs if n == "windid")
    wid.send_signal(signal.SIGKILL)
    wid.wait(10)
    wait_until(lambda: "windid" not in transport.alive_services(zclient, keys, 0.5), timeout_s=10,
               what="the wind ID's liveliness token to go")
    f0, _, _, last_version = watch.drain()[-1]  # the wind ID may have swapped again before it died
    assert last_version >= version
    wait_until(lambda: watch.drain()[-1][0] > f0 + 300, timeout_s=30, what="frames after killing the wind ID")
    tail = [r for r in watch.rows if r[0] > f0]
    assert tail and all(c == "pfc" and v == last_version for _, _, c, v in tail)
    fl = transport.get_status(zclient, keys, "fastloop")["fastloop"]
    assert fl["controller"] == "pfc" and fl["version"] == last_version and fl["state"] == "running"

    # A strong single wind with a two-frame delay: prediction must remove delay error.
    assert rms_after < 0.9 * rms_before, f"RMS did not fall after the hot swap: {rms_before:.1f} -> {rms_after:.1f} nm"


def test_metric_map_for_the_wire_is_small_and_keeps_the_peak():
    from services import wire
    from services.windid_service import downsample_metric_map

    v = np.linspace(-2.0, 2.0, 101)  # a finer search than the wire carries
    m = np.full((101, 101), 0.2)
    m[:3, :] = np.nan  # too few possible modes there
    m[60, 81] = 0.97  # the layer at (vx, vy) = (v[81], v[60])
    small, vx, vy = downsample_metric_map(m, v, v)
    assert small.dtype == np.float32 and max(small.shape) <= wire.WINDID_MAP_MAX_SIDE
    assert small.shape == (vy.size, vx.size) == (51, 51)
    iy, ix = np.unravel_index(np.nanargmax(small), small.shape)
    assert small[iy, ix] == pytest.approx(0.97)  # block maximum: the peak survives
    assert abs(vx[ix] - v[81]) <= 0.04 and abs(vy[iy] - v[60]) <= 0.04 and np.all(np.diff(vx) > 0)
    assert np.isnan(small[0]).all() and not np.isnan(small[2]).any()  # all-NaN blocks stay NaN
    assert vx[-1] == pytest.approx(2.0)  # the last, short block's centre is its own velocity
    same, vx1, _ = downsample_metric_map(m[:51, :51], v[:51], v[:51])  # already small: unchanged
    assert np.array_equal(same, m[:51, :51].astype(np.float32), equal_nan=True) and np.array_equal(vx1, v[:51])
    # what the service sends decodes on the receiving side
    msg = wire.decode_telemetry(wire.encode_telemetry("windid", 1, layers=[], arrays=dict(
        zip(wire.WINDID_MAP_ARRAYS, (small, vx, vy)))), "windid")
    assert msg.arrays["metric_map"].shape == (51, 51)


def test_a_set_the_watchdog_reverted_is_not_proposed_again_until_the_wind_changes(windy_system, wclient, monkeypatch):
    """telemetry/watchdog naming one of the wind ID's versions: that wind's set is held back (and shown
    in status) until the wind changes; a revert of somebody else's set changes nothing."""
    from services import assembly, transport, wire
    from services.windid_service import WindIdService

    _, cfg = windy_system
    keys = wire.Keys(cfg.zenoh.loop)
    svc = WindIdService(cfg)
    svc.pub_coefficients = transport.declare_publisher(wclient, keys.coefficients, "control")
    published = transport.ring_subscriber(wclient, keys.coefficients, 8)
    cs = assembly.known_wind_coefficients(cfg)

    def result(vx):
        return {"layers": [{"vx": vx, "vy": 0.0, "metric": 0.9}], "last_frame": 100, "message": f"wind {vx}"}

    def revert(version, frame):
        svc.note_revert(wire.decode_telemetry(wire.encode_telemetry(
            "watchdog", frame, controller="integrator", version=-1,
            reverted_from_controller="pfc", reverted_from_version=version), "watchdog"))

    calls = []
    original = type(cs).validate
    with monkeypatch.context() as m:
        m.setattr(type(cs), "validate", lambda self, *a, **k: (calls.append(self), original(self, *a, **k))[1])
        ok, v, _ = svc._maybe_publish(cs, result(0.25), 0)
        assert calls == []  # designed (validated) in the worker: stamped and published, not validated again
        assert ok and wire.decode_coefficients(wait_until(published.try_recv, 10).payload).version == v
        assert len(calls) == 1  # the receiving side's decode
    revert(v + 1000, 150)  # not ours: ignored
    assert svc.reverted == []
    revert(v, 200)
    assert svc.reverted[-1]["version"] == v and svc.reverted[-1]["back_to"] == {"controller": "integrator", "version": -1}
    ok, _, why = svc._maybe_publish(cs, result(0.25 + 0.001), 0)  # the same wind, within the tolerance
    assert not ok and f"watchdog reverted version {v}" in why
    assert published.try_recv() is None
    ok, v2, _ = svc._maybe_publish(cs, result(0.5), 0)  # the wind changed: a new proposal
    assert ok and v2 > v
    assert svc.status()["reverted"][-1]["version"] == v


def test_pol_buffer_keeps_long_gaps_as_missing_frames_and_restarts_only_beyond_its_window():
    from services.windid_service import MAX_BRIDGED_GAP, PolBuffer

    buf = PolBuffer(64, (4, 3))
    frame_value = lambda f: np.full((4, 3), f, dtype=np.complex64)  # noqa: E731 - a frame is its number
    for f in range(10):
        assert buf.push(f, frame_value(f)) is None
    buf.push(10 + MAX_BRIDGED_GAP, frame_value(10 + MAX_BRIDGED_GAP))  # a short gap: bridged
    assert buf.bridged == MAX_BRIDGED_GAP and buf.missing == 0
    last = 10 + MAX_BRIDGED_GAP
    buf.push(last + 21, frame_value(last + 21))  # 20 frames never arrived
    assert (buf.count, buf.missing, buf.missing_total, buf.restarts) == (last + 22, 20, 20, 0)
    snap, valid = buf.snapshot(), buf.valid
    assert snap.shape == (last + 22, 4, 3) and valid.shape == (last + 22,)
    np.testing.assert_array_equal(valid, np.r_[np.ones(last + 1, bool), np.zeros(20, bool), True])
    np.testing.assert_array_equal(snap[valid][:, 0, 0].real, np.r_[np.arange(10), [9] * MAX_BRIDGED_GAP,
                                                                   last, last + 21])
    assert not snap[~valid].any()
    # the window moves on: once the hole has left it, every frame is valid again
    for f in range(last + 22, last + 22 + 64):
        buf.push(f, frame_value(f))
    assert buf.full and buf.missing == 0 and buf.valid.all()
    np.testing.assert_array_equal(buf.snapshot()[:, 0, 0].real, np.arange(last + 22, last + 22 + 64))
    # a gap as long as the window: nothing of the old series is left to keep
    buf.push(last + 22 + 64 + 64, frame_value(0))
    assert (buf.count, buf.restarts, buf.missing) == (1, 1, 0)


def test_a_pol_block_is_taken_exactly_as_its_frames_one_by_one():
    """push_block (one copy per block) against push (frame by frame): same buffer, same refusals."""
    from services.frame_trust import FrameGate
    from services.windid_service import PolBuffer

    rng = np.random.default_rng(7)
    one, block = (PolBuffer(96, (3, 2), FrameGate(40, 3)) for _ in range(2))
    frame, epoch, blocks = 0, 5, []
    for _ in range(400):  # consecutive runs, short and long gaps, jumps beyond the window, stale frames, restarts
        kind = rng.choice(["next", "next", "next", "gap", "jump", "stale", "epoch", "holes"])
        k = int(rng.integers(1, 40))
        if kind == "gap":
            frame += int(rng.integers(1, 30))
        elif kind == "jump":
            frame += int(rng.integers(41, 300))
        elif kind == "stale":
            frame = max(0, frame - int(rng.integers(1, 20)))
        elif kind == "epoch":
            epoch, frame = epoch + 1, int(rng.integers(0, 50))
        frames = frame + np.arange(k)
        if kind == "holes" and k > 2:  # increasing, not consecutive
            frames = frame + np.cumsum(rng.integers(1, 4, size=k))
        frame = int(frames[-1]) + 1
        modes = (rng.standard_normal((k, 3, 2)) + 1j * frames[:, None, None]).astype(np.complex64)
        blocks.append((frames, modes, epoch))
    for frames, modes, ep in blocks:
        expected = [r for f, m in zip(frames, modes) if (r := one.push(int(f), m, ep)) is not None]
        assert block.push_block(frames, modes, ep) == expected
        assert (block.head, block.count, block.last_frame, block.restarts, block.bridged, block.missing_total) == (
            one.head, one.count, one.last_frame, one.restarts, one.bridged, one.missing_total)
        np.testing.assert_array_equal(block.snapshot(), one.snapshot())
        np.testing.assert_array_equal(block.valid, one.valid)
    assert block.gate.epochs == one.gate.epochs > 1


def test_pol_buffer_asks_for_enough_whole_segments():
    from services.windid_service import PolBuffer

    zero = np.zeros((2, 2), np.complex64)
    one_burst = PolBuffer(1024, (2, 2))
    for f in range(1024):
        if not 200 <= f < 260:  # one burst of 60 frames lost: 3 of the 31 segments of 64 frames
            one_burst.push(f, zero)
    assert one_burst.missing == 60 and one_burst.usable(64)
    holes = PolBuffer(1024, (2, 2))
    for f in range(1024):
        if f % 40 >= 10:  # 10 frames lost in every 40: no 64 frames in a row arrived
            holes.push(f, zero)
    assert holes.count == 1014 and holes.missing == 250 and not holes.usable(64)
    assert holes.usable(8)  # segments short enough to fit between the holes


def _spawned_workers(pid: int) -> list[int]:
    """Children of ``pid`` that are multiprocessing 'spawn' workers (not the resource tracker)."""
    import os

    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            ppid = int(open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()[1])
            cmd = open(f"/proc/{d}/cmdline").read()
        except OSError:
            continue
        if ppid == pid and "spawn_main" in cmd:
            out.append(int(d))
    return out


def test_a_killed_identification_worker_is_replaced_and_the_wind_id_goes_on(windy_system, procs, wclient):
    import os

    from services import transport, wire

    path, cfg = windy_system
    keys = wire.Keys(cfg.zenoh.loop)
    procs.start("serve", "bench", "--config", str(path), name="bench")
    procs.start("serve", "fastloop", "--config", str(path), name="fastloop")
    wid = procs.start("serve", "windid", "--config", str(path), name="windid")
    assert transport.wait_for_alive(wclient, keys, ["bench", "fastloop", "windid"], timeout_s=30)

    def status():
        return transport.get_status(wclient, keys, "windid").get("windid", {})

    wait_until(lambda: status().get("identifications", 0) >= 1, timeout_s=60, what="a first identification")
    (worker,) = _spawned_workers(wid.pid)
    os.kill(worker, signal.SIGKILL)
    # A result the old worker sent just before its death may still be collected after the kill: only an
    # identification finished after a new worker exists shows that the wind ID went on with it.
    new_workers = wait_until(lambda: [w for w in _spawned_workers(wid.pid) if w != worker], timeout_s=90,
                             what="a new identification worker")
    done = status()["identifications"]
    wait_until(lambda: (st := status()).get("identifications", 0) > done and (st["last"] or {}).get("layers"),
               timeout_s=90, what="an identification by the new worker")
    assert wid.poll() is None, "the wind ID died with its worker"
    assert _spawned_workers(wid.pid) == new_workers, "the new worker was itself replaced"
    assert status()["state"] == "running"


def test_the_worker_warm_up_identifies_and_designs_for_its_synthetic_layer(tmp_path):
    """The warm-up job goes through the whole identification and PFC design (so it warms what the
    first real identification would pay for), on a layer it must find where it was put."""
    from services.config import load_config
    from services.windid_service import _WARM_VELOCITY_SUBAP_PER_FRAME, warm_worker

    cfg = load_config(write_config(tmp_path / "warm.toml", small_config(free_port())))
    out = warm_worker(cfg.model_dump_json())
    assert len(out["layers"]) == 1 and out["coefficients"] is not None, out["reason"]
    found = (out["layers"][0]["vx"], out["layers"][0]["vy"])
    np.testing.assert_allclose(found, _WARM_VELOCITY_SUBAP_PER_FRAME, atol=0.02)
    assert out["coefficients"].kind == "pfc" and out["warm_cpu_s"] > 0


def test_a_resumed_pol_buffer_starts_a_new_series_after_the_gap_without_refusals():
    from services.windid_service import PolBuffer

    buf = PolBuffer(64, (4, 3))
    value = lambda f: np.full((4, 3), f, dtype=np.complex64)  # noqa: E731 - a frame is its number
    frames = np.arange(0, 40)
    assert buf.push_block(frames, np.stack([value(f) for f in frames])) == []
    buf.resume()
    assert buf.count == 0
    later = np.arange(10_000, 10_032)  # far beyond the frame window: refused without the resume
    assert buf.push_block(later, np.stack([value(f) for f in later])) == []
    assert (buf.count, buf.missing, buf.restarts, buf.last_frame) == (32, 0, 0, 10_031)
    np.testing.assert_array_equal(buf.snapshot()[:, 0, 0].real, later)
    assert buf.push(5, value(5))[0] == "stale"


def test_the_wind_id_listens_in_bursts_and_each_identification_has_fresh_frames(windy_system, procs, wclient):
    """With ``windid.listening = "bursts"`` the wind ID unsubscribes from the POL after submitting an
    identification, takes no frame until the next burst, and the next burst fills the buffer anew
    with no refusal for the jump over the frames it did not listen to."""
    from services import transport, wire
    from services.config import load_config

    path, _ = windy_system
    text = path.read_text().replace("interval_s = 0.5", "interval_s = 3.0")
    assert 'listening = "bursts"' not in text
    path.write_text(text)
    cfg = load_config(path)
    assert cfg.windid.listening == "bursts" and cfg.windid.interval_s == 3.0
    keys = wire.Keys(cfg.zenoh.loop)
    procs.start("serve", "bench", "--config", str(path), name="bench")
    procs.start("serve", "fastloop", "--config", str(path), name="fastloop")
    procs.start("serve", "windid", "--config", str(path), name="windid")
    assert transport.wait_for_alive(wclient, keys, ["bench", "fastloop", "windid"], timeout_s=30)
    seen = []  # (listening, identifications, frame, rejected)

    def first_pause() -> tuple[int, int | None]:
        """Where the first run of samples that were not listening starts, and where it ends (None: not yet)."""
        start = next(j for j, (listening, *_) in enumerate(seen) if not listening)
        return start, next((j for j in range(start, len(seen)) if seen[j][0]), None)

    def a_burst_after_a_pause():
        st = transport.get_status(wclient, keys, "windid", 2.0).get("windid")
        if st:
            seen.append((st["listening"], st["identifications"], st["frame"], st["rejected"]))
        if not any(i >= 2 for _, i, _, _ in seen) or all(listening for listening, *_ in seen):
            return False
        start, end = first_pause()
        # a sample of the next burst, far enough into it to have taken frames
        return end is not None and max(f for _, _, f, _ in seen[end:]) > seen[start][2] + cfg.fastloop.frame_window

    wait_until(a_burst_after_a_pause, timeout_s=90, period_s=0.1,
               what="two identifications and a burst after a pause")
    start, end = first_pause()
    # while it did not listen, no POL frame was taken: its last frame stayed put
    assert len({f for _, _, f, _ in seen[start:end]}) == 1, seen[start:end]
    # the burst after it took frames far beyond the frame window of the last one (the wait above), and refused nothing
    assert not seen[-1][3], seen[-1][3]


def test_a_burst_listens_to_the_pol_slopes_only_for_an_identification_that_judges():
    """The POL slopes cost the publisher a mirror model per frame: a burst takes them only when its
    identification will judge, or after one found a new wind without them."""
    from services.config import PfcConfig
    from services.windid_service import REJUDGE_EVERY, WindIdService

    svc = WindIdService(PfcConfig.model_validate({"windid": {"judge": True, "listening": "bursts"}}))
    assert svc._wants_slopes()  # nothing of ours in force: the first identification judges
    svc._our_version = svc.version_in_force = 3
    svc._last_judged = svc.identifications = 4
    assert not svc._wants_slopes()  # ours in force, judged lately: this burst only confirms the wind
    svc.identifications = 4 + REJUDGE_EVERY - 1
    assert not svc._wants_slopes()
    svc._pending = object()  # the one before this burst's still runs: this burst's is the REJUDGE_EVERY-th
    assert svc._wants_slopes()
    svc._pending = None
    svc._judge_deferred = True  # the last one found a new wind without them
    assert svc._wants_slopes()
    svc._judge_deferred = False
    svc.version_in_force = 7  # an operator's swap took ours out of force
    assert svc._wants_slopes()
    svc.version_in_force = 3
    assert not svc._wants_slopes()
    assert svc._listen_lead_s() < WindIdService(PfcConfig.model_validate(
        {"windid": {"judge": True, "listening": "bursts"}}))._listen_lead_s()  # no wait for their start
    # continuous listening keeps them; without the judge there are none
    cont = WindIdService(PfcConfig.model_validate({"windid": {"judge": True, "listening": "continuous"}}))
    cont._our_version = cont.version_in_force = 3
    cont._last_judged = cont.identifications = 4
    assert cont._wants_slopes()
    assert not WindIdService(PfcConfig.model_validate({"windid": {"judge": False}}))._wants_slopes()


def test_the_judge_runs_again_unless_our_judged_set_is_in_force_and_was_judged_lately():
    from services.windid_service import REJUDGE_EVERY, should_rejudge

    # nothing of ours in force (none published, an operator's swap, the watchdog's revert): judge
    assert should_rejudge(-1, -1, 5, 4)
    assert should_rejudge(3, 7, 5, 4)
    # never judged yet
    assert should_rejudge(3, 3, 5, -1)
    # ours in force, judged at identification 4: skip until REJUDGE_EVERY identifications later
    assert not should_rejudge(3, 3, 5, 4)
    assert not should_rejudge(3, 3, 4 + REJUDGE_EVERY - 1, 4)
    assert should_rejudge(3, 3, 4 + REJUDGE_EVERY, 4)
    assert should_rejudge(3, 3, 6, 4, every=2)
