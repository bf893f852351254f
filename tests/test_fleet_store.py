"""The fleet store at scale, without captures: compaction, readers, crash safety, snapshots, the lock,
schema evolution, healing, report pages and console output.

The reference for every read is the store written one file per capture (the layout before
compaction) and read file by file with plain pyarrow; the compacted store holds the same trips (the
synthetic generator draws the trips and the states from separate random streams).
"""

from __future__ import annotations

import json
import re
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest

from conftest import needs_peer
from tcdiag.fleet.ingest import heal, migrate, status
from tcdiag.fleet.report import report, unique_slugs
from tcdiag.fleet.sources import FleetError, load_manifest
from tcdiag.fleet.store import TRIP_SCHEMA, FileSet, Store, StoreLock, conform
from tcdiag.fleet.synthetic import synthetic_store, trips_table

TCDIAG = [sys.executable, "-m", "tcdiag.cli"]
ENV = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}

try:
    import duckdb
except ImportError:  # pragma: no cover
    duckdb = None


def file_by_file(store: Path, table="trips") -> pa.Table:
    """A table read the plain way, one pyarrow read per file (no tcdiag code)."""
    files = sorted((store / table).glob("*.parquet"))
    return pa.concat_tables([pq.read_table(f) for f in files], promote_options="default")


def per_trip(t: pa.Table, by=("trip",)) -> pa.Table:
    """The states' converter loss summed per trip (dictionary columns as text: each file has its own)."""
    t = pa.table({c: (t.column(c).cast(pa.string()) if pa.types.is_dictionary(t.column(c).type) else t.column(c))
                  for c in t.column_names})
    return t.group_by(list(by)).aggregate([("converter_loss_w", "sum")]).sort_by("trip")


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    root = tmp_path_factory.mktemp("fleetstore")
    kw = dict(buses=12, days=30, districts=3, samples=20, seed=3)
    comp = synthetic_store(root / "compacted", **kw)
    parts = synthetic_store(root / "parts", layout="parts", **kw)
    return root / "compacted", root / "parts", comp, parts


def test_synthetic_states_have_the_columns_analyze_writes(stores):
    """The synthetic store's states parts carry the columns of the states table `analyze` writes
    (an analysis of a few logged samples), each of tcdiag.trace's declared columns by its declared
    name: battery power at the terminals (V·I, what a logger measures), never a bare battery_power_w."""
    from tcdiag.analysis.analyze import analyze_wide
    from tcdiag.jobs.analyze import states_table
    from tcdiag.trace import COLUMNS

    n = 40
    t = np.arange(n) * 0.05
    wide = {"timestamp_s": t, "engine_speed_rpm": np.full(n, 1200.0), "trans_input_speed_rpm": np.full(n, 900.0),
            "vehicle_speed_kph": np.full(n, 30.0), "motor_torque_nm": np.full(n, 100.0), "motor_speed_rpm": np.full(n, 2000.0),
            "battery_voltage_v": np.full(n, 600.0), "battery_current_a": np.full(n, 20.0)}
    analyzed = states_table(analyze_wide(wide), "x.log").schema
    synth = pq.read_table(next(iter(sorted(stores[1].joinpath("states").rglob("*.parquet"))))).schema
    assert set(synth.names) - {"bus", "date", "trip"} == set(analyzed.names)
    declared = {c.name for c in COLUMNS.values() if "analysis" in c.sides}
    assert declared <= set(synth.names) and "battery_power_w" not in synth.names
    assert COLUMNS["battery_terminal_power_w"].basis == "terminal"


