"""Expression fidelity: does a render blink, open its mouth and place the face's features where its reference does.

PSNR hides a blink (a few hundred pixels of a frame); these measures do not. mediapipe's face mesh
(:class:`~avatarmav.core.facemesh.Landmarker`, each image on its own; :func:`fidelity_meter`) runs on every rendered
frame and on its reference (the ground truth, or the driving frame), both at the same size. Per frame:

- eye openness: the lid gap over the eye's width (corner to corner), three gaps per eye, both eyes averaged;
  about 0.25-0.35 open, under 0.1 closed;
- mouth openness: the inner lips' gap over the mouth's width (outer corners);
- landmark error: the mean distance of the render's 478 landmarks from the reference's, after removing their
  mean offset, in % of the reference's face width (face side to face side).

Over a sequence (:func:`summarise`): the correlation of the render's openness with the reference's, its
amplitude (the render's range over the reference's) and, for the eyes, the blink recall: the share of the
reference's closed-eye frames (openness under facemesh's :func:`closed_threshold`, half its median) that are
closed in the render by the same threshold, or, for a render of another person's face (``own_eyes``), by its
own: half the render's median (a face whose eyes open 0.35 closes at 0.17, whatever its driver's open to). A
render where no face is found is a miss: it counts as not closed, and its openness as the render's least faithful
value (see :func:`summarise`); a reference without a face is left out.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from typing import get_type_hints

import numpy as np
from pydantic import with_config
from typing_extensions import NotRequired, TypedDict

from ..core.facemesh import LEFT_SIDE, RIGHT_SIDE, Landmarker, closed_threshold, eye_openness, mouth_openness
from ..core.validation import READS

FIELDS = ("eye_gt", "eye_render", "mouth_gt", "mouth_render", "landmark_error_pct")


@with_config(READS)
class FidelitySummary(TypedDict):
    """A sequence's expression fidelity (:func:`summarise`), as eval's ``summary.json`` holds it."""

    eye_corr: float | None
    eye_amplitude: float | None
    blink_recall: float | None  # None when the reference never closes its eyes
    closed_frames: int  # the reference's
    mouth_corr: float | None
    mouth_amplitude: float | None
    landmark_error_pct: float | None
    face_missed: int  # renders without a face
    fidelity_frames: int


# The measures (the table columns of a run or a batch), without the counts of frames.
MEASURES = tuple(name for name, kind in get_type_hints(FidelitySummary).items() if kind is not int)
# A driven render's fidelity (reenact.measure_sequence): the landmark error only against the same person, and the
# reference frames without a face, left out of the rest.
SequenceFidelity = with_config(READS)(TypedDict("SequenceFidelity", {
    **{name: NotRequired[kind] if name == "landmark_error_pct" else kind
       for name, kind in get_type_hints(FidelitySummary).items()},
    "reference_face_missed": int,
}))


def landmark_error_pct(render: np.ndarray, reference: np.ndarray) -> float:
    """Mean distance of ``(478, 2+)`` render landmarks from the reference's after removing the mean offset, in %
    of the reference's face width."""
    offsets = render[:, :2] - reference[:, :2]
    offsets = offsets - offsets.mean(0)
    width = float(np.linalg.norm(reference[LEFT_SIDE, :2] - reference[RIGHT_SIDE, :2]))
    return 100.0 * float(np.linalg.norm(offsets, axis=-1).mean()) / max(width, 1e-9)


@dataclass
class FrameFidelity:
    """One frame's measures; the render's are None where no face was found in it (a miss)."""

    eye_gt: float
    mouth_gt: float
    eye_render: float | None
    mouth_render: float | None
    landmark_error_pct: float | None

    def as_row(self) -> dict:
        return asdict(self)


def compare(render: np.ndarray | None, reference: np.ndarray) -> FrameFidelity:
    """The measures of ``(478, 2+)`` render landmarks (None: no face found) against a reference's."""
    eye_gt, mouth_gt = float(eye_openness(reference)), float(mouth_openness(reference))
    if render is None:
        return FrameFidelity(eye_gt, mouth_gt, None, None, None)
    return FrameFidelity(eye_gt, mouth_gt, float(eye_openness(render)), float(mouth_openness(render)),
                         landmark_error_pct(render, reference))


