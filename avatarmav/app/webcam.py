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
import tarfile
import urllib.request
from pathlib import Path

from ..core.errors import AvatarMavError
from ..core.fileio import FolderKind, atomic_folder, check_output_folder, read_file

PACKAGE = "@mediapipe/face_mesh"
# Not the newest (0.4.1657299874): its wasm aborts in Chromium with software WebGL (tests/test_live.py), this one
# runs there and on GPUs.
VERSION = "0.4.1633559619"
TARBALL_URL = f"https://registry.npmjs.org/{PACKAGE}/-/face_mesh-{VERSION}.tgz"
# the registry's dist.integrity of that version (`npm view @mediapipe/face_mesh@VERSION dist.integrity`)
INTEGRITY = "sha512-Vc8cdjxS5+O2gnjWH9KncYpUCVXT0h714KlWAsyqJvJbIgUJBqpppbIx8yWcAzBDxm/5cYSuBI5p5ySIPxzcEg=="
# What face_mesh.js loads (the SIMD build where the browser has SIMD, else the plain one), with the SHA-256 of
# each file of that version's tarball: the cache is checked against them whenever it is served.
FILES = {
    "face_mesh.js": "5db8555ac80ca2ad7366fbb3ea53c0d0959609fc9abb7b8be37a74ec1ac4ba9c",
    "face_mesh.binarypb": "139546bf05aebb33e2611b6b945f3a1629c316ca924e33cec1547c85ddef9f53",
    "face_mesh_solution_packed_assets.data": "dbe5905c582c0462cdaea17e7e6ecea92edaa8cccc515c5e2e7291f2cbb5fb99",
    "face_mesh_solution_packed_assets_loader.js": "e5de8685b299184813f7cec668e499023937ae521b70f60cd0fc4832930446e0",
    "face_mesh_solution_simd_wasm_bin.js": "ca291877afb9c13308cf6be42f23cd39f1adf0036bb63ecad2ce16073bcf07c7",
    "face_mesh_solution_simd_wasm_bin.wasm": "fb9e9cfe8b83a914e40eab2efd3b0d92a61f82a7c968589f223ab2a7e331d314",
    "face_mesh_solution_wasm_bin.js": "0a532ae8450e7e5f2788cc92ad190210f721446d3fd9cb259fdda958e66102c1",
    "face_mesh_solution_wasm_bin.wasm": "54522fa25c505bf094242f969b4e4919125eb0dadccb568f2af171bbd65865f9",
}
FACE_MESH_FOLDER = FolderKind("face-mesh", tuple(FILES))
ENV_FOLDER = "AVATARMAV_FACE_MESH"  # where the files are, instead of the default folder
MAX_TARBALL_BYTES = 64 << 20
MAX_FILE_BYTES = 16 << 20


class WebcamAssetsError(AvatarMavError):
    """The face mesh for the web is missing, or what was given is not that package."""


def assets_folder() -> Path:
    """``$AVATARMAV_FACE_MESH``, else ``~/.cache/avatarmav/face_mesh-VERSION`` (absolute, links kept)."""
    if os.environ.get(ENV_FOLDER):
        return Path(os.path.abspath(os.environ[ENV_FOLDER]))
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return Path(os.path.abspath(cache / "avatarmav" / f"face_mesh-{VERSION}"))


def load_assets() -> dict[str, bytes]:
    """The face mesh's files by name, each read from :func:`assets_folder` (regular files, no links) and
    checked against its SHA-256; a one-line error saying how to get them when one is missing or not the
    package's."""
    folder = assets_folder()
    files = {}
    for name, digest in FILES.items():
        try:
            data = read_file(folder / name, WebcamAssetsError, max_bytes=MAX_FILE_BYTES)
        except WebcamAssetsError as exc:
            raise WebcamAssetsError(f"live driving needs mediapipe's face mesh for the web ({PACKAGE} {VERSION}, "
                                    f"about 16 MB) in {folder} ({exc}): run `avatarmav get-face-mesh` once (it "
                                    "fetches the package from the npm registry), or `avatarmav get-face-mesh --from "
                                    "FILE.tgz` with the package's tarball") from None
        if hashlib.sha256(data).hexdigest() != digest:
            raise WebcamAssetsError(f"{folder / name} is not the file of {PACKAGE} {VERSION} (its SHA-256 differs): "
                                    f"delete {folder} and run `avatarmav get-face-mesh` again")
        files[name] = data
    return files


def installed() -> Path | None:
    """The folder holding every file of the face mesh, checked (:func:`load_assets`), or None."""
    try:
        load_assets()
    except WebcamAssetsError:
        return None
    return assets_folder()


def install(tarball: Path | None = None, progress: bool = True) -> Path:
    """Put the face mesh's files into :func:`assets_folder` from the npm registry, or from ``tarball`` (the
    package's .tgz, `npm pack @mediapipe/face_mesh@VERSION`); checked against :data:`INTEGRITY` either way.

    The folder appears once complete, and replaces only a folder avatarmav installed there: a folder holding
    anything else is refused before anything is fetched (fileio.check_output_folder)."""
    folder = assets_folder()
    check_output_folder(folder, FACE_MESH_FOLDER, overwrite=True)
    data = read_file(tarball, WebcamAssetsError, max_bytes=MAX_TARBALL_BYTES, follow=True) if tarball else \
        _download(progress)
    digest = "sha512-" + base64.b64encode(hashlib.sha512(data).digest()).decode("ascii")
    if digest != INTEGRITY:
        raise WebcamAssetsError(f"{tarball or TARBALL_URL} is not {PACKAGE} {VERSION}: its sha512 differs from the "
                                "registry's")
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as archive:
        # by name only: nothing else in the archive is written anywhere
        files = {name: archive.extractfile(archive.getmember(f"package/{name}")).read() for name in FILES}
    with atomic_folder(folder, FACE_MESH_FOLDER, overwrite=True) as tmp:
        for name, content in files.items():
            (tmp / name).write_bytes(content)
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