def test_compacted_store_is_few_files_and_read_alike_by_every_reader(stores):
    comp, parts, info, _ = stores
    assert info["trips"] == 360
    ref = file_by_file(parts).sort_by("key")
    assert ref.num_rows == 360 and len(list((parts / "trips").glob("*.parquet"))) == 360
    # compacted: the trips one file per week's ingest (six of one size class: fewer than the eight that
    # merge), each one row group per district; the states one file per district-week
    fs = FileSet(comp / "trips")
    assert not fs.parts and [n for _, n, _ in fs.compacted] == [60] * 6
    assert all(pq.ParquetFile(p).metadata.num_row_groups == 3 for p, _, _ in fs.compacted)
    weeks = {(d, r) for d, r in zip(ref.column("district").to_pylist(), ref.column("week").to_pylist())}
    assert len(list((comp / "states").rglob("*.parquet"))) == len(weeks)
    # tcdiag's reader, pyarrow.dataset, pandas, Dask and DuckDB see the same rows
    mine = Store(comp).trips().sort_by("key")
    assert mine.equals(ref)
    assert ds.dataset(comp / "trips").to_table().sort_by("key").equals(ref)
    import pandas as pd
    import dask.dataframe as dd

    p = pd.read_parquet(comp / "trips")
    assert len(p) == 360 and p.distance_mi.sum() == pytest.approx(pc.sum(ref.column("distance_mi")).as_py(), rel=1e-12)
    d = dd.read_parquet(comp / "trips", columns=["district", "distance_mi"]).groupby("district").distance_mi.sum().compute()
    want = ref.group_by("district").aggregate([("distance_mi", "sum")]).to_pandas().set_index("district").distance_mi_sum
    assert d.sort_index().to_numpy() == pytest.approx(want.sort_index().to_numpy(), rel=1e-12)
    # the states: one row per sample, hive partitions district and week, bus/date/trip as columns
    st = ds.dataset(comp / "states", partitioning="hive")
    assert {"district", "week", "bus", "date", "trip", "converter_loss_w"} <= set(st.schema.names)
    cnt = st.to_table(columns=["trip"]).column("trip").cast(pa.string()).value_counts()
    assert len(cnt) == 360 and set(c["counts"] for c in cnt.to_pylist()) == {20}
    ref_st = ds.dataset(parts / "states", partitioning="hive").to_table(columns=["trip", "converter_loss_w"])
    a = per_trip(st.to_table(columns=["trip", "converter_loss_w"]))
    b = per_trip(ref_st)
    assert a.column(1).to_pylist() == pytest.approx(b.column(1).to_pylist(), rel=1e-12)


@needs_peer(duckdb is None, "duckdb is not installed (pip install duckdb)")
def test_duckdb_reads_the_store(stores):
    comp, parts, _, _ = stores
    con = duckdb.connect()
    q = f"SELECT district, count(*) n, sum(distance_mi) mi FROM read_parquet('{comp}/trips/*.parquet') GROUP BY ALL ORDER BY 1"
    got = con.execute(q).fetchall()
    ref = file_by_file(parts).group_by("district").aggregate([("key", "count"), ("distance_mi", "sum")]).sort_by("district")
    assert [g[0] for g in got] == ref.column("district").to_pylist()
    assert [g[1] for g in got] == ref.column("key_count").to_pylist()
    assert [g[2] for g in got] == pytest.approx(ref.column("distance_mi_sum").to_pylist(), rel=1e-12)
    n = con.execute(f"SELECT count(*), count(DISTINCT trip) FROM read_parquet('{comp}/states/*/*/*.parquet', hive_partitioning=true) "
                    "WHERE district = 'lincoln'").fetchone()
    assert n == (120 * 20, 120)


def test_district_read_touches_only_its_row_groups(stores):
    comp, parts, _, _ = stores
    store = Store(comp)
    st: dict = {}
    t = store.read_rows("trips", ["district", "distance_mi"], districts=["monroe"], stats=st)
    assert set(t.column("district").to_pylist()) == {"monroe"} and t.num_rows == 120
    assert st["row_groups"] == 6 and st["row_groups_total"] == 18  # one of each file's three
    ref = file_by_file(parts)
    ref = ref.filter(pc.equal(ref.column("district"), "monroe"))
    assert sorted(t.column("key").to_pylist()) == sorted(ref.column("key").to_pylist())
    assert store.district_names() == ["adams", "lincoln", "monroe"]


def _land(store: Store, t: pa.Table):
    for i in range(t.num_rows):
        r = t.slice(i, 1)
        k = r.column("key")[0].as_py()
        tmp = store.trip_path(k).with_name(".x.tmp")
        store.trip_path(k).parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(r, tmp)
        os.replace(tmp, store.trip_path(k))


