"""`tcdiag fleet ingest`: every capture analyzed once into the store, resumable, failures recorded.

One ingest at a time holds the store's lock (:class:`tcdiag.fleet.store.StoreLock`); under it a run
heals the store (temporaries and interrupted compactions finished, unreadable files set aside,
states without a trip removed, trips without states redone), analyzes what is new, and compacts.
Readers (`fleet report`, `fleet status`, pyarrow, DuckDB) never take the lock.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import time
from collections import Counter
from pathlib import Path
from urllib.parse import unquote

from .. import __version__
from ..defaults import DEFAULT_GEOMETRY
from ..units import S_PER_H
from . import executor
from .sources import FleetError, assign, discover, file_digest, load_manifest
from .store import Store, StoreLock, atomic_write_text, iso_week
from .tasks import error_id, gap_task, ingest_task, settings_key, write_error

TRIP_INDEX_COLS = ["source", "content_hash", "bus", "district", "date"]


def default_settings(vehicle=None, dbc=None, rate_hz: float = 20.0, drive_model="physics", overrun_model="physics",
                     geometry=DEFAULT_GEOMETRY, signal_map=None) -> dict:
    """The analysis settings a store is built with (vehicle, DBCs, signal map, rate Hz, converter
    models, geometry)."""
    return {"vehicle": str(vehicle) if vehicle else None, "dbc": [str(Path(p).resolve()) for p in (dbc or [])],
            "signal_map": str(Path(signal_map).resolve()) if signal_map else None,
            "rate_hz": float(rate_hz), "drive_model": drive_model, "overrun_model": overrun_model, "geometry": geometry}


class _NoProgress:
    def start(self, label, total):
        pass

    def advance(self, r=None):
        pass


def _key(*parts) -> str:
    return hashlib.blake2b("|".join(str(p) for p in parts).encode(), digest_size=16).hexdigest()


CONSEQUENCE = {
    "trips": "the captures behind it are redone by this ingest when among its sources",
    "states": "the captures behind it are redone by this ingest when among its sources",
    "gap": "the bus is diagnosed again by the next ingest with --gap",
    "errors": "the failures it recorded are found again when those captures are ingested",
}


def heal(store: Store, progress=None) -> dict:
    """Bring a store back to a whole state (under the lock): temporaries removed, interrupted
    compactions finished, unreadable files set aside (``quarantine/``), states without a trip
    removed. Returns the trips index (TRIP_INDEX_COLS + key, _file), the states index, the trips
    whose states are missing, and what was done."""
    done = {"temporaries": store.sweep_temporaries(), "superseded": 0, "quarantined": [], "orphan_states": 0}
    stats: dict = {}
    trips = store.read_rows("trips", TRIP_INDEX_COLS, with_file=True, stats=stats)
    for t in ("errors", "gap"):
        st: dict = {}
        store.read_rows(t, ["source"] if t == "errors" else ["bus"], stats=st)
        stats.setdefault("superseded", []).extend(st.get("superseded", []))
    sidx = store.states_index()
    for p in list(stats.get("superseded", [])) + list(sidx["superseded"]):
        p.unlink(missing_ok=True)
        done["superseded"] += 1
    for prob in store.problems:
        dst = store.quarantine(prob, CONSEQUENCE[prob["table"]])
        if dst:
            done["quarantined"].append({**prob, "moved_to": dst})
    store.problems = []
    index = sidx["index"]
    import pyarrow as pa
    import pyarrow.compute as pc

    have = pa.array(list(index), pa.string())
    tk = trips.column("key")
    orphans = set(have.filter(pc.invert(pc.is_in(have, value_set=tk))).to_pylist()) if len(have) else set()
    if orphans:  # a crash between a trip's two writes, or the trip row set aside above
        done["orphan_states"] = store.remove_states(orphans, index)
        for k in orphans:
            index.pop(k, None)
        have = pa.array(list(index), pa.string())
    missing = set(tk.filter(pc.invert(pc.is_in(tk, value_set=have))).to_pylist()) if len(tk) else set()
    return {"trips": trips, "states": index, "states_missing": missing, "done": done}


def ingest(srcs, store_path, manifest=None, workers: int | None = None, scheduler: str | None = None, gap=False,
           settings: dict | None = None, progress=None, wait: bool = False, on_wait=None) -> dict:
    """Ingest captures into a store (one run at a time: a second raises :class:`FleetError` naming the
    running one, or waits with ``wait``); returns what was done, skipped, failed, left unassigned and
    healed. ``gap``: False, True (each bus diagnosed against the settings' vehicle) or "district"
    (each district of at least three buses calibrated on its own buses first, its buses diagnosed
    against that: docs/gap.md, step 10)."""
    if gap not in (False, True, *GAP_BASELINES):
        raise FleetError(f"gap baseline {gap!r}: choose {' or '.join(GAP_BASELINES)}")
    if gap == "preset":
        gap = True
    progress = progress or _NoProgress()
    t_start = time.time()
    settings = settings or default_settings()
    rows = load_manifest(manifest) if manifest else None
    sources, ignored, dangling = discover(srcs, exclude=[manifest], skip_dirs=[store_path])
    if not sources:
        from ..capture.formats import capture_names_text

        raise FleetError("no captures found in " + ", ".join(map(str, srcs)) +
                         (f" ({len(ignored)} files ignored by name: captures end in {capture_names_text()})" if ignored else ""))
    store = Store(store_path, create=True)
    lock = StoreLock(store)
    t_wait = time.time()
    lock.acquire(wait=wait, on_wait=on_wait)
    waited = time.time() - t_wait
    try:
        return _ingest_locked(store, lock, waited, sources, ignored, dangling, rows, workers, scheduler, gap, settings,
                              progress, t_start)
    finally:
        lock.release()


def _ingest_locked(store, lock, waited, sources, ignored, dangling, rows, workers, scheduler, gap, settings, progress, t_start):
    migrated = migrate(store, progress) if store.format == 1 else 0
    h = heal(store, progress)
    trips, sindex, missing = h["trips"], h["states"], h["states_missing"]
    assign(sources, rows)
    sjson = settings_key(settings)
    unassigned = []
    progress.start("hashing", len(sources))
    digests: dict[str, str] = {}
    for s in sources:
        real = os.path.realpath(s.path)
        s.digest = digests.get(real) or file_digest(s.path)
        digests[real] = s.digest
        progress.advance()
        if not s.bus:
            why = ("not in the manifest" if rows else "not under DISTRICT/BUS/ in its source folder") + \
                  " (pass --manifest with a pattern or serial for it)"
            unassigned.append({"source": str(s.path), "why": why})
            write_error(store, str(s.path), s.digest, "assign", f"bus and district unknown: {why}")

    # only the rows that concern this run's captures (same path, same content, or states missing) go
    # to Python: a store of 250,000 trips is never walked row by row
    import pyarrow as pa
    import pyarrow.compute as pc

    if trips.num_rows:
        mask = pc.or_(pc.is_in(trips.column("source"), value_set=pa.array(sorted({str(s.path) for s in sources}), pa.string())),
                      pc.is_in(trips.column("content_hash"), value_set=pa.array(sorted({s.digest for s in sources}), pa.string())))
        if missing:
            mask = pc.or_(mask, pc.is_in(trips.column("key"), value_set=pa.array(sorted(missing), pa.string())))
        trips = trips.filter(mask)
    col = {c: trips.column(c).to_pylist() for c in ["key", "source", "content_hash", "bus", "district", "_file"]}
    row_of = {k: i for i, k in enumerate(col["key"])}
    by_source: dict[str, list] = {}
    by_hash: dict[str, list] = {}
    for i, (src, h_) in enumerate(zip(col["source"], col["content_hash"])):
        by_source.setdefault(src, []).append(i)
        by_hash.setdefault(h_, []).append(i)
    run_paths = {str(s.path) for s in sources}
    todo, skipped, duplicates, replaced, redone = [], [], [], [], []
    remove: set = set()
    seen: dict[str, tuple] = {}  # content -> (path, bus, district) of its first capture in this run
    for s in sources:
        if not s.bus:
            continue
        path = str(s.path)
        key = _key(s.digest, s.bus, s.district, s.date or "", sjson, "analysis", ANALYSIS_METHOD)
        for i in by_source.get(path, []):  # the file changed, was reassigned or the settings did: its earlier rows go
            if col["key"][i] != key and col["key"][i] not in remove:
                remove.add(col["key"][i])
                replaced.append(path)
        if s.digest in seen:  # the same content twice in this run (a copy, a link): analyzed once
            p0, b0, d0 = seen[s.digest]
            duplicates.append({"source": path, "same_as": p0, "bus": s.bus, "district": s.district,
                               "same_as_bus": b0, "same_as_district": d0, "stored": False})
            continue
        if key in row_of and key not in missing and key not in remove:
            i = row_of[key]
            stored = col["source"][i]
            if stored != path and os.path.exists(stored):
                duplicates.append({"source": path, "same_as": stored, "bus": s.bus, "district": s.district,
                                   "same_as_bus": col["bus"][i], "same_as_district": col["district"][i], "stored": True})
            else:
                skipped.append(path)
            seen[s.digest] = (stored, col["bus"][i], col["district"][i])
            continue
        other = [i for i in by_hash.get(s.digest, []) if col["source"][i] != path and col["source"][i] not in run_paths
                 and col["key"][i] not in remove]
        live = [i for i in other if os.path.exists(col["source"][i])]
        if live:  # the same content is in the store from a capture that still exists elsewhere
            i = live[0]
            duplicates.append({"source": path, "same_as": col["source"][i], "bus": s.bus, "district": s.district,
                               "same_as_bus": col["bus"][i], "same_as_district": col["district"][i], "stored": True})
            seen[s.digest] = (col["source"][i], col["bus"][i], col["district"][i])
            continue
        for i in other:  # its earlier path is gone: the capture moved; its row follows it
            remove.add(col["key"][i])
            replaced.append(col["source"][i])
        if key in row_of and key in missing:
            remove.add(key)
            redone.append(path)
        seen[s.digest] = (path, s.bus, s.district)
        todo.append({"path": path, "rel": s.rel, "size": s.size, "digest": s.digest, "key": key, "bus": s.bus,
                     "district": s.district, "date": s.date, "how": s.how, "store": str(store.root),
                     "settings": settings, "settings_json": sjson})
    if remove:
        files = {k: col["_file"][row_of[k]] for k in remove if k in row_of}
        store.remove_rows("trips", remove, files=files)
        store.remove_states(remove, sindex)
    missing_left = sorted(col["source"][row_of[k]] for k in missing - remove)

    todo.sort(key=lambda t: -t["size"])  # largest first: the last task to finish is a short one
    progress.start("analyzing", len(todo))
    t0 = time.time()
    results = executor.run(ingest_task, todo, workers=workers, scheduler=scheduler, on_result=progress.advance)
    t_ingest = time.time() - t0
    done = [r for r in results if r["status"] == "done"]
    failed = [r for r in results if r["status"] != "done"]
    store.remove_rows("errors", {error_id(r["source"]) for r in done})  # an earlier failure of a capture now done

    gap_results, gap_skipped, gap_cal, gap_cal_failed = [], 0, {}, {}
    gap_baseline = "district" if gap == "district" else "preset"
    if gap:
        gap_results, gap_skipped, gap_cal, gap_cal_failed = _run_gap(store, settings, sjson, workers, scheduler, progress, baseline=gap_baseline)
    t1 = time.time()
    comp = store.compact(progress=progress)
    comp["seconds"] = time.time() - t1
    for prob in store.problems:  # found unreadable while compacting: set aside now
        dst = store.quarantine(prob, CONSEQUENCE[prob["table"]])
        if dst:
            h["done"]["quarantined"].append({**prob, "moved_to": dst})
    store.problems = []

    summary = {
        "started_utc": _dt.datetime.fromtimestamp(t_start, tz=_dt.timezone.utc).isoformat(timespec="seconds"),
        "seconds": time.time() - t_start, "ingest_seconds": t_ingest, "tcdiag_version": __version__,
        "executor": ("dask " + scheduler) if scheduler else f"pool ({workers or executor.default_workers()} workers)",
        "sources": len(sources), "ignored_files": len(ignored), "done": len(done), "skipped": len(skipped),
        "failed": len(failed), "unassigned": len(unassigned), "duplicates": duplicates, "replaced": sorted(set(replaced)),
        "bytes_ingested": int(sum(r.get("bytes", 0) for r in done)), "temporaries_swept": h["done"]["temporaries"],
        "dangling_links": [str(p) for p in dangling],
        "failures": [{k: r.get(k) for k in ("source", "stage", "message")} for r in failed],
        "unassigned_sources": unassigned,
        "healed": {"quarantined": h["done"]["quarantined"], "orphan_states_removed": h["done"]["orphan_states"],
                   "superseded_removed": h["done"]["superseded"], "states_redone": redone,
                   "states_missing": missing_left},
        "lock": {"waited_seconds": waited, "stale": lock.stale},
        "migrated_parts": migrated,
        "compaction": comp,
        "gap": {"done": sum(r["status"] == "done" for r in gap_results), "failed": sum(r["status"] != "done" for r in gap_results),
                "skipped": gap_skipped, "buses": [{k: r.get(k) for k in ("district", "bus", "effects", "error")} for r in gap_results],
                "baseline": gap_baseline, "calibrated": gap_cal, "calibration_failed": gap_cal_failed}
        if gap else None,
        "settings": settings,
    }
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S%fZ")
    atomic_write_text(json.dumps(summary, indent=2, default=float), store.root / "runs" / f"run-{stamp}.json")
    return summary


GAP_BASELINES = ("preset", "district")


def _run_gap(store: Store, settings: dict, sjson: str, workers, scheduler, progress, baseline: str = "preset"):
    trips = store.trips(["bus", "district", "date", "start_utc", "source"]).to_pylist()
    by_bus: dict[tuple, list] = {}
    for r in trips:
        by_bus.setdefault((r["district"], r["bus"]), []).append(r)
    have = {r["key"]: r for r in store.read_rows("gap", ["bus", "district"]).to_pylist()}
    runs = {}
    for (district, bus), rs in sorted(by_bus.items()):
        rs = [r for r in sorted(rs, key=lambda r: (r["date"], r["start_utc"] or "", r["key"])) if Path(r["source"]).exists()]
        if rs:
            runs[(district, bus)] = rs
    cal_runs = runs
    # each bus is diagnosed on its latest trips: a diagnosis costs ~30 simulations a trip, and a
    # school year of a bus's trips would take hours; its latest GAP_TRIPS_PER_BUS say how it is now
    runs = {k: rs[-GAP_TRIPS_PER_BUS:] for k, rs in runs.items()}
    cals, cal_failed = _district_calibrations(store, settings, sjson, cal_runs, workers, progress) if baseline == "district" else ({}, {})
    specs, skipped = [], 0
    for (district, bus), rs in runs.items():
        keys = [r["key"] for r in rs]
        cal = cals.get(district)
        key = _key("gap", GAP_METHOD, *keys, sjson) if cal is None else _key("gap", GAP_METHOD, *keys, sjson, "district", cal["key"])
        if key in have:
            skipped += 1
            continue
        s = settings if cal is None else {**settings, "vehicle": cal["vehicle"]}
        specs.append({"key": key, "bus": bus, "district": district, "trip_keys": keys, "paths": [r["source"] for r in rs],
                      "store": str(store.root), "settings": s})
    progress.start("gap diagnosis", len(specs))
    res = executor.run(gap_task, specs, workers=workers, scheduler=scheduler, on_result=progress.advance)
    new = {(s["district"], s["bus"]): s["key"] for s in specs}
    old = {k for k, r in have.items() if (r["district"], r["bus"]) in new and new[(r["district"], r["bus"])] != k}
    store.remove_rows("gap", old)  # a bus diagnosed again: its earlier diagnosis goes
    return res, skipped, {d: {k: v for k, v in c.items() if k != "key"} for d, c in cals.items()}, cal_failed


GAP_TRIPS_PER_BUS = 6   # a bus's gap diagnosis reads its latest trips, not all of a year
CAL_TRIPS_PER_BUS = 3   # a district's calibration reads each bus's latest trips, not all of a year
CAL_MAX_BUSES = 15      # and at most this many buses (the median over them is the type)
ANALYSIS_METHOD = "2"   # the analysis's method (2: the gear from ETC1's shaft speeds without ETC2, lockup inferred
#                         without ETC1's bit): in a trip's key, so a store's trips are analyzed again when it changes
GAP_METHOD = "18"       # the diagnosis's method (5: time folds, ranked with the bands' help; 6: 35 % without a floor;
#                         7: a second effect's 17.5 % without a floor, the engine followed without EEC3; 8: the
#                         gear and lockup the speeds give without ETC2 / ETC1's bit, a tie not named; 9: the
#                         logged engine not driven where it does not deliver; 10: the converter's drive out of
#                         the objective; 11: hvac_ambient where the ambient is logged;
#                         12: a rolling resistance must read as one at every speed; 13: against a
#                         preset, the accessories' band is a type's standby draw; 14: an accessory
#                         load must draw at a stop what it draws moving; 15: the pack's RC branch in
#                         the type's model form; 16: a tyre's ratio offset read against the gearing,
#                         the same for every simulation; a pair dissolved by step 18 leaves a
#                         single at its own fit; 17: the pack's lag beyond its resistance in the
#                         form on the bus, unless the pack is aged; 18: the overrun converter's
#                         scale): in a bus's
#                         gap key, so a store's buses are diagnosed again when the method changes
CAL_METHOD = "7"        # the calibration's method (2: + the type's floor, 3: + the model correction, 4: the logged
#                         engine not driven where it does not deliver; 5: the floor and correction on
#                         the objective without the converter's drive; 6: + the pack's RC branch,
#                         fitted with its resistance as a pair; 7: a tyre's ratio offset against
#                         the gearing): in its key,
#                         so a store's district is calibrated again when the method changes


def _district_calibrations(store: Store, settings: dict, sjson: str, runs: dict, workers, progress) -> dict:
    """Each district's type calibrated on its own buses (:mod:`tcdiag.gap.calibrate`: per-bus fits, the
    median over buses), kept in ``STORE/calibration/district=D/`` under a key of the district's trips
    and the settings (an unchanged district is not calibrated again). Each bus's latest
    :data:`CAL_TRIPS_PER_BUS` trips, of at most :data:`CAL_MAX_BUSES` buses: a calibration costs
    some 30 simulations a trip, and a district's year of trips would take days. A district with fewer buses
    than a calibration needs, or whose calibration fails, is diagnosed against the preset. Returns
    ({district: {key, vehicle, buses, values}} of the calibrated ones, {district: why} of the failed)."""
    from ..gap.calibrate import MIN_BUSES, calibrate, write_calibration
    from .store import seg

    by_district: dict = {}
    for (district, bus), rs in runs.items():
        by_district.setdefault(district, {})[bus] = rs[-CAL_TRIPS_PER_BUS:]  # its latest trips
    for district, buses in by_district.items():
        if len(buses) > CAL_MAX_BUSES:  # evenly over the buses by name: the median needs a sample, not all
            names = sorted(buses)
            pick = {names[round(i * (len(names) - 1) / (CAL_MAX_BUSES - 1))] for i in range(CAL_MAX_BUSES)}
            by_district[district] = {b: buses[b] for b in names if b in pick}
    out, failed = {}, {}
    todo = [(d, b) for d, b in sorted(by_district.items()) if len(b) >= MIN_BUSES]
    if todo:
        progress.start("district calibration", len(todo))
    for district, buses in todo:
        ckey = _key("calibration", CAL_METHOD, district, *sorted(r["key"] for rs in buses.values() for r in rs), sjson)
        cdir = store.root / "calibration" / f"district={seg(district)}"
        vpath = cdir / "vehicle.toml"
        done = cdir / "key"
        if not (done.exists() and done.read_text().strip() == ckey and vpath.exists()):
            try:
                veh, report = calibrate({b: [r["source"] for r in rs] for b, rs in buses.items()}, vehicle=settings.get("vehicle"),
                                        dbc_paths=settings.get("dbc") or None, workers=workers or None)
            except (ValueError, OSError) as e:  # CalibrationError, a trip that cannot be read or simulated
                failed[district] = f"{type(e).__name__}: {e}".splitlines()[0]
                progress.advance()
                continue  # its buses are diagnosed against the preset; the other districts go on
            write_calibration(veh, report, cdir)
            atomic_write_text(ckey, done)  # last: a calibration cut short is done again
        rep = json.loads((cdir / "calibration.json").read_text())
        out[district] = {"key": ckey, "vehicle": str(vpath), "buses": rep["buses"], "values": rep["values"]}
        progress.advance()
    return out, failed


def migrate(store: Store, progress=None) -> int:
    """Bring a format-1 store (states under ``district=D/bus=B/date=X/``) to format 2 (``district=D/
    week=W/``, bus and date as columns): part by part, each written whole before the old one goes, so
    an interrupted migration goes on at the next ingest. Returns the parts moved."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from .store import STATES_ROW_GROUP, atomic_write_table

    old = sorted((store.root / "states").glob("district=*/bus=*/date=*/part-*.parquet"))
    if progress:
        progress.start("migrating", len(old))
    n = 0
    for p in old:
        district, bus, date = (unquote(x.name.partition("=")[2]) for x in (p.parent.parent.parent, p.parent.parent, p.parent))
        key = p.name[5:-8]
        try:
            t = pq.read_table(p)
        except Exception as e:  # unreadable: the heal sets it aside below
            store.problems.append({"table": "states", "path": str(p), "error": f"{type(e).__name__}: {e}"[:300]})
            continue
        for name, value in (("bus", bus), ("date", date)):
            if name not in t.column_names:
                t = t.append_column(name, pa.DictionaryArray.from_arrays(pa.array([0] * t.num_rows, pa.int32()), pa.array([value])))
        atomic_write_table(t, store.states_path(district, date, key), row_group_size=STATES_ROW_GROUP)
        p.unlink()
        n += 1
        if progress:
            progress.advance()
    for prob in store.problems:
        store.quarantine(prob, CONSEQUENCE["states"])
    store.problems = []
    for d in sorted((store.root / "states").glob("district=*/bus=*/date=*"), reverse=True) + \
            sorted((store.root / "states").glob("district=*/bus=*"), reverse=True):
        try:
            d.rmdir()
        except OSError:
            pass
    m = json.loads((store.root / "fleet.json").read_text(encoding="utf-8"))
    m["format"] = 2
    atomic_write_text(json.dumps(m, indent=2), store.root / "fleet.json")
    store.format = 2
    return n


