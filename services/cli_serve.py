"""`pfc serve ...` and the control/observation commands of a running system.

* ``pfc serve TARGET [--config FILE]`` runs one service in this process. The
  targets are the table :data:`SERVE_TARGETS`: each names a module exposing
  ``serve(cfg, args) -> int`` and the extra options it takes. Adding a service
  is one table entry (the module is imported only when that target runs).
* ``pfc swap {integrator,dc-lqg,pfc}``, ``pfc set gain|leak VALUE``,
  ``pfc loop open|close`` send a request to the fast loop and print its reply
  (applied, from which frame, or rejected and why); exit status 0 if applied, 1 if not.
* ``pfc status`` prints every service's state as reported over Zenoh, one
  aligned row per service (``--json``: the status maps; ``--service NAME``: a
  health check, exit status 1 unless NAME is alive and answers).
* ``pfc tail STREAM`` prints one line per telemetry message.

Every client command takes ``--config FILE`` to find the endpoints and the
loop name, and ``--connect ENDPOINT`` / ``--loop NAME`` (or the environment
variables ``PFC_CONNECT`` / ``PFC_LOOP``) to override them: `pfc up` prints
the values of the system it started. Order: option, environment, file.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from pfc_core.kinds import SWAPPABLE_KINDS

__all__ = ["register", "SERVE_TARGETS", "ServeTarget"]


@dataclass(frozen=True)
class ServeTarget:
    """One ``pfc serve`` target: ``module.serve(cfg, args)`` plus its own options."""

    module: str
    help: str
    options: tuple[tuple[tuple[str, ...], dict], ...] = field(default_factory=tuple)


_FRAMES = (("--frames",), dict(type=int, default=0, help="stop after N frames (0: run until interrupted)"))

#: name -> target. The wind-ID and recorder services plug in here too.
SERVE_TARGETS: dict[str, ServeTarget] = {
    "bench": ServeTarget(
        "services.bench_service",
        "the simulated bench: publishes slopes, applies DM commands (lockstep or free-running clock)",
        (
            _FRAMES,
            (("--clock",), dict(choices=["lockstep", "free"], default=None, help="override bench.clock")),
            (("--no-wait",), dict(action="store_true", help="start without waiting for the fast loop")),
            (("--wait-for",), dict(default=None, metavar="NAMES",
                                   help="comma-separated services to wait for before frame 0 (default: fastloop)")),
        ),
    ),
    "fastloop": ServeTarget(
        "services.fastloop_service",
        "the real-time loop: slopes -> FTR -> controller -> DM commands, telemetry, control requests",
    ),
    "windid": ServeTarget("services.windid_service", "wind identification: POL telemetry -> coefficient sets"),
    "recorder": ServeTarget(
        "services.recorder_service",
        "records telemetry streams to HDF5",
        (
            (("--output",), dict(metavar="FILE", default=None, help="start recording into FILE at once")),
            (("--frames",), dict(type=int, default=None, help="frames to record with --output (default: until stopped)")),
            (("--streams",), dict(nargs="+", default=None, metavar="STREAM",
                                  help="streams (default: recorder.streams; also wfs_slopes, dm_commands)")),
            (("--precision",), dict(choices=["single", "double"], default=None,
                                    help="float32/complex64 or float64/complex128 arrays (default: recorder.precision)")),
            (("--compression",), dict(choices=["none", "lzf", "gzip"], default=None,
                                      help="HDF5 chunk compression (default: recorder.compression)")),
        ),
    ),
}


def _add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", "-c", default=None, help="TOML configuration (default: built-in defaults)")


def register(subparsers) -> None:
    """Add ``serve``, ``swap``, ``set``, ``loop``, ``auto``, ``status`` and ``tail`` to the ``pfc`` parser."""
    serve = subparsers.add_parser("serve", help="run one service of the real-time system")
    targets = serve.add_subparsers(dest="target", metavar="TARGET")
    for name, target in SERVE_TARGETS.items():
        p = targets.add_parser(name, help=target.help)
        _add_config(p)
        for flags, kwargs in target.options:
            p.add_argument(*flags, **kwargs)
        p.set_defaults(handler=_cmd_serve, serve_target=name)

    p = subparsers.add_parser("swap", help="switch the running controller (replies with the frame it took effect)")
    p.add_argument("controller", choices=SWAPPABLE_KINDS)
    _add_client_options(p)
    p.set_defaults(handler=_cmd_swap)

    p = subparsers.add_parser("set", help="change an integrator parameter of the running loop")
    p.add_argument("parameter", choices=["gain", "leak"])
    p.add_argument("value", type=float)
    _add_client_options(p)
    p.set_defaults(handler=_cmd_set)

    p = subparsers.add_parser("loop", help="open or close the running loop")
    p.add_argument("state", choices=["open", "close"])
    _add_client_options(p)
    p.set_defaults(handler=_cmd_loop)

    p = subparsers.add_parser("auto", help="let the wind ID's coefficient sets drive the loop (on) or pin it (off)")
    p.add_argument("state", choices=["on", "off"],
                   help="on: the wind ID's sets go in as they come; off: keep the running controller (a manual "
                        "swap also pins it) and only keep the wind ID's sets for `pfc swap`")
    _add_client_options(p)
    p.set_defaults(handler=_cmd_auto)

    p = subparsers.add_parser("status", help="print every service's state as reported over Zenoh")
    _add_client_options(p)
    p.add_argument("--json", action="store_true", help="machine-readable output (the status maps as sent)")
    p.add_argument("--service", default=None, metavar="NAME",
                   help="only this service; exit 1 unless it is alive and answers (a health check)")
    p.set_defaults(handler=_cmd_status)

    p = subparsers.add_parser("tail", help="print live telemetry, one line per message")
    p.add_argument("stream", help="residual, pol, commands, timing, state, bench, ... or 'all'")
    p.add_argument("--count", "-n", type=int, default=0, help="stop after N messages (0: until interrupted)")
    _add_client_options(p)
    p.set_defaults(handler=_cmd_tail)


def add_endpoint_options(p: argparse.ArgumentParser) -> None:
    """``--connect`` and ``--loop`` of a client command (see :func:`client_config`)."""
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; "
                        "default: $PFC_CONNECT, comma-separated, else the config's zenoh.connect)")
    p.add_argument("--loop", default=None, metavar="NAME",
                   help="loop name (default: $PFC_LOOP, else the config's zenoh.loop)")
    p.add_argument("--credentials", default=None, metavar="FILE",
                   help="this client's identity file, e.g. operator.json or observer.json of the set `pfc up` "
                        "writes (default: $PFC_CREDENTIALS, else the config's zenoh.credentials)")


def _add_client_options(p: argparse.ArgumentParser) -> None:
    _add_config(p)
    add_endpoint_options(p)
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the services (default 5)")


def client_config(args):
    """The configuration of a client command: ``--config`` with ``--connect``/``--loop`` (or
    ``PFC_CONNECT``/``PFC_LOOP``) applied; validated like a file (a bad loop name is an error)."""
    from pydantic import ValidationError

    from services.config import ConfigError, PfcConfig, load_config

    cfg = load_config(getattr(args, "config", None))
    connect = getattr(args, "connect", None)
    if not connect and os.environ.get("PFC_CONNECT", "").strip():
        connect = [e.strip() for e in os.environ["PFC_CONNECT"].split(",") if e.strip()]
    loop = getattr(args, "loop", None) or os.environ.get("PFC_LOOP", "").strip() or None
    credentials = getattr(args, "credentials", None) or os.environ.get("PFC_CREDENTIALS", "").strip() or None
    update: dict = {}
    if credentials:
        update["credentials"] = str(Path(credentials).expanduser().resolve())
    if connect:
        update["connect"] = list(connect)
    if loop:
        update["loop"] = loop
    if not update:
        return cfg
    data = cfg.model_dump()
    data["zenoh"] = {**data["zenoh"], **update}
    try:
        return PfcConfig.model_validate(data)
    except ValidationError as exc:
        bad = "; ".join(f"zenoh.{e['loc'][-1]}: {e['msg']}" for e in exc.errors())
        raise ConfigError(f"--connect/--loop/--credentials (or PFC_CONNECT/PFC_LOOP/PFC_CREDENTIALS): {bad}") from None


# --------------------------------------------------------------------------- serve
#: Thread pools of the numerical libraries, set before numpy is imported in a service.
_SINGLE_THREADED = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _single_threaded_numerics() -> None:
    """One BLAS/OpenMP thread per service process unless the user set otherwise.

    On a 2-core machine a multi-threaded OpenBLAS in the fast loop, the bench
    and the wind ID means busy-waiting worker threads fighting the loop and
    Zenoh's I/O threads for the cores; a 16 x 1296 mat-vec gains nothing from
    a second thread. It only works if numpy is not imported yet (it is not:
    the CLI keeps heavy imports inside the handlers).
    """
    for name in _SINGLE_THREADED:
        os.environ.setdefault(name, "1")


def _cmd_serve(args) -> int:
    _single_threaded_numerics()
    from services.config import load_config

    cfg = load_config(args.config)
    target = SERVE_TARGETS[args.serve_target]
    if cfg.zenoh.auth == "on":
        # the service's credentials are checked before it builds anything it would have to tear down
        from services import transport

        transport.zenoh_config(cfg.zenoh, args.serve_target)
    try:
        module = importlib.import_module(target.module)
    except ModuleNotFoundError as exc:
        if exc.name == target.module:
            print(f"pfc: error: service {args.serve_target!r} is not available ({target.module} missing)", file=sys.stderr)
            return 2
        raise
    return int(module.serve(cfg, args) or 0)


# --------------------------------------------------------------------------- clients
class _Client:
    """A short-lived peer session for one command (always closed)."""

    def __init__(self, args):
        from services import transport, wire

        self.cfg = client_config(args)
        self.keys = wire.Keys(self.cfg.zenoh.loop)
        self.timeout = float(args.timeout)
        self.transport = transport
        self.session = transport.open_session(self.cfg.zenoh, "cli", hub=False)
        if self.cfg.zenoh.auth == "on":
            # a refused link is silent in Zenoh: say so here rather than "nobody alive"
            try:
                transport.require_link(self.session, self.cfg.zenoh, self.timeout)
            except transport.TransportError as exc:
                self.session.close()
                print(f"pfc: {exc}", file=sys.stderr)
                raise SystemExit(1) from None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.session.close()

    def wait_for(self, service: str) -> bool:
        return self.transport.wait_for_alive(self.session, self.keys, [service], self.timeout)


def _request(args, req) -> int:
    from services.transport import TransportError

    with _Client(args) as c:
        if not c.wait_for("fastloop"):
            print(f"pfc: no fast loop alive on {c.keys.alive('fastloop')} within {c.timeout} s", file=sys.stderr)
            return 1
        try:
            reply = c.transport.request(c.session, c.keys, req, c.timeout)
        except TransportError as exc:
            print(f"pfc: {exc}", file=sys.stderr)
            return 1
    if reply.applied:
        where = f" from frame {reply.frame}" if reply.frame >= 0 else ""
        note = f" ({reply.reason})" if reply.reason else ""
        print(f"applied: {reply.request}{where}; controller {reply.controller}, coefficient version {reply.version}{note}")
        return 0
    print(f"rejected: {reply.request}: {reply.reason}")
    return 1


def _cmd_swap(args) -> int:
    from services import wire

    return _request(args, wire.ControllerRequest(controller=args.controller))


def _cmd_set(args) -> int:
    from services import wire

    return _request(args, wire.ValueRequest(type=args.parameter, value=args.value))


def _cmd_loop(args) -> int:
    from services import wire

    return _request(args, wire.LoopRequest(state=args.state))


def _cmd_auto(args) -> int:
    from services import wire

    return _request(args, wire.AutoRequest(state=args.state))


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict) and set(v) == {"dtype", "shape", "data"}:
        return f"<{v['dtype']} {tuple(v['shape'])}>"
    return json.dumps(v, default=str) if isinstance(v, (dict, list)) else str(v)


#: unit of a field or array from its name's suffix (the project names quantities with their unit)
_SUFFIX_UNITS = (("_nm", "nm"), ("_us", "us"), ("_ns", "ns"), ("_s", "s"), ("_hz", "Hz"))
#: arrays whose names carry no unit suffix
_ARRAY_UNITS = {"woofer": "nm", "tweeter": "nm", "tip_tilt": "nm/subap", "modes": "nm", "slopes": "nm/subap"}


def unit_of(name: str) -> str:
    """Unit of a telemetry field or array named ``name`` ("" for counts, flags and ratios)."""
    if name in _ARRAY_UNITS:
        return _ARRAY_UNITS[name]
    for suffix, unit in _SUFFIX_UNITS:
        if name.endswith(suffix):
            return unit
    return ""


def format_field(name: str, v) -> str:
    """``name=value unit`` (no unit for counts, flags and dimensionless values)."""
    unit = unit_of(name) if isinstance(v, (int, float)) and not isinstance(v, bool) else ""
    if name.startswith("t_") and name.endswith("_ns"):
        return f"{name}={v}"  # a timestamp, not a quantity
    return f"{name}={_fmt(v)}" + (f" {unit}" if unit else "")


def format_array(name: str, a) -> str:
    """``name[shape]`` and, for float data, its RMS with its unit.

    Fourier ``modes`` (unnormalised rfft2 half plane) are summarised by the
    RMS of the map they stand for (Parseval, piston excluded), in nm.
    """
    import numpy as np

    desc = f"{name}{list(a.shape)}"
    if a.dtype.kind not in "fc" or not a.size:
        return desc
    if name == "modes" and a.ndim >= 2 and a.shape[-1] == a.shape[-2] // 2 + 1:
        from pfc_core.fourier import FourierGrid

        rms = float(np.sqrt(np.mean(FourierGrid(a.shape[-2]).rms_from_modes(a) ** 2)))
        return f"{desc} grid_rms={rms:.4g} nm"
    unit = unit_of(name)
    rms = float(np.sqrt(np.mean(np.abs(a) ** 2)))
    return f"{desc} rms={rms:.4g}" + (f" {unit}" if unit else "")


def _num(v, spec: str, unit: str = "") -> str:
    return "-" if not isinstance(v, (int, float)) or isinstance(v, bool) else f"{v:{spec}}{unit}"


def _status_row(name: str, s: dict | None) -> list[str]:
    """``service, state, frame, rate, controller, counters`` of one service's status map."""
    if s is None:
        return [name, "alive", "-", "-", "-", "no status reply"]
    if "error" in s and len(s) == 1:
        return [name, "error", "-", "-", "-", str(s["error"])[:60]]
    ctl = "-"
    if s.get("controller"):
        ctl = f"{s['controller']} v{s.get('version', '?')}"
    elif s.get("controller_in_force"):
        ctl = f"{s['controller_in_force']} v{s.get('version_in_force', '?')}"
    c: list[str] = []
    if name == "bench":
        n = s.get("counts") or {}
        c += [f"{s.get('clock', '?')} clock", f"in time {n.get('in_time', 0)}", f"late {n.get('late', 0)}",
              f"missing {n.get('missing', 0)}", f"latency p50 {_num(s.get('latency_us_p50'), '.0f', ' us')}"]
    elif name == "fastloop":
        c += [f"loop {'closed' if s.get('loop_closed', True) else 'OPEN'}", f"frames {s.get('frames', 0)}",
              f"lost {s.get('frames_lost', 0)}", f"step p50 {_num(s.get('step_us_p50'), '.0f', ' us')}",
              f"swaps {s.get('swaps_total', 0)}", f"gain {_num(s.get('gain'), '.3g')}"]
    elif name == "windid":
        c += [f"identifications {s.get('identifications', 0)}",
              f"buffer {s.get('buffer_frames', 0)}/{s.get('buffer_capacity', 0)} frames",
              f"every {_num(s.get('interval_s'), 'g', ' s')}", "busy" if s.get("busy") else "idle"]
        if s.get("last_error"):
            c.append(f"error: {str(s['last_error'])[:40]}")
    elif name == "recorder":
        rec = s.get("recording") or {}
        c += [f"recording {rec.get('path', '?')}" if rec else "idle",
              f"completed {s.get('recordings_completed', 0)}"]
        dropped = sum(int(v.get("dropped", 0)) for v in (s.get("streams") or {}).values())
        c.append(f"dropped {dropped} msgs")
    if s.get("rejected_total"):
        c.append(f"rejected {s['rejected_total']} msgs")
    if s.get("refused_total"):  # what Zenoh refused before the service saw it (services/refusals.py)
        c.append(f"REFUSED {s['refused_total']} ({', '.join(f'{k} {v}' for k, v in sorted((s.get('refused') or {}).items()))})")
    rt = str(s.get("realtime", "off"))
    if rt != "off":  # the frame path's scheduling: "fifo", or why it is not
        if rt == "fifo":
            c.append("SCHED_FIFO" + (f" on CPU {s['cpu']}" if s.get("cpu") is not None else ""))
        else:
            c.append(f"NOT real-time ({rt[:60]})")
    c.append(f"up {_num(s.get('uptime_s'), '.0f', ' s')}")
    return [name, str(s.get("state", "?")), str(s.get("frame", "-")),
            _num(s.get("frame_rate_hz"), ".0f", " Hz"), ctl, ", ".join(c)]


