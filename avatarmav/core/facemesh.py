"""mediapipe's face mesh: its landmark topology, written once, and a landmarker for single images.

The mesh has 478 points: 468 on the face and 10 on the irises (``refine_landmarks``). Indices below name the
subject's right side first (the image's left in a frontal view). Points are ``(x, y, z)`` in pixels of the
image they were found in (docs/conventions.md): x right, y down, z mediapipe's relative depth scaled like x.
"""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager

import numpy as np

N_LANDMARKS = 478
IRIS_START = 468  # 468..472: the subject's right iris (centre first), 473..477: the left one
FOREHEAD, CHIN = 10, 152  # top and bottom of the face oval
RIGHT_SIDE, LEFT_SIDE = 234, 454  # the face sides at eye height
JAW_ANGLES = (58, 288)  # face-oval points at the angles of the jaw, about mouth height

# Contours, each listed from one corner to the other.
UPPER_INNER_LIP = (78, 191, 80, 81, 82, 13, 312, 311, 310, 415, 308)
LOWER_INNER_LIP = (78, 95, 88, 178, 87, 14, 317, 402, 318, 324, 308)
UPPER_OUTER_LIP = (61, 185, 40, 39, 37, 0, 267, 269, 270, 409, 291)
LOWER_OUTER_LIP = (61, 146, 91, 181, 84, 17, 314, 405, 321, 375, 291)
EYES = (  # (upper lid, lower lid) of the right and the left eye, outer corner to inner corner
    ((33, 246, 161, 160, 159, 158, 157, 173, 133), (33, 7, 163, 144, 145, 153, 154, 155, 133)),
    ((263, 466, 388, 387, 386, 385, 384, 398, 362), (263, 249, 390, 373, 374, 380, 381, 382, 362)),
)
BROWS = (46, 52, 53, 55, 63, 65, 66, 70, 105, 107, 276, 282, 283, 285, 293, 295, 296, 300, 334, 336)
MOUTH_CORNERS = (61, 291)


@contextmanager
def quiet_native_logs():
    """Silence stderr at the file-descriptor level while mediapipe's C++ side loads its models.

    Mediapipe prints start-up INFO/W0000 lines that no setting turns off; they would garble the progress bars.
    """
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


# Lid pairs (upper, lower) at a quarter, half and three quarters of each eye's width, and the eye's corners.
LID_PAIRS = tuple(tuple(zip(upper[3:6], lower[3:6])) for upper, lower in EYES)
EYE_CORNERS = tuple((upper[0], upper[-1]) for upper, _ in EYES)
IRIS_CENTRES = (IRIS_START, IRIS_START + 5)  # of the right and the left eye
INNER_LIP_PAIRS = tuple(zip(UPPER_INNER_LIP[4:7], LOWER_INNER_LIP[4:7]))


def _distance(points: np.ndarray, a, b) -> np.ndarray:
    return np.linalg.norm(points[..., list(a), :2] - points[..., list(b), :2], axis=-1)


def eye_width(landmarks: np.ndarray, eye: int) -> np.ndarray:
    """``(..., 478, 2+)`` -> ``(...)`` corner-to-corner width of eye 0 (right) or 1 (left), in x and y."""
    return _distance(landmarks, [EYE_CORNERS[eye][0]], [EYE_CORNERS[eye][1]])[..., 0]


def eye_openness(landmarks: np.ndarray, eye: int | None = None) -> np.ndarray:
    """``(..., 478, 2+)`` landmarks -> ``(...)`` lid gap over eye width (three gaps averaged), of eye 0 (the
    right), 1 (the left) or by default both averaged. Measured in x and y: in the image, or in canonical space."""
    if eye is None:
        return 0.5 * (eye_openness(landmarks, 0) + eye_openness(landmarks, 1))
    return _distance(landmarks, *zip(*LID_PAIRS[eye])).mean(-1) / eye_width(landmarks, eye)


CLOSED_SHARE = 0.5  # an eye is closed below this share of its median openness over a clip


def closed_threshold(openness: np.ndarray) -> float:
    """The eye openness below which an eye counts as closed, of a clip's ``(N,)`` openness."""
    return CLOSED_SHARE * float(np.median(openness))


def mouth_openness(landmarks: np.ndarray) -> np.ndarray:
    """``(..., 478, 2+)`` landmarks -> ``(...)`` inner-lip gap (three gaps averaged) over mouth width."""
    gap = _distance(landmarks, *zip(*INNER_LIP_PAIRS)).mean(-1)
    return gap / _distance(landmarks, [MOUTH_CORNERS[0]], [MOUTH_CORNERS[1]])[..., 0]


def gaze(landmarks: np.ndarray) -> np.ndarray:
    """``(..., 478, 2+)`` landmarks -> ``(..., 2)`` the irises' offset from their eye's centre (the corners'
    midpoint) over the eye's width, in x and y, both eyes averaged."""
    offsets = []
    for eye, (a, b) in enumerate(EYE_CORNERS):
        centre = 0.5 * (landmarks[..., a, :2] + landmarks[..., b, :2])
        offsets.append((landmarks[..., IRIS_CENTRES[eye], :2] - centre) / eye_width(landmarks, eye)[..., None])
    return 0.5 * (offsets[0] + offsets[1])


class Landmarker:
    """mediapipe's face mesh in static-image mode: every image is searched afresh (no tracking between
    images, so one image's result never depends on the one before). Use as a context manager."""

    def __init__(self, min_detection_confidence: float = 0.5):
        import mediapipe as mp  # here: importing it takes a second

        with quiet_native_logs():  # its first call logs too
            self._mesh = mp.solutions.face_mesh.FaceMesh(
                static_image_mode=True, max_num_faces=1, refine_landmarks=True,
                min_detection_confidence=min_detection_confidence,
            )
            self._mesh.process(np.zeros((64, 64, 3), np.uint8))

    def __call__(self, rgb: np.ndarray) -> np.ndarray | None:
        """``(478, 3)`` float64 landmarks of the face in an ``(H, W, 3)`` uint8 image, or None when there is none."""
        with quiet_native_logs():  # the first image with a face logs a warning about its region of interest
            result = self._mesh.process(np.ascontiguousarray(rgb))
        if not result.multi_face_landmarks:
            return None
        height, width = rgb.shape[:2]
        points = np.array([(p.x, p.y, p.z) for p in result.multi_face_landmarks[0].landmark])
        return points * np.array([width, height, width])

    def close(self) -> None:
        self._mesh.close()

    def __enter__(self) -> Landmarker:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
