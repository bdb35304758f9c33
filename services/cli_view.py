"""`pfc view`: the live dashboard of a running loop in the browser (see docs/VIEW.md).

The handler drops the process to ``SCHED_IDLE`` and caps the numerical thread
pools before numpy, Bokeh or Zenoh are imported, so the viewer never takes a
core from the fast loop.
"""

from __future__ import annotations

import argparse

__all__ = ["register"]


def register(subparsers) -> None:
    """Add ``view`` to the ``pfc`` parser."""
    p = subparsers.add_parser(
        "view",
        help="live dashboard of a running loop in the browser (Bokeh server, fed by Zenoh only)",
        description=(
            "Serve a live dashboard (RMS timeline with swaps, residual phase map, mirror shapes, "
            "per-mode temporal PSD with the frozen-flow peaks, wind ID, timing and counters, and "
            "controls for swap / gain / leak / open / close) of the loop a configuration or an "
            "endpoint points at. Runs at the lowest CPU priority (SCHED_IDLE)."
        ),
    )
    from services.cli_serve import add_endpoint_options

    p.add_argument("--config", "-c", default=None, help="TOML configuration giving the endpoints and loop name")
    add_endpoint_options(p)  # --connect / --loop (or PFC_CONNECT / PFC_LOOP), like every client command
    p.add_argument("--mode", choices=["peer", "client"], default=None,
                   help="Zenoh mode (replaces zenoh.mode; client for a router topology)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT", default=None,
                   help="peer mode: endpoint this viewer listens on so other peers reach it "
                        "(default zenoh.peer_listen, tcp/127.0.0.1:0; use tcp/0.0.0.0:0 for a remote system)")
    p.add_argument("--port", type=int, default=5006, help="HTTP port of the page (default 5006; 0: any free port)")
    p.add_argument("--address", default="127.0.0.1",
                   help="HTTP address to listen on (default 127.0.0.1; 0.0.0.0 to serve other machines)")
    p.add_argument("--allow-origin", action="append", metavar="HOST:PORT", default=None,
                   help="extra browser origin allowed to connect (when reached by another host name)")
    p.add_argument("--no-browser", action="store_true", help="do not open a browser (headless, for scripts)")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for a control reply (default 5)")
    p.add_argument("--normal-priority", action="store_true",
                   help="stay at normal CPU priority instead of SCHED_IDLE (a host that runs no loop, or a "
                        "test on a saturated machine, where an idle-priority viewer would barely run)")
    p.set_defaults(handler=_cmd_view)


def viewer_config(args: argparse.Namespace):
    """The configuration the viewer attaches with: the client commands' (``--config``, ``--connect``,
    ``--loop``, ``PFC_CONNECT``, ``PFC_LOOP``) with ``--mode`` and ``--listen`` applied."""
    from services.cli_serve import client_config

    cfg = client_config(args)
    z = {}
    if args.mode:
        z["mode"] = args.mode
    if args.listen:
        z["peer_listen"] = list(args.listen)
    if not z:
        return cfg
    zenoh = cfg.zenoh.model_validate({**cfg.zenoh.model_dump(), **z})
    return cfg.model_copy(update={"zenoh": zenoh})


def _cmd_view(args: argparse.Namespace) -> int:
    from services.view.app import idle_priority

    idle_priority(sched_idle=not args.normal_priority)  # first: before numpy, threads and the Zenoh session
    from services.view.app import run_view

    cfg = viewer_config(args)
    from services import scheduling

    scheduling.leave_loop_core(cfg.scheduling)  # a viewer beside the loop stays off its core, like the slow services
    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port must be in 0..65535, got {args.port}")
    return run_view(cfg, port=args.port, address=args.address, open_browser=not args.no_browser,
                    allow_origin=args.allow_origin, request_timeout_s=args.timeout)
