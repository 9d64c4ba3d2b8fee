"""The entry points' CPU set-up (`da_engine.runtime`): threads, and glibc keeping freed memory for reuse."""

from __future__ import annotations

import platform
import subprocess
import sys
import textwrap

import pytest
import torch

from da_engine.runtime import configure_cpu

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

# A lockstep step's allocation pattern in miniature: six MLP blocks over 50 frames' tokens, each
# allocating and freeing activations of 1-10 MB, in the main thread or in a new one (as a shard of
# `closed_loop` runs). Prints the minor page faults of thirty rounds after two warm-up rounds (in ten,
# the default main thread sometimes faulted only 27k pages, against up to 4.6k tuned).
FAULTS_SCRIPT = textwrap.dedent(
    """
    import resource, sys, threading
    import torch
    from da_engine.runtime import allocator_tuned, tune_allocator
    mode, where = sys.argv[1:]
    assert not allocator_tuned()  # what closed_loop's shard processes follow
    if mode == "tuned":
        assert tune_allocator() and allocator_tuned()

    def round_():
        tokens = torch.randn(3050, 192)
        for _ in range(6):
            hidden = torch.nn.functional.linear(tokens, torch.full((768, 192), 0.01))
            hidden = hidden * torch.sigmoid(1.702 * hidden)
            tokens = tokens + torch.nn.functional.linear(hidden, torch.full((192, 768), 0.01))
            torch.softmax(torch.randn(50, 3, 61, 61), -1)

    def run():
        for _ in range(2):
            round_()
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        for _ in range(30):
            round_()
        print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)

    if where == "thread":
        thread = threading.Thread(target=run)
        thread.start()
        thread.join()
    else:
        run()
    """
)


def _page_faults(mode: str, where: str) -> int:
    done = subprocess.run(
        [sys.executable, "-c", FAULTS_SCRIPT, mode, where], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    return int(done.stdout.split()[-1])


@pytest.mark.skipif(not GLIBC, reason="the allocator tuning applies to glibc only")
@pytest.mark.parametrize("where", ["main", "thread"])
def test_tuned_allocator_reuses_freed_activations_instead_of_faulting_them_in_again(where: str) -> None:
    default, tuned = _page_faults("default", where), _page_faults("tuned", where)
    # Measured (session 18, six runs each): main thread 263k-644k faults by default, 1.3k-6.9k tuned;
    # a new thread 141k and 0. glibc's own adaptive thresholds sometimes spare the default main thread
    # most of them (27k once in ten runs; 11.4k against 5.7k tuned in session 22's CI run), so the
    # default is the comparison and the bound is absolute: thirty rounds allocate some two million pages of
    # activations, and the tuned allocator faults in fewer than 10k of them.
    assert tuned < 10_000
    assert tuned < default


def test_configure_cpu_sets_threads_and_leaves_them_when_none() -> None:
    before = torch.get_num_threads()
    try:
        configure_cpu(1, tune_malloc=False)
        assert torch.get_num_threads() == 1
        configure_cpu(None, tune_malloc=False)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("threads", [0, -2, 1.5, True, "2"])
def test_configure_cpu_rejects_bad_threads(threads: object) -> None:
    with pytest.raises(ValueError, match="threads: expected an int >= 1 or None"):
        configure_cpu(threads, tune_malloc=False)  # type: ignore[arg-type]
