"""Wall time of ``avatarmav batch`` over the shared clips against ``avatarmav run`` on each one after the other,
and the machine's peak memory use during each.

    python bench/batch.py [--clips mt_wojtek.mp4 lp_d3.mp4 ...] [--max-frames N] [--iterations N]
                          [--out /tmp/avatarmav-bench-batch] [--json bench/results/batch.json]

Both get the same pipeline options (``--max-frames`` and ``--iterations`` shorten every subject alike; the
defaults are ``run``'s own). Memory is the machine's used RAM (MemTotal - MemAvailable) above what it was before,
sampled every 0.5 s.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "videos"
CLI = [sys.executable, "-m", "avatarmav"]


def used_ram() -> int:
    info = dict(line.split(":", 1) for line in Path("/proc/meminfo").read_text().splitlines())
    return (int(info["MemTotal"].split()[0]) - int(info["MemAvailable"].split()[0])) * 1024


def timed(commands: list[list[str]]) -> tuple[float, int]:
    """Run ``commands`` one after the other; their wall seconds and the peak RAM above the start, bytes."""
    base, peak, done = used_ram(), [0], threading.Event()

    def sample() -> None:
        while not done.wait(0.5):
            peak[0] = max(peak[0], used_ram() - base)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    start = time.perf_counter()
    try:
        for command in commands:
            subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
    finally:
        done.set()
    return time.perf_counter() - start, peak[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clips", nargs="+", help="videos (default: every mp4 of ../shared/data/videos)")
    parser.add_argument("--max-frames", type=int, help="frames of each video (default: run's: all)")
    parser.add_argument("--iterations", type=int, help="training iterations (default: run's: the preset's)")
    parser.add_argument("--out", type=Path, default=Path("/tmp/avatarmav-bench-batch"))
    parser.add_argument("--json", type=Path, default=Path("bench/results/batch.json"))
    args = parser.parse_args()
    clips = [Path(c) if Path(c).exists() else SHARED / c for c in args.clips] if args.clips else \
        sorted(SHARED.glob("*.mp4"))
    options = [*(["--max-frames", str(args.max_frames)] if args.max_frames else []),
               *(["--iterations", str(args.iterations)] if args.iterations else [])]
    shutil.rmtree(args.out, ignore_errors=True)
    runs = [[*CLI, "run", str(c), str(args.out / "run" / c.stem), *options] for c in clips]
    sequential, sequential_ram = timed(runs)
    print(f"avatarmav run, one after the other: {sequential:.0f} s, peak RAM +{sequential_ram / 2**30:.1f} GiB",
          flush=True)
    batch, batch_ram = timed([[*CLI, "batch", *map(str, clips), str(args.out / "batch"), *options]])
    print(f"avatarmav batch: {batch:.0f} s ({sequential / batch:.2f}x), peak RAM +{batch_ram / 2**30:.1f} GiB")
    summary = json.loads((args.out / "batch" / "summary.json").read_text())
    record = {"clips": [c.name for c in clips], "options": options, "sequential_s": round(sequential, 1),
              "batch_s": round(batch, 1), "speedup": round(sequential / batch, 3),
              "sequential_peak_ram_gib": round(sequential_ram / 2**30, 2),
              "batch_peak_ram_gib": round(batch_ram / 2**30, 2),
              "batch_mean": summary["mean"]}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
