"""The tracker on synthetic landmarks with known poses and expressions (no video needed)."""

import math

import numpy as np
import pytest

from avatarmav.capture.config import TrackingConfig
from avatarmav.capture.tracking import (
    STABLE_LANDMARKS,
    FaceModel,
    crop_intrinsics,
    expression_signals,
    pca_basis,
    targeted_basis,
    track,
    umeyama,
)
from avatarmav.core.facemesh import (
    CHIN,
    EYES,
    FOREHEAD,
    LEFT_SIDE,
    LOWER_INNER_LIP,
    N_LANDMARKS,
    RIGHT_SIDE,
    UPPER_INNER_LIP,
)
from avatarmav.core.geometry import FRONTAL_ROTATION

SIZE = 256


def rotation(yaw, pitch):
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    r_yaw = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    r_pitch = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    return np.array(FRONTAL_ROTATION) @ r_yaw @ r_pitch


def synthetic_face(rng):
    """A canonical 'face': points on the front of an ellipsoid, key landmarks where a face has them."""
    theta = rng.uniform(-1.2, 1.2, N_LANDMARKS)
    phi = rng.uniform(-1.0, 1.0, N_LANDMARKS)
    neutral = np.stack([0.75 * np.sin(theta) * np.cos(phi), 0.95 * np.sin(phi), 0.8 * np.cos(theta) * np.cos(phi)], 1)
    neutral[RIGHT_SIDE], neutral[LEFT_SIDE] = [-0.75, 0.0, 0.0], [0.75, 0.0, 0.0]
    neutral[CHIN], neutral[FOREHEAD] = [0.0, -0.9, 0.45], [0.0, 0.85, 0.4]
    moving = np.setdiff1d(np.arange(N_LANDMARKS), STABLE_LANDMARKS + (CHIN, FOREHEAD))
    basis = np.zeros((3, N_LANDMARKS, 3))
    for k in range(3):  # three expression modes acting on the non-stable landmarks
        basis[k, moving] = rng.normal(0, 0.04 / (k + 1), (len(moving), 3))
    return neutral, basis


def make_landmarks(rng, frames=60, noise_px=0.0):
    neutral, basis = synthetic_face(rng)
    t = np.arange(frames)
    coeffs = np.stack([np.sin(0.3 * t), np.cos(0.17 * t + 1), np.sin(0.11 * t + 2)], 1) * 1.5
    yaw, pitch = 0.3 * np.sin(0.05 * t), 0.15 * np.sin(0.08 * t + 1)
    intr = crop_intrinsics(SIZE, TrackingConfig().fov_degrees)
    landmarks, rotations = [], []
    for i in range(frames):
        rot = rotation(yaw[i], pitch[i])
        cam = (neutral + np.einsum("e,evc->vc", coeffs[i], basis)) @ rot.T + np.array([0.05, -0.03, 9.0])
        u = intr.fx * cam[:, 0] / cam[:, 2] + intr.cx
        v = intr.fy * cam[:, 1] / cam[:, 2] + intr.cy
        depth_px = (cam[:, 2] - cam[:, 2].mean()) * intr.fx / cam[:, 2].mean()  # mediapipe-like relative z
        landmarks.append(np.stack([u, v, depth_px], 1))
        rotations.append(rot)
    landmarks = np.stack(landmarks)
    landmarks[..., :2] += rng.normal(0, noise_px, landmarks[..., :2].shape)
    return landmarks, coeffs, np.stack(rotations)


def angle_between(a, b):
    return math.degrees(math.acos(np.clip((np.trace(a @ b.T) - 1) / 2, -1, 1)))


@pytest.fixture(scope="module")
def noisy_fit():
    rng = np.random.default_rng(0)
    landmarks, coeffs, rotations = make_landmarks(rng, noise_px=0.3)
    return landmarks, coeffs, rotations, track(landmarks, SIZE, TrackingConfig(iterations=200))


def test_reprojection_error_is_at_the_noise_level(noisy_fit):
    landmarks, _, _, result = noisy_fit
    # 0.3 px of noise per coordinate is about 0.38 px of distance on average
    assert np.median(result.reprojection_px) < 0.6
    assert result.projected.shape == (60, N_LANDMARKS, 2)


