"""The report's plots, drawn by matplotlib as inline SVG: the training curve and the eyes' and the mouth's
openness over the held-out frames."""

from __future__ import annotations

import io

import numpy as np


def training_curve_svg(training: dict) -> str:
    """PSNR against training seconds as an inline SVG (matplotlib): every logged batch and the held-out frames."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.2), dpi=100)
    curve = training["curve"]
    ax.plot([c["time_s"] for c in curve], [c["psnr"] for c in curve], lw=1, color="#9ab", label="training batch")
    held = training["held_out"]
    if held:
        ax.plot([h["time_s"] for h in held], [h["psnr"] for h in held], "o-", color="#c40", label="held-out frames")
    ax.set_xlabel("training time (s)")
    ax.set_ylabel("PSNR (dB)")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    return svg(fig)


def openness_curves_svg(columns: dict) -> str:
    """Eye and mouth openness of the ground truth and the render over the held-out frames, as inline SVG; a
    render without a face leaves a gap in its curve."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 2.8), dpi=100)
    frames = np.arange(len(columns["eye_gt"]))
    for ax, part in zip(axes, ("eye", "mouth")):
        for source, colour in (("gt", "#333"), ("render", "#c40")):
            values = [np.nan if v is None else v for v in columns[f"{part}_{source}"]]
            ax.plot(frames, values, "-", lw=1.2, color=colour, label="ground truth" if source == "gt" else "render")
        ax.set_title(f"{part} openness", fontsize=10)
        ax.set_xlabel("held-out frame")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="lower right", fontsize=8)
    return svg(fig)


def svg(fig) -> str:
    """A matplotlib figure as inline SVG (closed afterwards)."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    buffer = io.StringIO()
    fig.savefig(buffer, format="svg")
    plt.close(fig)
    svg = buffer.getvalue()
    return svg[svg.index("<svg"):]  # drop the XML prologue: the SVG sits inside the HTML
