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
from ..core.validation import Flag, NoFlag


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


def _heading(cls: type, path: tuple[str, ...]) -> str:
    """A nested config's heading in the help: its dotted path and its docstring's first sentence."""
    first = (cls.__doc__ or "").strip().split("\n\n")[0].split(". ")[0].replace("\n", " ").replace("``", "").rstrip(".")
    return f"{'.'.join(path)} ({cls.__name__}){': ' + first if first else ''}"


def _config_type(hint: Any) -> type | None:
    """The config dataclass a field holds (``Cfg`` or ``Cfg | None``), or None for any other type."""
    kind, choices = _kind(hint)
    return kind if choices is None and dataclasses.is_dataclass(kind) else None


def _marks(hint: Any) -> tuple:
    """A field's ``Annotated`` metadata, outermost first (``Annotated[int, Field(...)] | None`` included)."""
    marks = []
    while True:
        origin = get_origin(hint)
        if origin is Annotated:
            marks.extend(hint.__metadata__)
            hint = get_args(hint)[0]
        elif origin in (Union, types.UnionType):
            hint = next(arg for arg in get_args(hint) if arg is not type(None))
        else:
            return tuple(marks)


@dataclasses.dataclass(frozen=True)
class Leaf:
    """One flag: the field at ``path`` (names from the outer config in) of config ``owner``."""

    path: tuple[str, ...]
    owner: type
    hint: Any
    default: Any
    flag: str

    @property
    def dest(self) -> str:
        return ".".join(self.path)


@dataclasses.dataclass(frozen=True)
class ConfigOptions:
    """The flags of config ``cls``: one per field of a scalar type (a number, text, path, switch or choice), the
    fields of nested configs included (flat: ``--fov``, not ``--tracking.fov``), all but those whose type says
    ``NO_FLAG``; a field's ``Flag("--name")`` names its flag.

    ``fields``: only these of the outer config's fields; ``exclude``: fields left out (dotted paths);
    ``beyond``: only the fields ``cls`` declares beyond this base class's; ``base``: an instance whose values are
    the defaults instead of the class's; ``alternatives``: named instances whose values the help shows as the
    defaults where they differ (a preset's, a mode's); ``defaults``: a field's default as words, where another
    stage fills it in; ``title``: the help's heading for these flags; ``shared``: a flag the parser has already
    (another config's field of the same name and meaning) is not added again."""

    cls: type
    fields: tuple[str, ...] | None = None
    exclude: tuple[str, ...] = ()
    beyond: type | None = None
    base: Any = None
    alternatives: tuple[tuple[str, Any], ...] = ()
    defaults: dict[str, str] = dataclasses.field(default_factory=dict)
    title: str | None = None
    shared: bool = False

    def leaves(self) -> list[Leaf]:
        known = {f.name for f in dataclasses.fields(self.cls)}
        unknown = set(self.fields or ()) - known
        if unknown:
            raise TypeError(f"{self.cls.__name__} has no field {sorted(unknown)}")
        skipped = {f.name for f in dataclasses.fields(self.beyond)} if self.beyond else set()
        return [leaf for leaf in _walk(self.cls, self.base, ())
                if (self.fields is None or leaf.path[0] in self.fields) and leaf.path[0] not in skipped
                and not any(leaf.dest == e or leaf.dest.startswith(e + ".") for e in self.exclude)]

    def names(self) -> list[str]:
        """The dotted paths of the fields that have flags."""
        return [leaf.dest for leaf in self.leaves()]

    def flag(self, name: str) -> str:
        return next(leaf.flag for leaf in self.leaves() if leaf.dest == name)

    def add_to(self, parser: argparse.ArgumentParser) -> None:
        """Add the flags to ``parser``: under ``title``, and a nested config's under a heading of its own."""
        top = parser.add_argument_group(self.title) if self.title else parser
        groups: dict[tuple[str, ...], Any] = {}
        for leaf in self.leaves():
            if self.shared and leaf.flag in parser._option_string_actions:
                continue
            outer = leaf.path[:-1]
            if outer and outer not in groups:
                groups[outer] = parser.add_argument_group(_heading(leaf.owner, outer))
            group = groups[outer] if outer else top
            kind, choices = _kind(leaf.hint)
            words = self.defaults.get(leaf.dest, self._default_words(leaf))
            common = {"dest": leaf.dest, "default": argparse.SUPPRESS,
                      "help": _help(field_docs(leaf.owner).get(leaf.path[-1], ""), words)}
            if kind is bool:
                group.add_argument(leaf.flag, action=argparse.BooleanOptionalAction, **common)
            elif choices is not None:
                group.add_argument(leaf.flag, choices=choices, type=kind, **common)
            else:
                group.add_argument(leaf.flag, type=PARSERS[kind], metavar=_metavar(kind), **common)

    def _default_words(self, leaf: Leaf) -> Any:
        """The default, or each alternative's where they differ (``paper: 10000, cpu: 3000``)."""
        values = [(name, _at(instance, leaf.path)) for name, instance in self.alternatives]
        values = [(name, value) for name, value in values if value is not _MISSING]
        if len({repr(value) for _, value in values}) > 1:
            return ", ".join(f"{name}: {_words(value)}" for name, value in values)
        return leaf.default

    def given(self, args: argparse.Namespace) -> dict[str, Any]:
        """The fields given on the command line, by dotted path."""
        values = vars(args)
        return {leaf.dest: values[leaf.dest] for leaf in self.leaves() if leaf.dest in values}

    def nested(self, args: argparse.Namespace) -> dict[str, Any]:
        """The fields given on the command line, as nested dicts (a nested config's fields under its name)."""
        tree: dict[str, Any] = {}
        for dest, value in self.given(args).items():
            *outer, name = dest.split(".")
            node = tree
            for part in outer:
                node = node.setdefault(part, {})
            node[name] = value
        return tree

    def build(self, args: argparse.Namespace, **fixed: Any) -> Any:
        """The config from the flags given (the others keep the defaults) and ``fixed`` values; a value the
        config refuses is a ConfigError naming its flag."""
        try:
            return _replaced(self.cls, self.base, {**self.nested(args), **fixed})
        except ConfigError as exc:
            raise ConfigError(self.rename(str(exc), self.given(args))) from None

    def rename(self, message: str, given: Iterable[str]) -> str:
        """A config's refusal (``invalid Cls: field = value: rule``) with the flag in place of the field."""
        for leaf in self.leaves():
            prefix = f"invalid {leaf.owner.__name__}: {leaf.path[-1]} = "
            if leaf.dest in given and message.startswith(prefix):
                return f"{leaf.flag} {message.removeprefix(prefix)}"
        return message


