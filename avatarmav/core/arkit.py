"""Apple ARKit's 52 blendshapes: their names, a take of scores over time, and its CSV file (docs/arkit.md).

Two layouts are read, one is written:

- **Live Link Face** (what the iPhone app records, and what avatarmav writes): ``Timecode`` (``HH:MM:SS:FF`` or
  ``HH:MM:SS:FF.mmm``, ``FF`` the frame within the second), ``BlendshapeCount``, the 52 names capitalised
  (``EyeBlinkLeft``), then ``HeadYaw, HeadPitch, HeadRoll`` and the eyes' ``LeftEyeYaw`` ... ``RightEyeRoll``
  (radians).
- **Plain**: a header of ARKit names (any subset, any order, any case), a frame per row; optionally a ``time``
  column (seconds) and the head's three angles.

A take's frame rate is the file's own (the timecode's frames per second, or the ``time`` column's); a file
without one needs it given (``--fps``). Scores are in [0, 1]; angles within a half turn. "Left" is the face's own
left, as in ARKit.
"""

from __future__ import annotations

import csv
import io
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import AvatarMavError
from .fileio import atomic_path, read_file

NAMES = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft", "eyeSquintLeft",
    "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight",
    "eyeSquintRight", "eyeWideRight", "jawForward", "jawRight", "jawLeft", "jawOpen", "mouthClose", "mouthFunnel",
    "mouthPucker", "mouthRight", "mouthLeft", "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft",
    "mouthFrownRight", "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthPressLeft", "mouthPressRight",
    "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft", "mouthUpperUpRight", "browDownLeft",
    "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight", "cheekPuff", "cheekSquintLeft",
    "cheekSquintRight", "noseSneerLeft", "noseSneerRight", "tongueOut",
)  # Live Link Face's column order
INDEX = {name: i for i, name in enumerate(NAMES)}
HEAD_COLUMNS = ("HeadYaw", "HeadPitch", "HeadRoll")
EYE_COLUMNS = ("LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll", "RightEyeYaw", "RightEyePitch", "RightEyeRoll")
TIMECODE, COUNT = "Timecode", "BlendshapeCount"
TIME = "time"  # seconds, in a plain CSV
MAX_CSV_BYTES = 256 << 20
TIMECODE_PATTERN = re.compile(r"^(\d{1,2}):(\d{2}):(\d{2})[:;](\d{1,3})(?:\.(\d{1,6}))?$")


class ArkitError(AvatarMavError):
    """An ARKit CSV that cannot be read: what is wrong, and where."""


@dataclass
class ArkitTake:
    """Scores over time: ``scores`` ``(N, 52)`` float32 in [0, 1] in :data:`NAMES`' order; ``present`` ``(52,)``
    bool, the names the source had (the others are 0); ``head`` ``(N, 3)`` yaw, pitch, roll in radians
    (:func:`~avatarmav.core.geometry.head_angles`) or None; ``fps`` or None when the source has no clock."""

    scores: np.ndarray
    present: np.ndarray
    head: np.ndarray | None
    fps: float | None

    def __len__(self) -> int:
        return len(self.scores)

    def with_fps(self, fps: float | None) -> "ArkitTake":
        """This take at ``fps`` (given by the user) where it has no clock of its own; ``fps`` wins over its own."""
        if fps is None and self.fps is None:
            raise ArkitError("the CSV has no clock (no Timecode or time column): give its frame rate (--fps)")
        return ArkitTake(self.scores, self.present, self.head, fps or self.fps)


def _number(text: str, row: int, column: str, limit: tuple[float, float]) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ArkitError(f"row {row}, column {column}: {text[:40]!r} is not a number") from None
    if not (math.isfinite(value) and limit[0] <= value <= limit[1]):
        raise ArkitError(f"row {row}, column {column}: {value:g} is outside [{limit[0]:g}, {limit[1]:g}]")
    return value


def _seconds(timecode: str, row: int) -> tuple[int, int]:
    """A Live Link Face timecode -> (whole seconds, frame within the second)."""
    match = TIMECODE_PATTERN.match(timecode.strip())
    if not match:
        raise ArkitError(f"row {row}, column {TIMECODE}: {timecode[:40]!r} is not a timecode HH:MM:SS:FF[.mmm]")
    hours, minutes, seconds, frame = (int(g) for g in match.groups()[:4])
    if minutes > 59 or seconds > 59:
        raise ArkitError(f"row {row}, column {TIMECODE}: {timecode!r} is not a time of day")
    return 3600 * hours + 60 * minutes + seconds, frame


def _timecode_fps(stamps: list[tuple[int, int]]) -> float | None:
    """Frames per second of a take's timecodes: the median count of rows per whole second. The last second is
    partial, the first one too unless it starts at frame 0; None when the take spans no whole second."""
    seconds = np.array([s for s, _ in stamps])
    values, counts = np.unique(seconds, return_counts=True)
    whole = counts[1:-1].tolist() + ([int(counts[0])] if stamps[0][1] == 0 and len(values) > 1 else [])
    return float(np.median(whole)) if whole else None


