"""``avatarmav batch VIDEO... OUT``: many portrait videos through ``avatarmav run``'s pipeline on Ray, and the
table across subjects (docs/batch.md).

OUT holds:

    .avatarmav          marker: avatarmav made this folder (fileio.py, ownership)
    batch.json          the settings and the subjects (name -> video), checked when the command runs again
    SUBJECT/            one pipeline folder per video, as ``avatarmav run VIDEO OUT/SUBJECT`` makes it
    logs/SUBJECT.log    what the subject's tasks printed
    summary.csv, .json  a row per subject (frames, seconds per stage, held-out PSNR, SSIM, LPIPS, expression
                        fidelity) and the mean over the finished ones
    report.html         that table, linking each subject's report

Each subject is two Ray tasks: its preprocessing, then the rest (training, eval, renders, report). Both are
``run_pipeline`` calls on the subject's folder, so a task that dies and is retried continues from the stages
and the checkpoint it left, and the same command run again skips finished subjects. Training needs the most:
the driver keeps as many trainings running as the cluster has room for (:func:`training_slots`) and as many
subjects preprocessed ahead, so that preprocessing overlaps training without piling up.
"""

from __future__ import annotations

import contextlib
import csv
import io
import logging
import math
import os
import re
import socket
import traceback
from collections import deque
from dataclasses import asdict, replace
from pathlib import Path
from typing import Annotated

from pydantic import Field, with_config
from tqdm import tqdm
from typing_extensions import TypedDict

from ..avatar.runfolder import EVAL_DIR, REPORT_FILE, SUMMARY_FILE
from ..core.errors import AvatarMavError, OutputError
from ..core.fileio import (
    FolderKind,
    atomic_path,
    check_output_folder,
    check_replaceable,
    check_tree,
    folder_kind,
    mark_folder,
    one_line,
    open_for_append,
    read_file,
    remove_owned_folder,
    require_utf8_name,
    write_json,
)
from ..core.resources import OUT_OF_MEMORY, keep_freed_memory, usable_cores
from ..core.validation import STRICT, differences, parse_json
from ..core.video import VIDEO_SUFFIXES, check_video_file
from ..use.evalfiles import EvalSummary
from ..use.fidelity import MEASURES as FIDELITY_MEASURES
from .config import BatchConfig, PipelineConfig
from .pipeline import finished, run_pipeline
from .pipelinefolder import MAX_STATE_BYTES, PIPELINE_FOLDER, RUN_DIR, STATE_FILE, current_names, read_state
from .report import render_batch_html
from .reportdata import read_part

BATCH_FILE, SUMMARY_CSV, SUMMARY_JSON, LOGS_DIR = "batch.json", "summary.csv", "summary.json", "logs"
BATCH_FOLDER = FolderKind("batch", (BATCH_FILE, SUMMARY_CSV, SUMMARY_JSON, REPORT_FILE, f"{LOGS_DIR}/*.log")
                          ).with_folder("*", PIPELINE_FOLDER)
RESERVED = {BATCH_FILE, SUMMARY_CSV, SUMMARY_JSON, REPORT_FILE, LOGS_DIR}  # no subject is named so
EXTRA = "pip install -e '.[batch]'"  # where Ray comes from
WORKER_DIED = "its worker died (killed, or out of memory)"
OBJECT_STORE_BYTES = 128 << 20
METRICS = ("psnr", "ssim", "lpips", *FIDELITY_MEASURES)  # of the subject's eval/summary.json (use/evalfiles.py)
STAGE_COLUMNS = {"preprocess": ("preprocess", "preprocess driver"), "train": ("train",), "eval": ("eval",),
                 "render": ("render self", "render orbit", "render driven")}  # seconds columns: their stages
COLUMNS = ("subject", "video", "status", "error", "frames", "steps", *METRICS, "registered_psnr",
           *(f"seconds_{name}" for name in STAGE_COLUMNS), "seconds_total")


# ---------------------------------------------------------------------------------------------- inputs


