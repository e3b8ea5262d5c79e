"""``dataset.json``'s schema (docs/dataset-format.md, "What the loader checks"): a pydantic model per object of the
file (the file, its camera, a frame), each field's type carrying its bounds and rules, the rules across fields and
frames on the models. Checked as strictly as the configs (core/validation.py): JSON numbers only (not strings or
booleans), finite in float32, within physical magnitudes; unknown fields of the file kept (its ``extra``), of a frame
or the camera ignored. The loader reads by it and the writer checks by it (dataset.py): avatarmav never writes a
dataset it would refuse to read. A problem is a :class:`DatasetError` of one line naming the frame and the field
(``frame 1: rotation is not a rotation matrix``).
"""

from __future__ import annotations

from pathlib import PurePosixPath
from typing import Annotated, Any, Callable, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, PlainValidator, TypeAdapter, ValidationError, model_validator
from pydantic_core import PydanticCustomError

from .datasetformat import (DEFAULT_EVAL_FRACTION, DEFAULT_FPS, FORMAT_NAME, FORMAT_VERSION, MAX_EXPRESSION_DIM,
                            num_eval_frames)
from .errors import DatasetError
from .geometry import is_rotation
from .validation import READS, STRICT, describe, said

# Physically sensible magnitudes: a tracker's coefficients are a few standard deviations at most; poses, boxes and
# cameras beyond these are broken numbers, not a head in front of a camera.
EXPRESSION_LIMIT = 100.0
POSE_LIMIT = 1e4  # translation (camera units) and scale
BOX_LIMIT = 1e4  # canonical head units
CAMERA_LIMIT = 1e6  # pixels
MAX_SIDE = 8192  # pixels per image side
MAX_FOCUS_BOXES = 8
BOX = "[u0, v0, u1, v1]"


def _predicate(text: str) -> PydanticCustomError:
    """A rule's failure said of its field: ``scale`` + ``must be positive``."""
    return PydanticCustomError("predicate", text)


def _sentence(text: str) -> PydanticCustomError:
    """A rule's failure as a sentence of its own (after its frame's name, in a frame)."""
    return PydanticCustomError("sentence", text)


def _is_numbers(value) -> bool:
    """JSON numbers, or (nested) lists of them: not strings, booleans or nulls."""
    if isinstance(value, list):
        return all(_is_numbers(v) for v in value)
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _array(value, shape: tuple[int | None, ...], limit: float | None) -> np.ndarray:
    """``value`` as a float64 array of ``shape`` (None: any length): finite JSON numbers within ``limit``."""
    if not _is_numbers(value):
        raise _predicate("is not a list of numbers" if shape else "is not a number")
    try:
        array = np.asarray(value, dtype=np.float64)
    except ValueError:  # ragged lists
        raise _predicate("is not a list of numbers") from None
    if array.ndim != len(shape):
        raise _predicate("is not a list of numbers" if shape else "is not a number")
    if any(want is not None and got != want for got, want in zip(array.shape, shape)):
        raise _predicate(f"has shape {list(array.shape)}, expected {list(shape)}")
    # float32 is what training computes in: 1e300 is finite here and infinite there.
    if not (np.isfinite(array) & (np.abs(array) <= np.finfo(np.float32).max)).all():
        raise _predicate("contains NaN or infinity")
    if limit is not None and not (np.abs(array) <= limit).all():
        raise _predicate(f"has a value beyond {limit:g} in magnitude (largest {float(np.abs(array).max()):g})")
    return array


def numbers(shape: tuple[int | None, ...], limit: float | None = None,
            rule: Callable[[Any], PydanticCustomError | None] | None = None) -> Any:
    """A field of JSON numbers in nested lists of ``shape`` (``()``: one number, read as a float; else a float64
    array), finite, at most ``limit`` in magnitude, and passing ``rule`` (which returns its failure, or None)."""

    def check(value):
        array = _array(value, shape, limit)
        value = float(array) if shape == () else array
        problem = rule(value) if rule else None
        if problem is not None:
            raise problem
        return value

    return Annotated[Any, PlainValidator(check)]


def whole(low: int, high: int, says: str | None = None) -> Any:
    """A field of one whole number from ``low`` to ``high``; ``says``: the failure's sentence instead of the
    field's name with the range (``{value!r}`` and ``{name}`` filled in)."""

    def check(value, info):
        if type(value) is not int or not low <= value <= high:
            if says is not None:
                raise _sentence(says.format(value=value, name=info.field_name))
            raise _predicate(f"must be a whole number from {low} to {high}")
        return value

    return Annotated[int, PlainValidator(check)]