def test_compaction_tiers_and_a_crash_between_rename_and_deletes(tmp_path, monkeypatch):
    store = Store(tmp_path / "s", create=True)
    rng = np.random.default_rng(1)
    pairs = [("lincoln", f"L-{i}") for i in range(5)]
    days = [f"2025-09-{d:02d}" for d in range(1, 29)]
    ref = trips_table(pairs, days, rng, {p: 1.0 for p in pairs})  # 140 trips
    # ingests of 10 trips each: each lands its parts and compacts them into one file; size classes merge
    for i in range(0, 140, 10):
        _land(store, ref.slice(i, 10))
        store.compact(tables=("trips",))
        fs = FileSet(tmp_path / "s" / "trips")
        assert not fs.parts
    sizes = sorted(n for _, n, _ in FileSet(tmp_path / "s" / "trips").compacted)
    assert sizes == [10] * 6 + [80]  # eight files of 10 became one of 80
    assert store.trips().sort_by("key").equals(ref.sort_by("key"))
    # a crash after the compacted file is renamed in and before the parts it holds are deleted
    extra = trips_table([("lincoln", "L-9")], ["2025-10-01", "2025-10-02", "2025-10-03"], rng, {("lincoln", "L-9"): 1.2})
    _land(store, extra)
    real_unlink = Path.unlink

    def crash(self, missing_ok=False):
        if self.name.startswith("part-"):
            raise KeyboardInterrupt("power cut")
        return real_unlink(self, missing_ok=missing_ok)

    monkeypatch.setattr(Path, "unlink", crash)
    with pytest.raises(KeyboardInterrupt):
        store.compact(tables=("trips",))
    monkeypatch.setattr(Path, "unlink", real_unlink)
    fs = FileSet(tmp_path / "s" / "trips")
    assert len(fs.parts) == 3  # both the parts and the compacted file holding them are there
    want = pa.concat_tables([ref, extra]).sort_by("key")
    assert store.trips().sort_by("key").equals(want)  # tcdiag's reader: each trip once
    store.compact(tables=("trips",))  # the next ingest's compaction merges the part with its copy
    fs = FileSet(tmp_path / "s" / "trips")
    assert not fs.parts
    plain = file_by_file(tmp_path / "s").sort_by("key")
    assert plain.num_rows == 143 and plain.equals(want)  # any reader: each trip once


def test_copy_on_write_delete_and_a_superseded_file(tmp_path, monkeypatch):
    store = Store(tmp_path / "s", create=True)
    rng = np.random.default_rng(2)
    pairs = [("lincoln", f"L-{i}") for i in range(4)]
    ref = trips_table(pairs, [f"2025-09-{d:02d}" for d in range(1, 6)], rng, {p: 1.0 for p in pairs})
    _land(store, ref)
    store.compact(tables=("trips",))
    gone = ref.column("key").to_pylist()[:3]
    real_unlink = Path.unlink

    def crash(self, missing_ok=False):
        if self.name.startswith("c-"):
            raise KeyboardInterrupt("power cut")
        return real_unlink(self, missing_ok=missing_ok)

    monkeypatch.setattr(Path, "unlink", crash)
    with pytest.raises(KeyboardInterrupt):
        store.remove_rows("trips", gone)
    monkeypatch.setattr(Path, "unlink", real_unlink)
    assert len(FileSet(tmp_path / "s" / "trips").compacted) == 2  # the old file and its rewrite
    t = store.trips()
    assert t.num_rows == 17 and not set(gone) & set(t.column("key").to_pylist())
    st: dict = {}
    store.read_rows("trips", ["bus"], stats=st)
    assert len(st["superseded"]) == 1
    for p in st["superseded"]:  # what the heal does
        p.unlink()
    assert file_by_file(tmp_path / "s").num_rows == 17


SNAPSHOT_WRITER = textwrap.dedent("""
    import os, sys, numpy as np, pyarrow.parquet as pq
    from tcdiag.fleet.store import Store
    from tcdiag.fleet.synthetic import trips_table
    store = Store(sys.argv[1])
    rng = np.random.default_rng(5)
    pairs = [("lincoln", f"L-{i}") for i in range(10)]
    for day in range(1, 29):
        t = trips_table(pairs, [f"2025-09-{day:02d}"], rng, {p: 1.0 for p in pairs})
        for i in range(t.num_rows):
            r = t.slice(i, 1)
            p = store.trip_path(r.column("key")[0].as_py())
            pq.write_table(r, p.with_name("." + p.name + ".tmp"))
            os.replace(p.with_name("." + p.name + ".tmp"), p)
        store.compact(tables=("trips",))
        if day % 4 == 0:
            store.remove_rows("trips", t.column("key").to_pylist()[:2])
    print("done")
""")


