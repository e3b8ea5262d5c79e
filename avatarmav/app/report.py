"""``avatarmav report RUN``: one self-contained HTML page about a run (docs/pipeline.md).

It reads only the files the stages write (docs/): the run's ``config.json`` and ``metrics.jsonl``,
``eval/summary.json``, ``eval/frames.csv`` and ``eval/comparison.png``, ``renders/*.mp4`` (captions from
``renders/index.json``), the dataset and, when it came from ``avatarmav preprocess``, its ``report.json``,
``contact_sheet.png``, ``overlay.mp4`` and source video, and the stage timings of ``pipeline.json`` when a
pipeline made the run (gathered by reportdata.py; the plots are reportplots.py's). Missing parts are reported as
missing, with the command that makes them.

Images and videos are embedded as data URIs, so the page can be mailed or moved alone. The numbers shown are
also embedded as JSON (``<script id="report-data">``) for tools and tests. The page's HTML is the jinja2 templates
in templates/ (report.html.j2, and batch.html.j2 for ``avatarmav batch``'s page, both in page.html.j2's frame),
which escape every value they print; this module computes what they show: the values, the data URIs, the plots.
"""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path
from urllib.parse import quote

import numpy as np
from jinja2 import Environment, PackageLoader, StrictUndefined
from markupsafe import Markup
from PIL import Image

from ..avatar.runfolder import REPORT_FILE
from ..capture.prepare import arkit_figure
from ..core.dataset import load_dataset
from ..core.errors import AvatarMavError, DatasetError, RunError
from ..core.fileio import atomic_path, check_output_file, read_file
from ..core.metrics import spread
from ..use.evalfiles import frames_text, registered_text, within_text
from .reportdata import MAX_EMBEDDED_BYTES, advice_of, gather, source_stills
from .reportplots import openness_curves_svg, svg, training_curve_svg

STILLS = 6
STILL_HEIGHT = 192


def _printed(value):
    """What a template prints of ``value``: markup as it is, anything else escaped."""
    if hasattr(value, "__html__"):
        return value
    # html.escape's entities (&#x27;, not markupsafe's &#39;): those the page always had, so it is the same bytes
    return Markup(html.escape(str(value), quote=True))


# The pages' templates (templates/*.html.j2), every value they print escaped: only Markup goes in as it is (the
# plots' SVG, the embedded JSON, the templates' own macros).
PAGES = Environment(loader=PackageLoader(__package__, "templates"), autoescape=True, finalize=_printed,
                    undefined=StrictUndefined, keep_trailing_newline=True)


# ---------------------------------------------------------------------------------------------- what the page shows


def _data_uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def _image_uri(rgb: np.ndarray, height: int | None = None, fmt: str = "JPEG") -> str:
    image = Image.fromarray(rgb)
    if height is not None and image.height > height:
        image = image.resize((round(image.width * height / image.height), height), Image.LANCZOS)
    buffer = io.BytesIO()
    image.save(buffer, format=fmt, quality=90)
    return _data_uri(buffer.getvalue(), f"image/{fmt.lower()}")


def _file_uri(path: str | None, mime: str = "image/png") -> str | None:
    """The file at ``path`` as a data URI; None without a path."""
    if not path:
        return None
    return _data_uri(read_file(Path(path), AvatarMavError, max_bytes=MAX_EMBEDDED_BYTES), mime)


def _stills(data: dict) -> dict:
    """The input section: frames of the source video (when it is the dataset's) and the same frames of the dataset,
    as data URIs; or, under ``missing``, why not."""
    if not data["dataset_bound"]:
        return {"missing": f"the run's dataset {data['dataset']} is not shown: see above"}
    try:
        dataset = load_dataset(Path(data["dataset"]), progress=False)
    except DatasetError as exc:
        return {"missing": f"the dataset cannot be read: {exc}"}
    picks = spread(dataset.num_frames, STILLS)
    return {"missing": None, "originals": [_image_uri(rgb, STILL_HEIGHT) for rgb in source_stills(dataset, picks)],
            "matted": [_image_uri(dataset.images[i, ..., :3].numpy(), STILL_HEIGHT) for i in picks]}


def _read_rate(pre: dict) -> str:
    """What the frames-read row adds where preprocessing read a clip at a stride (``" (one frame in 2 of the clip's
    60 fps: 30 fps)"``), else ``""``. A preprocessing report is a shared file: its config and video fields are read
    only as the numbers they should be."""
    image, video = pre["config"].get("image"), pre["video"]
    stride = image.get("stride") if isinstance(image, dict) else None
    fps = video.get("fps")
    if not (type(stride) is int and stride > 1 and type(fps) in (int, float) and 0 < fps < float("inf")):
        return ""
    return f" (one frame in {stride} of the clip's {fps:g} fps: {fps / stride:g} fps)"


