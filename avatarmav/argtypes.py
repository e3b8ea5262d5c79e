"""argparse value types that reject impossible numbers with a clear message, and options shared by commands."""

from __future__ import annotations

import argparse
import math


def positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive whole number, got {text}")
    return value


def non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be zero or a positive whole number, got {text}")
    return value


def finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value


def positive_float(text: str) -> float:
    value = finite_float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def add_rendering_options(parser: argparse.ArgumentParser) -> None:
    """``--resolution``, ``--samples`` and ``--device``: how the commands that render a run render it."""
    parser.add_argument("--resolution", type=positive_int, help="image width in pixels (default: the run's final "
                        "training width; at most the dataset's)")
    parser.add_argument("--samples", type=positive_int, help="samples per ray (default: the run's)")
    add_device_option(parser)


def add_device_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default="auto", help="cpu, cuda, cuda:N or auto (default: auto, a GPU when "
                        "present)")
