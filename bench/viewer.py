"""The viewer's frame rate in headless Chromium (software WebGL2 here; a GPU's where the browser has one).

    python bench/viewer.py RUN [--widths 64 128 256 512] [--frames 3] [--json bench/results/viewer.json]

Exports RUN (8-bit grids), serves it on 127.0.0.1 and lets the page draw ``--frames`` frames at the mean pose
and neutral expression at each width, after one to warm up; prints milliseconds per frame and fps.
On your own machine: ``avatarmav view RUN`` shows the fps of every frame it draws in its panel.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from avatarmav.app.browser import chromium, page_report
from avatarmav.core.fileio import write_json
from avatarmav.use.config import ExportConfig
from avatarmav.use.export import export_avatar


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="a trained run folder")
    parser.add_argument("--widths", type=int, nargs="+", default=[64, 128, 256, 512])
    parser.add_argument("--frames", type=int, default=3, help="timed frames per width (default: 3)")
    parser.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "viewer.json")
    args = parser.parse_args()
    if chromium() is None:
        raise SystemExit("bench/viewer.py needs Debian's chromium (apt-get install chromium)")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        web = Path(tmp) / "web"
        export_avatar(args.run, web, ExportConfig(device="cpu"), progress=False)
        for width in args.widths:
            report, _ = page_report(web, f"width={width}&frames={args.frames}", timeout=3600)
            if report.get("errors"):
                raise SystemExit(f"the page failed: {report['errors']}")
            ms = report["ms_per_frame"]
            rows.append({"width": width, "ms_per_frame": ms, "fps": 1000 / ms, "frames": args.frames})
            print(f"{width} px: {ms:.0f} ms per frame, {1000 / ms:.2f} fps", flush=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.json, rows)


if __name__ == "__main__":
    main()
