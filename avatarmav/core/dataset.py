"""The tracked dataset: frames with alpha, one fixed camera, and per frame a head pose and an expression.

On-disk format (version 1) is described in docs/dataset-format.md; conventions in docs/conventions.md.
Loading validates everything and raises :class:`DatasetError` naming the problem. Frames are decoded once
into one ``uint8`` tensor; resized copies for other training resolutions are made once and cached.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from tqdm import tqdm

from .arkit import ArkitError, ArkitTake, read_csv
from .datasetformat import (
    ARKIT_FILE,
    CONTACT_SHEET_FILE,
    DATASET_FILE,
    DEFAULT_EVAL_FRACTION,
    FACE_MODEL_FILE,
    FORMAT_NAME,
    FORMAT_VERSION,
    FRAMES_DIR,
    LANDMARKS_FILE,
    OVERLAY_FILE,
    PREPROCESS_REPORT_FILE,
)
from .errors import DatasetError
from .facemesh import EYES, IRIS_CENTRES, LOWER_OUTER_LIP, UPPER_OUTER_LIP
from .fileio import FolderKind, atomic_folder, check_tree, read_file, write_json
from .geometry import HeadPose, Intrinsics, is_rotation
from .resources import require_memory

DATASET_FOLDER = FolderKind("dataset", (
    DATASET_FILE, f"{FRAMES_DIR}/*.png", ARKIT_FILE, FACE_MODEL_FILE, LANDMARKS_FILE, PREPROCESS_REPORT_FILE,
    CONTACT_SHEET_FILE, OVERLAY_FILE,
))


EYE_POINTS = tuple(upper + lower + (IRIS_CENTRES[eye],) for eye, (upper, lower) in enumerate(EYES))  # lids, iris
LIP_POINTS = UPPER_OUTER_LIP + LOWER_OUTER_LIP


def num_eval_frames(eval_fraction: float, num_frames: int) -> int:
    """``ceil(eval_fraction * num_frames)``, immune to float round-off (0.14 * 100 is 14.000000000000002)."""
    return math.ceil(round(eval_fraction * num_frames, 6))


@dataclass
class TrackedDataset:
    """A tracked dataset held in memory.

    Attributes:
        intrinsics: the fixed camera at the native resolution.
        images: ``(N, H, W, 4)`` uint8, RGB composited over white plus alpha.
        rotations: ``(N, 3, 3)``, translations: ``(N, 3)``, scales: ``(N,)``: head poses (canonical -> camera).
        expressions: ``(N, E)`` expression coefficients.
        bbox_min, bbox_max: ``(3,)`` canonical bounding box of the head.
        eval_fraction: share of frames held out at the end of the video.
        fps: frame rate of the source video (informative).
        extra: further JSON fields written by the producer (tracker settings, etc.), kept as they are.
        fingerprint: of the ``dataset.json`` it was loaded from (:func:`fingerprint`); None when made in memory.
        focus_boxes: ``(N, K, 4)`` float32 boxes ``u0, v0, u1, v1`` in native pixels around the parts of each
            frame where training draws more rays (the eyes and the mouth, :func:`focus_boxes`); None: no such
            parts, rays drawn uniformly.
    """

    intrinsics: Intrinsics
    images: torch.Tensor
    rotations: torch.Tensor
    translations: torch.Tensor
    scales: torch.Tensor
    expressions: torch.Tensor
    bbox_min: torch.Tensor
    bbox_max: torch.Tensor
    eval_fraction: float = DEFAULT_EVAL_FRACTION
    fps: float = 25.0
    extra: dict = field(default_factory=dict)
    fingerprint: str | None = None
    focus_boxes: torch.Tensor | None = None
    _resized: dict = field(default_factory=dict, repr=False)

    @property
    def num_frames(self) -> int:
        return self.images.shape[0]

    @property
    def expression_dim(self) -> int:
        return self.expressions.shape[1]

    @property
    def resolution(self) -> int:
        """The native image width (datasets are square in practice, but need not be)."""
        return self.intrinsics.width

    @property
    def eval_indices(self) -> list[int]:
        n_eval = num_eval_frames(self.eval_fraction, self.num_frames)
        return list(range(self.num_frames - n_eval, self.num_frames))

    @property
    def train_indices(self) -> list[int]:
        return list(range(self.num_frames - len(self.eval_indices)))

    def pose(self, index: int, device=None) -> HeadPose:
        return HeadPose(
            self.rotations[index].to(device), self.translations[index].to(device), float(self.scales[index])
        )

    def intrinsics_at(self, width: int) -> Intrinsics:
        """Intrinsics at a training width (height follows the aspect ratio)."""
        height = round(width * self.intrinsics.height / self.intrinsics.width)
        return self.intrinsics.scaled_to(width, height)

    def images_at(self, width: int) -> torch.Tensor:
        """``(N, h, w, 4)`` uint8 images at ``width`` (area-averaged when smaller), computed once."""
        if width == self.intrinsics.width:
            return self.images
        if width not in self._resized:
            height = self.intrinsics_at(width).height
            out = torch.empty((self.num_frames, height, width, 4), dtype=torch.uint8)
            for start in range(0, self.num_frames, 64):
                chunk = self.images[start : start + 64].permute(0, 3, 1, 2).float()
                mode = "area" if width < self.intrinsics.width else "bilinear"
                resized = F.interpolate(chunk, size=(height, width), mode=mode)
                out[start : start + 64] = resized.round().clamp(0, 255).byte().permute(0, 2, 3, 1)
            self._resized[width] = out
        return self._resized[width]

    def save(self, path: Path, overwrite: bool = False, inputs: Iterable[Path] = ()) -> None:
        """Write the dataset folder atomically: it appears under ``path`` only once complete. ``overwrite``
        replaces only a dataset folder avatarmav made, without ``inputs`` in it (fileio.check_output_folder,
        which callers with long work before the save call first)."""
        with atomic_folder(Path(path), DATASET_FOLDER, overwrite=overwrite, inputs=inputs) as tmp:
            self.write_into(tmp)

    def write_into(self, folder: Path) -> None:
        """Write ``dataset.json`` and ``frames/`` into an existing (temporary) folder. The metadata is checked
        as :func:`load_dataset` checks it first: avatarmav never writes a dataset it would refuse to read."""
        folder = Path(folder)
        names = [f"{FRAMES_DIR}/{i:06d}.png" for i in range(self.num_frames)]
        frames = [
            {
                "image": name,
                "rotation": self.rotations[i].tolist(),
                "translation": self.translations[i].tolist(),
                "scale": float(self.scales[i]),
                "expression": self.expressions[i].tolist(),
                **({} if self.focus_boxes is None else {"focus": self.focus_boxes[i].round(decimals=2).tolist()}),
            }
            for i, name in enumerate(names)
        ]
        intr = self.intrinsics
        meta = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "width": intr.width,
            "height": intr.height,
            "camera": {"fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy},
            "bbox_min": self.bbox_min.tolist(),
            "bbox_max": self.bbox_max.tolist(),
            "expression_dim": self.expression_dim,
            "eval_fraction": self.eval_fraction,
            "fps": self.fps,
            **self.extra,
            "frames": frames,
        }
        _parse_meta(meta, folder)
        (folder / FRAMES_DIR).mkdir()

        def encode(i: int) -> None:
            Image.fromarray(self.images[i].numpy()).save(folder / names[i], compress_level=1)

        with ThreadPoolExecutor(max_workers=4) as pool:  # zlib releases the GIL: PNGs compress in parallel
            list(pool.map(encode, range(self.num_frames)))
        write_json(folder / DATASET_FILE, meta)


# ---------------------------------------------------------------------------------------------- loading

# Physically sensible magnitudes (docs/dataset-format.md): a tracker's coefficients are a few standard
# deviations at most; poses, boxes and cameras beyond these are broken numbers, not a head in front of a camera.
EXPRESSION_LIMIT = 100.0
POSE_LIMIT = 1e4  # translation (camera units) and scale
BOX_LIMIT = 1e4  # canonical head units
CAMERA_LIMIT = 1e6  # pixels
MAX_SIDE = 8192  # pixels per image side


def _require(cond: bool, message: str) -> None:
    if not cond:
        raise DatasetError(message)


def _is_numbers(value) -> bool:
    """JSON numbers, or (nested) lists of them: not strings, booleans or nulls."""
    if isinstance(value, list):
        return all(_is_numbers(v) for v in value)
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _number_array(value, shape: tuple[int, ...], what: str, limit: float | None = None) -> np.ndarray:
    """``value`` as a float64 array of ``shape``: finite JSON numbers, at most ``limit`` in magnitude."""
    _require(_is_numbers(value), f"{what} is not a list of numbers" if shape else f"{what} is not a number")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except ValueError:  # ragged lists
        raise DatasetError(f"{what} is not a list of numbers") from None
    _require(arr.shape == shape, f"{what} has shape {list(arr.shape)}, expected {list(shape)}")
    # float32 is what training computes in: 1e300 is finite here and infinite there.
    finite = np.isfinite(arr) & (np.abs(arr) <= np.finfo(np.float32).max)
    _require(bool(finite.all()), f"{what} contains NaN or infinity")
    if limit is not None:
        _require(bool((np.abs(arr) <= limit).all()),
                 f"{what} has a value beyond {limit:g} in magnitude (largest {float(np.abs(arr).max()):g})")
    return arr


def _read_meta(root: Path) -> tuple[dict, bytes]:
    """``dataset.json`` of the folder ``root``, parsed, and its bytes."""
    _require(root.exists(), f"dataset folder {root} does not exist")
    _require(root.is_dir(), f"{root} is not a folder (a dataset is a folder with {DATASET_FILE})")
    meta_path = root / DATASET_FILE
    _require(os.path.lexists(meta_path), f"{meta_path} is missing: {root} is not a tracked dataset")
    check_tree(root, DatasetError)  # a shared dataset: nothing in it leads outside it
    data = read_file(meta_path, DatasetError)
    try:
        meta = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise DatasetError(f"{meta_path} is not valid JSON: {str(exc)[:200]}") from None
    _require(isinstance(meta, dict), f"{meta_path} must hold a JSON object")
    _require(meta.get("format") == FORMAT_NAME, f"{meta_path}: 'format' must be '{FORMAT_NAME}'")
    version = meta.get("version")
    _require(
        version == FORMAT_VERSION and type(version) is int,
        f"{meta_path}: format version {version!r} is not supported (this avatarmav reads version {FORMAT_VERSION})",
    )
    return meta, data


def _parse_camera(meta: dict) -> Intrinsics:
    width, height = meta["width"], meta["height"]
    _require(
        all(isinstance(v, int) and not isinstance(v, bool) and 0 < v <= MAX_SIDE for v in (width, height)),
        f"width and height must be whole numbers from 1 to {MAX_SIDE}, got {width!r} x {height!r}",
    )
    cam = meta["camera"]
    _require(isinstance(cam, dict), "'camera' must be an object with fx, fy, cx, cy")
    values = [_number_array(cam.get(k), (), f"camera.{k}", CAMERA_LIMIT) for k in ("fx", "fy", "cx", "cy")]
    _require(values[0] > 0 and values[1] > 0, "camera focal lengths fx, fy must be positive")
    return Intrinsics(*(float(v) for v in values), width=width, height=height)


def _check_image_name(name, where: str) -> None:
    """A frame's image path must be relative and stay inside the dataset folder."""
    _require(isinstance(name, str) and name != "", f"{where}: 'image' must be a file name")
    path = PurePosixPath(name)
    _require(not path.is_absolute() and ".." not in path.parts,
             f"{where}: image {name!r} must be a path inside the dataset folder")


