"""``avatarmav render``: use a trained avatar. Drive it along a tracked sequence, or orbit a camera around it.

Driving (``render_driven``):

- **Self reenactment**: the driver is the run's own dataset. Its frames (by default the held-out ones) are
  rendered with their own poses and expressions, the frames an evaluation compares with the ground truth; with
  ``register``, each pose registered to the frame's matte first (:mod:`~avatarmav.use.register`).
- **Another sequence**: expressions are transferred through the two face models when both datasets have a
  ``face_model.npz`` (preprocessed videos, docs/preprocessing.md), see :func:`~avatarmav.use.transfer.transfer_shapes`, or through
  ARKit's blendshapes (``arkit.csv``, :mod:`~avatarmav.use.semantic`), as :class:`DriveConfig`'s ``through``
  says. When neither is there (synthetic datasets), the coefficients are passed through unchanged, which needs equal
  expression dims: every synthetic dataset shares the same expression semantics (theta_0 jaw, theta_1 brows,
  theta_2 blink, theta_3 cheeks). The head stays at the avatar's mean pose unless ``head_motion``, which
  applies the driver's motion relative to its own mean pose (:func:`~avatarmav.use.poses.driven_poses`).

Novel views (``render_view``, ``render_orbit``): the head turns about its canonical origin, starting from the
avatar's mean pose; equivalently the camera orbits that origin (:func:`~avatarmav.use.poses.view_pose` for the sign convention).

Frames are rendered with the avatar dataset's camera scaled to the output resolution, at the run's final
training resolution unless told otherwise (never above the dataset's own), with the run's samples per ray.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Iterable, Iterator

import cv2
import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from ..avatar.config import RunConfig
from ..avatar.model import AvatarField
from ..avatar.model.occupancy import OccupancyGrid
from ..avatar.render import render_image, require_render_memory, to_uint8
from ..avatar.runfolder import load_run
from ..core.arkit import ArkitTake, read_csv, write_csv
from ..core.dataset import (FACE_MODEL_FILE, TrackedDataset, load_arkit, load_dataset, missing_arkit,
                            require_arkit)
from ..core.errors import AvatarMavError, OutputError, RunError
from ..core.fileio import check_output_file, require_writable
from ..core.geometry import HeadPose, Intrinsics, head_angles, head_rotations
from ..core.resources import AUTO_DEVICE, resolve_device, sharing_cpu
from ..core.video import write_video
from .config import ArkitDriveConfig, DriveConfig, OrbitConfig, RenderConfig, ViewConfig
from .fidelity import SequenceFidelity, fidelity_meter, summarise
from .poses import dataset_mean_pose, driven_poses, mean_rotation, orbit_angles, relative_rotations, view_pose
from .register import register
from .semantic import Calibration, ScoreMap, retarget
from .transfer import TransferTarget, dataset_face_model, transfer_shapes


# ---------------------------------------------------------------------------------------------- the avatar


@dataclass
class Avatar:
    """A trained avatar ready to render: its field and occupancy grid, its dataset (camera, poses, expressions),
    its mean pose (the average of its training poses) and the run's samples per ray."""

    config: RunConfig
    field: AvatarField
    grid: OccupancyGrid
    dataset: TrackedDataset
    mean_pose: HeadPose
    samples: int
    device: torch.device

    @staticmethod
    def load(run_dir: Path, device: str = AUTO_DEVICE, samples: int | None = None, progress: bool = True) -> "Avatar":
        dev = resolve_device(device)
        trained, dataset = load_run(Path(run_dir), dev, progress)
        pose = dataset_mean_pose(dataset, dataset.train_indices)
        config = trained.config
        return Avatar(config, trained.field, trained.grid, dataset, pose, samples or config.train.samples_per_ray,
                      dev)

    @property
    def dataset_dir(self) -> Path:
        return Path(self.config.dataset)

    def intrinsics(self, resolution: int | None) -> Intrinsics:
        """The dataset's camera at an output width (default: the run's final training width)."""
        native = self.dataset.resolution
        if resolution is None:
            resolution = self.config.train.final_width(native)
        if not 0 < resolution <= native:
            raise AvatarMavError(
                f"resolution {resolution} is not possible: it must be positive and at most the avatar dataset's "
                f"own width, {native} px"
            )
        intr = self.dataset.intrinsics_at(resolution)
        require_render_memory(self.field, intr, self.samples)
        return intr

    def expression(self, spec: str | int | torch.Tensor | None) -> torch.Tensor:
        """``(E,)`` expression: None or ``"neutral"`` (zeros), a frame index of the avatar's dataset (an int or
        its digits), or theta."""
        dim = self.dataset.expression_dim
        if isinstance(spec, str) and spec.isdigit():
            spec = int(spec)
        if isinstance(spec, torch.Tensor):
            if spec.shape != (dim,):
                raise AvatarMavError(f"an expression has {dim} coefficients, got shape {list(spec.shape)}")
            return spec.float()
        if spec is None or spec == "neutral":
            return torch.zeros(dim)
        if isinstance(spec, int) and 0 <= spec < self.dataset.num_frames:
            return self.dataset.expressions[spec]
        raise AvatarMavError(
            f"expression {spec!r} is neither 'neutral' nor a frame index in 0..{self.dataset.num_frames - 1}"
        )

    def transfer_target(self) -> TransferTarget | None:
        """What transferring another person's expressions onto this avatar needs (:class:`TransferTarget`),
        or None when its dataset has no face model (a synthetic one)."""
        model = dataset_face_model(self.dataset_dir)
        if model is None:
            return None
        if model.basis.shape[0] != self.dataset.expression_dim:
            raise RunError(f"{self.dataset_dir / FACE_MODEL_FILE} has {model.basis.shape[0]} coefficients, the "
                           f"avatar {self.dataset.expression_dim}")
        return TransferTarget.of(model, self.dataset.expressions[self.dataset.train_indices].numpy())

    @cached_property
    def own_arkit(self) -> ArkitTake | None:
        """Its dataset's ARKit take (``arkit.csv``), or None for a dataset made without one."""
        return load_arkit(self.dataset_dir, self.dataset)

    @cached_property
    def score_map(self) -> ScoreMap | None:
        """Its coefficients from its scores (:class:`~avatarmav.use.semantic.ScoreMap`), fitted on its training
        frames with their head angles; None without its ARKit take."""
        if self.own_arkit is None:
            return None
        train = self.dataset.train_indices
        return ScoreMap.fit(self.own_arkit.scores[train], self.dataset.expressions[train].numpy(),
                            head_angles(self.dataset.rotations[train].numpy()))

    @cached_property
    def calibration(self) -> Calibration | None:
        """Its own neutral and range of each ARKit score (its training frames), or None without its take."""
        return None if self.own_arkit is None else Calibration.of(self.own_arkit.scores[self.dataset.train_indices])

    def drive_by_scores(self, scores: np.ndarray) -> torch.Tensor:
        """``(N, E)`` expressions for another person's ``(N, 52)`` ARKit scores, calibrated by their own (the
        take's) and this avatar's (module :mod:`~avatarmav.use.semantic`)."""
        if self.score_map is None:
            raise missing_arkit(self.dataset_dir)
        mine = retarget(scores, Calibration.of(scores), self.calibration)
        return torch.from_numpy(self.score_map(mine)).float()

    def render(self, intr: Intrinsics, pose: HeadPose, expression: torch.Tensor) -> torch.Tensor:
        """``(H, W, 3)`` float image in [0, 1] over white, on the CPU."""
        return self.render_rgba(intr, pose, expression)[..., :3]

    def render_rgba(self, intr: Intrinsics, pose: HeadPose, expression: torch.Tensor) -> torch.Tensor:
        """``(H, W, 4)`` colour over white and alpha, in [0, 1], on the CPU."""
        pose = HeadPose(pose.rotation.to(self.device), pose.translation.to(self.device), pose.scale)
        out = render_image(self.field, intr, pose, expression.to(self.device), self.samples, grid=self.grid)
        return torch.cat([out["rgb"], out["alpha"][..., None]], dim=-1).clamp(0, 1).cpu()

    def registered_pose(self, intr: Intrinsics, pose: HeadPose, expression: torch.Tensor,
                        matte: np.ndarray) -> tuple[HeadPose, float]:
        """``pose`` registered to a frame's ``(H, W)`` matte in [0, 1] at ``intr``'s size (register.py), and how
        far it moved the head's origin, pixels."""
        moved = register(pose, self.render_rgba(intr, pose, expression)[..., 3], matte, intr,
                         lambda at: self.render_rgba(intr, at, expression)[..., 3])
        return moved.pose, moved.shift_px


