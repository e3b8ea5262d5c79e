"""Helpers shared by the tests of what users share and own (test_safety.py, test_fuzz.py): a tiny trained run,
the command line in this process, and folder snapshots."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from avatarmav.app.cli import main
from avatarmav.avatar.config import ModelConfig, RunConfig, SynthConfig, TrainConfig
from avatarmav.avatar.synth import write_synthetic_dataset
from avatarmav.avatar.train import Trainer

SYNTH = SynthConfig(frames=12, size=16, samples=16, expression_dim=4)
MODEL = ModelConfig(motion="sum", expression_dim=4, appearance_resolution=8, motion_resolution=4,
                    occupancy_resolution=8)
TRAIN = TrainConfig(iterations=20, rays_per_batch=64, samples_per_ray=8, resolution_schedule=((0, 16),),
                    log_every=5, eval_every=10, eval_frames=1, preview_every=10, checkpoint_every=10)


def make_run(root: Path, seed: int = 0) -> tuple[Path, Path]:
    """(dataset, run): a tiny avatar trained for 20 steps, in ``root``."""
    data, run = root / "data", root / "run"
    write_synthetic_dataset(replace(SYNTH, seed=seed), data, progress=False)
    config = RunConfig(dataset=str(data), preset="cpu", model=MODEL, train=TRAIN)
    Trainer.create(data, run, config, torch.device("cpu")).train(progress=False)
    return data, run


def copy_run(pristine: Path, tmp_path: Path) -> tuple[Path, Path]:
    """A fresh copy of :func:`make_run`'s dataset and run (the run's config names the copy's dataset)."""
    shutil.copytree(pristine, tmp_path / "copy")
    data, run = tmp_path / "copy" / "data", tmp_path / "copy" / "run"
    config = json.loads((run / "config.json").read_text())
    config["dataset"] = str(data)
    (run / "config.json").write_text(json.dumps(config))
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    state["config"]["dataset"] = str(data)
    torch.save(state, run / "checkpoint.pt")
    return data, run


def cli(capsys, *args) -> tuple[int, str]:
    code = main([str(a) for a in args])
    return code, capsys.readouterr().err


def assert_refused(result: tuple[int, str], *fragments: str) -> str:
    """Exit code 2 and exactly one error line (progress bars aside), holding every fragment."""
    code, err = result
    assert code == 2, err
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if line.startswith("avatarmav: error: ")]
    assert len(errors) == 1, err
    for fragment in fragments:
        assert fragment in errors[0], errors[0]
    return errors[0]


def snapshot(*folders: Path) -> dict[str, bytes]:
    """Every file under ``folders`` with its bytes: equal snapshots, unchanged folders."""
    return {str(p): p.read_bytes() for folder in folders for p in sorted(Path(folder).rglob("*")) if p.is_file()}


def centred_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Correlation of two ``(N, ...)`` series, each column about its own mean (over the N frames)."""
    return float(np.corrcoef((a - a.mean(0)).ravel(), (b - b.mean(0)).ravel())[0, 1])
