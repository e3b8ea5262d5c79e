"""The one-command paths: ``avatarmav demo`` (shortened), ``avatarmav run``, ``avatarmav report``."""

from __future__ import annotations

import contextlib
import html
import io
import json
import re
import shutil
from dataclasses import asdict
from html.parser import HTMLParser
from pathlib import Path

import pytest

from avatarmav.app import pipeline
from avatarmav.app.cli import main
from avatarmav.app.config import DemoConfig, PipelineConfig
from avatarmav.app.pipeline import STATE_FILE, find_shared_video
from avatarmav.app.report import write_report
from avatarmav.avatar.runfolder import read_metrics
from avatarmav.avatar.train import Trainer
from avatarmav.core.errors import AvatarMavError
from avatarmav.core.video import probe_video
from avatarmav.use.evalfiles import registered_text, within_text

# The shortened demo: a 2 s clip, 64 px crops, 30 iterations of 128 rays, 32 px videos.
TINY = ["--seconds", "2", "--size", "64", "--iterations", "30", "--rays", "128", "--render-resolution", "32",
        "--orbit-views", "4", "--self-frames", "4", "--drive-frames", "20", "--drive", "synthetic"]
INTERRUPT_AT = 12


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> dict:
    """The shortened demo, interrupted (Ctrl-C) during training at step 12 and then continued by the same
    command; returns the folder and what each call printed and returned."""
    out = tmp_path_factory.mktemp("demo") / "demo"
    step = Trainer.train_step

    def interrupting(self):
        if self.step == INTERRUPT_AT:
            raise KeyboardInterrupt
        return step(self)

    Trainer.train_step = interrupting
    try:
        first = main(["demo", str(out), *TINY])
    finally:
        Trainer.train_step = step
    state_after_first = json.loads((out / STATE_FILE).read_text())
    second = main(["demo", str(out), *TINY])
    state_after_second = json.loads((out / STATE_FILE).read_text())
    with contextlib.redirect_stdout(io.StringIO()) as printed:
        third = main(["demo", str(out), *TINY])  # everything finished: all stages skipped
    return {"out": out, "codes": (first, second, third), "first": state_after_first,
            "second": state_after_second, "third": json.loads((out / STATE_FILE).read_text()),
            "printed": printed.getvalue()}


def report_data(path: Path) -> dict:
    match = re.search(r'<script type="application/json" id="report-data">(.*?)</script>', path.read_text(), re.S)
    return json.loads(match.group(1).replace("<\\/", "</"))


def test_an_interrupted_demo_continues_where_it_stopped(demo):
    assert demo["codes"] == (130, 0, 0)  # the interruption is a clean stop with the shell's Ctrl-C status
    assert list(demo["first"]["stages"]) == ["make the clip", "make the driver clip", "preprocess",
                                             "preprocess driver"]
    metrics = read_metrics(demo["out"] / "run")
    steps = [m["step"] for m in metrics]
    assert steps == sorted(set(steps)) and steps[-1] == 30  # continued, no step logged twice
    stages = demo["second"]["stages"]
    assert stages["train"]["result"]["steps"] == 30
    for name in demo["first"]["stages"]:  # finished stages were not redone
        assert stages[name] == demo["first"]["stages"][name]
    assert demo["third"] == demo["second"]


def test_the_demo_writes_every_file(demo):
    out = demo["out"]
    assert probe_video(out / "input.mp4").frame_count == 50
    assert probe_video(out / "driver.mp4").frame_count == 20
    for name in ("dataset.json", "report.json", "contact_sheet.png", "overlay.mp4", "face_model.npz"):
        assert (out / "data" / name).is_file()
    run = out / "run"
    for name in ("checkpoint.pt", "config.json", "eval/summary.json", "eval/frames.csv", "eval/comparison.png",
                 "eval/side_by_side.png"):
        assert (run / name).is_file()
    frames = {name: probe_video(run / "renders" / name).frame_count for name in ("self.mp4", "orbit.mp4",
                                                                                 "driven.mp4")}
    assert frames == {"self.mp4": 4, "orbit.mp4": 4, "driven.mp4": 20}
    assert (out / "report.html").is_file()