def _states_check(store: Store, trips, counts: dict, verify: bool) -> tuple[int, int]:
    """Trips without states and states without a trip: counted per partition from the file names;
    where a partition's counts differ (or with ``verify``), its files' keys are compared."""
    weeks = [w if w else "unknown" for w in trips.column("week").to_pylist()]
    dists = trips.column("district").to_pylist()
    have = Counter(zip(dists, weeks))
    missing = orphans = 0
    odd = [p for p in set(have) | set(counts) if verify or have.get(p, 0) != counts.get(p, (0, []))[0]]
    if not odd:
        return 0, 0
    keys = trips.column("key").to_pylist()
    by_part: dict = {}
    for k, d, w in zip(keys, dists, weeks):
        if (d, w) in odd:
            by_part.setdefault((d, w), set()).add(k)
    for p in odd:
        files = counts.get(p, (0, []))[1]
        got, replaced = {}, set()
        for f in files:
            if f.name.startswith("part-"):
                got[f.name[5:-8]] = f
                continue
            try:
                import pyarrow.parquet as pq

                kv = pq.read_metadata(f).metadata or {}
            except Exception as e:  # unreadable: reported, its trips count as missing
                store.problems.append({"table": "states", "path": str(f), "error": f"{type(e).__name__}: {e}"[:300]})
                continue
            replaced.update(json.loads(kv.get(b"tcdiag.replaces", b"[]")))
            for k in json.loads(kv.get(b"tcdiag.keys", b"[]")):
                got.setdefault(k, f)
        live = {k for k, f in got.items() if f.name not in replaced}
        want = by_part.get(p, set())
        missing += len(want - live)
        orphans += len(live - want)
    return missing, orphans


