"""Fleet batch: the demo fleet through the local pool and a real Dask LocalCluster, resume, faults.

The demo fleet (2 districts x 3 buses x 3 days) hides three effects; the report must rank those
buses first in their district and the gap diagnosis must name each one. The store written by the
pool and by Dask must be equal; a run killed (client or one worker) and re-run must leave the store
equal to an uninterrupted run's.
"""

from __future__ import annotations

import gzip
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest

from tcdiag.fleet.demo import make_fleet
from tcdiag.fleet.ingest import ingest, status
from tcdiag.fleet.report import report
from tcdiag.fleet.sources import FleetError, assign, discover, load_manifest

TCDIAG = [sys.executable, "-m", "tcdiag.cli"]


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    root = tmp_path_factory.mktemp("fleet")
    return make_fleet(root, workers=2)


@pytest.fixture(scope="module")
def pool_store(fleet, tmp_path_factory):
    store = tmp_path_factory.mktemp("stores") / "pool"
    s = ingest([fleet["captures"]], store, workers=2, gap=True)
    return store, s


def store_snapshot(store: Path) -> dict:
    """Everything a reader of the store sees: the trips rows, and each trip's states rows (whichever
    file holds them)."""
    trips = pq.read_table(store / "trips").sort_by("key")
    st = ds.dataset(store / "states", partitioning="hive").to_table()
    st = pa.table({c: (st.column(c).cast(pa.string()) if pa.types.is_dictionary(st.column(c).type) else st.column(c))
                   for c in st.column_names})
    parts = {}
    for k in sorted(set(st.column("trip").to_pylist())):
        parts[k] = st.filter(pc.equal(st.column("trip"), k)).sort_by("timestamp_s")
    return {"trips": trips, "parts": parts}


def assert_same_store(a: Path, b: Path):
    sa, sb = store_snapshot(a), store_snapshot(b)
    assert sa["trips"].num_rows == sb["trips"].num_rows
    diff = [c for c in sa["trips"].column_names if c not in sb["trips"].column_names
            or not sa["trips"].column(c).equals(sb["trips"].column(c))]
    assert not diff and sa["trips"].equals(sb["trips"]), diff
    assert sorted(sa["parts"]) == sorted(sb["parts"]) == sorted(sa["trips"].column("key").to_pylist())
    for k in sa["parts"]:
        assert sa["parts"][k].equals(sb["parts"][k]), k
    for s in (a, b):  # no key twice, in any file, for any reader
        assert len(ds.dataset(s / "trips").to_table(columns=["key"])) == sa["trips"].num_rows


def test_demo_fleet_ranked_and_diagnosed(fleet, pool_store, tmp_path):
    store, s = pool_store
    assert s["done"] == 18 and s["failed"] == 0 and s["unassigned"] == 0
    r = report(store, tmp_path / "report")
    truth = {(b["district"], b["bus"]): [e.split(":")[0] for e in b["effects"]] for b in fleet["truth"]["buses"]}
    for d in r["districts"]:
        hidden = [b for (dist, b), e in truth.items() if dist == d["district"] and e]
        # every bus with a hidden effect ranks above every clean bus of its district
        assert set(d["ranking"][:len(hidden)]) == set(hidden), (d["district"], d["ranking"])
        for b in d["buses_table"]:
            want = "+".join(sorted(truth[(d["district"], b["bus"])])) or "none"
            assert b["gap_effects"] == want, (b["bus"], b["gap_answer"])
    # the bus with the largest effect stands out by the consumption rule alone
    lincoln = next(d for d in r["districts"] if d["district"] == "lincoln")
    assert lincoln["stand_out_buses"] == ["L-101"]
    html = (tmp_path / "report" / "lincoln.html").read_text()
    assert "L-101" in html and "engine_braking" in html and 'id="plot-ranking"' in html
    for f in ("index.html", "districts.csv", "lincoln_buses.csv", "monroe_trips.csv", "monroe_weekly.csv"):
        assert (tmp_path / "report" / f).stat().st_size > 0
    weeks = {line.split(",")[0] for line in (tmp_path / "report" / "monroe_weekly.csv").read_text().splitlines()[1:]}
    assert len(weeks) == 3


