"""The validation layer: every setting avatarmav takes is checked where it enters, with a one-line error.

Stage configs are dataclasses made with :func:`config`: pydantic checks every field on construction (from
the command line, from code, by ``dataclasses.replace``) and when one is read from a file
(:func:`parse_json`). Types are strict (``"2"`` is not a number, ``true`` is not 1), floats must be finite,
bounds are declared on the fields (``Annotated[int, Field(ge=1)]``), unknown keys are refused, and cross-field
rules live in ``__post_init__``. A failure is a :class:`~avatarmav.core.errors.ConfigError` naming the field, the
value and the rule. The files avatarmav reads have schemas of the same strictness next to their writers (a TypedDict
with :data:`READS`; the tracked dataset's a pydantic model of its own, core/datasetschema.py, for its messages).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Annotated, TypeVar

import pydantic
import pydantic.dataclasses
from pydantic import ConfigDict, Field, ValidationError

from .errors import ConfigError

STRICT = ConfigDict(strict=True, allow_inf_nan=False, extra="forbid")
# A stage's file as its readers take it (a TypedDict schema next to its writer): every field of the schema checked,
# as strictly, and fields a newer writer added left alone.
READS = ConfigDict({**STRICT, "extra": "ignore"})

# Field types shared by the configs.
PositiveInt = Annotated[int, Field(ge=1)]
NonNegativeInt = Annotated[int, Field(ge=0)]
PositiveFloat = Annotated[float, Field(gt=0)]
NonNegativeFloat = Annotated[float, Field(ge=0)]
Fraction = Annotated[float, Field(ge=0, lt=1)]  # a share in [0, 1)
Probability = Annotated[float, Field(gt=0, lt=1)]  # in (0, 1)
Seed = Annotated[int, Field(ge=-(2**63), lt=2**63)]  # what torch's generators take
# Degrees across a head crop: a long lens to a wide webcam. Beyond 90 the tracker's fit breaks down (at 120 on
# mt_wojtek: 18 px median, 18,000 px 95th-percentile reprojection error; 0.5 / 0.9 px at 90).
FieldOfView = Annotated[float, Field(ge=1, le=90)]
# Crop and image sides: 8 px is the smallest image the metrics and the renderer handle, 4096 px well beyond any
# head crop of a phone or webcam video (memory is checked against the machine as well, resources.py).
ImageSide = Annotated[int, Field(ge=8, le=4096)]

T = TypeVar("T")


@dataclasses.dataclass(frozen=True)
class Flag:
    """A config field's command-line flag where it is not ``--field-name`` (``Annotated`` metadata, read by
    app/options.py): ``rays_per_batch: Annotated[PositiveInt, Flag("--rays")]``."""

    name: str


@dataclasses.dataclass(frozen=True)
class NoFlag:
    """A config field the command line does not set (``Annotated`` metadata): set by code, or read from a file."""


NO_FLAG = NoFlag()


def said(error: dict) -> str:
    """One of pydantic's errors in a setting's words: ``samples = 0: Input should be greater than or equal to 1``."""
    where = ".".join(str(part) for part in error["loc"])
    value = repr(error.get("input"))
    value = value if len(value) <= 60 else value[:57] + "..."
    if error["type"] == "missing":
        return f"{where} is missing"
    if error["type"] in ("unexpected_keyword_argument", "extra_forbidden"):
        return f"{where} is not a known setting"
    message = error["msg"].removeprefix("Value error, ")
    return f"{where} = {value}: {message}" if where else message


def describe(exc: ValidationError, say: Callable[[dict], str] = said) -> str:
    """One line for pydantic's (multi-line) report: the first problem (in ``say``'s words), and how many more
    there are."""
    errors = exc.errors(include_url=False)
    return say(errors[0]) + (f" (and {len(errors) - 1} more problem(s))" if len(errors) > 1 else "")


def config(cls: type[T]) -> type[T]:
    """Make ``cls`` a validated config dataclass (module docstring); invalid values raise ConfigError."""
    cls = pydantic.dataclasses.dataclass(cls, config=STRICT)
    init = cls.__init__

    @functools.wraps(init)
    def checked_init(self, *args, **kwargs) -> None:
        try:
            init(self, *args, **kwargs)
        except ValidationError as exc:
            raise ConfigError(f"invalid {cls.__name__}: {describe(exc)}") from None

    cls.__init__ = checked_init
    return cls


@functools.cache
def _adapter(kind) -> pydantic.TypeAdapter:
    return pydantic.TypeAdapter(kind)


def parse_json(kind: type[T], text: str | bytes, what: str, error: type[Exception] = ConfigError) -> T:
    """``text`` (JSON) as an instance of ``kind`` (a config or any type pydantic validates), checked as the
    configs are; ``error`` with one line naming ``what`` (the file) when it does not fit."""
    try:
        return _adapter(kind).validate_json(text, strict=True)
    except ValidationError as exc:
        raise error(f"{what} is not valid: {describe(exc)}") from None


def conforming(schema: type[T], data: dict) -> T:
    """``data``, a file about to be written, checked against its ``schema`` (a TypedDict with :data:`READS`): a
    field missing, of another type or not in the schema is the writer's bug (TypeError), never a user's."""
    try:
        _adapter(schema).validate_python(data)
    except ValidationError as exc:
        raise TypeError(f"{schema.__name__}: {describe(exc)}") from None
    unknown = set(data) - set(schema.__annotations__)
    if unknown:
        raise TypeError(f"{schema.__name__} has no field {sorted(unknown)}")
    return data  # type: ignore[return-value]


def differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    """The dotted names of the values that differ between two nested dicts (e.g. ``["train.rays_per_batch"]``)."""
    changed = []
    for key in sorted(set(old) | set(new), key=str):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            changed += differences(a, b, f"{prefix}{key}.")
        elif a != b:
            changed.append(f"{prefix}{key}")
    return changed
