"""The built-in portrait video: the astronaut photograph of scikit-image, animated into a talking clip.

``skimage.data.astronaut()`` (Eileen Collins, NASA, public domain) ships inside scikit-image, so the demo needs
no download and no user input. The clip is made by landmark-driven warping:

1. mediapipe FaceMesh finds the 478 landmarks of the still once (``x, y`` pixels, ``z`` scaled like ``x``).
2. :func:`talking_motion` draws smooth per-frame curves from a seed: speech-like mouth opening (syllables in
   phrases with pauses), blinks, eyebrow raises, a smile, and small head turns, nods and tilts.
3. :func:`animate_landmarks` moves the landmarks for one frame: jaw drop, lid closing, brow lift and mouth
   corners in the image plane, then a rigid 3D rotation of the face about a pivot behind it. A ring of points
   around the face (hair, ears, neck) turns with the head; a farther ring and the image border stay put.
4. :func:`warp_frame` fits a thin-plate spline from the moved control points back to the still's and
   resamples the photograph through it (a backward map, so every output pixel has a source), then paints the
   opened part of the mouth dark.

Everything is deterministic for a given seed (numpy's seeded generator; the still's landmarks are rounded).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
from scipy.interpolate import RBFInterpolator
from tqdm import tqdm

from ..core.errors import AvatarMavError
from ..core.facemesh import (
    BROWS,
    CHIN,
    EYES,
    FOREHEAD,
    IRIS_START,
    LOWER_INNER_LIP,
    LOWER_OUTER_LIP,
    MOUTH_CORNERS,
    UPPER_INNER_LIP,
    UPPER_OUTER_LIP,
    Landmarker,
)
from ..core.video import write_video
from .config import TalkingConfig


@dataclass
class TalkingMotion:
    """Per-frame curves, each ``(T,)``: ``mouth``, ``blink``, ``brow``, ``smile`` in [0, 1]; ``yaw``,
    ``pitch``, ``roll`` in degrees (positive yaw moves the face towards the image's left)."""

    mouth: np.ndarray
    blink: np.ndarray
    brow: np.ndarray
    smile: np.ndarray
    yaw: np.ndarray
    pitch: np.ndarray
    roll: np.ndarray

    def __len__(self) -> int:
        return len(self.mouth)


# ---------------------------------------------------------------------------------------------- motion


def _bump(t: np.ndarray, start: float, duration: float) -> np.ndarray:
    """A raised-cosine pulse: 0 outside ``[start, start + duration]``, 1 in its middle."""
    phase = np.clip((t - start) / duration, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(2 * np.pi * phase)


def _events(rng: np.random.Generator, seconds: float, gap: tuple[float, float], first: float = 0.3):
    """Start times of events separated by uniform random gaps."""
    time = first + rng.uniform(0, gap[0])
    while time < seconds:
        yield time
        time += rng.uniform(*gap)


def _smooth_angle(rng: np.random.Generator, t: np.ndarray, amplitude: float) -> np.ndarray:
    """A sum of three slow sinusoids (0.1-0.5 Hz) with random phases, peaking near ``amplitude``."""
    freqs = rng.uniform(0.1, 0.5, 3)
    phases = rng.uniform(0, 2 * np.pi, 3)
    weights = rng.uniform(0.5, 1.0, 3)
    wave = sum(w * np.sin(2 * np.pi * f * t + p) for w, f, p in zip(weights, freqs, phases))
    return amplitude * wave / weights.sum() * 1.6


def talking_motion(cfg: TalkingConfig) -> TalkingMotion:
    """Draw the curves of a clip of ``cfg.seconds`` at ``cfg.fps`` from ``cfg.seed``."""
    rng = np.random.default_rng(cfg.seed)
    frames = max(1, round(cfg.seconds * cfg.fps))
    t = np.arange(frames) / cfg.fps
    mouth = np.zeros(frames)
    phrase = rng.uniform(0.0, 0.4)
    while phrase < cfg.seconds:  # phrases of 1.2-3 s with 0.3-0.9 s pauses; about 4 syllables a second
        end = phrase + rng.uniform(1.2, 3.0)
        syllable = phrase
        while syllable < end:
            length = rng.uniform(0.16, 0.32)
            mouth = np.maximum(mouth, rng.uniform(0.3, 1.0) * _bump(t, syllable, length))
            syllable += length * rng.uniform(0.8, 1.1)
        phrase = end + rng.uniform(0.3, 0.9)
    blink = np.zeros(frames)
    for start in _events(rng, cfg.seconds, (2.0, 4.0)):
        blink = np.maximum(blink, _bump(t, start, 0.24))
    brow = np.zeros(frames)
    for start in _events(rng, cfg.seconds, (2.5, 5.0), first=1.0):
        brow = np.maximum(brow, rng.uniform(0.6, 1.0) * _bump(t, start, rng.uniform(0.6, 1.2)))
    smile = np.zeros(frames)
    for start in _events(rng, cfg.seconds, (3.0, 6.0), first=0.5):
        smile = np.maximum(smile, rng.uniform(0.6, 1.0) * _bump(t, start, rng.uniform(1.5, 2.5)))
    return TalkingMotion(
        mouth=mouth, blink=blink, brow=brow, smile=smile,
        yaw=_smooth_angle(rng, t, cfg.yaw_degrees), pitch=_smooth_angle(rng, t, cfg.pitch_degrees),
        roll=_smooth_angle(rng, t, cfg.roll_degrees),
    )


# ---------------------------------------------------------------------------------------------- the still


@lru_cache(maxsize=1)
def astronaut() -> np.ndarray:
    """``(512, 512, 3)`` uint8 RGB: scikit-image's astronaut photograph."""
    from skimage import data

    image = data.astronaut()
    image.setflags(write=False)
    return image


@lru_cache(maxsize=1)
def still_landmarks() -> np.ndarray:
    """``(478, 3)`` FaceMesh landmarks of :func:`astronaut` in pixels, rounded to 1/100 px (deterministic)."""
    with Landmarker() as landmarker:
        points = landmarker(astronaut())
    if points is None:
        raise AvatarMavError("mediapipe found no face in the astronaut photograph (is mediapipe 0.10.21 installed?)")
    points = points.round(2)
    points.setflags(write=False)
    return points


# ---------------------------------------------------------------------------------------------- landmarks


@dataclass(frozen=True)
class FaceFrame:
    """Face measures of the still: ``centre`` ``(3,)`` (mean landmark), ``height`` (forehead to chin, px),
    ``width`` (mouth-corner distance times 2.4, about the face's width)."""

    centre: np.ndarray
    height: float
    width: float

    @staticmethod
    def of(points: np.ndarray) -> "FaceFrame":
        height = float(np.linalg.norm(points[CHIN, :2] - points[FOREHEAD, :2]))
        width = 2.4 * float(np.linalg.norm(points[MOUTH_CORNERS[0], :2] - points[MOUTH_CORNERS[1], :2]))
        return FaceFrame(points.mean(axis=0), height, width)


def _rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """``(3, 3)`` rotation in image axes (x right, y down, z away): yaw about y, pitch about x, roll about z."""
    y, p, r = np.radians([yaw, pitch, roll])
    ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    return rz @ rx @ ry


def _expression_offsets(points: np.ndarray, face: FaceFrame, cfg: TalkingConfig, mouth: float, blink: float,
                        brow: float, smile: float) -> np.ndarray:
    """``(478, 2)`` image-plane displacements of the landmarks for one frame's expression."""
    x, y = points[:, 0], points[:, 1]
    offsets = np.zeros((len(points), 2))
    # Jaw: everything below the mouth drops, fully at the lower lip and chin, half at the jaw angles.
    mouth_y = points[list(UPPER_INNER_LIP), 1].mean()
    below = np.clip((y - mouth_y) / (0.2 * face.height), 0.0, 1.0)
    below[list(LOWER_INNER_LIP[1:-1] + LOWER_OUTER_LIP[1:-1])] = 1.0
    below[list(UPPER_INNER_LIP + UPPER_OUTER_LIP)] = 0.0
    lateral = 1.0 - 0.5 * np.clip(np.abs(x - face.centre[0]) / (0.5 * face.width), 0.0, 1.0) ** 2
    offsets[:, 1] += mouth * cfg.jaw_drop * face.height * below * lateral
    # Lids: each upper-lid point moves towards the lower lid below it.
    for upper, lower in EYES:
        order = np.argsort(points[list(lower), 0])
        lower_y = np.interp(points[list(upper), 0], points[list(lower), 0][order], points[list(lower), 1][order])
        offsets[list(upper), 1] += blink * cfg.blink_closure * (lower_y - points[list(upper), 1])
    # Brows: the brows rise, and the forehead above them a little, fading towards the hairline.
    brow_y = points[list(BROWS), 1].mean()
    lift = np.where(y < brow_y, np.exp(-(brow_y - y) / (0.3 * face.height)), 0.0) * 0.5
    lift[list(BROWS)] = 1.0
    offsets[:, 1] -= brow * cfg.brow_lift * face.height * lift
    # Smile: a Gaussian neighbourhood of each mouth corner moves outwards and up.
    for corner, side in zip(MOUTH_CORNERS, (-1.0, 1.0)):
        near = np.exp(-np.sum((points[:, :2] - points[corner, :2]) ** 2, axis=1) / (2 * (0.12 * face.width) ** 2))
        offsets[:, 0] += smile * cfg.smile_width * face.width * side * near
        offsets[:, 1] -= smile * 0.6 * cfg.smile_width * face.width * near
    return offsets


def _rigid(points: np.ndarray, face: FaceFrame, rotation: np.ndarray) -> np.ndarray:
    """``(N, 3)`` points rotated about a pivot behind the face (about the head's centre), image-plane result."""
    pivot = face.centre + np.array([0.0, 0.1 * face.height, 0.6 * face.width])
    return (points - pivot) @ rotation.T + pivot


def _rings(face: FaceFrame, image_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Control points beyond the landmarks: ``(M, 3)`` a ring around the head that turns with it (hair, ears,
    neck) and ``(K, 2)`` fixed points (a farther ring and the image border)."""
    angles = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    unit = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    radii = np.array([0.85 * face.width, 0.95 * face.height])
    centre = face.centre[:2] - np.array([0.0, 0.1 * face.height])  # hair: the head reaches higher than the face
    head = np.concatenate([centre + unit * radii, np.full((len(unit), 1), face.centre[2] + 0.6 * face.width)], 1)
    far = centre + unit * radii * 1.9
    edge = np.linspace(0, image_size - 1, 9)
    border = np.array([(u, v) for u in edge for v in edge if u in (edge[0], edge[-1]) or v in (edge[0], edge[-1])])
    return head, np.concatenate([far, border])


def animate_landmarks(points: np.ndarray, cfg: TalkingConfig, motion: TalkingMotion, frame: int,
                      image_size: int) -> tuple[np.ndarray, np.ndarray]:
    """The warp's control points for one frame: ``(P, 2)`` positions in the still and ``(P, 2)`` in the frame.

    The first 468 are the face landmarks (iris points left out), then the head ring, then the fixed points.
    """
    face = FaceFrame.of(points)
    offsets = _expression_offsets(points, face, cfg, motion.mouth[frame], motion.blink[frame], motion.brow[frame],
                                  motion.smile[frame])
    rotation = _rotation(motion.yaw[frame], motion.pitch[frame], motion.roll[frame])
    moved = points.copy()
    moved[:, :2] += offsets
    moved = _rigid(moved, face, rotation)
    head, fixed = _rings(face, image_size)
    source = np.concatenate([points[:IRIS_START, :2], head[:, :2], fixed])
    target = np.concatenate([moved[:IRIS_START, :2], _rigid(head, face, rotation)[:, :2], fixed])
    return source, target


# ---------------------------------------------------------------------------------------------- warping


def warp_frame(image: np.ndarray, source: np.ndarray, target: np.ndarray, step: int = 2) -> np.ndarray:
    """Resample ``(H, W, 3)`` ``image`` so that control points ``source`` ``(P, 2)`` land on ``target``.

    A thin-plate spline maps frame pixels back to still pixels (so the map has no holes); it is evaluated
    every ``step`` pixels and interpolated bilinearly between.
    """
    height, width = image.shape[:2]
    back = RBFInterpolator(target, source - target, kernel="thin_plate_spline", smoothing=1e-3)
    us, vs = np.arange(0, width + step, step, dtype=float), np.arange(0, height + step, step, dtype=float)
    grid = np.stack(np.meshgrid(us, vs), axis=-1).reshape(-1, 2)
    coarse = (grid + back(grid)).reshape(len(vs), len(us), 2).astype(np.float32)
    # Bilinear between the nodes: node (i, j) sits at pixel (i * step, j * step) of the frame.
    node_u, node_v = np.meshgrid(np.arange(width, dtype=np.float32) / step, np.arange(height, dtype=np.float32) / step)
    dense = cv2.remap(coarse, node_u, node_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return cv2.remap(image, dense[..., 0], dense[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def _contour(points: np.ndarray, upper: tuple[int, ...], lower: tuple[int, ...]) -> np.ndarray:
    return np.concatenate([points[list(upper)], points[list(lower[::-1])]])


def paint_mouth(frame: np.ndarray, open_target: np.ndarray, closed_target: np.ndarray) -> np.ndarray:
    """Darken the mouth opening: inside the inner-lip contour of ``open_target`` ``(468, 2)`` but not of
    ``closed_target`` (the same frame with the jaw shut), with a soft edge."""
    height, width = frame.shape[:2]
    scale = 4  # sub-pixel polygon edges
    masks = []
    for points in (open_target, closed_target):
        mask = np.zeros((height, width), np.uint8)
        poly = (_contour(points, UPPER_INNER_LIP, LOWER_INNER_LIP) * scale).round().astype(np.int32)
        cv2.fillPoly(mask, [poly], 255, lineType=cv2.LINE_AA, shift=2)
        masks.append(mask.astype(np.float32) / 255)
    opening = cv2.GaussianBlur(np.clip(masks[0] - masks[1], 0, 1), (0, 0), 0.8)[..., None]
    interior = np.array([70, 25, 30], np.float32)
    return (frame * (1 - opening) + interior * opening).round().astype(np.uint8)


def talking_frames(cfg: TalkingConfig, progress: bool = False):
    """Yield the clip's ``(H, W, 3)`` uint8 frames in order."""
    image, points = astronaut(), still_landmarks()
    motion = talking_motion(cfg)
    shut = replace(motion, mouth=np.zeros(len(motion)))  # the same frames with the jaw closed
    for k in tqdm(range(len(motion)), desc="animating the astronaut", unit="frame", disable=not progress):
        source, target = animate_landmarks(points, cfg, motion, k, image.shape[0])
        frame = warp_frame(image, source, target, cfg.grid_step)
        if motion.mouth[k] > 0:
            closed = animate_landmarks(points, cfg, shut, k, image.shape[0])[1]
            frame = paint_mouth(frame, target[:IRIS_START], closed[:IRIS_START])
        yield frame


def write_talking_video(out: Path, cfg: TalkingConfig = TalkingConfig(), progress: bool = True) -> int:
    """Write the clip as an mp4 (atomically); returns the number of frames."""
    if not cfg.seconds * cfg.fps >= 1:
        raise AvatarMavError(f"a clip needs at least one frame: {cfg.seconds} s at {cfg.fps} fps")
    return write_video(Path(out), talking_frames(cfg, progress), cfg.fps)
