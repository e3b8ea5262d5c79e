"""Seconds per training iteration on a shared machine: one training alone, then several at once, with torch's
threads fixed (as before) and following the free cores (core/resources.py, CpuShare).

    python bench/shared_cpu.py [--processes 2] [--seconds 40] [--json bench/results/shared_cpu.json]

Each training is a separate process running ``cpu``-preset steps on a synthetic 256 px dataset for
``--seconds``; the figure is its median seconds per step. Sharing in proportion means N processes take N times
the alone figure (on a machine with as many cores as one training's threads).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from avatarmav.avatar.config import PRESETS, ModelConfig, RunConfig, SynthConfig
from avatarmav.avatar.synth import write_synthetic_dataset
from avatarmav.avatar.train import Trainer
from avatarmav.core.resources import CpuShare, keep_freed_memory


def worker(dataset: Path, run: Path, seconds: float, adapt: bool) -> None:
    """One training: steps for ``seconds``; prints ``{"median": s/step, "threads": [...]}``."""
    train = replace(PRESETS["cpu"].train, resolution_schedule=((0, 256),))
    config = RunConfig(dataset=str(dataset), preset="cpu", model=ModelConfig(), train=train)
    trainer = Trainer.create(dataset, run, config, torch.device("cpu"))
    share = CpuShare() if adapt else None
    for _ in range(3):  # warm-up
        trainer.train_step()
    times, threads, end = [], set(), time.monotonic() + seconds
    while time.monotonic() < end:
        t0 = time.perf_counter()
        trainer.train_step()
        times.append(time.perf_counter() - t0)
        threads.add(share.poll() if share else torch.get_num_threads())
    print(json.dumps({"median": statistics.median(times), "steps": len(times), "threads": sorted(threads)}))


def together(dataset: Path, tmp: Path, count: int, seconds: float, adapt: bool) -> list[dict]:
    procs = [subprocess.Popen([sys.executable, __file__, "--worker", str(dataset), str(tmp / f"run{i}-{adapt}-{count}"),
                               str(seconds), str(int(adapt))], stdout=subprocess.PIPE, text=True)
             for i in range(count)]
    return [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in procs]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--processes", type=int, default=2, help="trainings at once (default: 2)")
    parser.add_argument("--seconds", type=float, default=40.0, help="seconds each training runs (default: 40)")
    parser.add_argument("--json", type=Path, default=Path("bench/results/shared_cpu.json"))
    parser.add_argument("--worker", nargs=4, help=argparse.SUPPRESS)
    args = parser.parse_args()
    keep_freed_memory()  # as the commands do
    if args.worker:
        dataset, run, seconds, adapt = args.worker
        return worker(Path(dataset), Path(run), float(seconds), adapt == "1")

    records = []
    with tempfile.TemporaryDirectory() as tmp:
        dataset = Path(tmp) / "data"
        write_synthetic_dataset(SynthConfig(frames=6, size=256, samples=64), dataset, progress=False)
        for count in (1, args.processes):
            for adapt in (False, True):
                results = together(dataset, Path(tmp), count, args.seconds, adapt)
                records.append({"processes": count, "threads": "free cores" if adapt else "fixed",
                                "seconds_per_step": [round(r["median"], 4) for r in results],
                                "threads_used": sorted({t for r in results for t in r["threads"]})})
                r = records[-1]
                print(f"{count} at once, threads {r['threads']:>10}: {r['seconds_per_step']} s/step "
                      f"(threads used {r['threads_used']})", flush=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"cores": torch.get_num_threads(), "records": records}, indent=2) + "\n")


if __name__ == "__main__":
    main()
