"""The monitor's web server (Tornado): the page, its static files, and one JSON endpoint.

    GET /                  the page (tools/monitor_static/index.html)
    GET /static/<file>     its script, style and the vendored uPlot (no build step, nothing
                           fetched from the internet: every file is in this package)
    GET /api/data?since=N  `MonitorState.snapshot(N)`: samples newer than sequence number N
                           (header Server-Timing: cpu;dur=MS, the CPU time it took)

Every request must name the server in its Host header as the page does: the listen
address or a loopback name (localhost, 127.x.y.z, [::1]) with the port; with
--allow-non-loopback any IP address and this machine's own names too. Anything else gets
403: a page from another site whose name has been re-bound to 127.0.0.1 (DNS rebinding)
cannot read /api/data.

Why Tornado: one well-kept package with no dependencies of its own, an event loop and a
static-file handler (caching headers, safe paths) built in; the page polls a few times a
second, so plain HTTP is enough. The server runs on the calling thread's IOLoop; Zenoh's
callbacks write the `MonitorState` from their threads (it is locked).
"""
from __future__ import annotations

import json
import math
import time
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


_LOOPBACK_NAMES = ("localhost", "localhost.", "[::1]", "::1")


def host_allowed(header: str | None, host: str | None, port: int | None,
                 allow_any_ip: bool = False) -> bool:
    """Does the HTTP Host header `header` name this server (listening on host:port)?"""
    import ipaddress
    h = (header or "").strip().lower()
    name, sep, p = h.rpartition(":") if not h.endswith("]") else (h, "", "")
    if not sep:
        name, p = h, ""
    if port is not None and p != str(port) and not (p == "" and port == 80):
        return False
    if name in _LOOPBACK_NAMES or (host is not None and name == host.lower()):
        return True
    try:
        ip = ipaddress.ip_address(name.strip("[]"))
    except ValueError:
        if not allow_any_ip:
            return False
        import socket
        own = {socket.gethostname().lower(), socket.getfqdn().lower()}
        return name.rstrip(".") in own
    return ip.is_loopback or allow_any_ip


def make_app(state, host: str | None = None, port: int | None = None, allow_any_ip: bool = False):
    """The Tornado application serving `state` (a `tools.monitor.MonitorState`); requests
    whose Host header does not name host:port (see `host_allowed`) get 403 (port None:
    any port, for tests)."""
    import tornado.web

    class Checked(tornado.web.RequestHandler):
        def prepare(self) -> None:
            if not host_allowed(self.request.headers.get("Host"), host, port, allow_any_ip):
                raise tornado.web.HTTPError(403, "Host header does not name this monitor")

    class Static(tornado.web.StaticFileHandler):
        def prepare(self) -> None:
            Checked.prepare(self)

    class Data(Checked):
        def get(self) -> None:
            try:
                since = int(self.get_argument("since", "0"))
            except ValueError:
                raise tornado.web.HTTPError(400, "since must be an integer") from None
            c0 = time.thread_time()
            body = to_json(state.snapshot(max(0, since)))
            self.set_header("Content-Type", "application/json")
            self.set_header("Cache-Control", "no-store")
            # the server's CPU time for this answer (what the host's load does not change)
            self.set_header("Server-Timing", f"cpu;dur={(time.thread_time() - c0) * 1e3:.2f}")
            self.write(body)

    class Index(Checked):
        def get(self) -> None:
            self.set_header("Cache-Control", "no-store")
            self.write((STATIC / "index.html").read_bytes())

    class NoIcon(Checked):
        def get(self) -> None:
            self.set_status(204)

    return tornado.web.Application([
        (r"/", Index),
        (r"/favicon.ico", NoIcon),
        (r"/api/data", Data),
        (r"/static/(.*)", Static, {"path": str(STATIC)}),
    ], compress_response=True)


def serve(state, host: str, port: int, on_ready=None, allow_any_ip: bool = False) -> int:
    """Serve until SIGINT or SIGTERM; returns that signal's number."""
    import asyncio
    import signal

    async def main() -> None:
        app = make_app(state, host, port, allow_any_ip)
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