def test_relative_head_rotations_are_recovered(noisy_fit):
    _, _, truth, result = noisy_fit
    for i in (10, 30, 45):
        relative_fit = result.rotations[i] @ result.rotations[0].T
        relative_true = truth[i] @ truth[0].T
        assert angle_between(relative_fit, relative_true) < 1.5


def test_frontal_head_gets_a_frontal_pose():
    rng = np.random.default_rng(1)
    landmarks, _, truth = make_landmarks(rng, frames=30)
    result = track(landmarks, SIZE, TrackingConfig(iterations=100))
    # Frame 0 has yaw 0 and pitch 0.13 rad: the fitted canonical frame follows the face's own axes.
    assert angle_between(result.rotations[0], truth[0]) < 3.0
    assert result.translations[0, 2] == pytest.approx(9.0, rel=0.1)  # depth in head units


def test_expression_coefficients_span_the_true_motion(noisy_fit):
    _, coeffs, _, result = noisy_fit
    fitted = result.expressions
    assert fitted.shape == (60, 32)
    signals = len(expression_signals(result.face_model.neutral[None])[0])
    assert np.allclose(fitted[:, :signals].std(0), 1.0, atol=1e-3)  # eyes, mouth and gaze at full scale
    spread = fitted[:, signals:signals + 6].std(0, ddof=1)
    assert spread[0] == pytest.approx(1.0, abs=1e-3) and np.all(np.diff(spread) <= 1e-9)  # scaled by importance
    # Each true coefficient is (almost) a linear function of the leading fitted ones; the weakest mode moves
    # landmarks by about 1 px against 0.3 px of noise, so it is recovered less exactly.
    design = np.concatenate([fitted[:, :signals + 6], np.ones((60, 1))], 1)
    for k, min_r2 in enumerate((0.95, 0.95, 0.9)):
        solution, *_ = np.linalg.lstsq(design, coeffs[:, k], rcond=None)
        r2 = 1 - np.var(coeffs[:, k] - design @ solution) / np.var(coeffs[:, k])
        assert r2 > min_r2, (k, r2)
    norms = np.linalg.norm(result.face_model.basis[signals:].reshape(32 - signals, -1), axis=1)
    assert np.allclose(norms[:6], norms[0])  # the importance is in the coefficients


def test_targeted_coefficients_are_the_eyes_mouth_and_gaze_and_rebuild_the_motion():
    """On a face whose motion is a blink, a mouth opening and a glance (plus a small mode of other motion), the
    first coefficients are those signals at unit variance, and the model rebuilds every frame's shape."""
    rng = np.random.default_rng(2)
    neutral = rng.normal(size=(N_LANDMARKS, 3))
    for eye, (upper, lower) in enumerate(EYES):  # eyes 0.4 wide, lids 0.12 apart, irises in the middle
        x0 = -0.6 + 0.8 * eye
        neutral[list(upper), :2] = np.stack([np.linspace(x0, x0 + 0.4, 9), np.full(9, 0.36)], 1)
        neutral[list(lower), :2] = np.stack([np.linspace(x0, x0 + 0.4, 9), np.full(9, 0.24)], 1)
        neutral[468 + 5 * eye, :2] = (x0 + 0.2, 0.3)
    neutral[list(UPPER_INNER_LIP), 1], neutral[list(LOWER_INNER_LIP), 1] = -0.5, -0.52
    neutral[61, :2], neutral[291, :2] = (-0.3, -0.51), (0.3, -0.51)
    frames = 50
    blink, jaw, glance, other = (rng.uniform(0, 1, frames) for _ in range(4))
    deformations = np.zeros((frames, N_LANDMARKS, 3))
    for upper, _ in EYES:
        deformations[:, list(upper[1:-1]), 1] -= 0.1 * blink[:, None]
    deformations[:, list(LOWER_INNER_LIP[1:-1]), 1] -= 0.2 * jaw[:, None]
    deformations[:, [468, 473], 0] += 0.05 * glance[:, None]
    mode = rng.normal(size=(N_LANDMARKS, 3)) * 0.01
    deformations += other[:, None, None] * mode
    coeffs, basis = targeted_basis(deformations, neutral, 12)
    signals = expression_signals(neutral + deformations)
    for k in range(signals.shape[1]):
        if signals[:, k].std() > 1e-6:
            assert np.corrcoef(coeffs[:, k], signals[:, k])[0, 1] == pytest.approx(1.0)
            assert coeffs[:, k].std() == pytest.approx(1.0)
    assert np.corrcoef(coeffs[:, 0], -blink)[0, 1] > 0.99 and np.corrcoef(coeffs[:, 2], jaw)[0, 1] > 0.97
    assert np.corrcoef(coeffs[:, 3], glance)[0, 1] > 0.99
    rebuilt = np.einsum("nk,kvc->nvc", coeffs, basis)
    assert np.abs(rebuilt - (deformations - deformations.mean(0))).max() < 1e-6
    assert np.allclose(coeffs, pca_basis(deformations, 12, relative=True)[0]) is False  # not the plain PCA