def format_status_table(alive: set[str], status: dict[str, dict]) -> list[str]:
    """`pfc status` as aligned lines: a header, then one row per service."""
    rows = [["SERVICE", "STATE", "FRAME", "RATE", "CONTROLLER", "COUNTERS"]]
    for name in sorted(set(status) | alive):
        rows.append(_status_row(name, status.get(name)))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]) - 1)]
    return ["  ".join(cell.ljust(w) for cell, w in zip(r[:-1], widths)) + "  " + r[-1] for r in rows]


def _cmd_status(args) -> int:
    with _Client(args) as c:
        if args.service:
            # a health check: one service, alive and answering, or exit 1
            ok = c.wait_for(args.service)
            status = c.transport.get_status(c.session, c.keys, args.service, c.timeout) if ok else {}
            alive = {args.service} if ok else set()
        else:
            time.sleep(min(0.3, c.timeout))  # let the other peers' declarations reach us
            alive = c.transport.alive_services(c.session, c.keys, min(1.0, c.timeout))
            status = c.transport.get_status(c.session, c.keys, "*", c.timeout)
    healthy = bool(status) and (not args.service or (
        args.service in status and "error" not in status[args.service]
        and status[args.service].get("state") not in ("stopping", "stopped")))
    if args.json:
        print(json.dumps({"alive": sorted(alive), "status": status}, default=str, indent=1))
        return 0 if healthy else 1
    print(f"loop {c.keys.loop}: alive {', '.join(sorted(alive)) or '(none)'}")
    if status or alive:
        for line in format_status_table(alive, status):
            print("  " + line)
    return 0 if healthy else 1


def _cmd_tail(args) -> int:
    import threading

    from services import transport, wire

    with _Client(args) as c:
        key = c.keys.telemetry_all if args.stream == "all" else c.keys.telemetry(args.stream)
        sub = transport.ring_subscriber(c.session, key, capacity=256)
        stop = threading.Event()
        transport.install_stop_signals(stop)
        count = 0
        while not stop.is_set() and (args.count <= 0 or count < args.count):
            sample = sub.try_recv()
            if sample is None:
                stop.wait(0.002)
                continue
            try:
                m = wire.decode_telemetry(sample.payload)
            except wire.WireError as exc:
                print(f"{sample.key_expr}: undecodable: {exc}", flush=True)
                continue
            parts = [f"{m.stream}", f"frame={m.frame}", f"controller={m.controller}", f"version={m.version}"]
            parts += [format_field(k, v) for k, v in m.fields.items()]
            parts += [format_array(name, a) for name, a in m.arrays.items()]
            print(" ".join(parts), flush=True)
            count += 1
    return 0
