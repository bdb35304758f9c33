"""`pfc serve ...` and the control/observation commands of a running system.

* ``pfc serve TARGET [--config FILE]`` runs one service in this process. The
  targets are the table :data:`SERVE_TARGETS`: each names a module exposing
  ``serve(cfg, args) -> int`` and the extra options it takes. Adding a service
  is one table entry (the module is imported only when that target runs).
* ``pfc swap {integrator,dc-lqg,pfc}``, ``pfc set gain|leak VALUE``,
  ``pfc loop open|close`` send a request to the fast loop and print its reply
  (applied, from which frame, or rejected and why); exit status 0 if applied, 1 if not.
* ``pfc status`` prints every service's state as reported over Zenoh.
* ``pfc tail STREAM`` prints one line per telemetry message.

Every command takes ``--config FILE`` to find the endpoints and the loop name.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import time
from dataclasses import dataclass, field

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
    """Add ``serve``, ``swap``, ``set``, ``loop``, ``status`` and ``tail`` to the ``pfc`` parser."""
    serve = subparsers.add_parser("serve", help="run one service of the real-time system")
    targets = serve.add_subparsers(dest="target", metavar="TARGET")
    for name, target in SERVE_TARGETS.items():
        p = targets.add_parser(name, help=target.help)
        _add_config(p)
        for flags, kwargs in target.options:
            p.add_argument(*flags, **kwargs)
        p.set_defaults(handler=_cmd_serve, serve_target=name)

    p = subparsers.add_parser("swap", help="switch the running controller (replies with the frame it took effect)")
    p.add_argument("controller", choices=["integrator", "dc-lqg", "pfc"])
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

    p = subparsers.add_parser("status", help="print every service's state as reported over Zenoh")
    _add_client_options(p)
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(handler=_cmd_status)

    p = subparsers.add_parser("tail", help="print live telemetry, one line per message")
    p.add_argument("stream", help="residual, pol, commands, timing, state, bench, ... or 'all'")
    p.add_argument("--count", "-n", type=int, default=0, help="stop after N messages (0: until interrupted)")
    _add_client_options(p)
    p.set_defaults(handler=_cmd_tail)


def _add_client_options(p: argparse.ArgumentParser) -> None:
    _add_config(p)
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the services (default 5)")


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
        from services.config import load_config

        self.cfg = load_config(args.config)
        self.keys = wire.Keys(self.cfg.zenoh.loop)
        self.timeout = float(args.timeout)
        self.transport = transport
        self.session = transport.open_session(self.cfg.zenoh, "cli", hub=False)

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


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict) and set(v) == {"dtype", "shape", "data"}:
        return f"<{v['dtype']} {tuple(v['shape'])}>"
    return json.dumps(v, default=str) if isinstance(v, (dict, list)) else str(v)


def _cmd_status(args) -> int:
    with _Client(args) as c:
        time.sleep(min(0.3, c.timeout))  # let the other peers' declarations reach us
        alive = c.transport.alive_services(c.session, c.keys, min(1.0, c.timeout))
        status = c.transport.get_status(c.session, c.keys, "*", c.timeout)
    if args.json:
        print(json.dumps({"alive": sorted(alive), "status": status}, default=str, indent=1))
        return 0
    print(f"loop {c.keys.loop}: alive {', '.join(sorted(alive)) or '(none)'}")
    for name in sorted(set(status) | alive):
        s = status.get(name)
        if s is None:
            print(f"  {name}: alive, no status reply")
            continue
        fields = {k: v for k, v in s.items() if k not in ("schema", "type", "service", "t_ns")}
        print(f"  {name}: " + ", ".join(f"{k}={_fmt(v)}" for k, v in fields.items()))
    return 0 if status else 1


def _cmd_tail(args) -> int:
    import threading

    import numpy as np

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
            parts += [f"{k}={_fmt(v)}" for k, v in m.fields.items()]
            for name, a in m.arrays.items():
                desc = f"{name}{list(a.shape)}"
                if a.dtype.kind in "fc" and a.size:
                    desc += f" rms={float(np.sqrt(np.mean(np.abs(a) ** 2))):.4g}"
                parts.append(desc)
            print(" ".join(parts), flush=True)
            count += 1
    return 0
