"""Process tuning for the vectorized hot paths.

numpy's elementwise expressions allocate and free many short-lived temporaries. With glibc's
default malloc settings each free at the top of the heap may return memory to the kernel (trim) and
each larger block is a fresh mmap, so the next temporary pays page faults: on the 2-core VM this
project is measured on that tripled the cost of the candump parser (benchmarks/decode_throughput.py).
Raising the trim and mmap thresholds with mallopt(3) keeps the memory in the process for reuse.
It is done by the `tcdiag` command's entry point and by tcdiag's own worker processes (fleet, batch,
the parallel reader) — never on import or inside a library call, which would change the caller's
process. A notebook that wants it calls ``tcdiag._tuning.tune_malloc()`` itself. TCDIAG_NO_MALLOPT=1 opts out.
"""

from __future__ import annotations

import ctypes
import os
import sys

_done = False
FAST_CLI = False  # set by the `tcdiag` entry point only: process-wide shortcuts a library must not take
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3


def tune_malloc() -> bool:
    """Raise glibc's malloc trim and mmap thresholds once in this process (True when applied); see the
    module doc."""
    global _done
    if _done:
        return True
    _done = True
    if os.environ.get("TCDIAG_NO_MALLOPT") or not sys.platform.startswith("linux"):
        return False
    _no_hugepages()
    try:
        libc = ctypes.CDLL("libc.so.6")
        ok = libc.mallopt(M_MMAP_THRESHOLD, 32 << 20) == 1
        ok &= libc.mallopt(M_TRIM_THRESHOLD, 256 << 20) == 1
        return bool(ok)
    except (OSError, AttributeError):
        return False


def _no_hugepages() -> None:
    """numpy asks for transparent huge pages on its big arrays (madvise). The arrays of a decode live
    briefly and each fresh one is faulted in and zeroed 2 MB at a time (with compaction where memory
    is fragmented): on the 2-core VM, `tcdiag decode` of 4M frames spent 0.47-0.60 s in the kernel
    with them and 0.34-0.36 s without, 1.47-1.52 s against 1.49-1.71 s in all (NUMPY_MADVISE_HUGEPAGE=0
    vs 1, three runs each). Off in tcdiag's own processes, unless the user set the variable."""
    if "NUMPY_MADVISE_HUGEPAGE" in os.environ:
        return
    if "numpy" not in sys.modules:
        # numpy reads the variable when it is imported (numpy/__init__.py: hugepage_setup) and sets
        # the same switch: no import here, where numpy cost `tcdiag --help` about 0.15 s of its
        # start; processes this one starts inherit it, as tcdiag's own workers should
        os.environ["NUMPY_MADVISE_HUGEPAGE"] = "0"
        return
    try:
        from numpy._core import multiarray
    except ImportError:  # numpy 1.x
        from numpy.core import multiarray
    setter = getattr(multiarray, "_set_madvise_hugepage", None)
    if setter is not None:
        setter(False)



GC_YOUNG = 100_000  # objects allocated between two collections of the young generation (Python's default: 700)


def tune_gc() -> None:
    """Let Python's cyclic garbage collector look at the young generation every :data:`GC_YOUNG`
    new objects instead of every 700, in the command's own process (never on import or in a library
    call). A command's start (typer's command tree, the modules its function imports: numpy,
    pyarrow) makes tens of thousands of long-lived objects and no cycles worth collecting: with the
    default, `tcdiag decode` of a 4M-frame log ran ~50 collections after its own imports, 30-50 ms
    (measured with gc.callbacks). Cycles are still collected, only in larger batches."""
    import gc

    t = gc.get_threshold()
    if t[0] < GC_YOUNG:
        gc.set_threshold(GC_YOUNG, *t[1:])


def single_thread_blas() -> bool:
    """One OpenBLAS thread in the command's own process and the workers it starts (they inherit
    the environment), unless the user chose otherwise: set before numpy is first imported, else it
    does nothing (False). numpy's OpenBLAS starts a thread per core when it loads, which spins on
    the other core while numpy finishes importing and after every call: `python -c "import numpy"`
    took 0.16 CPU s with it and 0.11 s without, a 1M-frame `tcdiag decode` ~0.05 s more. tcdiag's
    linear algebra is small (converter solves, regression fits) and its parallel work goes to
    processes, which the spinning threads only slowed."""
    if "numpy" in sys.modules or "OPENBLAS_NUM_THREADS" in os.environ:
        return False
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    return True
