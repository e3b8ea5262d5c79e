"""Cross-identity fidelity (docs/arkit.md, "Measured"): avatars driven by other people's videos, through each way
their expressions can take.

    python bench/cross.py OUT/mt_wojtek/run OUT/mt_duda/data [RUN DATASET ...] [--through arkit face-models]
                          [--frames 120] [--json cross.json]

Each (RUN, DATASET) pair is ``avatarmav render RUN --drive DATASET --fidelity`` at the avatar's mean pose for the
first ``--frames`` frames of the driver, once per ``--through``; prints one Markdown row per pair and way (eye and
mouth correlation and amplitude, blinks caught) and writes them as JSON. The runs and datasets come from
``bench/fidelity.py OUT`` (``avatarmav run`` with its defaults).

Where the mouth's amplitude goes (docs/arkit.md, "Where a driven mouth's amplitude goes"), as three factors whose
product is ``mouth_amplitude``: ``mouth_ceiling``, the avatar's own mouth range over the driver's (the detected
openness of the avatar's training frames and of all the driver's, between the percentiles the calibration takes:
what a calibration to each person's range can ask of the avatar at most); ``mouth_reach``, the driven
coefficients' mouth in the avatar's face model (its range over the driver's played frames', over the ceiling);
``mouth_render``, the render's range over the face model's.

How far a driven blink closes the avatar's eyes in its coefficients (docs/arkit.md, "Blinks"): ``blink_reach``,
the driven coefficients at the driver's closed-eyed frames (openness under half its median) projected on the
avatar's own closure (the mean of its closed-eyed training frames' coefficients less the mean of all, each
coefficient in units of its spread over the training frames): 1 where a driven blink asks for what the avatar's
own blinks had, 0 where it asks for an average eye. All of the coefficients, for a blink is carried by the PCA's
rest as well as by the eyes' two named ones.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from avatarmav.capture.tracking import expression_signals  # noqa: E402
from avatarmav.core.datasetformat import LANDMARKS_FILE  # noqa: E402
from avatarmav.core.errors import AvatarMavError  # noqa: E402
from avatarmav.core.facemesh import closed_threshold, eye_openness, mouth_openness  # noqa: E402
from avatarmav.core.fileio import write_json  # noqa: E402
from avatarmav.core.resources import keep_freed_memory  # noqa: E402
from avatarmav.use.config import DriveConfig  # noqa: E402
from avatarmav.use.reenact import Avatar, DrivingSequence, driving_sequence, render_driven  # noqa: E402
from avatarmav.use.semantic import SPREAD_PERCENTILES  # noqa: E402
from avatarmav.use.transfer import dataset_face_model  # noqa: E402

COLUMNS = ("eye_corr", "eye_amplitude", "blink_recall", "closed_frames", "blink_reach", "mouth_corr",
           "mouth_amplitude", "mouth_ceiling", "mouth_reach", "mouth_render")


def detected_landmarks(dataset: Path) -> np.ndarray:
    """``(N, 478, 3)`` the face mesh landmarks detected in every frame of a preprocessed dataset (native pixels)."""
    with np.load(dataset / LANDMARKS_FILE) as landmarks:
        return landmarks["detected"]


def detected(dataset: Path, openness) -> np.ndarray:
    """``(N,)`` ``openness`` (a facemesh measure) of every frame of a preprocessed dataset's detected landmarks."""
    return openness(detected_landmarks(dataset))


def blink_reach(avatar: Avatar, dataset: Path, sequence: DrivingSequence) -> float | None:
    """``blink_reach`` of one pair whose datasets have landmarks (module docstring); None where the driver's
    played frames or the avatar's training frames never close their eyes."""
    own_eye, driver_eye = detected(avatar.dataset_dir, eye_openness), detected(dataset, eye_openness)
    train = np.array(avatar.dataset.train_indices)
    theta = avatar.dataset.expressions.numpy()[train]
    own_closed = own_eye[train] < closed_threshold(own_eye[train])
    driver_closed = driver_eye[sequence.indices] < closed_threshold(driver_eye)
    if not own_closed.any() or not driver_closed.any():
        return None
    mean, spread = theta.mean(0), theta.std(0) + 1e-9
    closure = (theta[own_closed].mean(0) - mean) / spread
    driven = (sequence.expressions.numpy()[driver_closed] - mean) / spread
    return float((driven @ closure).mean() / (closure @ closure))


