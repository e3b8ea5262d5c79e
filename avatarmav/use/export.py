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
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
from pydantic import Field

from ..avatar.model import AvatarField, ModelConfig
from ..avatar.model.occupancy import OccupancyGrid
from ..avatar.runfolder import load_run, load_run_config
from ..core.errors import AvatarMavError, OutputError
from ..core.fileio import (
    FolderKind,
    atomic_path,
    check_output_file,
    check_output_folder,
    mark_folder,
    read_file,
    write_json,
)
from ..core.geometry import HeadPose, Intrinsics
from ..core.resources import AUTO_DEVICE, resolve_device
from ..core.validation import PositiveInt, config, parse_json
from .reenact import dataset_mean_pose

MANIFEST_FILE = "avatar.json"
TENSORS_FILE = "avatar.bin"
PAGE_FILES = ("index.html", "viewer.js")  # the viewer (use/web/), copied beside the avatar
WEB = Path(__file__).parent / "web"
FORMAT = "avatarmav-export"
VERSION = 1
EXPORT_FOLDER = FolderKind("export", (MANIFEST_FILE, TENSORS_FILE, *PAGE_FILES))
# Motion models the page draws: the two presets' (paper: concat, cpu: sum). The ablations are refused.
EXPORTABLE_MOTIONS = ("sum", "concat")
GRIDS = ("appearance", "motion.basis", "motion.mean")  # quantised; every other tensor of the field is float32
MAX_TENSORS_BYTES = 1 << 30  # an export that claims more is not an avatar of this tool


class ExportError(AvatarMavError):
    """An avatar cannot be exported, or an export cannot be read."""


@config
class ExportConfig:
    """Settings of ``avatarmav export``."""

    # bits per voxel grid value: 8 (a quarter of float32) or 16 (half, for a check of what 8 bits cost)
    grid_bits: Literal[8, 16] = 8
    single_file: bool = False  # one self-contained HTML file that works opened from disk, instead of a folder
    device: str = AUTO_DEVICE  # cpu, cuda, cuda:N or auto (a GPU when present)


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
class Camera:
    """The dataset's pinhole camera at the run's final training width (pixels, OpenCV convention)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: PositiveInt
    height: PositiveInt


@config
class Pose:
    """The avatar's mean head pose (canonical -> camera, docs/conventions.md)."""

    rotation: Annotated[list[Floats3], Field(min_length=3, max_length=3)]
    translation: Floats3
    scale: Annotated[float, Field(gt=0)]


@config
class Manifest:
    """``avatar.json``."""

    format: Literal["avatarmav-export"]
    version: Literal[1]
    model: ModelConfig
    bbox_min: Floats3
    bbox_max: Floats3
    camera: Camera
    mean_pose: Pose
    samples_per_ray: Annotated[int, Field(ge=1, le=4096)]
    fps: Annotated[float, Field(gt=0, le=1000)]
    occupancy_active: bool
    tensors: dict[str, TensorEntry]


# ---------------------------------------------------------------------------------------------- writing
def export_avatar(run_dir: Path, out: Path, cfg: ExportConfig = ExportConfig(), overwrite: bool = False,
                  progress: bool = True) -> dict:
    """Write the export of a run into the folder ``out`` (or, with ``cfg.single_file``, the HTML file ``out``);
    returns ``bytes`` (of every file written), ``seconds`` and ``out``."""
    started = time.perf_counter()
    motion = load_run_config(Path(run_dir)).model.motion
    if motion not in EXPORTABLE_MOTIONS:
        raise ExportError(f"the browser viewer draws the {' and '.join(EXPORTABLE_MOTIONS)} motion models (the "
                          f"presets'); this run was trained with --motion {motion}, an ablation: train it with one "
                          "of those to view it in a browser")
    if cfg.single_file:
        out = check_output_file(Path(out), ".html")
        if out.exists() and not overwrite:
            raise OutputError(f"{out} already exists (pass --overwrite to replace it)")
    else:
        check_output_folder(Path(out), EXPORT_FOLDER, overwrite=overwrite)
    trained, dataset = load_run(Path(run_dir), resolve_device(cfg.device), progress)
    intr = dataset.intrinsics_at(trained.config.train.final_width(dataset.resolution))
    pose = dataset_mean_pose(dataset, dataset.train_indices)
    manifest, blob = build_export(trained.field, trained.grid, intr, pose, trained.config.train.samples_per_ray,
                                  float(dataset.fps), cfg.grid_bits)
    size = (write_single_file if cfg.single_file else write_export)(Path(out), manifest, blob)
    return {"bytes": size, "seconds": time.perf_counter() - started, "out": str(out)}


def build_export(field: AvatarField, grid: OccupancyGrid, intr: Intrinsics, pose: HeadPose, samples_per_ray: int,
                 fps: float, grid_bits: int = 8) -> tuple[Manifest, bytes]:
    """The manifest and the tensors' bytes of a field and its occupancy grid, seen through ``intr`` from
    ``pose``."""
    if field.cfg.mlp_depth != 1 or field.cfg.interp_levels != 3:
        raise ExportError("the browser viewer draws MLPs of one hidden layer and 3 interpolation levels (the "
                          f"paper's); this avatar has {field.cfg.mlp_depth} and {field.cfg.interp_levels}")
    tensors, blob = _pack(field, grid, grid_bits)
    manifest = Manifest(
        format=FORMAT, version=VERSION, model=field.cfg,
        bbox_min=field.bbox_min.tolist(), bbox_max=field.bbox_max.tolist(),
        camera=Camera(intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height),
        mean_pose=Pose(pose.rotation.tolist(), pose.translation.tolist(), float(pose.scale)),
        samples_per_ray=samples_per_ray, fps=fps, occupancy_active=grid.active, tensors=tensors,
    )
    return manifest, blob


