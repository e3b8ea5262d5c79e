"""What live driving in the viewer page runs (use/web/live.js, index.html): mediapipe's face mesh for the web
(landmarks) and its tasks for the web (the Face Landmarker, ARKit's blendshapes), fetched once from the npm
registry into local folders (core/pinned.py), checked file by file, and served beside the page by ``avatarmav
view RUN --webcam``; nothing is fetched when the page runs (docs/export-format.md).

The packages (Apache-2.0) ship their wasm inside; only the files the page loads are kept.
"""

from __future__ import annotations

from ..core.blendshapes import LANDMARKER_MODEL, MODEL_FILE
from ..core.pinned import PinnedFiles


def npm_package(name: str, version: str, sha256: str, size: str, purpose: str, files: dict[str, str]) -> PinnedFiles:
    """The files of npm package ``@mediapipe/NAME`` at ``version`` (Apache-2.0), its tarball pinned by ``sha256``
    (the tarball whose sha512 is the registry's dist.integrity), ``files`` its paths under ``package/`` -> their
    SHA-256, kept flat by their base names in ``~/.cache/avatarmav/NAME-VERSION`` (or ``$AVATARMAV_NAME``)."""
    package, flat = f"@mediapipe/{name}", name.replace("-", "_")
    return PinnedFiles(
        kind_name=name.replace("_", "-"),
        title=f"mediapipe's {purpose} ({package} {version}, about {size})",
        url=f"https://registry.npmjs.org/{package}/-/{name}-{version}.tgz",
        sha256=sha256, folder_name=f"{flat}-{version}", env=f"AVATARMAV_{flat.upper()}",
        purpose="live driving from the webcam",
        notice=f"{package} {version} (npm), Copyright Google LLC, licensed under the Apache License 2.0 "
               "(https://www.apache.org/licenses/LICENSE-2.0); files taken unchanged from its tarball.",
        files={path.rsplit("/", 1)[-1]: (f"package/{path}", digest) for path, digest in files.items()},
    )


# Not the newest (0.4.1657299874): its wasm aborts in Chromium with software WebGL (tests/test_live.py), this one
# runs there and on GPUs. What face_mesh.js loads (the SIMD build where the browser has SIMD, else the plain one).
FACE_MESH = npm_package("face_mesh", "0.4.1633559619",
                        "a65c9a7509560f29e574c026dc6a667d2154617eb3ba0c287db02350de0c116f", "16 MB",
                        "face mesh for the web", {
    "face_mesh.js": "5db8555ac80ca2ad7366fbb3ea53c0d0959609fc9abb7b8be37a74ec1ac4ba9c",
    "face_mesh.binarypb": "139546bf05aebb33e2611b6b945f3a1629c316ca924e33cec1547c85ddef9f53",
    "face_mesh_solution_packed_assets.data": "dbe5905c582c0462cdaea17e7e6ecea92edaa8cccc515c5e2e7291f2cbb5fb99",
    "face_mesh_solution_packed_assets_loader.js": "e5de8685b299184813f7cec668e499023937ae521b70f60cd0fc4832930446e0",
    "face_mesh_solution_simd_wasm_bin.js": "ca291877afb9c13308cf6be42f23cd39f1adf0036bb63ecad2ce16073bcf07c7",
    "face_mesh_solution_simd_wasm_bin.wasm": "fb9e9cfe8b83a914e40eab2efd3b0d92a61f82a7c968589f223ab2a7e331d314",
    "face_mesh_solution_wasm_bin.js": "0a532ae8450e7e5f2788cc92ad190210f721446d3fd9cb259fdda958e66102c1",
    "face_mesh_solution_wasm_bin.wasm": "54522fa25c505bf094242f969b4e4919125eb0dadccb568f2af171bbd65865f9",
})
# mediapipe's tasks for the web: its Face Landmarker runs the same model file as preprocessing
# (core/blendshapes.py) in the page, for the ARKit scores of each webcam frame. The module and its wasm (the SIMD
# build where the browser has SIMD, else the plain one); served under tasks_vision/ (the wasm in wasm/).
TASKS_VISION = npm_package("tasks-vision", "0.10.21",
                           "343736570f433c0100ffc360dbe70f09cc502a5fc573f5cd95954692edc9cfde", "19 MB",
                           "tasks for the web", {
    "vision_bundle.mjs": "40f4123dfcd75cfa58add046919cc6f52fde66f009ff582997c09ba54c6ba27c",
    "wasm/vision_wasm_internal.js": "4a97e2520ba506c680ecd6ba6acfb146888afa0e2746d57f205352bc6ebb82eb",
    "wasm/vision_wasm_internal.wasm": "f00ec4731faa23b3e714d00e88d4d10e2df5c0a427d3a2b4ae6e3526fdd14ef7",
    "wasm/vision_wasm_nosimd_internal.js": "927def7b465c51b86e4b3060f93646aca4e27121f4b8fc0483786e407ea9cf1f",
    "wasm/vision_wasm_nosimd_internal.wasm": "3821ea9b1f7fb8c549ef2a064ef5c85750bf375c545a49fd6eea0df44a95f1f4",
})


def webcam_files() -> dict[str, bytes]:
    """What ``view --webcam`` serves beside the page, by path, each file checked: the face mesh (landmarks) in
    face_mesh/, the tasks' module in tasks_vision/ with its wasm in tasks_vision/wasm/, and the Face Landmarker
    model (blendshapes)."""
    files = {f"face_mesh/{name}": data for name, data in FACE_MESH.load().items()}
    for name, data in TASKS_VISION.load().items():
        files[f"tasks_vision/{'' if name.endswith('.mjs') else 'wasm/'}{name}"] = data
    return files | {MODEL_FILE: LANDMARKER_MODEL.read(MODEL_FILE)}
