"""The tracked dataset's on-disk format (docs/dataset-format.md): its name and version, its files and the split's
default. Without torch, so that the configs which name them (capture/config.py, avatar/config.py) and the command
line read it in an instant; the dataset itself is core/dataset.py, its dataset.json's schema core/datasetschema.py."""

import math

FORMAT_NAME = "avatarmav-tracked-dataset"
FORMAT_VERSION = 1
DATASET_FILE = "dataset.json"
MAX_DATASET_FILE_BYTES = 1 << 28  # 256 MiB: a dataset.json of 400,000 frames; beyond, not a file avatarmav reads
FRAMES_DIR = "frames"
DEFAULT_EVAL_FRACTION = 0.15  # share of the frames, at the end of the video, held out for evaluation
DEFAULT_FPS = 25.0  # a dataset's frame rate where its file gives none (informative)
# expression coefficients per frame: of the datasets avatarmav makes (tracking, synth), so of its models by default
DEFAULT_EXPRESSION_DIM = 32
MAX_EXPRESSION_DIM = 1024  # the most a dataset may hold
# Files `avatarmav preprocess` adds to a dataset (docs/preprocessing.md).
FACE_MODEL_FILE = "face_model.npz"
ARKIT_FILE = "arkit.csv"  # each frame's ARKit blendshapes and head angles (core/arkit.py's Live Link Face layout)
LANDMARKS_FILE = "landmarks.npz"
PREPROCESS_REPORT_FILE = "report.json"
CONTACT_SHEET_FILE = "contact_sheet.png"
OVERLAY_FILE = "overlay.mp4"


def num_eval_frames(eval_fraction: float, num_frames: int) -> int:
    """The held-out frames of the split, ``ceil(eval_fraction * num_frames)``, immune to float round-off
    (0.14 * 100 is 14.000000000000002)."""
    return math.ceil(round(eval_fraction * num_frames, 6))
