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
from pathlib import Path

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
    DEFAULT_FPS,
    FACE_MODEL_FILE,
    FORMAT_NAME,
    FORMAT_VERSION,
    FRAMES_DIR,
    LANDMARKS_FILE,
    MAX_DATASET_FILE_BYTES,
    OVERLAY_FILE,
    PREPROCESS_REPORT_FILE,
    num_eval_frames,
)
from .datasetschema import DatasetFile, read_dataset_file
from .errors import DatasetError
from .facemesh import EYES, IRIS_CENTRES, LOWER_OUTER_LIP, UPPER_OUTER_LIP
from .fileio import FolderKind, atomic_folder, check_tree, read_file, write_json
from .geometry import HeadPose, Intrinsics
from .resources import require_memory

DATASET_FOLDER = FolderKind("dataset", (
    DATASET_FILE, f"{FRAMES_DIR}/*.png", ARKIT_FILE, FACE_MODEL_FILE, LANDMARKS_FILE, PREPROCESS_REPORT_FILE,
    CONTACT_SHEET_FILE, OVERLAY_FILE,
))


EYE_POINTS = tuple(upper + lower + (IRIS_CENTRES[eye],) for eye, (upper, lower) in enumerate(EYES))  # lids, iris
LIP_POINTS = UPPER_OUTER_LIP + LOWER_OUTER_LIP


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
        observed: ``(u0, v0, u1, v1)`` in native pixels, the part of every frame the video saw (a head crop
            that reaches beyond the video's frame is padded, and the padding is no background: the head may be
            there); None: all of it. What the report says of a head the video cuts off (capture/coverage.py);
            training and eval use the whole frame (docs/training.md, "Where the rays go").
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
    fps: float = DEFAULT_FPS
    extra: dict = field(default_factory=dict)
    fingerprint: str | None = None
    focus_boxes: torch.Tensor | None = None
    observed: tuple[float, float, float, float] | None = None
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

    def observed_at(self, width: int) -> tuple[int, int, int, int]:
        """``(u0, v0, u1, v1)``: the pixels of a frame at a training ``width`` that lie wholly within
        :attr:`observed` (all of them when it is None), as slice bounds."""
        intr = self.intrinsics_at(width)
        if self.observed is None:
            return 0, 0, intr.width, intr.height
        s = width / self.intrinsics.width
        u0, v0, u1, v1 = self.observed
        return math.ceil(u0 * s - 1e-6), math.ceil(v0 * s - 1e-6), math.floor(u1 * s + 1e-6), math.floor(v1 * s + 1e-6)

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
            **({} if self.observed is None else {"observed": [round(float(x), 3) for x in self.observed]}),
            **self.extra,
            "frames": frames,
        }
        read_dataset_file(meta, f"the {DATASET_FILE} to write")
        (folder / FRAMES_DIR).mkdir()

        def encode(i: int) -> None:
            Image.fromarray(self.images[i].numpy()).save(folder / names[i], compress_level=1)

        with ThreadPoolExecutor(max_workers=4) as pool:  # zlib releases the GIL: PNGs compress in parallel
            list(pool.map(encode, range(self.num_frames)))
        write_json(folder / DATASET_FILE, meta)


# ---------------------------------------------------------------------------------------------- loading


def _read_meta(root: Path) -> tuple[dict, bytes]:
    """``dataset.json`` of the folder ``root``, parsed, and its bytes: a JSON object of this format and version
    (which decide the schema it is read by)."""
    _require(root.exists(), f"dataset folder {root} does not exist")
    _require(root.is_dir(), f"{root} is not a folder (a dataset is a folder with {DATASET_FILE})")
    meta_path = root / DATASET_FILE
    _require(os.path.lexists(meta_path), f"{meta_path} is missing: {root} is not a tracked dataset")
    check_tree(root, DatasetError)  # a shared dataset: nothing in it leads outside it
    data = read_file(meta_path, DatasetError, max_bytes=MAX_DATASET_FILE_BYTES)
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


def _require(cond: bool, message: str) -> None:
    if not cond:
        raise DatasetError(message)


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


def _read(root: Path) -> tuple[DatasetFile, bytes]:
    """The folder's ``dataset.json`` read by its schema, and the file's bytes."""
    meta, meta_bytes = _read_meta(root)
    return read_dataset_file(meta, str(root / DATASET_FILE)), meta_bytes


def load_dataset(path: Path, progress: bool = True) -> TrackedDataset:
    """Read and validate a tracked dataset folder. Raises :class:`DatasetError` on any problem, and
    :class:`~avatarmav.core.errors.ResourceError` when its frames do not fit in memory."""
    root = Path(path)
    meta, meta_bytes = _read(root)
    n, intr = len(meta.frames), Intrinsics(meta.camera.fx, meta.camera.fy, meta.camera.cx, meta.camera.cy,
                                           width=meta.width, height=meta.height)
    require_memory(n * intr.height * intr.width * 4, f"the {n} frames of {root} ({intr.width}x{intr.height} px)",
                   torch.device("cpu"))
    images = torch.empty((n, intr.height, intr.width, 4), dtype=torch.uint8)

    def decode(i: int) -> None:
        images[i] = torch.from_numpy(_decode_frame(root, meta.frames[i].image, i, intr.width, intr.height))

    # PIL releases the GIL while decoding, so threads decode PNGs in parallel.
    with ThreadPoolExecutor(max_workers=4) as pool:
        list(tqdm(pool.map(decode, range(n)), total=n, desc="loading frames", unit="frame", disable=not progress))

    def stacked(name: str) -> torch.Tensor:
        return torch.from_numpy(np.stack([getattr(frame, name) for frame in meta.frames])).float()

    return TrackedDataset(
        intrinsics=intr,
        images=images,
        rotations=stacked("rotation"),
        translations=stacked("translation"),
        scales=stacked("scale"),
        expressions=stacked("expression"),
        bbox_min=torch.from_numpy(meta.bbox_min).float(),
        bbox_max=torch.from_numpy(meta.bbox_max).float(),
        eval_fraction=meta.eval_fraction,
        fps=meta.fps,
        extra=dict(meta.model_extra),
        fingerprint=fingerprint(meta_bytes),
        focus_boxes=stacked("focus") if meta.frames[0].focus is not None else None,
        observed=None if meta.observed is None else tuple(float(x) for x in meta.observed),
    )


def load_arkit(path: Path, dataset: TrackedDataset | None = None) -> ArkitTake | None:
    """The ARKit take of the dataset in ``path`` (:data:`ARKIT_FILE`, one row per frame), or None when it has
    none (made before 2026-12-22, or synthetic without one); ``dataset``: the dataset already loaded from
    ``path``, else its ``dataset.json`` is read (and the folder checked), not its frames. Its row count is
    checked against the frames, and its frame rate is the dataset's (a take shorter than two seconds has no
    clock in its timecodes). :class:`DatasetError` when it cannot be read or does not match."""
    root = Path(path)
    if dataset is None:
        meta, _ = _read(root)
        frames, fps = len(meta.frames), meta.fps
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
MOUTH_FOCUS = 2  # the mouth's index among a frame's focus boxes (right eye, left eye, mouth)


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

