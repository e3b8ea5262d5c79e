"""Random corruptions of the files users share, fed to what reads them (docs/safety.md), and random requests to
the local server.

Each corruption is drawn (seeded) from edits that break a file's documented rules: a value of the wrong type,
out of range or not finite, a required key removed, a key the format does not have, the file cut short,
bytes that are not UTF-8, a nesting deeper than any parser allows. Whatever it is, ``train --resume``, ``eval``
and ``render`` must answer with one line and exit code 2, and leave the run and its dataset as they were; so
must ``batch`` for its ``batch.json``, ``load_export`` for an export and ``view --webcam`` for the face-mesh
cache. The server (loopback only) answers a random request with its file only when the request is one of its
own, and with an error status otherwise, printing nothing.
"""

from __future__ import annotations

import json
import random
import shutil
import socket
from pathlib import Path
from urllib.parse import urlsplit

import pytest
from helpers import assert_refused, cli, snapshot

CASES_PER_FILE = 12

# Keys a corruption may remove: removing any other key leaves a valid file (optional fields have defaults,
# unknown top-level dataset keys are the producer's own and kept as they are).
REQUIRED = {
    "dataset.json": {"format", "version", "width", "height", "camera", "bbox_min", "bbox_max", "expression_dim",
                     "frames", "image", "rotation", "translation", "scale", "expression", "fx", "fy", "cx", "cy"},
    "config.json": {"dataset", "preset"},
    "avatar.json": {"format", "version", "bbox_min", "bbox_max", "camera", "mean_pose", "samples_per_ray", "fps",
                    "occupancy_active", "tensors", "tensors_sha256", "fx", "fy", "cx", "cy", "width", "height",
                    "rotation", "translation", "scale", "dtype", "shape", "offset", "length"},
    "batch.json": {"pipeline", "subjects"},
}
# Where a new key is an error (config.json, avatar.json and batch.json refuse unknown keys everywhere: a batch's
# pipeline settings must be the command's; a dataset keeps extra top-level keys).
STRICT_KEYS = {"dataset.json": False, "config.json": True, "avatar.json": True, "batch.json": True}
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


# ---------------------------------------------------------------------------------------------- exports


def exported(tiny_run, tmp_path) -> Path:
    from avatarmav.use.export import export_avatar
    from avatarmav.use.config import ExportConfig

    export_avatar(tiny_run[1], tmp_path / "web", ExportConfig(device="cpu"), progress=False)
    return tmp_path / "web"


def assert_export_refused(folder: Path, case) -> None:
    from avatarmav.use.export import ExportError, load_export

    with pytest.raises(ExportError) as refusal:
        load_export(folder)
    assert "\n" not in str(refusal.value), case


def test_random_corruptions_of_an_export_manifest_are_refused(tiny_run, tmp_path):
    web = exported(tiny_run, tmp_path)
    path = web / "avatar.json"
    original = path.read_text()
    rng = random.Random("avatarmav-avatar.json")
    for case in range(CASES_PER_FILE):
        corrupted = corrupt_json(original, "avatar.json", rng)
        path.write_bytes(corrupted)
        assert_export_refused(web, (case, corrupted[:200]))