def factors(run: Path, dataset: Path, cfg: DriveConfig, amplitude: float | None) -> dict:
    """``blink_reach``, ``mouth_ceiling``, ``mouth_reach`` and ``mouth_render`` of one pair (module docstring);
    None where the avatar's dataset has no face model or either dataset no landmarks (a synthetic one)."""
    avatar = Avatar.load(run, "cpu", progress=False)
    sequence = driving_sequence(avatar, dataset, head_motion=False, max_frames=cfg.max_frames, progress=False,
                                through=cfg.through)
    if not all((folder / LANDMARKS_FILE).is_file() for folder in (avatar.dataset_dir, dataset)):
        return dict.fromkeys(("blink_reach", "mouth_ceiling", "mouth_reach", "mouth_render"))
    blink = {"blink_reach": blink_reach(avatar, dataset, sequence)}
    model = dataset_face_model(avatar.dataset_dir)
    if model is None:
        return blink | dict.fromkeys(("mouth_ceiling", "mouth_reach", "mouth_render"))
    own = detected(avatar.dataset_dir, mouth_openness)[avatar.dataset.train_indices]
    driver = detected(dataset, mouth_openness)
    ceiling = np.ptp(np.percentile(own, SPREAD_PERCENTILES)) / np.ptp(np.percentile(driver, SPREAD_PERCENTILES))
    asked = np.ptp(expression_signals(model.shape(sequence.expressions.numpy().astype(np.float64)))[:, 2])
    reach = asked / np.ptp(driver[sequence.indices]) / ceiling
    render = None if amplitude is None else amplitude / (reach * ceiling)
    return blink | {"mouth_ceiling": float(ceiling), "mouth_reach": float(reach), "mouth_render": render}


def cell(value) -> str:
    return "n/a" if value is None else f"{value:.2f}" if isinstance(value, float) else str(value)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("pairs", nargs="+", type=Path, help="RUN DATASET [RUN DATASET ...]")
    parser.add_argument("--through", nargs="+", default=["arkit", "face-models"], choices=["arkit", "face-models"])
    parser.add_argument("--frames", type=int, default=120, help="frames of each driver (default: 120)")
    parser.add_argument("--json", type=Path, default=Path("cross.json"), help="where to write the rows")
    args = parser.parse_args()
    if len(args.pairs) % 2:
        parser.error("give RUN DATASET pairs")
    keep_freed_memory()
    print("| avatar | driver | through | " + " | ".join(COLUMNS) + " |")
    print("|---" * (len(COLUMNS) + 3) + "|")
    rows = []
    for run, dataset in zip(args.pairs[::2], args.pairs[1::2]):
        for through in args.through:
            with tempfile.TemporaryDirectory() as tmp:
                cfg = DriveConfig(through=through, head_motion=False, max_frames=args.frames, fidelity=True,
                                  progress=False)
                try:
                    fidelity = render_driven(run, dataset, Path(tmp) / "cross.mp4", cfg)["fidelity"]
                except AvatarMavError as exc:  # a refused folder or setting: said in one line, the other pairs run
                    print(f"{run} driven by {dataset}: {exc}", file=sys.stderr)
                    continue
            row = {"avatar": str(run), "driver": str(dataset), "through": through, **fidelity,
                   **factors(run, dataset, cfg, fidelity.get("mouth_amplitude"))}
            row = {k: row.get(k) for k in ("avatar", "driver", "through", *COLUMNS)}
            rows.append(row)
            write_json(args.json, rows)
            print(f"| {run} | {dataset} | {through} | " + " | ".join(cell(row[c]) for c in COLUMNS) + " |",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
