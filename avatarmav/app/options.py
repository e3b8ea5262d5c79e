"""The command line generated from the stage configs (as nerfstudio derives its CLI from its configs).

A :class:`ConfigOptions` adds a flag for each chosen field of a config dataclass: its help is the field's
comment in the config's source, its choices come from its type, its default is the dataclass's (written there
once and shown in the help); the values are checked by the config itself when it is built, and a refusal names
the flag. Options that are no config's field (paths, ``--overwrite``, ``--resume``) are written in cli.py.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import io
import math
import re
import tokenize
import types
from functools import cache
from pathlib import Path
from typing import Annotated, Any, Iterable, Literal, Union, get_args, get_origin, get_type_hints

from ..core.errors import ConfigError


def finite_float(text: str) -> float:
    """A number for a flag; NaN and infinity are refused here, with a clear message."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value


def positive_float(text: str) -> float:
    value = finite_float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def port_number(text: str) -> int:
    """A TCP port for a server: 1 to 65535, or 0 (the system picks a free one)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"must be a port from 1 to 65535 (or 0: a free one), got {text}")
    return value


PARSERS = {int: int, float: finite_float, str: str, Path: Path}  # a scalar field's flag value


@cache
def field_docs(cls: type) -> dict[str, str]:
    """Each field's comment in its class's source, inherited fields where they are declared: the comment at
    the end of the field's line, after the comment lines right above it."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if dataclasses.is_dataclass(klass) and "__dataclass_fields__" in vars(klass):
            docs.update(_class_comments(klass))
    return docs


def _class_comments(klass: type) -> dict[str, str]:
    try:
        source = inspect.getsource(klass)
    except (OSError, TypeError):  # no source (a frozen app): flags without help
        return {}
    comments = {tok.start[0]: tok.string.lstrip("#").strip()
                for tok in tokenize.generate_tokens(io.StringIO(source).readline) if tok.type == tokenize.COMMENT}
    names = {f.name for f in dataclasses.fields(klass)}
    docs, above = {}, []
    for number, line in enumerate(source.splitlines(), start=1):
        match = re.match(r"    (\w+)\s*:", line)
        if line.strip().startswith("#"):
            above.append(comments[number])
            continue
        if match and match.group(1) in names:
            docs[match.group(1)] = " ".join(above + [comments.get(number, "")]).strip()
        above = []
    return docs


def _kind(hint: Any) -> tuple[Any, tuple | None]:
    """A field's type without ``Annotated`` and ``None``: ``(scalar type, choices or None)``. Of a union the
    first type is the flag's (the config takes the others from code)."""
    while True:
        origin = get_origin(hint)
        if origin is Annotated:
            hint = get_args(hint)[0]
        elif origin in (Union, types.UnionType):
            hint = next(arg for arg in get_args(hint) if arg is not type(None))
        elif origin is Literal:
            return type(get_args(hint)[0]), get_args(hint)
        else:
            return hint, None


@dataclasses.dataclass(frozen=True)
class ConfigOptions:
    """The flags of config ``cls``'s fields ``fields`` (all but nested configs when None) on a parser.

    ``flags``: a field's flag where it is not ``--field-name``; ``defaults``: how the help words a default
    another stage fills in (the field's own default otherwise); ``base``: an instance whose values are the
    defaults instead of the class's; ``dest_prefix`` keeps two configs' fields apart on one parser."""

    cls: type
    fields: tuple[str, ...] | None = None
    flags: dict[str, str] = dataclasses.field(default_factory=dict)
    defaults: dict[str, str] = dataclasses.field(default_factory=dict)
    base: Any = None
    dest_prefix: str = ""

    def names(self) -> list[str]:
        known = {f.name: f for f in dataclasses.fields(self.cls)}
        if self.fields is not None:
            unknown = set(self.fields) - set(known)
            if unknown:
                raise TypeError(f"{self.cls.__name__} has no field {sorted(unknown)}")
            return list(self.fields)
        hints = get_type_hints(self.cls, include_extras=True)
        return [name for name in known if _kind(hints[name])[0] in (*PARSERS, bool)]

    def flag(self, name: str) -> str:
        return self.flags.get(name, "--" + name.replace("_", "-"))

    def add_to(self, parser: argparse.ArgumentParser) -> None:
        hints, docs = get_type_hints(self.cls, include_extras=True), field_docs(self.cls)
        fields = {f.name: f for f in dataclasses.fields(self.cls)}
        for name in self.names():
            kind, choices = _kind(hints[name])
            own = _default(fields[name]) if self.base is None else getattr(self.base, name)
            common = {"dest": self.dest_prefix + name, "default": argparse.SUPPRESS,
                      "help": _help(docs.get(name, ""), self.defaults.get(name, own))}
            if kind is bool:
                parser.add_argument(self.flag(name), action=argparse.BooleanOptionalAction, **common)
            elif choices is not None:
                parser.add_argument(self.flag(name), choices=choices, type=kind, **common)
            elif kind in PARSERS:
                parser.add_argument(self.flag(name), type=PARSERS[kind], metavar=_metavar(kind), **common)
            else:
                raise TypeError(f"no flag for {self.cls.__name__}.{name} of type {kind}")

    def given(self, args: argparse.Namespace) -> dict[str, Any]:
        """The fields given on the command line."""
        values = vars(args)
        return {name: values[self.dest_prefix + name] for name in self.names() if self.dest_prefix + name in values}

    def build(self, args: argparse.Namespace, **fixed: Any) -> Any:
        """The config from the flags given (the others keep the config's defaults) and ``fixed`` values; a
        value the config refuses is a ConfigError naming its flag."""
        given = self.given(args)
        try:
            if self.base is not None:
                return dataclasses.replace(self.base, **given, **fixed)
            return self.cls(**{**given, **fixed})
        except ConfigError as exc:
            raise ConfigError(self.rename(str(exc), given)) from None

    def rename(self, message: str, given: Iterable[str]) -> str:
        """A config's refusal (``invalid Cls: field = value: rule``) with the flag in place of the field."""
        for name in given:
            prefix = f"invalid {self.cls.__name__}: {name} = "
            if message.startswith(prefix):
                return f"{self.flag(name)} {message.removeprefix(prefix)}"
        return message


def _default(field: dataclasses.Field) -> Any:
    if field.default is not dataclasses.MISSING:
        return field.default
    return None if field.default_factory is dataclasses.MISSING else field.default_factory()


def _help(doc: str, default: Any) -> str | None:
    """A field's comment as a flag's help, with its default: a comment's ``None: ...`` (what a default of None
    means) is the default's wording."""
    text, _, means = doc.partition("; None: ")
    if default is None and means:
        default = means
    shown = "" if default is None else f" (default: {_words(default)})"
    return (text + shown).strip() or None


def _metavar(kind: type) -> str:
    return {int: "N", float: "X", Path: "PATH"}.get(kind, "TEXT")


def _words(value: Any) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    return f"{value:g}" if isinstance(value, float) else str(value)