def read_csv(path: Path, follow: bool = True) -> ArkitTake:
    """The take in an ARKit CSV of either layout (module docstring); :class:`ArkitError` with one line naming the
    column or row of the first problem. ``follow``: whether a symbolic link is followed (not in a shared
    folder)."""
    data = read_file(Path(path), ArkitError, what=f"the ARKit CSV {path}", max_bytes=MAX_CSV_BYTES, follow=follow)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise ArkitError(f"{path} is not a CSV file (not UTF-8 text)") from None
    rows = list(csv.reader(io.StringIO(text)))
    while rows and not any(cell.strip() for cell in rows[-1]):
        rows.pop()
    if len(rows) < 2:
        raise ArkitError(f"{path} is not an ARKit CSV: it needs a header of ARKit names and at least one frame")
    return _parse(rows, str(path))


def _columns(header: list[str], source: str) -> dict[str, int]:
    """Column index of each known column, by canonical name; an unknown or repeated column is an error."""
    known = {n.lower(): n for n in (*NAMES, *HEAD_COLUMNS, *EYE_COLUMNS, TIMECODE, TIME)}
    known["blendshapecount"] = COUNT
    columns: dict[str, int] = {}
    for i, cell in enumerate(header):
        name = known.get(cell.strip().lower())
        if name is None:
            raise ArkitError(f"{source}: column {i + 1} {cell.strip()[:40]!r} is not an ARKit blendshape, a head or "
                             f"eye angle, {TIMECODE} or {TIME}")
        if name in columns:
            raise ArkitError(f"{source}: column {name} appears twice")
        columns[name] = i
    if not any(n in columns for n in NAMES):
        raise ArkitError(f"{source} is not an ARKit CSV: its header names no ARKit blendshape")
    if TIMECODE in columns and TIME in columns:
        raise ArkitError(f"{source}: give either {TIMECODE} or {TIME}, not both")
    return columns


def _parse(rows: list[list[str]], source: str) -> ArkitTake:
    columns = _columns(rows[0], source)
    head_columns = [c for c in HEAD_COLUMNS if c in columns]
    if head_columns and len(head_columns) < 3:
        raise ArkitError(f"{source}: the head needs all of {', '.join(HEAD_COLUMNS)}, only "
                         f"{', '.join(head_columns)} given")
    frames = rows[1:]
    scores = np.zeros((len(frames), len(NAMES)), np.float32)
    head = np.zeros((len(frames), 3)) if head_columns else None
    stamps, times = [], []
    for r, cells in enumerate(frames, start=2):
        if len(cells) != len(rows[0]):
            raise ArkitError(f"{source}: row {r} has {len(cells)} fields, the header {len(rows[0])}")
        for name, i in columns.items():
            if name in INDEX:
                scores[r - 2, INDEX[name]] = _number(cells[i], r, name, (0.0, 1.0))
            elif name in HEAD_COLUMNS:
                head[r - 2, HEAD_COLUMNS.index(name)] = _number(cells[i], r, name, (-math.pi, math.pi))
            elif name in EYE_COLUMNS:
                _number(cells[i], r, name, (-math.pi, math.pi))  # checked; the eyes follow the eyeLook scores
            elif name == COUNT:
                _number(cells[i], r, name, (0, 1000))
            elif name == TIMECODE:
                stamps.append(_seconds(cells[i], r))
            else:
                times.append(_number(cells[i], r, name, (0.0, 1e7)))
    present = np.array([n in columns for n in NAMES])
    return ArkitTake(scores, present, head, _fps(stamps, times, source))


def _fps(stamps: list[tuple[int, int]], times: list[float], source: str) -> float | None:
    """The take's frame rate from its timecodes or its times (seconds), which must not go back."""
    clock = [s + f * 1e-3 for s, f in stamps] if stamps else times
    back = next((i for i in range(1, len(clock)) if clock[i] < clock[i - 1]), None)
    if back is not None:
        raise ArkitError(f"{source}: row {back + 2} is earlier than the row before it")
    if stamps:
        return _timecode_fps(stamps)
    if len(times) >= 2 and times[-1] > times[0]:
        return (len(times) - 1) / (times[-1] - times[0])
    return None


def _timecode(frame: int, fps: float) -> str:
    """Live Link Face's timecode of a frame at ``fps``: ``HH:MM:SS:FF.000``."""
    whole, within = divmod(frame, max(1, round(fps)))
    hours, rest = divmod(whole, 3600)
    return f"{hours:02d}:{rest // 60:02d}:{rest % 60:02d}:{within:02d}.000"


def write_csv(path: Path, take: ArkitTake) -> None:
    """Write ``take`` in Live Link Face's layout, atomically: what that app writes, so that other tools read it
    and ``render --arkit`` drives any avatar with it. The head's angles are 0 where the take has none, the
    eyes' always (the eyeLook scores carry the gaze). Needs a frame rate."""
    if take.fps is None:
        raise ArkitError("a take without a frame rate cannot be written as Live Link Face's CSV")
    capitalised = [n[0].upper() + n[1:] for n in NAMES]
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow([TIMECODE, COUNT, *capitalised, *HEAD_COLUMNS, *EYE_COLUMNS])
    head = take.head if take.head is not None else np.zeros((len(take), 3))
    count = len(NAMES) + len(HEAD_COLUMNS) + len(EYE_COLUMNS)
    for i in range(len(take)):
        writer.writerow([_timecode(i, take.fps), count, *(f"{v:.6f}" for v in take.scores[i]),
                         *(f"{v:.6f}" for v in head[i]), *(["0.000000"] * len(EYE_COLUMNS))])
    with atomic_path(Path(path)) as tmp:
        tmp.write_text(out.getvalue())
