"""What the machine can give a command: the device it computes on, memory (RAM or the GPU's) and disk space,
checked before the work.

Each stage works out what its settings cost (the formulas sit beside the code that allocates: train.py,
render.py, dataset.py, prepare.py, synth.py) and asks here; a setting that does not fit is refused with the
figures, before anything big is allocated or written (docs/safety.md).
"""

from __future__ import annotations

# torch is imported by the functions that use it: the command line reads this module before it knows whether its
# command needs torch (app/cli.py).
import ctypes
import os
import shutil
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

from .errors import ConfigError, ResourceError, RunError

if TYPE_CHECKING:
    import torch

DEVICES = "cpu, cuda, cuda:N or auto"
AUTO_DEVICE = "auto"  # every stage's default: a GPU when present
T = TypeVar("T")
OUT_OF_MEMORY = "out of memory: lower --samples, --rays or --resolution, or use a machine with more memory"


def resolve_device(name: str) -> torch.device:
    """``auto`` (a GPU when present), ``cpu``, ``cuda`` or ``cuda:N``; ConfigError for anything else."""
    import torch
    if name == AUTO_DEVICE:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    kind, _, index = name.partition(":")
    if kind not in ("cpu", "cuda") or (index and not (kind == "cuda" and index.isdigit())):
        raise ConfigError(f"--device must be {DEVICES}, got {name!r}")
    if kind == "cuda" and not torch.cuda.is_available():
        raise RunError("--device cuda was asked for, but no CUDA GPU is available")
    if index and int(index) >= torch.cuda.device_count():
        raise RunError(f"--device {name}: this machine has {torch.cuda.device_count()} CUDA GPU(s), numbered from 0")
    return torch.device(name)


def format_bytes(count: float) -> str:
    """``1536000000`` -> ``"1.5 GB"`` (decimal units, as disks and ``free -h`` count)."""
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if abs(count) < 1000 or unit == "TB":
            return f"{count:.0f} {unit}" if unit == "B" else f"{count:.1f} {unit}"
        count /= 1000
    raise AssertionError("unreachable")


def _read_int(path: str) -> int | None:
    try:
        text = Path(path).read_text().split()[0]
    except (OSError, IndexError):
        return None
    return int(text) if text.isdigit() else None


def _meminfo_available() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _cgroup_available() -> int | None:
    """What the process's memory cgroup (a container's limit) still allows, when it sets one."""
    for limit_file, usage_file in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                                   ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                                    "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        limit, usage = _read_int(limit_file), _read_int(usage_file)
        if limit is not None and usage is not None and limit < 2**60:  # "max" or a huge number: no limit
            return max(0, limit - usage)
    return None


