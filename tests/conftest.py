"""Fixtures shared by several test modules."""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest
from helpers import copy_run, make_run


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    """A folder with a tiny dataset (data/) and a run trained on it (run/); copy it before changing it."""
    root = tmp_path_factory.mktemp("pristine")
    make_run(root)
    return root


@pytest.fixture
def tiny_run(pristine, tmp_path) -> tuple[Path, Path]:
    """(dataset, run): a fresh copy of ``pristine``'s, free to change."""
    return copy_run(pristine, tmp_path)


def _unwritable(folder: Path) -> bool:
    try:
        fd, probe = tempfile.mkstemp(dir=folder)
    except OSError:
        return True
    os.close(fd)
    os.remove(probe)
    return False


@pytest.fixture
def locked_folder(tmp_path):
    """A folder nothing can be written into, root included: made immutable (``chattr +i``) where that works,
    else Linux's read-only ``/sys`` (as CI's root user in a container may not change file attributes)."""
    folder = tmp_path / "locked"
    folder.mkdir()
    if os.geteuid() != 0:
        folder.chmod(0o555)
        yield folder
        folder.chmod(0o755)
    elif shutil.which("chattr") and subprocess.run(["chattr", "+i", str(folder)]).returncode == 0:
        yield folder
        subprocess.run(["chattr", "-i", str(folder)], check=True)
    elif Path("/sys").is_dir() and _unwritable(Path("/sys")):
        yield Path("/sys")
    else:
        pytest.skip("no folder here is read-only for root (chattr +i fails and /sys is writable)")