_MISSING = object()


def _at(instance: Any, path: tuple[str, ...]) -> Any:
    for name in path:
        instance = getattr(instance, name, _MISSING)
        if instance is _MISSING or instance is None:
            return _MISSING
    return instance


def _walk(cls: type, base: Any, path: tuple[str, ...]) -> Iterable[Leaf]:
    """The flag leaves of config ``cls`` (defaults from ``base`` where given), nested configs walked into."""
    hints = get_type_hints(cls, include_extras=True)
    for f in dataclasses.fields(cls):
        hint, marks = hints[f.name], _marks(hints[f.name])
        if any(isinstance(mark, NoFlag) for mark in marks):
            continue
        default = _default(f) if base is None else getattr(base, f.name)
        nested = _config_type(hint)
        if nested is not None:
            yield from _walk(nested, default if default is not None else nested(), (*path, f.name))
        elif _kind(hint)[0] in (*PARSERS, bool) or _kind(hint)[1] is not None:
            flag = next((mark.name for mark in marks if isinstance(mark, Flag)), "--" + f.name.replace("_", "-"))
            yield Leaf((*path, f.name), cls, hint, default, flag)


def _replaced(cls: type, base: Any, values: dict[str, Any]) -> Any:
    """``cls`` (or ``base`` with replacements) with ``values``, a nested config's dict applied to its own
    default (or ``base``'s)."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = get_type_hints(cls, include_extras=True)
    built = {}
    for name, value in values.items():
        nested = _config_type(hints[name]) if name in hints else None
        if nested is not None and isinstance(value, dict):
            inner = getattr(base, name) if base is not None else _default(fields[name])
            value = _replaced(nested, inner if inner is not None else nested(), value)
        built[name] = value
    return dataclasses.replace(base, **built) if base is not None else cls(**built)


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
    return (text + shown).strip().replace("%", "%%") or None  # argparse formats help with %


def _metavar(kind: type) -> str:
    return {int: "N", float: "X", Path: "PATH"}.get(kind, "TEXT")


def _words(value: Any) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    return f"{value:g}" if isinstance(value, float) else str(value)
