"""The monitor's web server (Tornado): the page, its static files, and one JSON endpoint.

    GET /                  the page (tools/monitor_static/index.html)
    GET /static/<file>     its script, style and the vendored uPlot (no build step, nothing
                           fetched from the internet: every file is in this package)
    GET /api/data?since=N  `MonitorState.snapshot(N)`: samples newer than sequence number N

Why Tornado: one well-kept package with no dependencies of its own, an event loop and a
static-file handler (caching headers, safe paths) built in; the page polls a few times a
second, so plain HTTP is enough. The server runs on the calling thread's IOLoop; Zenoh's
callbacks write the `MonitorState` from their threads (it is locked).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

STATIC = Path(__file__).resolve().parent / "monitor_static"


def _clean(o):
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    return o


def to_json(obj) -> str:
    """Strict JSON (the browser's JSON.parse refuses NaN): non-finite floats -> null."""
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False)
    except ValueError:
        return json.dumps(_clean(obj), separators=(",", ":"), allow_nan=False)


def make_app(state):
    """The Tornado application serving `state` (a `tools.monitor.MonitorState`)."""
    import tornado.web

    class Data(tornado.web.RequestHandler):
        def get(self) -> None:
            try:
                since = int(self.get_argument("since", "0"))
            except ValueError:
                raise tornado.web.HTTPError(400, "since must be an integer") from None
            self.set_header("Content-Type", "application/json")
            self.set_header("Cache-Control", "no-store")
            self.write(to_json(state.snapshot(max(0, since))))

    class Index(tornado.web.RequestHandler):
        def get(self) -> None:
            self.set_header("Cache-Control", "no-store")
            self.write((STATIC / "index.html").read_bytes())

    class NoIcon(tornado.web.RequestHandler):
        def get(self) -> None:
            self.set_status(204)

    return tornado.web.Application([
        (r"/", Index),
        (r"/favicon.ico", NoIcon),
        (r"/api/data", Data),
        (r"/static/(.*)", tornado.web.StaticFileHandler, {"path": str(STATIC)}),
    ], compress_response=True)


def serve(state, host: str, port: int, on_ready=None) -> int:
    """Serve until SIGINT or SIGTERM; returns that signal's number."""
    import asyncio
    import signal

    async def main() -> None:
        app = make_app(state)
        server = app.listen(port, address=host)
        stop = asyncio.Event()
        got: list[int] = []
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, lambda s=sig: (got.append(int(s)), stop.set()))
        if on_ready is not None:
            on_ready()
        await stop.wait()
        server.stop()
        return got[0]

    return asyncio.run(main())
