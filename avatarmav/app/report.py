"""``avatarmav report RUN``: one self-contained HTML page about a run (docs/pipeline.md).

It reads only the files the stages write (docs/): the run's ``config.json`` and ``metrics.jsonl``,
``eval/summary.json``, ``eval/frames.csv`` and ``eval/comparison.png``, ``renders/*.mp4`` (captions from
``renders/index.json``), the dataset and, when it came from ``avatarmav preprocess``, its ``report.json``,
``contact_sheet.png``, ``overlay.mp4`` and source video, and the stage timings of ``pipeline.json`` when a
pipeline made the run (gathered by reportdata.py; the plots are reportplots.py's). Missing parts are reported as
missing, with the command that makes them.

Images and videos are embedded as data URIs, so the page can be mailed or moved alone. The numbers shown are
also embedded as JSON (``<script id="report-data">``) for tools and tests.
"""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path
from urllib.parse import quote

import numpy as np
from PIL import Image

from ..avatar.runfolder import REPORT_FILE
from ..capture.prepare import arkit_figure
from ..core.dataset import load_dataset
from ..core.errors import AvatarMavError, DatasetError, RunError
from ..core.fileio import atomic_path, check_output_file, read_file
from ..core.metrics import spread
from .reportdata import MAX_EMBEDDED_BYTES, advice_of, gather, source_stills
from .reportplots import openness_curves_svg, svg, training_curve_svg

STILLS = 6
STILL_HEIGHT = 192
MISSING = '<p class="missing">{}</p>'
STYLE = """
body { font-family: system-ui, sans-serif; max-width: 1100px; margin: 2em auto; padding: 0 1em; color: #222; }
h1 { margin-bottom: 0.2em; } h2 { margin-top: 1.8em; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; margin: 0.5em 0; } td, th { padding: 0.25em 0.8em; border-bottom: 1px solid #eee; }
th { text-align: left; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
img, video { max-width: 100%; } .full { overflow-x: auto; } .full img { max-width: none; } .strip img { height: 160px; margin: 2px; }
figure { display: inline-block; margin: 0.5em 1em 0.5em 0; vertical-align: top; }
figcaption { font-size: 0.9em; color: #555; } .missing { color: #a33; } .lead { color: #555; }
"""


# ---------------------------------------------------------------------------------------------- HTML parts


def _data_uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def _image_uri(rgb: np.ndarray, height: int | None = None, fmt: str = "JPEG") -> str:
    image = Image.fromarray(rgb)
    if height is not None and image.height > height:
        image = image.resize((round(image.width * height / image.height), height), Image.LANCZOS)
    buffer = io.BytesIO()
    image.save(buffer, format=fmt, quality=90)
    return _data_uri(buffer.getvalue(), f"image/{fmt.lower()}")


def _file_bytes(path: str) -> bytes:
    return read_file(Path(path), AvatarMavError, max_bytes=MAX_EMBEDDED_BYTES)


