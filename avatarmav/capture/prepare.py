"""``avatarmav preprocess VIDEO OUT``: a portrait video -> a tracked dataset (docs/preprocessing.md).

Runs the stages in order, each through its own module, and writes everything into OUT atomically:

    video.py       decode (streamed), frame range / stride / limit
    preprocess.py  pass 1: one fixed head crop for the video; pass 2: landmarks, matte, neck cut, white bg
    tracking.py    person-specific face model, head poses and expressions; the canonical head box
    dataset.py     the tracked dataset (dataset.json + frames/)

plus ``arkit.csv`` (each frame's ARKit blendshapes, core/blendshapes.py), ``face_model.npz``, ``landmarks.npz``,
``report.json``, ``contact_sheet.png`` and ``overlay.mp4``.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import asdict, replace
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from ..core.arkit import INDEX, NAMES, ArkitTake, write_csv
from ..core.blendshapes import (FACE_SQUARE_SIZE, LANDMARKER_MODEL, MODEL_FILE, BlendshapeScorer, face_square,
                                fill_missing)
from ..core.dataset import (
    ARKIT_FILE,
    CONTACT_SHEET_FILE,
    DATASET_FOLDER,
    FACE_MODEL_FILE,
    LANDMARKS_FILE,
    OVERLAY_FILE,
    PREPROCESS_REPORT_FILE,
    TrackedDataset,
    focus_boxes,
)
from ..core.datasetformat import num_eval_frames
from ..core.errors import PreprocessError
from ..core.fileio import atomic_folder, check_output_folder, file_sha256, write_json
from ..core.geometry import head_angles, project
from ..core.metrics import spread
from ..core.resources import require_memory, require_space
from ..core.validation import conforming
from ..core.video import VideoInfo, probe_video, read_frames, write_video
from .config import PrepareConfig, PreprocessConfig
from .coverage import clip_coverage, cut_off
from .preprocess import CropBox, FrameProcessor, draw_overlay, find_head_crop, require_enough_frames
from .preprocessreport import PreprocessReport
from .tracking import head_box, track

# Upper bounds per frame and pixel of the crop. In memory: the RGBA frame kept until tracking is done, the
# dataset's copy of it, its alpha and the overlay being drawn (mt_wojtek, 400 frames at 512 px: 1.49 GB peak,
# 1.16 GB above the imports: 11 bytes). On disk: an RGBA PNG (compress level 1) and the overlay video (0.6 bytes).
FRAME_MEMORY_BYTES = 16
FRAME_DISK_BYTES = 3
# A landmark reprojection error (median, 95th percentile over frames) above these shares of the crop is no fit:
# another face, cuts in the video, or a field of view far from the camera's. A good fit is 0.1 % and 0.2 % (0.5
# and 0.8 px at 512 px on mt_wojtek).
MAX_REPROJECTION = (0.02, 0.10)


class StageTimer:
    """Seconds spent per stage, for the report."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str):
        start = time.perf_counter()
        yield
        self.seconds[name] = round(self.seconds.get(name, 0.0) + time.perf_counter() - start, 3)


def _frames(video: Path, cfg: PreprocessConfig):
    return read_frames(video, cfg.start, cfg.stop, cfg.stride, cfg.max_frames)