def collect_videos(inputs: list[Path]) -> list[Path]:
    """The videos named by ``inputs``: video files, folders (their video files, by name) and ``.txt`` lists (a
    path per line, relative to the list; blank lines and ``#`` comments skipped). A path that does not exist is
    refused here, before any work; a file that is not a video gets its error in its subject's row."""
    videos: list[Path] = []
    for path in map(Path, inputs):
        if path.is_dir():
            found = sorted(p for p in path.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES and p.is_file())
            if not found:
                raise AvatarMavError(f"{path} holds no video ({', '.join(VIDEO_SUFFIXES)})")
            videos += found
        elif path.suffix.lower() == ".txt" and path.is_file():
            lines = (line.split("#", 1)[0].strip() for line in path.read_text(errors="replace").splitlines())
            videos += [path.parent / line for line in lines if line]
        else:
            videos.append(path)
    for video in videos:  # a name found in a folder or a list, before anything is made
        require_utf8_name(video, AvatarMavError)
    missing = [str(v) for v in videos if not v.exists()]
    if missing:
        raise AvatarMavError(f"no such video: {', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}")
    unique = list(dict.fromkeys(v.resolve() for v in videos))
    if not unique:
        raise AvatarMavError("no videos given")
    return unique


def subject_names(videos: list[Path], known: dict[str, str]) -> dict[str, Path]:
    """A folder name per video: its file name's stem (letters, digits, ``.-_``, not starting with a dot, at most
    MAX_NAME characters), numbered where two clash; the names of a previous run (``known``: name -> video) kept."""
    names = {name: Path(video) for name, video in known.items() if Path(video) in videos}
    taken = set(known)
    for video in videos:
        if video in names.values():
            continue
        stem = re.sub(r"[^A-Za-z0-9._-]+", "_", video.stem).strip("._")[: MAX_NAME - 8] or "video"
        name, n = stem, 1
        while name in taken or name in RESERVED:
            n += 1
            name = f"{stem}-{n}"
        names[name] = video
        taken.add(name)
    return names


# ---------------------------------------------------------------------------------------------- OUT

MAX_NAME = 128
# A subject's name is a folder and a log file in OUT: one name, never a path (no "/", no leading dot: not ".."),
# and none of OUT's own files.
SubjectName = Annotated[str, Field(pattern=rf"^[A-Za-z0-9_-][A-Za-z0-9._-]{{0,{MAX_NAME - 1}}}$")]


@with_config(STRICT)
class BatchState(TypedDict):
    """``batch.json``: the pipeline settings and the subjects (folder name -> video)."""

    pipeline: dict
    subjects: dict[SubjectName, Annotated[str, Field(min_length=1, max_length=4096)]]


def read_batch_state(path: Path) -> dict:
    """The checked content of a ``batch.json``; AvatarMavError with one line when it is damaged or names a
    subject as what is not one folder name of OUT."""
    state = parse_json(BatchState, read_file(path, AvatarMavError, max_bytes=MAX_STATE_BYTES), str(path),
                       AvatarMavError)
    reserved = sorted(set(state["subjects"]) & RESERVED)
    if reserved:
        raise AvatarMavError(f"{path} is not valid: subject {reserved[0]!r} is the name of one of the batch's files")
    return current_names(dict(state))


def plan_batch(out: Path, cfg: BatchConfig, videos: list[Path], overwrite: bool) -> tuple[dict[str, Path], dict]:
    """The subjects of a batch in OUT (name -> video) and those a previous run of it named (name -> video), once
    OUT is known to be new, empty, replaceable (``overwrite``) or a batch to continue with the same pipeline
    settings (other videos may be added). Nothing is written."""
    out = Path(out)
    path = out / BATCH_FILE
    known: dict[str, str] = {}
    if out.is_dir() and not out.is_symlink() and any(out.iterdir()):
        if overwrite:
            check_replaceable(out, BATCH_FOLDER, videos)
        elif folder_kind(out) != BATCH_FOLDER.name or not path.is_file():
            raise OutputError(f"{out} exists and was not made by avatarmav batch: choose a new folder")
        else:
            check_tree(out, OutputError)  # written into again: nothing in it may lead outside it
            state = read_batch_state(path)
            settings = asdict(cfg.pipeline)
            if state["pipeline"] != settings:
                changed = ", ".join(differences(state["pipeline"], settings))
                raise AvatarMavError(f"{out} was made with other settings (changed: {changed}); pass --overwrite "
                                     "to start again, or repeat the first command to continue it")
            known = dict(state["subjects"])
    else:
        check_output_folder(out, BATCH_FOLDER, overwrite=None)
    return subject_names(videos, known), known


