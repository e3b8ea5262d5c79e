"""``avatarmav run VIDEO OUT`` and ``avatarmav demo OUT``: every stage in one command (docs/pipeline.md).

The stages are the same functions as the single commands (preprocess, train, eval, render, report) and talk
through the same files. OUT's layout is written in pipelinefolder.py.

A stage is recorded in ``pipeline.json`` only once it has finished, so the same command run again after a crash
or Ctrl-C skips the finished stages and continues training from the last checkpoint.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path


from ..avatar.config import RunConfig
from ..avatar.runfolder import CONFIG_FILE, RENDER_INDEX, RENDERS_DIR, REPORT_FILE
from ..avatar.train import Trainer
from ..capture.config import PrepareConfig, PreprocessConfig, TalkingConfig
from ..capture.prepare import prepare_dataset
from ..capture.talking import write_talking_video
from ..core.datasetformat import DEFAULT_EVAL_FRACTION
from ..core.errors import AvatarMavError, OutputError
from ..core.fileio import (
    check_output_folder,
    check_tree,
    folder_kind,
    mark_folder,
    read_file,
    remove_owned_folder,
    write_json,
)
from ..core.resources import resolve_device
from ..core.validation import conforming, differences, parse_json
from ..core.video import check_video_file
from .config import CPU_RENDER_WIDTH, DemoConfig, PipelineConfig
from .pipelinefolder import (
    DATA_DIR,
    DRIVER_DIR,
    DRIVER_VIDEO,
    INPUT_VIDEO,
    MAX_STATE_BYTES,
    PIPELINE_FOLDER,
    RUN_DIR,
    STATE_FILE,
    RenderEntry,
    read_state,
)

SHARED_VIDEOS = Path("shared") / "data" / "videos"
PREFERRED_DRIVER = "styletalk_Obama_clip1.mp4"  # a talking head, when the shared videos are there


class PipelineInterrupted(AvatarMavError):
    """Ctrl-C during training: the checkpoint is saved and the same command continues."""

    exit_code = 130  # what a shell reports for Ctrl-C


# ---------------------------------------------------------------------------------------------- stages


class Pipeline:
    """The stage records of one OUT folder (``pipeline.json``): what is done, how long it took."""

    def __init__(self, out: Path, settings: dict, overwrite: bool = False, inputs: tuple[Path, ...] = ()):
        self.out = Path(out)
        self.settings = json.loads(json.dumps(settings))  # as it reads back from the file
        self.state = self._open(overwrite, inputs)

    def _open(self, overwrite: bool, inputs: tuple[Path, ...]) -> dict:
        """Continue the pipeline in OUT, or start one: in a new or empty OUT, or with ``overwrite`` in place of
        one that avatarmav run or demo made (fileio.py, ownership)."""
        path = self.out / STATE_FILE
        if self.out.is_dir() and not self.out.is_symlink() and any(self.out.iterdir()):
            if overwrite:
                remove_owned_folder(self.out, PIPELINE_FOLDER, inputs)
            elif folder_kind(self.out) != PIPELINE_FOLDER.name:
                raise OutputError(f"{self.out} exists and was not made by avatarmav run or demo: choose a new folder")
            else:
                check_tree(self.out, OutputError)  # written into again: nothing in it may lead outside it
                if path.exists():
                    return self._continue(path)
        # else a pipeline's folder that stopped before its first record: start it there
        if self.out.is_symlink() or not self.out.is_dir() or not any(self.out.iterdir()):
            check_output_folder(self.out, PIPELINE_FOLDER, overwrite=None)
            self.out.mkdir(parents=True, exist_ok=True)
            mark_folder(self.out, PIPELINE_FOLDER)
        state = {"settings": self.settings, "stages": {}}
        write_json(path, state)
        return state

    def _continue(self, path: Path) -> dict:
        state = read_state(path)
        if state["settings"] != self.settings:
            changed = ", ".join(differences(state["settings"], self.settings))
            raise AvatarMavError(
                f"{self.out} was made with other settings (changed: {changed}); pass --overwrite to start again, "
                "or repeat the first command to continue it"
            )
        print(f"continuing in {self.out}: finished stages are skipped")
        return state

    def stage(self, name: str, work: Callable[[], dict]) -> dict:
        """Run ``work`` unless the stage finished before; record its seconds and result."""
        done = self.state["stages"].get(name)
        if done is not None:
            print(f"== {name}: finished before ({done['seconds']:.0f} s), skipped")
            return done["result"]
        print(f"== {name}")
        start = time.perf_counter()
        result = work()
        self.state["stages"][name] = {"seconds": round(time.perf_counter() - start, 2), "result": result}
        write_json(self.out / STATE_FILE, self.state)
        return result

    @property
    def run_dir(self) -> Path:
        return self.out / RUN_DIR


def _preprocess(video: Path, out: Path, size: int, max_frames: int | None, max_fps: float | None,
                eval_fraction: float = DEFAULT_EVAL_FRACTION) -> dict:
    image = PreprocessConfig(size=size, max_frames=max_frames, max_fps=max_fps)
    report = prepare_dataset(video, out, PrepareConfig(image=image, eval_fraction=eval_fraction),
                             overwrite=True)  # a folder left without its record is redone
    return {"frames_in": report["frames_in"], "frames_kept": report["frames_kept"],
            "stride": report["config"]["image"]["stride"],
            "reprojection_px_median": report["reprojection_px"]["median"]}


def _train(pipe: Pipeline, cfg: PipelineConfig) -> dict:
    device = resolve_device(cfg.device)
    run_dir, data_dir = pipe.run_dir, pipe.out / DATA_DIR
    if (run_dir / CONFIG_FILE).exists():  # an interrupted training: continue it
        trainer = Trainer.resume(run_dir, device)
        print(f"continuing the training at step {trainer.step}")
    else:
        preset = cfg.preset or ("cpu" if device.type == "cpu" else "paper")
        config = RunConfig.from_preset(data_dir, preset, {"motion": cfg.motion}, iterations=cfg.iterations,
                                       rays_per_batch=cfg.rays_per_batch)
        trainer = Trainer.create(data_dir, run_dir, config, device)
    budget = None if cfg.max_minutes is None else max(0.0, cfg.max_minutes - trainer.train_seconds / 60)
    reason = trainer.train(max_minutes=budget)
    if reason == "interrupted":
        raise PipelineInterrupted(f"interrupted at step {trainer.step}; run the same command again to continue")
    return {"steps": trainer.step, "stopped": reason, "train_seconds": round(trainer.train_seconds, 2),
            "preset": trainer.config.preset, "motion": trainer.config.model.motion, "device": str(device)}


def _render_width(cfg: PipelineConfig) -> int | None:
    if cfg.render_resolution is not None:
        return cfg.render_resolution
    return CPU_RENDER_WIDTH if resolve_device(cfg.device).type == "cpu" else None


def _record_render(run_dir: Path, name: str, caption: str, report: dict) -> dict:
    """Add a rendered video to ``RUN/renders/index.json`` (read by the report), with its fidelity if measured."""
    path = run_dir / RENDERS_DIR / RENDER_INDEX
    index = {}
    if path.exists():  # the earlier renders' entries, read by their schema as the report reads them
        data = read_file(path, AvatarMavError, max_bytes=MAX_STATE_BYTES)
        index = dict(parse_json(dict[str, RenderEntry], data, str(path), AvatarMavError))
    entry = {"frames": report["frames"], "ms_per_frame": report["ms_per_frame"],
             **({"fidelity": report["fidelity"]} if "fidelity" in report else {})}
    index[name] = conforming(RenderEntry, {"caption": caption, **entry})
    write_json(path, index)
    return entry


def run_stages(pipe: Pipeline, video: Path, cfg: PipelineConfig, driver_video: Path | None,
               driver_name: str | None = None, prepare_only: bool = False) -> dict | None:
    """Preprocess, train, evaluate, render and report into ``pipe.out``; returns the eval summary.

    ``driver_name`` names the driving video in the report (default: its file name). ``prepare_only``: stop after
    the preprocessing (avatarmav batch runs it as a task of its own), returning None.
    """
    from ..use.evaluate import evaluate_run
    from ..use.config import DriveConfig, EvalConfig, OrbitConfig
    from ..use.reenact import render_driven, render_orbit
    from .report import write_report

    run_dir, renders = pipe.run_dir, pipe.run_dir / RENDERS_DIR
    pipe.stage("preprocess", lambda: _preprocess(video, pipe.out / DATA_DIR, cfg.size, cfg.max_frames, cfg.max_fps))
    if driver_video is not None:
        pipe.stage("preprocess driver", lambda: _preprocess(driver_video, pipe.out / DRIVER_DIR, cfg.size,
                                                            cfg.drive_frames, cfg.max_fps, eval_fraction=0.0))
    if prepare_only:
        return None
    pipe.stage("train", lambda: _train(pipe, cfg))
    summary = pipe.stage("eval", lambda: evaluate_run(run_dir, EvalConfig(samples=cfg.samples, device=cfg.device,
                                                                          max_frames=cfg.eval_frames)))
    common = {"resolution": _render_width(cfg), "samples": cfg.samples, "device": cfg.device}
    data_dir = pipe.out / DATA_DIR
    pipe.stage("render self", lambda: _record_render(
        run_dir, "self.mp4", "Self reenactment of the held-out frames: ground truth | avatar",
        render_driven(run_dir, data_dir, renders / "self.mp4",
                      DriveConfig(**common, side_by_side=True, max_frames=cfg.self_frames))))
    pipe.stage("render orbit", lambda: _record_render(
        run_dir, "orbit.mp4", f"Yaw sweep of +-{cfg.orbit_yaw:g} degrees, neutral expression",
        render_orbit(run_dir, renders / "orbit.mp4", OrbitConfig(**common, yaw_degrees=cfg.orbit_yaw,
                                                                 pitch_degrees=0.0, views=cfg.orbit_views))))
    if driver_video is not None:
        pipe.stage("render driven", lambda: _record_render(
            run_dir, "driven.mp4", f"Driven by {driver_name or driver_video.name}: driver | avatar",
            render_driven(run_dir, pipe.out / DRIVER_DIR, renders / "driven.mp4",
                          DriveConfig(**common, side_by_side=True, fidelity=True))))
    write_report(run_dir, pipe.out / REPORT_FILE)
    return summary


# ---------------------------------------------------------------------------------------------- commands


def run_pipeline(video: Path, out: Path, cfg: PipelineConfig = PipelineConfig(), overwrite: bool = False,
                 prepare_only: bool = False) -> dict | None:
    """``avatarmav run``: the whole pipeline on a user's video (``prepare_only``: :func:`run_stages`')."""
    video = Path(video)
    for path in (video, cfg.drive_video):  # before OUT is made
        if path is not None:
            check_video_file(Path(path))
    inputs = tuple(Path(p) for p in (video, cfg.drive_video) if p is not None)
    pipe = Pipeline(out, {"video": str(video.resolve()), "pipeline": asdict(cfg)}, overwrite, inputs)
    driver = Path(cfg.drive_video) if cfg.drive_video else None
    return run_stages(pipe, video, cfg, driver, prepare_only=prepare_only)


def finished(out: Path) -> bool:
    """Whether the pipeline in ``out`` (made by :func:`run_pipeline`) has run its last stage and written its
    report."""
    out = Path(out)
    if not (out / STATE_FILE).is_file() or not (out / REPORT_FILE).is_file():
        return False
    state = read_state(out / STATE_FILE)
    settings = state["settings"].get("pipeline")
    driven = isinstance(settings, dict) and settings.get("drive_video") is not None
    return ("render driven" if driven else "render orbit") in state["stages"]


def find_shared_video(roots: tuple[Path, ...] | None = None) -> Path | None:
    """A video of ``../shared/data/videos`` (beside the working folder or this checkout), if there is one."""
    roots = roots or (Path.cwd().parent, Path(__file__).resolve().parents[2])
    for root in roots:
        folder = root / SHARED_VIDEOS
        videos = sorted(folder.glob("*.mp4")) if folder.is_dir() else []
        if videos:
            preferred = [v for v in videos if v.name == PREFERRED_DRIVER]
            return (preferred or videos)[0].resolve()
    return None


def run_demo(out: Path, cfg: DemoConfig = DemoConfig(), overwrite: bool = False,
             driver: Path | None | str = "auto") -> dict:
    """``avatarmav demo``: make the talking-astronaut clip, then :func:`run_stages` on it.

    ``driver``: ``"auto"`` (a shared video when found, else the second synthetic motion), a video path, or None
    (the second synthetic motion).
    """

    out = Path(out)
    driver = find_shared_video() if driver == "auto" else driver
    if driver is not None:
        check_video_file(Path(driver))
    pipe = Pipeline(out, {"demo": asdict(cfg), "driver": str(driver) if driver else "synthetic"}, overwrite,
                    (Path(driver),) if driver else ())
    video = pipe.out / INPUT_VIDEO
    pipe.stage("make the clip", lambda: {"frames": write_talking_video(
        video, TalkingConfig(seed=cfg.seed, seconds=cfg.seconds))})
    name = None
    if driver is None:
        driver, name = pipe.out / DRIVER_VIDEO, "a second synthetic motion"
        pipe.stage("make the driver clip", lambda: {"frames": write_talking_video(
            driver, TalkingConfig(seed=cfg.seed + 1, seconds=cfg.pipeline.drive_frames / TalkingConfig.fps))})
    return run_stages(pipe, video, cfg.pipeline, Path(driver), name)