def _expected_frames(info: VideoInfo, cfg: PreprocessConfig) -> int | None:
    if info.frame_count is None:
        return None
    stop = info.frame_count if cfg.stop is None else min(cfg.stop, info.frame_count)
    n = max(0, -(-(stop - cfg.start) // cfg.stride))
    return n if cfg.max_frames is None else min(n, cfg.max_frames)


def prepare_dataset(video: Path, out: Path, cfg: PrepareConfig = PrepareConfig(), overwrite: bool = False,
                    progress: bool = True) -> dict:
    """Turn ``video`` into a tracked dataset folder ``out``; returns the report (also in ``out/report.json``)."""
    video, out = Path(video), Path(out)
    check_output_folder(out, DATASET_FOLDER, overwrite, inputs=[video])
    timer = StageTimer()
    image_cfg = cfg.image
    LANDMARKER_MODEL.read(MODEL_FILE)  # a missing model fails at once, not after the first pass
    with timer.stage("probe"):
        info = probe_video(video)
    image_cfg = replace(image_cfg, stride=image_cfg.frame_stride(info.fps))  # the stride used, in the report
    cfg = replace(cfg, image=image_cfg)
    total = _expected_frames(info, image_cfg)
    if total is not None and total < image_cfg.min_face_frames:
        raise PreprocessError(
            f"{video} has only {total} frame(s) in the selected range; at least {image_cfg.min_face_frames} are "
            "needed (a few seconds of video)"
        )
    if total is not None:
        pixels = total * image_cfg.size**2
        what = f"preprocessing {total} frames at {image_cfg.size} px"
        require_memory(FRAME_MEMORY_BYTES * pixels, what, torch.device("cpu"), "lower --size or --max-frames")
        require_space(out.parent, FRAME_DISK_BYTES * pixels, what)

    with timer.stage("crop"):
        frames = tqdm(_frames(video, image_cfg), total=total, desc="finding the head", unit="frame",
                      disable=not progress)
        crop, _ = find_head_crop(frames, image_cfg, source=str(video))

    kept_index, images, landmarks, scores, dropped = [], [], [], [], []
    fps = info.fps / image_cfg.stride
    with timer.stage("frames"), FrameProcessor(image_cfg) as processor, BlendshapeScorer() as scorer:
        frames = tqdm(_frames(video, image_cfg), total=total, desc="matting and landmarks", unit="frame",
                      disable=not progress)
        for index, rgb in frames:
            frame_size = rgb.shape[1], rgb.shape[0]  # the decoded frames', which the crop pads
            result = processor.process_source(rgb, crop)
            if isinstance(result, str):
                dropped.append({"frame": index, "reason": result})
                continue
            kept_index.append(index)
            images.append(result.rgba)
            landmarks.append(result.landmarks)
            scores.append(scorer(score_square(rgb, crop.to_source(result.landmarks[:, :2], image_cfg.size))))
    frames_in = len(kept_index) + len(dropped)
    require_enough_frames(len(kept_index), frames_in, image_cfg, source=str(video))

    with timer.stage("tracking"):
        tracked = track(np.stack(landmarks), image_cfg.size, cfg.tracking)
        _check_fit(tracked.reprojection_px, image_cfg.size, cfg.tracking.fov_degrees, str(video))
        alphas = np.stack([im[..., 3] for im in images])
        bbox_min, bbox_max = head_box(alphas, tracked.rotations, tracked.translations, tracked.intrinsics)

    dataset = TrackedDataset(
        intrinsics=tracked.intrinsics,
        images=torch.from_numpy(np.stack(images)),
        rotations=torch.from_numpy(tracked.rotations).float(),
        translations=torch.from_numpy(tracked.translations).float(),
        scales=torch.ones(len(images)),
        expressions=torch.from_numpy(tracked.expressions).float(),
        bbox_min=torch.from_numpy(bbox_min).float(),
        bbox_max=torch.from_numpy(bbox_max).float(),
        eval_fraction=cfg.eval_fraction,
        fps=fps,
        extra={"source": {"kind": "video", "video": str(video.resolve()), "sha256": file_sha256(video, follow=True),
                          "frames": kept_index, "crop": crop.as_dict()}},
        focus_boxes=torch.from_numpy(focus_boxes(np.stack(landmarks), image_cfg.size, image_cfg.size)),
        observed=crop.frame_in_crop(*frame_size, image_cfg.size, clip=True),
    )
    arkit, arkit_missing = fill_missing(scores)
    take = ArkitTake(arkit, np.ones(len(NAMES), bool), head_angles(tracked.rotations), fps)
    errors = tracked.reprojection_px
    learnt = slice(0, len(images) - num_eval_frames(cfg.eval_fraction, len(images)))  # the training frames
    report = {
        "video": asdict(info),
        "frames_in": frames_in,
        "frames_kept": len(kept_index),
        "dropped": dropped,
        "arkit_missing": arkit_missing,
        "reprojection_px": {"median": float(np.median(errors)), "p95": float(np.percentile(errors, 95)),
                            "per_frame": [round(float(e), 3) for e in errors]},
        "coverage": clip_coverage(np.stack(landmarks)[learnt], tracked.rotations[learnt], fps,
                                  cut_off(alphas[learnt], dataset.observed_at(image_cfg.size))),
        "camera": {"fov_degrees": cfg.tracking.fov_degrees, **asdict(tracked.intrinsics)},
        "crop": crop.as_dict(),
        "bbox_min": bbox_min.tolist(),
        "bbox_max": bbox_max.tolist(),
        "config": asdict(cfg),
    }
    with atomic_folder(out, DATASET_FOLDER, overwrite=overwrite, inputs=[video]) as tmp:
        with timer.stage("writing"):
            dataset.write_into(tmp)
            tracked.face_model.save(tmp / FACE_MODEL_FILE)
            write_csv(tmp / ARKIT_FILE, take)
            np.savez(tmp / LANDMARKS_FILE, detected=np.stack(landmarks), projected=tracked.projected,
                     frames=np.asarray(kept_index))
        with timer.stage("checks"):
            overlay = lambda i: _overlay(dataset, i, landmarks[i], tracked.projected[i])  # noqa: E731
            sheet = _contact_sheet([overlay(i) for i in spread(len(images), cfg.contact_sheet_frames)])
            sheet = np.concatenate([sheet, _figure_rgb(arkit_figure(main_scores(take)), sheet.shape[1])], axis=0)
            cv2.imwrite(str(tmp / CONTACT_SHEET_FILE), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
            if cfg.overlay_video:
                write_video(tmp / OVERLAY_FILE, (overlay(i) for i in range(len(images))), dataset.fps)
        report["seconds"] = {**timer.seconds, "total": round(sum(timer.seconds.values()), 3)}
        write_json(tmp / PREPROCESS_REPORT_FILE, conforming(PreprocessReport, report))
    return report


def _check_fit(errors: np.ndarray, size: int, fov_degrees: float, source: str) -> None:
    """Refuse a tracking whose face model does not fit the landmarks (:data:`MAX_REPROJECTION`)."""
    median, p95 = float(np.median(errors)), float(np.percentile(errors, 95))
    if median > MAX_REPROJECTION[0] * size or p95 > MAX_REPROJECTION[1] * size:
        raise PreprocessError(
            f"the face model does not fit the landmarks of {source}: reprojection error {median:.0f} px (median), "
            f"{p95:.0f} px (95th percentile) in a {size} px crop. Check that one face is seen throughout, and "
            f"--fov ({fov_degrees:g} degrees: the head crop's field of view; 20 suits phone and webcam portraits)"
        )


def _overlay(dataset: TrackedDataset, i: int, detected: np.ndarray, projected: np.ndarray) -> np.ndarray:
    """A frame with matte edge, detected landmarks, reprojected model points and the head pose axes."""
    image = draw_overlay(dataset.images[i].numpy(), detected, extra_points=projected)
    pose = dataset.pose(i)
    axes_can = torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 0.5]])
    uv = project(dataset.intrinsics, pose.to_camera(axes_can)).numpy()
    origin = tuple(int(round(c)) for c in uv[0])
    for end, colour in zip(uv[1:], ((255, 0, 0), (0, 200, 0), (0, 0, 255))):  # x red, y green, z blue
        cv2.line(image, origin, tuple(int(round(c)) for c in end), colour, 2, cv2.LINE_AA)
    return image