def _image_name(value) -> str:
    if not isinstance(value, str) or value == "":
        raise _sentence("'image' must be a file name")
    path = PurePosixPath(value)
    if path.is_absolute() or ".." in path.parts:
        raise _predicate(f"{value!r} must be a path inside the dataset folder")
    return value


def _in(low: float, high: float, bounds: str) -> Callable[[float], PydanticCustomError | None]:
    """The rule of a number within ``bounds`` (``[0, 1)``: the text says which ends are inside)."""
    closed_low, closed_high = bounds.startswith("["), bounds.endswith("]")

    def rule(value: float) -> PydanticCustomError | None:
        inside = (value >= low if closed_low else value > low) and (value <= high if closed_high else value < high)
        return None if inside else _predicate(f"must be in {bounds}, got {value:g}")

    return rule


Side = whole(1, MAX_SIDE, f"width and height must be whole numbers from 1 to {MAX_SIDE} ({{name}} is {{value!r}})")
Focal = numbers((), CAMERA_LIMIT, lambda f: None if f > 0 else _sentence(
    "camera focal lengths fx, fy must be positive"))
Pixel = numbers((), CAMERA_LIMIT)
Point3 = numbers((3,), BOX_LIMIT)
ImageName = Annotated[str, PlainValidator(_image_name)]
Rotation = numbers((3, 3), rule=lambda r: None if is_rotation(r) else _predicate(
    "is not a rotation matrix (orthonormal, determinant +1)"))
Translation = numbers((3,), POSE_LIMIT, lambda t: None if t[2] > 0 else _predicate(
    f"z is {t[2]:g}: the head must be in front of the camera (z > 0)"))
Scale = numbers((), POSE_LIMIT, lambda s: None if s > 0 else _predicate(f"must be positive, got {s}"))
Expression = numbers((None,), EXPRESSION_LIMIT)  # as many as the file's expression_dim (DatasetFile)
ExpressionDim = whole(1, MAX_EXPRESSION_DIM)
EvalFraction = numbers((), rule=_in(0, 1, "[0, 1)"))
FrameRate = numbers((), rule=_in(0, 1000, "(0, 1000]"))
Boxes = numbers((None, 4))  # as many as frame 0's, within the frame (DatasetFile)
Box = numbers((4,))  # within the frame (DatasetFile)


class _Object(BaseModel):
    """A JSON object of the file: anything else is refused with its class's ``refusal``."""

    refusal: ClassVar[str] = "must be an object"

    @model_validator(mode="before")
    @classmethod
    def _an_object(cls, value):
        if not isinstance(value, dict):
            raise _sentence(cls.refusal)
        return value


class Camera(_Object):
    """The pinhole camera in pixels at the frames' size (OpenCV convention, docs/conventions.md)."""

    model_config = READS
    refusal: ClassVar[str] = "'camera' must be an object with fx, fy, cx, cy"

    fx: Focal
    fy: Focal
    cx: Pixel
    cy: Pixel


class Frame(_Object):
    """One frame: its image, its head pose (canonical -> camera) and its expression."""

    model_config = READS

    image: ImageName
    rotation: Rotation  # (3, 3)
    translation: Translation  # (3,)
    scale: Scale
    expression: Expression  # (E,)
    focus: Boxes | None = None  # (K, 4): boxes around the parts where training draws more rays


