"""``avatarmav batch`` (app/batch.py) on a local Ray, and the CPU share of a training (core/resources.py)."""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from avatarmav.app.batch import (
    COLUMNS,
    LogLines,
    Scheduler,
    check_reachable,
    collect_videos,
    connected,
    mean_row,
    open_batch,
    run_batch,
    subject_names,
    training_slots,
)
from avatarmav.app.config import BatchConfig, PipelineConfig
from avatarmav.app.report import render_batch_html
from avatarmav.avatar.runfolder import read_metrics
from avatarmav.core.errors import AvatarMavError
from avatarmav.core.resources import CpuShare

VIDEOS = Path(__file__).resolve().parents[2] / "shared" / "data" / "videos"
CLIPS = ("mt_wojtek.mp4", "lp_d3.mp4", "mt_duda.mp4")
# A few frames and iterations each; 60 iterations, so that a training runs long enough to be killed in the middle.
TINY = PipelineConfig(size=64, max_frames=12, iterations=60, rays_per_batch=128, render_resolution=32, orbit_views=2,
                      self_frames=2, device="cpu")
KILLED = "lp_d3"  # the subject whose training worker is killed once


def ray_workers(title: str) -> list[int]:
    """The pids of the processes whose command line is Ray's title for a task named ``title``."""
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            continue
        if cmdline.replace(b"\0", b" ").strip() == f"ray::{title}".encode():
            found.append(int(pid))
    return found


def kill_during_training(out: Path, subject: str, killed: list[int], stop: threading.Event) -> None:
    """SIGKILL the Ray worker training ``subject`` once it has logged a step (its run's metrics.jsonl)."""
    metrics = out / subject / "run" / "metrics.jsonl"
    while not stop.is_set():
        if metrics.is_file() and metrics.read_text().strip():
            for pid in ray_workers(f"avatarmav train {subject}"):
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
            if killed:
                return
        time.sleep(0.2)


@pytest.fixture(scope="module")
def batch(tmp_path_factory) -> dict:
    """Three shared clips and a broken file through one batch, one training worker killed midway; then the same
    command again."""
    if not VIDEOS.is_dir():
        pytest.skip("../shared/data/videos not present")
    tmp = tmp_path_factory.mktemp("batch")
    broken = tmp / "broken.mp4"
    broken.write_bytes(b"not a video at all" * 100)
    listing = tmp / "videos.txt"
    listing.write_text("# the clips\n" + "".join(f"{VIDEOS / name}\n" for name in CLIPS) + "broken.mp4\n")
    out = tmp / "out"
    cfg = BatchConfig(pipeline=TINY, dashboard=False)
    killed, stop = [], threading.Event()
    killer = threading.Thread(target=kill_during_training, args=(out, KILLED, killed, stop), daemon=True)
    killer.start()
    try:
        first = run_batch([listing], out, cfg, progress=False)
    finally:
        stop.set()
    states = {name: (out / name / "pipeline.json").read_text() for name in ("mt_wojtek", "lp_d3", "mt_duda")}
    second = run_batch([listing], out, cfg, progress=False)
    return {"out": out, "first": first, "second": second, "killed": killed, "states": states}


