"""The command line generated from the configs (app/options.py): flags, help, defaults, checks."""

from __future__ import annotations

import argparse
from typing import Annotated, Literal

import pytest
from pydantic import Field

from avatarmav.app.options import ConfigOptions, field_docs
from avatarmav.core.errors import ConfigError
from avatarmav.core.validation import PositiveInt, config


@config
class Toy:
    """A config as the stages write them."""

    width: PositiveInt = 64  # image width, px
    # how the samples are placed
    mode: Literal["fast", "exact"] = "fast"
    limit: PositiveInt | None = None  # stop after this many; None: never
    ratio: Annotated[float, Field(gt=0, le=1)] = 0.5
    verbose: bool = False  # print every step


@config
class Child(Toy):
    """Overrides a default and documents it anew."""

    width: PositiveInt = 32  # image width of the child, px


def parser_for(*options: ConfigOptions) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="toy")
    for option in options:
        option.add_to(parser)
    return parser


def test_help_comes_from_the_field_comments_and_defaults_from_the_config():
    docs = field_docs(Toy)
    assert docs == {"width": "image width, px", "mode": "how the samples are placed",
                    "limit": "stop after this many; None: never", "ratio": "", "verbose": "print every step"}
    assert field_docs(Child)["width"] == "image width of the child, px"
    text = parser_for(ConfigOptions(Toy, flags={"width": "--size"})).format_help()
    flat = " ".join(text.split())
    for fragment in ("--size N image width, px (default: 64)", "--mode {fast,exact} how the samples are placed "
                     "(default: fast)", "--limit N stop after this many (default: never)", "--ratio X (default: 0.5)",
                     "--verbose, --no-verbose print every step (default: off)"):
        assert fragment in flat


def test_flags_not_given_keep_the_configs_defaults_and_given_ones_are_checked_by_it():
    options = ConfigOptions(Toy, ("width", "mode", "limit"), flags={"width": "--size"})
    parser = parser_for(options)
    assert options.build(parser.parse_args([])) == Toy()
    assert options.build(parser.parse_args(["--size", "8", "--limit", "3"]), verbose=True) == Toy(
        width=8, limit=3, verbose=True)
    with pytest.raises(ConfigError, match=r"^--size 0: Input should be greater than or equal to 1$"):
        options.build(parser.parse_args(["--size", "0"]))
    with pytest.raises(SystemExit):
        parser.parse_args(["--mode", "slow"])  # not a choice: argparse's own one-line error
    with pytest.raises(SystemExit):
        parser.parse_args(["--ratio", "0.1"])  # not among the chosen fields


def test_a_base_instance_gives_the_defaults_and_two_configs_share_a_parser_apart():
    base = Toy(width=128)
    own, child = ConfigOptions(Toy, ("width",), base=base), ConfigOptions(Child, ("width",), dest_prefix="child.",
                                                                           flags={"width": "--child-width"})
    parser = parser_for(own, child)
    assert "(default: 128)" in " ".join(parser.format_help().split())
    args = parser.parse_args(["--child-width", "16"])
    assert own.build(args) == base and child.build(args) == Child(width=16)
    assert own.given(args) == {} and child.given(args) == {"width": 16}


def test_non_finite_numbers_are_refused_when_parsed():
    parser = parser_for(ConfigOptions(Toy, ("ratio",)))
    with pytest.raises(SystemExit):
        parser.parse_args(["--ratio", "nan"])
    assert parser.parse_args(["--ratio", "0.25"]).ratio == 0.25