def available_ram() -> int:
    """Bytes of RAM a new allocation can get without swapping: MemAvailable, within the cgroup's limit."""
    figures = [v for v in (_meminfo_available(), _cgroup_available()) if v is not None]
    if not figures and hasattr(os, "sysconf"):
        figures = [os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")]
    return min(figures) if figures else 2**62


def available_memory(device: torch.device) -> int:
    """Free bytes on ``device``: the GPU's free memory for CUDA, :func:`available_ram` otherwise."""
    if device.type == "cuda":
        import torch

        return torch.cuda.mem_get_info(device)[0]
    return available_ram()


def require_memory(needed: int, what: str, device: torch.device, hint: str = "") -> None:
    """Refuse ``what`` (a phrase such as ``"training with 1024 rays x 64 samples per chunk"``) when its
    estimated ``needed`` bytes exceed what ``device`` has free; ``hint`` says which setting to lower."""
    available = available_memory(device)
    if needed > available:
        where = "GPU memory" if device.type == "cuda" else "memory"
        raise ResourceError(
            f"{what} needs about {format_bytes(needed)} of {where}; this machine has {format_bytes(available)} "
            f"available{': ' + hint if hint else ''}"
        )


def nearest_existing(path: Path) -> Path:
    """``path`` or its closest ancestor that exists (where a folder to be made would be made)."""
    path = Path(path).absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def require_space(folder: Path, needed: int, what: str) -> None:
    """Refuse ``what`` when the disk that holds (or will hold) ``folder`` has less than ``needed`` bytes free."""
    free = shutil.disk_usage(nearest_existing(folder)).free
    if needed > free:
        raise ResourceError(
            f"{what} needs about {format_bytes(needed)} free on the disk of {folder}; {format_bytes(free)} are free"
        )


# ---------------------------------------------------------------------------------------------- CPU threads
SHARE_INTERVAL_S = 2.0  # seconds between thread-count decisions: long enough to average out a passing burst


# glibc's malloc gives every freed block above its mmap threshold (dynamic, 32 MiB at most) back to the system,
# and trims the free top of its heap, so a render's large temporaries fault fresh zeroed pages in at every pass:
# on a 256 px frame of a trained head, 250,000 page faults and a third of the frame's time (docs/model.md,
# "Performance notes"). The process keeps freed blocks up to these sizes for reuse instead.
KEEP_BLOCKS_BELOW = 256 << 20  # M_MMAP_THRESHOLD: larger blocks are still mapped and given back
KEEP_FREE_TOP = 512 << 20  # M_TRIM_THRESHOLD: free memory at the heap's top beyond this is given back
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's <malloc.h>


def keep_freed_memory() -> bool:
    """Have the C library's malloc keep freed memory for reuse (above); the commands call this first. False
    where the C library has no such settings (not glibc) or cannot be opened."""
    try:
        mallopt = getattr(ctypes.CDLL(None), "mallopt", None)  # the process's own C library
    except (OSError, TypeError):  # no C library to open that way (Windows)
        mallopt = None
    if mallopt is None:
        return False
    return all(mallopt(option, value) == 1 for option, value in ((_M_MMAP_THRESHOLD, KEEP_BLOCKS_BELOW),
                                                                  (_M_TRIM_THRESHOLD, KEEP_FREE_TOP)))


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity where the system tells, else the machine's)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def machine_busy_seconds() -> float | None:
    """CPU seconds every process of this machine has run since it started (``/proc/stat``: user, nice, system,
    irq and softirq time; not idle, waits or a hypervisor's steal); None where the system does not tell."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
        user, nice, system, _idle, _iowait, irq, softirq = map(int, fields[1:8])
    except (OSError, ValueError):
        return None
    return (user + nice + system + irq + softirq) / os.sysconf("SC_CLK_TCK")


class CpuShare:
    """Keeps torch's CPU thread count at the cores nothing else wants, between 1 and ``max_threads`` (default:
    torch's count when made, i.e. ``OMP_NUM_THREADS`` or the cores).

    Why: torch's OpenMP threads end every parallel region at a barrier where they spin-wait for each other. With
    more runnable threads than cores, a region ends only once the scheduler gets back to a thread it had put
    aside, and a training step has thousands of regions: on 2 cores, two 2-thread trainings ran 6x slower each
    than one alone, where sharing would cost 2x; with one thread each, each ran as fast as a 1-thread training
    alone (docs/training.md, "A shared machine"). So a long loop calls :meth:`poll` once per step; every
    ``interval_s`` it sets the thread count to the cores less those the other processes kept busy meanwhile
    (the machine's CPU time less this process's, per second: bursts of short-lived threads count for what they
    run, not for being runnable at an instant); :meth:`restore` ends it.
    """

    def __init__(self, max_threads: int | None = None, interval_s: float = SHARE_INTERVAL_S,
                 busy_seconds=machine_busy_seconds):
        import torch

        self.initial = torch.get_num_threads()
        self.max_threads = max(1, max_threads or self.initial)
        self.cores = usable_cores()
        self.interval_s, self.busy_seconds = interval_s, busy_seconds
        self._mark()

    def _mark(self) -> None:
        self.mark = (time.monotonic(), self.busy_seconds(), time.process_time())

    def others(self) -> float | None:
        """Cores the other processes kept busy since the last decision, on average; None where unknown."""
        wall, busy, own = self.mark
        now, busy_now = time.monotonic(), self.busy_seconds()
        if busy is None or busy_now is None or now <= wall:
            return None
        return max(0.0, (busy_now - busy) - (time.process_time() - own)) / (now - wall)

    def poll(self) -> int:
        """At a decision (every ``interval_s``), set torch's thread count. Returns the thread count in use."""
        import torch

        if time.monotonic() - self.mark[0] >= self.interval_s:
            others = self.others()
            if others is not None:
                threads = min(self.max_threads, max(1, self.cores - round(others)))
                if threads != torch.get_num_threads():
                    torch.set_num_threads(threads)
            self._mark()
        return torch.get_num_threads()

    def restore(self) -> None:
        """Set torch's thread count back to what it was when this share was made."""
        import torch

        torch.set_num_threads(self.initial)


def sharing_cpu(items: Iterable[T]) -> Iterator[T]:
    """``items``, with torch's thread count kept at the free cores (:class:`CpuShare`) while the loop that takes
    them works through each, and set back after it."""
    share = CpuShare()
    try:
        for item in items:
            yield item
            share.poll()
    finally:
        share.restore()
