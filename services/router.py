"""`pfc router`: a Zenoh router inside a Python process.

A router topology (every process connects to one router, never to each
other) is what a deployment across hosts uses; the `eclipse/zenoh` container
plays that role in docker-compose.  This module gives the same topology on a
machine without the ``zenohd`` binary, e.g. for tests and for a laptop demo:
the Python binding can run a session in ``router`` mode, which forwards
samples, queries and liveliness tokens between its clients and peers.

The router carries no application logic and knows nothing of the wire format.
It is therefore not a :class:`services.transport.Service` (no loop name, keys,
status or liveliness token of its own, nothing to serve): like ``zenohd`` it is
one session in router mode, run by :func:`run_router` until a signal or its
duration ends.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from collections.abc import Sequence

__all__ = ["router_config", "run_router", "RouterError", "DEFAULT_LISTEN", "DEFAULT_LISTEN_OPEN"]

#: loopback only: listening on other hosts' networks is a decision (``--listen tls/0.0.0.0:7447``)
DEFAULT_LISTEN = "tls/127.0.0.1:7447"
#: the default of an unauthenticated router (``--no-auth``), loopback only too
DEFAULT_LISTEN_OPEN = "tcp/127.0.0.1:7447"


class RouterError(ValueError):
    """A router endpoint that cannot be used."""


def _check_endpoint(endpoint: str) -> str:
    # Zenoh's own parser fails late and cryptically ("invalid locator"); a
    # malformed command line should name the argument.
    proto, sep, addr = endpoint.partition("/")
    if not sep or proto not in {"tcp", "udp", "tls", "quic", "ws", "unixsock-stream"} or not addr:
        raise RouterError(
            f"router endpoint {endpoint!r} is not of the form PROTO/ADDRESS (e.g. tcp/127.0.0.1:7447)"
        )
    return endpoint


def router_config(listen: Sequence[str], connect: Sequence[str] = (), credentials_dir: str | None = None):
    """A ``zenoh.Config`` for a router listening on ``listen``.

    Parameters
    ----------
    listen : sequence of str
        Zenoh endpoints to listen on (``tcp/HOST:PORT``).
    connect : sequence of str
        Other routers to connect to (router meshes across sites); usually empty.
    credentials_dir : str, optional
        A credentials set (``pfc credentials DIR``): the router then admits only mutually
        authenticated TLS links (``tls/`` endpoints) of users of the set's dictionary and
        applies the system's access-control list (:mod:`services.security`). None: an
        open, unauthenticated router.

    Notes
    -----
    Multicast scouting is off: with explicit endpoints every participant is
    known, and scouting on a shared machine would pull in unrelated sessions
    (another test, another engineer's loop) that happen to share the default
    multicast group.
    """
    import zenoh

    listen = [_check_endpoint(e) for e in listen]
    connect = [_check_endpoint(e) for e in connect]
    if not listen:
        raise RouterError("a router needs at least one listen endpoint")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if credentials_dir is not None:
        from services import security

        plain = [e for e in list(listen) + list(connect) if not e.startswith(("tls/", "quic/"))]
        if plain:
            raise RouterError(f"an authenticated router links over TLS only; use tls/ endpoints, not {plain}")
        for path, value in security.router_security(credentials_dir).items():
            conf.insert_json5(path, json.dumps(value))
    # A router for a real-time loop must not buffer: the services set
    # express/priorities per publisher; nothing here overrides them.
    return conf


def run_router(
    listen: Sequence[str],
    connect: Sequence[str] = (),
    *,
    duration_s: float = 0.0,
    ready_stream=None,
    credentials_dir: str | None = None,
) -> int:
    """Run a router session until SIGINT/SIGTERM (or ``duration_s`` > 0 elapses).

    Prints one ``router ready`` line (with the session id and endpoints) on
    ``ready_stream`` (stdout by default) once it is listening, so a parent
    process can wait for it before starting clients.

    Returns
    -------
    int
        Process exit status (0 on a clean stop).
    """
    import zenoh

    conf = router_config(listen, connect, credentials_dir)
    stream = sys.stdout if ready_stream is None else ready_stream
    stop = threading.Event()

    def _on_signal(signum, _frame):  # noqa: ARG001 - signal handler signature
        stop.set()

    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, _on_signal)
    try:
        with zenoh.open(conf) as session:
            zid = str(session.info.zid())
            print(f"router ready zid={zid} listen={','.join(listen)}", file=stream, flush=True)
            deadline = time.monotonic() + duration_s if duration_s > 0 else None
            while not stop.is_set():
                timeout = 0.5 if deadline is None else max(0.0, min(0.5, deadline - time.monotonic()))
                if stop.wait(timeout):
                    break
                if deadline is not None and time.monotonic() >= deadline:
                    break
        print("router stopped", file=stream, flush=True)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
