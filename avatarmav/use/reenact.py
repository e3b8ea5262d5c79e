"""``avatarmav render``: use a trained avatar. Drive it along a tracked sequence, or orbit a camera around it.

Driving (``render_driven``):

- **Self reenactment**: the driver is the run's own dataset. Its frames (by default the held-out ones) are
  rendered with their own poses and expressions, the frames an evaluation compares with the ground truth.
- **Another sequence**: expressions are transferred through the two face models when both datasets have a
  ``face_model.npz`` (preprocessed videos, docs/preprocessing.md), see :func:`transfer_shapes`, or through
  ARKit's blendshapes (``arkit.csv``, :mod:`~avatarmav.use.semantic`), as :class:`DriveConfig`'s ``through``
  says. When neither is there (synthetic datasets), the coefficients are passed through unchanged, which needs equal
  expression dims: every synthetic dataset shares the same expression semantics (theta_0 jaw, theta_1 brows,
  theta_2 blink, theta_3 cheeks). The head stays at the avatar's mean pose unless ``head_motion``, which
  applies the driver's motion relative to its own mean pose (:func:`driven_poses`).

Novel views (``render_view``, ``render_orbit``): the head turns about its canonical origin, starting from the
avatar's mean pose; equivalently the camera orbits that origin (:func:`view_pose` for the sign convention).

Frames are rendered with the avatar dataset's camera scaled to the output resolution, at the run's final
training resolution unless told otherwise (never above the dataset's own), with the run's samples per ray.
"""

from __future__ import annotations

import math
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
from ..capture.tracking import FaceModel, expression_signals
from ..core.arkit import ArkitTake, read_csv, write_csv
from ..core.dataset import (FACE_MODEL_FILE, TrackedDataset, load_arkit, load_dataset, missing_arkit,
                            require_arkit)
from ..core.errors import AvatarMavError, OutputError, RunError
from ..core.fileio import check_output_file, require_writable
from ..core.geometry import HeadPose, Intrinsics, axis_angle_to_matrix, head_rotations
from ..core.resources import AUTO_DEVICE, resolve_device, sharing_cpu
from ..core.video import write_video
from .config import ArkitDriveConfig, DriveConfig, OrbitConfig, RenderConfig, ViewConfig
from .fidelity import fidelity_meter, summarise
from .semantic import Calibration, ScoreMap, retarget

# Weight of the prior that keeps a transferred expression among the avatar's own (transfer_shapes),
# relative to the mean squared norm of the avatar's basis vectors.
TRANSFER_PRIOR = 0.1
COVARIANCE_FLOOR = 1e-2  # of the mean variance, added to the own coefficients' covariance (components never seen)
# How much more a unit of eye or mouth openness or gaze weighs than the landmark motion a unit coefficient makes
# (transfer_shapes): the openness is what a viewer compares, the rest of the face's motion follows it.
SIGNAL_WEIGHT = 10.0
SIGNAL_STEP = 1e-3  # coefficient step of the openness's finite differences
TRANSFER_STEPS = 3  # Gauss-Newton steps from the avatar's mean expression
TRANSFER_CHUNK = 128  # driver frames fitted together: each holds E_a stepped shapes (5 MB at 32 coefficients)


# ---------------------------------------------------------------------------------------------- poses


def mean_pose(rotations: torch.Tensor, translations: torch.Tensor, scales: torch.Tensor) -> HeadPose:
    """The average of ``(N, 3, 3)`` rotations, ``(N, 3)`` translations and ``(N,)`` scales.

    The mean rotation is :func:`mean_rotation`.
    """
    return HeadPose(mean_rotation(rotations), translations.mean(0), float(scales.mean()))


def mean_rotation(rotations: torch.Tensor) -> torch.Tensor:
    """The ``(3, 3)`` rotation nearest (Frobenius norm) to the mean of ``(N, 3, 3)`` rotations: its SVD
    projection."""
    u, _, vh = torch.linalg.svd(rotations.double().mean(0))
    fix = torch.ones(3, dtype=torch.float64)
    fix[2] = torch.linalg.det(u @ vh).sign()  # a reflection would have determinant -1
    return (u * fix @ vh).float()


def dataset_mean_pose(dataset: TrackedDataset, indices: list[int]) -> HeadPose:
    return mean_pose(dataset.rotations[indices], dataset.translations[indices], dataset.scales[indices])


