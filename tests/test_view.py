"""`pfc view` in a real headless browser against a real small system (bench + fast loop over Zenoh).

The browser test needs Debian's chromium and chromium-driver (``.ci/run``
installs them); it skips, saying so, only when they are missing.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import tempfile
import time
import urllib.request

import numpy as np
import pytest

from conftest import free_port, small_config, wait_until, write_config

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
_HAVE_BROWSER = os.path.exists(CHROMIUM) and os.path.exists(CHROMEDRIVER)

#: find an element by CSS selector through Bokeh's shadow roots, matching its text or an option value
_DEEP_QUERY = """
const selector = arguments[0], text = arguments[1];
function walk(root) {
  for (const el of root.querySelectorAll('*')) {
    if (el.matches(selector) && (el.textContent.trim() === text || [...(el.options || [])].some(o => o.value === text)))
      return el;
    if (el.shadowRoot) { const r = walk(el.shadowRoot); if (r) return r; }
  }
  return null;
}
return walk(document);
"""


# --------------------------------------------------------------------------- no browser
def test_viewer_config_overrides_endpoints_and_loop(tmp_path):
    from services.cli_view import viewer_config

    path = write_config(tmp_path / "s.toml", small_config(7000, loop="bench1"))
    args = argparse.Namespace(config=str(path), connect=["tcp/10.1.2.3:7447"], loop="other", mode=None,
                              listen=["tcp/0.0.0.0:0"])
    cfg = viewer_config(args)
    assert cfg.zenoh.connect == ["tcp/10.1.2.3:7447"]
    assert cfg.zenoh.loop == "other"
    assert cfg.zenoh.peer_listen == ["tcp/0.0.0.0:0"]
    assert cfg.system.grid_size == 16  # the rest of the file is kept
    args = argparse.Namespace(config=None, connect=None, loop="bad/name", mode=None, listen=None)
    with pytest.raises(ValueError, match="loop"):
        viewer_config(args)


def test_square_actuator_map_keeps_order_and_pads_with_nan():
    from services.view.page import _square

    a = np.arange(16.0)
    assert np.array_equal(_square(a), a.reshape(4, 4))
    m = _square(np.arange(5.0))
    assert m.shape == (3, 3) and np.array_equal(m.ravel()[:5], np.arange(5.0)) and np.isnan(m.ravel()[5:]).all()


def test_view_help_documents_the_headless_flags():
    from services.cli import build_parser

    text = build_parser()._subparsers._group_actions[0].choices["view"].format_help()
    for flag in ("--config", "--connect", "--loop", "--port", "--no-browser", "--address"):
        assert flag in text


def _policies(pid: int) -> dict[int, int]:
    """Scheduling policy (``/proc/PID/task/TID/stat`` field 41) of every thread of ``pid``."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                out[int(tid)] = int(f.read().rsplit(")", 1)[1].split()[38])
        except (OSError, IndexError):
            continue
    return out


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux only")
def test_viewer_and_all_its_threads_run_at_idle_priority(tmp_path, procs, system_config):
    from services import transport

    path, cfg = system_config
    hub = transport.open_session(cfg.zenoh, cfg.zenoh.hub)  # the test is the hub the viewer connects to
    try:
        _check_idle_viewer(procs, path, cfg, hub)
    finally:
        hub.close()


def _check_idle_viewer(procs, path, cfg, hub) -> None:
    from services import transport, wire

    port = free_port()
    viewer = procs.start("view", "--config", str(path), "--port", str(port), "--no-browser", name="view")
    # the policy is set before anything heavy is imported: it holds even while the process is starved
    wait_until(lambda: _policies(viewer.pid) and set(_policies(viewer.pid).values()) == {os.SCHED_IDLE}, 30, 0.1,
               lambda: f"SCHED_IDLE (policies {_policies(viewer.pid)})")
    # once the Zenoh session and the server run, every thread (Zenoh's included) inherited it
    wait_until(lambda: "pfc view: http://" in procs.log("view"), 120, 0.2,
               lambda: f"the viewer to start: {procs.log_tail('view')}")
    pols = _policies(viewer.pid)
    assert len(pols) > 3 and set(pols.values()) == {os.SCHED_IDLE}, pols
    # the viewer reports its priority and thread caps in its status, like a service
    st = wait_until(lambda: transport.get_status(hub, wire.Keys(cfg.zenoh.loop), "view", 2.0).get("view"),
                    60, 0.2, "the viewer's status reply")
    assert st["sched_idle"] is True
    assert st["threads_env"] == {name: "1" for name in
                                 ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")}


# --------------------------------------------------------------------------- browser
def _browser(tmp_path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    profile = tempfile.mkdtemp(prefix="chromium-", dir=tmp_path)
    for a in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
              "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={profile}",
              "--window-size=1600,1700"):
        opts.add_argument(a)
    opts.binary_location = CHROMIUM
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)


