"""Files on disk: crash-safe writing, safe reading of the files users share, and which folders may be replaced.

The guarantees are stated in docs/safety.md:

- **Atomic writes.** A file or folder appears under its name only once complete (:func:`atomic_path`,
  :func:`atomic_folder`). Temporaries carry avatarmav's name and the writer's process id; those of an avatarmav
  process that is gone (killed) are removed by the next write of the same name (:func:`remove_stale_temporaries`).
- **Nothing is unpickled.** Checkpoints are read tensors-only (:func:`load_tensors`), ``.npz`` files without
  object arrays (:func:`load_arrays`), JSON through a parser with limits (:func:`read_json`); a file that
  is not what it should be is refused with one line.
- **No link, no pipe.** A file is read only if it is a regular file reached without a symbolic link
  (:func:`open_regular`), and a folder someone else may have made is refused as a whole when it holds a link or
  anything but files and folders (:func:`check_tree`): nothing inside it leads outside it.
- **Ownership.** A folder avatarmav makes holds a marker (``.avatarmav``) naming its kind. A command writes a
  new folder only where nothing is or into an empty folder, and ``--overwrite`` replaces only a folder of the
  same kind that avatarmav made, holding nothing but what avatarmav writes there and none of the command's
  inputs (:func:`check_output_folder`).
"""

from __future__ import annotations

import errno
import fnmatch
import hashlib
import io
import json
import os
import pickle
import re
import secrets
import shutil
import stat
import tempfile
import zipfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Iterator, TextIO

import numpy as np

from .errors import AvatarMavError, OutputError
from .resources import format_bytes, nearest_existing, require_memory

if TYPE_CHECKING:
    import torch

# ---------------------------------------------------------------------------------------------- writing

# ".NAME.avatarmav-PID-RANDOM.tmp" (a file) or ".NAME.avatarmav-PID-RANDOM.partial" (a folder): tempfile's 8
# random characters. The tag keeps them apart from other programs' temporaries, whose names are theirs.
TEMPORARY = re.compile(r"^\.(?P<name>.+)\.avatarmav-(?P<pid>\d+)-[a-z0-9_]{8}\.(?P<kind>tmp|partial)$")
PID_MAX_FILE = "/proc/sys/kernel/pid_max"
PID_MAX = 1 << 22  # Linux's largest process id, where the system does not say its own
_NO_FOLLOW = getattr(os, "O_NOFOLLOW", 0)


def _temporary_prefix(path: Path) -> str:
    return f".{path.name}.avatarmav-{os.getpid()}-"


def _pid_max() -> int:
    try:
        return int(Path(PID_MAX_FILE).read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return PID_MAX


def _process_gone(pid: int) -> bool:
    """Whether ``pid`` was a process that no longer runs. An id no process can have (0, beyond the system's
    largest) was never an avatarmav writer's: its temporary is not avatarmav's to remove."""
    if pid == os.getpid() or not 0 < pid <= _pid_max():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # it exists, under another user
        return False
    except OSError:  # no such signal machinery (Windows): keep it
        return False
    return False


def _is_stale(entry: os.DirEntry) -> bool:
    """Whether ``entry`` (named as a temporary) was left by an avatarmav process of this user that is gone: a
    regular file, or a folder holding avatarmav's marker (:func:`atomic_folder` writes it first)."""
    match = TEMPORARY.match(entry.name)
    if match is None or not _process_gone(int(match["pid"])):
        return False
    info = entry.stat(follow_symlinks=False)
    if hasattr(os, "getuid") and info.st_uid != os.getuid():
        return False
    if match["kind"] == "tmp":
        return stat.S_ISREG(info.st_mode)
    return stat.S_ISDIR(info.st_mode) and folder_kind(Path(entry.path)) is not None


def remove_stale_temporaries(folder: Path, name: str) -> None:
    """Delete the temporaries of ``folder/name`` that earlier writes by avatarmav processes left when they were
    killed (:func:`_is_stale`); the temporaries of other names, of running processes and of other programs stay."""
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return
    for entry in entries:
        match = TEMPORARY.match(entry.name)
        if match is None or match["name"] != name or not _is_stale(entry):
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
    remove_stale_temporaries(path.parent, path.name)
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


def open_for_append(path: Path) -> TextIO:
    """The text file ``path`` (made if missing) open to add lines at its end, line-buffered, never through a link
    at ``path``."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | _NO_FOLLOW, 0o666)
    except OSError as exc:
        if exc.errno == errno.ELOOP or os.path.islink(path):
            raise OutputError(_link_refusal(str(path))) from None
        raise
    return os.fdopen(fd, "a", encoding="utf-8", buffering=1)


def append_line(path: Path, line: str) -> None:
    """Add ``line`` and a newline to the file ``path`` (:func:`open_for_append`)."""
    with open_for_append(path) as file:
        file.write(line + "\n")


def write_json(path: Path, data) -> None:
    """Write ``data`` as indented JSON, atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2) + "\n")


# ---------------------------------------------------------------------------------------------- reading

