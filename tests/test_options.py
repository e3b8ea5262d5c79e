"""The command line generated from the configs (app/options.py, app/cli.py's table): flags, help, defaults and
checks; every field of a command's configs, nested ones included, is a flag with its comment as help; a field
marks its own flag's name or that it has none; the flags of earlier versions remain; and parsing needs neither
torch nor the image libraries."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from dataclasses import field, replace
from typing import Annotated, Literal

import pytest
from pydantic import Field

from avatarmav.app.cli import COMMANDS, TRAINING, build_parser
from avatarmav.app.options import ConfigOptions, field_docs
from avatarmav.avatar.config import PRESETS, RunConfig
from avatarmav.core.errors import ConfigError
from avatarmav.core.validation import NO_FLAG, Flag, PositiveInt, config


@config
class Toy:
    """A config as the stages write them."""

    width: Annotated[PositiveInt, Flag("--size")] = 64  # image width, px
    # how the samples are placed
    mode: Literal["fast", "exact"] = "fast"
    limit: PositiveInt | None = None  # stop after this many; None: never
    ratio: Annotated[float, Field(gt=0, le=1)] = 0.5
    verbose: bool = False  # print every step, 100 % of them


@config
class Child(Toy):
    """Overrides a default and documents it anew."""

    width: Annotated[PositiveInt, Flag("--child-width")] = 32  # image width of the child, px


@config
class Family:
    """Two configs nested, whose fields share a name: apart by their flags."""

    own: Toy = field(default_factory=lambda: Toy(width=128))
    child: Child = field(default_factory=Child)


def parser_for(*options: ConfigOptions) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="toy")
    for option in options:
        option.add_to(parser)
    return parser


def test_help_comes_from_the_field_comments_and_defaults_from_the_config():
    docs = field_docs(Toy)
    assert docs == {"width": "image width, px", "mode": "how the samples are placed",
                    "limit": "stop after this many; None: never", "ratio": "", "verbose": "print every step, 100 % of them"}
    assert field_docs(Child)["width"] == "image width of the child, px"
    text = parser_for(ConfigOptions(Toy)).format_help()
    flat = " ".join(text.split())
    for fragment in ("--size N image width, px (default: 64)", "--mode {fast,exact} how the samples are placed "
                     "(default: fast)", "--limit N stop after this many (default: never)", "--ratio X (default: 0.5)",
                     "--verbose, --no-verbose print every step, 100 % of them (default: off)"):
        assert fragment in flat


def test_flags_not_given_keep_the_configs_defaults_and_given_ones_are_checked_by_it():
    options = ConfigOptions(Toy, ("width", "mode", "limit"))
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
    own, family = ConfigOptions(Toy, ("width",), base=base), ConfigOptions(Family, ("child",))
    parser = parser_for(own, family)
    assert "(default: 128)" in " ".join(parser.format_help().split())
    args = parser.parse_args(["--child-width", "16"])
    assert own.build(args) == base and family.build(args) == Family(child=Child(width=16))
    assert own.given(args) == {} and family.given(args) == {"child.width": 16}


def test_non_finite_numbers_are_refused_when_parsed():
    parser = parser_for(ConfigOptions(Toy, ("ratio",)))
    with pytest.raises(SystemExit):
        parser.parse_args(["--ratio", "nan"])
    assert parser.parse_args(["--ratio", "0.25"]).ratio == 0.25


@config
class Inner:
    """A nested config."""

    width: PositiveInt = 3  # how wide
    kind: Annotated[str, Field(pattern="^(a|b)$"), Flag("--inner-kind")] = "a"  # which one


@config
class Outer:
    """The outer config."""

    steps: PositiveInt = 10  # how many steps
    inner: Inner = field(default_factory=Inner)
    secret: Annotated[int, NO_FLAG] = 0  # set by code
    switch: bool = False  # a switch
    pairs: tuple[int, ...] = (1, 2)  # no flag: not a scalar


def parse(options: ConfigOptions, *argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    options.add_to(parser)
    return parser.parse_args(list(argv))


def test_every_scalar_field_of_nested_configs_is_a_flag_with_its_comment():
    options = ConfigOptions(Outer)
    assert options.names() == ["steps", "inner.width", "inner.kind", "switch"]
    parser = argparse.ArgumentParser()
    options.add_to(parser)
    helps = {a.option_strings[0]: a.help for a in parser._actions if a.option_strings[1:2] != ["--help"]}
    assert helps["--steps"] == "how many steps (default: 10)"
    assert helps["--width"] == "how wide (default: 3)" and helps["--inner-kind"] == "which one (default: a)"
    assert "--secret" not in helps and "--pairs" not in helps
    assert "inner (Inner): A nested config:\n  --width" in parser.format_help()  # a nested config's own heading
    built = options.build(parse(options, "--width", "5", "--switch"))
    assert built == Outer(inner=Inner(width=5), switch=True)
    assert options.nested(parse(options, "--inner-kind", "b")) == {"inner": {"kind": "b"}}


def test_a_refused_value_names_its_flag_even_in_a_nested_config():
    options = ConfigOptions(Outer)
    with pytest.raises(ConfigError, match=r"^--inner-kind .*'c'"):
        options.build(parse(options, "--inner-kind", "c"))
    with pytest.raises(ConfigError, match=r"^--width .*greater than or equal to 1"):
        options.build(parse(options, "--width", "0"))


def test_subsets_bases_and_alternatives():
    assert ConfigOptions(Outer, exclude=("inner.kind",)).names() == ["steps", "inner.width", "switch"]
    assert ConfigOptions(Outer, fields=("inner",)).names() == ["inner.width", "inner.kind"]
    base = Outer(steps=7, inner=Inner(width=9))
    assert ConfigOptions(Outer, base=base).build(parse(ConfigOptions(Outer), "--steps", "8")) == Outer(
        steps=8, inner=Inner(width=9))
    options = ConfigOptions(Outer, alternatives=(("small", Outer(steps=1)), ("big", Outer(steps=100))))
    parser = argparse.ArgumentParser()
    options.add_to(parser)
    helps = {a.option_strings[0]: a.help for a in parser._actions}
    assert helps["--steps"] == "how many steps (default: small: 1, big: 100)"
    assert helps["--width"] == "how wide (default: 3)"  # the same in both: one value


def test_two_fields_with_one_flag_are_refused_when_the_parser_is_built():
    parser = argparse.ArgumentParser()
    ConfigOptions(Outer).add_to(parser)
    with pytest.raises(argparse.ArgumentError, match="conflicting"):
        ConfigOptions(Inner).add_to(parser)


def test_every_flag_of_every_command_explains_itself():
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    bare = [f"{name} {a.option_strings[0]}" for name, p in sub.choices.items() for a in p._actions
            if a.option_strings and (not a.help or a.help.startswith("(default"))]
    assert not bare, f"flags without help (a config field without a comment): {bare}"
    assert [c.name for c in COMMANDS] == [n for n in sub.choices if n != "get-face-mesh"]


# The flags of the command line before it was derived from the configs (2026-12-22): each must stay.
EARLIER_FLAGS = {
    "demo": "--seed --seconds --size --max-frames --preset --motion --iterations --rays --max-minutes "
            "--render-resolution --samples --self-frames --orbit-views --drive-frames --device --drive --overwrite",
    "run": "--size --max-frames --preset --motion --iterations --rays --max-minutes --render-resolution --samples "
           "--self-frames --orbit-views --drive-frames --device --drive --overwrite",
    "batch": "--size --max-frames --preset --motion --iterations --rays --max-minutes --render-resolution --samples "
             "--self-frames --orbit-views --drive-frames --device --drive --address --prepare-cpus --train-cpus "
             "--train-gpus --retries --dashboard --overwrite",
    "synth": "--frames --size --seed --overwrite",
    "preprocess": "--size --start --stop --stride --max-frames --fov --eval-fraction --overlay-video --overwrite",
    "train": "--preset --motion --precision --iterations --rays --samples --seed --checkpoint-every "
             "--distortion-weight --device --max-minutes --resume",
    "eval": "--resolution --samples --device --fidelity",
    "render": "--resolution --samples --device --png-dir --drive --arkit --write-arkit --orbit --view --out --frames "
              "--through --head-motion --side-by-side --max-frames --fidelity --fps --yaw --pitch --expression --views",
    "export": "--grid-bits --single-file --drive --drive-frames --drive-head-motion --device --overwrite",
    "view": "--grid-bits --drive --drive-frames --drive-head-motion --device --port --no-browser --webcam",
    "get-models": "--from",
    "report": "--out",
    "clip": "--seed --seconds",
}


def test_the_earlier_flags_remain():
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, flags in EARLIER_FLAGS.items():
        known = set(sub.choices[name]._option_string_actions)
        assert not set(flags.split()) - known, f"{name} lost {sorted(set(flags.split()) - known)}"


def test_train_flags_reach_the_run_config_over_the_preset():
    args = build_parser().parse_args(["train", "data", "run", "--preset", "cpu", "--offset-weight", "0.5",
                                      "--warmup", "64", "--appearance-resolution", "32", "--rays", "128"])
    given = TRAINING.nested(args)
    assert given == {"preset": "cpu", "model": {"appearance_resolution": 32},
                     "train": {"offset_weight": 0.5, "rays_per_batch": 128, "occupancy": {"warmup": 64}}}
    config = replace(TRAINING, base=RunConfig.from_preset("data", "cpu")).build(args)  # as cmd_train builds it
    assert (config.train.offset_weight, config.train.rays_per_batch, config.train.occupancy.warmup) == (0.5, 128, 64)
    assert config.train.iterations == PRESETS["cpu"].train.iterations and config.model.appearance_resolution == 32


PARSE_ONLY = """
import sys
from avatarmav.app.cli import main
try:
    code = main(sys.argv[1:])
except SystemExit as exc:
    code = exc.code
heavy = sorted(m for m in ("torch", "cv2", "mediapipe", "av", "PIL", "scipy") if m in sys.modules)
print(json.dumps({"code": code, "heavy": heavy}))
"""


@pytest.mark.parametrize("argv", [["--help"], ["train", "--help"], ["render", "--help"], ["demo", "--help"],
                                  ["train", "data", "run", "--rays", "0"], ["eval", "run", "--samples", "-1"],
                                  ["preprocess", "v.mp4", "out", "--fov", "500"], ["render", "run", "--yaw", "x"]])
def test_parsing_and_refusals_need_no_torch(argv):
    result = subprocess.run([sys.executable, "-c", "import json\n" + PARSE_ONLY, *argv], capture_output=True,
                            text=True, timeout=60)
    outcome = json.loads(result.stdout.strip().splitlines()[-1])
    assert outcome["heavy"] == [], result.stderr
    assert outcome["code"] == (0 if "--help" in argv else 2)
    assert "Traceback" not in result.stderr
    if argv[-2:] == ["--rays", "0"]:
        assert "--rays must be" in result.stderr or "--rays" in result.stderr
