"""The dashboard page: one Bokeh document per browser tab, drawn from the shared :class:`~services.view.feed.Feed`.

Each document has two periodic callbacks on the server's event loop: a fast
one (:data:`FAST_PERIOD_MS`) for the timeline, maps, mirrors and header, and
a slow one (1 s) for the temporal PSD, the wind ID and the status tables.
They only copy the feed's latest values into ``ColumnDataSource`` objects;
Bokeh sends the changes to the browser. Buttons hand control requests to the
feed's request worker and never wait for the reply on the event loop.
"""

from __future__ import annotations

import html
import math
import time

import numpy as np
from bokeh.layouts import column, row
from bokeh.models import Button, ColorBar, ColumnDataSource, Div, LinearColorMapper, Range1d, Select, Spinner
from bokeh.plotting import figure

from pfc_core.kinds import SWAPPABLE_KINDS
from services import wire
from services.view.feed import TIMELINE_POINTS, Feed

__all__ = ["make_document", "FAST_PERIOD_MS", "SLOW_PERIOD_MS"]

#: refresh period of the live plots (ms): 5 refreshes per second
FAST_PERIOD_MS = 200
#: refresh period of the PSD, wind ID and status (ms)
SLOW_PERIOD_MS = 1000
_PALETTE = "Viridis256"
_DIVERGING = "RdBu11"
_CONTROLLERS = list(SWAPPABLE_KINDS)
_CONTROLLER_COLORS = {"integrator": "#1f77b4", "dc-lqg": "#ff7f0e", "pfc": "#2ca02c"}


def _image_figure(title: str, size: int, mapper: LinearColorMapper, x_label: str, y_label: str):
    p = figure(title=title, width=size + 90, height=size, x_range=Range1d(0, 1), y_range=Range1d(0, 1),
               match_aspect=True, toolbar_location=None, x_axis_label=x_label, y_axis_label=y_label)
    src = ColumnDataSource(dict(image=[np.zeros((2, 2))], x=[0], y=[0], dw=[1], dh=[1]))
    p.image(image="image", x="x", y="y", dw="dw", dh="dh", color_mapper=mapper, source=src)
    p.add_layout(ColorBar(color_mapper=mapper, title="nm", width=12), "right")
    return p, src


def _fmt(v, spec: str = ".1f") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, float):
        return format(v, spec)
    if isinstance(v, dict):
        # keys escaped too: a refusal's key expression is chosen by whoever sent the refused message
        return ", ".join(f"{html.escape(str(k))} {_fmt(x, spec)}" for k, x in v.items()) or "none"
    return html.escape(str(v))


def _table(title: str, rows: list[tuple[str, str]]) -> str:
    body = "".join(f"<tr><td style='padding-right:12px;color:#555'>{html.escape(k)}</td><td>{v}</td></tr>"
                   for k, v in rows)
    return f"<b>{html.escape(title)}</b><table style='font-size:12px'>{body}</table>"


def _square(a: np.ndarray) -> np.ndarray:
    """A 1-D actuator vector as the smallest square map (NaN-padded), for an image."""
    side = max(1, math.isqrt(max(a.size - 1, 0)) + 1) if a.size else 1
    if side * side < a.size:
        side += 1
    out = np.full(side * side, np.nan)
    out[: a.size] = a
    return out.reshape(side, side)