def driven_poses(avatar_mean: HeadPose, driver: TrackedDataset, indices: list[int]) -> list[HeadPose]:
    """The driver's head motion relative to its mean pose, applied on top of the avatar's mean pose.

    The relative rotation ``R_rel = R_i R_mean^T`` acts in camera space, so the avatar's head turns the same
    way on screen as the driver's; translation offsets are scaled by the ratio of the mean depths (the same
    apparent motion at another distance) and scales by the driver's relative scale.
    """
    drv = dataset_mean_pose(driver, list(range(driver.num_frames)))
    depth_ratio = float(avatar_mean.translation[2] / drv.translation[2])
    rotations = relative_rotations(avatar_mean, driver.rotations[indices], drv.rotation)
    return [
        HeadPose(
            rotation,
            avatar_mean.translation + (driver.translations[i] - drv.translation) * depth_ratio,
            avatar_mean.scale * float(driver.scales[i]) / drv.scale,
        )
        for i, rotation in zip(indices, rotations)
    ]


def relative_rotations(avatar_mean: HeadPose, rotations: torch.Tensor, driver_mean: torch.Tensor) -> torch.Tensor:
    """``(N, 3, 3)`` driver rotations turned relative to the driver's mean rotation ``(3, 3)`` and applied on
    the avatar's mean: ``R_i R_mean^T R_avatar`` (:func:`driven_poses`)."""
    return rotations @ (driver_mean.T @ avatar_mean.rotation)


def view_pose(mean: HeadPose, yaw_degrees: float, pitch_degrees: float) -> HeadPose:
    """The pose seen by a camera orbiting the canonical origin, relative to ``mean``.

    The orbit is about the head's own axes: yaw about canonical ``y`` (up), pitch about canonical ``x``.
    Positive yaw moves the camera towards the head's left (canonical ``+x``), so the head's left side comes
    into view and the nose moves towards the image's left; positive pitch moves the camera up, so the head is
    seen from above and the nose moves down in the image. Yaw 0, pitch 0 is ``mean`` itself.
    Moving the camera by ``Q = R_y(yaw) R_x(-pitch)`` (canonical space) is turning the head by ``Q^T``.
    """
    yaw, pitch = math.radians(yaw_degrees), math.radians(pitch_degrees)
    camera_orbit = axis_angle_to_matrix(torch.tensor([0.0, yaw, 0.0])) @ axis_angle_to_matrix(
        torch.tensor([-pitch, 0.0, 0.0])
    )
    rotation = mean.rotation @ camera_orbit.to(mean.rotation).T
    return HeadPose(rotation, mean.translation, mean.scale)


def orbit_angles(frames: int, yaw_degrees: float, pitch_degrees: float) -> list[tuple[float, float]]:
    """``(yaw, pitch)`` per frame of a seamless loop that starts at the mean pose: yaw sweeps 0 -> +yaw ->
    -yaw -> 0 once, pitch nods twice as fast with its own (smaller) amplitude."""
    phases = [2 * math.pi * i / frames for i in range(frames)]
    return [(yaw_degrees * math.sin(p), pitch_degrees * math.sin(2 * p)) for p in phases]


# ---------------------------------------------------------------------------------------------- expressions


def _face_size(neutral: np.ndarray) -> float:
    """RMS distance of the ``(478, 3)`` neutral landmarks from their centroid."""
    return float(np.sqrt(np.square(neutral - neutral.mean(0)).sum(-1).mean()))


