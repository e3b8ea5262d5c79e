"""A trained avatar as files a web page reads (docs/export-format.md): ``avatar.json`` says what the page
needs to know, ``avatar.bin`` holds the tensors, little-endian, one after the other, each 4-byte aligned.

The voxel grids are quantised per channel to ``grid_bits`` bits (``value = low + q * (high - low) / (2^bits -
1)``), the MLP weights stay float32 (they are small) and the occupancy grid goes as one bit per cell.
:func:`load_export` reads an export back into a field and its occupancy grid, checked like every file users
share (docs/safety.md): the Python renderer then draws exactly what the exported numbers give, which is how
the tests measure what the quantisation costs and hold the page to the same image.
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
from pydantic import Field

from ..avatar.config import ModelConfig
from ..avatar.model import AvatarField
from ..avatar.model.occupancy import OccupancyGrid
from ..avatar.render import MIN_TRANSMITTANCE, SEGMENT
from ..avatar.runfolder import load_run_config
from ..capture.tracking import N_SIGNALS, STABLE_LANDMARKS, FaceModel
from ..core.arkit import NAMES as ARKIT_NAMES
from ..core.blendshapes import FACE_SQUARE, FACE_SQUARE_SIZE, LOOK_MS, LOOKS
from ..core.datasetschema import BOX_LIMIT, CAMERA_LIMIT, EXPRESSION_LIMIT, MAX_SIDE, POSE_LIMIT, pose_problem
from ..core.errors import AvatarMavError, OutputError
from ..core.facemesh import EYE_CORNERS, INNER_LIP_PAIRS, IRIS_CENTRES, LID_PAIRS, MOUTH_CORNERS, N_LANDMARKS
from ..core.fileio import (
    FolderKind,
    atomic_folder,
    atomic_path,
    check_output_file,
    check_output_folder,
    check_tree,
    read_file,
)
from ..core.geometry import HeadPose, Intrinsics
from ..core.resources import require_memory
from ..core.validation import PositiveInt, config, parse_json
from .config import ExportConfig
from .reenact import Avatar, DrivingSequence, driving_sequence
from .semantic import LIVE_WINDOW, MIN_SPREAD, SPREAD_PERCENTILES, Calibration, ScoreMap
from .transfer import SIGNAL_STEP, TRANSFER_STEPS, TransferTarget

MANIFEST_FILE = "avatar.json"
TENSORS_FILE = "avatar.bin"
SCRIPTS = ("viewer.js", "live.js", "page.js")  # the viewer's scripts (use/web/), in their order
PAGE_FILES = ("index.html", *SCRIPTS)  # the viewer, copied beside the avatar
WEB = Path(__file__).parent / "web"
FORMAT = "avatarmav-export"
VERSION = 3  # 2: the manifest holds avatar.bin's SHA-256; 3: the ARKit calibration's two spreads
EXPORT_FOLDER = FolderKind("export", (MANIFEST_FILE, TENSORS_FILE, *PAGE_FILES))
# Motion models the page draws: the two presets' (paper: concat, cpu: sum). The ablations are refused.
EXPORTABLE_MOTIONS = ("sum", "concat")
GRIDS = ("appearance", "motion.basis", "motion.mean")  # quantised; every other tensor of the field is float32
MASKS = ("occupancy.occupied", "occupancy.appearance")  # booleans, as bits
MAX_TENSORS_BYTES = 1 << 30  # an export that claims more is not an avatar of this tool
MAX_MANIFEST_BYTES = 1 << 22


class ExportError(AvatarMavError):
    """An avatar cannot be exported, or an export cannot be read."""


Floats3 = Annotated[list[float], Field(min_length=3, max_length=3)]


@config
class TensorEntry:
    """One tensor of ``avatar.bin``: where it is, its shape and how its numbers are stored. ``uint8`` and
    ``uint16`` are quantised per index of the first dimension, between ``low`` and ``high``; ``bits`` are
    booleans packed eight per byte, most significant first (numpy's ``packbits``), in row-major order."""

    dtype: Literal["float32", "uint8", "uint16", "bits"]
    shape: Annotated[list[PositiveInt], Field(min_length=1, max_length=6)]
    offset: Annotated[int, Field(ge=0, le=MAX_TENSORS_BYTES)]
    length: Annotated[int, Field(ge=0, le=MAX_TENSORS_BYTES)]
    low: list[float] | None = None
    high: list[float] | None = None


@config
class EarlyStop:
    """How the page drops a ray, as the Python renderer does (avatar/render.py, render_rays_early_stop): after each
    ``segment`` of samples, once its transmittance is below ``min_transmittance``."""

    segment: Annotated[int, Field(ge=1, le=4096)] = SEGMENT
    min_transmittance: Annotated[float, Field(ge=0, lt=1)] = MIN_TRANSMITTANCE


@config
class Camera:
    """The dataset's pinhole camera at the run's final training width (pixels, OpenCV convention), its
    principal point within the image (the page sizes its canvas by it: a head crop's camera, not any)."""

    fx: Annotated[float, Field(gt=0, le=CAMERA_LIMIT)]
    fy: Annotated[float, Field(gt=0, le=CAMERA_LIMIT)]
    cx: float
    cy: float
    width: Annotated[int, Field(ge=1, le=MAX_SIDE)]
    height: Annotated[int, Field(ge=1, le=MAX_SIDE)]

    def __post_init__(self) -> None:
        if not (0 <= self.cx <= self.width and 0 <= self.cy <= self.height):
            raise ValueError(f"the principal point ({self.cx:g}, {self.cy:g}) lies outside the {self.width}x"
                             f"{self.height} image")


@config
class Pose:
    """The avatar's mean head pose (canonical -> camera, docs/conventions.md): a rotation, the head in front of
    the camera, within the magnitudes a dataset may hold (core/datasetschema.py)."""

    rotation: Annotated[list[Floats3], Field(min_length=3, max_length=3)]
    translation: Floats3
    scale: Annotated[float, Field(gt=0, le=POSE_LIMIT)]

    def __post_init__(self) -> None:
        problem = pose_problem(np.array(self.rotation), np.array(self.translation), self.scale)
        if problem:
            raise ValueError(problem)


@config
class DriveInfo:
    """The driving sequence the page plays (tensors ``drive.*``): its frames, their rate, how its expressions
    were obtained (reenact.DrivingSequence) and whether the head moves."""

    frames: PositiveInt
    fps: Annotated[float, Field(gt=0, le=1000)]
    expressions: Literal["own", "arkit", "face models", "passed through"]
    head_motion: bool


Landmark = Annotated[int, Field(ge=0, lt=N_LANDMARKS)]
Pairs = list[Annotated[list[Landmark], Field(min_length=2, max_length=2)]]


@config
class FaceInfo:
    """What live driving reads besides the tensors ``face.*`` and ``transfer.*`` (use/live.py): the face mesh's
    landmarks the alignment and the openness signals use (capture/tracking.py, core/facemesh.py) and the
    transfer's settings (use/transfer.py)."""

    stable: Annotated[list[Landmark], Field(min_length=3)]
    lid_pairs: Annotated[list[Pairs], Field(min_length=2, max_length=2)]  # per eye, (upper, lower) lid points
    eye_corners: Annotated[Pairs, Field(min_length=2, max_length=2)]
    iris_centres: Annotated[list[Landmark], Field(min_length=2, max_length=2)]
    inner_lip_pairs: Pairs
    mouth_corners: Annotated[list[Landmark], Field(min_length=2, max_length=2)]
    signal_weight: Annotated[float, Field(ge=0)]
    signal_step: Annotated[float, Field(gt=0)]
    steps: Annotated[int, Field(ge=1, le=100)]


@config
class ArkitInfo:
    """The named sliders' and the blendshapes' side of the page (tensors ``arkit.*``: the avatar's map from
    ARKit scores to its coefficients and its calibration, use/semantic.py): the order of the sliders, the names
    that move most in the avatar's own video first."""

    sliders: Annotated[list[Annotated[int, Field(ge=0, lt=len(ARKIT_NAMES))]], Field(max_length=len(ARKIT_NAMES))]
    # a live driver's calibration (semantic.Calibration, LiveScores): its percentiles, floor and window
    spread_percentiles: Annotated[list[Annotated[float, Field(ge=0, le=100)]], Field(min_length=2, max_length=2)]
    min_spread: Annotated[float, Field(gt=0, le=1)]
    live_window: Annotated[int, Field(ge=1, le=100_000)]
    # how the page reads a camera frame's scores as preprocessing does (core/blendshapes.py)
    looks: Annotated[int, Field(ge=1, le=10)] = LOOKS
    look_ms: Annotated[int, Field(ge=1, le=60_000)] = LOOK_MS
    face_square: Annotated[float, Field(ge=1, le=10)] = FACE_SQUARE
    face_square_size: Annotated[int, Field(ge=16, le=MAX_SIDE)] = FACE_SQUARE_SIZE

    def __post_init__(self) -> None:
        if len(set(self.sliders)) != len(self.sliders):
            raise ValueError("a blendshape has two sliders")


@config
class Manifest:
    """``avatar.json``."""

    format: Literal[FORMAT]
    version: Literal[VERSION]
    model: ModelConfig
    bbox_min: Floats3
    bbox_max: Floats3
    camera: Camera
    mean_pose: Pose
    samples_per_ray: Annotated[int, Field(ge=1, le=4096)]
    fps: Annotated[float, Field(gt=0, le=1000)]
    occupancy_active: bool
    tensors: dict[str, TensorEntry]
    tensors_sha256: Annotated[str, Field(pattern="^[0-9a-f]{64}$")]  # of avatar.bin: the manifest's own file
    drive: DriveInfo | None = None  # with ``export --drive``
    face: FaceInfo | None = None  # when the avatar's dataset has a face model: live driving
    arkit_names: list[str] = field(default_factory=lambda: list(ARKIT_NAMES))  # ARKit's 52, in the scores' order
    arkit: ArkitInfo | None = None  # when the avatar's dataset has its blendshapes: named sliders
    early_stop: EarlyStop = field(default_factory=EarlyStop)  # (exports before 2026-12-22: the same values)

    def __post_init__(self) -> None:
        if tuple(self.arkit_names) != ARKIT_NAMES:
            raise ValueError("arkit_names are not ARKit's 52 blendshapes in their order")
        low, high = np.array(self.bbox_min), np.array(self.bbox_max)
        if not ((low < high).all() and np.abs([low, high]).max() <= BOX_LIMIT):
            raise ValueError(f"the box {self.bbox_min} .. {self.bbox_max} is not a head's (min below max on every "
                             f"axis, within {BOX_LIMIT:g})")


# ---------------------------------------------------------------------------------------------- writing
def export_avatar(run_dir: Path, out: Path, cfg: ExportConfig = ExportConfig(), overwrite: bool = False,
                  progress: bool = True) -> dict:
    """Write the export of a run into the folder ``out`` (or, with ``cfg.single_file``, the HTML file ``out``);
    returns ``bytes`` (of every file written), ``seconds`` and ``out``."""
    started = time.perf_counter()
    if cfg.single_file:
        out = check_output_file(Path(out), ".html")
        if out.exists() and not overwrite:
            raise OutputError(f"{out} already exists (pass --overwrite to replace it)")
    else:
        check_output_folder(Path(out), EXPORT_FOLDER, overwrite=overwrite)
    manifest, blob = run_export(Path(run_dir), cfg, progress)
    size = write_single_file(Path(out), manifest, blob) if cfg.single_file else write_export(Path(out), manifest,
                                                                                             blob, overwrite)
    return {"bytes": size, "seconds": time.perf_counter() - started, "out": str(out)}


def run_export(run_dir: Path, cfg: ExportConfig = ExportConfig(), progress: bool = True) -> tuple[Manifest, bytes]:
    """The manifest and the tensors' bytes of a run's avatar (:func:`build_export`), in memory."""
    motion = load_run_config(run_dir).model.motion
    if motion not in EXPORTABLE_MOTIONS:
        raise ExportError(f"the browser viewer draws the {' and '.join(EXPORTABLE_MOTIONS)} motion models (the "
                          f"presets'); this run was trained with --motion {motion}, an ablation: train it with one "
                          "of those to view it in a browser")
    avatar = Avatar.load(run_dir, cfg.device, progress=progress)
    sequence = None if cfg.drive is None else driving_sequence(avatar, cfg.drive, cfg.frames,
                                                                cfg.head_motion, progress=progress)
    return build_export(avatar.field, avatar.grid, avatar.intrinsics(None), avatar.mean_pose, avatar.samples,
                        float(avatar.dataset.fps), cfg.grid_bits, sequence, avatar.transfer_target(),
                        avatar.score_map, avatar.calibration)


def build_export(field: AvatarField, grid: OccupancyGrid, intr: Intrinsics, pose: HeadPose, samples_per_ray: int,
                 fps: float, grid_bits: int = 8, drive: DrivingSequence | None = None,
                 target: TransferTarget | None = None, score_map: ScoreMap | None = None,
                 calibration: Calibration | None = None) -> tuple[Manifest, bytes]:
    """The manifest and the tensors' bytes of a field and its occupancy grid, seen through ``intr`` from
    ``pose``; with a driving sequence to play, with the avatar's transfer target for live driving, and with its
    map from ARKit scores and their calibration (both or neither) for named sliders."""
    if field.cfg.mlp_depth != 1 or field.cfg.interp_levels != 3:
        raise ExportError("the browser viewer draws MLPs of one hidden layer and 3 interpolation levels (the "
                          f"paper's); this avatar has {field.cfg.mlp_depth} and {field.cfg.interp_levels}")
    extras = {**(_drive_tensors(drive.poses, drive.expressions) if drive else {}),
              **(_target_tensors(target) if target else {}),
              **(_arkit_tensors(score_map, calibration) if score_map else {})}
    tensors, blob = _pack({**_exported_tensors(field, grid), **extras}, grid_bits)
    manifest = Manifest(
        format=FORMAT, version=VERSION, model=field.cfg,
        bbox_min=field.bbox_min.tolist(), bbox_max=field.bbox_max.tolist(),
        camera=Camera(intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height),
        mean_pose=Pose(pose.rotation.tolist(), pose.translation.tolist(), float(pose.scale)),
        samples_per_ray=samples_per_ray, fps=fps, occupancy_active=grid.active, tensors=tensors,
        tensors_sha256=hashlib.sha256(blob).hexdigest(),
        drive=drive and DriveInfo(len(drive.indices), drive.fps, drive.mode, drive.head_motion),
        face=target and _face_info(target),
        arkit=score_map and ArkitInfo(np.argsort(-calibration.spread, kind="stable").tolist(),
                                      list(SPREAD_PERCENTILES), MIN_SPREAD, LIVE_WINDOW),
    )
    return manifest, blob


def export_files(manifest: Manifest, blob: bytes) -> dict[str, bytes]:
    """The files of an export folder by name: the page's, ``avatar.bin`` and ``avatar.json``."""
    files = {name: (WEB / name).read_bytes() for name in PAGE_FILES}
    files[TENSORS_FILE] = blob
    files[MANIFEST_FILE] = (json.dumps(asdict(manifest), indent=2) + "\n").encode()
    return files


def write_export(out: Path, manifest: Manifest, blob: bytes, overwrite: bool = False) -> int:
    """The export as a folder, which appears (or replaces one avatarmav exported, with ``overwrite``) only once
    complete: never the new tensors beside the old manifest. Returns the bytes written."""
    files = export_files(manifest, blob)
    with atomic_folder(out, EXPORT_FOLDER, overwrite=overwrite) as tmp:
        for name, data in files.items():
            (tmp / name).write_bytes(data)
    return sum(map(len, files.values()))


def write_single_file(out: Path, manifest: Manifest, blob: bytes) -> int:
    """The export as one HTML file that works opened from disk: the viewer inlined, the manifest as JSON and
    the tensors as base64 in script elements the page reads instead of fetching."""
    page = (WEB / "index.html").read_text()
    # "</" never occurs inside a script element's text: JSON may write it as "<\/", base64 has no "<"
    manifest_json = json.dumps(asdict(manifest)).replace("</", "<\\/")
    data = (f'<script type="application/json" id="avatar-manifest">{manifest_json}</script>\n'
            f'<script type="text/plain" id="avatar-data">{base64.b64encode(blob).decode("ascii")}</script>\n')
    page = page.replace('<script src="viewer.js"></script>', data + '<script src="viewer.js"></script>')
    for name in SCRIPTS:
        script = (WEB / name).read_text().replace("</", "<\\/")
        page = page.replace(f'<script src="{name}"></script>', f"<script>\n{script}</script>")
    with atomic_path(out) as tmp:
        tmp.write_text(page)
    return out.stat().st_size


def _pack(tensors: dict[str, torch.Tensor], bits: int) -> tuple[dict[str, TensorEntry], bytes]:
    """Tensors by name as entries and bytes: the grids quantised, masks as bits, the rest float32."""
    entries, parts, offset = {}, [], 0
    for name, tensor in tensors.items():
        values = tensor.detach().cpu()
        low = high = None
        if values.dtype == torch.bool:
            dtype, data = "bits", np.packbits(values.numpy().reshape(-1)).tobytes()
        elif name in GRIDS:
            dtype, (data, low, high) = f"uint{bits}", _quantise(values.float(), bits)
        else:
            dtype, data = "float32", values.float().numpy().astype("<f4").tobytes()
        entries[name] = TensorEntry(dtype, list(values.shape), offset, len(data), low, high)
        pad = -len(data) % 4
        parts += [data, b"\0" * pad]
        offset += len(data) + pad
    return entries, b"".join(parts)


def _exported_tensors(field: AvatarField, grid: OccupancyGrid) -> dict[str, torch.Tensor]:
    """What an export holds, by name: the field's state (its box aside: in the manifest) and the grid's masks."""
    tensors = {name: value for name, value in field.state_dict().items() if name not in ("bbox_min", "bbox_max")}
    tensors["occupancy.occupied"], tensors["occupancy.appearance"] = grid.occupied, grid.appearance
    return tensors


def _drive_tensors(poses: list[HeadPose], expressions: torch.Tensor) -> dict[str, torch.Tensor]:
    return {"drive.rotations": torch.stack([p.rotation for p in poses]),
            "drive.translations": torch.stack([p.translation for p in poses]),
            "drive.scales": torch.tensor([float(p.scale) for p in poses]), "drive.expressions": expressions}


TARGET_ARRAYS = ("mean", "prior", "neutral_signals", "signal_low", "signal_high", "low", "high")  # transfer.*


def _target_tensors(target: TransferTarget) -> dict[str, torch.Tensor]:
    arrays = {"face.neutral": target.model.neutral, "face.basis": target.model.basis,
              **{f"transfer.{name}": getattr(target, name) for name in TARGET_ARRAYS}}
    return {name: torch.from_numpy(np.asarray(value, np.float32)) for name, value in arrays.items()}


MAP_ARRAYS = ("feature_mean", "weights", "mean", "low", "high")  # arkit.*, of the ScoreMap
CALIBRATION_ARRAYS = ("neutral", "below", "above")  # arkit.*, of the Calibration


def _arkit_tensors(score_map: ScoreMap, calibration: Calibration) -> dict[str, torch.Tensor]:
    arrays = {**{name: getattr(score_map, name) for name in MAP_ARRAYS},
              **{name: getattr(calibration, name) for name in CALIBRATION_ARRAYS}}
    return {f"arkit.{name}": torch.from_numpy(np.asarray(value, np.float32)) for name, value in arrays.items()}


def _face_info(target: TransferTarget) -> FaceInfo:
    return FaceInfo(
        stable=list(STABLE_LANDMARKS), lid_pairs=[[list(p) for p in eye] for eye in LID_PAIRS],
        eye_corners=[list(c) for c in EYE_CORNERS], iris_centres=list(IRIS_CENTRES),
        inner_lip_pairs=[list(p) for p in INNER_LIP_PAIRS], mouth_corners=list(MOUTH_CORNERS),
        signal_weight=float(target.signal_weight), signal_step=SIGNAL_STEP, steps=TRANSFER_STEPS,
    )


def _extra_shapes(manifest: Manifest) -> dict[str, tuple[int, ...]]:
    """The shapes of the driving sequence's and the transfer target's tensors the manifest announces."""
    e, shapes = manifest.model.expression_dim, {}
    if manifest.drive:
        n = manifest.drive.frames
        shapes |= {"drive.rotations": (n, 3, 3), "drive.translations": (n, 3), "drive.scales": (n,),
                   "drive.expressions": (n, e)}
    if manifest.face:
        signals = (N_SIGNALS,)
        shapes |= {"face.neutral": (N_LANDMARKS, 3), "face.basis": (e, N_LANDMARKS, 3), "transfer.mean": (e,),
                   "transfer.prior": (e, e), "transfer.neutral_signals": signals, "transfer.signal_low": signals,
                   "transfer.signal_high": signals, "transfer.low": (e,), "transfer.high": (e,)}
    if manifest.arkit:
        k, f = (len(ARKIT_NAMES),), (2 * len(ARKIT_NAMES),)  # scores, features (semantic.features)
        shapes |= {"arkit.feature_mean": f, "arkit.weights": (*f, e), "arkit.mean": (e,), "arkit.low": (e,),
                   "arkit.high": (e,), "arkit.neutral": k, "arkit.below": k, "arkit.above": k}
    return shapes


def _quantise(values: torch.Tensor, bits: int) -> tuple[bytes, list[float], list[float]]:
    """Per index of the first dimension, ``(values - low) / (high - low)`` in ``2^bits - 1`` steps."""
    rows = values.reshape(values.shape[0], -1)
    low, high = rows.min(dim=1).values, rows.max(dim=1).values
    span = torch.where(high > low, high - low, torch.ones_like(high))
    levels = (1 << bits) - 1
    q = ((rows - low[:, None]) / span[:, None] * levels).round().clamp(0, levels)
    dtype = "<u1" if bits == 8 else "<u2"
    return q.numpy().astype(dtype).tobytes(), low.tolist(), high.tolist()


# ---------------------------------------------------------------------------------------------- reading
@dataclass
class ExportedAvatar:
    """An export read back: its manifest, and its field and occupancy grid with the exported (quantised)
    numbers, on the CPU."""

    manifest: Manifest
    field: AvatarField
    grid: OccupancyGrid
    drive_poses: list[HeadPose] | None = None  # the driving sequence, with export --drive
    drive_expressions: torch.Tensor | None = None  # (N, E)
    target: TransferTarget | None = None  # for live driving, when the avatar's dataset had a face model
    score_map: ScoreMap | None = None  # for the named sliders, when the avatar's dataset had its blendshapes
    calibration: Calibration | None = None


def load_export(folder: Path) -> ExportedAvatar:
    """Read and check an export (nothing in it runs code, nothing is allocated before its size is known): the
    manifest's types and ranges, ``avatar.bin`` the file it describes (its SHA-256), every tensor the model needs
    with its shape and type, aligned, apart from the others, within the file and finite."""
    folder = Path(folder)
    manifest = _read_manifest(folder / MANIFEST_FILE)
    check_tree(folder, ExportError)
    if manifest.model.motion not in EXPORTABLE_MOTIONS:
        raise ExportError(f"{folder}: motion {manifest.model.motion!r} is not one an export holds")
    with torch.device("meta"):  # the shapes the model has, without its memory
        wanted = {name: tuple(t.shape) for name, t in _exported_tensors(*_empty_model(manifest)).items()}
    wanted |= _extra_shapes(manifest)
    if set(manifest.tensors) != set(wanted):
        missing, extra = sorted(set(wanted) - set(manifest.tensors)), sorted(set(manifest.tensors) - set(wanted))
        raise ExportError(f"{folder / MANIFEST_FILE} does not fit its model: missing {missing}, unexpected {extra}")
    blob = read_file(folder / TENSORS_FILE, ExportError, max_bytes=MAX_TENSORS_BYTES)
    if hashlib.sha256(blob).hexdigest() != manifest.tensors_sha256:
        raise ExportError(f"{folder / TENSORS_FILE} is not the file {MANIFEST_FILE} describes (its SHA-256 "
                          "differs): a damaged or mixed export; export the avatar again")
    _check_layout(manifest, wanted, len(blob), folder / TENSORS_FILE)
    require_memory(4 * sum(map(math.prod, wanted.values())), f"the model of {folder}", torch.device("cpu"))
    field, grid = _empty_model(manifest)
    state = {name: _unpack(name, manifest.tensors[name], blob, shape, folder) for name, shape in wanted.items()}
    grid.occupied.copy_(state.pop("occupancy.occupied"))
    grid.appearance.copy_(state.pop("occupancy.appearance"))
    if manifest.occupancy_active:
        grid.updates.fill_(1)
        grid.active = True
    extras = {name: state.pop(name) for name in _extra_shapes(manifest)}
    field.load_state_dict(state, strict=False)
    avatar = ExportedAvatar(manifest, field.eval(), grid)
    if manifest.drive:
        _check_drive(extras, folder / TENSORS_FILE)
        avatar.drive_poses = [HeadPose(r, t, float(s)) for r, t, s in
                              zip(extras["drive.rotations"], extras["drive.translations"], extras["drive.scales"])]
        avatar.drive_expressions = extras["drive.expressions"]
    if manifest.face:
        model = FaceModel(extras["face.neutral"].numpy(), extras["face.basis"].numpy())
        arrays = {name: extras[f"transfer.{name}"].double().numpy() for name in TARGET_ARRAYS}
        avatar.target = TransferTarget(model=model, signal_weight=manifest.face.signal_weight, **arrays)
    if manifest.arkit:
        arrays = {name: extras[f"arkit.{name}"].double().numpy() for name in (*MAP_ARRAYS, *CALIBRATION_ARRAYS)}
        avatar.score_map = ScoreMap(**{name: arrays[name] for name in MAP_ARRAYS})
        avatar.calibration = Calibration(**{name: arrays[name] for name in CALIBRATION_ARRAYS})
    return avatar


def _read_manifest(path: Path) -> Manifest:
    """``avatar.json``, checked; an export of another format version is named as such."""
    data = read_file(path, ExportError, max_bytes=MAX_MANIFEST_BYTES)
    try:
        version = json.loads(data).get("version")
    except (ValueError, RecursionError, AttributeError):
        version = VERSION  # not JSON, or not an object: the parser below says which
    if version != VERSION and isinstance(version, int) and not isinstance(version, bool):
        raise ExportError(f"{path} is an export of format version {version}; this avatarmav reads version "
                          f"{VERSION}: export the run again")
    return parse_json(Manifest, data, str(path), ExportError)


def _empty_model(manifest: Manifest) -> tuple[AvatarField, OccupancyGrid]:
    """A field and an occupancy grid of the manifest's model, their values still to be loaded."""
    field = AvatarField(manifest.model, torch.tensor(manifest.bbox_min), torch.tensor(manifest.bbox_max))
    return field, OccupancyGrid(manifest.model.occupancy_resolution, field.bbox_min, field.bbox_max)


def _stored_as(name: str) -> tuple[str, ...]:
    """The types a tensor of ``name`` is stored as (build_export's _pack)."""
    return ("uint8", "uint16") if name in GRIDS else ("bits",) if name in MASKS else ("float32",)


def _check_layout(manifest: Manifest, wanted: dict[str, tuple[int, ...]], size: int, where: Path) -> None:
    """Each tensor of ``wanted`` as the manifest places it: the model's shape, its type, its bytes 4-byte aligned,
    within the file of ``size`` bytes and apart from every other tensor's."""
    spans = []
    for name, shape in wanted.items():
        entry = manifest.tensors[name]
        if tuple(entry.shape) != shape:
            raise ExportError(f"{where}: {name} has shape {entry.shape}, the model's is {list(shape)}")
        if entry.dtype not in _stored_as(name):
            raise ExportError(f"{where}: {name} is stored as {entry.dtype}; an export stores it as "
                              f"{' or '.join(_stored_as(name))}")
        count = math.prod(shape)
        sizes = {"float32": 4 * count, "uint8": count, "uint16": 2 * count, "bits": -(-count // 8)}
        if entry.length != sizes[entry.dtype] or entry.offset % 4 or entry.offset + entry.length > size:
            raise ExportError(f"{where}: {name} does not fit the file ({entry.length} bytes at {entry.offset} of "
                              f"{size}, 4-byte aligned)")
        spans.append((entry.offset, entry.offset + entry.length, name))
    spans.sort()
    for (_, end, first), (start, _, second) in zip(spans, spans[1:]):
        if start < end:
            raise ExportError(f"{where}: {first} and {second} overlap")


def _check_drive(extras: dict[str, torch.Tensor], where: Path) -> None:
    """The driving sequence's poses (:func:`pose_problem`) and expressions within what a dataset may hold."""
    poses = zip(extras["drive.rotations"].double().numpy(), extras["drive.translations"].double().numpy(),
                extras["drive.scales"].tolist())
    for frame, pose in enumerate(poses):
        problem = pose_problem(*pose)
        if problem:
            raise ExportError(f"{where}: frame {frame} of the driving sequence: {problem}")
    if extras["drive.expressions"].abs().max() > EXPRESSION_LIMIT:
        raise ExportError(f"{where}: an expression of the driving sequence is beyond {EXPRESSION_LIMIT:g}")


def _unpack(name: str, entry: TensorEntry, blob: bytes, shape: tuple[int, ...], folder: Path) -> torch.Tensor:
    """The tensor ``name`` of ``blob`` (its place checked by :func:`_check_layout`), finite."""
    where = f"{folder / TENSORS_FILE}: {name}"
    count = math.prod(shape)
    data = blob[entry.offset : entry.offset + entry.length]
    if entry.dtype == "bits":
        return torch.from_numpy(np.unpackbits(np.frombuffer(data, np.uint8))[:count].astype(bool)).view(shape)
    if entry.dtype == "float32":
        values = torch.from_numpy(np.frombuffer(data, "<f4").copy()).view(shape)
    else:
        values = _dequantise(np.frombuffer(data, "<u1" if entry.dtype == "uint8" else "<u2"), entry, shape, where)
    if not torch.isfinite(values).all():
        raise ExportError(f"{where} holds numbers that are not finite")
    return values


def _dequantise(q: np.ndarray, entry: TensorEntry, shape: tuple[int, ...], where: str) -> torch.Tensor:
    if entry.low is None or entry.high is None or not len(entry.low) == len(entry.high) == shape[0]:
        raise ExportError(f"{where}: a quantised tensor needs {shape[0]} low and high values")
    levels = 255 if entry.dtype == "uint8" else 65535
    low, high = torch.tensor(entry.low)[:, None], torch.tensor(entry.high)[:, None]
    if not (torch.isfinite(low).all() and torch.isfinite(high).all() and (low <= high).all()):
        raise ExportError(f"{where}: a quantised tensor's low and high values must be finite numbers in float32, "
                          "low at most high")
    rows = torch.from_numpy(q.astype(np.float32)).view(shape[0], -1)
    span = torch.where(high > low, high - low, torch.ones_like(high))
    return (low + rows * (span / levels)).view(shape)