def test_store_readable_without_tcdiag(pool_store):
    store, _ = pool_store
    d = ds.dataset(store / "states", format="parquet", partitioning="hive")
    assert {"district", "week", "bus", "date", "trip", "converter_loss_w", "state"} <= set(d.schema.names)
    t = d.to_table(filter=ds.field("bus") == "M-201", columns=["trip", "date"])
    trips = pq.read_table(store / "trips").to_pandas()
    m201 = trips[trips.bus == "M-201"]
    assert set(t.column("trip").to_pylist()) == set(m201.key)
    assert t.num_rows == int(m201.samples.sum())
    assert sorted(m201.date) == ["2025-10-06", "2025-10-14", "2025-10-22"]
    # the per-trip converter loss of the trips table is the states' own sum (the store is coherent)
    for _, row in m201.iterrows():
        st = d.to_table(filter=ds.field("trip") == row.key, columns=["timestamp_s", "converter_loss_w"]).to_pandas()
        dt = np.diff(st.timestamp_s.to_numpy(), append=np.nan)
        dt[-1] = np.nanmedian(dt)
        assert np.nansum(st.converter_loss_w * dt) / 3600 == pytest.approx(row.converter_loss_wh, rel=1e-6)


def test_rerun_skips_and_changed_file_is_redone(fleet, pool_store, tmp_path):
    store, _ = pool_store
    s = ingest([fleet["captures"]], store, workers=2, gap=True)
    assert s["done"] == 0 and s["skipped"] == 18 and s["gap"]["skipped"] == 6 and s["gap"]["done"] == 0
    st = status(store)
    assert st["trips"] == 18 and st["failed"] == 0 and st["last_run"]["skipped"] == 18


def test_dask_localcluster_equals_pool(fleet, pool_store, tmp_path):
    store, _ = pool_store
    s = ingest([fleet["captures"]], tmp_path / "dask", workers=2, scheduler="local")
    assert s["done"] == 18 and s["executor"] == "dask local"
    assert_same_store(store, tmp_path / "dask")


def _small_tree(fleet, dst: Path, district="lincoln") -> Path:
    src = Path(fleet["captures"]) / district
    shutil.copytree(src, dst / district)
    return dst