def test_random_corruptions_of_an_export_tensor_file_are_refused(tiny_run, tmp_path):
    """avatar.bin damaged, and damaged with the manifest's SHA-256 made to fit (as a crafted export would)."""
    import hashlib

    import numpy as np

    web = exported(tiny_run, tmp_path)
    blob, manifest = (web / "avatar.bin").read_bytes(), json.loads((web / "avatar.json").read_text())
    floats = [e for e in manifest["tensors"].values() if e["dtype"] == "float32"]
    end = max(e["offset"] + e["length"] for e in manifest["tensors"].values())
    rng = random.Random("avatarmav-avatar.bin")
    for case in range(CASES_PER_FILE):
        data = bytearray(blob)
        kind = rng.choice(["flip", "cut", "append", "empty", "nan", "cut", "nan"])
        if kind == "flip":
            data[rng.randrange(len(data))] ^= 0xFF
        elif kind == "cut":
            del data[rng.randrange(end) :]
        elif kind == "append":
            data += b"\0" * rng.randrange(1, 64)
        elif kind == "empty":
            data = bytearray()
        else:
            entry = rng.choice(floats)
            at = entry["offset"] + 4 * rng.randrange(entry["length"] // 4)
            data[at : at + 4] = np.array([rng.choice([np.nan, np.inf, -np.inf])], "<f4").tobytes()
        (web / "avatar.bin").write_bytes(bytes(data))
        fitted = dict(manifest, tensors_sha256=hashlib.sha256(bytes(data)).hexdigest())
        for document in (manifest, fitted):
            (web / "avatar.json").write_text(json.dumps(document))
            if kind in ("flip", "append") and document is fitted:
                continue  # random bytes in a grid, or padding after the last tensor: still an avatar
            assert_export_refused(web, (case, kind, document is fitted))


# ---------------------------------------------------------------------------------------------- batch.json


def test_random_corruptions_of_a_batch_json_are_refused_and_write_nothing(tmp_path, capsys):
    from avatarmav.app.batch import open_batch
    from avatarmav.app.config import BatchConfig

    video = tmp_path / "clip.mp4"
    video.write_bytes(b"x")
    out = tmp_path / "out"
    open_batch(out, BatchConfig(), [video], overwrite=False)
    path = out / "batch.json"
    original = path.read_text()
    rng = random.Random("avatarmav-batch.json")
    hostile = ["../../x", "/tmp/x", "..", ".", ".x", "a/b", "a\\b", "logs", "summary.csv", "", "x" * 300, "é"]
    for case in range(CASES_PER_FILE):
        if case % 3 == 2:  # a subject named as what is not one folder of OUT
            data = json.loads(original)
            data["subjects"] = {rng.choice(hostile): str(video)}
            corrupted = json.dumps(data).encode()
        else:
            corrupted = corrupt_json(original, "batch.json", rng)
        path.write_bytes(corrupted)
        before = snapshot(tmp_path)
        assert_refused(cli(capsys, "batch", video, out))
        assert snapshot(tmp_path) == before, (case, corrupted[:200])
        assert sorted(p.name for p in out.iterdir()) == [".avatarmav", "batch.json", "logs"]


# ---------------------------------------------------------------------------------------------- the face mesh


def test_random_damage_to_the_face_mesh_cache_is_refused(fake_face_mesh, tiny_run, tmp_path, monkeypatch, capsys):
    import os

    from avatarmav.app import webcam

    tarball, files = fake_face_mesh
    cache = tmp_path / "cache"
    monkeypatch.setenv(webcam.FACE_MESH.env, str(cache))
    rng = random.Random("avatarmav-face-mesh")
    for case in range(CASES_PER_FILE):
        webcam.FACE_MESH.install(tarball.read_bytes())
        name = rng.choice(sorted(files))
        path, kind = cache / name, rng.choice(["flip", "cut", "append", "empty", "link", "fifo", "folder", "gone"])
        data = bytearray(files[name])
        path.unlink()
        if kind == "flip":
            data[rng.randrange(len(data))] ^= 0x01
        elif kind == "cut":
            del data[rng.randrange(len(data)) :]
        elif kind == "append":
            data += b"//"
        elif kind == "empty":
            data = bytearray()
        if kind == "link":  # the very bytes, through a link
            (tmp_path / "linked").write_bytes(files[name])
            path.symlink_to(tmp_path / "linked")
        elif kind == "fifo":
            os.mkfifo(path)
        elif kind == "folder":
            path.mkdir()
        elif kind != "gone":
            path.write_bytes(bytes(data))
        assert_refused(cli(capsys, "view", tiny_run[1], "--webcam", "--no-browser", "--port", "1"), "face")
        shutil.rmtree(cache)


# ---------------------------------------------------------------------------------------------- the server

REQUESTS = 300
FILES = {"index.html": b"<!DOCTYPE html>page", "avatar.json": b"{}", "avatar.bin": b"\0" * 64,
         "face_mesh/face_mesh.js": b"// mesh"}


def random_request(rng: random.Random, port: int) -> tuple[bytes, bool, str]:
    """A request, whether the server may answer it with a file (one of its own, by one of its own pages), and
    the path asked for."""
    method = rng.choice(["GET", "GET", "GET", "HEAD", "POST", "PUT", "DELETE", "OPTIONS", "PROPFIND", "get"])
    path = rng.choice([f"/{name}" for name in FILES] + [
        "/", "/../avatar.bin", "/%2e%2e/avatar.bin", "/face_mesh/../avatar.bin", "/avatar.bin%00", "//avatar.bin",
        "/avatar.bin?x=1", "/avatar.bin#frag", "/AVATAR.BIN", "/face_mesh/", "/report", "*", "/" + "a" * 5000,
        "/\u00e9".encode().decode("latin-1"), "http://127.0.0.1/avatar.bin", "/index.html/.."])
    own = rng.random() < 0.6
    host = f"127.0.0.1:{port}" if own else rng.choice([
        "attacker.example", f"attacker.example:{port}", "127.0.0.1", f"127.0.0.1:{port + 1}", "", f"localhost:{port}",
        f"127.0.0.1:{port}\x00evil", "[::1]"])
    headers = [f"Host: {host}"] if rng.random() < 0.95 else []
    origin = rng.choice([None, None, f"http://127.0.0.1:{port}", "http://attacker.example", "null"])
    site = rng.choice([None, None, "same-origin", "none", "cross-site", "same-site"])
    headers += [f"Origin: {origin}"] * (origin is not None) + [f"Sec-Fetch-Site: {site}"] * (site is not None)
    junk = rng.choice([0, 0, 3, 150])  # beyond 100 headers, the request is refused (431)
    headers += [f"X-Junk-{i}: {'y' * rng.randrange(200)}" for i in range(junk)]
    version = rng.choice(["HTTP/1.1", "HTTP/1.0", "HTTP/1.1", "HTTP/2.0", "HTTP/x"])
    line = f"{method} {path} {version}"
    raw = ("\r\n".join([line, *headers]) + "\r\n\r\n").encode("latin-1")
    clean = urlsplit(path).path
    allowed = (method in ("GET", "HEAD") and clean in {f"/{n}" for n in FILES} and version in ("HTTP/1.1", "HTTP/1.0")
               and bool(headers) and host in (f"127.0.0.1:{port}", f"localhost:{port}") and junk < 90
               and origin in (None, f"http://127.0.0.1:{port}") and site in (None, "same-origin", "none"))
    if rng.random() < 0.1:  # not HTTP at all
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))), False, clean
    return raw, allowed, clean


