"""Files on disk: crash-safe writing, safe reading of the files users share, and which folders may be replaced.

The guarantees are stated in docs/safety.md:

- **Atomic writes.** A file or folder appears under its name only once complete (:func:`atomic_path`,
  :func:`atomic_folder`). Temporaries carry the writer's process id; those of a process that is gone (killed)
  are removed by the next write into the same folder (:func:`remove_stale_temporaries`).
- **Nothing is unpickled.** Checkpoints are read tensors-only (:func:`load_tensors`), ``.npz`` files without
  object arrays (:func:`load_arrays`), JSON through a parser with limits (:func:`read_json`); a file that
  is not what it should be is refused with one line.
- **Ownership.** A folder avatarmav makes holds a marker (``.avatarmav``) naming its kind. A command writes a
  new folder only where nothing is or into an empty folder, and ``--overwrite`` replaces only a folder of the
  same kind that avatarmav made, holding nothing but what avatarmav writes there and none of the command's
  inputs (:func:`check_output_folder`).
"""

from __future__ import annotations

import fnmatch
import json
import os
import pickle
import re
import shutil
import tempfile
import zipfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
import torch

from .errors import AvatarMavError, OutputError
from .resources import format_bytes, nearest_existing, require_memory

# ---------------------------------------------------------------------------------------------- writing

# ".NAME.PID-RANDOM.tmp" (a file) or ".NAME.PID-RANDOM.partial" (a folder): tempfile's 8 random characters.
TEMPORARY = re.compile(r"^\..+\.(?P<pid>\d+)-[a-z0-9_]{8}\.(tmp|partial)$")


def _temporary_prefix(path: Path) -> str:
    return f".{path.name}.{os.getpid()}-"


def _process_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    return True


def remove_stale_temporaries(folder: Path) -> None:
    """Delete the temporaries in ``folder`` left by avatarmav processes that no longer run (killed mid-write)."""
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return
    for entry in entries:
        match = TEMPORARY.match(entry.name)
        if match is None or _process_alive(int(match["pid"])):
            continue
        if entry.is_dir(follow_symlinks=False):
            shutil.rmtree(entry.path, ignore_errors=True)
        else:
            Path(entry.path).unlink(missing_ok=True)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path.parent)
    fd, tmp = tempfile.mkstemp(prefix=_temporary_prefix(path), suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes owner-only files; give the usual permissions
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_json(path: Path, data) -> None:
    """Write ``data`` as indented JSON, atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2) + "\n")


# ---------------------------------------------------------------------------------------------- reading


def read_file(path: Path, error: type[AvatarMavError] = AvatarMavError, what: str | None = None,
              max_bytes: int = 1 << 30) -> bytes:
    """The bytes of ``path``. ``error`` with one line (naming ``what``, default the path) when the file is
    missing, not a file, unreadable or larger than ``max_bytes``."""
    what = what or str(path)
    path = Path(path)
    if not path.is_file():
        raise error(f"{what} is missing" if not path.exists() else f"{what} is not a file")
    try:
        if path.stat().st_size > max_bytes:
            raise error(f"{what} is larger than {format_bytes(max_bytes)}: not a file avatarmav wrote")
        return path.read_bytes()
    except OSError as exc:
        raise error(f"cannot read {what}: {exc.strerror or exc}") from None


def read_json(path: Path, error: type[AvatarMavError] = AvatarMavError, what: str | None = None,
              max_bytes: int = 1 << 30):
    """The JSON value in ``path``; :func:`read_file`'s errors, and ``error`` when it is not UTF-8 JSON (too
    deep a nesting included)."""
    data = read_file(path, error, what, max_bytes)
    try:
        return json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise error(f"{what or path} is not valid JSON: {str(exc)[:200]}") from None


def load_tensors(path: Path, device: torch.device, error: type[AvatarMavError] = AvatarMavError):
    """A ``torch.save`` file read with ``weights_only=True``: tensors, numbers, strings and containers only.

    A file that would build any other Python object when unpickled (the way a crafted file runs code) is
    refused before that object exists; so is a damaged file, or one larger than the free memory.
    """
    path = Path(path)
    try:
        require_memory(path.stat().st_size, f"reading {path}", torch.device("cpu"))
        return torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError as exc:
        if "GLOBAL" in str(exc):  # the weights-only unpickler met a class or function to import: refused
            raise error(f"refused {path}: it holds Python objects other than tensors and plain data (a checkpoint "
                        "never does; such a file can run code when loaded)") from None
        raise error(f"cannot read {path}: not a checkpoint, or damaged ({first_line(exc)})") from None
    except AvatarMavError:
        raise
    except Exception as exc:  # a damaged file: torch raises several unrelated types
        raise error(f"cannot read {path}: not a checkpoint, or damaged ({first_line(exc)})") from None


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (at most 200 characters), or its type when it has none."""
    lines = str(exc).strip().splitlines()
    return lines[0][:200] if lines else type(exc).__name__


