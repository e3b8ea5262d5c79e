"""The files ``avatarmav eval`` writes into ``RUN/eval/`` (evaluate.py), as their writer and their readers (the
report, batch, the benchmarks) take them: ``summary.json``'s schema (:data:`EvalSummary`) and ``frames.csv``'s
columns. Without torch: readers check a file by it without eval's code."""

from __future__ import annotations

from typing import get_type_hints

from pydantic import with_config
from typing_extensions import NotRequired, TypedDict

from ..core.validation import READS
from .fidelity import FIELDS as FIDELITY_FIELDS
from .fidelity import FidelitySummary

FRAME_FIELDS = ("frame", "mse", "psnr", "ssim", *FIDELITY_FIELDS)  # frames.csv's columns, a row per held-out frame


@with_config(READS)
class SideBySide(TypedDict):
    """What ``side_by_side.png`` shows: the frame, its PSNR, its width, each crop's magnification and, where the
    render is at the frame's pose registered to its matte, how far that moved the head (pixels at full size)."""

    frame: int
    psnr: float
    resolution: int
    zoom: dict[str, int]
    registered_shift_px: NotRequired[float]  # evaluations since 2026-12-25 that registered frames


@with_config(READS)
class WithinTraining(TypedDict):
    """How many held-out frames lie within the expressions and head poses of the training frames (heldout.py),
    their mean PSNR and the other frames' (None where there are none)."""

    frames: int
    psnr: float | None
    rest_psnr: float | None


@with_config(READS)
class Registered(TypedDict):
    """Some held-out frames scored at their tracked poses and at those poses registered to their mattes by the
    avatar's silhouette (register.py): their mean PSNRs, SSIM at the registered poses, and the median move."""

    frames: int
    tracked_psnr: float
    psnr: float
    ssim: float
    median_shift_px: float  # of the head's origin in the image, pixels
    median_scale_change: float  # |registered scale / tracked scale - 1|


@with_config(READS)
class Scores(TypedDict):
    """The image metrics of ``summary.json`` and how they were measured."""

    psnr: float
    ssim: float
    mse: float
    lpips: float | None
    lpips_unavailable: NotRequired[str]  # why LPIPS is None
    frames: int
    held_out_frames: NotRequired[int]  # of which ``frames`` were scored (EvalConfig.max_frames; since 2026-12-25)
    resolution: int
    render_ms_per_frame: float
    step: int
    dataset: str
    side_by_side: NotRequired[SideBySide]  # evaluations since 2026-12-22
    within_training: NotRequired[WithinTraining]  # evaluations since 2026-12-25
    registered: NotRequired[Registered]  # evaluations since 2026-12-25 that registered frames
    reference_face_missed: NotRequired[int]  # held-out frames without a face, left out of the fidelity


# ``summary.json``: the scores and, when measured (EvalConfig.fidelity), the expression fidelity's fields.
EvalSummary = with_config(READS)(TypedDict("EvalSummary", {
    **get_type_hints(Scores, include_extras=True),
    **{name: NotRequired[kind] for name, kind in get_type_hints(FidelitySummary).items()},
}))


def within_text(within: WithinTraining, frames: int) -> str:
    """``within_training`` of ``frames`` held-out frames in words, for the report and eval's last lines."""
    scores = [f"{value:.2f} dB on {whom}" for value, whom in ((within["psnr"], "them"),
              (within["rest_psnr"], f"the other {frames - within['frames']}")) if value is not None]
    return (f"{within['frames']} of {frames} held-out frames show expressions and head poses like the training "
            f"frames': {', '.join(scores)}")


def registered_text(registered: Registered) -> str:
    """``registered`` in words, for the report and eval's last lines."""
    return (f"{registered['psnr']:.2f} dB against {registered['tracked_psnr']:.2f} at the tracked poses, on "
            f"{registered['frames']} held-out frames (median move {registered['median_shift_px']:.2f} px, "
            f"{100 * registered['median_scale_change']:.2f} % in scale)")


def frames_text(summary: Scores) -> str:
    """How many held-out frames were scored, in words: "136 held-out frames", or "150 of 540 held-out frames
    (spread over them)" where eval scored a part."""
    total = summary.get("held_out_frames", summary["frames"])
    if total == summary["frames"]:
        return f"{total} held-out frames"
    return f"{summary['frames']} of {total} held-out frames (spread over them)"
