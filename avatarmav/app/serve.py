"""A page served on this machine only: ``avatarmav view``'s viewer, and the page the tests and benchmarks load in
a headless browser (browser.py). What it answers is stated in docs/safety.md ("The local server"):

- ``GET`` and ``HEAD`` of the files it was given, in memory, by their exact paths; any other path is 404, any
  other method 405 (``POST /report`` only where the caller takes reports);
- only requests for its own origin: a ``Host`` of ``127.0.0.1:PORT`` or ``localhost:PORT`` (a page of another
  site whose name was rebound to 127.0.0.1 sends its own name), no ``Origin`` of another origin, no cross-site
  fetch (``Sec-Fetch-Site``);
- with headers that keep its files its own: no sniffing, no caching, no embedding by another origin, and a
  content security policy under which the page fetches from its own origin only.
"""

from __future__ import annotations

import http.server
import signal
import sys
import webbrowser
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import PurePosixPath
from urllib.parse import urlsplit

HOST = "127.0.0.1"
CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".mjs": "text/javascript; charset=utf-8", ".json": "application/json", ".wasm": "application/wasm"}
HEADERS = {
    "X-Content-Type-Options": "nosniff",
    "Cache-Control": "no-store",
    "Cross-Origin-Resource-Policy": "same-origin",
    "Referrer-Policy": "no-referrer",
    # the page and mediapipe's wasm fetch their own files only; nothing frames the page
    "Content-Security-Policy": "connect-src 'self' blob: data:; frame-ancestors 'none'; base-uri 'none'; "
                               "form-action 'none'; object-src 'none'",
}
FETCH_SITES = (None, "same-origin", "none")  # "none": the user opened the address
# a report of the page's pixels and its live frames: tests/test_live.py's webcam run, 160 s at 0.8 s a step
# with a 512 px still and its face's square every 2nd step, posts 85 MB
MAX_POST_BYTES = 256 << 20
REQUEST_TIMEOUT_S = 30  # a connection that sends nothing holds a thread no longer


class PageHandler(http.server.BaseHTTPRequestHandler):
    """Answers as the module docstring says; quiet (no line per request)."""

    server: "PageServer"
    server_version, sys_version = "avatarmav", ""
    timeout = REQUEST_TIMEOUT_S

    def log_message(self, *args) -> None:
        pass

    def parse_request(self) -> bool:
        parsed = super().parse_request()
        if parsed and self.server.paths is not None:
            self.server.paths.append(self.path)
        return parsed

    def _send(self, status: int, body: bytes = b"", content_type: str = "text/plain; charset=utf-8",
              head: bool = False, extra: dict[str, str] | None = None) -> None:
        self.send_response(status)
        for name, value in {**HEADERS, "Content-Type": content_type, "Content-Length": str(len(body)),
                            **(extra or {})}.items():
            self.send_header(name, value)
        self.end_headers()
        if not head:
            self.wfile.write(body)

    def _foreign(self) -> bool:
        """Whether the request is not for this server's own origin (then refused, and True)."""
        if self.headers.get("Host") not in self.server.hosts:
            self._send(421, b"this server answers only to its own address\n")
        elif self.headers.get("Origin") not in (None, *self.server.origins) or \
                self.headers.get("Sec-Fetch-Site") not in FETCH_SITES:
            self._send(403, b"this server answers only its own pages\n")
        else:
            return False
        return True

    def do_GET(self, head: bool = False) -> None:
        if self._foreign():
            return
        path = urlsplit(self.path).path
        body = self.server.files.get(path)
        if body is None:
            self._send(404, b"not found\n", head=head)
        else:
            self._send(200, body, CONTENT_TYPES.get(PurePosixPath(path).suffix, "application/octet-stream"), head)

    def do_HEAD(self) -> None:
        self.do_GET(head=True)

    def do_POST(self) -> None:
        if self._foreign():
            return
        if self.server.on_report is None or urlsplit(self.path).path != "/report":
            self._refuse_method()
            return
        length = self.headers.get("Content-Length", "")
        if not length.isdigit() or int(length) > MAX_POST_BYTES:
            self._send(411 if not length.isdigit() else 413,
                       f"a report needs its length, at most {MAX_POST_BYTES >> 20} MB\n".encode())
            return
        self.server.on_report(self.rfile.read(int(length)))
        self._send(204)

    def _refuse_method(self) -> None:
        allowed = "GET, HEAD" + (", POST" if self.server.on_report else "")
        self._send(405, b"method not allowed\n", extra={"Allow": allowed})

    do_PUT = do_DELETE = do_PATCH = do_OPTIONS = do_TRACE = do_CONNECT = _refuse_method


class PageServer(http.server.ThreadingHTTPServer):
    """``files`` (path without the leading ``/`` -> bytes) on ``127.0.0.1:port`` (0: a free port).
    ``on_report``: called with the body of each ``POST /report``; None: no posts. ``paths``: a list that gets the
    path of every request (the tests')."""

    daemon_threads = True

    def __init__(self, files: dict[str, bytes], port: int = 0, on_report: Callable[[bytes], None] | None = None,
                 paths: list[str] | None = None):
        self.files = {f"/{name}": data for name, data in files.items()}
        self.on_report, self.paths = on_report, paths
        super().__init__((HOST, port), PageHandler)
        self.hosts = (f"{HOST}:{self.server_port}", f"localhost:{self.server_port}")
        self.origins = tuple(f"http://{host}" for host in self.hosts)

    def url(self, page: str = "index.html", query: str = "") -> str:
        return f"http://{HOST}:{self.server_port}/{page}" + (f"?{query}" if query else "")

    def handle_error(self, request, client_address) -> None:
        """A client that went away or sent what is not HTTP: its connection ends, nothing is printed."""


@contextmanager
def stopped_by_signals():
    """Ctrl-C, a stop from a process manager (SIGTERM) and a closed terminal (SIGHUP) all end the block as Ctrl-C
    does (KeyboardInterrupt), even where the shell that started it ignores interrupts (a background job)."""
    stops = [s for s in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None)) if s is not None]
    previous = {stop: signal.signal(stop, signal.default_int_handler) for stop in stops}
    try:
        yield
    finally:
        for stop, handler in previous.items():
            signal.signal(stop, handler)


def serve_page(files: dict[str, bytes], port: int, open_browser: bool, query: str = "") -> None:
    """Serve ``files`` on 127.0.0.1 until stopped (:func:`stopped_by_signals`); print the page's address (with
    ``query``), and open it in the default browser with ``open_browser``."""
    with PageServer(files, port) as server:
        url = server.url(query=query)
        print(f"serving the avatar at {url} (this machine only); Ctrl-C stops", flush=True)
        if open_browser:
            webbrowser.open(url)
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            print("stopped", file=sys.stderr)