def exchange(connection, raw: bytes) -> bytes:
    """Send ``raw`` on a socket and read the answer to its end. A server that refuses a request may answer and
    close before it has read all of it: the socket may then be gone for the rest of the request, or reset."""
    chunks = []
    with connection:
        try:
            connection.sendall(raw)
            connection.shutdown(socket.SHUT_WR)
        except OSError:
            pass
        try:
            chunks.extend(iter(lambda: connection.recv(65536), b""))
        except ConnectionResetError:
            pass
    return b"".join(chunks)


def test_random_requests_get_a_file_only_when_they_are_the_servers_own(capfd):
    import threading
    import time

    from avatarmav.app.serve import PageServer

    server = PageServer(FILES)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    rng = random.Random("avatarmav-server")
    started = time.monotonic()
    try:
        for case in range(REQUESTS):
            raw, allowed, path = random_request(rng, server.server_port)
            answer = exchange(socket.create_connection(("127.0.0.1", server.server_port), timeout=10), raw)
            status = answer.split(b" ", 2)[1] if answer.startswith(b"HTTP/") else b""
            if status == b"200":
                assert allowed, (case, raw[:300])
                body = answer.split(b"\r\n\r\n", 1)[1]
                assert body in (FILES[path.lstrip("/")], b""), case  # its file, or nothing (HEAD)
            else:
                assert not allowed, (case, raw[:300], answer[:100])
    finally:
        server.shutdown()
        server.server_close()
    assert time.monotonic() - started < 60
    assert capfd.readouterr() == ("", "")
