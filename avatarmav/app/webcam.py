"""mediapipe's face mesh for the web, which live driving in the viewer page runs (use/web/live.js): fetched once
from the npm registry into a local folder, checked against the registry's published hash, and served beside the
page by ``avatarmav view RUN --webcam``; nothing is fetched when the page runs (docs/export-format.md).

The package (Apache-2.0) ships its wasm and its model inside; only the files the page loads are kept.
"""

from __future__ import annotations

import base64
import hashlib
import io
import os
import shutil
import tarfile
import tempfile
import urllib.request
from pathlib import Path

from ..core.errors import AvatarMavError
from ..core.fileio import read_file

PACKAGE = "@mediapipe/face_mesh"
# Not the newest (0.4.1657299874): its wasm aborts in Chromium with software WebGL (tests/test_live.py), this one
# runs there and on GPUs.
VERSION = "0.4.1633559619"
TARBALL_URL = f"https://registry.npmjs.org/{PACKAGE}/-/face_mesh-{VERSION}.tgz"
# the registry's dist.integrity of that version (`npm view @mediapipe/face_mesh@VERSION dist.integrity`)
INTEGRITY = "sha512-Vc8cdjxS5+O2gnjWH9KncYpUCVXT0h714KlWAsyqJvJbIgUJBqpppbIx8yWcAzBDxm/5cYSuBI5p5ySIPxzcEg=="
FILES = (  # what face_mesh.js loads (the SIMD build where the browser has SIMD, else the plain one)
    "face_mesh.js", "face_mesh.binarypb", "face_mesh_solution_packed_assets.data",
    "face_mesh_solution_packed_assets_loader.js", "face_mesh_solution_simd_wasm_bin.js",
    "face_mesh_solution_simd_wasm_bin.wasm", "face_mesh_solution_wasm_bin.js", "face_mesh_solution_wasm_bin.wasm",
)
ENV_FOLDER = "AVATARMAV_FACE_MESH"  # where the files are, instead of the default folder
MAX_TARBALL_BYTES = 64 << 20


class WebcamAssetsError(AvatarMavError):
    """The face mesh for the web is missing, or what was given is not that package."""


def assets_folder() -> Path:
    """``$AVATARMAV_FACE_MESH``, else ``~/.cache/avatarmav/face_mesh-VERSION``."""
    if os.environ.get(ENV_FOLDER):
        return Path(os.environ[ENV_FOLDER])
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "avatarmav" / f"face_mesh-{VERSION}"


def installed() -> Path | None:
    """The folder holding every file of the face mesh, or None."""
    folder = assets_folder()
    return folder if all((folder / name).is_file() for name in FILES) else None


def require_assets() -> Path:
    """The installed face mesh's folder; a one-line error saying how to get it when it is missing."""
    folder = installed()
    if folder is None:
        raise WebcamAssetsError(f"live driving needs mediapipe's face mesh for the web ({PACKAGE} {VERSION}, about "
                                f"16 MB) in {assets_folder()}: run `avatarmav get-face-mesh` once (it fetches the "
                                "package from the npm registry), or `avatarmav get-face-mesh --from FILE.tgz` with "
                                "the package's tarball")
    return folder


def install(tarball: Path | None = None, progress: bool = True) -> Path:
    """Put the face mesh's files into :func:`assets_folder` from the npm registry, or from ``tarball`` (the
    package's .tgz, `npm pack @mediapipe/face_mesh@VERSION`); checked against :data:`INTEGRITY` either way."""
    data = read_file(tarball, WebcamAssetsError, max_bytes=MAX_TARBALL_BYTES) if tarball else _download(progress)
    digest = "sha512-" + base64.b64encode(hashlib.sha512(data).digest()).decode("ascii")
    if digest != INTEGRITY:
        raise WebcamAssetsError(f"{tarball or TARBALL_URL} is not {PACKAGE} {VERSION}: its sha512 differs from the "
                                "registry's")
    folder = assets_folder()
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=folder.parent, prefix=".face_mesh-"))
    try:
        with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as archive:
            for name in FILES:  # by name only: nothing else in the archive is written anywhere
                (tmp / name).write_bytes(archive.extractfile(archive.getmember(f"package/{name}")).read())
        if folder.exists():
            shutil.rmtree(folder)
        os.replace(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


def _download(progress: bool) -> bytes:
    if progress:
        print(f"fetching {TARBALL_URL}", flush=True)
    try:
        with urllib.request.urlopen(TARBALL_URL, timeout=60) as response:
            return response.read(MAX_TARBALL_BYTES + 1)
    except OSError as exc:
        raise WebcamAssetsError(f"cannot fetch {TARBALL_URL} ({exc}); fetch it elsewhere (`npm pack "
                                f"{PACKAGE}@{VERSION}`) and run `avatarmav get-face-mesh --from FILE.tgz`") from None