class DatasetFile(_Object):
    """``dataset.json``, version 1."""

    model_config = ConfigDict({**STRICT, "extra": "allow"})  # further fields are the producer's, kept as they are
    refusal: ClassVar[str] = "must hold a JSON object"

    format: Literal[FORMAT_NAME]
    version: Literal[FORMAT_VERSION]
    width: Side
    height: Side
    camera: Camera
    bbox_min: Point3
    bbox_max: Point3
    expression_dim: ExpressionDim
    eval_fraction: EvalFraction = DEFAULT_EVAL_FRACTION
    fps: FrameRate = DEFAULT_FPS
    observed: Box | None = None  # [u0, v0, u1, v1]: the part of the frames the video saw (None: all of them)
    frames: list[Frame]

    @model_validator(mode="before")
    @classmethod
    def _same_parts(cls, meta):
        """How many focus boxes a frame holds is frame 0's (1 to 8, or none in every frame); the frames must be a
        non-empty list (read before a frame is)."""
        frames = meta.get("frames", [None]) if isinstance(meta, dict) else [None]
        if not isinstance(frames, list) or not frames:
            raise _sentence("'frames' must be a non-empty list")
        count = None
        with_focus = isinstance(frames[0], dict) and "focus" in frames[0]
        for i, frame in enumerate(frames):
            if not isinstance(frame, dict):
                continue  # the frame's own check says what it is not
            if ("focus" in frame) != with_focus:
                raise _sentence(f"frame {i}: 'focus' must be given for every frame or for none")
            k = len(frame["focus"]) if with_focus and isinstance(frame["focus"], list) else 0
            if with_focus and not (0 < k <= MAX_FOCUS_BOXES and k == (count or k)):
                raise _sentence(f"frame {i}: focus must hold {count or f'1 to {MAX_FOCUS_BOXES}'} boxes {BOX}")
            count = count or k
        return meta

    @model_validator(mode="after")
    def _agree(self) -> DatasetFile:
        """The rules across fields: the box's order, each frame's expression length and focus boxes, the split."""
        if not (self.bbox_max > self.bbox_min).all():
            raise _sentence("bbox_max must be larger than bbox_min on every axis")
        if self.observed is not None and not (self._within(self.observed[None])
                                              and (self.observed[2:] > self.observed[:2]).all()):
            raise _sentence(f"observed is not {BOX} of some width and height within the {self.width}x{self.height} "
                            "frame")
        for i, frame in enumerate(self.frames):
            if len(frame.expression) != self.expression_dim:
                raise _sentence(f"frame {i}: expression has {len(frame.expression)} coefficients but expression_dim "
                                f"is {self.expression_dim}")
            if frame.focus is not None and not self._within(frame.focus):
                raise _sentence(f"frame {i}: a focus box is not {BOX} within the {self.width}x{self.height} frame")
        n = len(self.frames)
        if n - num_eval_frames(self.eval_fraction, n) < 1:
            raise _sentence(f"{n} frame(s) leave no training frame after the split")
        return self

    def _within(self, boxes: np.ndarray) -> bool:
        u, v = boxes[:, 0::2], boxes[:, 1::2]
        return bool(((u >= 0) & (u <= self.width)).all() and ((v >= 0) & (v <= self.height)).all()
                    and (boxes[:, 2:] >= boxes[:, :2]).all())


_POSE_FIELDS = {name: TypeAdapter(kind) for name, kind in (
    ("rotation", Rotation), ("translation", Translation), ("scale", Scale))}


def pose_problem(rotation: np.ndarray, translation: np.ndarray, scale: float) -> str | None:
    """What makes a ``(3, 3)`` rotation, ``(3,)`` translation and scale not a frame's head pose (the rules of
    :class:`Frame`'s fields: a rotation, the head in front of the camera, within :data:`POSE_LIMIT`), or None: for
    the poses other files hold (an export's)."""
    for (name, adapter), value in zip(_POSE_FIELDS.items(), (rotation, translation, scale)):
        try:
            adapter.validate_python(np.asarray(value, dtype=np.float64).tolist())
        except ValidationError as exc:
            return f"the {name} {exc.errors(include_url=False)[0]['msg']}"
    return None


def _said(error: dict) -> str:
    """A problem named by its frame and field (``frame 1: scale must be positive``)."""
    loc = error["loc"]
    frame = f"frame {loc[1]}" if loc[:1] == ("frames",) and len(loc) > 1 else None
    name = ".".join(str(part) for part in (loc[2:] if frame else loc))
    if error["type"] == "missing" and (frame or "." not in name):
        text = f"field '{name}' is missing" if frame else f"required field '{name}' is missing"
    elif error["type"] == "predicate":
        text = f"{name} {error['msg']}"
    elif error["type"] == "sentence":
        text = error["msg"]
    else:  # in the configs' words (camera.cy missing; a wrong format or version in what a writer made)
        text = said({**error, "loc": (name,)})
    return f"{frame}: {text}" if frame else text


def read_dataset_file(meta: Any, what: str) -> DatasetFile:
    """``meta`` (``dataset.json`` parsed) checked by the schema; a :class:`DatasetError` starting with ``what``
    (the file) when it breaks a rule."""
    try:
        return DatasetFile.model_validate(meta)
    except ValidationError as exc:
        raise DatasetError(f"{what}: {describe(exc, _said)}") from None
