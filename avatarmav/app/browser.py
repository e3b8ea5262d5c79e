"""The viewer page in a headless browser, for the tests and the benchmarks: Debian's Chromium with its software
WebGL2 (SwiftShader) loads an export served on 127.0.0.1 (serve.py's server), draws one view (``?report=1``, see
use/web/index.html) and posts what it drew back to the server. A video file can stand in for the webcam
(Chromium's fake camera plays a .y4m in a loop, core/video.py's ``write_y4m``)."""

from __future__ import annotations

import json
import os
import queue
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

from ..core.errors import AvatarMavError
from ..core.fileio import read_file
from .serve import PageServer

CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                  "--no-first-run", "--disable-extensions")


def chromium() -> str | None:
    """The path of Debian's ``chromium``, or None."""
    return shutil.which("chromium")


def folder_files(folder: Path) -> dict[str, bytes]:
    """The regular files at the top of ``folder`` by name (links and other entries left out)."""
    return {entry.name: read_file(Path(entry.path), AvatarMavError) for entry in os.scandir(folder)
            if entry.is_file(follow_symlinks=False)}


def page_report(folder: Path, query: str, timeout: float = 300.0, camera: Path | None = None,
                assets: dict[str, bytes] | None = None) -> tuple[dict, list[str]]:
    """What the page ``folder/index.html?query&report=1`` posts (``width``, ``height``, base64 ``rgba`` rows from
    the top, ``errors``, ``resources``, ``ms_per_frame``, with ``&live`` the ``live`` frames), and every path the
    server was asked for; ``camera``: a .y4m the page's webcam shows; ``assets``: more files served beside
    the page, by path (webcam.webcam_files)."""
    reports, paths = queue.Queue(), []
    files = folder_files(folder) | (assets or {})
    server = PageServer(files, on_report=lambda body: reports.put(json.loads(body)), paths=paths)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = server.url(query=f"{query}&report=1")
    with tempfile.TemporaryDirectory(prefix="avatarmav-chromium-") as profile:
        fake = [] if camera is None else ["--use-fake-device-for-media-stream", "--use-fake-ui-for-media-stream",
                                          f"--use-file-for-fake-video-capture={camera}"]
        # its own temporary folders too (org.chromium.Chromium.*) inside the profile, which goes with it
        browser = subprocess.Popen([chromium(), *CHROMIUM_FLAGS, *fake, f"--user-data-dir={profile}", url],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                   env={**os.environ, "TMPDIR": profile})
        try:
            return reports.get(timeout=timeout), paths
        finally:
            browser.kill()
            browser.wait()
            server.shutdown()
            server.server_close()