MAIN_SCORES = ("eyeBlinkLeft", "eyeBlinkRight", "jawOpen", "mouthSmileLeft", "mouthSmileRight")


def score_square(rgb: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` uint8 video frame and its ``(478, 2)`` landmarks in its pixels -> the square of the face the
    blendshapes are read from (core/blendshapes.py), unmatted."""
    return CropBox(*face_square(landmarks)).crop(rgb, FACE_SQUARE_SIZE)


def main_scores(take: ArkitTake) -> dict:
    """A take's main scores (:data:`MAIN_SCORES`: the blinks, the jaw, the smiles) by name, and its ``fps``
    (None without a clock): what the contact sheet and the report plot (:func:`arkit_figure`)."""
    return {"fps": take.fps, "scores": {name: take.scores[:, INDEX[name]].round(4).tolist() for name in MAIN_SCORES}}


def arkit_figure(main: dict, width_inches: float = 10.0):
    """A matplotlib figure of :func:`main_scores` against time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(width_inches, 2.2), dpi=100)
    for name, values in main["scores"].items():
        ax.plot(np.arange(len(values)) / (main["fps"] or 1.0), values, lw=1.1, label=name)  # no clock: by frame
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("seconds" if main["fps"] else "frame")
    ax.set_title("ARKit blendshapes", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=7)  # beside the curves, not over them
    fig.tight_layout()
    return fig


def _figure_rgb(fig, width: int) -> np.ndarray:
    """A matplotlib figure as an ``(H, width, 3)`` uint8 image (closed afterwards)."""
    import matplotlib.pyplot as plt

    fig.canvas.draw()
    rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3]
    plt.close(fig)
    return cv2.resize(rgb, (width, round(rgb.shape[0] * width / rgb.shape[1])), interpolation=cv2.INTER_AREA)


def _contact_sheet(frames: list[np.ndarray], columns: int = 4, tile: int = 256) -> np.ndarray:
    tiles = [cv2.resize(f, (tile, tile), interpolation=cv2.INTER_AREA) for f in frames]
    while len(tiles) % columns:
        tiles.append(np.full((tile, tile, 3), 255, np.uint8))
    rows = [np.concatenate(tiles[r : r + columns], axis=1) for r in range(0, len(tiles), columns)]
    return np.concatenate(rows, axis=0)
