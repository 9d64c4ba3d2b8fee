"""Process-wide CPU settings for the entry points that run models (benches, training, workers).

`configure_cpu(threads)` sets torch's intra-op threads and tunes glibc's allocator (`tune_allocator`).
Library code never calls them: how a process allocates is the process owner's call, so each `main()`
does (the CLIs and benches), and so do the service's worker processes and Ray job actors; the shard
processes `closed_loop(shard_workers="processes")` spawns follow their parent (`allocator_tuned`).

Why the allocator: a lockstep control step allocates and frees the same few activation tensors of 1-10
MB dozens of times (every layer of the featurizer and the policy, for 50-100 trials). glibc serves a
block above its mmap threshold with a fresh mapping and hands the heap's free top back to the kernel
above its trim threshold; both adapt upwards at run time, but not enough for this pattern, so the next
allocation of that size faults in zeroed pages again. Threads other than the main one (the shards of
`closed_loop(shards=N)`) allocate from arenas of their own, whose extra 64 MiB heaps are unmapped
whenever they empty, whatever the trim threshold; tuned, every thread allocates from the main arena
(a few threads allocating tensors contend little for its lock).

Measured on the 2-core AMD EPYC host (session 18). One torch thread, 50 trials, seven processes each
(medians of their per-process medians of 10 steps): featurizer 594 ms a step by default, 468 ms tuned;
policy 235 / 184 ms; env 65 / 46 ms.
Two shards, 100 trials x 2 s, five interleaved runs each: 534k-2.1M page faults by default, 148k-340k
with the thresholds alone, 34k-40k with the single arena; wall medians 21.3 / 20.5 / 19.2 s. The whole
closed-loop bench (`python -m bench.closed_loop`, 200 steps): 6.6M faults and 21.1 s of system time by
default, 73k and 0.7 s tuned; wall medians of six interleaved pairs 184.3 / 181.5 s. The cost:
the process keeps what it freed (up to `TRIM_THRESHOLD`) instead of returning it, so its RSS stays
near its peak.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform

import torch

# mallopt(3) parameter numbers (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_ARENA_MAX = -8
# glibc refuses mmap thresholds above HEAP_MAX_SIZE / 2 (32 MiB on 64-bit); blocks above it stay mmaps.
MMAP_THRESHOLD = 32 * 1024 * 1024
TRIM_THRESHOLD = 1024 * 1024 * 1024
_tuned = False


def allocator_tuned() -> bool:
    """Whether this process tuned its allocator: the processes `closed_loop` spawns follow it."""
    return _tuned


def tune_allocator() -> bool:
    """Keep freed memory for reuse, all threads in one arena (see the module docstring). True when
    applied: glibc only."""
    global _tuned
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    # Setting either threshold also turns off glibc's own adaptation of both, which is the point:
    # setting only the trim threshold would pin the mmap threshold at its 128 KiB start (much slower).
    settings = ((_M_MMAP_THRESHOLD, MMAP_THRESHOLD), (_M_TRIM_THRESHOLD, TRIM_THRESHOLD), (_M_ARENA_MAX, 1))
    # A list, not a generator: every setting is applied even when glibc refuses an earlier one.
    _tuned = all([bool(libc.mallopt(parameter, value)) for parameter, value in settings])
    return _tuned


def configure_cpu(threads: int | None, tune_malloc: bool = True) -> None:
    """An entry point's CPU set-up: ``threads`` torch intra-op threads (None: torch's default), and the
    tuned allocator."""
    if threads is not None:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads: expected an int >= 1 or None, got {threads!r}")
        torch.set_num_threads(threads)
    if tune_malloc:
        tune_allocator()
