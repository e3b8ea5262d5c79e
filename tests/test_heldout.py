"""How far held-out frames lie from the training frames (use/heldout.py): the distances on known cases, and which
frames count as within."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from avatarmav.core.dataset import TrackedDataset
from avatarmav.core.geometry import FRONTAL_ROTATION, Intrinsics
from avatarmav.use.evalfiles import within_text
from avatarmav.use.heldout import WITHIN_DEGREES, expression_distance, pose_gap, within_distance, within_training


def turned(degrees: float) -> np.ndarray:
    """The frontal rotation turned by ``degrees`` of yaw about the head's own vertical axis."""
    return np.asarray(FRONTAL_ROTATION) @ Rotation.from_euler("Y", degrees, degrees=True).as_matrix()


def test_the_expression_distance_is_in_units_of_the_training_spread():
    rng = np.random.default_rng(0)
    training = rng.normal(size=(4000, 3)) * [1.0, 0.5, 2.0] + [5.0, 0.0, -1.0]
    queries = np.array([[5.0, 0.0, -1.0], [7.0, 0.0, -1.0], [5.0, 1.0, -1.0], [5.0, 0.0, 3.0]])
    # two standard deviations along each axis is a distance of two, whatever the axis's own spread (the floor of
    # a hundredth of the mean variance shortens the narrow axis's a little)
    assert expression_distance(queries, training) == pytest.approx([0.0, 2.0, 2.0, 2.0], abs=0.1)
    assert within_distance(training) == pytest.approx(np.sqrt(7.81), rel=0.05)  # the chi-square 95 % of 3 dof


def test_the_pose_gap_is_the_angle_to_the_nearest_training_pose():
    training = np.stack([turned(-10.0), turned(0.0), turned(20.0)])
    gaps = pose_gap(np.stack([turned(0.0), turned(4.0), turned(17.0), turned(45.0)]), training)
    assert gaps == pytest.approx([0.0, 4.0, 3.0, 25.0], abs=1e-6)


def dataset(expressions: np.ndarray, yaws: list[float], eval_fraction: float) -> TrackedDataset:
    frames = len(expressions)
    return TrackedDataset(
        Intrinsics(8.0, 8.0, 4.0, 4.0, 8, 8), torch.full((frames, 8, 8, 4), 255, dtype=torch.uint8),
        torch.tensor(np.stack([turned(y) for y in yaws]), dtype=torch.float32),
        torch.tensor([0.0, 0.0, 4.0]).expand(frames, 3), torch.ones(frames),
        torch.tensor(expressions, dtype=torch.float32), torch.full((3,), -1.0), torch.ones(3),
        eval_fraction=eval_fraction)


def test_held_out_frames_within_the_training_expressions_and_poses_are_told_apart():
    rng = np.random.default_rng(1)
    training = rng.normal(size=(96, 4))
    train_yaws = list(np.linspace(-20.0, 20.0, 96))
    # held out: a training frame's expression and pose again, a new expression (6 spreads out), a new pose (a
    # turn of 30 degrees, 10 beyond the training's), and a frame near a training one on both
    held = np.stack([training[10], training[20] + [6.0, 0, 0, 0], training[30], training[40] + 0.05])
    held_yaws = [train_yaws[10], train_yaws[20], 30.0, train_yaws[40] + 0.5 * WITHIN_DEGREES]
    data = dataset(np.concatenate([training, held]), train_yaws + held_yaws, eval_fraction=0.04)
    assert data.eval_indices == [96, 97, 98, 99]
    within = within_training(data, data.eval_indices, [30.0, 20.0, 22.0, 28.0])
    assert within == {"frames": 2, "psnr": pytest.approx(29.0), "rest_psnr": pytest.approx(21.0)}
    # none within, or all: the missing mean is None, not a number
    assert within_training(data, [97, 98], [20.0, 22.0]) == {"frames": 0, "psnr": None,
                                                            "rest_psnr": pytest.approx(21.0)}
    assert within_training(data, [96], [30.0]) == {"frames": 1, "psnr": 30.0, "rest_psnr": None}


def test_the_words_name_both_parts_and_leave_out_an_empty_one():
    assert within_text({"frames": 11, "psnr": 31.084, "rest_psnr": 28.688}, 38) == (
        "11 of 38 held-out frames show expressions and head poses like the training frames': 31.08 dB on them, "
        "28.69 dB on the other 27")
    assert within_text({"frames": 0, "psnr": None, "rest_psnr": 26.55}, 60).endswith("frames': 26.55 dB on the other 60")
    assert within_text({"frames": 3, "psnr": 30.0, "rest_psnr": None}, 3).endswith("frames': 30.00 dB on them")
