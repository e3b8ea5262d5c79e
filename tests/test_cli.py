"""The command line as a user meets it: clear errors without tracebacks, and a run that survives a kill."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from avatarmav.avatar.config import SynthConfig
from avatarmav.avatar.synth import write_synthetic_dataset

AVATARMAV = [sys.executable, "-m", "avatarmav"]
TINY = ["--preset", "cpu", "--rays", "64", "--samples", "16", "--device", "cpu"]


def run_cli(*args, timeout=120):
    return subprocess.run([*AVATARMAV, *map(str, args)], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cli") / "data"
    write_synthetic_dataset(SynthConfig(frames=12, size=16, samples=32), path, progress=False)
    return path


def assert_user_error(result, *fragments):
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    for fragment in fragments:
        assert fragment in result.stderr


def test_help_explains_every_command():
    result = run_cli("--help")
    assert result.returncode == 0
    for command in ("synth", "preprocess", "train", "eval", "render"):
        assert command in result.stdout
    train_help = run_cli("train", "--help").stdout
    for option in ("--preset", "--motion", "--max-minutes", "--resume", "--iterations"):
        assert option in train_help


def test_train_takes_the_datasets_expression_dim_unless_given(tmp_path):
    data = tmp_path / "data"
    write_synthetic_dataset(SynthConfig(frames=6, size=16, samples=16, expression_dim=6), data, progress=False)
    assert run_cli("train", data, tmp_path / "run", *TINY, "--iterations", 2).returncode == 0
    assert json.loads((tmp_path / "run" / "config.json").read_text())["model"]["expression_dim"] == 6
    assert_user_error(run_cli("train", data, tmp_path / "other", *TINY, "--iterations", 2, "--expression-dim", 32),
                      "the dataset has 6 expression coefficients, the model expects 32 (train --expression-dim)")
    assert not (tmp_path / "other").exists()


def test_synth_writes_a_loadable_dataset_and_refuses_to_overwrite(tmp_path):
    out = tmp_path / "synth"
    result = run_cli("synth", out, "--frames", 4, "--size", 16)
    assert result.returncode == 0, result.stderr
    meta = json.loads((out / "dataset.json").read_text())
    assert len(meta["frames"]) == 4 and meta["width"] == 16
    assert_user_error(run_cli("synth", out, "--frames", 4, "--size", 16), "already exists", "--overwrite")
    assert run_cli("synth", out, "--frames", 3, "--size", 16, "--overwrite").returncode == 0


def test_user_mistakes_get_one_line_errors(tmp_path, tiny_dataset):
    assert_user_error(run_cli("train", tmp_path / "nowhere", tmp_path / "run"), "does not exist")
    not_a_dataset = tmp_path / "empty"
    not_a_dataset.mkdir()
    assert_user_error(run_cli("train", not_a_dataset, tmp_path / "run"), "dataset.json", "not a tracked dataset")
    assert_user_error(run_cli("train", "--resume", tmp_path / "missing-run"), "run folder", "does not exist")
    assert_user_error(run_cli("train", tiny_dataset, tmp_path / "run", "--preset", "gpu"), "invalid choice")
    assert_user_error(run_cli("train", tiny_dataset, tmp_path / "run", "--iterations", "0"),
                      "--iterations 0: Input should be greater than or equal to 1")
    assert_user_error(run_cli("train", tiny_dataset, tmp_path / "run", "--precision", "half"), "invalid choice")
    assert_user_error(run_cli("train", tiny_dataset, tmp_path / "run", "--distortion-weight", "-1"),
                      "--distortion-weight -1.0: Input should be greater than or equal to 0")
    assert_user_error(run_cli("train", tmp_path / "run"), "give a DATASET")


def test_train_survives_a_kill_and_resumes(tmp_path, tiny_dataset):
    run = tmp_path / "run"
    args = [*AVATARMAV, "train", str(tiny_dataset), str(run), *TINY, "--iterations", "400", "--checkpoint-every", "5",
            "--distortion-weight", "0.2"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 90  # killed once it has checkpointed and logged (a busy machine is slow)
        while time.monotonic() < deadline and not (
            (run / "checkpoint.pt").exists() and (run / "metrics.jsonl").exists()
            and (run / "metrics.jsonl").read_text().strip()
        ):
            time.sleep(0.2)
        assert proc.poll() is None, "training ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    killed_at = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert killed_at, "nothing was logged before the kill"

    assert_user_error(run_cli("train", tiny_dataset, run, *TINY), "already holds a run", "--resume")
    assert_user_error(run_cli("train", "--resume", run, "--motion", "sum", "--precision", "float32"),
                      "drop --motion, --precision")
    target = max(killed_at) + 20  # beyond anything done before the kill
    result = run_cli("train", "--resume", run, "--iterations", target, "--device", "cpu", timeout=300)
    assert result.returncode == 0, result.stderr
    assert "resuming" in result.stdout and f"finished {target} iterations" in result.stdout
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(set(steps)) and steps[-1] == target  # no step logged twice
    saved = json.loads((run / "config.json").read_text())["train"]
    assert saved["iterations"] == target and saved["distortion_weight"] == 0.2
