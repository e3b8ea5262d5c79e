"""``avatarmav view``: an exported avatar served on this machine only (127.0.0.1) and opened in the browser."""

from __future__ import annotations

import functools
import http.server
import signal
import sys
import webbrowser
from pathlib import Path


class QuietHandler(http.server.SimpleHTTPRequestHandler):
    """The folder's files, without a log line per request."""

    def log_message(self, *args) -> None:
        pass


def serve_folder(folder: Path, port: int, open_browser: bool, query: str = "") -> None:
    """Serve ``folder`` on 127.0.0.1 (``port`` 0: a free one) until Ctrl-C; print its page's address (with
    ``query``), and open it in the default browser with ``open_browser``."""
    handler = functools.partial(QuietHandler, directory=str(folder))
    with http.server.ThreadingHTTPServer(("127.0.0.1", port), handler) as server:
        url = f"http://127.0.0.1:{server.server_port}/index.html" + (f"?{query}" if query else "")
        print(f"serving the avatar at {url} (this machine only); Ctrl-C stops", flush=True)
        if open_browser:
            webbrowser.open(url)
        # Ctrl-C, or a stop from a process manager, ends it the same way, even where the shell that started it
        # ignores interrupts (a background job)
        for stop in (signal.SIGINT, signal.SIGTERM):
            signal.signal(stop, signal.default_int_handler)
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            print("stopped", file=sys.stderr)