def _parse_frames(meta: dict, expression_dim: int) -> dict[str, np.ndarray]:
    frames = meta["frames"]
    _require(isinstance(frames, list) and len(frames) > 0, "'frames' must be a non-empty list")
    rot, trans, scale, expr, focus = [], [], [], [], []
    with_focus = isinstance(frames[0], dict) and "focus" in frames[0]
    for i, fr in enumerate(frames):
        where = f"frame {i}"
        _require(isinstance(fr, dict), f"{where}: must be an object")
        for key in ("image", "rotation", "translation", "scale", "expression"):
            _require(key in fr, f"{where}: field '{key}' is missing")
        _check_image_name(fr["image"], where)
        r = _number_array(fr["rotation"], (3, 3), f"{where}: rotation")
        _require(is_rotation(r), f"{where}: rotation is not a rotation matrix (orthonormal, determinant +1)")
        rot.append(r)
        t = _number_array(fr["translation"], (3,), f"{where}: translation", POSE_LIMIT)
        _require(t[2] > 0, f"{where}: translation z is {t[2]:g}: the head must be in front of the camera (z > 0)")
        trans.append(t)
        s = _number_array(fr["scale"], (), f"{where}: scale", POSE_LIMIT)
        _require(s > 0, f"{where}: scale must be positive, got {float(s)}")
        scale.append(s)
        n_expr = len(fr["expression"]) if isinstance(fr["expression"], list) else None
        _require(
            n_expr == expression_dim,
            f"{where}: expression has {n_expr} coefficients but expression_dim is {expression_dim}",
        )
        expr.append(_number_array(fr["expression"], (expression_dim,), f"{where}: expression", EXPRESSION_LIMIT))
        _require(("focus" in fr) == with_focus, f"{where}: 'focus' must be given for every frame or for none")
        if with_focus:
            focus.append(_parse_focus(fr["focus"], where, focus[0].shape[0] if focus else None, meta))
    arrays = {
        "rotations": np.stack(rot),
        "translations": np.stack(trans),
        "scales": np.stack(scale),
        "expressions": np.stack(expr),
    }
    if with_focus:
        arrays["focus"] = np.stack(focus)
    return arrays