def status(store_path, verify: bool = False) -> dict:
    """What a store holds, read from the few columns it needs: trips, buses, miles and hours per
    district, failed captures, gap diagnoses, the last run's counts; whether an ingest is running;
    unreadable files met (and set aside by earlier ingests); trips whose states are missing."""
    import pyarrow.compute as pc

    store = Store(store_path)
    running = StoreLock(store).held_by_other()
    counts = store.states_counts()  # before the trips: a trip lands after its states
    trips = store.trips(["bus", "district", "week", "distance_mi", "duration_s"])
    by_district = {}
    buses = 0
    if trips.num_rows:
        import numpy as np

        # per-district counts and sums in whole columns (Arrow's group_by would import its query
        # engine, half a second of a status)
        def col(name, fill):  # as numpy without a copy (a conversion with nulls would import pandas)
            return pc.fill_null(trips.column(name).combine_chunks(), fill).to_numpy(zero_copy_only=True)

        d = pc.fill_null(trips.column("district").combine_chunks(), "").dictionary_encode()
        b = pc.fill_null(trips.column("bus").combine_chunks(), "").dictionary_encode()
        di, bi = d.indices.to_numpy(zero_copy_only=True), b.indices.to_numpy(zero_copy_only=True)
        nd = len(d.dictionary)
        miles = np.bincount(di, np.nan_to_num(col("distance_mi", 0.0)), nd)
        secs = np.bincount(di, np.nan_to_num(col("duration_s", 0.0)), nd)
        pairs = np.unique(di.astype(np.int64) * (len(b.dictionary) + 1) + bi)
        nbus = np.bincount(pairs // (len(b.dictionary) + 1), minlength=nd)
        n = np.bincount(di, minlength=nd)
        for j, name in enumerate(d.dictionary.to_pylist()):
            by_district[name] = {"buses": int(nbus[j]), "trips": int(n[j]), "miles": float(miles[j]), "hours": float(secs[j]) / S_PER_H}
        buses = int(len(pairs))
    errs = store.errors().to_pylist()
    gaps = store.read_rows("gap", ["error"])
    runs = store.runs(last=1)
    missing, orphans = _states_check(store, trips, counts, verify)
    last = runs[-1] if runs else None
    return {
        "store": str(store.root), "format": store.format, "trips": trips.num_rows, "buses": buses,
        "districts": dict(sorted(by_district.items())),
        "failed": len(errs), "errors": errs, "gap_diagnoses": gaps.num_rows,
        "gap_failed": int(gaps.num_rows - gaps.column("error").null_count) if gaps.num_rows else 0,
        "runs": store.run_count(),
        "ingest_running": running,
        "unreadable": store.problems,
        "quarantined": store.quarantined(),
        "states_missing": missing,
        "states_orphans": None if running else orphans,
        "last_run": {k: last.get(k) for k in ("started_utc", "done", "skipped", "failed", "unassigned", "executor", "seconds")}
        if last else None,
    }


__all__ = ["default_settings", "ingest", "status", "heal", "migrate", "iso_week"]