def load_arrays(path: Path, names: Iterable[str], error: type[AvatarMavError] = AvatarMavError,
                max_bytes: int = 1 << 28) -> dict[str, np.ndarray]:
    """The named numeric arrays of an ``.npz`` file, never unpickled (``allow_pickle=False``).

    ``error`` with one line when the file is damaged, misses one of ``names``, holds an object or non-numeric
    array, or would unpack to more than ``max_bytes``.
    """
    path = Path(path)
    names = list(names)
    try:
        with zipfile.ZipFile(path) as archive:
            unpacked = sum(info.file_size for info in archive.infolist())
        if unpacked > max_bytes:
            raise error(f"{path} unpacks to {format_bytes(unpacked)}: not a file avatarmav wrote")
        with np.load(path, allow_pickle=False) as data:
            missing = [name for name in names if name not in data.files]
            if missing:
                raise error(f"{path} has no array {', '.join(missing)}")
            arrays = {name: data[name] for name in names}
    except AvatarMavError:
        raise
    except ValueError as exc:  # object arrays: numpy refuses to unpickle them
        raise error(f"refused {path}: {first_line(exc)}") from None
    except (OSError, zipfile.BadZipFile, EOFError, KeyError) as exc:
        raise error(f"cannot read {path}: not an .npz file, or damaged ({str(exc)[:200]})") from None
    for name, array in arrays.items():
        if not (np.issubdtype(array.dtype, np.number) and not np.issubdtype(array.dtype, np.complexfloating)):
            raise error(f"{path}: array {name} holds {array.dtype} values, not real numbers")
    return arrays


# ---------------------------------------------------------------------------------------------- ownership

MARKER_FILE = ".avatarmav"


@dataclass(frozen=True)
class FolderKind:
    """A kind of folder avatarmav makes: its name and what it may hold, as glob patterns of paths relative to
    the folder (``/``-separated; ``*`` does not cross a ``/``). The marker and temporaries are always allowed."""

    name: str
    patterns: tuple[str, ...]

    def with_folder(self, folder: str, kind: "FolderKind") -> "FolderKind":
        """This kind with a sub-folder ``folder`` of ``kind`` inside."""
        nested = (MARKER_FILE, *kind.patterns)
        return FolderKind(self.name, self.patterns + tuple(f"{folder}/{p}" for p in nested))

    def owns(self, relative: str, is_dir: bool) -> bool:
        """Whether avatarmav may have made ``relative`` (a file, or with ``is_dir`` a folder) in such a folder."""
        parts = relative.split("/")
        if any(TEMPORARY.match(part) for part in parts):
            return True
        patterns = (MARKER_FILE, *self.patterns)
        if is_dir:
            return any(_match_parts(parts, p.split("/")[: len(parts)]) for p in patterns
                       if p.count("/") >= len(parts))
        return any(_match_parts(parts, p.split("/")) for p in patterns)


def _match_parts(parts: list[str], pattern: list[str]) -> bool:
    return len(parts) == len(pattern) and all(fnmatch.fnmatchcase(a, b) for a, b in zip(parts, pattern))


def mark_folder(folder: Path, kind: FolderKind) -> None:
    """Write ``kind``'s marker into ``folder``: avatarmav made it and may replace it later."""
    write_json(Path(folder) / MARKER_FILE, {"made_by": "avatarmav", "kind": kind.name})


def folder_kind(folder: Path) -> str | None:
    """The kind named by ``folder``'s marker, or None when it has none (or an unreadable one)."""
    try:
        marker = read_json(Path(folder) / MARKER_FILE, max_bytes=1 << 16)
    except AvatarMavError:
        return None
    return marker.get("kind") if isinstance(marker, dict) and marker.get("made_by") == "avatarmav" else None


def _foreign_entries(folder: Path, kind: FolderKind) -> list[str]:
    """The paths under ``folder`` (relative; folders end in ``/``) that ``kind`` does not own; a folder not
    owned is listed, not entered."""
    foreign = []
    for root, dirs, files in os.walk(folder):
        base = Path(root).relative_to(folder).as_posix()
        prefix = "" if base == "." else base + "/"
        kept = []
        for name in dirs:
            is_link = os.path.islink(os.path.join(root, name))
            if kind.owns(prefix + name, is_dir=not is_link):
                kept.append(name)
            else:
                foreign.append(prefix + name + ("" if is_link else "/"))
        dirs[:] = kept
        foreign += [prefix + name for name in files if not kind.owns(prefix + name, is_dir=False)]
    return sorted(foreign)


def _inside(path: Path, folder: Path) -> bool:
    return Path(path).resolve().is_relative_to(Path(folder).resolve())