def _js(driver, script: str, *args):
    """``execute_script``, or None while the page's main thread is too busy to answer (a loaded machine)."""
    from selenium.common.exceptions import TimeoutException

    try:
        return driver.execute_script(script, *args)
    except TimeoutException:
        return None


def _model_text(driver, name: str) -> str:
    return _js(driver, "return Bokeh.documents[0].get_model_by_name(arguments[0]).text", name) or ""


def _shown_frame(driver) -> int:
    m = re.search(r"frame <b>(-?\d+)</b>", _model_text(driver, "status_frame"))
    return int(m.group(1)) if m else -1


def _fastloop_controller(cfg) -> str | None:
    from services import transport, wire

    session = transport.open_session(cfg.zenoh, "pytest", hub=False)
    try:
        st = transport.get_status(session, wire.Keys(cfg.zenoh.loop), "fastloop", 2.0).get("fastloop", {})
    finally:
        session.close()
    return st.get("controller")


@pytest.mark.timeout(400)
# slow: 10 s alone, but up to ~190 s inside the parallel default run (a browser, a viewer and a
# free-running system beside the other worker's services): run it with -m slow
@pytest.mark.slow
@pytest.mark.skipif(not _HAVE_BROWSER, reason=f"needs chromium and chromedriver ({CHROMIUM}, {CHROMEDRIVER}); "
                                               "apt-get install chromium chromium-driver")
def test_page_updates_live_and_a_swap_clicked_on_the_page_reaches_the_loop(tmp_path, procs):
    from selenium.webdriver.support.ui import Select

    from services.config import load_config

    # free-running at a modest rate: the viewer runs at SCHED_IDLE and gets the CPU the loop leaves
    path = write_config(tmp_path / "view.toml", small_config(
        free_port(), loop=f"view{os.getpid()}", system={"frame_rate_hz": 200.0}, bench={"clock": "free"}))
    cfg = load_config(path)
    procs.start("serve", "fastloop", "--config", str(path))
    procs.start("serve", "bench", "--config", str(path))
    port = free_port()
    # normal priority here: in a saturated test run an idle-priority process barely runs (the idle
    # priority itself is tested by test_viewer_and_all_its_threads_run_at_idle_priority)
    viewer = procs.start("view", "--config", str(path), "--port", str(port), "--no-browser", "--normal-priority",
                         name="view")
    url = f"http://127.0.0.1:{port}/"

    def _serving() -> bool:
        # the log line, not a GET of the page: every GET builds a whole document on the server, and
        # GETs abandoned on a timeout would pile up on a loaded machine
        assert viewer.poll() is None, f"viewer exited: {procs.log_tail('view')}"
        return "pfc view: http://" in procs.log("view")

    wait_until(_serving, 180, 0.2, "the viewer's HTTP server")
    with urllib.request.urlopen(url + "static/js/bokeh.min.js", timeout=60) as r:  # static: no session
        assert r.status == 200

    driver = _browser(tmp_path)
    driver.set_script_timeout(10)
    length = "return Bokeh.documents[0].get_model_by_name(arguments[0]).get_length()"
    try:
        driver.set_page_load_timeout(120)
        driver.get(url)
        wait_until(lambda: _js(driver, "return window.Bokeh !== undefined && Bokeh.documents.length > 0"),
                   90, 0.2, "the Bokeh document")
        # plots update: the displayed frame and the timeline's newest frame move between two reads
        # (the timeline's length stops growing once it rolls over)
        first = wait_until(lambda: _shown_frame(driver) > 0 and _shown_frame(driver), 60, 0.2, "a first frame")
        newest = ("const c = Bokeh.documents[0].get_model_by_name('timeline_source').get_column('frame');"
                  "return c.length ? Number(c[c.length - 1]) : -1;")
        t_first = wait_until(lambda: (_js(driver, newest) or -1) >= 0 and _js(driver, newest), 30, 0.2, "the timeline")
        wait_until(lambda: _shown_frame(driver) > first, 30, 0.2, "the frame number to advance")
        wait_until(lambda: (_js(driver, newest) or -1) > t_first, 30, 0.2, "the RMS timeline to move on")
        wait_until(lambda: _js(driver, length, "psd_source"), 60, 0.5, "the PSD of the selected mode")
        assert "integrator" in _model_text(driver, "status_frame")

        # a swap clicked on the page reaches the fast loop, and its reply is shown
        Select(wait_until(lambda: _js(driver, _DEEP_QUERY, "select", "dc-lqg"), 30, 0.2, "the select")
               ).select_by_value("dc-lqg")
        wait_until(lambda: _js(driver, "return Bokeh.documents[0].get_model_by_name('controller_select').value")
                   == "dc-lqg", 30, 0.1, "the select to change")
        wait_until(lambda: _js(driver, _DEEP_QUERY, "button", "Swap controller"), 30, 0.2, "the button").click()
        wait_until(lambda: "applied: swap dc-lqg from frame" in _model_text(driver, "actions"), 60, 0.2,
                   lambda: f"the reply on the page (actions: {_model_text(driver, 'actions')!r})")
        assert _fastloop_controller(cfg) == "dc-lqg"
        wait_until(lambda: "controller <b>dc-lqg</b>" in _model_text(driver, "status_frame"), 60, 0.2,
                   "the telemetry to show the new controller")
        time.sleep(1.5)  # one slow refresh more, so the screenshot shows the swap marker and the status tables
        shot = tmp_path / "pfc_view.png"
        driver.save_screenshot(str(shot))
        assert shot.stat().st_size > 10_000
    finally:
        driver.quit()


