"""Face tracking without a licensed face model: a person-specific linear face model built from the video.

Input: mediapipe's 478 landmarks per frame, in pixels of the square crop (x right, y down, and mediapipe's
relative depth z in the same pixel units, larger = farther). Output, per frame: a head pose (canonical ->
camera, docs/conventions.md) and a 32-dim expression vector; plus the face model itself
(neutral shape + expression basis, in canonical head units), so another person's motion can later be
transferred onto this avatar.

1. Rigid alignment: each frame's 3D landmarks are aligned (similarity, Umeyama) to their mean shape on
   landmarks that do not move with expression (forehead, nose bridge, temples, face sides).
2. Canonical frame: from the mean shape; x from the right to the left face side, y from the chin to the
   forehead, z out of the face. One head unit = half the distance between the face sides (landmarks 234, 454)
   divided by ``FACE_HALF_WIDTH``.
3. Expression basis: PCA of the aligned deformations from the neutral (mean) shape.
4. Joint refinement by perspective reprojection: poses, coefficients, basis and neutral fitted to the 2D
   landmarks with a fixed pinhole camera, a robust loss and temporal smoothness, the shapes held near the
   aligned 3D landmarks of step 1 (``mesh_weight``).
5. Coefficients re-decomposed (:func:`targeted_basis`): the first five are the openness of each eye, the
   mouth's openness and the gaze, measured on the fitted shapes, at unit variance; the rest is a PCA of what
   they leave, its first coefficient of unit variance and the others scaled by importance, a standard
   deviation as large as the motion they explain relative to the first's (so the components of landmark
   jitter in the tail stay small inputs to the avatar, while a blink, a motion of a few pixels, gets a
   coefficient of its own at full scale).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..core.errors import DatasetError
from ..core.facemesh import CHIN, FOREHEAD, LEFT_SIDE, N_LANDMARKS, RIGHT_SIDE, eye_openness, gaze, mouth_openness
from ..core.fileio import load_arrays
from ..core.geometry import Intrinsics, axis_angle_to_matrix
from .config import TrackingConfig

# Landmarks of mediapipe's face mesh that hardly move with expression: forehead, nose bridge and tip, temples,
# outer face sides, outer eye corners.
STABLE_LANDMARKS = (
    10, 151, 9, 8, 168, 6, 197, 195, 5, 4, 1, 234, 454, 127, 356, 162, 389, 21, 251, 54, 284, 103, 332, 67, 297,
    109, 338, 33, 263, 133, 362, 98, 327, 93, 323,
)
FACE_HALF_WIDTH = 0.75  # head units from the face centre to a face side: the head then spans about [-1, 1]


@dataclass
class FaceModel:
    """A linear face model in canonical head space: ``shape(theta) = neutral + sum_k theta_k basis_k``.

    ``neutral`` ``(478, 3)``, ``basis`` ``(E, 478, 3)``; coefficients are ordered by importance, the first of
    unit variance over the video the model was built from, the others scaled like the motion they explain
    (:func:`targeted_basis`).
    """

    neutral: np.ndarray
    basis: np.ndarray

    def shape(self, expressions: np.ndarray) -> np.ndarray:
        """``(N, E)`` coefficients -> ``(N, 478, 3)`` canonical landmark positions."""
        return self.neutral + np.einsum("ne,evc->nvc", expressions, self.basis)

    def save(self, path: Path) -> None:
        np.savez(path, neutral=self.neutral.astype(np.float32), basis=self.basis.astype(np.float32))

    @staticmethod
    def load(path: Path) -> "FaceModel":
        """Read a saved model, checked: ``(478, 3)`` neutral, ``(E, 478, 3)`` basis, finite numbers (nothing is
        unpickled). Raises DatasetError naming the problem."""
        arrays = load_arrays(path, ("neutral", "basis"), DatasetError)
        neutral, basis = arrays["neutral"], arrays["basis"]
        if neutral.shape != (N_LANDMARKS, 3) or basis.ndim != 3 or basis.shape[1:] != (N_LANDMARKS, 3):
            raise DatasetError(f"{path} is not a face model: neutral {list(neutral.shape)} and basis "
                               f"{list(basis.shape)}, expected [{N_LANDMARKS}, 3] and [E, {N_LANDMARKS}, 3]")
        if not (np.isfinite(neutral).all() and np.isfinite(basis).all()):
            raise DatasetError(f"{path} holds NaN or infinite values")
        return FaceModel(neutral=neutral, basis=basis)


@dataclass
class TrackingResult:
    """Per frame: ``rotations`` ``(N, 3, 3)``, ``translations`` ``(N, 3)`` (scale is 1: camera units are head
    units), ``expressions`` ``(N, E)``, ``reprojection_px`` ``(N,)`` mean landmark reprojection error in crop
    pixels, ``projected`` ``(N, 478, 2)`` model landmarks projected into the crop; and the face model."""

    rotations: np.ndarray
    translations: np.ndarray
    expressions: np.ndarray
    reprojection_px: np.ndarray
    projected: np.ndarray
    face_model: FaceModel
    intrinsics: Intrinsics


def crop_intrinsics(size: int, fov_degrees: float) -> Intrinsics:
    """The fixed pinhole camera of a square ``size`` crop with the given horizontal field of view."""
    focal = 0.5 * size / math.tan(math.radians(fov_degrees) / 2)
    return Intrinsics(focal, focal, size / 2, size / 2, size, size)


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ~ s * R @ src + t`` between ``(P, 3)`` point sets (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    u, sing, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    sign[2, 2] = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    rot = u @ sign @ vt
    scale = float(np.trace(np.diag(sing) @ sign) / xs.var(0).sum())
    return scale, rot, mu_d - scale * rot @ mu_s


def align_rigidly(points: np.ndarray, rounds: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Align every frame's ``(N, 478, 3)`` landmarks to their mean shape on the stable landmarks.

    Returns the aligned shapes ``(N, 478, 3)`` (in the frame of the mean shape) and the mean ``(478, 3)``.
    """
    stable = list(STABLE_LANDMARKS)
    reference = np.median(points, axis=0)
    for _ in range(rounds):
        aligned = np.empty_like(points)
        for i, frame in enumerate(points):
            s, rot, t = umeyama(frame[stable], reference[stable])
            aligned[i] = s * frame @ rot.T + t
        reference = aligned.mean(0)
    return aligned, reference


