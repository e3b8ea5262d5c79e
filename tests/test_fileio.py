"""Files on disk: atomic writes and their leftovers, safe reading of shared files, and the ownership rule."""

from __future__ import annotations

import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from avatarmav.core import resources
from avatarmav.core.errors import AvatarMavError, OutputError, ResourceError
from avatarmav.core.fileio import (
    MARKER_FILE,
    FolderKind,
    atomic_folder,
    atomic_path,
    check_output_folder,
    load_arrays,
    load_tensors,
    mark_folder,
    read_json,
    remove_owned_folder,
    remove_stale_temporaries,
    require_writable,
)

KIND = FolderKind("thing", ("data.json", "frames/*.png"))
OTHER = FolderKind("other", ("data.json",))


def dead_pid() -> int:
    """The id of a process that has exited (and been reaped)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def owned(folder: Path, files=("data.json", "frames/000000.png")) -> Path:
    for name in files:
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_text(name)
    mark_folder(folder, KIND)
    return folder


# ---------------------------------------------------------------------------------------------- temporaries


def killed(path: Path, pid: int | None = None) -> Path:
    """The name of the temporary file an avatarmav process (``pid``, default one that is gone) writes ``path``
    through."""
    return path.parent / f".{path.name}.avatarmav-{dead_pid() if pid is None else pid}-abcd1234.tmp"


def test_a_killed_writers_temporaries_are_removed_by_the_next_write_of_that_name(tmp_path):
    stale_file = killed(tmp_path / "checkpoint.pt")
    stale_folder = tmp_path / f".data.avatarmav-{dead_pid()}-abcd1234.partial"
    live = killed(tmp_path / "checkpoint.pt", os.getpid())  # this process: still writing it
    stale_file.write_bytes(b"x" * 1000)
    (stale_folder / "frames").mkdir(parents=True)
    mark_folder(stale_folder, KIND)
    live.write_text("writing")
    with atomic_path(tmp_path / "checkpoint.pt") as tmp:
        tmp.write_text("new")
    assert (tmp_path / "checkpoint.pt").read_text() == "new"
    assert not stale_file.exists() and stale_folder.exists() and live.exists()  # each name its own leftovers
    with atomic_folder(tmp_path / "data", KIND) as tmp:
        (tmp / "data.json").write_text("{}")
    assert not stale_folder.exists() and live.exists()


def test_what_avatarmav_did_not_make_is_never_swept_as_a_temporary(tmp_path):
    """Names like avatarmav's of other programs, of the user, of no process (a process id beyond the system's
    largest), a folder without avatarmav's marker, a link: all stay."""
    dead = dead_pid()
    kept = [tmp_path / ".notes.txt.999999-abcdefgh.tmp", tmp_path / f".notes.txt.{dead}-abcdefgh.tmp",
            tmp_path / ".notes.txt.avatarmav-99999999-abcdefgh.tmp", tmp_path / ".notes.txt.avatarmav-0-abcdefgh.tmp"]
    for path in kept:
        path.write_text("the user's")
    photos = tmp_path / f".notes.txt.avatarmav-{dead}-abcdefgh.partial"  # a folder, but not one avatarmav made
    (photos / "holiday").mkdir(parents=True)
    link = tmp_path / f".notes.txt.avatarmav-{dead}-linklink.tmp"
    link.symlink_to(tmp_path / "elsewhere")
    with atomic_path(tmp_path / "notes.txt") as tmp:
        tmp.write_text("new")
    assert all(path.exists() for path in kept) and (photos / "holiday").is_dir() and link.is_symlink()


def test_a_failed_atomic_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "a.json"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("crash")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_remove_stale_temporaries_ignores_a_missing_folder(tmp_path):
    remove_stale_temporaries(tmp_path / "nowhere", "data")  # nothing to do, no error


# ---------------------------------------------------------------------------------------------- reading


class Payload:
    """Unpickling this runs ``touch MARK``: what a crafted checkpoint would do."""

    def __init__(self, mark: Path):
        self.mark = mark

    def __reduce__(self):
        return os.system, (f"touch {self.mark}",)


def test_a_pickle_that_would_run_code_is_refused_and_does_not_run(tmp_path):
    mark = tmp_path / "pwned"
    path = tmp_path / "checkpoint.pt"
    torch.save({"step": 1, "model": {}, "x": Payload(mark)}, path)
    with pytest.raises(AvatarMavError, match="holds Python objects other than tensors"):
        load_tensors(path, torch.device("cpu"))
    assert not mark.exists()


def test_tensors_and_plain_data_load(tmp_path):
    path = tmp_path / "checkpoint.pt"
    torch.save({"step": 3, "weights": torch.arange(4.0), "config": {"a": (1, 2), "b": None}}, path)
    state = load_tensors(path, torch.device("cpu"))
    assert state["step"] == 3 and torch.equal(state["weights"], torch.arange(4.0)) and state["config"]["a"] == (1, 2)