def test_the_last_lines_say_what_the_clip_shows_too_little_of(demo):
    advice = json.loads((demo["out"] / "data" / "report.json").read_text())["coverage"]["advice"]
    assert "1.7 s to learn from" in advice[0]  # 2 s, less the held-out 15 %
    lines = demo["printed"].strip().splitlines()
    assert lines[-len(advice) - 1].startswith("PSNR ") and lines[-len(advice):] == [f"note: {a}" for a in advice]
    page = (demo["out"] / "report.html").read_text()
    assert page.index("What the clip shows too little of") < page.index("<h2>")
    assert all(html.escape(line) in page for line in advice)


def test_the_demo_clip_has_a_face_in_every_frame(demo):
    report = json.loads((demo["out"] / "data" / "report.json").read_text())
    assert report["frames_in"] == report["frames_kept"] == 50 and report["dropped"] == []
    assert report["reprojection_px"]["median"] < 1.0


def test_the_report_shows_the_real_numbers(demo):
    out = demo["out"]
    data = report_data(out / "report.html")
    summary = json.loads((out / "run" / "eval" / "summary.json").read_text())
    assert data["eval"] == summary
    page = (out / "report.html").read_text()
    assert f"{summary['psnr']:.2f} dB" in page and f"{summary['ssim']:.4f}" in page
    within = summary["within_training"]
    assert html.escape(within_text(within, summary["frames"])) in page
    assert html.escape(registered_text(summary["registered"])) in page
    assert f"{summary['frames']} held-out frames ({within['frames']} of them like the training frames'" in demo["printed"]
    metrics = read_metrics(out / "run")
    assert [c["psnr"] for c in data["training"]["curve"]] == [m["psnr"] for m in metrics]
    assert [c["time_s"] for c in data["training"]["curve"]] == [m["time_s"] for m in metrics]
    assert data["training"]["held_out"][-1]["psnr"] == metrics[-1]["eval_psnr"]
    stages = demo["second"]["stages"]
    assert data["stages"] == {name: record["seconds"] for name, record in stages.items()}
    assert all(seconds > 0 for seconds in data["stages"].values())
    assert f"{sum(data['stages'].values()):.1f} s" in page
    assert 8 < summary["psnr"] < 60 and 0 < summary["ssim"] <= 1  # a real score of a real (short) training


def test_the_report_embeds_its_images_and_videos(demo):
    page = (demo["out"] / "report.html").read_text()
    assert page.count('src="data:video/mp4;base64,') == 4  # overlay, self, orbit, driven
    assert page.count('src="data:image/png;base64,') == 3  # contact sheet, side by side, comparison grid
    side = json.loads((demo["out"] / "run" / "eval" / "summary.json").read_text())["side_by_side"]
    assert (f"Held-out frame {side['frame']} (the median PSNR, {side['psnr']:.2f} dB)" in page
            and '<div class="full"><img alt="side by side"' in page)
    assert f"registered to its matte (the head moved {side['registered_shift_px']:.1f} px" in page
    assert page.count('src="data:image/jpeg;base64,') == 12  # input and matted stills
    assert "<svg" in page  # the training curve
    arkit = page.index("What the face does: ARKit blendshapes")  # and the dataset's blendshapes over time
    assert all(name in page[arkit:arkit + 200_000] for name in ("eyeBlinkLeft", "jawOpen", "mouthSmileRight"))
    assert not re.search(r'src="(?!data:)', page)  # nothing refers to a file beside the page

    class Checker(HTMLParser):
        def __init__(self):
            super().__init__()
            self.stack = []

        def handle_starttag(self, tag, attrs):
            if tag not in ("meta", "img", "br", "path", "use", "stop", "rect", "circle", "line", "polyline"):
                self.stack.append(tag)

        def handle_endtag(self, tag):
            if self.stack and self.stack[-1] == tag:
                self.stack.pop()

    checker = Checker()
    checker.feed(page)
    assert checker.stack == []


