"""Random corruptions of a run's files, fed to every command that reads them (docs/safety.md).

Each corruption is drawn (seeded) from edits that break a file's documented rules: a value of the wrong type,
out of range or not finite, a required key removed, a key the format does not have, the file cut short,
bytes that are not UTF-8, a nesting deeper than any parser allows. Whatever it is, ``train --resume``, ``eval``
and ``render`` must answer with one line and exit code 2, and leave the run and its dataset as they were.
"""

from __future__ import annotations

import json
import random
import shutil
from pathlib import Path

import pytest
from helpers import assert_refused, cli, snapshot

CASES_PER_FILE = 12

# Keys a corruption may remove: removing any other key leaves a valid file (optional fields have defaults,
# unknown top-level dataset keys are the producer's own and kept as they are).
REQUIRED = {
    "dataset.json": {"format", "version", "width", "height", "camera", "bbox_min", "bbox_max", "expression_dim",
                     "frames", "image", "rotation", "translation", "scale", "expression", "fx", "fy", "cx", "cy"},
    "config.json": {"dataset", "preset"},
}
# Where a new key is an error (config.json refuses unknown keys everywhere; a dataset keeps extra top-level keys).
STRICT_KEYS = {"dataset.json": False, "config.json": True}
EXTRA = {"dataset.json": {"source"}}  # the producer's own fields: anything goes there


def leaves(value, path=()):
    """Every ``(path, value)`` inside a JSON value, containers included."""
    yield path, value
    if isinstance(value, dict):
        for key, item in value.items():
            yield from leaves(item, path + (key,))
    elif isinstance(value, list):
        for index, item in enumerate(value):
            yield from leaves(item, path + (index,))


def wrong_value(value, rng: random.Random):
    """A replacement no field of the formats accepts in place of ``value``."""
    if isinstance(value, bool):
        return rng.choice(["true", 1.5, [True]])
    if isinstance(value, (int, float)):
        return rng.choice([str(value), True, float("nan"), float("inf"), -1e300, 1e300, [value], None])
    if isinstance(value, str):
        return rng.choice([7, [value], {"a": value}])
    if isinstance(value, list):
        return rng.choice([{}, "list", 3.0])
    if isinstance(value, dict):
        return rng.choice([[], "object", 2])
    return rng.choice([{}, "x"])  # null: only optional fields are null, and they take neither


def set_path(data, path, value) -> None:
    for key in path[:-1]:
        data = data[key]
    data[path[-1]] = value


def corrupt_json(text: str, name: str, rng: random.Random) -> bytes:
    data = json.loads(text)
    candidates = [(p, v) for p, v in leaves(data) if p and p[0] not in EXTRA.get(name, set())]
    # A null may sit in optional fields (run_id, occupancy, ray_chunk): only replace what is not null.
    candidates = [(p, v) for p, v in candidates if v is not None]
    kind = rng.choice(["value", "value", "value", "remove", "add", "cut", "bytes", "deep", "not an object"])
    if kind == "remove":
        removable = [p for p, _ in candidates if isinstance(p[-1], str) and p[-1] in REQUIRED[name]]
        path = rng.choice(removable)
        parent = data
        for key in path[:-1]:
            parent = parent[key]
        del parent[path[-1]]
    elif kind == "add" and STRICT_KEYS[name]:
        objects = [p for p, v in leaves(data) if isinstance(v, dict)]
        path = rng.choice(objects)
        target = data
        for key in path:
            target = target[key]
        target["unexpected_key"] = 1
    elif kind == "cut":
        body = text.rstrip()
        return body[: rng.randrange(1, len(body))].encode()
    elif kind == "bytes":
        raw = bytearray(text.encode())
        raw[rng.randrange(len(raw))] = 0xFF
        return bytes(raw)
    elif kind == "deep":
        path, _ = rng.choice(candidates)
        set_path(data, path, "@DEEP@")
        return json.dumps(data).replace('"@DEEP@"', "[" * 50_000 + "]" * 50_000).encode()
    elif kind == "not an object":
        return json.dumps([data]).encode()
    else:  # a value of the wrong type, out of range or not finite
        path, value = rng.choice(candidates)
        set_path(data, path, wrong_value(value, rng))
    return json.dumps(data).encode()


def corrupt_metrics(text: str, rng: random.Random) -> bytes:
    lines = text.splitlines()
    i = rng.randrange(len(lines))
    record = json.loads(lines[i])
    kind = rng.choice(["garbage", "type", "nan", "missing", "repeat", "blank", "appended"])
    if kind == "garbage":
        lines[i] = lines[i][: len(lines[i]) // 2]  # cut short, with more lines after it: not a crash
        if i == len(lines) - 1:
            lines.append(json.dumps(record))
    elif kind == "type":
        record[rng.choice(sorted(record))] = "text"
        lines[i] = json.dumps(record)
    elif kind == "nan":
        record[rng.choice(["loss", "psnr", "time_s"])] = float("nan")
        lines[i] = json.dumps(record)
    elif kind == "missing":
        del record[rng.choice(["step", "time_s", "loss", "psnr", "resolution"])]
        lines[i] = json.dumps(record)
    elif kind == "repeat":
        lines.insert(i, lines[i])  # a step logged twice
    elif kind == "blank":
        lines.insert(i, "")
    else:
        lines.append("{not json")
        lines.append(lines[0])
    return ("\n".join(lines) + "\n").encode()


def commands(run: Path, out: Path) -> list[list]:
    return [
        ["train", "--resume", run, "--device", "cpu"],
        ["eval", run, "--device", "cpu"],
        ["render", run, "--orbit", "--views", 2, "--out", out / "orbit.mp4", "--device", "cpu"],
    ]


@pytest.mark.parametrize("name", ["dataset.json", "config.json", "metrics.jsonl"])
def test_random_corruptions_are_refused_and_change_nothing(tiny_run, tmp_path, capsys, name):
    data, run = tiny_run
    path = data / name if name == "dataset.json" else run / name
    original = path.read_text()
    rng = random.Random(f"avatarmav-{name}")
    out = tmp_path / "out"
    out.mkdir()
    for case in range(CASES_PER_FILE):
        corrupted = corrupt_metrics(original, rng) if name == "metrics.jsonl" else corrupt_json(original, name, rng)
        path.write_bytes(corrupted)
        before = snapshot(run, data)
        for command in commands(run, out):
            assert_refused(cli(capsys, *command))
            assert snapshot(run, data) == before, (name, case, command, corrupted[:200])
            assert not any(out.iterdir()), command
    path.write_text(original)
    shutil.rmtree(out)
    assert cli(capsys, "eval", run, "--device", "cpu")[0] == 0  # the original files still work