@pytest.mark.parametrize("content", [b"", b"not a checkpoint", b"PK\x03\x04 broken zip"])
def test_a_damaged_checkpoint_is_one_error(tmp_path, content):
    path = tmp_path / "checkpoint.pt"
    path.write_bytes(content)
    with pytest.raises(AvatarMavError, match="not a checkpoint, or damaged"):
        load_tensors(path, torch.device("cpu"))


def test_npz_object_arrays_are_refused_not_unpickled(tmp_path):
    path = tmp_path / "face_model.npz"
    np.savez(path, neutral=np.array([Payload(tmp_path / "pwned")], dtype=object), basis=np.zeros(3))
    with pytest.raises(AvatarMavError, match="refused"):
        load_arrays(path, ["neutral", "basis"])
    assert not (tmp_path / "pwned").exists()


@pytest.mark.parametrize("write, message", [
    (lambda p: np.savez(p, neutral=np.zeros(3)), "has no array basis"),
    (lambda p: p.write_bytes(b"garbage"), "not an .npz file"),
    (lambda p: np.savez(p, neutral=np.zeros(3), basis=np.array(["a", "b"])), "not real numbers"),
    (lambda p: np.savez_compressed(p, neutral=np.zeros(3), basis=np.zeros(2**26)), "unpacks to"),
])
def test_npz_problems_are_one_error(tmp_path, write, message):
    path = tmp_path / "face_model.npz"
    write(path)
    with pytest.raises(AvatarMavError, match=message):
        load_arrays(path, ["neutral", "basis"])


@pytest.mark.parametrize("content, message", [
    (b'{"a": ', "not valid JSON"),
    (b"\xff\xfe{}", "not valid JSON"),
    (b"[" * 100_000 + b"]" * 100_000, "not valid JSON"),  # deeper than Python's recursion limit
])
def test_json_problems_are_one_error(tmp_path, content, message):
    path = tmp_path / "x.json"
    path.write_bytes(content)
    with pytest.raises(AvatarMavError, match=message):
        read_json(path)


def test_json_missing_or_a_folder(tmp_path):
    with pytest.raises(AvatarMavError, match="is missing"):
        read_json(tmp_path / "nowhere.json")
    with pytest.raises(AvatarMavError, match="is not a file"):
        read_json(tmp_path)


# ---------------------------------------------------------------------------------------------- ownership


def test_what_a_kind_owns():
    nested = FolderKind("outer", ("state.json",)).with_folder("inner", KIND)
    assert nested.owns("state.json", False) and nested.owns("inner/data.json", False)
    assert nested.owns("inner/frames/000001.png", False) and nested.owns("inner/frames", True)
    assert nested.owns(f"inner/{MARKER_FILE}", False) and nested.owns(MARKER_FILE, False)
    assert nested.owns(".state.json.avatarmav-123-abcd1234.tmp", False)  # a killed writer's temporary
    assert not nested.owns(".state.json.123-abcd1234.tmp", False)  # another program's
    assert not nested.owns("data.json", False)  # only inside inner/
    assert not nested.owns("inner/frames/a/b.png", False)  # * does not cross a /
    assert not nested.owns("inner/frames/notes.txt", False)
    assert not nested.owns("inner/data.json", True)  # a folder where a file belongs


def test_a_new_or_empty_folder_may_be_written(tmp_path):
    check_output_folder(tmp_path / "new" / "deeper", KIND)
    (tmp_path / "empty").mkdir()
    check_output_folder(tmp_path / "empty", KIND)


def test_an_existing_folder_needs_overwrite(tmp_path):
    folder = owned(tmp_path / "out")
    with pytest.raises(OutputError, match="already exists .pass --overwrite"):
        check_output_folder(folder, KIND)
    with pytest.raises(OutputError, match="already exists .choose a new or an empty folder"):
        check_output_folder(folder, KIND, overwrite=None)
    check_output_folder(folder, KIND, overwrite=True)


def test_overwrite_refuses_a_folder_avatarmav_did_not_make(tmp_path):
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "data.json").write_text("my own tracker's output")
    with pytest.raises(OutputError, match="was not made by avatarmav as a thing folder"):
        check_output_folder(folder, KIND, overwrite=True)
    mark_folder(folder, OTHER)  # made by avatarmav, but as another kind
    with pytest.raises(OutputError, match="was not made by avatarmav as a thing folder"):
        check_output_folder(folder, KIND, overwrite=True)


def test_overwrite_refuses_a_folder_with_files_it_did_not_make(tmp_path):
    folder = owned(tmp_path / "out")
    (folder / "thesis.tex").write_text("mine")
    (folder / "frames" / "holiday").mkdir()
    before = snapshot(folder)
    with pytest.raises(OutputError, match=r"holds files avatarmav did not make \(frames/holiday/, thesis.tex\)"):
        check_output_folder(folder, KIND, overwrite=True)
    with pytest.raises(OutputError, match="did not make"):
        remove_owned_folder(folder, KIND)
    assert snapshot(folder) == before


def test_overwrite_refuses_a_folder_holding_an_input(tmp_path):
    folder = owned(tmp_path / "out", files=("data.json", "frames/000000.png"))
    with pytest.raises(OutputError, match="holds .*000000.png, which this command reads"):
        check_output_folder(folder, KIND, overwrite=True, inputs=[folder / "frames" / "000000.png"])


