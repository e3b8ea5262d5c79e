"""What users share is untrusted and what they own is theirs (docs/safety.md): each case of issue 16, through
the command line as a user meets it (in this process: ``avatarmav.app.cli.main``), one line and exit code 2."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import MODEL, SYNTH, TRAIN, assert_refused, cli, make_run, snapshot

from avatarmav.app.cli import main
from avatarmav.app.pipeline import Pipeline
from avatarmav.app.report import write_report
from avatarmav.avatar.config import RunConfig, SynthConfig
from avatarmav.avatar.runfolder import read_metrics
from avatarmav.avatar.synth import write_synthetic_dataset
from avatarmav.avatar.train import Trainer
from avatarmav.core import resources
from avatarmav.core.errors import OutputError, RunError
from avatarmav.core.fileio import MARKER_FILE
from avatarmav.core.video import write_video


def commands_reading(run: Path, data: Path, out: Path) -> list[list]:
    """Every command that reads a run folder."""
    return [
        ["eval", run, "--device", "cpu"],
        ["render", run, "--orbit", "--views", 2, "--out", out / "orbit.mp4", "--device", "cpu"],
        ["render", run, "--view", "--out", out / "view.png", "--device", "cpu"],
        ["render", run, "--drive", data, "--out", out / "self.mp4", "--device", "cpu"],
        ["train", "--resume", run, "--device", "cpu"],
        ["train", "--resume", run, "--iterations", 40, "--device", "cpu"],
    ]


# ---------------------------------------------------------------------------------------------- 1. code execution


class Payload:
    def __init__(self, mark: Path):
        self.mark = mark

    def __reduce__(self):
        return os.system, (f"touch {self.mark}",)


def test_a_crafted_checkpoint_runs_nothing_and_every_command_refuses_it(tiny_run, tmp_path, capsys):
    data, run = tiny_run
    mark = tmp_path / "pwned"
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    state["extra"] = Payload(mark)
    torch.save(state, run / "checkpoint.pt")
    before = snapshot(run, data)
    for command in commands_reading(run, data, tmp_path):
        assert_refused(cli(capsys, *command), "holds Python objects other than tensors")
        assert not mark.exists(), command
    assert snapshot(run, data) == before
    assert not list(tmp_path.glob("*.mp4")) and not list(tmp_path.glob("*.png"))


def test_a_face_model_with_pickled_objects_is_refused(tiny_run, tmp_path, capsys):
    data, run = tiny_run
    driver = tmp_path / "driver"
    write_synthetic_dataset(replace(SYNTH, seed=3), driver, progress=False)
    mark = tmp_path / "pwned"
    np.savez(driver / "face_model.npz", neutral=np.array([Payload(mark)], dtype=object), basis=np.zeros(1))
    np.savez(data / "face_model.npz", neutral=np.zeros((478, 3)), basis=np.zeros((4, 478, 3)))
    assert_refused(cli(capsys, "render", run, "--drive", driver, "--out", tmp_path / "x.mp4", "--device", "cpu"),
                   "refused", "face_model.npz")
    assert not mark.exists()
    (driver / "face_model.npz").write_bytes(b"garbage")
    assert_refused(cli(capsys, "render", run, "--drive", driver, "--out", tmp_path / "x.mp4", "--device", "cpu"),
                   "not an .npz file")
    np.savez(driver / "face_model.npz", neutral=np.zeros((10, 3)), basis=np.zeros((4, 10, 3)))
    assert_refused(cli(capsys, "render", run, "--drive", driver, "--out", tmp_path / "x.mp4", "--device", "cpu"),
                   "is not a face model")


# ---------------------------------------------------------------------------------------------- 2. ownership


def test_preprocess_overwrite_keeps_the_video_and_files_it_did_not_make(tmp_path, capsys):
    out = tmp_path / "out"
    write_synthetic_dataset(SYNTH, out, progress=False)  # a dataset avatarmav made
    (out / "clip.mp4").write_bytes(b"the user's video")
    before = snapshot(out)
    assert_refused(cli(capsys, "preprocess", out / "clip.mp4", out, "--overwrite"), "which this command reads")
    (tmp_path / "clip.mp4").write_bytes(b"another video")
    (out / "notes.txt").write_text("mine")
    assert_refused(cli(capsys, "preprocess", tmp_path / "clip.mp4", out, "--overwrite"),
                   "holds files avatarmav did not make", "clip.mp4, notes.txt")
    assert snapshot(out) == {**before, str(out / "notes.txt"): b"mine"}


def test_run_overwrite_keeps_the_video_it_reads(tmp_path, capsys):
    out = tmp_path / "out"
    Pipeline(out, {"video": "earlier"})  # a pipeline folder avatarmav made
    (out / "my.mp4").write_bytes(b"the user's video")
    assert_refused(cli(capsys, "run", out / "my.mp4", out, "--overwrite"), "my.mp4, which this command reads")
    assert (out / "my.mp4").read_bytes() == b"the user's video"


def test_overwrite_refuses_folders_avatarmav_did_not_make(tmp_path, capsys):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "dataset.json").write_text("{}")  # the output of the user's own tracker
    for command in (["synth", mine, "--overwrite"], ["demo", mine, "--overwrite", "--drive", "synthetic"]):
        assert_refused(cli(capsys, *command), "was not made by avatarmav")
    assert (mine / "dataset.json").read_text() == "{}"
    assert_refused(cli(capsys, "run", tmp_path / "missing.mp4", mine, "--overwrite"), "does not exist")
    write_synthetic_dataset(SYNTH, tmp_path / "data", progress=False)
    assert_refused(cli(capsys, "train", tmp_path / "data", mine, "--device", "cpu"), "already exists",
                   "choose a new or an empty folder")
    assert sorted(p.name for p in mine.iterdir()) == ["dataset.json"]


def test_overwrite_replaces_what_avatarmav_made(tmp_path, capsys):
    out = tmp_path / "out"
    assert cli(capsys, "synth", out, "--frames", 3, "--size", 16)[0] == 0
    (out / f".dataset.json.avatarmav-{os.getpid() + 1}-abcd1234.tmp").write_text("a killed writer's leftover")
    assert cli(capsys, "synth", out, "--frames", 4, "--size", 16, "--overwrite")[0] == 0
    assert len(json.loads((out / "dataset.json").read_text())["frames"]) == 4
    assert json.loads((out / MARKER_FILE).read_text())["kind"] == "dataset"


# ---------------------------------------------------------------------------------------------- 3. memory


def test_settings_beyond_the_machine_are_refused_with_the_figures(tiny_run, tmp_path, capsys):
    _, run = tiny_run
    data = tmp_path / "data"  # the command line's model has 32 coefficients
    write_synthetic_dataset(SynthConfig(frames=4, size=16, samples=8), data, progress=False)
    message = assert_refused(cli(capsys, "train", data, tmp_path / "run", "--preset", "cpu", "--samples", 100000,
                                 "--device", "cpu"), "training with 1024 rays x 100000 samples per pass needs about")
    assert "GB of memory; this machine has" in message and "lower --samples or --rays" in message
    assert_refused(cli(capsys, "train", data, tmp_path / "run", "--rays", 10_000_000, "--device", "cpu"),
                   "10000000 rays per iteration is 39062 times the 256 pixels", "beyond 4096")
    assert not (tmp_path / "run").exists()
    before = snapshot(run)
    assert_refused(cli(capsys, "eval", run, "--samples", 10_000_000, "--device", "cpu"),
                   "rendering 16x16 px with 10000000 samples per ray needs about")
    assert snapshot(run) == before and not (run / "eval").exists()
    assert_refused(cli(capsys, "synth", tmp_path / "big", "--size", 100000), "--size 100000", "4096")
    assert_refused(cli(capsys, "synth", tmp_path / "big", "--size", 4096, "--frames", 100000), "of memory")
    assert_refused(cli(capsys, "preprocess", tmp_path / "v.mp4", tmp_path / "big", "--size", 100000), "--size 100000")
    assert not (tmp_path / "big").exists()


# ---------------------------------------------------------------------------------------------- 4. binding


def test_a_checkpoint_of_another_run_is_refused(tiny_run, tmp_path, capsys):
    data, run = tiny_run
    other_data, other_run = make_run(tmp_path / "other", seed=7)
    before = snapshot(run, data)
    shutil.copy(other_run / "checkpoint.pt", run / "checkpoint.pt")
    for command in commands_reading(run, data, tmp_path):
        assert_refused(cli(capsys, *command), "belongs to another run", "dataset")
    # The same settings on the same dataset, another run: its id tells them apart.
    twin = tmp_path / "twin"
    config = RunConfig(dataset=str(data), preset="cpu", model=MODEL, train=replace(TRAIN, iterations=10))
    Trainer.create(data, twin, config, torch.device("cpu")).train(progress=False)
    shutil.copy(twin / "checkpoint.pt", run / "checkpoint.pt")
    assert_refused(cli(capsys, "eval", run, "--device", "cpu"), "belongs to another run", "run_id")
    assert {k: v for k, v in snapshot(run, data).items() if not k.endswith("checkpoint.pt")} == {
        k: v for k, v in before.items() if not k.endswith("checkpoint.pt")}


def test_a_dataset_changed_after_training_is_refused(tiny_run, tmp_path, capsys):
    data, run = tiny_run
    assert cli(capsys, "synth", data, "--frames", 12, "--size", 16, "--seed", 5, "--overwrite")[0] == 0
    for command in commands_reading(run, data, tmp_path):
        assert_refused(cli(capsys, *command), "has changed since run")


# ---------------------------------------------------------------------------------------------- 5. values


def test_values_that_would_poison_training_are_refused(tiny_run, tmp_path, capsys):
    data, run = tiny_run
    meta = json.loads((data / "dataset.json").read_text())
    meta["frames"][3]["expression"][1] = 1e300
    (data / "dataset.json").write_text(json.dumps(meta))
    assert_refused(cli(capsys, "train", data, tmp_path / "run", "--device", "cpu"),
                   "frame 3: expression contains NaN or infinity")
    assert not (tmp_path / "run").exists()
    (tmp_path / "v.mp4").write_bytes(b"x")
    for fov in ("180", "1000", "0.5"):
        assert_refused(cli(capsys, "preprocess", tmp_path / "v.mp4", tmp_path / "out", "--fov", fov),
                       "--fov")
    config = json.loads((run / "config.json").read_text())
    config["preset"] = "gpu"
    (run / "config.json").write_text(json.dumps(config))
    assert_refused(cli(capsys, "eval", run, "--device", "cpu"), "preset = 'gpu'")


@pytest.mark.parametrize("args, message", [
    (["render", "RUN", "--view", "--yaw", "nan", "--out", "x.png"], "must be a finite number"),
    (["render", "RUN", "--orbit", "--pitch", "inf", "--out", "x.mp4"], "must be a finite number"),
    (["train", "DATA", "RUN", "--max-minutes", "inf"], "must be a finite number"),
    (["clip", "x.mp4", "--seconds", "nan"], "must be a finite number"),
])
def test_non_finite_numbers_are_refused_by_the_parser(args, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(args)
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_angles_beyond_a_turn_are_refused(tiny_run, tmp_path, capsys):
    _, run = tiny_run
    assert_refused(cli(capsys, "render", run, "--view", "--yaw", 400, "--out", tmp_path / "x.png"),
                   "--yaw 400.0: Input should be less than or equal to 180")


def test_a_loss_that_becomes_nan_stops_training_with_a_usable_checkpoint(pristine, tmp_path, monkeypatch, capsys):
    data = pristine / "data"
    config = RunConfig(dataset=str(data), preset="cpu", model=MODEL, train=replace(TRAIN, checkpoint_every=5))
    trainer = Trainer.create(data, tmp_path / "run", config, torch.device("cpu"))
    original = Trainer.train_step

    def poisoned(self):
        if self.step == 12:
            with torch.no_grad():  # as a diverging optimisation would leave it
                self.model.appearance.fill_(float("nan"))
        return original(self)

    monkeypatch.setattr(Trainer, "train_step", poisoned)
    with pytest.raises(RunError, match="the loss became nan at step 13: training stopped .checkpoint.pt holds step 10"):
        trainer.train(progress=False)
    monkeypatch.undo()
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    parameters = [t for t in state["model"].values() if t.is_floating_point()]
    assert state["step"] == 10 and all(torch.isfinite(t).all() for t in parameters)
    code, _ = cli(capsys, "eval", tmp_path / "run", "--device", "cpu")
    assert code == 0 and json.loads((tmp_path / "run" / "eval" / "summary.json").read_text())["step"] == 10


# ---------------------------------------------------------------------------------------------- 6. one line


def test_a_read_only_output_is_found_before_the_work(tiny_run, locked_folder, tmp_path, capsys):
    data, run = tiny_run
    locked = locked_folder
    (tmp_path / "v.mp4").write_bytes(b"x")
    for command in (["synth", locked / "out"], ["preprocess", tmp_path / "v.mp4", locked / "out"],
                    ["train", data, locked / "run", "--device", "cpu"],
                    ["render", run, "--orbit", "--out", locked / "orbit.mp4", "--device", "cpu"],
                    ["report", run, "--out", locked / "report.html"]):
        assert_refused(cli(capsys, *command), f"cannot write to {locked}")


def test_a_full_disk_is_found_before_the_work(tmp_path, monkeypatch, capsys):
    data = tmp_path / "data"
    write_synthetic_dataset(SynthConfig(frames=4, size=16, samples=8), data, progress=False)
    usage = shutil.disk_usage(tmp_path)._replace(free=1000)
    monkeypatch.setattr(resources.shutil, "disk_usage", lambda path: usage)
    assert_refused(cli(capsys, "synth", tmp_path / "out"), "needs about", "1.0 kB are free")
    assert_refused(cli(capsys, "train", data, tmp_path / "run", "--device", "cpu"), "the run folder needs about")
    assert not (tmp_path / "out").exists() and not (tmp_path / "run").exists()


def test_a_disk_that_fills_during_the_work_is_one_line(tmp_path, monkeypatch, capsys):
    def full(*args, **kwargs):
        raise OSError(28, "No space left on device", str(tmp_path / "out"))

    monkeypatch.setattr("avatarmav.core.dataset.TrackedDataset.write_into", full)
    assert_refused(cli(capsys, "synth", tmp_path / "out", "--frames", 3, "--size", 16), "No space left on device")
    assert list(tmp_path.iterdir()) == []  # nothing half-written left


def test_mistakes_of_every_kind_are_one_line(tiny_run, tmp_path, capsys):
    data, run = tiny_run
    (tmp_path / "file").write_text("mine")
    (tmp_path / "v.mp4").write_bytes(b"x")
    assert_refused(cli(capsys, "synth", tmp_path / "file", "--overwrite"), "is a file")
    assert_refused(cli(capsys, "preprocess", tmp_path / "v.mp4", tmp_path / "file", "--overwrite"), "is a file")
    assert_refused(cli(capsys, "eval", run, "--device", "tpu"), "--device must be cpu, cuda, cuda:N or auto")
    assert_refused(cli(capsys, "train", data, tmp_path / "r", "--device", "cuda:x"), "--device must be")
    for command in (["eval", tmp_path / "file"], ["render", tmp_path / "file", "--orbit", "--out", tmp_path / "o.mp4"],
                    ["train", "--resume", tmp_path / "file"], ["report", tmp_path / "file"]):
        assert_refused(cli(capsys, *command), "file")
    assert_refused(cli(capsys, "render", run, "--orbit", "--out", tmp_path, "--device", "cpu"), "must be a .mp4")
    (tmp_path / "dir.mp4").mkdir()
    assert_refused(cli(capsys, "render", run, "--orbit", "--out", tmp_path / "dir.mp4", "--device", "cpu"),
                   "is a folder")
    out = tmp_path / "pipe"
    Pipeline(out, {"video": str((tmp_path / "v.mp4").resolve())})
    (out / "pipeline.json").write_text('{"settings": {}, "stages": {"train": {"seconds": "long"}}}')
    assert_refused(cli(capsys, "run", tmp_path / "v.mp4", out), "pipeline.json is not valid")
    (out / "pipeline.json").write_text("{")
    assert_refused(cli(capsys, "run", tmp_path / "v.mp4", out), "pipeline.json is not valid")


# ---------------------------------------------------------------------------------------------- 7. state


def test_ctrl_c_during_the_last_evaluation_keeps_its_metrics_line(pristine, tmp_path, monkeypatch):
    data = pristine / "data"
    config = RunConfig(dataset=str(data), preset="cpu", model=MODEL, train=TRAIN)
    trainer = Trainer.create(data, tmp_path / "run", config, torch.device("cpu"))
    original = trainer.monitor.evaluate

    def interrupted(*args, **kwargs):
        if trainer.step == TRAIN.iterations:
            raise KeyboardInterrupt
        return original(*args, **kwargs)

    monkeypatch.setattr(trainer.monitor, "evaluate", interrupted)
    assert trainer.train(progress=False) == "interrupted"
    assert read_metrics(tmp_path / "run")[-1]["step"] == 15  # the last step's line is not written yet
    monkeypatch.undo()
    resumed = Trainer.resume(tmp_path / "run", torch.device("cpu"))
    assert resumed.step == TRAIN.iterations
    assert resumed.train(progress=False) == "done"
    records = read_metrics(tmp_path / "run")
    assert [r["step"] for r in records] == [5, 10, 15, 20] and "eval_psnr" in records[-1]
    assert (tmp_path / "run" / "previews" / "step_000020.png").exists()


def test_a_refused_resume_leaves_the_run_as_it_was(tiny_run, capsys):
    data, run = tiny_run
    before = snapshot(run)
    assert_refused(cli(capsys, "train", "--resume", run, "--iterations", 15, "--device", "cpu"),
                   "--iterations 15 is not more than the 20 steps")
    assert_refused(cli(capsys, "train", "--resume", run, "--iterations", 20, "--device", "cpu"), "not more than")
    (data / "frames" / "000002.png").write_bytes(b"damaged")
    assert_refused(cli(capsys, "train", "--resume", run, "--iterations", 40, "--device", "cpu"), "cannot read image")
    assert snapshot(run) == before


def test_a_killed_runs_leftovers_are_cleaned_up(tiny_run, tmp_path, capsys):
    data, run = tiny_run
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    leftovers = [run / f".checkpoint.pt.avatarmav-{proc.pid}-abcd1234.tmp",
                 data.parent / f".data2.avatarmav-{proc.pid}-abcd1234.partial"]
    leftovers[0].write_bytes(b"x" * 10000)
    (leftovers[1] / "frames").mkdir(parents=True)
    (leftovers[1] / MARKER_FILE).write_text('{"made_by": "avatarmav", "kind": "dataset"}')
    assert cli(capsys, "train", "--resume", run, "--iterations", 25, "--device", "cpu")[0] == 0
    assert not leftovers[0].exists()
    assert cli(capsys, "synth", data.parent / "data2", "--frames", 2, "--size", 16)[0] == 0
    assert not leftovers[1].exists()


# ---------------------------------------------------------------------------------------------- 8. the report


def test_the_reports_embedded_data_survives_script_like_text(tiny_run, tmp_path):
    data, run = tiny_run
    strange = tmp_path / "a<!--<script>b</script>"
    shutil.copytree(run, strange)
    write_video(strange / "renders" / "x.mp4", [np.zeros((16, 16, 3), np.uint8)], 5.0)
    (strange / "renders" / "index.json").write_text(json.dumps({"x.mp4": {"caption": "<!--<script>", "frames": 1,
                                                                          "ms_per_frame": 1.0}}))
    page = write_report(strange).read_text()
    start = page.index('<script type="application/json" id="report-data">') + len(
        '<script type="application/json" id="report-data">')
    embedded = page[start:page.index("</script>", start)]
    assert "<" not in embedded
    data_back = json.loads(embedded)
    assert data_back["run"] == str(strange.resolve()) and data_back["videos"][0]["caption"] == "<!--<script>"
    assert "<figcaption>&lt;!--&lt;script&gt;</figcaption>" in page
    assert page.endswith("</script></body></html>\n")


def test_damaged_parts_of_a_run_are_shown_as_such_in_the_report(tiny_run, capsys):
    data, run = tiny_run
    (run / "eval").mkdir()
    (run / "eval" / "summary.json").write_text('{"psnr": "high"}')
    (run / "eval" / "frames.csv").write_text("frame,psnr\n0,abc\n")
    (data / "report.json").write_text("[")
    assert cli(capsys, "report", run)[0] == 0
    page = (run / "report.html").read_text()
    for problem in ("summary.json is not valid: psnr = &#x27;high&#x27;", "frames.csv is damaged", "report.json is not"):
        assert problem in page
    assert "not evaluated yet" in page  # the section the damaged summary would have filled


def test_a_pipeline_folder_killed_before_its_first_record_continues(tmp_path):
    out = tmp_path / "out"
    Pipeline(out, {"video": "v.mp4"})
    (out / "pipeline.json").unlink()  # as a kill between the marker and the first record leaves it
    assert Pipeline(out, {"video": "v.mp4"}).state == {"settings": {"video": "v.mp4"}, "stages": {}}
    (tmp_path / "target").mkdir()
    (tmp_path / "target" / "mine.txt").write_text("mine")
    (tmp_path / "link").symlink_to(tmp_path / "target")
    with pytest.raises(OutputError, match="symbolic link"):
        Pipeline(tmp_path / "link", {"video": "v.mp4"})
    assert sorted(p.name for p in (tmp_path / "target").iterdir()) == ["mine.txt"]