MAX_FOCUS_BOXES = 8


def _parse_focus(value, where: str, count: int | None, meta: dict) -> np.ndarray:
    """A frame's ``focus``: ``K`` boxes ``[u0, v0, u1, v1]`` (1 to 8, as many as the first frame's) within the
    frame, each with ``u0 <= u1`` and ``v0 <= v1``."""
    k = len(value) if isinstance(value, list) else 0
    _require(0 < k <= MAX_FOCUS_BOXES and (count is None or k == count),
             f"{where}: focus must hold {count or f'1 to {MAX_FOCUS_BOXES}'} boxes [u0, v0, u1, v1]")
    boxes = _number_array(value, (k, 4), f"{where}: focus")
    inside = ((boxes[:, 0::2] >= 0) & (boxes[:, 0::2] <= meta["width"])).all() and \
        ((boxes[:, 1::2] >= 0) & (boxes[:, 1::2] <= meta["height"])).all()
    _require(bool(inside) and bool((boxes[:, 2:] >= boxes[:, :2]).all()),
             f"{where}: a focus box is not [u0, v0, u1, v1] within the {meta['width']}x{meta['height']} frame")
    return boxes


@dataclass
class _Meta:
    """What :func:`_parse_meta` checked, ready to build a :class:`TrackedDataset`."""

    intrinsics: Intrinsics
    arrays: dict[str, np.ndarray]
    bbox_min: np.ndarray
    bbox_max: np.ndarray
    eval_fraction: float
    fps: float