def test_face_model_round_trip(tmp_path, noisy_fit):
    model = noisy_fit[3].face_model
    model.save(tmp_path / "face_model.npz")
    loaded = FaceModel.load(tmp_path / "face_model.npz")
    theta = np.random.default_rng(2).normal(size=(4, 32))
    assert np.allclose(loaded.shape(theta), model.shape(theta), atol=1e-4)


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(20, 3))
    rot = rotation(0.4, -0.2)
    dst = 2.5 * src @ rot.T + np.array([1.0, -2.0, 0.5])
    s, r, t = umeyama(src, dst)
    assert s == pytest.approx(2.5) and np.allclose(r, rot) and np.allclose(t, [1.0, -2.0, 0.5])


@pytest.mark.parametrize("relative", [False, True])
def test_pca_basis_rebuilds_the_deformations_and_pads_missing_components_with_zeros(relative):
    rng = np.random.default_rng(4)
    modes = rng.normal(size=(2, N_LANDMARKS, 3)) * np.array([1.0, 0.2])[:, None, None]
    deformations = np.einsum("nk,kvc->nvc", rng.normal(size=(40, 2)), modes)
    coeffs, basis = pca_basis(deformations, 5, relative=relative)
    assert coeffs.shape == (40, 5) and basis.shape == (5, N_LANDMARKS, 3)
    assert np.allclose(coeffs[:, 2:], 0) and np.allclose(basis[2:], 0)
    reconstructed = np.einsum("nk,kvc->nvc", coeffs, basis)
    assert np.allclose(reconstructed, deformations - deformations.mean(0), atol=1e-8)
    spread = coeffs[:, :2].std(0, ddof=1)
    norms = np.linalg.norm(basis[:2].reshape(2, -1), axis=1)
    if relative:  # the second mode moves the landmarks about a fifth as much as the first
        assert spread[0] == pytest.approx(1.0) and 0.1 < spread[1] < 0.35 and norms[1] == pytest.approx(norms[0])
    else:
        assert np.allclose(spread, 1.0) and 0.1 < norms[1] / norms[0] < 0.35


def test_head_box_holds_the_matted_head():
    from avatarmav.avatar.synth import make_synthetic_dataset
    from avatarmav.avatar.config import SynthConfig
    from avatarmav.capture.tracking import head_box

    ds = make_synthetic_dataset(SynthConfig(frames=6, size=48, samples=48), progress=False)
    lo, hi = head_box(ds.images[..., 3].numpy(), ds.rotations.numpy(), ds.translations.numpy(), ds.intrinsics)
    # The synthetic head is an ellipsoid of half-width 0.72 and half-height 0.95 around (0, 0.05, 0); its jaw
    # drops by up to 0.2.
    assert -0.95 < lo[0] < -0.72 and 0.72 < hi[0] < 0.95
    assert -1.35 < lo[1] < -0.9 and 1.0 < hi[1] < 1.25
    assert lo[2] <= -1.5 and hi[2] >= 1.0
