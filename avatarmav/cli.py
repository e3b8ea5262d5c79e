"""The ``avatarmav`` command line. Each subcommand is one stage; stages talk through files (docs/)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from . import __version__
from .argtypes import add_device_option, non_negative_int, positive_float, positive_int
from .errors import AvatarMavError
from .fileio import check_output_file

EXIT_USER_ERROR = 2
OVERWRITE_HELP = ("replace OUT if avatarmav made it as a dataset; a folder holding anything else (the input video "
                  "too) is kept and the command refused (docs/safety.md)")
OUT_OF_MEMORY = "out of memory: lower --samples, --rays or --resolution, or use a machine with more memory"


def cmd_synth(args: argparse.Namespace) -> int:
    from .synth import SynthConfig, write_synthetic_dataset

    cfg = SynthConfig(frames=args.frames, size=args.size, seed=args.seed)
    write_synthetic_dataset(cfg, Path(args.out), overwrite=args.overwrite)
    print(f"wrote a synthetic dataset of {cfg.frames} frames at {cfg.size}x{cfg.size} px to {args.out}")
    return 0


def cmd_clip(args: argparse.Namespace) -> int:
    from .talking import TalkingConfig, write_talking_video

    cfg = TalkingConfig(seed=args.seed, seconds=args.seconds)
    frames = write_talking_video(check_output_file(Path(args.out), ".mp4"), cfg)
    print(f"wrote {frames} frames ({cfg.seconds:g} s at {cfg.fps:g} fps) to {args.out}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from .report import write_report

    print(f"wrote {write_report(Path(args.run), Path(args.out) if args.out else None)}")
    return 0


def cmd_preprocess(args: argparse.Namespace) -> int:
    from .preprocess import PreprocessConfig
    from .prepare import PrepareConfig, prepare_dataset
    from .tracking import TrackingConfig

    cfg = PrepareConfig(
        image=PreprocessConfig(size=args.size, start=args.start, stop=args.stop, stride=args.stride,
                               max_frames=args.max_frames),
        tracking=TrackingConfig(fov_degrees=args.fov),
        eval_fraction=args.eval_fraction,
        overlay_video=not args.no_overlay_video,
    )
    report = prepare_dataset(Path(args.video), Path(args.out), cfg, overwrite=args.overwrite)
    err = report["reprojection_px"]
    print(
        f"wrote {report['frames_kept']} of {report['frames_in']} frames to {args.out} in "
        f"{report['seconds']['total']:.1f} s; reprojection error median {err['median']:.2f} px, "
        f"95th percentile {err['p95']:.2f} px. Check {args.out}/contact_sheet.png"
    )
    if report["dropped"]:
        print(f"dropped {len(report['dropped'])} frame(s) without a usable face: see {args.out}/report.json")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from .resources import resolve_device
    from .runconfig import RunConfig
    from .train import Trainer

    device = resolve_device(args.device)
    if args.resume:
        given = [
            "--" + name.replace("_", "-")
            for name in ("preset", "motion", "precision", "rays", "samples", "seed", "checkpoint_every")
            if getattr(args, name) is not None
        ]
        if given:
            raise AvatarMavError(f"--resume continues a run with its saved settings; drop {', '.join(given)}")
        if args.dataset is not None:
            raise AvatarMavError("--resume takes only the RUN folder: the dataset is read from its config.json")
        trainer = Trainer.resume(Path(args.run), device, iterations=args.iterations)
        print(f"resuming {args.run} at step {trainer.step}")
    else:
        if args.dataset is None:
            raise AvatarMavError("give a DATASET folder to train on (or --resume to continue a run)")
        config = RunConfig.from_preset(
            Path(args.dataset), args.preset or "paper", args.motion, args.precision, iterations=args.iterations,
            rays_per_batch=args.rays, samples_per_ray=args.samples, seed=args.seed,
            checkpoint_every=args.checkpoint_every,
        )
        trainer = Trainer.create(Path(args.dataset), Path(args.run), config, device)
    reason = trainer.train(max_minutes=args.max_minutes)
    messages = {
        "done": f"finished {trainer.step} iterations",
        "budget": f"stopped at the {args.max_minutes}-minute budget after step {trainer.step}; continue with --resume",
        "interrupted": f"interrupted at step {trainer.step}; continue with --resume",
    }
    print(f"{messages[reason]}. Run folder: {args.run}")
    return 130 if reason == "interrupted" else 0


def build_parser() -> argparse.ArgumentParser:
    from .model import MOTION_KINDS, PRECISIONS
    from .runconfig import PRESETS

    parser = argparse.ArgumentParser(
        prog="avatarmav",
        description="Fast 3D head avatars from a monocular portrait video (AvatarMAV: motion-aware neural voxels).",
        epilog="typical use:\n"
        "  avatarmav demo demo                           # the whole tool on a built-in clip: open demo/report.html\n"
        "  avatarmav run my_video.mp4 my_avatar          # the same on your own video\n"
        "or stage by stage:\n"
        "  avatarmav preprocess my_video.mp4 my_data     # video -> tracked dataset (check my_data/contact_sheet.png)\n"
        "  avatarmav train my_data my_run --preset cpu   # about 2 minutes on 2 CPU cores\n"
        "  avatarmav eval my_run                         # PSNR / SSIM on the held-out frames\n"
        "  avatarmav render my_run --orbit --out orbit.mp4\n"
        "'avatarmav COMMAND --help' explains each command.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"avatarmav {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_pipeline_commands(sub)

    p = sub.add_parser(
        "synth", help="write a synthetic tracked dataset with known ground truth",
        description="Render a small analytic head whose jaw, brows, eyes and cheeks move with the first four "
        "expression coefficients, from a fixed camera, into the tracked-dataset format (docs/dataset-format.md).",
    )
    p.add_argument("out", metavar="OUT", help="dataset folder to create")
    p.add_argument("--frames", type=positive_int, default=100, help="number of frames (default: 100)")
    p.add_argument("--size", type=positive_int, default=128, help="image side in pixels (default: 128)")
    p.add_argument("--seed", type=int, default=0, help="motion seed (default: 0)")
    p.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP)
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser(
        "preprocess", help="turn a portrait video into a tracked dataset (offline, no face-model licence)",
        description="Decode VIDEO, crop the head, matte it (background and body removed, white background), "
        "detect 478 face landmarks, build a person-specific face model and track head pose and 32 expression "
        "coefficients per frame. OUT gets the tracked dataset plus report.json, contact_sheet.png and "
        "overlay.mp4 for a check at a glance (docs/preprocessing.md). OUT appears only once complete.",
    )
    p.add_argument("video", metavar="VIDEO", help="input video (mp4, mov, avi, webm, ...)")
    p.add_argument("out", metavar="OUT", help="dataset folder to create")
    p.add_argument("--size", type=positive_int, default=512, help="side of the square head crop, px (default: 512)")
    p.add_argument("--start", type=non_negative_int, default=0, help="first frame to use (default: 0)")
    p.add_argument("--stop", type=positive_int, help="frame to stop before (default: the end)")
    p.add_argument("--stride", type=positive_int, default=1, help="use every N-th frame (default: 1)")
    p.add_argument("--max-frames", type=positive_int, help="use at most this many frames")
    p.add_argument("--fov", type=positive_float, default=20.0, help="horizontal field of view of the head crop, "
                   "degrees, 1 to 90 (default: 20, a portrait lens)")
    p.add_argument("--eval-fraction", type=float, default=0.15, help="share of frames at the end held out for "
                   "evaluation (default: 0.15)")
    p.add_argument("--no-overlay-video", action="store_true", help="skip writing overlay.mp4")
    p.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP)
    p.set_defaults(func=cmd_preprocess)

    p = sub.add_parser(
        "train", help="train an avatar on a tracked dataset",
        description="Train motion-aware neural voxels on a tracked dataset. The run folder keeps config.json, "
        "checkpoint.pt, metrics.jsonl and previews/; training can be stopped at any time and continued with "
        "--resume (docs/training.md).",
    )
    p.add_argument("dataset", metavar="DATASET", nargs="?", help="tracked dataset folder (omit with --resume)")
    p.add_argument("run", metavar="RUN", help="run folder to create (or to continue with --resume)")
    p.add_argument("--preset", choices=sorted(PRESETS), help="'paper' (default): the paper's recipe, 10k "
                   "iterations of 4096 rays; 'cpu': 1500 iterations of 1024 rays at 256 px for a laptop CPU")
    p.add_argument("--motion", choices=MOTION_KINDS, help="motion model: concat (the paper; default of the paper "
                   "preset), sum (the authors' code; default of the cpu preset), or an ablation: mlp, direct, none "
                   "(no decoupling)")
    p.add_argument("--iterations", type=positive_int, help="total iterations (overrides the preset; with "
                   "--resume, extends the run)")
    p.add_argument("--rays", type=positive_int, help="rays per iteration (overrides the preset)")
    p.add_argument("--samples", type=positive_int, help="samples per ray (overrides the preset)")
    p.add_argument("--seed", type=int, help="random seed (default: 0)")
    p.add_argument("--checkpoint-every", type=positive_int, help="iterations between checkpoints (overrides the "
                   "preset; a checkpoint is also written every 2 minutes and on stop)")
    p.add_argument("--precision", choices=PRECISIONS, help="the MLPs' matrix products: auto (default: bfloat16 on a "
                   "CPU with bfloat16 instructions, AVX512-BF16 or AMX, float32 elsewhere), float32 or bfloat16 "
                   "(docs/model.md, 'Performance notes')")
    p.add_argument("--max-minutes", type=positive_float, help="stop (with a checkpoint) after this many minutes")
    p.add_argument("--resume", action="store_true", help="continue the run in RUN from its last checkpoint")
    add_device_option(p)
    p.set_defaults(func=cmd_train)

    from .evaluate import add_eval_arguments, cmd_eval

    p = sub.add_parser(
        "eval", help="score a trained run on its dataset's held-out frames (PSNR, SSIM, MSE, LPIPS)",
        description="Render every held-out frame of RUN's dataset and write RUN/eval/: frames.csv, summary.json "
        "and comparison.png (ground truth | render | error map). LPIPS is reported only when its network weights "
        "are already on the machine (nothing is downloaded). See docs/evaluation.md.",
    )
    add_eval_arguments(p)
    p.set_defaults(func=cmd_eval)

    from .reenact import add_render_arguments, cmd_render

    p = sub.add_parser(
        "render", help="render a trained avatar driven by a tracked sequence, or orbiting around the head",
        description="--drive DATASET: render RUN along a tracked sequence: its own held-out frames (self "
        "reenactment) or another person's preprocessed video (cross-identity: expressions transferred through "
        "the two face models, head motion optional). --orbit: a yaw/pitch sweep around the head at one "
        "expression. See docs/rendering.md.",
    )
    add_render_arguments(p)
    p.set_defaults(func=cmd_render)

    p = sub.add_parser(
        "report", help="write a self-contained HTML report of a run",
        description="One HTML file with everything known about RUN: input stills, matte and tracking overlay, "
        "the training curve (PSNR against seconds), the eval table and comparison grid, and the videos in "
        "RUN/renders/, all embedded (docs/pipeline.md).",
    )
    p.add_argument("run", metavar="RUN", help="run folder")
    p.add_argument("--out", metavar="REPORT.html", help="file to write (default: RUN/report.html)")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser(
        "clip", help="write the built-in talking-astronaut clip (the demo's input) as an mp4",
        description="Animate scikit-image's astronaut photograph (public domain) into a talking clip by "
        "landmark-driven warping: speech-like mouth, blinks, brow raises, a smile, small head turns and nods. "
        "The same seed gives the same clip.",
    )
    p.add_argument("out", metavar="OUT.mp4", help="video to write")
    p.add_argument("--seed", type=int, default=0, help="motion seed (default: 0)")
    p.add_argument("--seconds", type=positive_float, default=8.0, help="length (default: 8)")
    p.set_defaults(func=cmd_clip)
    return parser


def _add_pipeline_commands(sub) -> None:
    from .pipeline import DemoConfig, PipelineConfig, add_pipeline_arguments, cmd_demo, cmd_run

    p = sub.add_parser(
        "demo", help="the whole tool on a built-in talking clip, no input needed (start here)",
        description="Make a talking clip of scikit-image's astronaut photograph, preprocess it, train an avatar "
        "(cpu preset: at most 8 minutes of training on a CPU), evaluate it, render a self reenactment, a yaw "
        "sweep and the avatar driven by a second motion, and write OUT/report.html. About 5 minutes on 2 CPU "
        "cores. Run the same command again to continue after a stop (docs/pipeline.md).",
    )
    p.add_argument("out", metavar="OUT", help="folder to create")
    p.add_argument("--seed", type=int, default=0, help="motion seed of the clip (default: 0)")
    p.add_argument("--seconds", type=positive_float, default=DemoConfig.seconds, help="length of the clip "
                   f"(default: {DemoConfig.seconds:g})")
    p.add_argument("--drive", default="auto", metavar="VIDEO", help="video whose expressions drive the avatar: a "
                   "path, 'synthetic' (a second synthetic motion) or 'auto' (default: a video of "
                   "../shared/data/videos when there is one, else synthetic)")
    add_pipeline_arguments(p, DemoConfig().pipeline)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser(
        "run", help="your video -> avatar, evaluation, rendered videos and an HTML report, in one command",
        description="preprocess + train + eval + render + report into OUT: OUT/data (tracked dataset), OUT/run "
        "(the avatar, eval/ and renders/), OUT/report.html with the timings of every stage. Run the same command "
        "again to continue after a stop (docs/pipeline.md).",
    )
    p.add_argument("video", metavar="VIDEO", help="portrait video (mp4, mov, webm, ...)")
    p.add_argument("out", metavar="OUT", help="folder to create")
    p.add_argument("--drive", metavar="VIDEO", help="also render the avatar driven by this video's expressions")
    add_pipeline_arguments(p, PipelineConfig())
    p.set_defaults(func=cmd_run)


def _error(message: str) -> int:
    print(f"avatarmav: error: {message}", file=sys.stderr)
    return EXIT_USER_ERROR


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except AvatarMavError as exc:
        print(f"avatarmav: error: {exc}", file=sys.stderr)
        return getattr(exc, "exit_code", EXIT_USER_ERROR)
    except KeyboardInterrupt:
        print("avatarmav: interrupted", file=sys.stderr)
        return 130
    # What the machine refuses while the work runs (the checks before it estimate, they cannot foresee all):
    # the work written so far is kept (atomic writes), and the user gets one line, not a traceback.
    except OSError as exc:
        where = f": {exc.filename}" if exc.filename else ""
        return _error(f"{exc.strerror or exc}{where}")
    except (MemoryError, torch.OutOfMemoryError):
        return _error(OUT_OF_MEMORY)
    except RuntimeError as exc:
        if "can't allocate memory" not in str(exc):  # PyTorch's CPU allocator; anything else is a bug: show it
            raise
        return _error(OUT_OF_MEMORY)


if __name__ == "__main__":
    sys.exit(main())
