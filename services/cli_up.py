"""Subcommands for running the whole system: ``pfc up``, ``pfc router``, ``pfc credentials``.

Heavy imports (zenoh, numpy, the services) stay inside the handlers so that
``pfc --help`` is fast. Every service, ``pfc serve windid`` and ``pfc serve
recorder`` included, is started through the ``serve`` table of
:mod:`services.cli_serve` (each module's ``serve()``); ``pfc record`` is
:mod:`services.cli_record`.
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["register"]


def _cmd_router(args: argparse.Namespace) -> int:
    from services.router import DEFAULT_LISTEN, DEFAULT_LISTEN_OPEN, run_router

    if args.no_auth:
        listen = args.listen or [DEFAULT_LISTEN_OPEN]
        return run_router(listen, args.connect or (), duration_s=args.duration)
    if not args.credentials_dir:
        print("pfc router: authentication is on by default: give --credentials-dir DIR (a set made by "
              "`pfc credentials DIR --host NAME`), or --no-auth for an open router", file=sys.stderr)
        return 2
    listen = args.listen or [DEFAULT_LISTEN]
    return run_router(listen, args.connect or (), duration_s=args.duration, credentials_dir=args.credentials_dir)


def _cmd_credentials(args: argparse.Namespace) -> int:
    from services.security import write_credentials

    d = write_credentials(args.directory, args.host or (), overwrite=args.force)
    print(f"pfc credentials: wrote a CA, one identity per role and users.txt to {d} (mode 0600, directory 0700)")
    print(f"  router:   pfc router --listen tls/0.0.0.0:7447 --credentials-dir {d}   (or zenohd with "
          "configs/zenoh-router.json5 and this directory mounted at /run/secrets/pfc)")
    print(f"  services: [zenoh] credentials_dir = \"{d}\" (each runs as <dir>/<name>.json)")
    print(f"  clients:  --credentials {d}/operator.json (or observer.json), or PFC_CREDENTIALS=FILE")
    return 0


def _cmd_up(args: argparse.Namespace) -> int:
    import sys

    from services.up import PortInUse, run_up

    try:
        return run_up(
            config_path=args.config,
            duration_s=args.duration,
            record_path=args.record,
            quiet=args.quiet,
            status_interval_s=args.status_interval,
            port=args.port,
            loop=args.loop,
            log_dir=args.logs,
            view_args=_view_args(args),
        )
    except PortInUse as exc:
        print(f"pfc up: error: {exc}", file=sys.stderr)
        return 2


def _view_args(args: argparse.Namespace) -> list[str] | None:
    """``pfc view`` options of the dashboard child for ``pfc up --view``; None without ``--view``."""
    if not args.view:
        return None
    return ["--port", str(args.view_port)] + (["--no-browser"] if args.no_browser else [])


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``router``, ``credentials`` and ``up`` to the ``pfc`` dispatcher."""
    p = sub.add_parser(
        "router",
        help="run a Zenoh router session (router topology without the zenohd binary)",
        description="Run a Zenoh session in router mode until SIGINT/SIGTERM.",
    )
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on (repeatable; default tls/127.0.0.1:7447, with --no-auth "
             "tcp/127.0.0.1:7447: loopback only unless you say otherwise)",
    )
    p.add_argument("--credentials-dir", metavar="DIR", default=None,
                   help="credentials set (pfc credentials DIR): TLS with client certificates, user/password "
                        "and the system's access control")
    p.add_argument("--no-auth", action="store_true", help="an open, unauthenticated router (trusted networks only)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="another router to connect to")
    p.add_argument("--duration", type=float, default=0.0, metavar="S", help="stop after S seconds (0: run until interrupted)")
    p.set_defaults(handler=_cmd_router)

    p = sub.add_parser(
        "credentials",
        help="generate a credentials set (CA, one identity per role, users.txt) for a router topology",
        description="Generate a CA, a certificate, key and password per identity (bench, fastloop, telemetry, "
                    "windid, recorder, operator, observer, router) and the user/password dictionary. "
                    "`pfc up` makes its own set per run; this is for routers and hosts you deploy yourself.",
    )
    p.add_argument("directory", metavar="DIR", help="new directory (created mode 0700)")
    p.add_argument("--host", action="append", metavar="NAME",
                   help="host name or IP address the router is reached at (repeatable; e.g. router, rtc1.lab); "
                        "localhost and 127.0.0.1 are always included")
    p.add_argument("--force", action="store_true", help="overwrite the files of an existing set")
    p.set_defaults(handler=_cmd_credentials)

    p = sub.add_parser(
        "up",
        help="launch bench, fast loop and wind ID (and recorder) as processes and watch them",
        description=(
            "Launch the bench, the fast loop and the wind ID (plus the recorder with --record) as "
            "separate processes over an embedded Zenoh peer network, show a live status line and "
            "print a summary at the end."
        ),
    )
    p.add_argument("--config", default="configs/paper.toml", help="scenario TOML (default configs/paper.toml)")
    p.add_argument("--duration", type=float, default=30.0, metavar="S", help="seconds to run (0: until interrupted)")
    p.add_argument("--record", metavar="FILE", default=None, help="also run the recorder and write telemetry to FILE (HDF5)")
    p.add_argument("--quiet", action="store_true", help="no live status line, summary only")
    p.add_argument("--status-interval", type=float, default=0.5, metavar="S", help="status line refresh period")
    p.add_argument("--port", type=int, default=None, metavar="N",
                   help="hub port of this system (default: the config's zenoh.hub_listen if it sets one, else a "
                        "free port); a port in use stops pfc up before anything starts")
    p.add_argument("--loop", default=None, metavar="NAME",
                   help="loop name (key prefix pfc/NAME/; default: the config's zenoh.loop if it sets one, "
                        "else up-<pid>)")
    p.add_argument("--logs", default=None, metavar="DIR",
                   help="directory for the services' logs and the config they ran with (default: a new "
                        "pfc-up-* directory in the temporary directory; always kept)")
    p.add_argument("--view", action="store_true", help="also start the live dashboard (pfc view) and open it")
    p.add_argument("--view-port", type=int, default=5006, metavar="P", help="with --view: HTTP port (default 5006)")
    p.add_argument("--no-browser", action="store_true", help="with --view: serve the dashboard, open no browser")
    p.set_defaults(handler=_cmd_up)