# Opened without waiting for a writer (a named pipe), and without following a link at the path (_NO_FOLLOW).
_OPEN_FLAGS = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0)
_KINDS = ((stat.S_ISFIFO, "a named pipe"), (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a device"),
          (stat.S_ISBLK, "a device"), (stat.S_ISDIR, "a folder"))


def _not_a_file(what: str, mode: int) -> str:
    kind = next((name for test, name in _KINDS if test(mode)), "something else")
    return f"{what} is not a file but {kind}: avatarmav reads only regular files"


def _link_refusal(what: str) -> str:
    return (f"{what} is a symbolic link: avatarmav reads no link inside a folder someone may have made (it can "
            "lead to any file on this machine); put the file itself there")


@contextmanager
def open_regular(path: Path, error: type[AvatarMavError] = AvatarMavError, what: str | None = None,
                 follow: bool = False) -> Iterator[io.BufferedReader]:
    """``path`` open for reading, once it is known to be a regular file: not a link (unless ``follow``: a path
    the user named), not a named pipe, socket or device. ``error`` with one line otherwise, or when it is
    missing or unreadable."""
    what = what or str(path)
    try:
        fd = os.open(path, _OPEN_FLAGS | (0 if follow else _NO_FOLLOW))
    except FileNotFoundError:
        raise error(f"{what} is missing") from None
    except OSError as exc:
        if exc.errno == errno.ELOOP or (not follow and os.path.islink(path)):
            raise error(_link_refusal(what)) from None
        raise error(f"cannot read {what}: {exc.strerror or exc}") from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        raise error(_not_a_file(what, mode))
    os.set_blocking(fd, True)
    with os.fdopen(fd, "rb") as file:
        yield file


LARGE_READ_BYTES = 1 << 26  # a read above this size is checked against the free memory first


def read_file(path: Path, error: type[AvatarMavError] = AvatarMavError, what: str | None = None,
              max_bytes: int = 1 << 30, follow: bool = False) -> bytes:
    """The bytes of the regular file ``path`` (:func:`open_regular`). ``error`` with one line (naming ``what``,
    default the path) when it is missing, not such a file, unreadable or larger than ``max_bytes``; a
    ResourceError when it does not fit in the free memory."""
    what = what or str(path)
    try:
        with open_regular(path, error, what, follow) as file:
            size = os.fstat(file.fileno()).st_size
            if size > max_bytes:
                raise error(f"{what} is larger than {format_bytes(max_bytes)}: not a file avatarmav wrote")
            if size > LARGE_READ_BYTES:
                import torch

                require_memory(size, f"reading {what}", torch.device("cpu"))
            data = file.read(max_bytes + 1)
    except OSError as exc:
        raise error(f"cannot read {what}: {exc.strerror or exc}") from None
    if len(data) > max_bytes:  # grown since
        raise error(f"{what} is larger than {format_bytes(max_bytes)}: not a file avatarmav wrote")
    return data


def read_json(path: Path, error: type[AvatarMavError] = AvatarMavError, what: str | None = None,
              max_bytes: int = 1 << 30):
    """The JSON value in ``path``; :func:`read_file`'s errors, and ``error`` when it is not UTF-8 JSON (too
    deep a nesting included)."""
    data = read_file(path, error, what, max_bytes)
    try:
        return json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise error(f"{what or path} is not valid JSON: {str(exc)[:200]}") from None


def file_sha256(path: Path, error: type[AvatarMavError] = AvatarMavError, follow: bool = False) -> str:
    """The SHA-256 of the regular file ``path`` (:func:`open_regular`), hex."""
    digest = hashlib.sha256()
    try:
        with open_regular(path, error, follow=follow) as file:
            for block in iter(lambda: file.read(1 << 20), b""):
                digest.update(block)
    except OSError as exc:
        raise error(f"cannot read {path}: {exc.strerror or exc}") from None
    return digest.hexdigest()


def check_tree(folder: Path, error: type[AvatarMavError] = AvatarMavError) -> None:
    """Refuse a folder someone else may have made (a run, a dataset, an export, a pipeline's or a batch's OUT)
    when anything inside it is a symbolic link, or anything but a regular file or a folder: then no path into
    it leads out of it, and no read waits on a pipe. ``folder`` itself may be reached through a link (the user
    named it)."""
    pending = [Path(folder)]
    while pending:
        try:
            entries = list(os.scandir(pending.pop()))
        except OSError:
            continue  # unreadable: the reads that need it say so
        for entry in entries:
            if entry.is_symlink():
                raise error(_link_refusal(entry.path))
            if entry.is_dir(follow_symlinks=False):
                pending.append(Path(entry.path))
            elif not entry.is_file(follow_symlinks=False):
                raise error(_not_a_file(entry.path, entry.stat(follow_symlinks=False).st_mode))


def load_tensors(path: Path, device: torch.device, error: type[AvatarMavError] = AvatarMavError):
    """A ``torch.save`` file read with ``weights_only=True``: tensors, numbers, strings and containers only.

    A file that would build any other Python object when unpickled (the way a crafted file runs code) is
    refused before that object exists; so is a damaged file, a link, a pipe, or one larger than the free memory.
    """
    import torch  # here: the command line reads this module before it knows whether its command needs torch

    path = Path(path)
    try:
        with open_regular(path, error) as file:
            require_memory(os.fstat(file.fileno()).st_size, f"reading {path}", torch.device("cpu"))
            return torch.load(file, map_location=device, weights_only=True)
    except pickle.UnpicklingError as exc:
        if "GLOBAL" in str(exc):  # the weights-only unpickler met a class or function to import: refused
            raise error(f"refused {path}: it holds Python objects other than tensors and plain data (a checkpoint "
                        "never does; such a file can run code when loaded)") from None
        raise error(f"cannot read {path}: not a checkpoint, or damaged ({one_line(exc)})") from None
    except AvatarMavError:
        raise
    except Exception as exc:  # a damaged file: torch raises several unrelated types
        raise error(f"cannot read {path}: not a checkpoint, or damaged ({one_line(exc)})") from None


def one_line(exc: BaseException, limit: int = 300) -> str:
    """An exception's message on one line (a library's wrapped lines joined), cut at a word beyond ``limit``
    characters; its type when it has none."""
    text = " ".join(str(exc).split())
    if len(text) > limit:
        text = text[:limit].rsplit(" ", 1)[0] + " ..."
    return text or type(exc).__name__


def load_arrays(path: Path, names: Iterable[str], error: type[AvatarMavError] = AvatarMavError,
                max_bytes: int = 1 << 28) -> dict[str, np.ndarray]:
    """The named numeric arrays of an ``.npz`` file, never unpickled (``allow_pickle=False``).

    ``error`` with one line when the file is damaged, misses one of ``names``, holds an object or non-numeric
    array, would unpack to more than ``max_bytes``, or is not a regular file (:func:`read_file`).
    """
    path = Path(path)
    names = list(names)
    data = io.BytesIO(read_file(path, error, max_bytes=max_bytes))
    try:
        with zipfile.ZipFile(data) as archive:
            unpacked = sum(info.file_size for info in archive.infolist())
        if unpacked > max_bytes:
            raise error(f"{path} unpacks to {format_bytes(unpacked)}: not a file avatarmav wrote")
        with np.load(data, allow_pickle=False) as npz:
            missing = [name for name in names if name not in npz.files]
            if missing:
                raise error(f"{path} has no array {', '.join(missing)}")
            arrays = {name: npz[name] for name in names}
    except AvatarMavError:
        raise
    except ValueError as exc:  # object arrays: numpy refuses to unpickle them
        raise error(f"refused {path}: {one_line(exc)}") from None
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
            unmarked = TEMPORARY.match(name) and folder_kind(Path(root) / name) is None  # not a folder of ours
            if kind.owns(prefix + name, is_dir=not is_link) and not unmarked:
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
            "avatarmav replaces only such folders; delete it yourself or choose another folder"
        )
    held = [str(p) for p in inputs if p is not None and _inside(p, folder)]
    if held:
        raise OutputError(f"{folder} holds {held[0]}, which this command reads: choose another output folder")
    foreign = _foreign_entries(folder, kind)
    if foreign:
        more = f" and {len(foreign) - 3} more" if len(foreign) > 3 else ""
        raise OutputError(
            f"{folder} holds files avatarmav did not make ({', '.join(foreign[:3])}{more}); replacing the folder "
            "would delete them: move them away or choose another folder"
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


def require_utf8_name(path: Path | str, error: type[AvatarMavError] = AvatarMavError) -> None:
    """Refuse a file name that is not valid UTF-8 (bytes the system decoded as escapes): avatarmav writes the names
    it is given into JSON, CSV and HTML, which are UTF-8."""
    try:
        str(path).encode("utf-8")
    except UnicodeEncodeError:
        shown = os.fsencode(str(path)).decode("utf-8", "backslashreplace")
        raise error(f"the name {shown} is not valid UTF-8 (avatarmav writes the names it is given into JSON, CSV "
                    "and HTML): rename it") from None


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
    remove_stale_temporaries(path.parent, path.name)
    tmp = Path(tempfile.mkdtemp(prefix=_temporary_prefix(path), suffix=".partial", dir=path.parent))
    try:
        mark_folder(tmp, kind)  # first: a kill leaves a temporary the next write knows as avatarmav's
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes owner-only folders; give the usual permissions
        check_output_folder(path, kind, overwrite, inputs)  # again now: files may have come since
        if path.is_dir() and any(path.iterdir()):
            # aside under a temporary's name (its marker goes with it): a kill from here on leaves a stale
            # temporary the next write removes, never an empty folder or a half-replaced one
            old = path.parent / f"{_temporary_prefix(path)}{secrets.token_hex(4)}.partial"
            os.rename(path, old)
            try:
                os.replace(tmp, path)
            except BaseException:
                os.rename(old, path)  # the old folder back, whole
                raise
            shutil.rmtree(old)
        else:
            if path.is_dir():
                path.rmdir()
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