def _write_frames(
    frames: Iterable[tuple[int, np.ndarray]], count: int, out_path: Path, fps: float, cfg: RenderConfig
) -> dict:
    """Render (lazily, through ``frames``: ``(index, H x W x 3 uint8)`` pairs) into an mp4 and optional PNGs."""
    png_dir = cfg.png_dir
    if png_dir is not None:
        if png_dir.exists() and not png_dir.is_dir():
            raise OutputError(f"the PNG folder {png_dir} is a file")
        png_dir.mkdir(parents=True, exist_ok=True)
        require_writable(png_dir)
    bar = tqdm(total=count, desc="rendering", unit="frame", disable=not cfg.progress)

    def stream() -> Iterator[np.ndarray]:
        for index, rgb in sharing_cpu(frames):
            if png_dir is not None:
                Image.fromarray(rgb).save(png_dir / f"{index:06d}.png")
            bar.update(1)
            yield rgb

    start = time.perf_counter()
    try:
        written = write_video(out_path, stream(), fps)
    finally:
        bar.close()
    seconds = time.perf_counter() - start
    return {"frames": written, "seconds": round(seconds, 3), "ms_per_frame": round(1000 * seconds / written, 1),
            "out": str(out_path)}


# ---------------------------------------------------------------------------------------------- driving