@dataclass
class TransferTarget:
    """The avatar's side of an expression transfer (:func:`transfer_shapes`), worked out once per avatar: its
    face model; the prior's mean ``(E,)`` and weight ``(E, E)``; the weight of the openness signals; the
    signals ``(5,)`` of its neutral and the range of its own video's signals ``(5,)`` and coefficients ``(E,)``.
    What an export carries for live driving in the page (docs/export-format.md)."""

    model: FaceModel
    mean: np.ndarray
    prior: np.ndarray
    signal_weight: float
    neutral_signals: np.ndarray
    signal_low: np.ndarray
    signal_high: np.ndarray
    low: np.ndarray
    high: np.ndarray

    @cached_property
    def basis(self) -> np.ndarray:
        """The face model's basis, ``(E, 478 * 3)`` float64: every frame's fit reads it."""
        return _flat_basis(self.model)

    @cached_property
    def gram(self) -> np.ndarray:
        """``(E, E)`` Gram matrix of :attr:`basis`, worked out once, not per frame."""
        return self.basis @ self.basis.T

    @staticmethod
    def of(avatar: FaceModel, own: np.ndarray) -> "TransferTarget":
        """The target of an avatar whose own coefficients over its video are ``own`` ``(T, E)``."""
        basis = _flat_basis(avatar)
        gram = basis @ basis.T
        neutral_signals, jac = _signals_and_jacobian(avatar, np.zeros((1, len(basis))))  # at the neutral
        own_signals = expression_signals(avatar.shape(own.astype(np.float64)))
        mean, precision = _own_distribution(own)
        return TransferTarget(
            model=avatar, mean=mean, prior=TRANSFER_PRIOR * max(np.trace(gram) / len(gram), 1e-12) * precision,
            signal_weight=SIGNAL_WEIGHT * np.trace(gram) / max(float(np.square(jac).sum()), 1e-12),
            neutral_signals=neutral_signals[0], signal_low=own_signals.min(0), signal_high=own_signals.max(0),
            low=own.min(0).astype(np.float64), high=own.max(0).astype(np.float64),
        )


def _flat_basis(model: FaceModel) -> np.ndarray:
    return model.basis.reshape(model.basis.shape[0], -1).astype(np.float64)  # (E, 478 * 3)


def transfer_expressions(driver: FaceModel, avatar: FaceModel, expressions: np.ndarray,
                         own: np.ndarray) -> np.ndarray:
    """Map ``(N, E_d)`` coefficients of the driver's face model to ``(N, E_a)`` of the avatar's, whose own
    coefficients over its video are ``own`` ``(T, E_a)``: :func:`transfer_shapes` of the driver model's shapes."""
    return transfer_shapes(TransferTarget.of(avatar, own), driver.neutral, driver.shape(expressions.astype(np.float64)))