def test_reads_during_compaction_are_consistent_snapshots(tmp_path):
    """A real writer process lands parts, compacts and deletes while this process reads: every read
    is one snapshot (each trip at most once, whole days only, never a file's disappearance)."""
    Store(tmp_path / "s", create=True)
    (tmp_path / "s" / "trips").mkdir()
    w = subprocess.Popen([sys.executable, "-c", SNAPSHOT_WRITER, str(tmp_path / "s")], env=ENV, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    store = Store(tmp_path / "s")
    reads = 0
    while w.poll() is None or reads < 3:
        t = store.trips(["date"])
        keys = t.column("key").to_pylist()
        assert len(keys) == len(set(keys))
        reads += 1
        if w.poll() is not None and reads >= 3:
            break
    out, err = w.communicate(timeout=120)
    assert w.returncode == 0 and "done" in out, err
    final = store.trips(["date"])
    assert final.num_rows == 280 - 7 * 2 and reads >= 3
    assert not store.problems


HOLDER = textwrap.dedent("""
    import sys, time
    from tcdiag.fleet.store import Store, StoreLock
    StoreLock(Store(sys.argv[1])).acquire()
    print("held", flush=True)
    time.sleep(float(sys.argv[2]))
""")


def test_lock_serializes_says_who_and_detects_a_stale_one(tmp_path):
    store = Store(tmp_path / "s", create=True)
    h = subprocess.Popen([sys.executable, "-c", HOLDER, str(store.root), "60"], env=ENV, stdout=subprocess.PIPE, text=True)
    try:
        assert h.stdout.readline().strip() == "held"
        with pytest.raises(FleetError, match=rf"another ingest is running on this store \(pid {h.pid} on "):
            StoreLock(store).acquire()
        with pytest.raises(FleetError, match="still locked after"):
            StoreLock(store).acquire(wait=True, timeout=0.3, poll=0.05)
        assert StoreLock(store).held_by_other()["pid"] == h.pid
        # the CLI: one line, exit 2, no traceback (the lock is taken before any capture is read)
        src = tmp_path / "src" / "d" / "b"
        src.mkdir(parents=True)
        (src / "x.log").write_text("(1.0) can0 123#00\n")
        r = subprocess.run(TCDIAG + ["fleet", "ingest", str(tmp_path / "src"), "--store", str(store.root)], env=ENV,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and "another ingest is running" in r.stderr and f"pid {h.pid}" in r.stderr
        assert "Traceback" not in r.stderr and r.stderr.strip().count("\n") == 0
        r = subprocess.run(TCDIAG + ["fleet", "status", str(store.root)], env=ENV, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and "an ingest is running" in r.stdout
    finally:
        h.send_signal(signal.SIGKILL)  # the holder dies without releasing: its lock file still says "held"
        h.wait()
    assert json.loads((store.root / ".lock").read_text())["state"] == "held"
    assert StoreLock(store).held_by_other() is None  # the OS released it
    lk = StoreLock(store).acquire()
    assert lk.stale["pid"] == h.pid  # taken over, and said
    lk.release()
    lk = StoreLock(store).acquire()
    assert lk.stale is None
    lk.release()


def test_schema_evolution_a_column_added_later(tmp_path):
    store = Store(tmp_path / "s", create=True)
    rng = np.random.default_rng(4)
    pairs = [("lincoln", "L-1"), ("lincoln", "L-2")]
    old = trips_table(pairs, ["2025-09-01", "2025-09-02"], rng, {p: 1.0 for p in pairs})
    old_schema = pa.schema([f for f in TRIP_SCHEMA if f.name != "fuel_l"])  # a store written before fuel_l existed
    store._write_rows(tmp_path / "s" / "trips", conform(old, TRIP_SCHEMA).select(old_schema.names), "trips")
    new = trips_table(pairs, ["2025-09-03"], rng, {p: 1.0 for p in pairs})
    new = new.append_column("idle_share", pa.array([0.25, 0.5]))  # a newer writer's column
    _land(store, new)
    t = store.trips().sort_by("date")
    assert t.num_rows == 6 and t.column("fuel_l").null_count == 6
    assert t.column("idle_share").to_pylist()[:4] == [None] * 4 and sorted(t.column("idle_share").to_pylist()[4:]) == [0.25, 0.5]
    store.compact(tables=("trips",))
    store._compact_dir(tmp_path / "s" / "trips", "trips", {"files_before": 0, "files_after": 0, "rows_rewritten": 0})
    t2 = store.trips().sort_by("key")
    assert t2.num_rows == 6 and "idle_share" in t2.column_names and "fuel_l" in t2.column_names
    assert sorted(x for x in t2.column("idle_share").to_pylist() if x is not None) == [0.25, 0.5]


def test_unreadable_files_reported_then_set_aside(stores, tmp_path):
    import shutil

    comp = tmp_path / "s"
    shutil.copytree(stores[0], comp)
    parts = sorted((comp / "states").rglob("c-*.parquet"))
    victim = parts[0]
    victim.write_bytes(victim.read_bytes()[:200])  # truncated
    kv = pq.read_metadata(parts[1]).metadata
    lost_keys = json.loads(kv[b"tcdiag.keys"])
    parts[1].unlink()  # deleted behind its trips rows
    lost = len(lost_keys)
    st = status(comp)
    assert [p["path"] for p in st["unreadable"]] == [str(victim)]
    n_victim = int(victim.name.split("-")[1][:-1])
    assert st["states_missing"] == lost + n_victim
    r = subprocess.run(TCDIAG + ["fleet", "status", str(comp)], env=ENV, capture_output=True, text=True, timeout=60)
    assert str(victim) in r.stdout and "have no states" in r.stdout
    store = Store(comp)
    h = heal(store)
    assert [q["path"] for q in h["done"]["quarantined"]] == [str(victim)]
    assert len(h["states_missing"]) == lost + n_victim and set(lost_keys) <= h["states_missing"]
    assert (comp / "quarantine" / victim.relative_to(comp)).exists() and not victim.exists()
    q = Store(comp).quarantined()
    assert q[0]["path"] == str(victim) and "redone" in q[0]["consequence"]
    # a trips file cut short: left out of the report, which names it; then set aside, its trips' states
    # become orphans and go (their captures are redone by the next ingest that has them)
    tf = FileSet(comp / "trips").compacted[0][0]
    tf_keys = pq.read_table(tf, columns=["key"]).column(0).to_pylist()
    tf.write_bytes(tf.read_bytes()[:-100])
    r = report(comp, tmp_path / "rep")
    assert [p["path"] for p in r["unreadable"]] == [str(tf)]
    assert sum(d["trips"] for d in r["districts"]) == 360 - len(tf_keys)
    before = set(Store(comp).states_index()["index"])
    store = Store(comp)
    h = heal(store)
    assert [q["path"] for q in h["done"]["quarantined"]] == [str(tf)]
    assert h["done"]["orphan_states"] == len(set(tf_keys) & before) > 0
    assert not set(tf_keys) & set(Store(comp).states_index()["index"])
    assert status(comp)["trips"] == 360 - len(tf_keys) and status(comp)["states_orphans"] == 0


def test_corrupt_fleet_json_is_one_line(tmp_path):
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "fleet.json").write_text('{"format": 2,')
    for cmd in (["fleet", "status", str(tmp_path / "s")], ["fleet", "report", str(tmp_path / "s"), "-o", str(tmp_path / "r")]):
        r = subprocess.run(TCDIAG + cmd, env=ENV, capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and "Traceback" not in r.stderr
        assert r.stderr.strip().count("\n") == 0 and str(tmp_path / "s" / "fleet.json") in r.stderr, r.stderr
    (tmp_path / "s" / "fleet.json").write_text('{"format": 7}')
    with pytest.raises(FleetError, match="store format 7"):
        Store(tmp_path / "s")


def test_manifest_dates_checked(tmp_path):
    m = tmp_path / "m.csv"
    for bad, why in (("2025-13-45", "a calendar day"), ("2025/10/06", "written YYYY-MM-DD"), ("06.10.2025", "written YYYY-MM-DD")):
        m.write_text(f"pattern,bus,district,date\n*/a/*,A,d,2025-10-06\n*/b/*,B,d,{bad}\n")
        with pytest.raises(FleetError, match=rf"m.csv:3: date .{re.escape(bad)}. is not {why}"):
            load_manifest(m)
    m.write_text("pattern,bus,district,date\n*/a/*,A,d,2024-02-29\n")
    assert load_manifest(m)[0].date == "2024-02-29"


def test_district_pages_never_collide(tmp_path):
    names = ["North District", "North-District", "Северный", "Южный", "district", "District", "index", "lincoln"]
    slugs = unique_slugs(names)
    assert len({s.casefold() for s in slugs.values()}) == len(names)
    assert slugs["lincoln"] == "lincoln" and slugs["District"] == "District"
    assert slugs["district"].startswith("district-")  # "District" took the name on a case-insensitive disk
    assert slugs["index"] != "index"  # the report's own page
    store = Store(tmp_path / "s", create=True)
    rng = np.random.default_rng(6)
    pairs = [(n, f"B{i}-{j}") for i, n in enumerate(names) for j in range(2)]
    store._write_rows(tmp_path / "s" / "trips", trips_table(pairs, ["2025-09-01", "2025-09-02"], rng, {p: 1.0 for p in pairs}), "trips")
    r = report(tmp_path / "s", tmp_path / "rep")
    pages = {d["district"]: d["file"] for d in r["districts"]}
    assert len(set(pages.values())) == len(names) == len(r["districts"])
    for n, f in pages.items():
        html = (tmp_path / "rep" / f).read_text(encoding="utf-8")
        import html as h

        assert f"<h1>District {h.escape(n)}</h1>" in html
        assert f"{len(r['districts'][0]['buses_table'])} buses, 4 trips" in html
    index = (tmp_path / "rep" / "index.html").read_text(encoding="utf-8")
    assert all(f"'{f}'" in index or f in index for f in pages.values())


def test_console_output_at_300_buses(tmp_path):
    store = Store(tmp_path / "s", create=True)
    rng = np.random.default_rng(7)
    pairs = [("lincoln", f"L-{i:03d}") for i in range(300)]
    mean = {p: 1.0 + (0.4 if i in (17, 150, 299) else 0.0) for i, p in enumerate(pairs)}
    t = trips_table(pairs, [f"2025-09-{d:02d}" for d in range(1, 11)], rng, mean)  # 10 trips a bus: medians within ~2 %
    store._write_rows(tmp_path / "s" / "trips", t, "trips")
    r = subprocess.run(TCDIAG + ["fleet", "report", str(tmp_path / "s"), "-o", str(tmp_path / "rep")], env=ENV,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 2
    named = set(lines[0].replace(",", " ").replace(":", " ").split()) & {b for _, b in pairs}
    assert {"L-017", "L-150", "L-299"} <= named and len(named) <= 5 + 3
    assert "stand out (3)" in lines[0]
    html = (tmp_path / "rep" / "lincoln.html").read_text()
    assert html.count("<tr") == 301  # every bus in the page's table
    buses = (tmp_path / "rep" / "lincoln_buses.csv").read_text().splitlines()
    assert len(buses) == 301


def test_format1_store_migrated(stores, tmp_path):
    """A store written before this layout (states under district/bus/date, no bus or date column)."""
    parts = stores[1]
    old = tmp_path / "old"
    (old / "trips").mkdir(parents=True)
    (old / "fleet.json").write_text(json.dumps({"format": 1, "kind": "tcdiag-fleet-store"}))
    import shutil
    from urllib.parse import quote

    for f in (parts / "trips").glob("*.parquet"):
        shutil.copy(f, old / "trips" / f.name)
    ref = ds.dataset(parts / "states", partitioning="hive").to_table(columns=["trip", "bus", "date", "converter_loss_w"])
    for f in (parts / "states").rglob("part-*.parquet"):
        t = pq.read_table(f)
        bus, date = t.column("bus")[0].as_py(), t.column("date")[0].as_py()
        district = f.parent.parent.name.split("=")[1]
        d = old / "states" / f"district={district}" / f"bus={quote(bus, safe='')}" / f"date={date}"
        d.mkdir(parents=True, exist_ok=True)
        pq.write_table(t.drop_columns(["bus", "date"]), d / f.name)
    store = Store(old)
    assert store.format == 1 and status(old)["trips"] == 360
    n = migrate(store)
    assert n == 360 and json.loads((old / "fleet.json").read_text())["format"] == 2
    assert not list((old / "states").glob("district=*/bus=*"))
    got = ds.dataset(old / "states", partitioning="hive").to_table(columns=["trip", "bus", "date", "converter_loss_w"])
    a = per_trip(got, ["trip", "bus", "date"])
    b = per_trip(ref, ["trip", "bus", "date"])
    assert a.column("bus").to_pylist() == [str(x) for x in b.column("bus").to_pylist()]
    assert a.column(3).to_pylist() == pytest.approx(b.column(3).to_pylist(), rel=1e-12)


def test_status_reads_few_columns_and_counts(stores):
    comp, parts, info, _ = stores
    st = status(comp)
    ref = file_by_file(parts)
    assert st["trips"] == 360 and st["buses"] == 12 and st["states_missing"] == 0 and st["states_orphans"] == 0
    for d, v in st["districts"].items():
        sub = ref.filter(pc.equal(ref.column("district"), d))
        assert v["trips"] == sub.num_rows and v["miles"] == pytest.approx(pc.sum(sub.column("distance_mi")).as_py(), rel=1e-12)
        assert v["buses"] == len(set(sub.column("bus").to_pylist()))