def _parse_meta(meta: dict, root: Path) -> _Meta:
    """Check every field of a dataset's metadata (docs/dataset-format.md, "What the loader checks")."""
    for key in ("width", "height", "camera", "bbox_min", "bbox_max", "expression_dim", "frames"):
        _require(key in meta, f"{root / DATASET_FILE}: required field '{key}' is missing")
    intr = _parse_camera(meta)
    expression_dim = meta["expression_dim"]
    _require(
        isinstance(expression_dim, int) and not isinstance(expression_dim, bool) and 0 < expression_dim <= 1024,
        "expression_dim must be a whole number from 1 to 1024",
    )
    bbox_min = _number_array(meta["bbox_min"], (3,), "bbox_min", BOX_LIMIT)
    bbox_max = _number_array(meta["bbox_max"], (3,), "bbox_max", BOX_LIMIT)
    _require(bool((bbox_max > bbox_min).all()), "bbox_max must be larger than bbox_min on every axis")
    eval_fraction = float(_number_array(meta.get("eval_fraction", DEFAULT_EVAL_FRACTION), (), "eval_fraction"))
    _require(0.0 <= eval_fraction < 1.0, f"eval_fraction must be in [0, 1), got {eval_fraction}")
    fps = float(_number_array(meta.get("fps", 25.0), (), "fps"))
    _require(0 < fps <= 1000, f"fps must be in (0, 1000], got {fps:g}")
    arrays = _parse_frames(meta, expression_dim)
    n = len(meta["frames"])
    _require(n - num_eval_frames(eval_fraction, n) >= 1, f"{n} frame(s) leave no training frame after the split")
    return _Meta(intr, arrays, bbox_min, bbox_max, eval_fraction, fps)