def transfer_shapes(target: TransferTarget, driver_neutral: np.ndarray, driver_shapes: np.ndarray) -> np.ndarray:
    """The avatar's ``(N, E_a)`` coefficients for ``(N, 478, 3)`` canonical landmark shapes of a driver whose
    neutral shape is ``driver_neutral`` ``(478, 3)``.

    One least-squares fit of three terms. (1) Each frame's landmark deformation from the driver's neutral,
    ``d = shape - driver_neutral``, scaled by the ratio of the face sizes (about 1: both are in head units
    normalised by the face width): ``||B^T theta_a - d||^2`` with the avatar's basis ``B`` ``(E_a, 478 * 3)``.
    (2) The eyes' and the mouth's openness and the gaze
    (:func:`~avatarmav.capture.tracking.expression_signals`, ratios that compare across faces): the driver's change
    from its neutral is added to the avatar's neutral's, kept within the range the avatar's own video shows,
    and matched with the weight :data:`SIGNAL_WEIGHT` (relative to the landmark motion of a unit coefficient,
    at the avatar's neutral), by :data:`TRANSFER_STEPS` Gauss-Newton steps (:func:`_fit_frames`).
    (3) A Gaussian prior from the avatar's own coefficients, ``TRANSFER_PRIOR`` times the mean squared norm of
    the basis vectors times the squared Mahalanobis distance to their mean: the avatar renders well only the
    combinations of coefficients its video showed (a least-squares fit alone gave combinations 3x farther out
    than any training frame, and blurred, squinting renders), and a component the video never moved stays at
    its mean. Each coefficient is then clipped to the range of the avatar's own: further out is far from
    anything the avatar was trained on.
    """
    driver_neutral = driver_neutral.astype(np.float64)
    shapes = driver_shapes.astype(np.float64)
    scale = _face_size(target.model.neutral) / _face_size(driver_neutral)
    deform = (scale * (shapes - driver_neutral)).reshape(len(shapes), -1)
    driven = expression_signals(shapes) - expression_signals(driver_neutral[None])[0]
    wanted = np.clip(target.neutral_signals + driven, target.signal_low, target.signal_high)  # (N, 5)
    theta = np.concatenate([
        _fit_frames(target, deform[part], wanted[part])
        for part in np.array_split(np.arange(len(shapes)), max(1, -(-len(shapes) // TRANSFER_CHUNK)))
    ])
    return np.clip(theta, target.low, target.high)


def _own_distribution(own: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean ``(E,)`` and inverse covariance ``(E, E)`` of ``(T, E)`` coefficients, the covariance floored by
    :data:`COVARIANCE_FLOOR` (a short video has fewer frames than coefficients)."""
    own = own.astype(np.float64)
    cov = np.cov(own.T, bias=True).reshape(own.shape[1], own.shape[1])
    floor = COVARIANCE_FLOOR * max(float(np.trace(cov)) / len(cov), 1e-12)
    return own.mean(0), np.linalg.inv(cov + floor * np.eye(len(cov)))


def _fit_frames(target: TransferTarget, deform: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Gauss-Newton steps of :func:`transfer_shapes`' fit for ``(N, 478 * 3)`` deformations and ``(N, 5)``
    wanted signals: the openness is a ratio, linear only near a shape."""
    basis, gram = target.basis, target.gram
    theta = np.tile(target.mean, (len(deform), 1))
    for _ in range(TRANSFER_STEPS):
        signals, jac = _signals_and_jacobian(target.model, theta)  # (N, 5), (N, E_a, 5)
        normal = gram + target.prior + target.signal_weight * jac @ jac.transpose(0, 2, 1)
        rhs = (deform - theta @ basis) @ basis.T + target.signal_weight * np.einsum("nes,ns->ne", jac, wanted - signals)
        step = rhs - (theta - target.mean) @ target.prior
        theta = theta + np.linalg.solve(normal, step[..., None])[..., 0]
    return theta


def _signals_and_jacobian(model: FaceModel, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`~avatarmav.capture.tracking.expression_signals` of ``model.shape(theta)`` for ``(N, E)`` coefficients,
    ``(N, S)``, and their derivatives by each coefficient, ``(N, E, S)`` (forward differences)."""
    shapes = model.shape(theta)  # (N, 478, 3)
    signals = expression_signals(shapes)
    stepped = shapes[:, None] + SIGNAL_STEP * model.basis.astype(np.float64)[None]  # (N, E, 478, 3)
    moved = expression_signals(stepped.reshape(-1, *shapes.shape[1:])).reshape(*stepped.shape[:2], -1)
    return signals, (moved - signals[:, None]) / SIGNAL_STEP


def _face_model(dataset_dir: Path) -> FaceModel | None:
    path = Path(dataset_dir) / FACE_MODEL_FILE
    return FaceModel.load(path) if path.exists() else None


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
        model = _face_model(self.dataset_dir)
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
        frames; None without its ARKit take."""
        if self.own_arkit is None:
            return None
        train = self.dataset.train_indices
        return ScoreMap.fit(self.own_arkit.scores[train], self.dataset.expressions[train].numpy())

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
        pose = HeadPose(pose.rotation.to(self.device), pose.translation.to(self.device), pose.scale)
        out = render_image(self.field, intr, pose, expression.to(self.device), self.samples, grid=self.grid)
        return out["rgb"].clamp(0, 1).cpu()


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
    drv_model, target = _face_model(driver_dir), avatar.transfer_target()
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
    person's landmarks are not the avatar's: the landmark error is left out then).
    """
    out_path = check_output_file(out_path, ".mp4")
    avatar = Avatar.load(run_dir, cfg.device, cfg.samples, cfg.progress)
    intr = avatar.intrinsics(cfg.resolution)
    sequence = driving_sequence(avatar, Path(drive_dataset_dir), cfg.frames, cfg.head_motion, cfg.max_frames,
                                cfg.progress, cfg.through)
    return _render_sequence(avatar, intr, sequence, out_path, cfg, cfg.side_by_side, cfg.fidelity)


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
                     cfg: RenderConfig, side_by_side: bool = False, fidelity: bool = False) -> dict:
    """Render ``sequence`` into ``out_path``; ``side_by_side`` and ``fidelity`` need its driver's frames."""
    driver, same = sequence.driver, sequence.mode == "own"
    pairs = []  # (render, driving frame) for the fidelity measure

    def frames() -> Iterator[tuple[int, np.ndarray]]:
        for i, pose, expression in zip(sequence.indices, sequence.poses, sequence.expressions):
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


def measure_sequence(pairs: list[tuple[np.ndarray, np.ndarray]], landmarks: bool = True) -> dict:
    """:func:`~avatarmav.use.fidelity.summarise` of ``(render, reference)`` uint8 image pairs; without
    ``landmarks`` the landmark error is left out (a reference of another person)."""
    with fidelity_meter() as measure:
        measured = [measure(render, reference) for render, reference in pairs]
    summary = summarise(m for m in measured if m is not None)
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
