"""Run fleet tasks on a local process pool (default) or on Dask distributed.

Both run the same task functions (:mod:`tcdiag.fleet.tasks`); the tasks write into the store
themselves and return summaries, which are all the client collects.

* ``pool``: tcdiag's task pool (:func:`tcdiag._procs.run_pool`, also the batch's), one worker per
  core by default (``spawn`` start: a worker never inherits the client's threads or locks). A worker
  that dies (killed, out of memory) breaks the pool: the unfinished tasks are resubmitted to a new
  pool; a task whose worker died twice is returned as failed (stage ``worker``) and the batch goes on.
* ``dask``: ``scheduler="local"`` starts a :class:`distributed.LocalCluster` of ``workers``
  single-threaded worker processes; any other value is a scheduler address (``tcp://host:8786``).
  Dask reschedules a task whose worker died; after its allowed failures the task is returned as failed.
"""

from __future__ import annotations

from .._procs import MAX_ATTEMPTS, default_workers  # noqa: F401  (the pool's, named here for the fleet)


def _died(spec, fn, why):
    base = {"status": "failed", "ok": False, "capture": spec.get("capture"), "error": why,
            "key": spec.get("key"), "source": spec.get("path"), "bus": spec.get("bus"),
            "district": spec.get("district"), "stage": "worker", "message": why}
    if fn.__name__ == "ingest_task" and spec.get("store"):
        from .store import Store
        from .tasks import write_error

        write_error(Store(spec["store"]), spec["path"], spec.get("digest"), "worker", why, spec.get("bus"), spec.get("district"))
    return base


def run_pool(fn, specs, workers: int, on_result=None):
    """Run fleet tasks on the local process pool (tcdiag._procs.run_pool); a task whose worker died
    twice is recorded as failed (stage ``worker``)."""
    from .._procs import run_pool as _run_pool

    return _run_pool(fn, specs, workers, on_result, on_died=lambda s, why: _died(s, fn, why))


def run_dask(fn, specs, scheduler: str, workers: int, on_result=None):
    """Run ``fn`` over ``specs`` on Dask distributed (``scheduler``: 'local' for a LocalCluster, or an
    address)."""
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler == "local":
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=40)
        client = Client(cluster)
    else:
        client = Client(scheduler, timeout="20s")
    results = []
    try:
        futs = {client.submit(fn, s, pure=False, retries=1): s for s in specs}
        for f in as_completed(list(futs)):
            s = futs[f]
            try:
                r = f.result()
            except Exception as e:  # KilledWorker and the like: the batch goes on
                r = _died(s, fn, f"{type(e).__name__}: {e}")
            results.append(r)
            if on_result:
                on_result(r)
            f.release()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return results


def run(fn, specs, workers: int | None = None, scheduler: str | None = None, on_result=None):
    """Run fleet tasks on the pool (default) or on Dask when ``scheduler`` is given; the summaries in
    completion order."""
    specs = list(specs)
    if not specs:
        return []
    workers = workers or default_workers()
    if scheduler:
        return run_dask(fn, specs, scheduler, workers, on_result)
    return run_pool(fn, specs, workers, on_result)