def _decode_frame(root: Path, name: str, index: int, width: int, height: int) -> np.ndarray:
    path = root / name
    # A PNG of the frame's size is at most its raw pixels and a little more (zlib's worst case, the chunks).
    limit = 2 * width * height * 4 + (1 << 16)
    data = read_file(path, DatasetError, f"frame {index}: image file {path}", max_bytes=limit)
    try:
        with Image.open(io.BytesIO(data)) as img:
            # The header's size first: a file that would decode to something else is not decoded at all.
            _require(img.size == (width, height),
                     f"frame {index}: image {path} is {img.size[0]}x{img.size[1]}, the dataset says {width}x{height}")
            img.load()
            has_alpha = img.mode in ("RGBA", "LA") or "transparency" in img.info
            rgba = np.array(img.convert("RGBA"))  # a writable copy for torch
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise DatasetError(f"frame {index}: cannot read image {path}: {exc}") from None
    _require(has_alpha, f"frame {index}: image {path} has no alpha channel (frames are RGBA PNGs)")
    return rgba


def fingerprint(meta_bytes: bytes) -> str:
    """The identity of a dataset: a hash of its ``dataset.json`` (poses, expressions, frame names, camera)."""
    return hashlib.sha256(meta_bytes).hexdigest()[:16]


def load_dataset(path: Path, progress: bool = True) -> TrackedDataset:
    """Read and validate a tracked dataset folder. Raises :class:`DatasetError` on any problem, and
    :class:`~avatarmav.core.errors.ResourceError` when its frames do not fit in memory."""
    root = Path(path)
    meta, meta_bytes = _read_meta(root)
    parsed = _parse_meta(meta, root)
    intr, arrays = parsed.intrinsics, parsed.arrays
    n = len(meta["frames"])
    require_memory(n * intr.height * intr.width * 4, f"the {n} frames of {root} ({intr.width}x{intr.height} px)",
                   torch.device("cpu"))
    images = torch.empty((n, intr.height, intr.width, 4), dtype=torch.uint8)

    def decode(i: int) -> None:
        images[i] = torch.from_numpy(_decode_frame(root, meta["frames"][i]["image"], i, intr.width, intr.height))

    # PIL releases the GIL while decoding, so threads decode PNGs in parallel.
    with ThreadPoolExecutor(max_workers=4) as pool:
        list(tqdm(pool.map(decode, range(n)), total=n, desc="loading frames", unit="frame", disable=not progress))

    known = {"format", "version", "width", "height", "camera", "bbox_min", "bbox_max", "expression_dim",
             "eval_fraction", "fps", "frames"}
    return TrackedDataset(
        intrinsics=intr,
        images=images,
        rotations=torch.from_numpy(arrays["rotations"]).float(),
        translations=torch.from_numpy(arrays["translations"]).float(),
        scales=torch.from_numpy(arrays["scales"]).float(),
        expressions=torch.from_numpy(arrays["expressions"]).float(),
        bbox_min=torch.from_numpy(parsed.bbox_min).float(),
        bbox_max=torch.from_numpy(parsed.bbox_max).float(),
        eval_fraction=parsed.eval_fraction,
        fps=parsed.fps,
        extra={k: v for k, v in meta.items() if k not in known},
        fingerprint=fingerprint(meta_bytes),
        focus_boxes=torch.from_numpy(arrays["focus"]).float() if "focus" in arrays else None,
    )


