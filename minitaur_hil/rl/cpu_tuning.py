"""Process-wide CPU settings that make the learner's update ~20 % faster on Linux, and what the CPU can do.

An update allocates and frees activation buffers of 0.1-1 MB. glibc serves blocks above its mmap threshold
(128 KiB, raised dynamically only in some patterns) with fresh mmaps, so each update took ~900 minor page
faults (2 ms of kernel time plus cache misses on a 2-core VM). Raising the mmap and trim thresholds keeps
those blocks in the heap for reuse: ~3 page faults per update. Freed heap up to the trim threshold is kept
by the process instead of being returned to the OS.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from pathlib import Path

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_GLIBC_DEFAULT_THRESHOLD = 128 * 1024


def _mallopt(param: int, value: int) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        return bool(libc.mallopt(ctypes.c_int(param), ctypes.c_int(value)))
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False


def tune_malloc(mmap_threshold: int = 64 << 20, trim_threshold: int = 256 << 20) -> bool:
    """Keep freed blocks below ``mmap_threshold`` in the heap; True where glibc accepted the settings."""
    ok = _mallopt(_M_MMAP_THRESHOLD, mmap_threshold)
    return _mallopt(_M_TRIM_THRESHOLD, trim_threshold) and ok


def default_malloc() -> bool:
    """glibc's default thresholds again (for benchmarks that compare against untuned libraries)."""
    ok = _mallopt(_M_MMAP_THRESHOLD, _GLIBC_DEFAULT_THRESHOLD)
    return _mallopt(_M_TRIM_THRESHOLD, 2 * _GLIBC_DEFAULT_THRESHOLD) and ok


#: CPU flags (as /proc/cpuinfo names them) of native bf16 dot products: AVX-512 BF16 (Zen 4, Cooper Lake and
#: later) and AMX-BF16 (Sapphire Rapids). Without them oneDNN emulates bf16, slower than fp32.
BF16_FLAGS = frozenset({"avx512_bf16", "amx_bf16"})


def cpu_flags(cpuinfo: str | None = None) -> frozenset[str]:
    """The CPU's feature flags from /proc/cpuinfo (empty where there is none: not Linux)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace")
        except OSError:
            return frozenset()
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            return frozenset(value.split())
    return frozenset()


def cpu_has_native_bf16(cpuinfo: str | None = None) -> bool:
    """Whether the CPU multiplies bf16 natively (see :data:`BF16_FLAGS`)."""
    return bool(BF16_FLAGS & cpu_flags(cpuinfo))


def available_cores() -> int:
    """The CPUs this process may run on (its affinity mask, which taskset and container cpusets narrow), not
    the machine's count: a learner sized by ``os.cpu_count()`` in a 2-CPU container of a 64-core host would run
    32 threads on 2 cores."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def learner_threads(threads: int) -> bool:
    """Give an SAC learner ``threads`` CPU threads; returns the agent's ``split_update``.

    With 2 or more, the update's critic and policy halves run side by side on two threads, each op with
    ``threads // 2`` intra-op threads: on 2 cores torch's own parallelism over the update's 256-wide matrices
    gave 1.33x the 1-thread updates/s, the two halves 1.61x (``scripts/bench_learner.py --threads 1,2``, idle).
    Sets torch's intra-op thread count, which is process-wide.
    """
    import torch

    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    torch.set_num_threads(max(1, threads // 2))
    return threads >= 2
