"""The avatar exported for a web page (use/export.py): read back, it renders what the run renders; what users
share is checked; the ablations are refused."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import assert_refused, cli

from avatarmav.app.cli import main
from avatarmav.avatar.config import ModelConfig
from avatarmav.avatar.model import AvatarField
from avatarmav.avatar.model.occupancy import OccupancyGrid
from avatarmav.avatar.render import render_image
from avatarmav.avatar.runfolder import load_run
from avatarmav.core.metrics import mse, psnr
from avatarmav.use.config import ExportConfig
from avatarmav.use.export import (
    MANIFEST_FILE,
    TENSORS_FILE,
    ExportError,
    _exported_tensors,
    _pack,
    export_avatar,
    load_export,
)

CPU = torch.device("cpu")


def renders(field, grid, dataset, frames=(0, 5, 11)) -> list[torch.Tensor]:
    intr = dataset.intrinsics_at(16)
    return [render_image(field, intr, dataset.pose(f), dataset.expressions[f], 8, grid=grid)["rgb"] for f in frames]


@pytest.mark.parametrize("bits, at_least_db", [(16, 70.0), (8, 35.0)])
def test_an_export_read_back_renders_what_the_run_renders(tiny_run, tmp_path, bits, at_least_db):
    _, run = tiny_run
    report = export_avatar(run, tmp_path / "web", ExportConfig(grid_bits=bits, device="cpu"), progress=False)
    assert report["bytes"] == sum(p.stat().st_size for p in (tmp_path / "web").iterdir() if p.name != ".avatarmav")
    trained, dataset = load_run(run, CPU, progress=False)
    exported = load_export(tmp_path / "web")
    manifest = exported.manifest
    assert manifest.model == trained.config.model and manifest.samples_per_ray == trained.config.train.samples_per_ray
    assert manifest.camera.width == 16 and manifest.tensors["appearance"].dtype == f"uint{bits}"
    for original, read_back in zip(renders(trained.field, trained.grid, dataset),
                                   renders(exported.field, exported.grid, dataset)):
        assert psnr(mse(read_back, original)) >= at_least_db
    assert not torch.equal(exported.field.appearance, trained.field.appearance)  # quantised, not copied


def test_the_occupancy_grid_travels_as_bits():
    field_grid = OccupancyGrid(8, torch.zeros(3), torch.ones(3))
    field_grid.occupied.copy_(torch.rand(8, 8, 8, generator=torch.Generator().manual_seed(0)) > 0.7)
    field = AvatarField(ModelConfig(motion="sum", expression_dim=2, appearance_resolution=8, motion_resolution=4,
                                    occupancy_resolution=8), torch.zeros(3), torch.ones(3))
    entries, blob = _pack(_exported_tensors(field, field_grid), 8)
    entry = entries["occupancy.occupied"]
    assert entry.dtype == "bits" and entry.length == 64 and len(blob) % 4 == 0
    bits = np.unpackbits(np.frombuffer(blob[entry.offset : entry.offset + entry.length], np.uint8)).astype(bool)
    assert np.array_equal(bits, field_grid.occupied.numpy().reshape(-1))


def test_a_damaged_or_crafted_export_is_refused_with_one_line(tiny_run, tmp_path):
    _, run = tiny_run
    export_avatar(run, tmp_path / "web", ExportConfig(device="cpu"), progress=False)
    manifest_path = tmp_path / "web" / MANIFEST_FILE
    original = json.loads(manifest_path.read_text())

    def refused(change, message):
        data = json.loads(json.dumps(original))
        change(data)
        manifest_path.write_text(json.dumps(data))
        with pytest.raises(ExportError, match=message):
            load_export(tmp_path / "web")

    refused(lambda d: d["tensors"]["appearance"].update(offset=10**8), "does not fit the file")
    refused(lambda d: d["tensors"]["appearance"].update(shape=[1, 2, 3]), "has shape")
    refused(lambda d: d["tensors"].pop("f_a.layers.0.weight"), "missing")
    refused(lambda d: d["tensors"]["appearance"].update(low=None), "needs")
    refused(lambda d: d.update(version=1), "an export of format version 1; this avatarmav reads version 3")
    refused(lambda d: d["model"].update(motion="mlp"), "not one an export holds")
    # the types, places and sizes the tensors are stored as
    refused(lambda d: d["tensors"]["f_a.layers.0.weight"].update(dtype="uint8"), "is stored as uint8; an export")
    refused(lambda d: d["tensors"]["occupancy.occupied"].update(dtype="float32"), "stored as float32")
    refused(lambda d: d["tensors"]["appearance"].update(offset=d["tensors"]["appearance"]["offset"] + 1), "aligned")
    refused(lambda d: d["tensors"]["f_a.layers.0.bias"].update(offset=d["tensors"]["appearance"]["offset"]),
            "overlap")
    # a model far beyond the file: refused from its shapes, before anything of its size is allocated
    refused(lambda d: d["model"].update(expression_dim=1024, appearance_resolution=512, motion_resolution=512),
            "has shape")
    # cameras, poses and boxes no head crop has
    refused(lambda d: d["camera"].update(width=10**6), "camera.width")
    refused(lambda d: d["camera"].update(fx=-1.0), "camera.fx")
    refused(lambda d: d["camera"].update(cx=1e5), "principal point")
    refused(lambda d: d["mean_pose"].update(rotation=[[2, 0, 0], [0, 1, 0], [0, 0, 1]]), "not a rotation matrix")
    refused(lambda d: d["mean_pose"]["translation"].__setitem__(2, -4.0), "in front of the camera")
    refused(lambda d: d.update(bbox_min=d["bbox_max"]), "is not a head's")
    manifest_path.write_text(json.dumps(original))
    (tmp_path / "web" / TENSORS_FILE).write_bytes(b"\0" * 10)
    with pytest.raises(ExportError, match="is not the file avatar.json describes"):
        load_export(tmp_path / "web")


def test_an_export_replaced_midway_keeps_the_old_one_and_a_mixed_export_is_refused(tiny_run, tmp_path, monkeypatch):
    """--overwrite stopped after the new avatar.bin: the old export is whole; the new tensors beside the old
    manifest (as a copy file by file leaves them) are refused, not read as a silently wrong avatar."""
    _, run = tiny_run
    web, other = tmp_path / "out" / "web", tmp_path / "out" / "other"
    export_avatar(run, web, ExportConfig(device="cpu", grid_bits=16), progress=False)
    export_avatar(run, other, ExportConfig(device="cpu", grid_bits=8), progress=False)
    before = {p.name: p.read_bytes() for p in web.iterdir()}
    written, write_bytes = [], Path.write_bytes

    def stopped(self: Path, data: bytes) -> int:
        written.append(self.name)
        if self.name == MANIFEST_FILE:
            raise KeyboardInterrupt  # Ctrl-C between avatar.bin and avatar.json
        return write_bytes(self, data)

    monkeypatch.setattr(Path, "write_bytes", stopped)
    with pytest.raises(KeyboardInterrupt):
        export_avatar(run, web, ExportConfig(device="cpu", grid_bits=8), overwrite=True, progress=False)
    monkeypatch.undo()
    assert TENSORS_FILE in written and {p.name: p.read_bytes() for p in web.iterdir()} == before
    assert sorted(p.name for p in web.parent.iterdir()) == ["other", "web"]  # no temporary left
    assert load_export(web).manifest.tensors["appearance"].dtype == "uint16"
    (web / TENSORS_FILE).write_bytes((other / TENSORS_FILE).read_bytes())
    with pytest.raises(ExportError, match="is not the file avatar.json describes"):
        load_export(web)


def test_the_command_exports_and_refuses_an_ablation_and_a_foreign_folder(tiny_run, tmp_path, capsys):
    _, run = tiny_run
    assert main(["export", str(run), str(tmp_path / "web"), "--device", "cpu"]) == 0
    assert "wrote" in capsys.readouterr().out and (tmp_path / "web" / MANIFEST_FILE).exists()
    assert_refused(cli(capsys, "export", run, tmp_path / "web", "--device", "cpu"), "already exists")
    assert cli(capsys, "export", run, tmp_path / "web", "--device", "cpu", "--overwrite")[0] == 0
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    assert_refused(cli(capsys, "export", run, other, "--device", "cpu", "--overwrite"), "not made by avatarmav")
    assert (other / "notes.txt").exists()
    with pytest.raises(SystemExit):  # argparse's own one-line refusal
        main(["export", str(run), str(tmp_path / "web3"), "--grid-bits", "4"])
    assert "invalid choice: 4 (choose from 8, 16)" in capsys.readouterr().err
    config = json.loads((run / "config.json").read_text())
    config["model"]["motion"] = "mlp"
    (run / "config.json").write_text(json.dumps(config))
    assert_refused(cli(capsys, "export", run, tmp_path / "web2", "--device", "cpu"), "--motion mlp, an ablation")
    assert not (tmp_path / "web2").exists()


def test_single_file_export_holds_the_page_and_the_data(tiny_run, tmp_path, capsys):
    _, run = tiny_run
    out = tmp_path / "avatar.html"
    assert main(["export", str(run), str(out), "--single-file", "--device", "cpu"]) == 0
    page = out.read_text()
    assert 'id="avatar-data"' in page and "class AvatarViewer" in page and 'src="viewer.js"' not in page
    assert_refused(cli(capsys, "export", run, out, "--single-file", "--device", "cpu"), "already exists")
    assert_refused(cli(capsys, "export", run, tmp_path / "avatar.htm", "--single-file"), ".html")


@pytest.mark.parametrize("stop", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_view_serves_the_export_on_this_machine_only_and_leaves_nothing(tiny_run, tmp_path, stop):
    """Ctrl-C, a process manager's stop, a closed terminal: the server stops, and nothing of the export is left
    (it is served from memory)."""
    _, run = tiny_run
    log, temporary = tmp_path / "stderr.txt", tmp_path / "tmp"
    temporary.mkdir()
    with log.open("w") as stderr:
        server = subprocess.Popen([sys.executable, "-m", "avatarmav", "view", str(run), "--no-browser", "--device",
                                   "cpu"], stdout=subprocess.PIPE, stderr=stderr, text=True,
                                  env={**os.environ, "TMPDIR": str(temporary)})
    try:
        url = re.search(r"http://127\.0\.0\.1:\d+/index\.html", server.stdout.readline())[0]
        manifest = json.loads(urllib.request.urlopen(url.replace("index.html", MANIFEST_FILE), timeout=30).read())
        assert manifest["format"] == "avatarmav-export"
        assert b'<script src="page.js">' in urllib.request.urlopen(url, timeout=30).read()
        assert b"new AvatarViewer" in urllib.request.urlopen(url.replace("index.html", "page.js"), timeout=30).read()
    finally:
        server.send_signal(stop)
        try:
            assert server.wait(timeout=60) == 0
        except subprocess.TimeoutExpired:
            server.kill()
            pytest.fail(f"view did not stop; its stderr ends: {log.read_text()[-2000:]}")
    assert list(temporary.iterdir()) == [] and sorted(p.name for p in run.iterdir()) == sorted(
        p.name for p in tiny_run[1].iterdir())


def test_export_with_a_driving_sequence_carries_its_poses_and_expressions(tiny_run, tmp_path):
    """--drive with the run's own dataset: its held-out frames, their own poses and expressions, read back."""
    data, run = tiny_run
    export_avatar(run, tmp_path / "web", ExportConfig(device="cpu", drive=data), progress=False)
    exported = load_export(tmp_path / "web")
    dataset = load_run(run, CPU, progress=False)[1]
    assert exported.manifest.drive.frames == len(dataset.eval_indices) and exported.manifest.drive.expressions == "own"
    assert torch.equal(exported.drive_expressions, dataset.expressions[dataset.eval_indices])
    for pose, i in zip(exported.drive_poses, dataset.eval_indices):
        assert torch.allclose(pose.rotation, dataset.rotations[i]) and torch.allclose(pose.translation,
                                                                                      dataset.translations[i])
    assert exported.target is None and exported.manifest.face is None  # a synthetic dataset has no face model
    manifest = json.loads((tmp_path / "web" / MANIFEST_FILE).read_text())
    manifest["drive"]["frames"] += 1  # the tensors no longer fit what the manifest announces
    (tmp_path / "web" / MANIFEST_FILE).write_text(json.dumps(manifest))
    with pytest.raises(ExportError, match="has shape"):
        load_export(tmp_path / "web")


def test_webcam_driving_without_the_face_mesh_says_how_to_get_it(tiny_run, tmp_path, capsys, monkeypatch):
    _, run = tiny_run
    monkeypatch.setenv("AVATARMAV_FACE_MESH", str(tmp_path / "nothing"))
    assert_refused(cli(capsys, "view", run, "--webcam", "--no-browser"), "avatarmav get-models")
    bad = tmp_path / "package.tgz"
    bad.write_bytes(b"not a tarball")
    assert_refused(cli(capsys, "get-models", "--from", bad), "SHA-256 matches none of theirs")
    assert not (tmp_path / "nothing").exists()