def write_export(out: Path, manifest: Manifest, blob: bytes) -> int:
    """The export as a folder (checked by the caller): the page, ``avatar.bin``, then ``avatar.json``; returns
    the bytes written."""
    out.mkdir(parents=True, exist_ok=True)
    mark_folder(out, EXPORT_FOLDER)
    for name in PAGE_FILES:
        with atomic_path(out / name) as tmp:
            tmp.write_bytes((WEB / name).read_bytes())
    with atomic_path(out / TENSORS_FILE) as tmp:
        tmp.write_bytes(blob)
    write_json(out / MANIFEST_FILE, asdict(manifest))  # last: a folder without it is not an export yet
    return sum((out / name).stat().st_size for name in (MANIFEST_FILE, TENSORS_FILE, *PAGE_FILES))


def write_single_file(out: Path, manifest: Manifest, blob: bytes) -> int:
    """The export as one HTML file that works opened from disk: the viewer inlined, the manifest as JSON and
    the tensors as base64 in script elements the page reads instead of fetching."""
    page = (WEB / "index.html").read_text()
    # "</" never occurs inside a script element's text: JSON may write it as "<\/", base64 has no "<"
    manifest_json = json.dumps(asdict(manifest)).replace("</", "<\\/")
    data = (f'<script type="application/json" id="avatar-manifest">{manifest_json}</script>\n'
            f'<script type="text/plain" id="avatar-data">{base64.b64encode(blob).decode("ascii")}</script>\n')
    viewer = (WEB / "viewer.js").read_text().replace("</", "<\\/")
    page = page.replace('<script src="viewer.js"></script>', data + f"<script>\n{viewer}</script>")
    with atomic_path(out) as tmp:
        tmp.write_text(page)
    return out.stat().st_size


def _pack(field: AvatarField, grid: OccupancyGrid, bits: int) -> tuple[dict[str, TensorEntry], bytes]:
    """The field's tensors (its box aside: in the manifest) and the grid's two masks, as entries and bytes."""
    entries, parts, offset = {}, [], 0
    for name, tensor in _exported_tensors(field, grid).items():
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


def load_export(folder: Path) -> ExportedAvatar:
    """Read and check an export (nothing in it runs code): the manifest's types and ranges, every tensor the
    model needs with its shape, within ``avatar.bin`` and finite."""
    folder = Path(folder)
    manifest = parse_json(Manifest, read_file(folder / MANIFEST_FILE, ExportError, max_bytes=1 << 22),
                          str(folder / MANIFEST_FILE), ExportError)
    if manifest.model.motion not in EXPORTABLE_MOTIONS:
        raise ExportError(f"{folder}: motion {manifest.model.motion!r} is not one an export holds")
    blob = read_file(folder / TENSORS_FILE, ExportError, max_bytes=MAX_TENSORS_BYTES)
    field = AvatarField(manifest.model, torch.tensor(manifest.bbox_min), torch.tensor(manifest.bbox_max))
    grid = OccupancyGrid(manifest.model.occupancy_resolution, field.bbox_min, field.bbox_max)
    wanted = _exported_tensors(field, grid)
    if set(manifest.tensors) != set(wanted):
        missing, extra = sorted(set(wanted) - set(manifest.tensors)), sorted(set(manifest.tensors) - set(wanted))
        raise ExportError(f"{folder / MANIFEST_FILE} does not fit its model: missing {missing}, unexpected {extra}")
    state = {name: _unpack(name, manifest.tensors[name], blob, tuple(like.shape), folder)
             for name, like in wanted.items()}
    grid.occupied.copy_(state.pop("occupancy.occupied"))
    grid.appearance.copy_(state.pop("occupancy.appearance"))
    if manifest.occupancy_active:
        grid.updates.fill_(1)
        grid.active = True
    field.load_state_dict(state, strict=False)
    return ExportedAvatar(manifest, field.eval(), grid)


def _unpack(name: str, entry: TensorEntry, blob: bytes, shape: tuple[int, ...], folder: Path) -> torch.Tensor:
    where = f"{folder / TENSORS_FILE}: {name}"
    if tuple(entry.shape) != shape:
        raise ExportError(f"{where} has shape {entry.shape}, the model's is {list(shape)}")
    count = math.prod(shape)
    sizes = {"float32": 4 * count, "uint8": count, "uint16": 2 * count, "bits": -(-count // 8)}
    if entry.length != sizes[entry.dtype] or entry.offset + entry.length > len(blob):
        raise ExportError(f"{where} does not fit the file ({entry.length} bytes at {entry.offset} of {len(blob)})")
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
    rows = torch.from_numpy(q.astype(np.float32)).view(shape[0], -1)
    span = torch.where(high > low, high - low, torch.ones_like(high))
    return (low + rows * (span / levels)).view(shape)
