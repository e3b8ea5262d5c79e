"""Fixtures shared by several test modules."""

from __future__ import annotations

import os
import shutil
import subprocess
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


@pytest.fixture
def locked_folder(tmp_path):
    """A folder nothing can be written into, root included (immutable), or skip where that cannot be made."""
    folder = tmp_path / "locked"
    folder.mkdir()
    if os.geteuid() == 0:
        if shutil.which("chattr") is None or subprocess.run(["chattr", "+i", str(folder)]).returncode:
            pytest.skip("chattr +i is not available here")
        yield folder
        subprocess.run(["chattr", "-i", str(folder)], check=True)
    else:
        folder.chmod(0o555)
        yield folder
        folder.chmod(0o755)
