"""`avatarmav run` on a long, fast clip: the seconds of every stage, against the ten-minute target (issue 36).

    python bench/long_clip.py [VIDEO] [--seconds 60] [--fps 60] [--iterations N] [--keep OUT]

Phones record 60 fps, and users' clips run a minute or more; what a stage costs grows with the frames it reads.
This makes a clip of ``--seconds`` at ``--fps`` from a shared portrait video (default
../shared/data/videos/styletalk_Obama_clip2.mp4, 30 fps: played forwards, then backwards, again and again, each
frame repeated to reach the frame rate, so that the head never jumps), runs `avatarmav run` on it with its
defaults (``--iterations`` to shorten the training of a quick check) and prints the frames read, each stage's
seconds and the total. The clip's held-out end mirrors its beginning: its scores mean nothing here, its timings
do. Writes a JSON record to bench/results/long_clip.json.
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))  # its neighbours, however this script is started

from avatarmav.app.options import positive_float  # noqa: E402
from avatarmav.app.pipelinefolder import STATE_FILE, read_state  # noqa: E402
from avatarmav.core.errors import AvatarMavError  # noqa: E402
from avatarmav.core.fileio import write_json  # noqa: E402
from avatarmav.core.video import probe_video, read_frames, write_video  # noqa: E402
from register import positive  # noqa: E402

DEFAULT_VIDEO = ROOT.parent / "shared" / "data" / "videos" / "styletalk_Obama_clip2.mp4"


def write_long_clip(source: Path, out: Path, seconds: float, fps: float) -> int:
    """A ``seconds`` long clip at ``fps`` of ``source``'s frames played back and forth, each repeated to reach the
    frame rate (at least once); returns its frame count."""
    repeat = max(1, round(fps / probe_video(source).fps))  # probe_video refuses what is not a regular video file
    count = math.ceil(seconds * fps)
    frames = [rgb for _, rgb in read_frames(source, max_frames=-(-count // repeat))]  # no more than it plays
    loop = frames + frames[::-1]

    def stream():
        for i in range(count):
            yield loop[(i // repeat) % len(loop)]

    return write_video(out, stream(), fps)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("video", nargs="?", type=Path, default=DEFAULT_VIDEO)
    parser.add_argument("--seconds", type=positive_float, default=60.0)
    parser.add_argument("--fps", type=positive_float, default=60.0)
    parser.add_argument("--iterations", type=positive, help="training iterations (default: the preset's)")
    parser.add_argument("--keep", type=Path, help="run into this folder and keep it (default: a temporary one)")
    parser.add_argument("--json", type=Path, default=ROOT / "bench" / "results" / "long_clip.json")
    args = parser.parse_args()
    if not args.video.exists():
        print(f"bench/long_clip.py: {args.video} not found (the shared test videos live in ../shared/data/videos)",
              file=sys.stderr)
        return 1
    with tempfile.TemporaryDirectory() as tmp:
        clip = Path(tmp) / "long.mp4"
        try:
            frames = write_long_clip(args.video, clip, args.seconds, args.fps)
        except AvatarMavError as exc:
            print(f"bench/long_clip.py: {exc}", file=sys.stderr)
            return 1
        out = args.keep or Path(tmp) / "out"
        command = [sys.executable, "-m", "avatarmav", "run", str(clip), str(out)]
        command += ["--iterations", str(args.iterations)] if args.iterations else []
        start = time.perf_counter()
        ran = subprocess.run(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)  # bars: quiet
        wall = time.perf_counter() - start
        if ran.returncode:
            last = (ran.stderr.strip().splitlines() or ["no message"])[-1]
            print(f"bench/long_clip.py: avatarmav run failed: {last}", file=sys.stderr)
            return 1
        state = read_state(out / STATE_FILE)  # a regular file of its folder, of bounded size, by its schema
    stages = {name: record["seconds"] for name, record in state["stages"].items()}
    pre = state["stages"]["preprocess"]["result"]
    record = {"video": str(args.video), "seconds": args.seconds, "fps": args.fps, "frames": frames,
              "frames_read": pre["frames_in"], "stride": pre.get("stride", 1), "stages": stages,
              "total_s": round(wall, 1), "iterations": args.iterations}
    print(f"{args.seconds:g} s at {args.fps:g} fps ({frames} frames): {pre['frames_in']} read (stride "
          f"{record['stride']}); " + ", ".join(f"{name} {s:.0f} s" for name, s in stages.items())
          + f"; {wall:.0f} s in all (target: 600)")
    write_json(args.json, record)
    return 0


if __name__ == "__main__":
    sys.exit(main())