def write_batch(out: Path, cfg: BatchConfig, subjects: dict[str, Path], known: dict, overwrite: bool) -> None:
    """Make OUT (in place of an old batch with ``overwrite``), or continue it: its marker, ``batch.json`` with
    every subject, ``logs/``."""
    out = Path(out)
    if overwrite and out.is_dir() and any(out.iterdir()):
        remove_owned_folder(out, BATCH_FOLDER, subjects.values())
    elif known:
        print(f"continuing in {out}: finished subjects are skipped")
    if not out.is_dir() or not any(out.iterdir()):
        check_output_folder(out, BATCH_FOLDER, overwrite=None)
        out.mkdir(parents=True, exist_ok=True)
        mark_folder(out, BATCH_FOLDER)
    write_json(out / BATCH_FILE, {"pipeline": asdict(cfg.pipeline),
                                  "subjects": {**known, **{k: str(v) for k, v in subjects.items()}}})
    (out / LOGS_DIR).mkdir(exist_ok=True)


def open_batch(out: Path, cfg: BatchConfig, videos: list[Path], overwrite: bool) -> dict[str, Path]:
    """Make OUT or continue the batch in it (:func:`plan_batch`, then :func:`write_batch`); returns the subjects
    (name -> video)."""
    subjects, known = plan_batch(out, cfg, videos, overwrite)
    write_batch(out, cfg, subjects, known, overwrite)
    return subjects


# ---------------------------------------------------------------------------------------------- the tasks


class LogLines(io.TextIOBase):
    """A text stream into ``file`` that keeps of each line what follows its last carriage return: a progress
    bar's final state, not every redraw."""

    def __init__(self, file):
        self.file, self.line = file, ""

    def write(self, text: str) -> int:
        *lines, self.line = (self.line + text).split("\n")
        for line in lines:
            self.file.write(line.rsplit("\r", 1)[-1] + "\n")
        return len(text)

    def flush(self) -> None:
        self.file.flush()


def subject_task(prepare_only: bool, video: str, out: str, log: str, cfg: PipelineConfig,
                 threads: int | None) -> str | None:
    """In a Ray worker: one subject's preprocessing (``prepare_only``) or the rest of its pipeline, with
    ``threads`` torch threads (None: the node's cores), printing into ``log``. Returns None, or the one-line
    reason it cannot be done (a bad video, a full disk): retrying would not help. A worker killed meanwhile is
    Ray's to retry."""
    import torch

    torch.set_num_threads(threads or usable_cores())
    keep_freed_memory()
    with open_for_append(Path(log)) as file:
        lines = LogLines(file)
        with contextlib.redirect_stdout(lines), contextlib.redirect_stderr(lines):
            print(f"== {'preprocessing' if prepare_only else 'training, eval, renders'} of {video} "
                  f"(pid {os.getpid()})")
            try:
                run_pipeline(Path(video), Path(out), cfg, prepare_only=prepare_only)
            except AvatarMavError as exc:
                print(f"avatarmav: error: {exc}")
                return one_line(exc)
            except (MemoryError, torch.OutOfMemoryError):
                print(f"avatarmav: error: {OUT_OF_MEMORY}")
                return OUT_OF_MEMORY
            except Exception:
                traceback.print_exc()
                raise
    return None