def _tracking(data: dict) -> dict:
    """The matte and tracking section: the preprocessing report's rows (None without one), the contact sheet, the
    overlay video and the ARKit scores' plot (None where absent)."""
    pre, rows = data["preprocess"], None
    if pre is not None:
        rows = [("frames kept / read", f"{pre['frames_kept']} / {pre['frames_in']}{_read_rate(pre)}"),
                ("reprojection error, median", f"{pre['reprojection_px']['median']:.2f} px"),
                ("reprojection error, 95th percentile", f"{pre['reprojection_px']['p95']:.2f} px")]
        if "coverage" in pre:
            shown = pre["coverage"]
            rows += [("frames learnt from", f"{shown['seconds']:.1f} s"),
                     ("blinks in them", f"{shown['blinks']} ({shown['closed_frames']} closed-eye frames)"),
                     ("mouth opening, 95th percentile", f"{shown['mouth_open_p95']:.2f} of its width"),
                     ("head turn (yaw / pitch, 5th-95th percentile)",
                      f"{shown['yaw_range_deg']:.0f} / {shown['pitch_range_deg']:.0f} degrees")]
        rows += [(f"seconds: {k}", f"{v:.1f}") for k, v in pre["seconds"].items()]
    return {"rows": rows, "contact_sheet": _file_uri(data["contact_sheet"]),
            "overlay": _file_uri(data["overlay"], "video/mp4"),
            "arkit": Markup(svg(arkit_figure(data["arkit"], width_inches=9.0))) if data["arkit"] else None}


def _evaluation(data: dict) -> dict | None:
    """The evaluation section: eval's table, its expression fidelity and the images it wrote; None before eval."""
    summary = data["eval"]
    if summary is None:
        return None
    lpips = (f"{summary['lpips']:.4f}" if summary.get("lpips") is not None
             else f"unavailable ({summary.get('lpips_unavailable', '')})")
    rows = [("PSNR", f"{summary['psnr']:.2f} dB"), ("SSIM", f"{summary['ssim']:.4f}"),
            ("MSE", f"{summary['mse']:.5f}"), ("LPIPS", lpips),
            ("scored on", frames_text(summary)), ("resolution", f"{summary['resolution']} px"),
            ("checkpoint step", str(summary["step"])),
            ("render time", f"{summary['render_ms_per_frame']:.0f} ms per frame")]
    within = summary.get("within_training")
    if within is not None:
        rows.append(("within what it learnt from", within_text(within, summary["frames"])))
    if "registered" in summary:
        rows.append(("at poses fitted to the silhouettes (what the tracked poses cost)",
                     registered_text(summary["registered"])))
    per_frame = data["eval_frames"].get("psnr")
    if per_frame:
        rows.append(("PSNR per frame: min / median / max",
                     f"{min(per_frame):.2f} / {float(np.median(per_frame)):.2f} / {max(per_frame):.2f} dB"))
    return {"rows": rows, "comparison": _file_uri(data["comparison"]),
            "fidelity": _fidelity(summary, data["eval_frames"]), "side_by_side": _side_by_side(data)}


def _side_by_side(data: dict) -> dict | None:
    """The full-size frame of eval's ``side_by_side.png``, with what its caption says; None without it."""
    side = data["eval"].get("side_by_side")
    if not (side and data["side_by_side"]):
        return None
    shift = side.get("registered_shift_px")
    return {"frame": side["frame"], "psnr": f"{side['psnr']:.2f}", "resolution": side["resolution"],
            "crops": list(side["zoom"].items()), "image": _file_uri(data["side_by_side"]),
            "registered": None if shift is None else f"{shift:.1f}"}


def _fidelity(summary: dict, columns: dict) -> dict | None:
    """The expression fidelity table and the openness curves, when eval measured them (else None)."""
    if summary.get("eye_corr", "absent") == "absent":
        return None

    def num(key: str, fmt: str = ".2f") -> str:
        value = summary.get(key)
        return "n/a" if value is None else format(value, fmt)

    rows = [("eyes: correlation with the ground truth", num("eye_corr")),
            ("eyes: amplitude (render's range / ground truth's)", num("eye_amplitude")),
            (f"blinks caught (of {summary.get('closed_frames', 0)} closed-eye frames)", num("blink_recall", ".0%")),
            ("mouth: correlation", num("mouth_corr")), ("mouth: amplitude", num("mouth_amplitude")),
            ("landmark error, % of the face width", num("landmark_error_pct")),
            ("renders where no face was found",
             f"{summary.get('face_missed', 0)} of {summary.get('fidelity_frames', 0)}")]
    return {"rows": rows, "curves": Markup(openness_curves_svg(columns)) if columns.get("eye_gt") else None}


def _training(data: dict) -> dict | None:
    """The training section: its table and curve; None before the first logged step."""
    training, config = data["training"], data["config"]
    if not training["curve"]:
        return None
    rows = [("preset", config["preset"]), ("motion model", config["model"]["motion"]),
            ("steps", f"{training['steps']} of {config['train']['iterations']}"),
            ("rays x samples per step", f"{config['train']['rays_per_batch']} x {config['train']['samples_per_ray']}"),
            ("training time", f"{training['seconds']:.0f} s")]
    if training["held_out"]:
        last = training["held_out"][-1]
        rows.append(("last held-out PSNR during training", f"{last['psnr']:.2f} dB at step {last['step']}"))
    return {"rows": rows, "curve": Markup(training_curve_svg(training))}