# --------------------------------------------------------------------------- the feed, over real Zenoh
def _check_wind_panel(feed, k: int, l: int, metric: np.ndarray, vgrid: np.ndarray, v) -> None:
    """A document built on the feed shows the metric map under the layer, the lines in the table and on the PSD."""
    from bokeh.document import Document

    from services.view.page import Dashboard

    dash = Dashboard(feed, Document())
    dash.k_spin.value, dash.l_spin.value = k, l
    dash.slow_update()
    img = dash.doc.get_model_by_name("windid_map_source").data
    assert np.array_equal(img["image"][0], metric)
    step = vgrid[1] - vgrid[0]
    assert img["x"][0] == pytest.approx(vgrid[0] - step / 2) and img["dw"][0] == pytest.approx(2.0 + step)
    layers = dash.doc.get_model_by_name("windid_layers_source").data
    assert (layers["vx"], layers["vy"]) == ([v[0]], [v[1]])
    table = dash.doc.get_model_by_name("windid_table").text
    assert "0.2000 cycles/frame on [" in table and "0.0700 cycles/frame on tip" in table and "12 mode(s)" in table
    lines = dash.doc.get_model_by_name("psd_lines_source").data
    assert lines["x"] == [0.2, -0.2] and "line 0.2000" in lines["label"][0]