def test_the_table_has_a_row_per_subject_with_its_own_eval_numbers(batch):
    out, data = batch["out"], batch["first"]
    rows = {row["subject"]: row for row in data["subjects"]}
    assert list(rows) == ["mt_wojtek", "lp_d3", "mt_duda", "broken"]
    for name in ("mt_wojtek", "lp_d3", "mt_duda"):
        summary = json.loads((out / name / "run" / "eval" / "summary.json").read_text())
        state = json.loads((out / name / "pipeline.json").read_text())
        row = rows[name]
        assert row["status"] == "done" and row["error"] is None
        assert (row["psnr"], row["ssim"], row["eye_corr"]) == (summary["psnr"], summary["ssim"], summary["eye_corr"])
        assert row["registered_psnr"] == summary["registered"]["psnr"]
        assert row["frames"] == 12 and row["steps"] == 60
        assert row["seconds_train"] == state["stages"]["train"]["seconds"]
    mean = data["mean"]
    assert mean["psnr"] == pytest.approx(sum(rows[n]["psnr"] for n in ("mt_wojtek", "lp_d3", "mt_duda")) / 3)
    assert mean["status"] == "3 of 4 done"
    with open(out / "summary.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert [r["subject"] for r in table] == ["mt_wojtek", "lp_d3", "mt_duda", "broken", "mean"]
    assert float(table[0]["psnr"]) == rows["mt_wojtek"]["psnr"]
    assert json.loads((out / "summary.json").read_text()) == data
    page = (out / "report.html").read_text()
    for name in ("mt_wojtek", "lp_d3", "mt_duda"):
        assert f'href="{name}/report.html"' in page and (out / name / "report.html").is_file()
        assert f"{rows[name]['psnr']:.2f}" in page


def test_a_broken_video_gets_its_error_in_its_row(batch):
    row = next(r for r in batch["first"]["subjects"] if r["subject"] == "broken")
    assert row["status"] == "error" and row["psnr"] is None
    assert "broken.mp4" in row["error"] and "\n" not in row["error"] and "Traceback" not in row["error"]


def test_a_killed_training_worker_is_retried_and_the_subject_completes(batch):
    assert batch["killed"], "the training worker was not found to kill"
    out = batch["out"]
    steps = [m["step"] for m in read_metrics(out / KILLED / "run")]
    assert steps == sorted(set(steps)) and steps[-1] == 60  # continued, no step logged twice
    log = (out / "logs" / f"{KILLED}.log").read_text()
    assert log.count("== training, eval, renders") == 2  # the task ran again after the kill
    assert "\r" not in log  # progress bars as their last state


def test_the_same_command_again_redoes_nothing(batch):
    out = batch["out"]
    for name, state in batch["states"].items():
        assert (out / name / "pipeline.json").read_text() == state
    first, second = batch["first"], batch["second"]
    assert [r for r in second["subjects"] if r["subject"] != "broken"] == \
        [r for r in first["subjects"] if r["subject"] != "broken"]
    assert next(r for r in second["subjects"] if r["subject"] == "broken")["status"] == "error"  # tried again


def test_videos_come_from_files_folders_and_lists(tmp_path):
    for name in ("b.mp4", "a.MOV", "notes.txt"):
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "more").mkdir()
    (tmp_path / "more" / "c.webm").write_bytes(b"x")
    (tmp_path / "list.txt").write_text("more/c.webm\n\n  # nothing\nb.mp4  # again\n")
    videos = collect_videos([tmp_path, tmp_path / "list.txt"])
    assert [v.name for v in videos] == ["a.MOV", "b.mp4", "c.webm"]  # the folder's videos by name, no repeats
    with pytest.raises(AvatarMavError, match="no such video: .*gone.mp4"):
        collect_videos([tmp_path / "b.mp4", tmp_path / "gone.mp4"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(AvatarMavError, match="holds no video"):
        collect_videos([tmp_path / "empty"])


def test_subject_names_are_safe_unique_and_kept(tmp_path):
    videos = [tmp_path / "x" / "clip.mp4", tmp_path / "y" / "clip.mp4", tmp_path / "my video (1).mov",
              tmp_path / "logs.mp4", tmp_path / "report.html.mp4"]
    names = subject_names(videos, {})
    assert list(names) == ["clip", "clip-2", "my_video_1", "logs-2", "report.html-2"]  # not OUT's own names
    again = subject_names(list(reversed(videos)), {k: str(v) for k, v in names.items()})
    assert again == names


def test_training_slots_leave_room_for_preprocessing_and_pack_gpus():
    node = lambda cpus, gpus=0, alive=True: {"Alive": alive, "Resources": {"CPU": cpus, "GPU": gpus}}  # noqa: E731
    assert training_slots([node(2)], train_cpus=1, train_gpus=0, prepare_cpus=1) == 1  # this machine
    assert training_slots([node(16)], train_cpus=4, train_gpus=0, prepare_cpus=1) == 3
    assert training_slots([node(16, 1)], train_cpus=2, train_gpus=0.25, prepare_cpus=1) == 4
    assert training_slots([node(16, 2), node(8, 1), node(64, 0, alive=False)], 2, 1, 1) == 3


def test_log_lines_keep_a_progress_bars_last_state(tmp_path):
    with open(tmp_path / "log", "w") as file:
        lines = LogLines(file)
        lines.write("training:  10%\rtraining:  50%")
        lines.write("\rtraining: 100%\nnext line\n")
    assert (tmp_path / "log").read_text() == "training: 100%\nnext line\n"


# ---------------------------------------------------------------------------------------------- CPU share
def test_the_cpu_share_follows_the_cores_the_others_keep_busy():
    threads, clock = torch.get_num_threads(), {"busy": 0.0}

    def busy_seconds():  # the machine's CPU time: this process's and, per poll, ``others`` cores' worth more
        return clock["busy"] + time.process_time()

    share = CpuShare(max_threads=4, interval_s=0.0, busy_seconds=busy_seconds)
    share.cores = 4
    seen = []
    try:
        for others in (0.0, 1.0, 3.0, 0.2, 8.0):
            start = time.monotonic()
            time.sleep(0.05)
            clock["busy"] += others * (time.monotonic() - start)
            seen.append(share.poll())
    finally:
        share.restore()
    assert seen == [4, 3, 1, 4, 1]
    assert torch.get_num_threads() == threads


def test_a_busy_process_beside_keeps_a_core_busy():
    share = CpuShare(interval_s=3600)
    if share.others() is None:
        pytest.skip("no /proc/stat here")
    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.3)
        share._mark()
        time.sleep(1.5)
        others = share.others()
    finally:
        spinner.kill()
    assert others >= 0.7  # a core's worth (more where the machine is busy besides)


def test_a_worker_that_died_on_every_try_is_reported_in_one_line():
    import ray

    class Gone:  # a Ray whose task's worker died on every try
        exceptions = ray.exceptions

        @staticmethod
        def get(ref):
            raise ray.exceptions.WorkerCrashedError()

    scheduler = Scheduler.__new__(Scheduler)
    scheduler.ray, scheduler.cfg = Gone, BatchConfig(retries=2)
    error = scheduler._outcome(None)
    assert error.startswith("its worker died (killed, or out of memory) 3 times: ") and "\n" not in error


def test_the_batch_page_escapes_what_it_shows(tmp_path):
    row = dict.fromkeys(COLUMNS)
    row.update(subject="a", video="<b>.mp4", status="error", error="<script>alert(1)</script> is not a video")
    page = render_batch_html({"subjects": [row], "mean": mean_row([row]), "columns": list(COLUMNS)}, tmp_path)
    assert "<script>alert" not in page and "&lt;script&gt;alert(1)&lt;/script&gt;" in page


def test_a_batch_folder_continues_only_with_its_own_settings(tmp_path):
    video = tmp_path / "clip.mp4"
    video.write_bytes(b"x")
    out = tmp_path / "out"
    assert open_batch(out, BatchConfig(pipeline=TINY), [video], overwrite=False) == {"clip": video}
    assert open_batch(out, BatchConfig(pipeline=TINY), [video], overwrite=False) == {"clip": video}
    with pytest.raises(AvatarMavError, match=r"other settings \(changed: iterations\)"):
        open_batch(out, BatchConfig(pipeline=replace(TINY, iterations=61)), [video], overwrite=False)
    (out / "batch.json").write_text('{"pipeline": {}, "subjects": {"clip": 3}}')
    with pytest.raises(AvatarMavError, match="batch.json"):
        open_batch(out, BatchConfig(pipeline=TINY), [video], overwrite=False)
    assert open_batch(out, BatchConfig(pipeline=TINY), [video], overwrite=True) == {"clip": video}
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    with pytest.raises(AvatarMavError, match="not made by avatarmav batch"):
        open_batch(mine, BatchConfig(pipeline=TINY), [video], overwrite=False)
    assert (mine / "notes.txt").read_text() == "mine"


def test_a_batch_folder_of_an_earlier_version_continues(tmp_path):
    """batch.json written when PipelineConfig's rays_per_batch was named rays (config.RENAMED_FIELDS)."""
    video = tmp_path / "clip.mp4"
    video.write_bytes(b"x")
    out = tmp_path / "out"
    open_batch(out, BatchConfig(pipeline=TINY), [video], overwrite=False)
    state = json.loads((out / "batch.json").read_text())
    state["pipeline"]["rays"] = state["pipeline"].pop("rays_per_batch")
    (out / "batch.json").write_text(json.dumps(state))
    assert open_batch(out, BatchConfig(pipeline=TINY), [video], overwrite=False) == {"clip": video}
    with pytest.raises(AvatarMavError, match=r"other settings \(changed: rays_per_batch\)"):
        open_batch(out, BatchConfig(pipeline=replace(TINY, rays_per_batch=64)), [video], overwrite=False)


def test_without_ray_the_batch_says_how_to_get_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray fails, as where the extra is not installed
    with pytest.raises(AvatarMavError, match=r"pip install -e '\.\[batch\]'"):
        with connected(BatchConfig()):
            pass


def test_an_address_where_no_cluster_answers_is_refused_at_once():
    with socket.socket() as probe:  # a port that was free a moment ago: nothing listens there
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    start = time.monotonic()
    with pytest.raises(AvatarMavError, match=f"no Ray cluster answers at 127.0.0.1:{port}"):
        check_reachable(f"127.0.0.1:{port}")
    assert time.monotonic() - start < 10
    check_reachable("auto")  # Ray's own forms are Ray's