class Dashboard:
    """The models of one document and the callbacks that refresh them."""

    def __init__(self, feed: Feed, doc):
        self.feed = feed
        self.doc = doc
        self._seq_timeline = -1
        self._seq_timing = -1
        self._seq_actions = -1
        self._last_residual = -2
        self._last_commands = -2
        self._n_swaps = -1
        self._gain_synced = False
        self._refresh_times: list[float] = []
        self._build()
        doc.add_periodic_callback(self.fast_update, FAST_PERIOD_MS)
        doc.add_periodic_callback(self.slow_update, SLOW_PERIOD_MS)
        doc.title = f"pfc view: loop {feed.keys.loop}"

    # ------------------------------------------------------------ layout
    def _build(self) -> None:
        # every Div has a fixed size: a Div whose text changes and whose size depends on it
        # makes BokehJS lay the whole page out again, at every refresh
        loop = html.escape(self.feed.keys.loop)
        self.header = Div(text=f"<h2 style='margin:4px 0'>pfc view: loop {loop}</h2>", width=1400, height=40,
                          name="header")
        self.frame_div = Div(text="frame –", width=1400, height=24, name="status_frame",
                             styles={"font-size": "14px", "font-family": "monospace"})

        # RMS timeline with the swaps marked
        self.timeline_src = ColumnDataSource(dict(frame=[], rms_nm=[], color=[]), name="timeline_source")
        self.swap_src = ColumnDataSource(dict(x=[], top=[], label=[]), name="swap_source")
        p = figure(title="RMS residual (WFS-measured, piston excluded)", width=820, height=280,
                   x_axis_label="WFS frame", y_axis_label="RMS residual [nm]", toolbar_location="right",
                   tools="pan,xwheel_zoom,box_zoom,reset,save")
        p.scatter("frame", "rms_nm", source=self.timeline_src, size=2, color="color")
        p.segment(x0="x", x1="x", y0=0, y1="top", source=self.swap_src, color="black", line_dash="dashed")
        p.text(x="x", y="top", text="label", source=self.swap_src, text_font_size="11px",
               text_baseline="top", x_offset=4)
        p.y_range.start = 0
        self.timeline = p

        # controls
        self.controller_select = Select(title="Controller", value="pfc", options=_CONTROLLERS, width=160,
                                        name="controller_select")
        self.swap_button = Button(label="Swap controller", button_type="primary", width=160, name="swap_button")
        self.gain_spin = Spinner(title="Integrator gain", value=0.25, step=0.05, low=0.0, high=2.0, width=160,
                                 name="gain_spinner")
        self.gain_button = Button(label="Set gain", width=160, name="gain_button")
        self.leak_spin = Spinner(title="Integrator leak", value=0.99, step=0.005, low=0.0, high=1.0, width=160,
                                 name="leak_spinner")
        self.leak_button = Button(label="Set leak", width=160, name="leak_button")
        self.open_button = Button(label="Open loop", button_type="warning", width=160, name="open_button")
        self.close_button = Button(label="Close loop", button_type="success", width=160, name="close_button")
        self.actions_div = Div(text="<b>Actions</b><br><i>none yet</i>", width=360, height=270, name="actions",
                               styles={"font-size": "12px", "overflow-y": "auto"})
        self.swap_button.on_click(lambda: self._submit(wire.ControllerRequest(controller=self.controller_select.value)))
        self.gain_button.on_click(lambda: self._submit(wire.ValueRequest(type="gain", value=float(self.gain_spin.value))))
        self.leak_button.on_click(lambda: self._submit(wire.ValueRequest(type="leak", value=float(self.leak_spin.value))))
        self.open_button.on_click(lambda: self._submit(wire.LoopRequest(state="open")))
        self.close_button.on_click(lambda: self._submit(wire.LoopRequest(state="close")))
        controls = row(column(
            row(column(self.controller_select, self.swap_button), column(self.gain_spin, self.gain_button)),
            row(column(self.leak_spin, self.leak_button), column(self.open_button, self.close_button)),
        ), self.actions_div)

        # maps
        self.phase_mapper = LinearColorMapper(palette=_DIVERGING, low=-1, high=1)
        self.phase_fig, self.phase_src = _image_figure(
            "Residual phase (from the residual modes)", 300, self.phase_mapper, "x [subap]", "y [subap]")
        self.tweeter_mapper = LinearColorMapper(palette=_PALETTE, low=-1, high=1)
        self.tweeter_fig, self.tweeter_src = _image_figure(
            "Tweeter command", 300, self.tweeter_mapper, "x [actuator]", "y [actuator]")
        self.woofer_mapper = LinearColorMapper(palette=_PALETTE, low=-1, high=1, nan_color="white")
        self.woofer_fig, self.woofer_src = _image_figure(
            "Woofer command", 240, self.woofer_mapper, "actuator column", "actuator row")
        self.tt_src = ColumnDataSource(dict(tx=[], ty=[], alpha=[]))
        self.tt_now = ColumnDataSource(dict(tx=[], ty=[]))
        tt = figure(title="Tip/tilt mirror (tx, ty)", width=300, height=300, toolbar_location=None,
                    x_axis_label="tx [nm/subap]", y_axis_label="ty [nm/subap]", match_aspect=True)
        tt.scatter("tx", "ty", source=self.tt_src, size=3, alpha="alpha", color="gray")
        tt.scatter("tx", "ty", source=self.tt_now, size=10, color="red")
        self.tt_fig = tt

        # PSD of a chosen mode with the frozen-flow peaks
        self.k_spin = Spinner(title="mode k", value=1, step=1, low=-64, high=64, width=90, name="psd_k")
        self.l_spin = Spinner(title="mode l", value=0, step=1, low=-64, high=64, width=90, name="psd_l")
        self.psd_src = ColumnDataSource(dict(f=[], p=[]), name="psd_source")
        self.peak_src = ColumnDataSource(dict(x=[], top=[], bottom=[], label=[]))
        ps = figure(title="Temporal PSD of POL mode (k, l)", width=600, height=300, y_axis_type="log",
                    x_axis_label="temporal frequency [cycles/frame]", y_axis_label="power per bin [nm²]",
                    x_range=Range1d(-0.5, 0.5), tools="pan,box_zoom,reset,save")
        ps.line("f", "p", source=self.psd_src, line_width=1.5)
        ps.segment(x0="x", x1="x", y0="bottom", y1="top", source=self.peak_src, color="red", line_dash="dashed")
        ps.text(x="x", y="top", text="label", source=self.peak_src, text_font_size="11px", text_color="red",
                text_baseline="top", x_offset=4)
        # vibration lines the wind ID reported on this mode, at +-f0
        self.line_src = ColumnDataSource(dict(x=[], top=[], bottom=[], label=[]), name="psd_lines_source")
        ps.segment(x0="x", x1="x", y0="bottom", y1="top", source=self.line_src, color="darkorange",
                   line_dash="dotted", line_width=2)
        ps.text(x="x", y="bottom", text="label", source=self.line_src, text_font_size="11px",
                text_color="darkorange", text_baseline="bottom", x_offset=4)
        self.psd_fig = ps
        self.psd_note = Div(text="", width=600, height=40, styles={"font-size": "12px"})
        self.k_spin.on_change("value", self._on_mode)
        self.l_spin.on_change("value", self._on_mode)

        # wind ID: the metric map of the latest identification under the layers found
        self.metric_mapper = LinearColorMapper(palette=_PALETTE, low=0.0, high=1.0, nan_color="white")
        self.metric_src = ColumnDataSource(dict(image=[], x=[], y=[], dw=[], dh=[]), name="windid_map_source")
        self.wind_src = ColumnDataSource(dict(vx=[], vy=[], metric=[], label=[], size=[]), name="windid_layers_source")
        w = figure(title="Wind ID: metric map and layers found", width=400, height=320, toolbar_location=None,
                   x_axis_label="vx [subap/frame]", y_axis_label="vy [subap/frame]",
                   x_range=Range1d(-1, 1), y_range=Range1d(-1, 1), match_aspect=True)
        w.image(image="image", x="x", y="y", dw="dw", dh="dh", color_mapper=self.metric_mapper, source=self.metric_src)
        w.add_layout(ColorBar(color_mapper=self.metric_mapper, title="metric", width=10), "right")
        w.scatter("vx", "vy", source=self.wind_src, size="size", marker="cross", line_width=3, color="red")
        w.text("vx", "vy", text="label", source=self.wind_src, text_font_size="11px", text_align="center",
               text_baseline="top", y_offset=14, text_color="red")
        self.wind_fig = w
        self.wind_div = Div(text="<b>Wind ID</b><br><i>no result yet</i>", width=400, height=220,
                            styles={"font-size": "12px", "overflow-y": "auto"}, name="windid_table")

        # timing
        self.timing_src = ColumnDataSource(dict(frame=[], step_us=[], r2p_us=[]))
        tm = figure(title="Fast-loop timing", width=600, height=240, x_axis_label="WFS frame",
                    y_axis_label="time [µs]", tools="pan,box_zoom,reset,save")
        tm.scatter("frame", "r2p_us", source=self.timing_src, size=2, color="#d62728",
                   legend_label="slopes received → commands put")
        tm.scatter("frame", "step_us", source=self.timing_src, size=2, color="#1f77b4", legend_label="FastLoop.step")
        tm.legend.location = "top_right"
        tm.legend.background_fill_alpha = 0.5
        tm.legend.label_text_font_size = "10px"
        tm.y_range.start = 0
        self.timing_fig = tm
        self.status_div = Div(text="<i>waiting for status…</i>", width=780, height=260, styles={"font-size": "12px"},
                              name="status_tables")

        self.doc.add_root(column(
            self.header, self.frame_div,
            row(self.timeline, controls),
            row(self.phase_fig, self.tweeter_fig, self.woofer_fig, self.tt_fig),
            row(column(row(self.k_spin, self.l_spin), ps, self.psd_note), column(w, self.wind_div)),
            row(self.timing_fig, self.status_div),
        ))

    # ------------------------------------------------------------ actions
    def _on_mode(self, _attr, _old, _new) -> None:
        self.slow_update()  # the new mode's PSD at once, not at the next tick

    def _submit(self, req) -> None:
        self.feed.submit(req)
        self.actions_div.text = self._actions_html(pending=f"sent: {html.escape(str(req.model_dump()))} …")

    def _actions_html(self, pending: str = "") -> str:
        recs = self.feed.actions_since(-1)[-8:]
        lines = []
        for a in reversed(recs):
            color = "#2ca02c" if a.applied else "#d62728"
            stamp = time.strftime("%H:%M:%S", time.localtime(a.t_unix))
            lines.append(f"<span style='color:{color}'>{stamp} {html.escape(a.text)}</span>")
        if pending:
            lines.insert(0, f"<span style='color:#555'>{pending}</span>")
        return "<b>Actions</b><br>" + ("<br>".join(lines) or "<i>none yet</i>")

    # ------------------------------------------------------------ refresh
    def fast_update(self) -> None:
        # all changes of one refresh go to the browser as one message (one redraw per plot)
        self.doc.hold("combine")
        try:
            self._fast_update()
        finally:
            self.doc.unhold()

    def slow_update(self) -> None:
        self.doc.hold("combine")
        try:
            self._slow_update()
        finally:
            self.doc.unhold()

    def _fast_update(self) -> None:
        f = self.feed
        now = time.monotonic()
        self._refresh_times = [t for t in self._refresh_times if now - t < 2.0] + [now]
        st = f.latest()

        pts = f.timeline_since(self._seq_timeline)
        if pts:
            self._seq_timeline = pts[-1].seq
            self.timeline_src.stream(dict(
                frame=np.fromiter((p.frame for p in pts), np.int64, len(pts)),
                rms_nm=np.fromiter((p.rms_nm for p in pts), np.float64, len(pts)),
                color=[_CONTROLLER_COLORS.get(p.controller, "gray") for p in pts],
            ), rollover=TIMELINE_POINTS)
        swaps = st["swaps"]
        if swaps and (len(swaps) != self._n_swaps or pts):
            self._n_swaps = len(swaps)
            rms = np.asarray(self.timeline_src.data["rms_nm"], dtype=np.float64)
            top = 1.05 * float(rms.max()) if rms.size else 1.0
            self.swap_src.data = dict(
                x=[s[0] for s in swaps], top=[top] * len(swaps),
                label=[f"{c} v{v}" if v >= 0 else c for _, c, v in swaps],
            )

        n = st["n"]
        if st["phase_map_nm"] is not None and st["residual_frame"] != self._last_residual:
            self._last_residual = st["residual_frame"]
            self._set_image(self.phase_fig, self.phase_src, self.phase_mapper, st["phase_map_nm"], symmetric=True)
        if st["commands_frame"] != self._last_commands and st["tweeter_nm"] is not None:
            self._last_commands = st["commands_frame"]
            self._set_image(self.tweeter_fig, self.tweeter_src, self.tweeter_mapper, st["tweeter_nm"])
            if st["woofer_nm"] is not None:
                self._set_image(self.woofer_fig, self.woofer_src, self.woofer_mapper, _square(st["woofer_nm"]))
            trail = st["tip_tilt"]
            if trail:
                m = len(trail)
                self.tt_src.data = dict(tx=[t[1] for t in trail], ty=[t[2] for t in trail],
                                        alpha=list(np.linspace(0.1, 0.6, m)))
                self.tt_now.data = dict(tx=[trail[-1][1]], ty=[trail[-1][2]])

        rate = st["rate_hz"]
        refresh = (len(self._refresh_times) - 1) / (self._refresh_times[-1] - self._refresh_times[0]) \
            if len(self._refresh_times) > 1 else float("nan")
        alive = ", ".join(sorted(st["alive"])) or "none"
        grid = f"N = {n}" if n else "grid unknown yet"
        self.frame_div.text = (
            f"frame <b>{st['residual_frame']}</b> &nbsp; controller <b>{html.escape(st['residual_controller'] or '–')}</b>"
            f" &nbsp; coefficient version <b>{st['residual_version']}</b> &nbsp; telemetry {_fmt(rate, '.0f')} frames/s"
            f" &nbsp; page {_fmt(refresh, '.1f')} refresh/s &nbsp; {grid} &nbsp; alive: {html.escape(alive)}"
        )
        if not self._gain_synced and st["state"].get("gain") is not None:
            self._gain_synced = True
            self.gain_spin.value = float(st["state"]["gain"])
            self.leak_spin.value = float(st["state"].get("leak", self.leak_spin.value))
        recs = f.actions_since(self._seq_actions)
        if recs:
            self._seq_actions = recs[-1].seq
            self.actions_div.text = self._actions_html()

    def _set_image(self, fig, src, mapper, a: np.ndarray, symmetric: bool = False) -> None:
        a = np.asarray(a, dtype=np.float32)  # half the bytes to the browser; a display needs no more
        finite = a[np.isfinite(a)]
        if finite.size:
            if symmetric:
                m = float(np.max(np.abs(finite))) or 1.0
                lo, hi = -m, m
            else:
                lo, hi = float(finite.min()), float(finite.max())
                lo, hi = (lo, hi) if hi > lo else (lo - 1.0, lo + 1.0)
            # colour scale with hysteresis: it follows a range that grew, or shrank below half,
            # so a steady map keeps a steady scale (and the page does not redraw the colour bar)
            span, old = hi - lo, mapper.high - mapper.low
            if lo < mapper.low or hi > mapper.high or span < 0.5 * old:
                pad = 0.1 * span
                mapper.low, mapper.high = lo - pad, hi + pad
        ny, nx = a.shape
        if fig.x_range.end != nx or fig.y_range.end != ny:
            fig.x_range.end, fig.y_range.end = nx, ny
        src.data = dict(image=[a], x=[0], y=[0], dw=[nx], dh=[ny])

    def _slow_update(self) -> None:
        f = self.feed
        st = f.latest()
        tim = f.timing_since(self._seq_timing)
        if tim:
            self._seq_timing = tim[-1][0]
            a = np.asarray(tim, dtype=np.float64)
            self.timing_src.stream(dict(frame=a[:, 1].astype(np.int64), step_us=a[:, 2], r2p_us=a[:, 3]),
                                   rollover=TIMELINE_POINTS)
        k, l = int(self.k_spin.value or 0), int(self.l_spin.value or 0)
        try:
            res = f.mode_psd(k, l)
        except ValueError as exc:
            self.psd_note.text = f"<span style='color:#d62728'>{html.escape(str(exc))}</span>"
            res = None
        else:
            if res is None:
                shown = "the PSD above is from an earlier run; " if len(self.psd_src.data["f"]) else ""
                self.psd_note.text = (f"{shown}collecting POL frames: {st['pol_frames']} contiguous so far, "
                                      "64 needed")
        if res is not None:
            freqs, p, used = res
            p = np.maximum(p, 1e-12)
            self.psd_src.data = dict(f=freqs, p=p)
            self.psd_fig.title.text = f"Temporal PSD of POL mode (k, l) = ({k}, {l})"
            lo, hi = float(p.min()), float(p.max())
            peaks = f.frozen_flow_peaks(k, l)
            xs = [((fp + 0.5) % 1.0) - 0.5 for fp, _, _ in peaks]  # aliased into [-1/2, 1/2)
            self.peak_src.data = dict(x=xs, top=[hi] * len(xs), bottom=[lo] * len(xs),
                                      label=[f"({vx:+.2f}, {vy:+.2f})" for _, vx, vy in peaks])
            lines = f.vibration_lines(k, l)
            self.line_src.data = dict(x=[x for x, _ in lines], top=[hi] * len(lines), bottom=[lo] * len(lines),
                                      label=[t for _, t in lines])
            self.psd_note.text = (
                f"{used} POL frames ({st['pol_held']} lost frames held since start), Welch segments of "
                f"{len(freqs)} frames; red: frozen-flow "
                f"f = −(k vx + l vy)/N of the wind-ID layers (vx, vy) [subap/frame]"
            )
        w = st["windid"]
        if w:
            layers = w.get("layers") or []
            self.wind_src.data = dict(
                vx=[float(L.get("vx", 0.0)) for L in layers], vy=[float(L.get("vy", 0.0)) for L in layers],
                metric=[float(L.get("metric", 0.0)) for L in layers],
                label=[f"{i}: metric {float(L.get('metric', 0.0)):.2f}" for i, L in enumerate(layers)],
                size=[8 + 20 * min(1.0, max(0.0, float(L.get("power_fraction", 0.5)))) for L in layers],
            )
            mmap = st["windid_map"]
            if mmap is not None:
                metric, vx, vy = mmap
                dx = float(vx[1] - vx[0]) if vx.size > 1 else 0.1
                dy = float(vy[1] - vy[0]) if vy.size > 1 else 0.1
                self.metric_src.data = dict(image=[np.asarray(metric, dtype=np.float32)], x=[float(vx[0]) - dx / 2],
                                            y=[float(vy[0]) - dy / 2], dw=[float(vx[-1] - vx[0]) + dx],
                                            dh=[float(vy[-1] - vy[0]) + dy])
                # the whole searched square: the map shows where else the metric is high (aliases, a second wind)
                self.wind_fig.x_range.start, self.wind_fig.x_range.end = float(vx[0]) - dx / 2, float(vx[-1]) + dx / 2
                self.wind_fig.y_range.start, self.wind_fig.y_range.end = float(vy[0]) - dy / 2, float(vy[-1]) + dy / 2
            elif layers:
                self.metric_src.data = dict(image=[], x=[], y=[], dw=[], dh=[])
                m = max(0.3, 1.2 * max(max(abs(float(L.get("vx", 0))), abs(float(L.get("vy", 0)))) for L in layers))
                self.wind_fig.x_range.start, self.wind_fig.x_range.end = -m, m
                self.wind_fig.y_range.start, self.wind_fig.y_range.end = -m, m
            vib = w.get("vibrations") or []
            lines_html = "<br>".join(
                f"{float(v['frequency_cycles_per_frame']):.4f} cycles/frame on "
                f"{html.escape(str(v['target']))} ({float(v['rms_nm']):.2f} nm)" for v in vib) or "none"
            aliases = w.get("alias_counts") or []
            self.wind_div.text = _table("Wind ID, latest result", [
                ("frame", _fmt(st["windid_frame"])),
                ("vibration lines", lines_html),
                ("alias peaks", (" / ".join(str(int(c)) for c in aliases) + " mode(s), per layer") if aliases
                 else "none"),
                ("message", _fmt(w.get("message"))),
                ("decision", _fmt(w.get("decision"))),
                ("best metric", _fmt(w.get("metric"), ".3f")),
                ("published", f"{_fmt(w.get('published'))} (version {_fmt(w.get('version'))})"),
                ("identify / design", f"{_fmt(w.get('identify_s'), '.2f')} s / {_fmt(w.get('design_s'), '.2f')} s"),
                ("frames used", _fmt(w.get("frames_used"))),
            ])
        self.status_div.text = self._status_html(st)

    def _status_html(self, st: dict) -> str:
        status = st["status"]
        fl, bench, state = status.get("fastloop", {}), status.get("bench", {}), st["state"]
        us = lambda d, key: f"{_fmt(d.get(key + '_p50'), '.0f')} / {_fmt(d.get(key + '_p99'), '.0f')}"  # noqa: E731
        fast = _table("Fast loop (status)", [
            ("frame rate", f"{_fmt(fl.get('frame_rate_hz'))} Hz"),
            ("frames / lost / skipped", f"{_fmt(fl.get('frames'))} / {_fmt(fl.get('frames_lost'))} / "
                                        f"{_fmt(fl.get('frames_skipped'))}"),
            ("step p50 / p99", f"{us(fl, 'step_us')} µs"),
            ("received → put p50 / p99", f"{us(fl, 'recv_to_publish_us')} µs"),
            ("decode / encode / put p99", f"{_fmt(fl.get('decode_us_p99'), '.0f')} / "
                                          f"{_fmt(fl.get('encode_us_p99'), '.0f')} / {_fmt(fl.get('put_us_p99'), '.0f')} µs"),
            ("loop", "closed" if state.get("loop_closed", fl.get("loop_closed")) else "OPEN"),
            ("gain / leak", f"{_fmt(state.get('gain', fl.get('gain')), '.3g')} / "
                            f"{_fmt(state.get('leak', fl.get('leak')), '.4g')}"),
            ("telemetry dropped", _fmt(state.get("telemetry_dropped", fl.get("telemetry_dropped")))),
            ("rejected", _fmt(fl.get("rejected") or {})),
            # what Zenoh refused the fast loop (links, ACL drops): docs/SECURITY.md
            ("refused by Zenoh", _fmt(fl.get("refused") or {})),
        ])
        counts = bench.get("counts") or {}
        bench_rows = [
            ("clock / rate", f"{_fmt(bench.get('clock'))} / {_fmt(bench.get('frame_rate_hz'))} Hz"),
            ("latency p50 / p99", f"{_fmt(bench.get('latency_us_p50'), '.0f')} / "
                                  f"{_fmt(bench.get('latency_us_p99'), '.0f')} µs"),
            ("in time / late / missing", f"{_fmt(counts.get('in_time'))} / {_fmt(counts.get('late'))} / "
                                         f"{_fmt(counts.get('missing'))}"),
            ("stale / overrun", f"{_fmt(counts.get('stale'))} / {_fmt(counts.get('overrun'))}"),
            ("clipped", _fmt(bench.get("clip_counts") or {})),
            ("rejected", _fmt(bench.get("rejected") or {})),
            ("refused by Zenoh", _fmt(bench.get("refused") or {})),
        ]
        lat = st["bench_latency_us"]
        if lat is not None and lat.size:
            good = lat[np.isfinite(lat)]
            if good.size:
                bench_rows.insert(2, ("last block p50 / max", f"{np.percentile(good, 50):.0f} / {good.max():.0f} µs"))
        others = [(name, f"{_fmt(s.get('state'))}, rejected {_fmt(s.get('rejected_total'))}"
                         f", refused {_fmt(s.get('refused_total'))}")
                  for name, s in sorted(status.items()) if name not in ("fastloop", "bench")]
        viewer = [("streams received", _fmt(st["received"]))]
        if st["rejected"]:
            viewer.append(("undecodable", _fmt(st["rejected"])))
        age = st["status_age_s"]
        viewer.append(("status age", f"{_fmt(age, '.1f')} s"))
        cell = "<td style='vertical-align:top;padding-right:24px'>{}</td>"
        return ("<table><tr>" + cell.format(fast) + cell.format(_table("Bench (status)", bench_rows))
                + cell.format(_table("Other services", others) + "<br>" + _table("Viewer", viewer))
                + "</tr></table>")


def make_document(feed: Feed):
    """The Bokeh application function: ``doc -> None`` (one :class:`Dashboard` per tab)."""

    def _make(doc) -> None:
        Dashboard(feed, doc)

    return _make