def test_changed_file_replaces_its_rows(fleet, tmp_path):
    src = _small_tree(fleet, tmp_path / "src")
    store = tmp_path / "store"
    ingest([src], store, workers=2)
    f = sorted((src / "lincoln" / "L-102").glob("*.log.gz"))[0]
    before = {r["source"]: r["key"] for r in pq.read_table(store / "trips").to_pylist()}
    # the logger rewrote the file: the first half of it only
    data = gzip.decompress(f.read_bytes()).splitlines(keepends=True)
    f.write_bytes(gzip.compress(b"".join(data[: len(data) // 2])))
    s = ingest([src], store, workers=2)
    assert s["done"] == 1 and s["skipped"] == 8 and s["replaced"] == [str(f.resolve())]
    rows = pq.read_table(store / "trips").to_pylist()
    assert len(rows) == 9
    new = {r["source"]: r for r in rows}
    assert new[str(f.resolve())]["key"] != before[str(f.resolve())]
    from tcdiag.fleet.store import Store

    have = Store(store).states_index()["index"]
    assert len(have) == 9 and before[str(f.resolve())] not in have and new[str(f.resolve())]["key"] in have


def test_faults_recorded_and_batch_goes_on(fleet, tmp_path):
    src = tmp_path / "src"
    bus = src / "lincoln" / "L-101"
    bus.mkdir(parents=True)
    good = sorted((Path(fleet["captures"]) / "lincoln" / "L-101").glob("*.log.gz"))
    shutil.copy(good[0], bus / "good.log.gz")
    raw = good[1].read_bytes()
    (bus / "cut.log.gz").write_bytes(raw[: len(raw) // 2])           # a logger that lost power
    (bus / "junk.log").write_bytes(np.random.default_rng(0).bytes(20000))  # not a capture
    (src / "unsorted").mkdir()
    shutil.copy(good[2], src / "unsorted" / "stray.log.gz")         # no bus in the manifest
    (bus / "notes.txt").write_text("not a capture by name")
    man = tmp_path / "fleet.csv"
    man.write_text("pattern,bus,district\n*/lincoln/L-101/*,L-101,lincoln\n")
    store = tmp_path / "store"
    r = subprocess.run(TCDIAG + ["fleet", "ingest", str(src), "--store", str(store), "--manifest", str(man), "--json"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 1, r.stderr  # a batch with failures exits non-zero and says how many (issue 24)
    assert "captures failed" in r.stderr and "Traceback" not in r.stderr
    s = json.loads(r.stdout)
    assert s["sources"] == 4 and s["ignored_files"] == 1 and s["unassigned"] == 1
    assert s["unassigned_sources"][0]["source"].endswith("stray.log.gz")
    assert s["done"] >= 1
    failed = {Path(f["source"]).name: f for f in s["failures"]}
    assert "junk.log" in failed and failed["junk.log"]["message"]
    # the good capture is in the store whatever happened to the others
    trips = pq.read_table(store / "trips").to_pylist()
    assert any(t["source"].endswith("good.log.gz") for t in trips)
    # cut capture: analyzed from the frames before the cut, or recorded as failed, never lost silently
    assert any(t["source"].endswith("cut.log.gz") for t in trips) or "cut.log.gz" in failed
    st = status(store)
    assert st["failed"] == len(failed) + 1  # + the unassigned capture
    stages = {Path(e["source"]).name: e["stage"] for e in st["errors"]}
    assert stages["stray.log.gz"] == "assign"
    r = subprocess.run(TCDIAG + ["fleet", "status", str(store)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "junk.log" in r.stdout and "failed" in r.stdout


def _children(pid: int) -> list[int]:
    try:
        return [int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _wait_parts(store: Path, n: int, proc, timeout=120):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if len(list((store / "trips").glob("part-*.parquet"))) >= n if (store / "trips").exists() else False:
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.05)
    return False


@pytest.mark.parametrize("victim", ["worker", "client", "ctrl-c"])
def test_killed_run_resumes_to_the_same_store(fleet, tmp_path, victim):
    src = _small_tree(fleet, tmp_path / "src")
    ref = tmp_path / "ref"
    ingest([src], ref, workers=2)
    store = tmp_path / "store"
    p = subprocess.Popen(TCDIAG + ["fleet", "ingest", str(src), "--store", str(store), "--workers", "2", "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    assert _wait_parts(store, 2, p), "the ingest finished before it could be interrupted"
    if victim == "worker":
        workers = [c for c in _children(p.pid) if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()]
        assert workers
        os.kill(workers[0], signal.SIGKILL)
        outp, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
        s = json.loads(outp)
        # the tasks of the broken pool were resubmitted: the run itself completed, nothing failed
        assert s["done"] == 9 and s["failed"] == 0
    elif victim == "ctrl-c":  # a terminal's Ctrl-C: SIGINT to the whole process group, workers too
        os.killpg(p.pid, signal.SIGINT)
        outp, err = p.communicate(timeout=120)
        assert p.returncode == 130, err
        assert err.strip().count("\n") == 0 and "interrupted" in err and "goes on from there" in err, err
        assert "Traceback" not in err
    else:
        os.killpg(p.pid, signal.SIGKILL)
        p.communicate(timeout=60)
    s2 = ingest([src], store, workers=2)
    assert s2["failed"] == 0
    assert len(pq.read_table(store / "trips")) == 9
    assert_same_store(ref, store)
    assert not list(store.rglob(".*.tmp"))


def test_assignment_layout_manifest_serial(tmp_path):
    for rel in ("north/B1/a.log", "north/B1/sub/b.asc.gz", "south/B2/c.blf", "loose.log", "north/B1/a.truth.json",
                "CE-1234ABCD/00000001/00000001.MF4", ".hidden/x.log"):
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"x")
    found, ignored, _ = discover([tmp_path])
    rels = sorted(s.rel for s in found)
    assert rels == ["CE-1234ABCD/00000001/00000001.MF4", "loose.log", "north/B1/a.log", "north/B1/sub/b.asc.gz", "south/B2/c.blf"]
    assert [p.name for p in ignored] == ["a.truth.json"]
    assign(found, None)
    by = {s.rel: (s.district, s.bus) for s in found}
    assert by["north/B1/sub/b.asc.gz"] == ("north", "B1") and by["south/B2/c.blf"] == ("south", "B2")
    assert by["loose.log"] == (None, None)  # not guessed
    man = tmp_path / "m.csv"
    man.write_text("serial,bus,district,date\nCE-1234ABCD,bus-7,east,2025-01-02\n")
    found, _, _ = discover([tmp_path], exclude=[man])
    assign(found, load_manifest(man))
    by = {s.rel: (s.district, s.bus, s.date) for s in found}
    assert by["CE-1234ABCD/00000001/00000001.MF4"] == ("east", "bus-7", "2025-01-02")
    assert by["north/B1/a.log"] == (None, None, None)  # a manifest replaces the layout
    bad = tmp_path / "bad.csv"
    bad.write_text("file,bus\nx,y\n")
    with pytest.raises(FleetError, match="pattern or serial"):
        load_manifest(bad)


def test_fleet_cli_help_and_errors(tmp_path):
    for cmd in (["fleet", "--help"], ["fleet", "ingest", "--help"], ["fleet", "report", "--help"], ["fleet", "status", "--help"],
                ["fleet", "demo", "--help"]):
        r = subprocess.run(TCDIAG + cmd, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and "Usage" in r.stdout
    r = subprocess.run(TCDIAG + ["fleet", "status", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not a fleet store" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run(TCDIAG + ["fleet", "ingest", str(tmp_path / "nope"), "--store", str(tmp_path / "s")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "source not found" in r.stderr
    for extra, msg in ((["--gap-baseline", "district"], "needs --gap"), (["--gap", "--gap-baseline", "fleet"], "choose preset or district")):
        r = subprocess.run(TCDIAG + ["fleet", "ingest", str(tmp_path), "--store", str(tmp_path / "s")] + extra,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode != 0 and msg in r.stderr and "Traceback" not in r.stderr, r.stderr


# -- at scale: the lock, a real cluster, healing, bad input (issue 23) -------------------------------

ENV = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}


@pytest.fixture(scope="module")
def small(fleet, tmp_path_factory):
    """One district's 9 captures and the store an uninterrupted pool run makes of them."""
    root = tmp_path_factory.mktemp("small")
    src = _small_tree(fleet, root / "src")
    ref = root / "ref"
    ingest([src], ref, workers=2)
    return src, ref


def _lock_state(store: Path):
    try:
        return json.loads((store / ".lock").read_text()).get("state")
    except (OSError, ValueError):
        return None


def test_two_ingests_at_once_serialize_and_a_report_reads_snapshots(small, tmp_path):
    """A cron job and a person: the second ingest says who runs and stops, a third waits for it; a
    reader meanwhile always sees whole trips, each once; no states part is lost."""
    src, ref = small
    store = tmp_path / "store"
    p1 = subprocess.Popen(TCDIAG + ["fleet", "ingest", str(src), "--store", str(store), "--workers", "2", "--json"], env=ENV,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while _lock_state(store) != "held" and time.time() - t0 < 60:
        time.sleep(0.02)
    assert _lock_state(store) == "held"
    r2 = subprocess.run(TCDIAG + ["fleet", "ingest", str(src), "--store", str(store)], env=ENV, capture_output=True, text=True,
                        timeout=60)
    assert r2.returncode == 2 and "another ingest is running on this store" in r2.stderr and f"pid {p1.pid}" in r2.stderr
    assert "Traceback" not in r2.stderr
    p3 = subprocess.Popen(TCDIAG + ["fleet", "ingest", str(src), "--store", str(store), "--wait", "--json"], env=ENV,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    from tcdiag.fleet.store import Store

    counts, reports = [], 0
    while p1.poll() is None:
        t = Store(store).trips(["bus", "samples"])
        keys = t.column("key").to_pylist()
        assert len(keys) == len(set(keys)) and all(n and n > 0 for n in t.column("samples").to_pylist())
        counts.append(len(keys))
        if keys and reports < 2:
            rep = report(store, tmp_path / f"rep{reports}")
            assert sum(d["trips"] for d in rep["districts"]) >= len(keys)
            reports += 1
    assert counts == sorted(counts)  # trips only ever arrive
    o1, e1 = p1.communicate(timeout=300)
    o3, e3 = p3.communicate(timeout=300)
    assert p1.returncode == 0 and p3.returncode == 0, (e1, e3)
    s1, s3 = json.loads(o1), json.loads(o3)
    assert s1["done"] == 9 and s3["done"] == 0 and s3["skipped"] == 9 and s3["lock"]["waited_seconds"] > 0
    assert "waiting for the ingest running" in e3
    assert_same_store(ref, store)
    assert not Store(store).states_index()["superseded"] and status(store)["states_missing"] == 0


def test_dask_scheduler_and_two_worker_processes(small, tmp_path):
    """`dask scheduler` and two `dask worker` processes, the ingest through --scheduler tcp://...: the
    store equals the pool's."""
    src, ref = small
    dask = str(Path(sys.executable).parent / "dask")
    sf = tmp_path / "scheduler.json"
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard", "--scheduler-file", str(sf)],
                              env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        t0 = time.time()
        while not sf.exists() and time.time() - t0 < 60:
            time.sleep(0.1)
        addr = json.loads(sf.read_text())["address"]
        assert addr.startswith("tcp://127.0.0.1:")
        for i in range(2):
            procs.append(subprocess.Popen([dask, "worker", addr, "--nworkers", "1", "--nthreads", "1", "--no-dashboard",
                                           "--name", f"bus-depot-{i}", "--local-directory", str(tmp_path / f"w{i}")],
                                          env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        from distributed import Client

        with Client(addr, timeout="30s") as c:
            c.wait_for_workers(2, timeout=120)
            assert sorted(w["name"] for w in c.scheduler_info(n_workers=-1)["workers"].values()) == ["bus-depot-0", "bus-depot-1"]
        store = tmp_path / "store"
        r = subprocess.run(TCDIAG + ["fleet", "ingest", str(src), "--store", str(store), "--scheduler", addr, "--json"], env=ENV,
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr
        s = json.loads(r.stdout)
        assert s["done"] == 9 and s["failed"] == 0 and s["executor"] == f"dask {addr}"
        assert_same_store(ref, store)
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


def test_store_heals_truncated_and_deleted_parts(small, pool_store, tmp_path):
    src, ref = small
    from tcdiag.fleet.ingest import heal
    from tcdiag.fleet.store import FileSet, Store

    store = tmp_path / "store"
    shutil.copytree(ref, store)
    weeks = sorted((store / "states").rglob("c-*.parquet"))
    assert len(weeks) == 3  # the district's three weeks, three trips each
    weeks[0].write_bytes(weeks[0].read_bytes()[:1000])  # truncated
    weeks[1].unlink()  # deleted behind its trips rows
    st = status(store)
    assert [p["path"] for p in st["unreadable"]] == [str(weeks[0])] and st["states_missing"] == 6
    r = subprocess.run(TCDIAG + ["fleet", "status", str(store)], env=ENV, capture_output=True, text=True, timeout=60)
    assert str(weeks[0]) in r.stdout and "6 trips have no states" in r.stdout
    s = ingest([src], store, workers=2)
    assert s["done"] == 6 and s["skipped"] == 3 and s["failed"] == 0
    assert [q["path"] for q in s["healed"]["quarantined"]] == [str(weeks[0])] and len(s["healed"]["states_redone"]) == 6
    assert (store / "quarantine" / weeks[0].relative_to(store)).exists()
    assert_same_store(ref, store)
    st = status(store)
    assert st["states_missing"] == 0 and not st["unreadable"] and st["quarantined"][0]["path"] == str(weeks[0])
    # the trips file cut short: every trip in it is redone; its states (now without a trip) replaced
    tf, n_tf, _ = FileSet(store / "trips").compacted[0]
    tf.write_bytes(tf.read_bytes()[: tf.stat().st_size // 2])
    r = subprocess.run(TCDIAG + ["fleet", "ingest", str(src), "--store", str(store), "--json"], env=ENV, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["done"] == n_tf and s["skipped"] == 9 - n_tf and [q["path"] for q in s["healed"]["quarantined"]] == [str(tf)]
    assert s["healed"]["orphan_states_removed"] == n_tf
    assert_same_store(ref, store)
    # a gap diagnosis file cut short: reported, set aside; the buses are diagnosed again by the next --gap
    gstore = tmp_path / "gstore"
    shutil.copytree(pool_store[0], gstore)
    gf = FileSet(gstore / "gap").compacted[0][0]
    gf.write_bytes(gf.read_bytes()[:300])
    assert [p["path"] for p in status(gstore)["unreadable"]] == [str(gf)]
    h = heal(Store(gstore))
    assert [q["path"] for q in h["done"]["quarantined"]] == [str(gf)] and Store(gstore).gaps().num_rows == 0


def test_symlinks_copies_and_dangling_links(fleet, tmp_path):
    """Decided (docs/fleet.md): a capture is where it is found, links not resolved (its bus is the
    link's folder); the same content found twice is analyzed once, the other listed as a duplicate,
    said loudly when it sits under another bus; a link to nothing is a counted skip."""
    good = sorted((Path(fleet["captures"]) / "lincoln" / "L-101").glob("*.log.gz"))
    src = tmp_path / "src" / "lincoln"
    for b in ("L-101", "L-102", "L-103"):
        (src / b).mkdir(parents=True)
    (tmp_path / "elsewhere").mkdir()
    shutil.copy(good[0], tmp_path / "elsewhere" / "a.log.gz")
    os.symlink(tmp_path / "elsewhere" / "a.log.gz", src / "L-101" / "a.log.gz")       # outside the source folder
    os.symlink(src / "L-101" / "a.log.gz", src / "L-102" / "a-too.log.gz")             # inside a second bus folder
    shutil.copy(good[1], src / "L-101" / "b.log.gz")
    shutil.copy(good[1], src / "L-103" / "b-copy.log.gz")                             # byte-identical under another bus
    os.symlink(tmp_path / "nowhere.log.gz", src / "L-101" / "gone.log.gz")             # dangling
    store = tmp_path / "store"
    r = subprocess.run(TCDIAG + ["fleet", "ingest", str(tmp_path / "src"), "--store", str(store), "--json"], env=ENV,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    s = json.loads(r.stdout)
    assert s["sources"] == 4 and s["done"] == 2 and s["failed"] == 0
    assert s["dangling_links"] == [str(src / "L-101" / "gone.log.gz")]
    dup = {Path(d["source"]).name: d for d in s["duplicates"]}
    assert set(dup) == {"a-too.log.gz", "b-copy.log.gz"}
    assert dup["a-too.log.gz"]["same_as"] == str(src / "L-101" / "a.log.gz") and dup["a-too.log.gz"]["bus"] == "L-102"
    assert dup["b-copy.log.gz"]["same_as"] == str(src / "L-101" / "b.log.gz") and dup["b-copy.log.gz"]["same_as_bus"] == "L-101"
    rows = {Path(t["source"]).name: t for t in pq.read_table(store / "trips").to_pylist()}
    assert set(rows) == {"a.log.gz", "b.log.gz"} and {t["bus"] for t in rows.values()} == {"L-101"}
    assert rows["a.log.gz"]["source"] == str(src / "L-101" / "a.log.gz") and rows["a.log.gz"]["source_rel"] == "lincoln/L-101/a.log.gz"
    r = subprocess.run(TCDIAG + ["fleet", "ingest", str(tmp_path / "src"), "--store", str(store)], env=ENV, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "2 already in the store" in r.stdout
    assert "b-copy.log.gz (same content as" in r.stdout and "assigned to lincoln/L-103 here, to lincoln/L-101 there" in r.stdout
    assert "gone.log.gz: a symbolic link to nothing" in r.stdout
    # a manifest date sets the trip's date (and its week's partition), the clock still its start
    man = tmp_path / "m.csv"
    man.write_text("pattern,bus,district,date\n*/L-101/b.log.gz,L-101,lincoln,2025-11-03\n")
    s = ingest([src / "L-101" / "b.log.gz"], tmp_path / "mstore", manifest=man, workers=1)
    assert s["done"] == 1
    row = pq.read_table(tmp_path / "mstore" / "trips").to_pylist()[0]
    assert row["date"] == "2025-11-03" and row["week"] == "2025-W45"
    assert row["start_utc"] == rows["b.log.gz"]["start_utc"] and row["start_utc"].startswith(rows["b.log.gz"]["date"])
    assert list((tmp_path / "mstore" / "states" / "district=lincoln").iterdir())[0].name == "week=2025-W45"


def test_gap_against_the_districts_own_calibration(fleet, tmp_path):
    """--gap-baseline district: a district of three buses calibrates its type on its own buses
    (gap calibrate), kept in the store under a key of its trips and settings, and each bus is
    diagnosed against it; the bus with the hidden effect keeps its diagnosis (the median over the
    buses keeps one bus's effect out of the type). Unchanged, nothing is calibrated or diagnosed
    again; against the preset the buses are diagnosed anew."""
    src = _small_tree(fleet, tmp_path / "src")
    store = tmp_path / "store"
    s = ingest([src], store, workers=2, gap="district")
    g = s["gap"]
    assert g["baseline"] == "district" and g["failed"] == 0 and g["done"] == 3
    cal = g["calibrated"]["lincoln"]
    assert cal["buses"] == 3 and Path(cal["vehicle"]).is_file()
    cdir = store / "calibration" / "district=lincoln"
    assert {p.name for p in cdir.iterdir()} >= {"vehicle.toml", "calibration.json", "key"}
    truth = {b["bus"]: [e.split(":")[0] for e in b["effects"]] for b in fleet["truth"]["buses"] if b["district"] == "lincoln"}
    got = {b["bus"]: b["effects"] for b in g["buses"]}
    for bus, eff in truth.items():
        if eff:
            assert got[bus] == "+".join(sorted(eff)), (bus, got)
    from tcdiag.fleet.store import Store

    rows = Store(store).gaps().to_pylist()
    assert len(rows) == 3 and all(r["objective_floor_heldout"] and r["objective_floor_heldout"] > 0 for r in rows), rows
    above = [r["objective_shrink_heldout_above_floor"] for r in rows]
    # the bus with the effect lies above its type's floor (a clean one may not: then the plain rule, and null)
    assert any(a is not None for a in above) and all(a is None or a <= 1.0 for a in above), above
    # the district's report shows each bus's share above the floor, in per cent of the store's share
    rep = report(store, tmp_path / "report")
    table = {b["bus"]: b for d in rep["districts"] for b in d["buses_table"]}
    for r in rows:
        a, got = r["objective_shrink_heldout_above_floor"], table[r["bus"]]["gap_shrink_above_floor_pct"]
        assert (got is None) if a is None else got == pytest.approx(100 * a), (r["bus"], a, got)
    stamp = (cdir / "key").stat().st_mtime_ns
    s2 = ingest([src], store, workers=2, gap="district")
    assert s2["gap"]["done"] == 0 and s2["gap"]["skipped"] == 3 and (cdir / "key").stat().st_mtime_ns == stamp
    s3 = ingest([src], store, workers=2, gap=True)
    assert s3["gap"]["baseline"] == "preset" and s3["gap"]["done"] == 3 and s3["gap"]["calibrated"] == {}
    assert all(r["objective_floor_heldout"] is None for r in Store(store).gaps().to_pylist())  # the preset has no floor
    with pytest.raises(FleetError, match="gap baseline"):
        ingest([src], store, workers=2, gap="fleet")


def test_a_district_that_cannot_be_calibrated_falls_back_to_the_preset(tmp_path):
    """A district whose trips cannot be read (gone since they were ingested) is not calibrated: the
    reason is returned, no calibration is kept, and the caller diagnoses its buses against the
    preset; a district of two buses is not calibrated at all."""
    from tcdiag.fleet.ingest import _district_calibrations, _NoProgress, default_settings
    from tcdiag.fleet.store import Store

    store = Store(tmp_path / "store", create=True)
    runs = {("gone", f"b{k}"): [{"key": f"k{k}", "source": str(tmp_path / f"missing{k}.log")}] for k in range(3)}
    runs.update({("small", f"s{k}"): [{"key": f"s{k}", "source": str(tmp_path / "x.log")}] for k in range(2)})
    cals, failed = _district_calibrations(store, default_settings(), "{}", runs, 1, _NoProgress())
    assert cals == {} and set(failed) == {"gone"} and "missing0.log" in failed["gone"]
    assert not (store.root / "calibration" / "district=gone" / "key").exists()


def test_a_districts_calibration_reads_a_sample_of_a_big_district(tmp_path, monkeypatch):
    """A district of 40 buses with 10 trips each calibrates on each sampled bus's latest
    CAL_TRIPS_PER_BUS trips of CAL_MAX_BUSES buses spread over the names, the first and last among
    them: what a calibration costs does not grow with the district's year."""
    import tcdiag.gap.calibrate as C
    from tcdiag.fleet import ingest as I
    from tcdiag.fleet.store import Store

    seen = {}

    def calibrate(buses, **kw):  # records what it was given, then fails as a real one on missing files
        seen.update(buses)
        raise C.CalibrationError("recorded")

    monkeypatch.setattr(C, "calibrate", calibrate)
    runs = {("big", f"b{k:02d}"): [{"key": f"k{k}-{j}", "source": f"/x/b{k:02d}-{j}.log"} for j in range(10)] for k in range(40)}
    cals, failed = I._district_calibrations(Store(tmp_path / "s", create=True), I.default_settings(), "{}", runs, 1, I._NoProgress())
    assert failed == {"big": "CalibrationError: recorded"} and cals == {}
    assert len(seen) == I.CAL_MAX_BUSES and {"b00", "b39"} <= set(seen)
    assert all(v == [f"/x/{b}-{j}.log" for j in range(10 - I.CAL_TRIPS_PER_BUS, 10)] for b, v in seen.items())


def test_a_buses_gap_diagnosis_reads_its_latest_trips(tmp_path, monkeypatch):
    """A bus with a school year of trips is diagnosed on its latest GAP_TRIPS_PER_BUS (by date and
    start), not all of them; the gap row's key is of those trips, so a new trip diagnoses it anew."""
    import pyarrow as pa

    from tcdiag.fleet import ingest as I

    srcs = []
    for j in range(10):
        p = tmp_path / f"t{j}.log"
        p.write_text("x")
        srcs.append(p)
    # stored out of order: the latest are by date, then start
    rows = [{"key": f"k{j}", "bus": "b1", "district": "d", "date": f"2026-03-{10 + j:02d}", "start_utc": None, "source": str(srcs[j])}
            for j in reversed(range(10))]

    class FakeStore:
        root = tmp_path / "store"

        def trips(self, cols):
            return pa.Table.from_pylist(rows).select(["key", *cols])

        def read_rows(self, table, cols):
            return pa.Table.from_pylist([], schema=pa.schema([("key", pa.string()), ("bus", pa.string()), ("district", pa.string())]))

        def remove_rows(self, table, keys):
            pass

    seen = []
    monkeypatch.setattr(I.executor, "run", lambda fn, specs, **kw: seen.extend(specs) or [])
    I._run_gap(FakeStore(), I.default_settings(), "{}", 1, None, I._NoProgress())
    assert len(seen) == 1
    want = [str(srcs[j]) for j in range(10 - I.GAP_TRIPS_PER_BUS, 10)]
    assert seen[0]["paths"] == want and seen[0]["trip_keys"] == [f"k{j}" for j in range(10 - I.GAP_TRIPS_PER_BUS, 10)]
    key = seen[0]["key"]
    rows.append({"key": "k10", "bus": "b1", "district": "d", "date": "2026-03-20", "start_utc": None, "source": str(srcs[0])})
    seen.clear()
    I._run_gap(FakeStore(), I.default_settings(), "{}", 1, None, I._NoProgress())
    assert seen[0]["trip_keys"][-1] == "k10" and seen[0]["key"] != key


def test_a_district_calibrated_by_an_older_method_is_calibrated_again(tmp_path, monkeypatch):
    """The calibration's key carries its method (CAL_METHOD): a store calibrated before the type's
    model correction existed is calibrated again, one calibrated by this method is not."""
    import tcdiag.gap.calibrate as C
    from tcdiag.fleet import ingest as I
    from tcdiag.fleet.store import Store

    calls = []

    def calibrate(buses, **kw):
        calls.append(sorted(buses))
        raise C.CalibrationError("recorded")

    monkeypatch.setattr(C, "calibrate", calibrate)
    store = Store(tmp_path / "s", create=True)
    runs = {("d", f"b{k}"): [{"key": f"k{k}", "source": f"/x/b{k}.log"}] for k in range(3)}
    cdir = store.root / "calibration" / "district=d"
    cdir.mkdir(parents=True)
    (cdir / "vehicle.toml").write_text("")
    (cdir / "calibration.json").write_text(json.dumps({"buses": 3, "values": {}}))
    keys = sorted(f"k{k}" for k in range(3))
    for method, calibrated in (("2", True), (I.CAL_METHOD, False)):
        calls.clear()
        (cdir / "key").write_text(I._key("calibration", method, "d", *keys, "{}"))
        cals, failed = I._district_calibrations(store, I.default_settings(), "{}", runs, 1, I._NoProgress())
        assert bool(calls) is calibrated, method
        assert (set(failed) == {"d"}) is calibrated and (set(cals) == {"d"}) is not calibrated


def test_a_bus_diagnosed_by_an_older_method_is_diagnosed_again(tmp_path, monkeypatch):
    """A bus's gap key carries the diagnosis's method (GAP_METHOD): a store whose buses were
    diagnosed before a method change diagnoses them again; one diagnosed by this method does not."""
    import pyarrow as pa

    from tcdiag.fleet import ingest as I
    from tcdiag.fleet.store import GAP_SCHEMA, TRIP_SCHEMA, Store, atomic_write_table

    store = Store(tmp_path / "s", create=True)
    src = tmp_path / "b0.log"
    src.write_text("")
    atomic_write_table(pa.Table.from_pylist([{"key": "k0", "bus": "b0", "district": "d", "date": "2025-10-01",
                                              "start_utc": "2025-10-01T07:00:00Z", "source": str(src)}], schema=TRIP_SCHEMA),
                       store.trip_path("k0"))
    seen = []
    monkeypatch.setattr(I.executor, "run", lambda fn, specs, **kw: seen.extend(specs) or [])
    for method, again in (("3", True), (I.GAP_METHOD, False)):
        old = I._key("gap", method, "k0", "{}")
        for p in (store.root / "gap").glob("*.parquet"):
            p.unlink()
        atomic_write_table(pa.Table.from_pylist([{"key": old, "bus": "b0", "district": "d", "trips": 1}], schema=GAP_SCHEMA),
                           store.gap_path(old))
        seen.clear()
        _, skipped, _, _ = I._run_gap(store, I.default_settings(), "{}", 1, None, I._NoProgress())
        assert bool(seen) is again and skipped == (0 if again else 1), method


def test_a_trip_analyzed_by_an_older_method_is_analyzed_again(small, tmp_path, monkeypatch):
    """A trip's key carries the analysis's method (ANALYSIS_METHOD): after a change of method a
    store's trips are analyzed again (the gear and lockup a capture without ETC2 or ETC1's bit is
    given changed its states); by the same method they are skipped."""
    from tcdiag.fleet import ingest as I

    src, ref = small
    seen = []
    monkeypatch.setattr(I.executor, "run", lambda fn, specs, **kw: seen.extend(specs) or [])
    for method, again in ((I.ANALYSIS_METHOD, False), (I.ANALYSIS_METHOD + "-next", True)):
        store = tmp_path / f"store-{again}"
        shutil.copytree(ref, store)
        monkeypatch.setattr(I, "ANALYSIS_METHOD", method)
        seen.clear()
        s = ingest([src], store, workers=1)
        assert len(seen) == (9 if again else 0) and s["skipped"] == (0 if again else 9), (method, s["skipped"])
