"""tcdiag's own worker processes: the one module that makes process pools.

* :func:`fork_pool`: for splitting one big file across cores (the candump reader, the wide table),
  with the arrays coming back through /dev/shm (:func:`ship`, :func:`unship`);
* :func:`run_pool`: for a batch of independent tasks (``decode DIR``, ``analyze DIR``, the fleet's
  captures and buses), spawned, a dead worker's tasks resubmitted.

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

import atexit
import ctypes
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
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    if workers not in _POOLS:
        _POOLS[workers] = ProcessPoolExecutor(workers, mp_context=mp.get_context("fork"), initializer=_child_init)
        atexit.register(_POOLS[workers].shutdown)
    return _POOLS[workers]


def map_forked(fn, tasks, workers: int, chunksize: int | None = None) -> list:
    """``[fn(t) for t in tasks]`` on a pool forked for this call only: its workers see the caller's
    state as it is now (the gap diagnosis puts the trips of *this* diagnosis in a module dict before
    it calls), die with their parent and leave Ctrl-C to it (:func:`_child_init`), as the warm
    :func:`fork_pool` does."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    tasks = list(tasks)
    if chunksize is None:
        chunksize = max(1, len(tasks) // (4 * max(workers, 1)))
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("fork"), initializer=_child_init) as ex:
        return list(ex.map(fn, tasks, chunksize=chunksize))


MAX_ATTEMPTS = 2  # a task pool's task whose worker died this many times is given up


def default_workers() -> int:
    """Worker processes by default: the cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def run_pool(fn, specs, workers: int, on_result=None, on_died=None):
    """Run ``fn`` over ``specs`` (independent tasks: a batch's captures, the fleet's captures and
    buses) on a spawned process pool; what a dead worker (killed, out of memory) left is resubmitted
    to a new pool, and a task whose worker died :data:`MAX_ATTEMPTS` times is returned as
    ``on_died(spec, why)``. Returns every task's summary, in completion order."""
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    pending = list(specs)
    attempts = {id(s): 0 for s in pending}
    results = []
    while pending:
        ctx = mp.get_context("spawn")
        ex = ProcessPoolExecutor(max_workers=max(1, min(workers, len(pending))), mp_context=ctx, initializer=spawned_init)
        try:
            futs = {}
            with held():  # a worker half started when an interrupt came would die with a traceback
                for s in pending:
                    attempts[id(s)] += 1
                    futs[ex.submit(fn, s)] = s
            pending = []
            broken = False
            remaining = set(futs)
            while remaining:
                done, remaining = wait(remaining, return_when=FIRST_COMPLETED)
                for f in done:
                    s = futs[f]
                    try:
                        r = f.result()
                    except BrokenProcessPool:
                        broken = True
                        pending.append(s)
                        continue
                    except Exception as e:  # a task that raised past its own handler (should not happen)
                        r = {"status": "failed", "key": s.get("key"), "source": s.get("path"), "stage": "task",
                             "message": f"{type(e).__name__}: {e}"}
                    results.append(r)
                    if on_result:
                        on_result(r)
        except BaseException:  # an interrupt (Ctrl-C, SIGTERM): no worker goes on writing into the store
            kill_pool(ex)
            raise
        ex.shutdown(wait=True, cancel_futures=True)
        if broken:
            keep = []
            for s in pending:
                if attempts[id(s)] >= MAX_ATTEMPTS:
                    why = f"the worker process died {attempts[id(s)]} times on this task (killed or out of memory)"
                    r = on_died(s, why) if on_died else {"status": "failed", "ok": False, "error": why, "message": why}
                    results.append(r)
                    if on_result:
                        on_result(r)
                else:
                    keep.append(s)
            pending = keep
    return results


def die_with_parent() -> None:
    """This process gets SIGKILL when its parent ends (Linux; elsewhere nothing)."""
    try:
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