def alive_resources(nodes: list[dict]) -> list[dict]:
    """The resources (``{"CPU": n, "GPU": n, ...}``) of the live ones among ``ray.nodes()`` records."""
    return [node.get("Resources", {}) for node in nodes if node.get("Alive", True)]


def training_slots(nodes: list[dict], train_cpus: float, train_gpus: float, prepare_cpus: float) -> int:
    """How many trainings the cluster's ``nodes`` (``ray.nodes()`` records) run at once: on each node, as many
    as its CPUs hold beside one preprocessing (at least one where a training fits at all) and its GPUs hold."""
    slots = 0
    for resources in alive_resources(nodes):
        cpus, gpus = resources.get("CPU", 0), resources.get("GPU", 0)
        by_cpu = max(math.floor((cpus - prepare_cpus) / train_cpus + 1e-9), int(cpus >= train_cpus))
        by_gpu = math.floor(gpus / train_gpus + 1e-9) if train_gpus > 0 else by_cpu
        slots += min(by_cpu, by_gpu)
    return max(1, slots)


def task_resources(cfg: BatchConfig, nodes: list[dict]) -> tuple[float, float]:
    """The CPUs and GPUs a training reserves: ``cfg``'s, or the defaults of :class:`BatchConfig` for these
    nodes."""
    alive = alive_resources(nodes)
    has_gpu = any(r.get("GPU", 0) > 0 for r in alive)
    gpus = cfg.train_gpus if cfg.train_gpus is not None else (1.0 if has_gpu else 0.0)
    if cfg.train_cpus is not None:
        return cfg.train_cpus, gpus
    if gpus > 0:
        return 2.0, gpus
    return max(1.0, max((r.get("CPU", 1) for r in alive), default=1) - cfg.prepare_cpus), gpus


class Scheduler:
    """Submits the subjects' tasks to Ray and collects their outcomes (module docstring)."""

    def __init__(self, ray, cfg: BatchConfig, out: Path, subjects: dict[str, Path]):
        self.ray, self.cfg, self.out = ray, cfg, out
        nodes = ray.nodes()
        train_cpus, train_gpus = task_resources(cfg, nodes)
        self.slots = training_slots(nodes, train_cpus, train_gpus, cfg.prepare_cpus)
        self.task = ray.remote(max_calls=1)(subject_task)  # a fresh worker per task: nothing held from the last
        common = {"max_retries": cfg.retries, "retry_exceptions": False}
        self.options = {True: {"num_cpus": cfg.prepare_cpus, **common},
                        False: {"num_cpus": train_cpus, "num_gpus": train_gpus, **common}}
        # a training's threads start at its node's cores and follow what is free (CpuShare): the reservation
        # keeps trainings apart, the threads use what a finished preprocessing leaves
        self.threads = {True: math.ceil(cfg.prepare_cpus), False: None}
        self.subjects = subjects
        self.errors: dict[str, str] = {}

    def _submit(self, name: str, prepare_only: bool):
        task = self.task.options(**self.options[prepare_only],
                                 name=f"avatarmav {'preprocess' if prepare_only else 'train'} {name}")
        return task.remote(prepare_only, str(self.subjects[name]), str(self.out / name),
                           str(self.out / LOGS_DIR / f"{name}.log"), self.cfg.pipeline, self.threads[prepare_only])

    def _outcome(self, ref) -> str | None:
        try:
            return self.ray.get(ref)
        except self.ray.exceptions.RayTaskError as exc:  # a bug: the traceback is in the subject's log
            return f"{type(exc.cause).__name__}: {one_line(exc.cause)}"
        except self.ray.exceptions.RayError as exc:  # the worker died, and died again on every retry
            return f"{WORKER_DIED} {self.cfg.retries + 1} times: {one_line(exc)}"

    def run(self, todo: list[str], progress: bool) -> dict[str, str]:
        """Work through ``todo``; returns the one-line error of each subject that failed."""
        waiting, ready, running = deque(todo), deque(), {}
        with tqdm(total=len(todo), desc="subjects", unit="subject", disable=not progress) as bar:
            while waiting or ready or running:
                preparing = sum(1 for _, prepare_only in running.values() if prepare_only)
                while waiting and preparing + len(ready) < self.slots:
                    name = waiting.popleft()
                    running[self._submit(name, True)] = (name, True)
                    preparing += 1
                while ready and sum(1 for _, p in running.values() if not p) < self.slots:
                    name = ready.popleft()
                    running[self._submit(name, False)] = (name, False)
                bar.set_postfix_str(", ".join(f"{'preprocessing' if p else 'training'} {n}"
                                              for n, p in running.values()), refresh=True)
                (ref,), _ = self.ray.wait(list(running), num_returns=1)
                name, prepare_only = running.pop(ref)
                error = self._outcome(ref)
                if error is None and prepare_only:
                    ready.append(name)
                    continue
                if error is not None:
                    self.errors[name] = error
                    bar.write(f"{name}: {error}")
                bar.update(1)
        return self.errors