def test_report_command_writes_the_same_report_for_the_run(demo, tmp_path, capsys):
    out = tmp_path / "again.html"
    assert main(["report", str(demo["out"] / "run"), "--out", str(out)]) == 0
    assert report_data(out) == report_data(demo["out"] / "report.html")


def test_report_of_an_unevaluated_run_says_how_to_evaluate(demo, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(demo["out"] / "run", run, ignore=shutil.ignore_patterns("eval", "renders"))
    path = write_report(run)
    assert path == run / "report.html"
    page = path.read_text()
    assert "not evaluated yet" in page and "no rendered videos" in page
    assert report_data(path)["stages"] is None  # this copy was not made by a pipeline


def test_the_same_out_with_other_settings_is_refused(demo, capsys):
    assert main(["demo", str(demo["out"]), *TINY[:-2], "--drive", "synthetic", "--seed", "1"]) == 2
    assert "other settings" in capsys.readouterr().err


def test_an_out_folder_of_an_earlier_version_continues(tmp_path, capsys):
    """pipeline.json written when PipelineConfig's rays_per_batch was named rays (config.RENAMED_FIELDS)."""
    for settings in ({"pipeline": asdict(PipelineConfig())}, {"demo": asdict(DemoConfig()), "driver": "synthetic"}):
        out = tmp_path / str(len(settings))
        pipeline.Pipeline(out, settings)
        state = json.loads((out / STATE_FILE).read_text())
        earlier = state["settings"].get("demo", state["settings"])["pipeline"]
        earlier["rays"] = earlier.pop("rays_per_batch")
        (out / STATE_FILE).write_text(json.dumps(state))
        pipeline.Pipeline(out, settings)
        assert "continuing in" in capsys.readouterr().out


def test_the_renders_index_is_extended_and_read_by_its_schema(tmp_path):
    (tmp_path / "renders").mkdir()
    pipeline._record_render(tmp_path, "self.mp4", "the avatar", {"frames": 3, "ms_per_frame": 2.0})
    pipeline._record_render(tmp_path, "orbit.mp4", "an orbit", {"frames": 4, "ms_per_frame": None})
    index = json.loads((tmp_path / "renders" / "index.json").read_text())
    assert index == {"self.mp4": {"caption": "the avatar", "frames": 3, "ms_per_frame": 2.0},
                     "orbit.mp4": {"caption": "an orbit", "frames": 4, "ms_per_frame": None}}
    index["self.mp4"]["frames"] = "three"
    (tmp_path / "renders" / "index.json").write_text(json.dumps(index))
    with pytest.raises(AvatarMavError, match=r"index.json is not valid: self.mp4.frames"):
        pipeline._record_render(tmp_path, "driven.mp4", "driven", {"frames": 1, "ms_per_frame": 1.0})


def test_report_and_run_reject_bad_input_with_one_line(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    assert "not a run folder" in capsys.readouterr().err
    assert main(["run", str(tmp_path / "missing.mp4"), str(tmp_path / "out")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    video = tmp_path / "v.mp4"
    video.write_bytes(b"not a video")
    assert main(["run", str(video), str(tmp_path / "mine")]) == 2
    assert "not made by avatarmav" in capsys.readouterr().err
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


def test_find_shared_video_prefers_a_talking_head(tmp_path):
    assert find_shared_video((tmp_path,)) is None
    videos = tmp_path / pipeline.SHARED_VIDEOS
    videos.mkdir(parents=True)
    (videos / "a.mp4").write_bytes(b"x")
    assert find_shared_video((tmp_path,)) == (videos / "a.mp4").resolve()
    (videos / pipeline.PREFERRED_DRIVER).write_bytes(b"x")
    assert find_shared_video((tmp_path,)) == (videos / pipeline.PREFERRED_DRIVER).resolve()
