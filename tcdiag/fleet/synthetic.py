"""A synthetic fleet store at a district's scale, generated directly (no capture analyzed), for the
scale benchmark (``benchmarks/fleet_scale.py``) and the store's tests.

Every bus runs one trip a school day (Monday to Friday); each trip is a trips row (TRIP_SCHEMA, values
drawn around the bus's own consumption; a few buses draw 25 % more) and a small states part of
``samples`` rows with the columns `analyze` writes. The store is written as a run of daily ingests
leaves it: each week's trips and states compacted, then the trips' size classes merged
(:meth:`tcdiag.fleet.store.Store.compact`), or (``layout="parts"``) as one file per capture, the
layout before compaction.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
from pathlib import Path

import numpy as np
import pyarrow as pa

from ..converter.states import STATE_NAMES
from ..units import S_PER_H, WH_PER_KWH
from .store import STATE_KEYS, TRIP_SCHEMA, Store, atomic_write_table, iso_week

DISTRICTS = ("lincoln", "monroe", "adams", "jefferson", "madison", "jackson", "polk", "taylor")
FLOAT_STATES = ("speed_ratio", "engine_speed_rpm", "turbine_speed_rpm", "gear", "vehicle_speed_kph", "q_m3_s",
                "impeller_torque_nm", "turbine_torque_nm", "converter_loss_w", "engine_torque_nm", "engine_braking_w",
                "turbine_speed_from_engine_torque_rpm", "motor_torque_nm", "motor_speed_rpm", "motor_power_w", "battery_terminal_power_w")
SETTINGS = json.dumps({"synthetic": True})


def school_days(start: str, n: int) -> list[str]:
    """``n`` weekdays from ``start`` on (YYYY-MM-DD)."""
    d = _dt.date.fromisoformat(start)
    out = []
    while len(out) < n:
        if d.weekday() < 5:
            out.append(d.isoformat())
        d += _dt.timedelta(days=1)
    return out


def fleet_buses(buses: int, districts: int) -> list[tuple[str, str]]:
    """(district, bus) of a fleet of ``buses`` spread over ``districts`` districts."""
    names = [DISTRICTS[i] if i < len(DISTRICTS) else f"district-{i + 1:02d}" for i in range(districts)]
    return [(names[i % districts], f"{names[i % districts][:3].upper()}-{i // districts + 1:04d}") for i in range(buses)]


def _key(district, bus, date) -> str:
    return hashlib.blake2b(f"synthetic|{district}|{bus}|{date}".encode(), digest_size=16).hexdigest()


def trips_table(pairs, dates, rng, bus_mean) -> pa.Table:
    """The trips rows of ``pairs`` (district, bus) on each of ``dates``."""
    rows = [(d, b, day) for day in dates for (d, b) in pairs]
    n = len(rows)
    district = [r[0] for r in rows]
    bus = [r[1] for r in rows]
    date = [r[2] for r in rows]
    keys = [_key(*r) for r in rows]
    mean = np.array([bus_mean[(r[0], r[1])] for r in rows])
    dist = rng.uniform(8.0, 30.0, n)
    dur = dist / rng.uniform(12.0, 20.0, n) * S_PER_H  # mi / mph
    pack = mean * rng.normal(1.0, 0.05, n)
    term = pack * rng.uniform(0.92, 0.97, n)
    batt = term * dist * WH_PER_KWH
    conv = batt * rng.uniform(0.05, 0.15, n)
    eb = batt * rng.uniform(0.02, 0.08, n)
    cols = {
        "key": keys, "source": [f"/data/loggers/{d}/{b}/{day}.log.gz" for d, b, day in rows],
        "source_rel": [f"{d}/{b}/{day}.log.gz" for d, b, day in rows], "source_bytes": rng.integers(2_000_000, 9_000_000, n),
        "content_hash": [hashlib.blake2b(k.encode(), digest_size=16).hexdigest() for k in keys], "bus": bus,
        "district": district, "date": date, "week": [iso_week(x) for x in date],
        "start_utc": [f"{x}T07:{i % 60:02d}:00+00:00" for i, x in enumerate(date)], "assigned_by": ["layout"] * n,
        "frames": rng.integers(200_000, 900_000, n), "samples": np.full(n, 0), "skipped_lines": np.zeros(n, np.int64),
        "unknown_frames": np.zeros(n, np.int64), "duration_s": dur, "moving_s": dur * 0.7, "distance_mi": dist,
        "battery_energy_wh": batt, "kwh_per_mile": term, "pack_energy_wh": pack * dist * WH_PER_KWH, "pack_kwh_per_mile": pack,
        "pack_energy_method": ["rest voltage"] * n, "motor_traction_wh": batt * 1.1, "motor_regen_wh": batt * 0.2,
        "converter_loss_wh": conv, "engine_braking_wh": eb, "engine_braking_locked_wh": eb * 0.3,
        "overrun_time_share": rng.uniform(0.05, 0.3, n), "converter_loss_share_pct": 100 * conv / batt,
        "engine_braking_share_pct": 100 * eb / batt,
        "converter_loss_while_motor_drives_wh": 0.6 * conv, "engine_braking_while_motor_drives_wh": 0.8 * eb, "fuel_l": np.full(n, np.nan), "missing_signals": [""] * n,
        "notes": [""] * n, "settings": [SETTINGS] * n, "tcdiag_version": ["synthetic"] * n,
    }
    share = rng.dirichlet(np.ones(len(STATE_KEYS)), n)
    for j, k in enumerate(STATE_KEYS):
        cols[f"converter_loss_{k}_wh"] = conv * share[:, j]
        cols[f"time_{k}_s"] = dur * share[:, j]
    arrays = [pa.array(cols[f.name], f.type) if f.name != "fuel_l" else pa.nulls(n, pa.float64()) for f in TRIP_SCHEMA]
    return pa.Table.from_arrays(arrays, schema=TRIP_SCHEMA)


def states_table(trips: pa.Table, samples: int, rng) -> pa.Table:
    """``samples`` states rows per trip of ``trips`` (whole trips one after the other)."""
    n = trips.num_rows * samples
    idx = np.repeat(np.arange(trips.num_rows, dtype=np.int32), samples)
    # each trip's values are a function of its key and the sample (the same in either layout)
    base = np.array([int(k[:8], 16) % 100003 for k in trips.column("key").to_pylist()], float)[idx]
    j = np.tile(np.arange(samples, dtype=float), trips.num_rows)
    code = ((base + j) % len(STATE_NAMES)).astype(np.int8)
    cols = {"timestamp_s": j * 0.05,
            "state": pa.array(np.array(STATE_NAMES, dtype=object)[code], pa.large_string()), "state_code": code}
    for m, c in enumerate(FLOAT_STATES):
        cols[c] = 1000 * np.sin(base * 1e-3 + j * 0.37 + m)
    cols["shifting"] = np.zeros(n, bool)
    cols["locked"] = code == 4
    t = pa.table(cols)
    for name in ("bus", "date", "key"):
        t = t.append_column("trip" if name == "key" else name,
                            pa.DictionaryArray.from_arrays(pa.array(idx), trips.column(name).combine_chunks()))
    return t


def synthetic_store(root, buses: int = 1000, days: int = 250, districts: int = 5, samples: int = 40, seed: int = 0,
                    start: str = "2025-08-18", layout: str = "compacted", progress=None) -> dict:
    """Write a synthetic store of ``buses`` × ``days`` trips into a new folder ``root``; returns what
    it holds (trips, the districts, the outlier buses)."""
    rng = np.random.default_rng(seed)
    srng = np.random.default_rng(seed + 1)  # the states' own draws: the trips are the same in either layout
    store = Store(root, create=True)
    pairs = fleet_buses(buses, districts)
    bus_mean = {p: float(rng.normal(1.1, 0.04)) for p in pairs}
    outliers = [p for i, p in enumerate(pairs) if i % 97 == 13]
    for p in outliers:
        bus_mean[p] *= 1.25
    dates = school_days(start, days)
    weeks: dict[str, list] = {}
    for d in dates:
        weeks.setdefault(iso_week(d), []).append(d)
    if progress:
        progress.start("synthesizing", len(weeks))
    n = 0
    for w, wd in weeks.items():
        t = trips_table(pairs, wd, rng, bus_mean)
        n += t.num_rows
        if layout == "parts":
            for i in range(t.num_rows):
                r = t.slice(i, 1)
                k = r.column("key")[0].as_py()
                atomic_write_table(r, store.trip_path(k))
                st = states_table(r, samples, srng)
                atomic_write_table(st, store.states_path(r.column("district")[0].as_py(), r.column("date")[0].as_py(), k))
        else:
            store._write_rows(store.root / "trips", t, "trips")
            import pyarrow.compute as pc

            for dname in sorted(set(t.column("district").to_pylist())):
                sub = t.filter(pc.equal(t.column("district"), dname))
                sub = sub.sort_by([("bus", "ascending"), ("date", "ascending")])
                st = states_table(sub, samples, srng)
                store._write_states(store.states_dir(dname, wd[0]), [st], sub.column("key").to_pylist(), {})
        if progress:
            progress.advance()
    if layout != "parts":
        store.compact(tables=("trips",))
    return {"trips": n, "districts": sorted({d for d, _ in pairs}), "buses": len(pairs), "outliers": outliers,
            "dates": (dates[0], dates[-1]), "root": str(Path(root))}