def canonical_frame(mean_shape: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Axes, origin and head unit of canonical space, from the mean shape in camera-like axes.

    Returns ``axes`` ``(3, 3)`` whose columns are canonical x, y, z expressed in the input frame, the origin
    ``(3,)`` (the midpoint of the face sides) and the length of one head unit in input units.
    """
    x = mean_shape[LEFT_SIDE] - mean_shape[RIGHT_SIDE]
    x /= np.linalg.norm(x)
    up = mean_shape[FOREHEAD] - mean_shape[CHIN]
    y = up - x * (up @ x)
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    origin = 0.5 * (mean_shape[LEFT_SIDE] + mean_shape[RIGHT_SIDE])
    unit = 0.5 * np.linalg.norm(mean_shape[LEFT_SIDE] - mean_shape[RIGHT_SIDE]) / FACE_HALF_WIDTH
    return np.stack([x, y, z], axis=1), origin, float(unit)


def pca_basis(deformations: np.ndarray, dim: int, relative: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """PCA of ``(N, 478, 3)`` deformations: coefficients ``(N, dim)`` and basis ``(dim, 478, 3)``.

    Components are ordered by explained variance; when the data has fewer than ``dim`` components the rest
    are zero (zero coefficients, zero basis). Coefficients have unit variance, or with ``relative`` the
    standard deviation ``std_k / std_0`` of their component's deformation relative to the first's (every basis
    vector then has the first's norm).
    """
    n = deformations.shape[0]
    flat = deformations.reshape(n, -1)
    flat = flat - flat.mean(0)
    u, sing, vt = np.linalg.svd(flat, full_matrices=False)
    k = min(dim, len(sing))
    std = sing[:k] / math.sqrt(max(n - 1, 1))
    keep = std > 1e-9 * max(std.max(initial=0.0), 1e-30)
    coeffs = np.zeros((n, dim))
    basis = np.zeros((dim, flat.shape[1]))
    norm = np.full_like(std, std[:1].max(initial=0.0)) if relative else std  # each basis vector's length
    scores = u[:, :k] * sing[:k]  # the deformations' projections onto the components
    coeffs[:, :k][:, keep] = (scores / np.where(keep, norm, 1.0))[:, keep]
    basis[:k][keep] = (vt[:k] * norm[:, None])[keep]
    return coeffs, basis.reshape(dim, -1, 3)


N_SIGNALS = 5  # expression_signals' columns


def expression_signals(shapes: np.ndarray) -> np.ndarray:
    """``(N, 478, 3)`` canonical shapes -> ``(N, N_SIGNALS)``: the openness of the right and the left eye, the mouth's
    openness and the gaze in x and y (facemesh.py), measured in the canonical x-y plane."""
    return np.concatenate([np.stack([eye_openness(shapes, 0), eye_openness(shapes, 1), mouth_openness(shapes)], -1),
                           gaze(shapes)], -1)


def targeted_basis(deformations: np.ndarray, neutral: np.ndarray, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients ``(N, dim)`` and basis ``(dim, 478, 3)`` of ``(N, 478, 3)`` deformations from ``neutral``
    whose first ones are the eyes' and the mouth's openness and the gaze (:func:`expression_signals`).

    In one PCA of the whole face the jaw's motion dominates and an eyelid's, a few pixels, is spread over
    small coefficients mixed with other motion (on lp_d10 the two that carry most of the eye openness had
    standard deviations 0.08 and 0.07, the first 1). Here the signals, each scaled to unit variance, are the
    first coefficients and their basis vectors the least-squares deformation per unit of each; what they do
    not explain is decomposed by :func:`pca_basis` (``relative``: its first unit variance, the others scaled by
    importance). A signal that hardly varies (under ``1e-6``) gets a zero coefficient. With fewer coefficients
    than signals, or too few frames, it is :func:`pca_basis` alone.
    """
    n = len(deformations)
    signals = expression_signals(neutral + deformations)
    k = signals.shape[1]
    if dim <= k or n <= k + 1:
        return pca_basis(deformations, dim, relative=True)
    spread = signals.std(0)
    coeffs = np.where(spread > 1e-6, (signals - signals.mean(0)) / np.maximum(spread, 1e-12), 0.0)
    flat = deformations.reshape(n, -1)
    flat = flat - flat.mean(0)
    basis, *_ = np.linalg.lstsq(coeffs, flat, rcond=None)
    rest_coeffs, rest_basis = pca_basis((flat - coeffs @ basis).reshape(deformations.shape), dim - k, relative=True)
    return np.concatenate([coeffs, rest_coeffs], 1), np.concatenate([basis.reshape(k, N_LANDMARKS, 3), rest_basis])


def _project(intr: Intrinsics, points_cam: torch.Tensor) -> torch.Tensor:
    z = points_cam[..., 2:3].clamp_min(1e-6)
    focal = torch.tensor([intr.fx, intr.fy], dtype=points_cam.dtype)
    centre = torch.tensor([intr.cx, intr.cy], dtype=points_cam.dtype)
    return points_cam[..., :2] / z * focal + centre


def _second_difference(x: torch.Tensor) -> torch.Tensor:
    return x[2:] - 2 * x[1:-1] + x[:-2] if x.shape[0] >= 3 else x.new_zeros(1)


# Weights of the squared second differences (per frame) of rotation (radians), translation (head units) and
# coefficients (unit variance): 0.002 rad or head units of jitter, about 0.25 px on a 512 px face, cost about
# as much as 0.2 px of landmark error; coefficient jitter of 0.05 likewise.
SMOOTHNESS_WEIGHTS = {"rotation": 1e4, "translation": 1e4, "coeffs": 10.0}


def track(landmarks_px: np.ndarray, size: int, cfg: TrackingConfig = TrackingConfig()) -> TrackingResult:
    """Fit the face model, poses and expressions to ``(N, 478, 3)`` landmarks in crop pixels (see module)."""
    intr = crop_intrinsics(size, cfg.fov_degrees)
    centred = landmarks_px.astype(np.float64) - np.array([intr.cx, intr.cy, 0.0])
    aligned, mean_shape = align_rigidly(centred)
    axes, origin, unit = canonical_frame(mean_shape)
    to_canonical = lambda p: (p - origin) @ axes / unit  # noqa: E731  (input frame -> canonical head units)
    canonical = to_canonical(aligned)
    neutral = canonical.mean(0)
    coeffs, basis = pca_basis(canonical - neutral, cfg.expression_dim)
    rot0, trans0 = _initial_poses(centred, neutral, intr)

    # Joint refinement by perspective reprojection (float64: a small problem, better conditioned). Rotations
    # are refined as small corrections R0 @ exp(delta) of the initial ones.
    target = torch.from_numpy(landmarks_px[..., :2].astype(np.float64))
    rot0_t = torch.from_numpy(rot0)
    params = {
        "rotation": torch.zeros(len(rot0), 3, dtype=torch.float64),
        "translation": torch.from_numpy(trans0),
        "coeffs": torch.from_numpy(coeffs),
        "neutral": torch.from_numpy(neutral.copy()),
        "basis": torch.from_numpy(basis.copy()),
    }
    for p in params.values():
        p.requires_grad_(True)
    neutral0, basis0 = torch.from_numpy(neutral), torch.from_numpy(basis)
    mesh = torch.from_numpy(canonical)
    optimizer = torch.optim.Adam(params.values(), lr=cfg.learning_rate)

    def rotations() -> torch.Tensor:
        return rot0_t @ axis_angle_to_matrix(params["rotation"])

    def shapes() -> torch.Tensor:
        return params["neutral"] + torch.einsum("ne,evc->nvc", params["coeffs"], params["basis"])

    def reproject(canonical_shapes: torch.Tensor) -> torch.Tensor:
        return _project(intr, canonical_shapes @ rotations().transpose(1, 2) + params["translation"][:, None])

    def huber(residual: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.huber_loss(residual, torch.zeros_like(residual), delta=cfg.huber_px)

    for _ in range(cfg.iterations):
        fitted_shapes = shapes()
        data = huber(reproject(fitted_shapes) - target)
        # The 2D landmarks leave depth free: without the 3D mesh the refined shapes moved 7x more along z than
        # mediapipe's mesh does, and traded head pitch for mouth opening (docs/preprocessing.md).
        mesh_term = huber((fitted_shapes - mesh) * unit)  # head units -> pixels of the crop
        smooth = sum(w * _second_difference(params[k]).square().sum(-1).mean() for k, w in SMOOTHNESS_WEIGHTS.items())
        prior = (params["basis"] - basis0).square().mean() + (params["neutral"] - neutral0).square().mean()
        loss = data + cfg.mesh_weight * mesh_term + cfg.smoothness * smooth + cfg.basis_regulariser * prior
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    with torch.no_grad():
        projected = reproject(shapes()).numpy()
        rot = rotations().numpy()
        trans = params["translation"].numpy().copy()
        fitted = np.einsum("ne,evc->nvc", params["coeffs"].numpy(), params["basis"].numpy())
        neutral_fit = params["neutral"].numpy().copy()
    # PCA centres the deformations: fold their mean into the neutral shape so shapes are unchanged.
    neutral_fit = neutral_fit + fitted.mean(0)
    # Unit variance for every coefficient would make the tail's landmark jitter as loud an input as the jaw:
    # scaled by importance, the cpu preset learnt 2 dB better held-out frames (docs/preprocessing.md); by
    # signal, the eyes and the mouth keep coefficients at full scale.
    if cfg.basis == "targeted":
        final_coeffs, final_basis = targeted_basis(fitted, neutral_fit, cfg.expression_dim)
    else:
        final_coeffs, final_basis = pca_basis(fitted, cfg.expression_dim, relative=True)
    errors = np.linalg.norm(projected - landmarks_px[..., :2], axis=-1).mean(-1)
    return TrackingResult(
        rotations=rot, translations=trans, expressions=final_coeffs.astype(np.float32),
        reprojection_px=errors, projected=projected, face_model=FaceModel(neutral_fit, final_basis),
        intrinsics=intr,
    )


def _initial_poses(centred_px: np.ndarray, neutral: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame pose from a similarity fit of the neutral shape to the frame's 3D landmarks.

    The similarity ``px ~ s R X + t`` (weak perspective, pixels) becomes a perspective pose: rotation ``R``,
    depth ``f / s`` (head units), and the lateral position that projects the head centre to the same pixel.
    """
    stable = list(STABLE_LANDMARKS)
    rotations, translations = [], []
    for frame in centred_px:
        s, rot, t = umeyama(neutral[stable], frame[stable])
        depth = intr.fx / s
        translations.append([t[0] * depth / intr.fx, t[1] * depth / intr.fy, depth])
        rotations.append(rot)
    return np.stack(rotations), np.asarray(translations)


# Extents of the canonical box not seen in a frontal silhouette, in head units (origin between the face sides):
# the nose tip sits about 0.7 in front, the back of the head about 1.3 behind.
BOX_FRONT, BOX_BACK = 1.0, -1.5


def head_box(
    alphas: np.ndarray, rotations: np.ndarray, translations: np.ndarray, intr: Intrinsics, margin: float = 0.08
) -> tuple[np.ndarray, np.ndarray]:
    """Canonical bounding box that holds the whole matted head (hair included) in every frame.

    The matte's pixels (alpha > 0.5) are cast onto the canonical plane ``z = 0`` (through the face sides, facing
    the camera) to measure the head's extent in x and y, with ``margin`` head units added; z comes from
    ``BOX_FRONT`` / ``BOX_BACK``, widened to the measured width for voluminous hair.

    Args:
        alphas: ``(N, H, W)`` uint8 mattes; rotations ``(N, 3, 3)``, translations ``(N, 3)``: poses (scale 1).
    Returns:
        ``bbox_min``, ``bbox_max`` ``(3,)``.
    """
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    step = max(1, alphas.shape[1] // 128)  # a 128 px grid of the matte is plenty for an extent
    for alpha, rot, trans in zip(alphas, rotations, translations):
        v, u = np.nonzero(alpha[::step, ::step] > 127)
        if len(u) == 0:
            continue
        dirs_cam = np.stack([(u * step + 0.5 - intr.cx) / intr.fx, (v * step + 0.5 - intr.cy) / intr.fy,
                             np.ones(len(u))], 1)
        origin_can, dirs_can = -rot.T @ trans, dirs_cam @ rot
        along = -origin_can[2] / np.where(np.abs(dirs_can[:, 2]) < 1e-6, 1e-6, dirs_can[:, 2])
        points = origin_can[:2] + along[:, None] * dirs_can[:, :2]
        lo = np.minimum(lo, np.percentile(points, 0.5, axis=0))
        hi = np.maximum(hi, np.percentile(points, 99.5, axis=0))
    if not np.isfinite(lo).all():
        raise ValueError("no matte pixels in any frame: cannot place the head box")
    lo, hi = lo - margin, hi + margin
    half_width = 0.5 * (hi[0] - lo[0])
    z_lo, z_hi = min(BOX_BACK, -1.1 * half_width), max(BOX_FRONT, 0.6 * half_width)
    return np.array([lo[0], lo[1], z_lo]), np.array([hi[0], hi[1], z_hi])
