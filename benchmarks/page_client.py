"""A page of ``pfc view`` attached without a browser: what a remote browser tab asks of the viewer.

Bokeh builds a page's document, and runs its refresh callbacks, only for a connected session.
This opens one with ``bokeh.client`` (the same websocket protocol a browser tab speaks), applies
every update the viewer pushes, and prints how many it got, every 5 s::

    python benchmarks/page_client.py http://localhost:5006/

It runs at ``SCHED_IDLE``: it stands in for a browser on another host, so its own CPU should not
be charged to the viewer. benchmarks/loop_latency.py attaches it to the dashboard it runs.
"""

from __future__ import annotations

import os
import sys
import threading
import time


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    url = argv[0] if argv else "http://localhost:5006/"
    if hasattr(os, "SCHED_IDLE"):
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    from bokeh.client import pull_session

    session = pull_session(url=url)
    changes = [0]
    session.document.on_change(lambda event: changes.__setitem__(0, changes[0] + 1))
    t0 = time.monotonic()

    def report() -> None:
        while True:
            time.sleep(5.0)
            print(f"page changes {changes[0]} in {time.monotonic() - t0:.1f} s", flush=True)

    threading.Thread(target=report, daemon=True).start()
    # Bokeh 3 keeps the blocking receive loop for tests and tools only (ClientSession._loop_until_closed):
    # it is what this is, a stand-in for a browser tab
    # Its receive coroutine calls itself once per message: a long run goes past Python's default depth
    sys.setrecursionlimit(200_000)
    session._loop_until_closed()
    return 0


if __name__ == "__main__":
    sys.exit(main())