# An HTTP/2 client's opening (its preface and an empty SETTINGS frame): a gRPC server, as Ray's GCS is, answers it
# with a SETTINGS frame of its own (type 4 on stream 0).
HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])


def _answers_grpc(connection: socket.socket) -> bool:
    connection.sendall(HTTP2_PREFACE)
    header = b""
    while len(header) < 9:
        chunk = connection.recv(9 - len(header))
        if not chunk:
            return False
        header += chunk
    return header[3] == 4 and header[5:9] == b"\0\0\0\0"


def check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Refuse a ``HOST:PORT`` (or ``ray://HOST:PORT``, Ray's client) where no Ray cluster answers, at once: where
    nothing answers, or what answers does not speak gRPC as Ray's head and its client server do (Ray itself would
    retry for minutes). Ray's other forms (``auto``) are left to Ray."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit() or "://" in host:
        return
    if not 0 < int(port) < 65536:
        raise AvatarMavError(f"--address {address}: the port must be 1 to 65535")
    try:
        connection = socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s)
    except OSError as exc:
        raise AvatarMavError(f"no Ray cluster answers at {address} ({exc.strerror or exc}): start one there with "
                             "`ray start --head`, or leave --address out for a local Ray") from None
    with connection:
        try:
            grpc = _answers_grpc(connection)
        except OSError:  # silent until the timeout, or the connection dropped: not a gRPC server
            grpc = False
    if not grpc:
        raise AvatarMavError(f"what answers at {address} is not a Ray cluster (it does not speak gRPC, as Ray's head "
                             "does on its port, 6379 by default): check the address `ray start --head` printed")


@contextlib.contextmanager
def connected(cfg: BatchConfig):
    """Ray, started here (or joined at ``cfg.address``) for the block and shut down after it."""
    try:
        import ray
    except ImportError:
        raise AvatarMavError(f"avatarmav batch runs on Ray, which is not installed: {EXTRA}") from None
    # a local Ray's object store holds only the tasks' arguments and results: a few kB
    options = ({"address": cfg.address} if cfg.address else
               {"include_dashboard": cfg.dashboard, "object_store_memory": OBJECT_STORE_BYTES})
    try:
        context = ray.init(log_to_driver=False, logging_level=logging.WARNING, **options)
    except (ConnectionError, ValueError, RuntimeError) as exc:
        raise AvatarMavError(f"cannot start or join Ray ({cfg.address or 'local'}): {one_line(exc)}") from None
    try:
        if getattr(context, "dashboard_url", None):
            print(f"Ray dashboard: http://{context.dashboard_url}")
        yield ray
    finally:
        ray.shutdown()


# ---------------------------------------------------------------------------------------------- the table


