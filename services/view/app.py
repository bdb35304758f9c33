"""The viewer process: idle CPU priority, one :class:`~services.view.feed.Feed`, a Bokeh server.

The viewer must cost the fast loop nothing measurable: :func:`idle_priority` puts
the process in ``SCHED_IDLE`` (it runs only on a core nobody else wants) and
single-threaded numerics, and it must be called before numpy is imported and
before any thread or Zenoh session exists, because threads inherit the policy
and the BLAS pools read their environment once (``services.cli_view`` does it
first thing).
"""

from __future__ import annotations

import os
import threading
import webbrowser

__all__ = ["idle_priority", "run_view", "SINGLE_THREAD_ENV"]

#: thread pools of the numerical libraries, capped before numpy/numba are imported
SINGLE_THREAD_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


def idle_priority(sched_idle: bool = True) -> bool:
    """``SCHED_IDLE`` for this process (unless ``sched_idle`` is False) and one-thread numerics.

    Returns True if the process is now in ``SCHED_IDLE``.
    """
    for name in SINGLE_THREAD_ENV:
        os.environ.setdefault(name, "1")
    if not sched_idle:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        return True
    except (AttributeError, OSError):  # not Linux, or not allowed: a nice value is the next best
        try:
            os.nice(19)
        except OSError:
            pass
        return False


def run_view(cfg, *, port: int = 5006, address: str = "127.0.0.1", open_browser: bool = True,
             allow_origin: list[str] | None = None, request_timeout_s: float = 5.0) -> int:
    """Serve the dashboard of the loop ``cfg.zenoh`` points at until SIGINT/SIGTERM.

    Parameters
    ----------
    cfg : PfcConfig
        Endpoints and loop name (``cfg.zenoh``); nothing else is read.
    port, address : int, str
        Where the HTTP server listens (``address`` ``0.0.0.0`` to reach it from other machines).
    open_browser : bool
        Open the page in the default browser once the server listens.
    allow_origin : list of str, optional
        Extra ``host:port`` origins allowed to open the page's websocket (when
        the browser reaches the viewer by another name than localhost).
    request_timeout_s : float
        Seconds to wait for the fast loop's reply to a control request.
    """
    from bokeh.application import Application
    from bokeh.application.handlers.function import FunctionHandler
    from bokeh.server.server import Server
    from tornado.ioloop import PeriodicCallback

    from services import transport
    from services.view.feed import Feed
    from services.view.page import make_document

    log = transport.get_logger("view")
    stop = threading.Event()
    transport.install_stop_signals(stop)
    origins = [f"localhost:{port}", f"127.0.0.1:{port}"] + list(allow_origin or [])
    feed = Feed(cfg, request_timeout_s=request_timeout_s)
    server = None
    try:
        server = Server({"/": Application(FunctionHandler(make_document(feed)))}, port=port, address=address,
                        allow_websocket_origin=origins, num_procs=1)
        server.start()
        url = f"http://{'localhost' if address in ('127.0.0.1', '0.0.0.0') else address}:{server.port}/"
        log.info("loop %s: dashboard on %s (SCHED_IDLE %s)", cfg.zenoh.loop, url,
                 "on" if os.sched_getscheduler(0) == getattr(os, "SCHED_IDLE", -1) else "off")
        print(f"pfc view: {url}", flush=True)
        if open_browser:
            server.io_loop.add_callback(lambda: webbrowser.open_new_tab(url))

        def _check_stop() -> None:
            if stop.is_set():
                server.io_loop.stop()

        PeriodicCallback(_check_stop, 100).start()
        server.io_loop.start()
        return 0
    finally:
        transport.arm_shutdown_watchdog()
        if server is not None:
            server.stop()
        feed.close()
        log.info("stopped")