def _stage_rows(stages: dict | None) -> list[tuple[str, str]] | None:
    if not stages:
        return None
    rows = [(name, f"{seconds:.1f} s") for name, seconds in stages.items()]
    return rows + [("total", f"{sum(stages.values()):.1f} s")]


def _videos(data: dict) -> list[dict]:
    """The rendered videos as data URIs, each with its caption."""
    return [{"uri": _file_uri(v["file"], "video/mp4"), "caption": v["caption"] + _follows(v.get("fidelity"))}
            for v in data["videos"]]


def _follows(fidelity: dict | None) -> str:
    """How a driven render's eyes and mouth follow its driver, for a caption; '' when not measured."""
    if not fidelity:
        return ""

    def num(key: str) -> str:
        return "n/a" if fidelity.get(key) is None else f"{fidelity[key]:.2f}"

    return (f" (following the driver: eyes correlation {num('eye_corr')}, amplitude {num('eye_amplitude')}; "
            f"mouth {num('mouth_corr')}, {num('mouth_amplitude')}; no face found in {fidelity['face_missed']} of "
            f"{fidelity['fidelity_frames']} renders)")


def render_html(data: dict) -> str:
    """The report page for :func:`gather`'s data (templates/report.html.j2)."""
    summary = data["eval"]
    lead = (f"Held-out PSNR {summary['psnr']:.2f} dB, SSIM {summary['ssim']:.3f} on {summary['frames']} frames "
            f"after {data['training']['steps']} steps ({data['training']['seconds']:.0f} s of training)."
            if summary else f"{data['training']['steps']} training steps so far; not evaluated yet.")
    return PAGES.get_template("report.html.j2").render(
        run=data["run"], lead=lead, stages=_stage_rows(data["stages"]), stills=_stills(data),
        tracking=_tracking(data), training=_training(data), evaluation=_evaluation(data), videos=_videos(data),
        config=json.dumps(data["config"], indent=2), problems=data["problems"], advice=advice_of(data["preprocess"]),
        data_json=Markup(script_json(data)))


# The batch table's columns as a paper's table shows them: (column, heading, format).
BATCH_TABLE = (("frames", "frames", "d"), ("steps", "steps", "d"), ("psnr", "PSNR", ".2f"), ("ssim", "SSIM", ".4f"),
               ("lpips", "LPIPS", ".4f"), ("eye_corr", "eyes corr", ".2f"), ("blink_recall", "blinks", ".0%"),
               ("mouth_corr", "mouth corr", ".2f"), ("mouth_amplitude", "mouth amp", ".2f"),
               ("landmark_error_pct", "landmarks %", ".2f"), ("seconds_preprocess", "preprocess s", ".0f"),
               ("seconds_train", "train s", ".0f"), ("seconds_eval", "eval s", ".0f"),
               ("seconds_render", "render s", ".0f"), ("seconds_total", "total s", ".0f"))


def _cell(value, fmt: str) -> str | None:
    """A number of the batch table as shown; None for none (a dash on the page)."""
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return None
    return format(round(value) if fmt == "d" else value, fmt)


def render_batch_html(data: dict, out: Path) -> str:
    """The page of ``avatarmav batch``'s ``summary.json`` data (batch.py; templates/batch.html.j2): a row per
    subject, linked to its report when it has one, and the mean."""
    rows = []
    for row in [*data["subjects"], data["mean"]]:
        linked = row is not data["mean"] and (Path(out) / str(row["subject"]) / REPORT_FILE).is_file()
        rows.append({"name": str(row["subject"]),
                     "href": f"{quote(str(row['subject']))}/{REPORT_FILE}" if linked else None,
                     "status": str(row["status"]) + (f": {row['error']}" if row.get("error") else ""),
                     "cells": [_cell(row.get(key), fmt) for key, _, fmt in BATCH_TABLE]})
    return PAGES.get_template("batch.html.j2").render(
        status=str(data["mean"]["status"]), headings=[title for _, title, _ in BATCH_TABLE], rows=rows,
        data_json=Markup(script_json(data)))


def script_json(data) -> str:
    """``data`` as JSON that is safe inside a ``<script>`` element: without ``<``, ``>`` or ``&`` (written as
    JSON escapes), no text in it can end the element, or open a comment that would swallow the page."""
    return json.dumps(data).replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def write_report(run_dir: Path, out_path: Path | None = None) -> Path:
    """Write the report of ``run_dir`` (default ``RUN/report.html``) atomically; returns its path."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"{run_dir} is not a folder")
    out_path = check_output_file(out_path if out_path is not None else run_dir / REPORT_FILE, ".html")
    page = render_html(gather(run_dir))
    with atomic_path(out_path) as tmp:
        tmp.write_text(page, encoding="utf-8")
    return out_path
