"""tcdiag's own worker processes for splitting one big file across cores, and the way their
arrays come back.

One fork pool per process, created on first use and kept warm (a command splits at most a few
files; forking is ~10 ms where spawning and re-importing would be ~0.5 s). Arrays come back
through a file in /dev/shm (tmpfs: a memory copy, no pickling through the pool's pipe), or pickled
where there is no /dev/shm.
"""

from __future__ import annotations

import os
import tempfile

import numpy as np

_POOLS: dict = {}


def fork_pool(workers: int):
    """A process pool kept for the life of the process (forked on first use; workers stay warm)."""
    import atexit
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    if workers not in _POOLS:
        _POOLS[workers] = ProcessPoolExecutor(workers, mp_context=mp.get_context("fork"), initializer=_child_init)
        atexit.register(_POOLS[workers].shutdown)
    return _POOLS[workers]


def _child_init() -> None:
    """A worker leaves Ctrl-C to its parent (the terminal sends it to the whole process group): the
    parent stops, collects or discards what the workers ship, and says "interrupted" once."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def ship(arrays: dict) -> dict:
    """Named numpy arrays -> a small picklable handle for :func:`unship` in the parent. A value may
    be a list of arrays: they arrive as one, joined along the first axis (written one after the
    other, never concatenated in memory)."""
    names = list(arrays)
    pieces = {k: [np.ascontiguousarray(a) for a in (v if isinstance(v, list) else [v])] for k, v in arrays.items()}
    layout = [(k, pieces[k][0].dtype.str, (sum(a.shape[0] for a in pieces[k]),) + pieces[k][0].shape[1:]) for k in names]
    if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK):
        fd, name = tempfile.mkstemp(prefix="tcdiag-", dir="/dev/shm")
        try:
            with os.fdopen(fd, "wb") as f:
                for k in names:
                    for a in pieces[k]:
                        if a.nbytes:
                            f.write(memoryview(a.reshape(-1).view(np.uint8)))
        except OSError:
            os.unlink(name)
        else:
            return {"file": name, "layout": layout}
    return {"arrays": {k: np.concatenate(pieces[k]) if len(pieces[k]) > 1 else pieces[k][0] for k in names}}


def unship(handle: dict) -> dict:
    """The arrays of a :func:`ship` handle; the /dev/shm file is removed (the data stay mapped)."""
    if "arrays" in handle:
        return handle["arrays"]
    try:
        raw = np.memmap(handle["file"], dtype=np.uint8, mode="r") if os.path.getsize(handle["file"]) else np.zeros(0, np.uint8)
    finally:
        discard(handle)
    out, pos = {}, 0
    for k, dt, shape in handle["layout"]:
        dt = np.dtype(dt)
        nb = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
        out[k] = raw[pos: pos + nb].view(dt).reshape(shape)
        pos += nb
    return out


def discard(handle) -> None:
    """Remove a handle's /dev/shm file (idempotent; for the error paths)."""
    if isinstance(handle, dict) and "file" in handle:
        try:
            os.unlink(handle["file"])
        except FileNotFoundError:
            pass
