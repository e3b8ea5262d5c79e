"""The viewer page in a headless browser, for the tests and the benchmarks: Debian's Chromium with its software
WebGL2 (SwiftShader) loads an export served on 127.0.0.1, draws one view (``?report=1``, see
use/web/index.html) and posts what it drew back to the server. A video file can stand in for the webcam
(Chromium's fake camera plays a .y4m in a loop, core/video.py's ``write_y4m``)."""

from __future__ import annotations

import http.server
import json
import queue
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                  "--no-first-run", "--disable-extensions")


def chromium() -> str | None:
    """The path of Debian's ``chromium``, or None."""
    return shutil.which("chromium")


def page_report(folder: Path, query: str, timeout: float = 300.0, camera: Path | None = None) -> tuple[dict, list[str]]:
    """What the page ``folder/index.html?query&report=1`` posts (``width``, ``height``, base64 ``rgba`` rows from
    the top, ``errors``, ``resources``, ``ms_per_frame``, with ``&live`` the ``live`` frames), and every path the
    server was asked for; ``camera``: a .y4m the page's webcam shows."""
    reports, paths = queue.Queue(), []

    class Handler(http.server.SimpleHTTPRequestHandler):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, directory=str(folder), **kwargs)

        def do_POST(self):
            reports.put(json.loads(self.rfile.read(int(self.headers["Content-Length"]))))
            self.send_response(204)
            self.end_headers()

        def log_message(self, *args):
            paths.append(self.path)

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_port}/index.html?{query}&report=1"
    with tempfile.TemporaryDirectory(prefix="avatarmav-chromium-") as profile:
        fake = [] if camera is None else ["--use-fake-device-for-media-stream", "--use-fake-ui-for-media-stream",
                                          f"--use-file-for-fake-video-capture={camera}"]
        browser = subprocess.Popen([chromium(), *CHROMIUM_FLAGS, *fake, f"--user-data-dir={profile}", url],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            return reports.get(timeout=timeout), paths
        finally:
            browser.kill()
            browser.wait()
            server.shutdown()
            server.server_close()