def check_replaceable(folder: Path, kind: FolderKind, inputs: Iterable[Path] = ()) -> None:
    """Refuse to delete ``folder`` unless it is a ``kind`` folder avatarmav made, holds only what avatarmav
    writes there and none of ``inputs`` (files the command is about to read)."""
    folder = Path(folder)
    if folder_kind(folder) != kind.name:
        raise OutputError(
            f"{folder} was not made by avatarmav as a {kind.name} folder (it has no {MARKER_FILE} marker of one): "
            "--overwrite replaces only such folders; delete it yourself or choose another folder"
        )
    held = [str(p) for p in inputs if p is not None and _inside(p, folder)]
    if held:
        raise OutputError(f"{folder} holds {held[0]}, which this command reads: choose another output folder")
    foreign = _foreign_entries(folder, kind)
    if foreign:
        more = f" and {len(foreign) - 3} more" if len(foreign) > 3 else ""
        raise OutputError(
            f"{folder} holds files avatarmav did not make ({', '.join(foreign[:3])}{more}); --overwrite would "
            "delete them: move them away or choose another folder"
        )


def require_writable(folder: Path) -> None:
    """Fail early when ``folder`` (or, if it does not exist yet, the folder it would be made in) cannot be
    written: read-only disk, no permission, or a file where a folder should be."""
    target = nearest_existing(folder)
    if not target.is_dir():
        raise OutputError(f"cannot make {folder}: {target} is a file, not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".avatarmav-write-test-", dir=target)
        os.close(fd)
        os.remove(probe)
    except OSError as exc:
        raise OutputError(f"cannot write to {target}: {exc.strerror or exc}") from None


def check_output_file(path: Path, suffix: str) -> Path:
    """An output file's path, checked before any work: the right suffix, not a folder, in a writable place."""
    path = Path(path)
    if path.suffix.lower() != suffix:
        raise OutputError(f"the output {path} must be a {suffix} file")
    if path.is_dir():
        raise OutputError(f"{path} is a folder: give a file name ending in {suffix}")
    require_writable(path.parent)
    return path


def check_output_folder(path: Path, kind: FolderKind, overwrite: bool | None = False,
                        inputs: Iterable[Path] = ()) -> None:
    """The ownership rule, checked before any work, for a new ``kind`` folder at ``path``.

    ``path`` may not exist yet, or be an empty folder. An existing folder with content is refused unless
    ``overwrite`` (None: the command has no ``--overwrite``) and :func:`check_replaceable` allows it. A file or
    a link at ``path`` is refused, and so is a place that cannot be written (:func:`require_writable`).
    """
    path = Path(path)
    if path.is_symlink():
        raise OutputError(f"{path} is a symbolic link: give the folder it points to, or another name")
    if path.exists() and not path.is_dir():
        raise OutputError(f"{path} is a file: avatarmav writes a folder there, and never replaces a file with one")
    if path.is_dir() and any(path.iterdir()):
        if not overwrite:
            remedy = "pass --overwrite to replace it" if overwrite is not None else "choose a new or an empty folder"
            raise OutputError(f"{path} already exists ({remedy})")
        check_replaceable(path, kind, inputs)
    require_writable(path.parent)  # where an atomic folder's temporary is made
    if path.exists():
        require_writable(path)


def remove_owned_folder(folder: Path, kind: FolderKind, inputs: Iterable[Path] = ()) -> None:
    """Delete ``folder`` after :func:`check_replaceable` (checked again now: files may have come since)."""
    check_replaceable(folder, kind, inputs)
    shutil.rmtree(folder)


@contextmanager
def atomic_folder(path: Path, kind: FolderKind, overwrite: bool = False, inputs: Iterable[Path] = ()) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; it becomes ``path`` (with ``kind``'s marker) only once the
    block succeeds. Then ``path`` is checked by :func:`check_output_folder` (callers check it before their work
    too, to fail early) and an existing folder replaced: renamed aside, the new one renamed in, the old deleted."""
    path, inputs = Path(path), list(inputs)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path.parent)
    tmp = Path(tempfile.mkdtemp(prefix=_temporary_prefix(path), suffix=".partial", dir=path.parent))
    try:
        yield tmp
        mark_folder(tmp, kind)
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes owner-only folders; give the usual permissions
        check_output_folder(path, kind, overwrite, inputs)  # again now: files may have come since
        if path.is_dir() and any(path.iterdir()):
            old = Path(tempfile.mkdtemp(prefix=_temporary_prefix(path), suffix=".partial", dir=path.parent))
            os.replace(path, old)  # onto the empty temporary folder: a rename
            os.replace(tmp, path)
            shutil.rmtree(old)
        else:
            if path.is_dir():
                path.rmdir()
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
