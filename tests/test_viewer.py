"""The WebGL viewer (use/web/) in a real browser: Debian's headless Chromium with its software WebGL2
(SwiftShader) draws an exported avatar, and its image is held to the Python renderer's for the same view and
expression. Skipped where Chromium is missing (.ci/run installs it)."""

from __future__ import annotations

import base64
import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from avatarmav.app.browser import chromium, page_report
from avatarmav.avatar.model import AvatarField, ModelConfig, OccupancyConfig, OccupancyGrid
from avatarmav.avatar.model.field import MLP
from avatarmav.avatar.render import render_image
from avatarmav.core.geometry import FRONTAL_ROTATION, HeadPose, Intrinsics
from avatarmav.core.metrics import mse, psnr
from avatarmav.use.export import MANIFEST_FILE, TENSORS_FILE, build_export, load_export, write_export, write_single_file
from avatarmav.use.reenact import view_pose

pytestmark = pytest.mark.skipif(chromium() is None, reason="needs Debian's chromium (.ci/run installs it)")
SIZE = 24
MODEL = ModelConfig(motion="sum", expression_dim=4, appearance_resolution=8, motion_resolution=4,
                    occupancy_resolution=8, mlp_width=16, mlp_precision="float32")
VIEWS = [(0.0, 0.0, [0.0, 0.0, 0.0, 0.0]), (25.0, -10.0, [1.5, -0.5, 0.0, 0.8]), (-40.0, 15.0, [-1.0, 2.0, 0.5, 0.0])]


@pytest.fixture(scope="module", params=["sum", "concat"])
def exported(tmp_path_factory, request) -> Path:
    """An export of a field of each preset's motion model with random grids and weights (structure everywhere:
    a wrong axis shows), its occupancy grid refreshed, seen frontally from 4 units."""
    torch.manual_seed(0)
    box_min, box_max = torch.tensor([-1.0, -1.1, -0.9]), torch.tensor([1.0, 1.2, 1.0])
    field = AvatarField(replace(MODEL, motion=request.param), box_min, box_max)
    with torch.no_grad():
        for name, p in field.named_parameters():
            p.normal_(0.0, 1.0 if name in ("appearance", "motion.basis", "motion.mean") else 0.4)
    grid = OccupancyGrid(MODEL.occupancy_resolution, field.bbox_min, field.bbox_max)
    grid.refresh(field.appearance_density, field.motion_offsets, torch.tensor([v[2] for v in VIEWS]),
                 OccupancyConfig(), torch.Generator().manual_seed(1))
    intr = Intrinsics(50.0, 50.0, SIZE / 2, SIZE / 2, SIZE, SIZE)
    pose = HeadPose(torch.tensor(FRONTAL_ROTATION), torch.tensor([0.0, 0.0, 4.0]), 1.0)
    out = tmp_path_factory.mktemp("viewer") / "web"
    write_export(out, *build_export(field, grid, intr, pose, samples_per_ray=32, fps=25.0, grid_bits=16))
    return out


def page_image(report: dict) -> torch.Tensor:
    assert not report["errors"], report["errors"]
    rgba = np.frombuffer(base64.b64decode(report["rgba"]), np.uint8).reshape(report["height"], report["width"], 4)
    return torch.from_numpy(rgba[..., :3].astype(np.float32) / 255.0)


def python_image(folder: Path, yaw: float, pitch: float, theta: list[float]) -> torch.Tensor:
    avatar = load_export(folder)
    for module in avatar.field.modules():  # the page computes in float32
        if isinstance(module, MLP):
            module.precision = "float32"
    m = avatar.manifest
    mean = HeadPose(torch.tensor(m.mean_pose.rotation), torch.tensor(m.mean_pose.translation), m.mean_pose.scale)
    cam = m.camera
    intr = Intrinsics(cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height)
    return render_image(avatar.field, intr, view_pose(mean, yaw, pitch), torch.tensor(theta), m.samples_per_ray,
                        grid=avatar.grid)["rgb"]


def query(yaw: float, pitch: float, theta: list[float]) -> str:
    return f"yaw={yaw}&pitch={pitch}&width={SIZE}&theta={','.join(map(str, theta))}"


def test_the_page_draws_what_the_python_renderer_draws(exported, tmp_path):
    for yaw, pitch, theta in VIEWS:
        report, paths = page_report(exported, query(yaw, pitch, theta))
        drawn, expected = page_image(report), python_image(exported, yaw, pitch, theta)
        assert drawn.shape == expected.shape == (SIZE, SIZE, 3)
        assert 0.05 < float(expected.std()), "a flat image would prove nothing"
        assert psnr(mse(drawn, expected)) >= 35.0, (yaw, pitch)
    # nothing but the page's own files, from 127.0.0.1
    assert all(r.startswith("http://127.0.0.1:") for r in report["resources"]), report["resources"]
    assert {p.split("?")[0] for p in paths} <= {"/index.html", "/viewer.js", "/avatar.json", "/avatar.bin", "/report"}


def test_a_wrong_export_fails_the_comparison(exported, tmp_path):
    """The appearance grid's x and y axes swapped in avatar.bin: the page's image no longer matches."""
    wrong = tmp_path / "wrong"
    shutil.copytree(exported, wrong)
    entry = json.loads((wrong / MANIFEST_FILE).read_text())["tensors"]["appearance"]
    blob = bytearray((wrong / TENSORS_FILE).read_bytes())
    values = np.frombuffer(bytes(blob[entry["offset"] : entry["offset"] + entry["length"]]), "<u2")
    swapped = values.reshape(entry["shape"]).swapaxes(2, 3).copy()
    blob[entry["offset"] : entry["offset"] + entry["length"]] = swapped.tobytes()
    (wrong / TENSORS_FILE).write_bytes(bytes(blob))
    yaw, pitch, theta = VIEWS[1]
    report, _ = page_report(wrong, query(yaw, pitch, theta))
    assert psnr(mse(page_image(report), python_image(exported, yaw, pitch, theta))) < 30.0


def test_the_single_file_page_draws_the_same_without_fetching_anything(exported, tmp_path):
    single = tmp_path / "single"
    single.mkdir()
    avatar = load_export(exported)
    write_single_file(single / "index.html", avatar.manifest, (exported / TENSORS_FILE).read_bytes())
    yaw, pitch, theta = VIEWS[2]
    report, paths = page_report(single, query(yaw, pitch, theta))
    assert psnr(mse(page_image(report), python_image(exported, yaw, pitch, theta))) >= 35.0
    assert {p.split("?")[0] for p in paths} == {"/index.html", "/report"}
