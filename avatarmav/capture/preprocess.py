"""Per-frame image work of ``avatarmav preprocess``: one fixed head crop per video, landmarks and matte.

Two passes over the frames of a video (tracking of pose and expression is done afterwards, elsewhere):

1. :func:`find_head_crop` runs mediapipe's full-range face detector on every selected frame and chooses one
   square :class:`CropBox` that holds the whole head (hair, ears, chin, a little neck) in every frame. A fixed
   crop keeps one fixed camera for the whole dataset. It may reach outside the frame; the outside is white.
2. :class:`FrameProcessor` crops each frame to ``size x size`` (:meth:`FrameProcessor.process_source`) and
   returns its 478 FaceMesh landmarks and an RGBA image: a selfie-segmentation matte, cut below the jaw line
   (the torso does not move with the head, so the avatar must not learn it), without the parts not joined to
   the face, zero on the padding, composited over white.

Image axes follow docs/conventions.md: arrays are ``H x W x C``, pixel ``(u, v)`` covers
``[u, u+1) x [v, v+1)``; all point coordinates here are continuous ``(x, y)`` = ``(u, v)`` in that sense.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

from ..core.errors import PreprocessError
from ..core.facemesh import CHIN, FOREHEAD, JAW_ANGLES, quiet_native_logs
from .config import PreprocessConfig

OPAQUE = 0.99  # alpha from which a pixel is the head's inside (refine_matte makes the inside exactly 1)


# ---------------------------------------------------------------------------------------------- the crop


@dataclass(frozen=True)
class CropBox:
    """A square region ``[x0, x0 + side) x [y0, y0 + side)`` of the source frame, in source pixels.

    It may extend beyond the frame; :meth:`crop` fills the outside with white.
    """

    x0: float
    y0: float
    side: float

    def to_crop(self, points: np.ndarray, size: int) -> np.ndarray:
        """``(..., 2)`` source points -> crop points at ``size`` (extra columns such as z are scaled too)."""
        out = np.array(points, dtype=np.float64) * (size / self.side)
        out[..., 0] -= self.x0 * size / self.side
        out[..., 1] -= self.y0 * size / self.side
        return out

    def to_source(self, points: np.ndarray, size: int) -> np.ndarray:
        """``(..., 2)`` crop points at ``size`` -> source points; the inverse of :meth:`to_crop`."""
        out = np.array(points, dtype=np.float64) * (self.side / size)
        out[..., 0] += self.x0
        out[..., 1] += self.y0
        return out

    def inside(self, width: int, height: int) -> bool:
        """Whether the crop lies entirely within a ``width x height`` frame (no padding needed)."""
        return self.x0 >= 0 and self.y0 >= 0 and self.x0 + self.side <= width and self.y0 + self.side <= height

    def crop(self, rgb: np.ndarray, size: int) -> np.ndarray:
        """``(H, W, 3)`` uint8 frame -> ``(size, size, 3)`` uint8 crop, white outside the frame.

        Downscaling goes through an area resize first (a plain bilinear warp would alias hair); the
        remaining sub-pixel shift and scale is one bilinear warp.
        """
        scale = self.side / size  # source pixels per crop pixel
        src, ox, oy = rgb, 0.0, 0.0
        kx = ky = 1.0  # crop pixels per pixel of ``src``
        if scale > 1.25:  # below that, bilinear sampling still touches every source pixel
            # Area-resize only the region of interest (plus a pixel), padded white where it leaves the frame.
            ix0, iy0 = math.floor(self.x0) - 1, math.floor(self.y0) - 1
            ix1, iy1 = math.ceil(self.x0 + self.side) + 1, math.ceil(self.y0 + self.side) + 1
            region = _padded_region(rgb, ix0, iy0, ix1, iy1)
            w, h = max(1, round((ix1 - ix0) / scale)), max(1, round((iy1 - iy0) / scale))
            src = cv2.resize(region, (w, h), interpolation=cv2.INTER_AREA)
            ox, oy = ix0, iy0
            kx, ky = w / (ix1 - ix0), h / (iy1 - iy0)
        # Continuous map from ``src`` to crop: c = q * (1 / (k * scale)) + (o - x0) / scale; pixel indices are
        # continuous coordinates minus 0.5, hence the 0.5 terms.
        ax, ay = 1 / (kx * scale), 1 / (ky * scale)
        bx, by = (ox - self.x0) / scale + 0.5 * ax - 0.5, (oy - self.y0) / scale + 0.5 * ay - 0.5
        matrix = np.array([[ax, 0.0, bx], [0.0, ay, by]], dtype=np.float64)
        return cv2.warpAffine(src, matrix, (size, size), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=(255, 255, 255))

    def coverage(self, width: int, height: int, size: int) -> np.ndarray:
        """``(size, size)`` float32: the share of each crop pixel that lies inside the ``width x height`` frame.

        The white padding outside the frame is no background the segmenter knows: below a chin at the frame's
        edge it reads as more torso. Multiplying alpha by this keeps the padding transparent.
        """
        centres = np.arange(size, dtype=np.float64) + 0.5
        u0, v0, u1, v1 = self.frame_in_crop(width, height, size)

        def axis(lo: float, hi: float) -> np.ndarray:  # frame [lo, hi) in crop pixels -> per-pixel overlap
            return np.clip(np.minimum(centres + 0.5, hi) - np.maximum(centres - 0.5, lo), 0.0, 1.0)

        return np.outer(axis(v0, v1), axis(u0, u1)).astype(np.float32)

    def frame_in_crop(self, width: int, height: int, size: int, clip: bool = False) -> tuple[float, ...]:
        """``(u0, v0, u1, v1)``: a ``width x height`` frame in the pixels of the crop at ``size``; ``clip``: the
        part of it within the crop (the crop's pixels that saw the video)."""
        scale = size / self.side
        box = (-self.x0 * scale, -self.y0 * scale, (width - self.x0) * scale, (height - self.y0) * scale)
        return tuple(float(np.clip(x, 0, size)) for x in box) if clip else box

    def as_dict(self) -> dict:
        return {"x0": float(self.x0), "y0": float(self.y0), "side": float(self.side)}


def _padded_region(rgb: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
    """``rgb[y0:y1, x0:x1]`` where indices outside the frame read as white."""
    height, width = rgb.shape[:2]
    out = np.full((y1 - y0, x1 - x0, rgb.shape[2]), 255, dtype=rgb.dtype)
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = rgb[sy0:sy1, sx0:sx1]
    return out


# ---------------------------------------------------------------------------------------------- pass 1


def _warmed_up(model):
    """Run a model once on a blank image (inside :func:`quiet_native_logs`): its first call logs too."""
    model.process(np.zeros((64, 64, 3), np.uint8))
    return model


def make_face_detector(cfg: PreprocessConfig):
    """Mediapipe's full-range face detector (it finds small faces in wide shots, unlike FaceMesh's own)."""
    import mediapipe as mp  # here: importing it takes a second, and the models are needed only here

    with quiet_native_logs():
        detector = mp.solutions.face_detection.FaceDetection(
            model_selection=1, min_detection_confidence=cfg.min_detection_confidence
        )
        return _warmed_up(detector)


def detect_face(detector, rgb: np.ndarray, detect_width: int) -> np.ndarray | None:
    """The largest face in an ``(H, W, 3)`` uint8 frame as ``(4,)`` ``x0, y0, x1, y1`` source pixels, or None.

    Frames wider than ``detect_width`` are downscaled first: the detector works at 192 px anyway.
    """
    height, width = rgb.shape[:2]
    small = rgb
    if width > detect_width:
        small = cv2.resize(rgb, (detect_width, max(1, round(height * detect_width / width))),
                           interpolation=cv2.INTER_AREA)
    result = detector.process(small)
    if not result.detections:
        return None
    boxes = [d.location_data.relative_bounding_box for d in result.detections]
    box = max(boxes, key=lambda b: b.width * b.height)
    return np.array([box.xmin * width, box.ymin * height,
                     (box.xmin + box.width) * width, (box.ymin + box.height) * height])


def grow_to_head(face: np.ndarray, cfg: PreprocessConfig) -> np.ndarray:
    """``(4,)`` face detector box ``x0, y0, x1, y1`` -> the box of the whole head, grown by the margins."""
    w, h = face[2] - face[0], face[3] - face[1]
    return np.array([face[0] - cfg.head_side * w, face[1] - cfg.head_top * h,
                     face[2] + cfg.head_side * w, face[3] + cfg.head_bottom * h])


def robust_union(boxes: np.ndarray, percentile: float) -> np.ndarray:
    """``(N, 4)`` boxes -> ``(4,)`` box reaching the ``percentile``-th most extreme value on each side."""
    return np.array([np.percentile(boxes[:, 0], percentile), np.percentile(boxes[:, 1], percentile),
                     np.percentile(boxes[:, 2], 100 - percentile), np.percentile(boxes[:, 3], 100 - percentile)])


def square_around(box: np.ndarray) -> CropBox:
    """The smallest square with the same centre that contains ``box`` (``x0, y0, x1, y1``)."""
    side = float(max(box[2] - box[0], box[3] - box[1]))
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    return CropBox(float(cx - side / 2), float(cy - side / 2), side)


def find_head_crop(frames: Iterable[tuple[int, np.ndarray]], cfg: PreprocessConfig,
                   source: str = "the video") -> tuple[CropBox, dict[int, bool]]:
    """Pass 1: one fixed square crop holding the whole head in every frame.

    Args:
        frames: ``(index, rgb)`` pairs, ``rgb`` ``(H, W, 3)`` uint8 (e.g. from ``video.read_frames``).
        source: names the video in error messages.

    Returns:
        The crop, in source pixels, and for every frame index whether a face was detected.

    Raises:
        PreprocessError: no face in any frame, or in fewer than ``cfg.min_face_frames`` frames.
    """
    found: dict[int, bool] = {}
    boxes = []
    with make_face_detector(cfg) as detector:
        for index, rgb in frames:
            face = detect_face(detector, rgb, cfg.detect_width)
            found[index] = face is not None
            if face is not None:
                boxes.append(grow_to_head(face, cfg))
    if not boxes:
        raise PreprocessError(f"no face found in {source}")
    require_enough_frames(len(boxes), len(found), cfg, source, "a face was detected")
    return square_around(robust_union(np.stack(boxes), cfg.outlier_percentile)), found


def require_enough_frames(num_usable: int, num_frames: int, cfg: PreprocessConfig, source: str = "the video",
                          what: str = "a face was found") -> None:
    """Raise :class:`PreprocessError` when fewer than ``cfg.min_face_frames`` frames are usable."""
    if num_usable < cfg.min_face_frames:
        raise PreprocessError(
            f"{what} in only {num_usable} of {num_frames} frames of {source}; at least {cfg.min_face_frames} "
            f"are needed (choose a longer part of the video or lower min_face_frames)"
        )


# ---------------------------------------------------------------------------------------------- pass 2


@dataclass
class FrameResult:
    """One processed crop: ``rgba`` ``(size, size, 4)`` uint8 (RGB composited over white, alpha 255 on the
    head) and ``landmarks`` ``(478, 3)`` float32 in crop pixels (``x`` right, ``y`` down, mediapipe's ``z``
    scaled like ``x``: negative is closer to the camera)."""

    rgba: np.ndarray
    landmarks: np.ndarray


class FrameProcessor:
    """The mediapipe models of pass 2, created once per video (FaceMesh tracks from frame to frame).

    Use as a context manager, or call :meth:`close`. Frames must be given in video order.
    """

    def __init__(self, cfg: PreprocessConfig):
        import mediapipe as mp  # see make_face_detector

        self.cfg = cfg
        with quiet_native_logs():
            # A blank warm-up frame finds no face, so FaceMesh's video-mode tracking starts fresh.
            self.landmarker = _warmed_up(mp.solutions.face_mesh.FaceMesh(
                static_image_mode=False, max_num_faces=1, refine_landmarks=True,
                min_detection_confidence=cfg.min_detection_confidence,
                min_tracking_confidence=cfg.min_tracking_confidence,
            ))
            self.segmenter = _warmed_up(mp.solutions.selfie_segmentation.SelfieSegmentation(model_selection=0))
        self._coverage_key: tuple | None = None
        self._coverage: np.ndarray | None = None

    def process(self, rgb_crop: np.ndarray, coverage: np.ndarray | None = None) -> FrameResult | str:
        """See :func:`process_frame`."""
        return process_frame(rgb_crop, self.landmarker, self.segmenter, self.cfg, coverage)

    def process_source(self, rgb: np.ndarray, crop: CropBox) -> FrameResult | str:
        """Crop an ``(H, W, 3)`` uint8 source frame to ``cfg.size`` and process it; the padding gets alpha 0."""
        height, width = rgb.shape[:2]
        key = (width, height, crop)
        if self._coverage_key != key:  # the crop is fixed per video: compute its coverage once
            self._coverage = None if crop.inside(width, height) else crop.coverage(width, height, self.cfg.size)
            self._coverage_key = key
        return self.process(crop.crop(rgb, self.cfg.size), self._coverage)

    def close(self) -> None:
        self.landmarker.close()
        self.segmenter.close()

    def __enter__(self) -> FrameProcessor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def process_frame(rgb_crop: np.ndarray, landmarker, segmenter, cfg: PreprocessConfig,
                  coverage: np.ndarray | None = None) -> FrameResult | str:
    """Pass 2 on one ``(size, size, 3)`` uint8 crop: landmarks and matted RGBA, or the reason it is unusable.

    ``coverage``: ``(size, size)`` share of each pixel inside the source frame (:meth:`CropBox.coverage`);
    alpha is multiplied by it so that padding is never head. None when the crop lies inside the frame.
    """
    size = rgb_crop.shape[0]
    rgb_crop = np.ascontiguousarray(rgb_crop)
    result = landmarker.process(rgb_crop)
    if not result.multi_face_landmarks:
        return "no face"
    landmarks = np.array([(p.x, p.y, p.z) for p in result.multi_face_landmarks[0].landmark],
                         dtype=np.float32) * size
    mask = segmenter.process(rgb_crop).segmentation_mask
    alpha = keep_head(refine_matte(mask, rgb_crop, cfg) * neck_cut(landmarks, size, cfg), landmarks, cfg)
    if coverage is not None:
        alpha *= coverage
    return FrameResult(composite_over_white(rgb_crop, alpha), landmarks)


def refine_matte(mask: np.ndarray, rgb: np.ndarray, cfg: PreprocessConfig) -> np.ndarray:
    """``(H, W)`` soft segmentation mask -> ``(H, W)`` float32 alpha: 0 and 1 away from edges, soft at edges.

    The guided filter snaps the model's low-resolution edge to the image's edges (hair strands); it is run on
    the grey image, which is five times cheaper than on colour and sharper at the edges.
    """
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255
    radius = max(1, round(cfg.matte_radius * rgb.shape[1]))
    smooth = cv2.ximgproc.guidedFilter(grey, mask.astype(np.float32), radius, cfg.matte_eps)
    return np.clip((smooth - cfg.matte_low) / (cfg.matte_high - cfg.matte_low), 0.0, 1.0).astype(np.float32)


def keep_head(alpha: np.ndarray, landmarks: np.ndarray, cfg: PreprocessConfig) -> np.ndarray:
    """``(H, W)`` alpha -> the same with the parts not joined to the face, and wide soft bands, faded out.

    The segmenter calls patches of a busy background (a lamp, a poster, a hand) person now and then, or is
    unsure over a wide band beside the head (alpha about 0.5 over tens of pixels: a grey blob once composited);
    the neck cut parts the shoulders from the head. The head is the opaque parts (alpha 1) on which a
    ``(478, 2+)`` landmark lies; alpha is kept within ``keep_radius`` times the width of it and faded out
    linearly to zero at twice that distance. A hair edge is a few pixels wide and stays.
    """
    _, labels = cv2.connectedComponents((alpha >= OPAQUE).astype(np.uint8), connectivity=8)
    height, width = alpha.shape
    cols = np.clip(landmarks[:, 0].astype(np.int64), 0, width - 1)
    rows = np.clip(landmarks[:, 1].astype(np.int64), 0, height - 1)
    face_parts = np.unique(labels[rows, cols])
    if not face_parts.any():  # the face itself is not opaque: no part can be told from the head
        return alpha
    outside = (~np.isin(labels, face_parts[face_parts > 0])).astype(np.uint8)
    distance = cv2.distanceTransform(outside, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)  # px from the head
    radius = max(1.0, cfg.keep_radius * width)
    return alpha * np.clip(2.0 - distance / radius, 0.0, 1.0)


def neck_cut(landmarks: np.ndarray, size: int, cfg: PreprocessConfig) -> np.ndarray:
    """``(size, size)`` float32: 1 above the lowered jaw line, 0 below, a linear ramp in between.

    The jaw line is the lower boundary of the convex hull of the ``(478, 2+)`` landmarks: in a frontal view
    the face oval from ear to ear through the chin; in a turned head the projected far-side jaw folds inwards
    and the hull follows the visible silhouette (chin to cheek or nose) instead, leaving no neck under it.
    The hull's part is lowered by ``neck_margin`` face heights. Beyond the hull the line continues
    horizontally to the image sides at the height of the jaw angle on that side: the hull's outermost points
    are at eye height and would cut the ear lobes and the hair beside them, and any lower (a margin more)
    keeps collars and shoulders in wide shots. Between the jaw angle and the hull's side the line is never
    above the jaw angle's height either: the hull rises there towards eye height, and followed alone it cut a
    notch, a thin seam of background, where the face oval meets the hair beside it.
    """
    face_height = float(np.linalg.norm(landmarks[FOREHEAD] - landmarks[CHIN]))  # 3D: stable when nodding
    margin = cfg.neck_margin * face_height
    hull = cv2.convexHull(np.ascontiguousarray(landmarks[:, :2], dtype=np.float32))[:, 0].astype(np.float64)
    outline = np.vstack([hull, hull[:1]])
    jaw = landmarks[list(JAW_ANGLES), :2]
    left, right = jaw[np.argmin(jaw[:, 0])], jaw[np.argmax(jaw[:, 0])]  # by image side, so roll is fine
    cut = _lower_envelope(outline + [0.0, margin], np.arange(size) + 0.5, left, right)
    ramp = max(cfg.cut_ramp * size, 1.0)
    v = np.arange(size, dtype=np.float32)[:, None] + 0.5
    return np.clip((cut.astype(np.float32)[None, :] - v) * (1.0 / ramp) + 0.5, 0.0, 1.0)


def _lower_envelope(outline: np.ndarray, u: np.ndarray, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """``(K, 2)`` polyline -> ``(len(u),)`` its largest ``y`` over each ``x`` in ``u``, and at least ``left``'s
    ``y`` left of ``left`` (an ``(x, y)`` point), ``right``'s right of ``right``.

    Left of the polyline it is ``max(left y, y of the leftmost point)``, right of it likewise.
    """
    a, b = outline[:-1], outline[1:]
    lo, hi = np.minimum(a[:, 0], b[:, 0]), np.maximum(a[:, 0], b[:, 0])
    dx = b[:, :1] - a[:, :1]
    t = (u[None, :] - a[:, :1]) / np.where(np.abs(dx) < 1e-9, 1e-9, dx)
    y = a[:, 1:] + np.clip(t, 0.0, 1.0) * (b[:, 1:] - a[:, 1:])
    covered = (u[None, :] >= lo[:, None]) & (u[None, :] <= hi[:, None])
    cut = np.where(covered, y, -np.inf).max(axis=0)
    first, last = outline[np.argmin(outline[:, 0])], outline[np.argmax(outline[:, 0])]
    cut = np.where(u < first[0], max(left[1], first[1]), np.where(u <= left[0], np.maximum(cut, left[1]), cut))
    return np.where(u > last[0], max(right[1], last[1]), np.where(u >= right[0], np.maximum(cut, right[1]), cut))


def composite_over_white(rgb: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` uint8 and ``(H, W)`` float32 alpha in ``[0, 1]`` -> ``(H, W, 4)`` uint8, RGB over white."""
    alpha = alpha.astype(np.float32, copy=False)
    white = np.full_like(rgb, 255)
    blended = cv2.blendLinear(rgb, white, alpha, 1.0 - alpha)  # 15x faster than the numpy expression
    return cv2.merge([*cv2.split(blended), cv2.convertScaleAbs(alpha, alpha=255.0)])


# ---------------------------------------------------------------------------------------------- overlay


def draw_overlay(rgba: np.ndarray, landmarks: np.ndarray | None, extra_points: np.ndarray | None = None
                 ) -> np.ndarray:
    """``(S, S, 4)`` uint8 frame -> ``(S, S, 3)`` uint8 RGB for a human check.

    Draws the matte edge (alpha = 0.5) in magenta, the ``(478, 2+)`` landmarks (crop pixels) in cyan and
    ``extra_points`` ``(M, 2+)`` (e.g. reprojected model points) in orange. Red, green and blue stay free for
    pose axes.
    """
    out = np.ascontiguousarray(rgba[..., :3]).copy()
    thickness = max(1, out.shape[0] // 256)
    contours, _ = cv2.findContours((rgba[..., 3] >= 128).astype(np.uint8), cv2.RETR_LIST,
                                   cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(out, contours, -1, (255, 0, 255), thickness)
    if landmarks is not None:
        _dots(out, np.asarray(landmarks)[:, :2], (0, 200, 255))
    if extra_points is not None:
        _dots(out, np.asarray(extra_points)[:, :2], (255, 140, 0))
    return out


def _dots(img: np.ndarray, points: np.ndarray, colour: tuple[int, int, int]) -> None:
    """Paint the pixel under each continuous point and its 4 neighbours (no Python loop per point)."""
    height, width = img.shape[:2]
    u, v = np.floor(points[:, 0]).astype(int), np.floor(points[:, 1]).astype(int)
    for du, dv in ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)):
        uu, vv = u + du, v + dv
        ok = (uu >= 0) & (uu < width) & (vv >= 0) & (vv < height)
        img[vv[ok], uu[ok]] = colour