def test_a_file_or_a_link_is_never_replaced_by_a_folder(tmp_path):
    (tmp_path / "file").write_text("mine")
    with pytest.raises(OutputError, match="is a file"):
        check_output_folder(tmp_path / "file", KIND, overwrite=True)
    owned(tmp_path / "target")
    (tmp_path / "link").symlink_to(tmp_path / "target")
    with pytest.raises(OutputError, match="symbolic link"):
        check_output_folder(tmp_path / "link", KIND, overwrite=True)
    with pytest.raises(OutputError, match="is a file, not a folder"):
        check_output_folder(tmp_path / "file" / "out", KIND)


def test_atomic_folder_replaces_only_at_the_end_and_marks_the_folder(tmp_path):
    folder = owned(tmp_path / "out")
    with pytest.raises(RuntimeError):
        with atomic_folder(folder, KIND, overwrite=True) as tmp:
            (tmp / "data.json").write_text("new")
            raise RuntimeError("crash midway")
    assert (folder / "data.json").read_text() == "data.json"  # the old folder is untouched
    with atomic_folder(folder, KIND, overwrite=True) as tmp:
        (tmp / "data.json").write_text("new")
    assert (folder / "data.json").read_text() == "new" and not (folder / "frames").exists()
    assert read_json(folder / MARKER_FILE)["kind"] == "thing"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no temporary left beside it


def test_a_replacement_that_fails_at_its_last_step_puts_the_old_folder_back(tmp_path, monkeypatch):
    folder = owned(tmp_path / "out")
    before = snapshot(folder)
    replace = os.replace

    def interrupted(source, target):
        if Path(target) == folder:
            raise KeyboardInterrupt  # Ctrl-C between the old folder's move aside and the new one's move in
        return replace(source, target)

    monkeypatch.setattr(os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        with atomic_folder(folder, KIND, overwrite=True) as tmp:
            (tmp / "data.json").write_text("new")
    monkeypatch.undo()
    assert snapshot(folder) == before and sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_folder_that_cannot_be_written_is_found_before_any_work(locked_folder):
    with pytest.raises(OutputError, match=f"cannot write to {locked_folder}"):
        require_writable(locked_folder / "out")
    with pytest.raises(OutputError, match="cannot write to"):
        check_output_folder(locked_folder / "out", KIND)


# ---------------------------------------------------------------------------------------------- resources


def test_space_and_memory_are_refused_with_the_figures(tmp_path, monkeypatch):
    usage = shutil.disk_usage(tmp_path)._replace(free=10**6)
    monkeypatch.setattr(resources.shutil, "disk_usage", lambda path: usage)
    with pytest.raises(ResourceError, match=r"the dataset needs about 2.0 GB free on the disk of .*; 1.0 MB are free"):
        resources.require_space(tmp_path / "out", 2 * 10**9, "the dataset")
    resources.require_space(tmp_path / "out", 10**5, "the dataset")
    with pytest.raises(ResourceError, match=r"a huge thing needs about 1000.0 TB of memory; this machine has .* avail"):
        resources.require_memory(10**15, "a huge thing", torch.device("cpu"))
    assert 0 < resources.available_ram() < 10**15


# A 40 MB block (above glibc's largest dynamic mmap threshold, 32 MiB, as a render pass's hidden layer): the
# name of the memory region it lies in (/proc/self/maps)
REGION_OF_A_BLOCK = """
import sys, torch
from avatarmav.core.resources import keep_freed_memory
assert keep_freed_memory() if sys.argv[1] == "keep" else True
block = torch.ones(10 << 20)
address = block.data_ptr()
for line in open("/proc/self/maps"):
    fields = line.split()
    low, high = (int(x, 16) for x in fields[0].split("-"))
    if low <= address < high:
        print(fields[5] if len(fields) > 5 else "its own mapping")
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's malloc settings")
def test_freed_memory_is_kept_for_reuse():
    """glibc maps a large block on its own and unmaps it when freed, so the next pass faults fresh pages in; kept,
    the block lies in the heap, which holds freed memory for the next allocation."""
    region = {mode: subprocess.run([sys.executable, "-c", REGION_OF_A_BLOCK, mode], capture_output=True, text=True,
                                   check=True).stdout.strip() for mode in ("plain", "keep")}
    assert region == {"plain": "its own mapping", "keep": "[heap]"}


def _unopenable(name):
    raise TypeError("ctypes.CDLL(None) on Windows")


@pytest.mark.parametrize("c_library", [lambda name: object(), _unopenable], ids=["no mallopt", "none to open"])
def test_freed_memory_without_glibc(monkeypatch, c_library):
    monkeypatch.setattr(resources.ctypes, "CDLL", c_library)
    assert resources.keep_freed_memory() is False


def test_format_bytes():
    assert [resources.format_bytes(n) for n in (512, 1536, 2.5e9, 3e13)] == ["512 B", "1.5 kB", "2.5 GB", "30.0 TB"]