def test_feed_psd_peaks_at_the_frozen_flow_frequency_and_maps_round_trip(system_config):
    """Synthetic telemetry with closed forms: a mode rotating at the frozen-flow frequency, a known phase map."""
    from pfc_core import fourier
    from services import transport, wire
    from services.view.feed import Feed

    _, cfg = system_config
    n = cfg.system.grid_size
    hub = transport.open_session(cfg.zenoh, cfg.zenoh.hub)  # the test plays the fast loop (the hub)
    feed = Feed(cfg, request_timeout_s=0.5)
    try:
        keys = wire.Keys(cfg.zenoh.loop)
        pubs = {s: transport.declare_publisher(hub, keys.telemetry(s), "reliable") for s in ("pol", "residual", "windid")}
        wait_until(lambda: all(p.matching_status.matching for p in pubs.values()), 10, 0.05, "the feed's subscribers")

        k, l, v = 3, -2, (0.3, 0.1)
        f0 = float(fourier.frozen_flow_frequency(k, l, v, n))
        grid = fourier.FourierGrid(n)
        row, col, _ = grid.index(k, l)
        rng = np.random.default_rng(0)
        frames = np.r_[np.arange(0, 600), np.arange(602, 1024)]  # a 2-frame hole, bridged by holding
        blocks = [frames[i:i + 8] for i in range(0, frames.size, 8)]
        for b in blocks:
            modes = 0.1 * (rng.standard_normal((b.size, n, n // 2 + 1)) + 1j * rng.standard_normal((b.size, n, n // 2 + 1)))
            modes[:, row, col] = 100.0 * np.exp(2j * np.pi * f0 * b)
            pubs["pol"].put(wire.encode_telemetry_block("pol", b, controller="pfc", version=3,
                                                        arrays={"modes": modes},
                                                        per_frame_fields={"rms_nm": np.ones(b.size)}))
            time.sleep(0.005)
        vgrid = np.linspace(-1.0, 1.0, 51)
        metric = np.full((51, 51), 0.1, np.float32)
        metric[np.argmin(np.abs(vgrid - v[1])), np.argmin(np.abs(vgrid - v[0]))] = 0.9
        pubs["windid"].put(wire.encode_telemetry("windid", 1023, controller="pfc", version=3, layers=[
            {"vx": v[0], "vy": v[1], "metric": 0.9, "power_fraction": 1.0}], metric=0.9, alias_counts=[12],
            vibrations=[{"frequency_cycles_per_frame": 0.2, "target": [k, -l], "rms_nm": 5.0},
                        {"frequency_cycles_per_frame": 0.07, "target": "tip", "rms_nm": 4.6}],
            arrays=dict(zip(wire.WINDID_MAP_ARRAYS, (metric, vgrid, vgrid)))))
        phase = rng.standard_normal((n, n))
        for frame, (ctrl, ver) in enumerate([("integrator", -1)] * 3 + [("pfc", 3)] * 3):
            modes = fourier.to_modes(phase + frame)  # piston changes, the map's shape does not
            pubs["residual"].put(wire.encode_telemetry("residual", frame, controller=ctrl, version=ver,
                                                       arrays={"modes": modes}, rms_nm=float(frame)))
            time.sleep(0.02)

        wait_until(lambda: feed.latest()["received"].get("pol", 0) == len(blocks)
                   and feed.latest()["residual_frame"] == 5 and feed.latest()["windid"], 20, 0.05,
                   lambda: f"the feed to receive everything (got {feed.latest()['received']})")
        # a complete run: the viewer stops listening to POL until the next run (no cost to the loop meanwhile)
        wait_until(lambda: not pubs["pol"].matching_status.matching, 10, 0.05, "the POL subscription to end")
        st = feed.latest()
        assert st["n"] == n
        assert st["pol_held"] == 2 and st["pol_frames"] == 1024
        freqs, p, used = feed.mode_psd(k, l)
        assert used == 1024
        assert abs(freqs[np.argmax(p)] - f0) <= 1.0 / 256
        freqs_c, p_c, _ = feed.mode_psd(-k, -l)  # the conjugate partner rotates the other way
        assert abs(freqs_c[np.argmax(p_c)] + f0) <= 1.0 / 256
        (f_peak, vx, vy), = feed.frozen_flow_peaks(k, l)
        assert (f_peak, vx, vy) == (f0, v[0], v[1])
        # the wind ID's metric map and lines: on the feed, then on the page's plots
        got, gvx, gvy = st["windid_map"]
        assert np.array_equal(got, metric) and np.array_equal(gvx, vgrid) and np.array_equal(gvy, vgrid)
        assert [f for f, _ in feed.vibration_lines(-k, l)] == [0.2, -0.2]  # (k, -l)'s partner is (-k, l)
        assert feed.vibration_lines(k, l) == []
        _check_wind_panel(feed, -k, l, metric, vgrid, v)
        # a malformed result is refused and counted; the page keeps the last good one
        pubs["windid"].put(wire.encode_telemetry("windid", 1100, layers=[], arrays={
            "metric_map": np.full((51, 51), 7.0, np.float32), "metric_vx_subap_per_frame": vgrid,
            "metric_vy_subap_per_frame": vgrid}))
        wait_until(lambda: feed.latest()["rejected"].get("windid", 0) == 1, 10, 0.05, "the bad result to be refused")
        assert feed.latest()["windid_frame"] == 1023 and feed.latest()["windid_map"] is not None
        with pytest.raises(ValueError, match="outside"):
            feed.mode_psd(n, 0)
        # the phase map is the inverse transform of the last residual modes
        assert np.allclose(st["phase_map_nm"], phase + 5)
        assert [s[1:] for s in st["swaps"]] == [("integrator", -1), ("pfc", 3)]
        assert st["swaps"][1][0] == 3
        assert [pt.rms_nm for pt in feed.timeline_since(-1)] == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
        # a request with no fast loop to answer is logged as not applied, with the reason
        rec = feed.submit(wire.LoopRequest(state="open")).result(timeout=10)
        assert not rec.applied and "no reply" in rec.text
        assert feed.actions_since(-1)[-1] == rec
    finally:
        feed.close()
        hub.close()
