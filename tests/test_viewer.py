"""The WebGL viewer (use/web/) in a real browser: Debian's headless Chromium with its software WebGL2
(SwiftShader) draws an exported avatar, and its image is held to the Python renderer's for the same view and
expression. Skipped where Chromium is missing (.ci/run installs it)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from webpage import SIZE, export_random_field, page_image, python_image

from avatarmav.app.browser import chromium, page_report
from avatarmav.core.arkit import INDEX as ARKIT_INDEX
from avatarmav.core.geometry import FRONTAL_ROTATION, HeadPose, axis_angle_to_matrix
from avatarmav.core.metrics import mse, psnr
from avatarmav.use.export import MANIFEST_FILE, TENSORS_FILE, load_export, write_single_file
from avatarmav.use.reenact import DrivingSequence
from avatarmav.use.semantic import Calibration, ScoreMap

pytestmark = pytest.mark.skipif(chromium() is None, reason="needs Debian's chromium (.ci/run installs it)")
VIEWS = [(0.0, 0.0, [0.0, 0.0, 0.0, 0.0]), (25.0, -10.0, [1.5, -0.5, 0.0, 0.8]), (-40.0, 15.0, [-1.0, 2.0, 0.5, 0.0])]
# a driving sequence of three frames: the head turned and moved, the expression changing
DRIVE_EXPRESSIONS = torch.tensor([[0.0, 0.0, 0.0, 0.0], [1.0, -1.0, 0.5, 0.0], [-0.5, 1.5, 0.0, 1.0]])
TURNS = torch.tensor([[0.0, 0.3, 0.0], [0.1, 0.0, 0.0], [0.2, -0.3, 0.0]])  # axis-angle, from frontal
DRIVE_POSES = [HeadPose(torch.tensor(FRONTAL_ROTATION) @ axis_angle_to_matrix(TURNS[k]),
                        torch.tensor([0.1 * k, -0.05 * k, 4.0 + 0.2 * k]), 1.0) for k in range(3)]


@pytest.fixture(scope="module", params=["sum", "concat"])
def exported(tmp_path_factory, request) -> Path:
    """An export of a random field of each preset's motion model, with a driving sequence of three frames."""
    drive = DrivingSequence(driver=None, indices=[0, 1, 2], poses=DRIVE_POSES, expressions=DRIVE_EXPRESSIONS,
                            mode="own", head_motion=True, fps=25.0)
    expressions = torch.cat([torch.tensor([v[2] for v in VIEWS]), DRIVE_EXPRESSIONS])
    return export_random_field(tmp_path_factory.mktemp("viewer") / "web", request.param, expressions, drive=drive)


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
    assert {p.split("?")[0] for p in paths} <= {"/index.html", "/viewer.js", "/live.js", "/page.js", "/avatar.json",
                                                 "/avatar.bin", "/report"}


def test_the_page_draws_a_sum_motion_whose_features_go_unencoded(tmp_path):
    """The `cpu` preset's motion: f_d on the motion features without their positional encoding (motion_freqs 0)."""
    expressions = torch.tensor([v[2] for v in VIEWS])
    folder = export_random_field(tmp_path / "web", "sum", expressions, motion_freqs=0)
    for yaw, pitch, theta in VIEWS:
        drawn, expected = page_image(page_report(folder, query(yaw, pitch, theta))[0]), python_image(folder, yaw,
                                                                                                   pitch, theta)
        assert 0.05 < float(expected.std()) and psnr(mse(drawn, expected)) >= 35.0, (yaw, pitch)
    assert json.loads((folder / MANIFEST_FILE).read_text())["model"]["motion_freqs"] == 0  # what the page reads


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


def test_playback_draws_the_sequence_frame_as_the_python_renderer_does(exported):
    """The scrub slider moved to frame 2: that frame's pose and expression, not another frame's."""
    report, _ = page_report(exported, f"width={SIZE}&frame=2")
    drawn = page_image(report)
    frames = [python_image(exported, 0.0, 0.0, DRIVE_EXPRESSIONS[k], DRIVE_POSES[k]) for k in range(3)]
    assert psnr(mse(drawn, frames[2])) >= 35.0
    assert max(psnr(mse(drawn, frames[k])) for k in (0, 1)) < 30.0


def test_moving_the_sliders_changes_the_image_as_the_python_renderer_does(exported):
    report, _ = page_report(exported, f"width={SIZE}&slide=0:-1&slide=1:1.5")
    assert report["sliders"] == [f"expression {i}" for i in range(4)]  # no blendshapes in this export
    drawn = page_image(report)
    assert psnr(mse(drawn, python_image(exported, 0.0, 0.0, [-1.0, 1.5, 0.0, 0.0]))) >= 35.0
    assert psnr(mse(drawn, python_image(exported, 0.0, 0.0, [0.0, 0.0, 0.0, 0.0]))) < 30.0


def test_named_sliders_move_the_blendshapes_through_the_avatars_map(tmp_path):
    """An export with the avatar's map from ARKit scores: the sliders are blendshapes, the ones that moved most in
    its video first, and the image is the Python renderer's at the map's coefficients."""
    rng = np.random.default_rng(0)
    own = rng.uniform(0, 0.3, (60, 52))
    own[:, ARKIT_INDEX["jawOpen"]] = rng.uniform(0, 0.9, 60)  # the jaw moves most, then the left blink
    own[:, ARKIT_INDEX["eyeBlinkLeft"]] = rng.uniform(0, 0.6, 60)
    theta = torch.from_numpy(own[:, :4] * 3 - 0.5 + own[:, [ARKIT_INDEX["jawOpen"]]] * 2).float()
    score_map, calibration = ScoreMap.fit(own, theta.numpy()), Calibration.of(own)
    folder = export_random_field(tmp_path / "web", "sum", theta[:12], score_map=score_map, calibration=calibration)
    assert load_export(folder).score_map.weights.shape == (104, 4)
    report, _ = page_report(folder, f"width={SIZE}&slide=0:0.95")
    assert report["sliders"][:2] == ["jawOpen", "eyeBlinkLeft"] and len(report["sliders"]) == 8
    scores = calibration.neutral.copy()
    scores[ARKIT_INDEX["jawOpen"]] = 0.95
    expected = score_map(scores[None])[0]
    assert not report["errors"], report["errors"]
    np.testing.assert_allclose(report["theta"], expected, atol=1e-4)
    drawn = page_image(report)
    assert psnr(mse(drawn, python_image(folder, 0.0, 0.0, expected))) >= 35.0
    assert psnr(mse(drawn, python_image(folder, 0.0, 0.0, score_map(calibration.neutral[None])[0]))) < 30.0