def load_arkit(path: Path, dataset: TrackedDataset | None = None) -> ArkitTake | None:
    """The ARKit take of the dataset in ``path`` (:data:`ARKIT_FILE`, one row per frame), or None when it has
    none (made before 2026-12-22, or synthetic without one); ``dataset``: the dataset already loaded from
    ``path``, else its ``dataset.json`` is read (and the folder checked), not its frames. Its row count is
    checked against the frames, and its frame rate is the dataset's (a take shorter than two seconds has no
    clock in its timecodes). :class:`DatasetError` when it cannot be read or does not match."""
    root = Path(path)
    if dataset is None:
        meta, _ = _read_meta(root)
        frames, fps = len(meta["frames"]), _parse_meta(meta, root).fps
    else:
        frames, fps = dataset.num_frames, dataset.fps
    file = root / ARKIT_FILE
    if not os.path.lexists(file):
        return None
    try:
        take = read_csv(file, follow=False)  # a regular file, no link (read_file); the folder's tree checked
    except ArkitError as exc:
        raise DatasetError(f"the dataset's {ARKIT_FILE}: {exc}") from None
    if len(take) != frames:
        raise DatasetError(f"{file} has {len(take)} rows, the dataset {frames} frames")
    return take.with_fps(fps)


def require_arkit(path: Path, dataset: TrackedDataset | None = None) -> ArkitTake:
    """:func:`load_arkit`, or :func:`missing_arkit` when the dataset has none."""
    take = load_arkit(path, dataset)
    if take is None:
        raise missing_arkit(path)
    return take


def missing_arkit(path: Path) -> DatasetError:
    """The error for a dataset in ``path`` without its ARKit take, saying how to get it."""
    return DatasetError(f"{Path(path) / ARKIT_FILE} is missing (the dataset has no {ARKIT_FILE} of its ARKit "
                        "blendshapes, which datasets made before 2026-12-22 lack): preprocess its video again")


# Margins of the focus boxes around the eyes' lids and irises (of the eye's width) and around the lips (of the
# mouth's width), in every direction: the lids' and lips' travel, the brows' lower edge, the teeth.
EYE_MARGIN, MOUTH_MARGIN = 0.35, 0.25


def focus_boxes(landmarks_px: np.ndarray, width: int, height: int) -> np.ndarray:
    """``(N, 478, 2+)`` face-mesh landmarks in pixels of ``width x height`` frames -> ``(N, 3, 4)`` boxes ``u0, v0,
    u1, v1`` around the right eye, the left eye and the mouth, within the frame."""
    boxes = []
    for points, margin in ((EYE_POINTS[0], EYE_MARGIN), (EYE_POINTS[1], EYE_MARGIN), (LIP_POINTS, MOUTH_MARGIN)):
        part = landmarks_px[:, list(points), :2]
        lo, hi = part.min(1), part.max(1)
        pad = margin * (hi[:, :1] - lo[:, :1])
        boxes.append(np.concatenate([lo - pad, hi + pad], 1))
    return clip_boxes(np.stack(boxes, 1), width, height)


def clip_boxes(boxes: np.ndarray, width: int, height: int) -> np.ndarray:
    """``(..., 4)`` boxes ``u0, v0, u1, v1`` clipped to a ``width x height`` frame, float32."""
    out = np.array(boxes, dtype=np.float32)
    out[..., 0::2] = out[..., 0::2].clip(0, width)
    out[..., 1::2] = out[..., 1::2].clip(0, height)
    return out