def _frame_selection(driver: TrackedDataset, frames: str) -> list[int]:
    if frames == "all":
        return list(range(driver.num_frames))
    if not driver.eval_indices:
        raise AvatarMavError("the driving dataset holds no held-out frames (eval_fraction 0): use frames 'all'")
    return driver.eval_indices


def driving_expressions(avatar: Avatar, driver: TrackedDataset, driver_dir: Path, same: bool,
                        through: str = "auto") -> tuple[torch.Tensor, str]:
    """The avatar's ``(N, E)`` expressions for every driver frame, and how they were obtained: its own; through
    ARKit's blendshapes (``arkit``, docs/arkit.md); through the two face models (``face models``); or passed
    through (synthetic datasets). ``through`` chooses (:class:`DriveConfig`)."""
    if same:
        return driver.expressions, "own"
    if through == "arkit":
        return avatar.drive_by_scores(require_arkit(driver_dir, driver).scores), "arkit"
    if through == "auto" and avatar.own_arkit is not None:
        driver_take = load_arkit(driver_dir, driver)
        if driver_take is not None:
            return avatar.drive_by_scores(driver_take.scores), "arkit"
    drv_model, target = dataset_face_model(driver_dir), avatar.transfer_target()
    if drv_model is not None and target is not None:
        shapes = drv_model.shape(driver.expressions.numpy().astype(np.float64))
        return torch.from_numpy(transfer_shapes(target, drv_model.neutral, shapes)).float(), "face models"
    missing = driver_dir if drv_model is None else avatar.dataset_dir
    if through == "face-models":
        raise RunError(f"{missing / FACE_MODEL_FILE} is missing: this dataset cannot be driven through face models")
    if driver.expression_dim != avatar.dataset.expression_dim:
        raise RunError(
            f"the driving dataset has {driver.expression_dim} expression coefficients and the avatar "
            f"{avatar.dataset.expression_dim}, and they cannot be mapped: {missing / FACE_MODEL_FILE} is missing"
        )
    return driver.expressions, "passed through"


@dataclass
class DrivingSequence:
    """What a driver makes the avatar do, frame by frame: the driver's dataset and the ``indices`` of its
    frames played, the avatar's ``poses`` and ``(N, E)`` ``expressions`` for them, how the expressions were
    obtained (``mode``: ``own`` when the driver is the avatar's own dataset, ``face models`` or ``passed
    through``), whether the head moves, the driver's frame rate."""

    driver: TrackedDataset | None
    indices: list[int]
    poses: list[HeadPose]
    expressions: torch.Tensor
    mode: str
    head_motion: bool
    fps: float


def driving_sequence(avatar: Avatar, drive_dataset_dir: Path, frames: str | None = None,
                     head_motion: bool | None = None, max_frames: int | None = None,
                     progress: bool = True, through: str = "auto") -> DrivingSequence:
    """The avatar driven by a tracked dataset (module docstring), with :class:`DriveConfig`'s ``frames``,
    ``head_motion``, ``max_frames`` and ``through`` and their defaults."""
    same = Path(drive_dataset_dir).resolve() == avatar.dataset_dir.resolve()
    driver = avatar.dataset if same else load_dataset(Path(drive_dataset_dir), progress=progress)
    indices = _frame_selection(driver, frames or ("eval" if same else "all"))[:max_frames]
    expressions, mode = driving_expressions(avatar, driver, Path(drive_dataset_dir), same, through)
    head_motion = same if head_motion is None else head_motion
    if not head_motion:
        poses = [avatar.mean_pose] * len(indices)
    elif same:
        poses = [driver.pose(i) for i in indices]
    else:
        poses = driven_poses(avatar.mean_pose, driver, indices)
    return DrivingSequence(driver, indices, poses, expressions[indices], mode, head_motion, float(driver.fps))