@contextmanager
def fidelity_meter() -> Iterator[Callable[[np.ndarray, np.ndarray], FrameFidelity | None]]:
    """A function of two ``(H, W, 3)`` uint8 images, a render and its reference, that returns their
    :class:`FrameFidelity` (None when the reference shows no face); one landmarker serves every call."""
    with Landmarker() as landmarker:
        def measure(render_rgb: np.ndarray, reference_rgb: np.ndarray) -> FrameFidelity | None:
            reference = landmarker(reference_rgb)
            return None if reference is None else compare(landmarker(render_rgb), reference)

        yield measure


def _correlation(render: np.ndarray, reference: np.ndarray) -> float | None:
    """Pearson correlation; None when the reference does not vary, 0 when only the render does not."""
    if len(reference) < 2 or np.ptp(reference) < 1e-9:
        return None
    if np.ptp(render) < 1e-9:
        return 0.0
    return float(np.corrcoef(render, reference)[0, 1])


def _amplitude(render: np.ndarray, reference: np.ndarray) -> float | None:
    return float(np.ptp(render) / np.ptp(reference)) if len(reference) and np.ptp(reference) >= 1e-9 else None


def _with_misses(values: list[float | None], reference: np.ndarray) -> np.ndarray:
    """A missed render's openness: the value farthest from the reference's at that frame, among the render's
    found values (the least faithful one it shows), so a miss always costs correlation and never adds range."""
    found = np.array([v for v in values if v is not None])
    out = np.empty(len(values))
    for i, (value, ref) in enumerate(zip(values, reference)):
        if value is not None:
            out[i] = value
        elif len(found):
            out[i] = found[np.argmax(np.abs(found - ref))]
        else:
            out[i] = 0.0
    return out


def summarise(frames: Iterable[FrameFidelity], own_eyes: bool = False) -> FidelitySummary:
    """Sequence measures of per-frame :class:`FrameFidelity` (reference-less frames already left out); with
    ``own_eyes`` a render's eye is closed below half its own median (another person's face, module docstring).

    Returns ``eye_corr``, ``eye_amplitude``, ``blink_recall`` (None when the reference never closes its eyes),
    ``closed_frames`` (the reference's), ``mouth_corr``, ``mouth_amplitude``, ``landmark_error_pct`` (mean over
    the frames with a face in the render), ``face_missed`` (renders without a face) and ``fidelity_frames``.
    Correlations and amplitudes are None where the reference does not vary.
    """
    frames = list(frames)
    if not frames:
        return {"eye_corr": None, "eye_amplitude": None, "blink_recall": None, "closed_frames": 0, "mouth_corr": None,
                "mouth_amplitude": None, "landmark_error_pct": None, "face_missed": 0, "fidelity_frames": 0}
    eye_gt = np.array([f.eye_gt for f in frames])
    mouth_gt = np.array([f.mouth_gt for f in frames])
    eye = _with_misses([f.eye_render for f in frames], eye_gt)
    mouth = _with_misses([f.mouth_render for f in frames], mouth_gt)
    found = np.array([f.eye_render is not None for f in frames], dtype=bool)
    threshold = closed_threshold(eye_gt)
    render_threshold = closed_threshold(eye[found]) if own_eyes and found.any() else threshold
    closed = eye_gt < threshold
    recalled = closed & (eye < render_threshold) & found
    errors = [f.landmark_error_pct for f in frames if f.landmark_error_pct is not None]
    return {
        "eye_corr": _correlation(eye, eye_gt),
        "eye_amplitude": _amplitude(eye, eye_gt),
        "blink_recall": float(recalled.sum() / closed.sum()) if closed.any() else None,
        "closed_frames": int(closed.sum()),
        "mouth_corr": _correlation(mouth, mouth_gt),
        "mouth_amplitude": _amplitude(mouth, mouth_gt),
        "landmark_error_pct": float(np.mean(errors)) if errors else None,
        "face_missed": int(len(frames) - found.sum()),
        "fidelity_frames": len(frames),
    }


def summary_line(s: dict) -> str:
    """The measures of :func:`summarise` in one line (a measure that is None reads n/a)."""
    def num(key: str, fmt: str = ".2f") -> str:
        return "n/a" if s.get(key) is None else format(s[key], fmt)

    line = (f"Eyes: correlation {num('eye_corr')}, amplitude {num('eye_amplitude')}, blinks caught "
            f"{num('blink_recall', '.0%')} of {s['closed_frames']} closed frames; mouth: correlation "
            f"{num('mouth_corr')}, amplitude {num('mouth_amplitude')}")
    if "landmark_error_pct" in s:  # left out against another person's face
        line += f"; landmark error {num('landmark_error_pct')} % of the face width"
    return line + f"; no face found in {s['face_missed']} of {s['fidelity_frames']} renders"
