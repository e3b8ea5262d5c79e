"""How long the command line takes to answer without doing any work: ``avatarmav --help``, a command's ``--help``
and a refused value, each in a fresh process (issue 37's target: under 1 s). Prints a table and writes JSON.

    python bench/cli_speed.py [--repeats 5] [--json bench/results/cli_speed.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

CASES = {
    "avatarmav --help": ["--help"],
    "avatarmav train --help": ["train", "--help"],
    "avatarmav render --help": ["render", "--help"],
    "train --rays 0 (refused)": ["train", "data", "run", "--rays", "0"],
    "preprocess --fov 500 (refused)": ["preprocess", "video.mp4", "out", "--fov", "500"],
    "eval --samples x (refused)": ["eval", "run", "--samples", "x"],
}


def seconds(argv: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "avatarmav", *argv], capture_output=True, check=False)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "cli_speed.json")
    parser.add_argument("--repeats", type=int, default=5, help="runs per case; the median is reported (default: 5)")
    args = parser.parse_args()
    seconds(["--help"])  # the first run fills the file cache
    rows = {name: statistics.median(seconds(argv) for _ in range(args.repeats)) for name, argv in CASES.items()}
    print("| command | seconds (median) |\n|---|---|")
    for name, value in rows.items():
        print(f"| `{name}` | {value:.2f} |")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