def subject_row(out: Path, name: str, video: Path, error: str | None) -> dict:
    """One subject's row of the table (:data:`COLUMNS`), from its folder's ``pipeline.json`` and
    ``run/eval/summary.json``."""
    folder = out / name
    row = dict.fromkeys(COLUMNS)
    row.update(subject=name, video=str(video), status="error" if error else "missing", error=error)
    if not (folder / STATE_FILE).is_file():
        return row
    try:
        stages = read_state(folder / STATE_FILE)["stages"]
    except AvatarMavError as exc:
        return {**row, "status": "error", "error": error or one_line(exc)}
    problems: list[str] = []
    summary = read_part(folder / RUN_DIR / EVAL_DIR / SUMMARY_FILE, EvalSummary, problems) or {}
    row.update({key: summary.get(key) for key in METRICS})
    row["registered_psnr"] = summary.get("registered", {}).get("psnr")  # what the tracked poses cost, beside
    for column, names in STAGE_COLUMNS.items():  # None where no stage of the column ran
        ran = [stages[s]["seconds"] for s in names if s in stages]
        row[f"seconds_{column}"] = round(sum(ran), 2) if ran else None
    row.update(
        frames=stages.get("preprocess", {}).get("result", {}).get("frames_kept"),
        steps=stages.get("train", {}).get("result", {}).get("steps"),
        seconds_total=round(sum(s["seconds"] for s in stages.values()), 2) if stages else None,
    )
    if error is None and finished(folder):
        row["status"] = "done"
    elif error is None:
        row["error"] = problems[0] if problems else "unfinished: run the same command again"
    return row


def mean_row(rows: list[dict]) -> dict:
    """The mean of every number column over the finished subjects (None where none has it)."""
    done = [r for r in rows if r["status"] == "done"]
    row = dict.fromkeys(COLUMNS)
    row.update(subject="mean", status=f"{len(done)} of {len(rows)} done")
    for key in COLUMNS[4:]:
        values = [r[key] for r in done if isinstance(r[key], (int, float))]
        row[key] = sum(values) / len(values) if values else None
    return row


def write_summary(out: Path, rows: list[dict]) -> dict:
    """``summary.csv``, ``summary.json`` and ``report.html`` of the batch in ``out``; returns the JSON's data."""
    data = {"subjects": rows, "mean": mean_row(rows), "columns": list(COLUMNS)}
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows([*rows, data["mean"]])
    for name, text in ((SUMMARY_CSV, buffer.getvalue()), (REPORT_FILE, render_batch_html(data, out))):
        with atomic_path(out / name) as tmp:
            tmp.write_text(text, encoding="utf-8")
    write_json(out / SUMMARY_JSON, data)
    return data


# ---------------------------------------------------------------------------------------------- the command


def run_batch(inputs: list[Path], out: Path, cfg: BatchConfig = BatchConfig(), overwrite: bool = False,
              progress: bool = True) -> dict:
    """``avatarmav batch``: every video's pipeline into ``out/SUBJECT``, then the table; returns
    ``summary.json``'s data. Everything is checked, and Ray started or joined, before OUT is written."""
    out = Path(out)
    videos = collect_videos(inputs)
    if cfg.pipeline.drive_video is not None:
        check_video_file(Path(cfg.pipeline.drive_video))
        cfg = replace(cfg, pipeline=replace(cfg.pipeline, drive_video=str(Path(cfg.pipeline.drive_video).resolve())))
    if cfg.address:
        check_reachable(cfg.address)
    subjects, known = plan_batch(out, cfg, videos, overwrite)
    todo = [name for name in subjects if overwrite or not finished(out / name)]
    errors: dict[str, str] = {}
    with connected(cfg) if todo else contextlib.nullcontext() as ray:  # Ray first: a refusal leaves no OUT
        write_batch(out, cfg, subjects, known, overwrite)
        if todo:
            print(f"{len(subjects) - len(todo)} of {len(subjects)} subjects finished before; {len(todo)} to do "
                  f"(each subject's log: {out / LOGS_DIR})")
            errors = Scheduler(ray, cfg, out, subjects).run(todo, progress)
    return write_summary(out, [subject_row(out, name, video, errors.get(name)) for name, video in subjects.items()])