def render_driven(run_dir: Path, drive_dataset_dir: Path, out_path: Path, cfg: DriveConfig = DriveConfig()) -> dict:
    """Render the avatar driven by a tracked sequence into an mp4 at the driver's fps (module docstring).

    Returns ``frames``, ``seconds``, ``ms_per_frame``, ``out``, ``expressions`` (``own``, ``arkit``, ``face
    models`` or ``passed through``) and ``head_motion``; with ``cfg.fidelity`` also ``fidelity``, the sequence
    measures of :func:`~avatarmav.use.fidelity.summarise` of every render against its driving frame (another
    person's landmarks are not the avatar's: the landmark error is left out then); with ``cfg.register``
    ``registered_median_shift_px``, how far the registration moved the head's origin (median over the frames).
    """
    out_path = check_output_file(out_path, ".mp4")
    avatar = Avatar.load(run_dir, cfg.device, cfg.samples, cfg.progress)
    intr = avatar.intrinsics(cfg.resolution)
    sequence = driving_sequence(avatar, Path(drive_dataset_dir), cfg.frames, cfg.head_motion, cfg.max_frames,
                                cfg.progress, cfg.through)
    if cfg.register and not (sequence.mode == "own" and sequence.head_motion):
        raise AvatarMavError("--register fits each frame's pose to its matte: it needs the avatar's own dataset as "
                             "the driver, with its head motion")
    return _render_sequence(avatar, intr, sequence, out_path, cfg, cfg.side_by_side, cfg.fidelity, cfg.register)


def render_arkit(run_dir: Path, csv_path: Path, out_path: Path, cfg: ArkitDriveConfig = ArkitDriveConfig()) -> dict:
    """Render the avatar driven by an ARKit take (a Live Link Face or plain CSV, docs/arkit.md) into an mp4 at
    the take's frame rate (``cfg.fps`` where it has none). Returns what :func:`render_driven` does, without
    ``fidelity`` (a CSV has no frames to compare with)."""
    out_path = check_output_file(out_path, ".mp4")
    take = read_csv(Path(csv_path)).with_fps(cfg.fps)
    avatar = Avatar.load(run_dir, cfg.device, cfg.samples, cfg.progress)
    intr = avatar.intrinsics(cfg.resolution)
    return _render_sequence(avatar, intr, arkit_sequence(avatar, take, cfg.head_motion, cfg.max_frames), out_path,
                            cfg)


def arkit_sequence(avatar: Avatar, take: ArkitTake, head_motion: bool = True,
                   max_frames: int | None = None) -> DrivingSequence:
    """The avatar driven by an ARKit take: its scores calibrated by the whole take (:meth:`Avatar.drive_by_scores`),
    its head's turns relative to their mean on top of the avatar's mean pose when ``head_motion`` and the take
    has head angles (the head does not move across the image: a take has no translation)."""
    count = len(take) if max_frames is None else min(len(take), max_frames)
    expressions = avatar.drive_by_scores(take.scores)[:count]
    moves = head_motion and take.head is not None
    poses = [avatar.mean_pose] * count
    if moves:
        rotations = torch.from_numpy(head_rotations(take.head)).float()
        poses = [HeadPose(r, avatar.mean_pose.translation, avatar.mean_pose.scale)
                 for r in relative_rotations(avatar.mean_pose, rotations[:count], mean_rotation(rotations))]
    return DrivingSequence(None, list(range(count)), poses, expressions, "arkit", moves, float(take.fps))


