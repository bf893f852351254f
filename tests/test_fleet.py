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
    """Everything a reader of the store sees: the trips rows and every states part's content."""
    trips = pq.read_table(store / "trips").sort_by("key")
    parts = {}
    for p in sorted((store / "states").rglob("part-*.parquet")):
        parts[p.relative_to(store).as_posix()] = pq.read_table(p)
    return {"trips": trips, "parts": parts}


def assert_same_store(a: Path, b: Path):
    sa, sb = store_snapshot(a), store_snapshot(b)
    assert sa["trips"].num_rows == sb["trips"].num_rows
    assert sa["trips"].equals(sb["trips"])
    assert sorted(sa["parts"]) == sorted(sb["parts"])
    for k in sa["parts"]:
        assert sa["parts"][k].equals(sb["parts"][k]), k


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
    assert {"district", "bus", "date", "trip", "converter_loss_w", "state"} <= set(d.schema.names)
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
    parts = list((store / "states").rglob("part-*.parquet"))
    assert len(parts) == 9 and not any(before[str(f.resolve())] in p.name for p in parts)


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
    assert r.returncode == 0, r.stderr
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
    found, ignored = discover([tmp_path])
    rels = sorted(s.rel for s in found)
    assert rels == ["CE-1234ABCD/00000001/00000001.MF4", "loose.log", "north/B1/a.log", "north/B1/sub/b.asc.gz", "south/B2/c.blf"]
    assert [p.name for p in ignored] == ["a.truth.json"]
    assign(found, None)
    by = {s.rel: (s.district, s.bus) for s in found}
    assert by["north/B1/sub/b.asc.gz"] == ("north", "B1") and by["south/B2/c.blf"] == ("south", "B2")
    assert by["loose.log"] == (None, None)  # not guessed
    man = tmp_path / "m.csv"
    man.write_text("serial,bus,district,date\nCE-1234ABCD,bus-7,east,2025-01-02\n")
    found, _ = discover([tmp_path], exclude=[man])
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
