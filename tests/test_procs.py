"""tcdiag's one module of process pools (tcdiag._procs): the task pool of batches and the fleet."""

import os

from tcdiag import _procs


def _task(spec):
    if spec["die"]:
        os._exit(9)  # the worker dies as a killed or out-of-memory one does: no exception, no result
    return {"i": spec["i"], "pid": os.getpid(), "square": spec["i"] ** 2}


def test_task_pool_gives_up_a_task_whose_worker_died_and_finishes_the_others():
    """One worker, the killer task last: the tasks before it finish (their results are in before the
    pool breaks); the killer is resubmitted to a new pool, dies again and is given up. (A break
    cannot say which task killed the worker: tasks still pending in a pool that breaks twice are
    given up with it; here none is.)"""
    specs = [{"i": i, "die": i == 3} for i in range(4)]
    died, seen = [], []

    def on_died(spec, why):
        died.append(spec["i"])
        return {"i": spec["i"], "failed": why}

    res = _procs.run_pool(_task, specs, 1, on_result=seen.append, on_died=on_died)
    by_i = {r["i"]: r for r in res}
    assert sorted(by_i) == list(range(4)) and len(res) == 4 and len(seen) == 4
    assert died == [3] and f"died {_procs.MAX_ATTEMPTS} times" in by_i[3]["failed"]
    assert all(by_i[i]["square"] == i * i and by_i[i]["pid"] != os.getpid() for i in range(3))


def test_fleet_and_batch_use_the_one_task_pool():
    """The fleet's executor and the batch runner start no pool of their own."""
    from pathlib import Path

    root = Path(_procs.__file__).parent
    for f in ("fleet/executor.py", "batch.py"):
        src = (root / f).read_text()
        assert "ProcessPoolExecutor" not in src and "run_pool" in src, f


_STATE = {}


def _read_state(i):
    return _STATE["k"] * i, os.getpid()


def test_a_pool_forked_for_one_call_sees_the_callers_state_as_it_is_then():
    """map_forked: results in the tasks' order, computed in other processes that see what the
    caller set just before the call (the gap diagnosis's trips), and a second call the new state."""
    _STATE["k"] = 3
    out = _procs.map_forked(_read_state, range(8), 2)
    assert [v for v, _ in out] == [3 * i for i in range(8)]
    assert all(pid != os.getpid() for _, pid in out)
    _STATE["k"] = 5
    assert [v for v, _ in _procs.map_forked(_read_state, range(3), 2)] == [0, 5, 10]


def test_no_module_but_procs_makes_a_process_pool():
    from pathlib import Path

    root = Path(_procs.__file__).parent
    makers = [str(p.relative_to(root)) for p in root.rglob("*.py")
              if p.name != "_procs.py" and "ProcessPoolExecutor(" in p.read_text()]
    assert makers == []