def _render_sequence(avatar: Avatar, intr: Intrinsics, sequence: DrivingSequence, out_path: Path,
                     cfg: RenderConfig, side_by_side: bool = False, fidelity: bool = False,
                     registered: bool = False) -> dict:
    """Render ``sequence`` into ``out_path``; ``side_by_side``, ``fidelity`` and ``registered`` (each pose
    registered to its frame's matte first) need its driver's frames."""
    driver, same = sequence.driver, sequence.mode == "own"
    pairs = []  # (render, driving frame) for the fidelity measure
    shifts = []  # of the registered poses, pixels

    def frames() -> Iterator[tuple[int, np.ndarray]]:
        for i, pose, expression in zip(sequence.indices, sequence.poses, sequence.expressions):
            if registered:
                matte = cv2.resize(driver.images[i, ..., 3].numpy(), (intr.width, intr.height),
                                   interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
                pose, shift = avatar.registered_pose(intr, pose, expression, matte)
                shifts.append(shift)
            rgb = to_uint8(avatar.render(intr, pose, expression))
            if not (side_by_side or fidelity):
                yield i, rgb
                continue
            truth = cv2.resize(driver.images[i, ..., :3].numpy(), (intr.width, intr.height),
                               interpolation=cv2.INTER_AREA)
            if fidelity:
                pairs.append((rgb, truth))
            yield i, np.concatenate([truth, rgb], axis=1) if side_by_side else rgb

    report = {**_write_frames(frames(), len(sequence.indices), out_path, sequence.fps, cfg),
              "expressions": sequence.mode, "head_motion": sequence.head_motion}
    if registered:
        report["registered_median_shift_px"] = float(np.median(shifts))
    if fidelity:
        report["fidelity"] = measure_sequence(pairs, landmarks=same)
    return report


def write_driver_arkit(dataset_dir: Path, out_path: Path) -> int:
    """Write a tracked dataset's ARKit take (its video's scores and head angles) as a Live Link Face CSV, so
    that one capture drives many avatars and other tools read it; returns the rows written."""
    out_path = check_output_file(out_path, ".csv")
    take = require_arkit(Path(dataset_dir))  # its dataset.json is read, not its frames
    write_csv(out_path, take)
    return len(take)


def measure_sequence(pairs: list[tuple[np.ndarray, np.ndarray]], landmarks: bool = True) -> SequenceFidelity:
    """:func:`~avatarmav.use.fidelity.summarise` of ``(render, reference)`` uint8 image pairs; without
    ``landmarks`` the landmark error is left out and the render's eyes close by their own openness (a reference
    of another person)."""
    with fidelity_meter() as measure:
        measured = [measure(render, reference) for render, reference in pairs]
    summary = summarise((m for m in measured if m is not None), own_eyes=not landmarks)
    if not landmarks:
        summary.pop("landmark_error_pct")
    return {**summary, "reference_face_missed": sum(m is None for m in measured)}


# ---------------------------------------------------------------------------------------------- novel views


def render_view(run_dir: Path, cfg: ViewConfig = ViewConfig()) -> torch.Tensor:
    """``(H, W, 3)`` render from a free camera (:class:`ViewConfig`)."""
    avatar = Avatar.load(run_dir, cfg.device, cfg.samples, progress=False)
    pose = view_pose(avatar.mean_pose, cfg.yaw_degrees, cfg.pitch_degrees)
    return avatar.render(avatar.intrinsics(cfg.resolution), pose, avatar.expression(cfg.expression))


def render_orbit(run_dir: Path, out_path: Path, cfg: OrbitConfig = OrbitConfig()) -> dict:
    """An mp4 of ``cfg.views`` views sweeping around the head (:func:`orbit_angles`) at one expression, at the
    avatar dataset's fps. Returns ``frames``, ``seconds``, ``ms_per_frame``, ``out``."""
    out_path = check_output_file(out_path, ".mp4")
    avatar = Avatar.load(run_dir, cfg.device, cfg.samples, cfg.progress)
    intr = avatar.intrinsics(cfg.resolution)
    theta = avatar.expression(cfg.expression)
    views = (
        (k, to_uint8(avatar.render(intr, view_pose(avatar.mean_pose, yaw, pitch), theta)))
        for k, (yaw, pitch) in enumerate(orbit_angles(cfg.views, cfg.yaw_degrees, cfg.pitch_degrees))
    )
    return _write_frames(views, cfg.views, out_path, avatar.dataset.fps, cfg)


def time_render(
    run_dir: Path, resolutions: Iterable[int] = (256, 512), frames: int = 2, device: str = AUTO_DEVICE
) -> dict[int, float]:
    """Milliseconds per rendered frame at each width (mean pose, neutral face), after one warm-up render.

    Any width is allowed here, above the dataset's own too: this measures cost, not quality.
    """
    avatar = Avatar.load(run_dir, device, progress=False)
    theta = avatar.expression("neutral")
    timings = {}
    for width in resolutions:
        intr = avatar.dataset.intrinsics_at(width)
        avatar.render(intr, avatar.mean_pose, theta)
        start = time.perf_counter()
        for _ in range(frames):
            avatar.render(intr, avatar.mean_pose, theta)  # returns on the CPU: GPU work has finished
        timings[width] = round(1000 * (time.perf_counter() - start) / frames, 1)
    return timings