def _file_img(path: str, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="{_data_uri(_file_bytes(path), "image/png")}">'


def _video(path: str, caption: str) -> str:
    uri = _data_uri(_file_bytes(path), "video/mp4")
    return (f'<figure><video controls loop muted autoplay playsinline src="{uri}"></video>'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def _table(rows: list[tuple[str, str]], header: tuple[str, str] | None = None) -> str:
    head = f"<tr><th>{header[0]}</th><th>{header[1]}</th></tr>" if header else ""
    body = "".join(f'<tr><th>{html.escape(k)}</th><td class="num">{html.escape(v)}</td></tr>' for k, v in rows)
    return f"<table>{head}{body}</table>"


def _stills_section(data: dict) -> str:
    if not data["dataset_bound"]:
        return MISSING.format(html.escape(f"the run's dataset {data['dataset']} is not shown: see above"))
    try:
        dataset = load_dataset(Path(data["dataset"]), progress=False)
    except DatasetError as exc:
        return MISSING.format(html.escape(f"the dataset cannot be read: {exc}"))
    picks = spread(dataset.num_frames, STILLS)
    parts = []
    originals = source_stills(dataset, picks)
    if originals:
        imgs = "".join(f'<img alt="input frame" src="{_image_uri(rgb, STILL_HEIGHT)}">' for rgb in originals)
        parts.append(f'<p>Input video frames</p><div class="strip">{imgs}</div>')
    imgs = "".join(f'<img alt="matted frame" src="{_image_uri(dataset.images[i, ..., :3].numpy(), STILL_HEIGHT)}">'
                   for i in picks)
    parts.append(f'<p>The same frames in the tracked dataset (head crop, matte, white background)</p>'
                 f'<div class="strip">{imgs}</div>')
    return "".join(parts)


def _preprocess_section(data: dict) -> str:
    parts = []
    pre = data["preprocess"]
    if pre is not None:
        rows = [("frames kept / read", f"{pre['frames_kept']} / {pre['frames_in']}"),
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
        parts.append(_table(rows))
    else:
        parts.append('<p class="lead">The dataset was not made by avatarmav preprocess: no tracking report.</p>')
    if data["contact_sheet"]:
        parts.append("<p>Matte edge (magenta), detected landmarks (cyan), fitted face model (orange), head pose axes "
                     "(x red, y green, z blue)</p>"
                     + _file_img(data["contact_sheet"], "contact sheet"))
    if data["overlay"]:
        parts.append(_video(data["overlay"], "Tracking overlay of every frame"))
    if data["arkit"]:
        parts.append("<p>What the face does: ARKit blendshapes read from each frame (docs/arkit.md)</p>"
                     + svg(arkit_figure(data["arkit"], width_inches=9.0)))
    return "".join(parts)


def _eval_section(data: dict) -> str:
    summary = data["eval"]
    if summary is None:
        return MISSING.format(f"not evaluated yet: run <code>avatarmav eval {html.escape(data['run'])}</code>")
    lpips = (f"{summary['lpips']:.4f}" if summary.get("lpips") is not None
             else f"unavailable ({summary.get('lpips_unavailable', '')})")
    rows = [("PSNR", f"{summary['psnr']:.2f} dB"), ("SSIM", f"{summary['ssim']:.4f}"),
            ("MSE", f"{summary['mse']:.5f}"), ("LPIPS", lpips),
            ("held-out frames", str(summary["frames"])), ("resolution", f"{summary['resolution']} px"),
            ("checkpoint step", str(summary["step"])),
            ("render time", f"{summary['render_ms_per_frame']:.0f} ms per frame")]
    per_frame = data["eval_frames"].get("psnr")
    if per_frame:
        rows.append(("PSNR per frame: min / median / max",
                     f"{min(per_frame):.2f} / {float(np.median(per_frame)):.2f} / {max(per_frame):.2f} dB"))
    grid = ""
    if data["comparison"]:
        grid = ("<p>Held-out frames: ground truth | render | error map</p>"
                + _file_img(data["comparison"], "comparison grid"))
    return _table(rows) + _fidelity_part(summary, data["eval_frames"]) + _side_by_side_part(data) + grid


def _side_by_side_part(data: dict) -> str:
    side = data["eval"].get("side_by_side")
    if not (side and data["side_by_side"]):
        return ""
    crops = ", ".join(f"{html.escape(name)} {zoom}x" for name, zoom in side["zoom"].items())
    caption = (f"Held-out frame {side['frame']} (the median PSNR, {side['psnr']:.2f} dB), ground truth | render at "
               f"the dataset's full size ({side['resolution']} px), pixel for pixel; below, the same parts of both, "
               f"magnified: {crops}")
    return f'<p>{caption}</p><div class="full">{_file_img(data["side_by_side"], "side by side")}</div>'


def _fidelity_part(summary: dict, columns: dict) -> str:
    """The expression fidelity table and the openness curves, when eval measured them."""
    if summary.get("eye_corr", "absent") == "absent":
        return ('<p class="lead">Expression fidelity was not measured: run <code>avatarmav eval</code> without '
                "<code>--no-fidelity</code>.</p>")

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
    curves = openness_curves_svg(columns) if columns.get("eye_gt") else ""
    lead = "<p>Expression fidelity (mediapipe's face mesh on each render and its ground truth)</p>"
    return lead + _table(rows) + curves


def _training_section(data: dict) -> str:
    training, config = data["training"], data["config"]
    if not training["curve"]:
        return MISSING.format("no training steps logged yet")
    rows = [("preset", config["preset"]), ("motion model", config["model"]["motion"]),
            ("steps", f"{training['steps']} of {config['train']['iterations']}"),
            ("rays x samples per step", f"{config['train']['rays_per_batch']} x {config['train']['samples_per_ray']}"),
            ("training time", f"{training['seconds']:.0f} s")]
    if training["held_out"]:
        last = training["held_out"][-1]
        rows.append(("last held-out PSNR during training", f"{last['psnr']:.2f} dB at step {last['step']}"))
    return _table(rows) + training_curve_svg(training)


def _stages_section(data: dict) -> str:
    stages = data["stages"]
    if not stages:
        return '<p class="lead">This run was not made by avatarmav run or demo: no stage timings.</p>'
    rows = [(name, f"{seconds:.1f} s") for name, seconds in stages.items()]
    rows.append(("total", f"{sum(stages.values()):.1f} s"))
    return _table(rows, ("stage", "time"))


def _videos_section(data: dict) -> str:
    if not data["videos"]:
        return MISSING.format("no rendered videos in renders/ yet: see <code>avatarmav render --help</code>")
    return "".join(_video(v["file"], v["caption"] + _follows(v.get("fidelity"))) for v in data["videos"])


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
    """The report page for :func:`gather`'s data."""
    summary = data["eval"]
    lead = (f"Held-out PSNR {summary['psnr']:.2f} dB, SSIM {summary['ssim']:.3f} on {summary['frames']} frames "
            f"after {data['training']['steps']} steps ({data['training']['seconds']:.0f} s of training)."
            if summary else f"{data['training']['steps']} training steps so far; not evaluated yet.")
    sections = [
        ("Stage timings", _stages_section(data)),
        ("Input", _stills_section(data)),
        ("Matte and tracking", _preprocess_section(data)),
        ("Training", _training_section(data)),
        ("Evaluation", _eval_section(data)),
        ("Rendered videos", _videos_section(data)),
        ("Run configuration", f"<pre>{html.escape(json.dumps(data['config'], indent=2))}</pre>"),
    ]
    body = "".join(f"<h2>{title}</h2>{content}" for title, content in sections)
    problems = "".join(MISSING.format(html.escape(p)) for p in data["problems"])
    advice = advice_of(data["preprocess"])
    if advice:
        problems += ("<p>What the clip shows too little of:</p><ul>"
                     + "".join(f'<li class="missing">{html.escape(line)}</li>' for line in advice) + "</ul>")
    return (
        f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>avatarmav report</title>'
        f"<style>{STYLE}</style></head><body><h1>avatarmav report</h1>"
        f'<p class="lead">Run <code>{html.escape(data["run"])}</code>. {lead}</p>{problems}{body}'
        f'<script type="application/json" id="report-data">{script_json(data)}</script></body></html>\n'
    )


# The batch table's columns as a paper's table shows them: (column, heading, format).
BATCH_TABLE = (("frames", "frames", "d"), ("steps", "steps", "d"), ("psnr", "PSNR", ".2f"), ("ssim", "SSIM", ".4f"),
               ("lpips", "LPIPS", ".4f"), ("eye_corr", "eyes corr", ".2f"), ("blink_recall", "blinks", ".0%"),
               ("mouth_corr", "mouth corr", ".2f"), ("mouth_amplitude", "mouth amp", ".2f"),
               ("landmark_error_pct", "landmarks %", ".2f"), ("seconds_preprocess", "preprocess s", ".0f"),
               ("seconds_train", "train s", ".0f"), ("seconds_eval", "eval s", ".0f"),
               ("seconds_render", "render s", ".0f"), ("seconds_total", "total s", ".0f"))


def _cell(value, fmt: str) -> str:
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return '<td class="num">&ndash;</td>'
    return f'<td class="num">{format(round(value) if fmt == "d" else value, fmt)}</td>'


def render_batch_html(data: dict, out: Path) -> str:
    """The page of ``avatarmav batch``'s ``summary.json`` data (batch.py): a row per subject, linked to its
    report when it has one, and the mean."""
    head = "".join(f"<th>{html.escape(title)}</th>" for _, title, _ in BATCH_TABLE)
    rows = []
    for row in [*data["subjects"], data["mean"]]:
        name = html.escape(str(row["subject"]))
        linked = row is not data["mean"] and (Path(out) / str(row["subject"]) / REPORT_FILE).is_file()
        label = f'<a href="{html.escape(quote(str(row["subject"])))}/{REPORT_FILE}">{name}</a>' if linked else name
        status = html.escape(str(row["status"]) + (f": {row['error']}" if row.get("error") else ""))
        cells = "".join(_cell(row.get(key), fmt) for key, _, fmt in BATCH_TABLE)
        rows.append(f"<tr><th>{label}</th><td>{status}</td>{cells}</tr>")
    mean = data["mean"]
    return (
        f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>avatarmav batch</title>'
        f"<style>{STYLE} body {{ max-width: none; }} table {{ font-size: 0.9em; }}</style></head>"
        f"<body><h1>avatarmav batch</h1>"
        f'<p class="lead">{html.escape(str(mean["status"]))}. Held-out scores of each subject\'s own eval '
        f"(eval/summary.json); the mean is over the finished subjects. Seconds per stage from each pipeline.json."
        f"</p><table><tr><th>subject</th><th>status</th>{head}</tr>{''.join(rows)}</table>"
        f'<script type="application/json" id="report-data">{script_json(data)}</script></body></html>\n'
    )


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
