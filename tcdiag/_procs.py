"""tcdiag's own worker processes for splitting one big file across cores, and the way their
arrays come back.

One fork pool per process, created on first use and kept warm (a command splits at most a few
files; forking is ~10 ms where spawning and re-importing would be ~0.5 s). Arrays come back
through a file in /dev/shm (tmpfs: a memory copy, no pickling through the pool's pipe), or pickled
where there is no /dev/shm.

Nothing outlives the command: a worker dies with its parent (``PR_SET_PDEATHSIG``, even when the
parent is killed outright), takes SIGTERM's default action, and leaves Ctrl-C to its parent. The
/dev/shm files are named by the parent (``tcdiag-<parent pid>-<random>``) before a worker writes
them, so a parent that stops its workers (:func:`kill_pool`) removes every file they were given,
finished or not; files of a parent that was killed outright are removed by the next command
(:func:`sweep_shm`).
"""

from __future__ import annotations

import os
import signal
import uuid

import numpy as np

_POOLS: dict = {}
SHM = "/dev/shm"
HOLD = {"depth": 0, "pending": None}  # see held()


class held:
    """``with held():`` a stretch an interrupt must not cut in two (processes being started, files
    being moved in): the command's signal handler (tcdiag.cli) notes a SIGINT, SIGTERM or SIGHUP
    that arrives meanwhile and it is raised again when the stretch ends. A thread-proof deferral
    (a signal mask would hold only this thread's share of the process's signals)."""

    def __enter__(self):
        HOLD["depth"] += 1
        return self

    def __exit__(self, *exc):
        HOLD["depth"] -= 1
        if HOLD["depth"] == 0 and HOLD["pending"] is not None:
            sig, HOLD["pending"] = HOLD["pending"], None
            signal.raise_signal(sig)
        return False


def fork_pool(workers: int):
    """A process pool kept for the life of the process (forked on first use; workers stay warm)."""
    import atexit
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    if workers not in _POOLS:
        _POOLS[workers] = ProcessPoolExecutor(workers, mp_context=mp.get_context("fork"), initializer=_child_init)
        atexit.register(_POOLS[workers].shutdown)
    return _POOLS[workers]


def die_with_parent() -> None:
    """This process gets SIGKILL when its parent ends (Linux; elsewhere nothing)."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        return
    if os.getppid() == 1:  # the parent ended before the call
        os._exit(1)


def _child_init() -> None:
    """A worker leaves Ctrl-C to its parent (the terminal sends it to the whole process group): the
    parent stops, collects or discards what the workers ship, and says "interrupted" once. SIGTERM
    and SIGHUP end it (not the parent's handlers it inherited by fork), and it dies with its parent."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for s in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(s, signal.SIG_DFL)
    die_with_parent()
    from .outdir import close_inherited_locks

    close_inherited_locks()


def spawned_init() -> None:
    """Initializer of spawned worker pools (fleet, batch): they die with their parent."""
    die_with_parent()


def kill_pool(ex) -> None:
    """Stop a process pool now (an interrupt or a failure): its workers killed and reaped, their
    unfinished tasks cancelled; a fork pool kept warm is forgotten (a new one is forked next time)."""
    procs = list((getattr(ex, "_processes", None) or {}).values())
    for p in procs:
        try:
            p.kill()
        except (OSError, ValueError, AttributeError):
            pass
    for p in procs:
        try:
            p.join(5)
        except (OSError, ValueError, AttributeError, AssertionError):
            pass
    try:
        ex.shutdown(wait=False, cancel_futures=True)
    except Exception:
        pass
    for k, v in list(_POOLS.items()):
        if v is ex:
            del _POOLS[k]


def shm_name() -> str | None:
    """A /dev/shm file name for a worker's arrays, chosen by the parent (None: no /dev/shm)."""
    if os.path.isdir(SHM) and os.access(SHM, os.W_OK):
        return f"{SHM}/tcdiag-{os.getpid()}-{uuid.uuid4().hex[:12]}"
    return None


def sweep_shm() -> int:
    """Remove the /dev/shm files of tcdiag processes that no longer run (killed before they could);
    returns how many."""
    n = 0
    try:
        names = os.listdir(SHM)
    except OSError:
        return 0
    for nm in names:
        parts = nm.split("-")
        if len(parts) != 3 or parts[0] != "tcdiag" or not parts[1].isdigit():
            continue
        try:
            os.kill(int(parts[1]), 0)
            continue  # alive (or another user's: PermissionError below)
        except ProcessLookupError:
            pass
        except OSError:
            continue
        try:
            os.unlink(f"{SHM}/{nm}")
            n += 1
        except OSError:
            pass
    return n


def ship(arrays: dict, name: str | None = None) -> dict:
    """Named numpy arrays -> a small picklable handle for :func:`unship` in the parent. A value may
    be a list of arrays: they arrive as one, joined along the first axis (written one after the
    other, never concatenated in memory). ``name``: the /dev/shm file the parent chose
    (:func:`shm_name`); without one the arrays are pickled."""
    names = list(arrays)
    pieces = {k: [np.ascontiguousarray(a) for a in (v if isinstance(v, list) else [v])] for k, v in arrays.items()}
    layout = [(k, pieces[k][0].dtype.str, (sum(a.shape[0] for a in pieces[k]),) + pieces[k][0].shape[1:]) for k in names]
    if name is not None:
        try:
            fd = os.open(name, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except OSError:
            fd = None
    if name is not None and fd is not None:
        try:
            with os.fdopen(fd, "wb") as f:
                for k in names:
                    for a in pieces[k]:
                        if a.nbytes:
                            f.write(memoryview(a.reshape(-1).view(np.uint8)))
        except OSError:  # /dev/shm full: pickled instead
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
    if isinstance(handle, dict) and handle.get("file"):
        try:
            os.unlink(handle["file"])
        except FileNotFoundError:
            pass
