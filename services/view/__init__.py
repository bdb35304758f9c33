"""`pfc view`: a live dashboard of a running loop, in the browser (Bokeh server).

* :mod:`services.view.feed` -- the Zenoh side (telemetry, status, control replies), no Bokeh;
* :mod:`services.view.page` -- one Bokeh document per browser tab, refreshed from the feed;
* :mod:`services.view.app` -- the process: lowest CPU priority, the Bokeh server, clean shutdown.

The viewer is fed only by Zenoh, so it attaches to any running system; see docs/VIEW.md.
"""
