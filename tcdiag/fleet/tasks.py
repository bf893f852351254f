"""The units of fleet work, run in a pool process or on a Dask worker.

Each task takes plain data (picklable, small), reads its own capture(s), writes its parts straight
into the store and returns only a summary: the client never holds a capture's tables.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import time
import traceback
from pathlib import Path

import numpy as np
import pyarrow as pa

from .. import __version__
from ..units import J_PER_WH, S_PER_H, WH_PER_KWH
from .store import ERROR_SCHEMA, GAP_SCHEMA, STATE_KEYS, STATES_ROW_GROUP, TRIP_SCHEMA, Store, atomic_write_table

MOVING_KPH = 1.0


def error_id(source: str) -> str:
    """The error-table id of a source path."""
    return hashlib.blake2b(source.encode(), digest_size=8).hexdigest()


def write_error(store: Store, source: str, digest, stage: str, message: str, bus=None, district=None) -> None:
    """Record a capture's failure (file, content hash, stage, one-line message) in the store's error
    table."""
    row = {"id": error_id(source), "source": source, "content_hash": digest, "stage": stage,
           "message": message.strip().splitlines()[0][:500] if message.strip() else stage, "bus": bus, "district": district}
    atomic_write_table(pa.Table.from_pylist([row], schema=ERROR_SCHEMA), store.error_path(row["id"]))


def _date_of(t0: float | None, override: str | None) -> tuple[str, str | None]:
    """The trip's date (the manifest's when it says, else the clock's UTC date) and its start (UTC, from
    the clock whenever the clock is absolute, whatever the date's source)."""
    start = None
    if t0 is not None and np.isfinite(t0) and t0 > 1e9:  # an absolute clock (after 2001-09-09)
        d = _dt.datetime.fromtimestamp(t0, tz=_dt.timezone.utc)
        start = d.isoformat(timespec="seconds")
        if not override:
            return d.date().isoformat(), start
    return (override or "unknown"), start


def _week(date: str) -> str | None:
    try:
        y, w, _ = _dt.date.fromisoformat(date).isocalendar()
    except ValueError:
        return None
    return f"{y}-W{w:02d}"


def pack_energy_wh(decoded) -> tuple[float | None, str]:
    """Energy drawn from the cells (Wh): the integral of open-circuit voltage × current.

    The terminal energy (V·I) leaves out the pack's own I²R loss, so an aged pack (higher resistance)
    does not show in it; the charge it delivers does. Taken at the current's own samples (voltage
    interpolated onto them); the open-circuit voltage is the terminal voltage at rest (|I| < 3 A),
    interpolated in time between rests (it falls with SOC); with fewer than 20 rest samples the median
    terminal voltage stands in (said in the method)."""
    sig = decoded.signals
    if "battery_current_a" not in sig or "battery_voltage_v" not in sig:
        return None, "no battery current/voltage"
    ci, cv = sig["battery_current_a"], sig["battery_voltage_v"]
    okv = np.isfinite(cv.value)
    t, i = np.asarray(ci.timestamp_s, float), np.asarray(ci.value, float)
    if okv.sum() < 2 or np.isfinite(i).sum() < 2:
        return None, "no battery current/voltage"
    v = np.interp(t, cv.timestamp_s[okv], cv.value[okv])
    ok = np.isfinite(i)
    rest = ok & (np.abs(i) < 3.0)
    if rest.sum() >= 20:
        ocv = np.interp(t, t[rest], v[rest])
        how = "rest voltage"
    else:
        ocv = np.full(t.size, np.median(v[ok]))
        how = "median voltage (too few rests)"
    dt = np.diff(t, append=t[-1])
    return float(np.sum(np.where(ok, ocv * i * dt, 0.0)) / J_PER_WH), how


def trip_row(spec: dict, a, frames, decoded, date: str, start_utc, pack=(None, "")) -> dict:
    """The trips-table row of one analyzed capture (TRIP_SCHEMA; energies Wh, distance mi, shares %)."""
    L = a.ledger
    st = a.states
    by = L["by_state"]
    dt = np.diff(st.timestamp_s.to_numpy(), append=np.nan)
    dt = np.where(np.isfinite(dt), dt, np.nanmedian(dt) if dt.size > 1 else 0.0)
    v = st.vehicle_speed_kph.to_numpy()
    moving = float(np.sum(dt[np.nan_to_num(v) > MOVING_KPH])) if np.isfinite(v).any() else None
    batt = L.get("battery_energy_wh")
    row = {
        "key": spec["key"], "source": spec["path"], "source_rel": spec["rel"], "source_bytes": spec["size"],
        "content_hash": spec["digest"], "bus": spec["bus"], "district": spec["district"], "date": date,
        "week": _week(date), "start_utc": start_utc, "assigned_by": spec["how"],
        "frames": len(frames), "samples": len(st), "skipped_lines": int(frames.skipped.total),
        "unknown_frames": int(decoded.stats.get("unknown_frames", 0)),
        "duration_s": L["duration_s"], "moving_s": moving, "distance_mi": L.get("distance_mi"),
        "battery_energy_wh": batt, "kwh_per_mile": L.get("kwh_per_mile"),
        "pack_energy_wh": pack[0], "pack_kwh_per_mile": pack[0] / WH_PER_KWH / L["distance_mi"] if pack[0] is not None and L.get("distance_mi") else None,
        "pack_energy_method": pack[1],
        "motor_traction_wh": L.get("motor_traction_wh"), "motor_regen_wh": L.get("motor_regen_wh"),
        "converter_loss_wh": L["converter_loss_wh"],
        "engine_braking_wh": L["engine_braking_wh"], "engine_braking_locked_wh": by["locked"]["engine_braking_wh"],
        "converter_loss_while_motor_drives_wh": L.get("converter_loss_while_motor_drives_wh"),
        "engine_braking_while_motor_drives_wh": L.get("engine_braking_while_motor_drives_wh"),
        "overrun_time_share": by["regime-3"]["time_s"] / L["duration_s"] if L["duration_s"] else None,
        "converter_loss_share_pct": 100 * L["converter_loss_wh"] / batt if batt and L["converter_loss_wh"] is not None else None,
        "engine_braking_share_pct": 100 * L["engine_braking_wh"] / batt if batt and L["engine_braking_wh"] is not None else None,
        "fuel_l": None, "missing_signals": ",".join(L.get("missing_signals", [])), "notes": " | ".join(a.notes),
        "settings": spec["settings_json"], "tcdiag_version": __version__,
    }
    for k in STATE_KEYS:
        name = k.replace("_", "-")
        row[f"converter_loss_{k}_wh"] = by[name]["converter_loss_wh"]
        row[f"time_{k}_s"] = by[name]["time_s"]
    if "fuel_rate_lph" in decoded.signals:  # SPN 183, when the bus logs it
        s = decoded.signals["fuel_rate_lph"]
        t, x = np.asarray(s.timestamp_s, float), np.asarray(s.value, float)
        if t.size > 1:
            row["fuel_l"] = float(np.nansum(0.5 * (x[1:] + x[:-1]) * np.diff(t)) / S_PER_H)  # l/h over s
    return row


def _one_thread() -> None:
    """A fleet worker is one of one-per-core: Arrow's own thread pool would oversubscribe the cores."""
    if pa.cpu_count() != 1:
        pa.set_cpu_count(1)


def ingest_task(spec: dict) -> dict:
    """Decode and analyze one capture; write its states part, then its trips row. A summary back."""
    from .._tuning import tune_malloc
    from ..analysis.analyze import analyze_capture
    from ..jobs.analyze import states_table
    from ..errors import CaptureFormatError, DBCError

    tune_malloc()
    _one_thread()
    t_start = time.perf_counter()
    store = Store(spec["store"])
    s = spec["settings"]
    stage = "analyze"
    try:
        # the same call as `tcdiag analyze` (notes on the clock, DBC warnings, missing signals included)
        try:
            a, frames, decoded = analyze_capture(spec["path"], s.get("dbc") or None, vehicle=s.get("vehicle"), rate_hz=s["rate_hz"],
                                                 drive_model=s["drive_model"], overrun_model=s["overrun_model"],
                                                 geometry=s["geometry"], signal_map=s.get("signal_map"))
        except CaptureFormatError:
            stage = "read"
            raise
        except DBCError:
            stage = "decode"
            raise
        if len(frames) == 0:
            stage = "read"
            raise ValueError(f"no CAN frames in the file ({frames.skipped.as_dict()})")
        if not decoded.signals:
            stage = "decode"
            raise ValueError("no frame decodes with the DBCs (wrong DBC, or not a J1939 / hybrid bus capture)")
        stage = "write"
        t = a.states.timestamp_s.to_numpy()
        t0 = float(t[0]) if t.size else None
        if t0 is not None and t0 < 1e9:  # times from the file's start (an ASC): its header dates it
            from .sources import capture_start_s

            hs = capture_start_s(spec["path"])
            t0 = t0 + hs if hs else t0
        date, start = _date_of(t0, spec.get("date"))
        row = trip_row(spec, a, frames, decoded, date, start, pack_energy_wh(decoded))
        tab = states_table(a, spec["path"])
        n = len(a.states)
        for name, value in (("bus", spec["bus"]), ("date", date), ("trip", spec["key"])):
            tab = tab.append_column(name, pa.DictionaryArray.from_arrays(pa.array(np.zeros(n, np.int32)), pa.array([value])))
        atomic_write_table(tab, store.states_path(spec["district"], date, spec["key"]), row_group_size=STATES_ROW_GROUP)
        atomic_write_table(pa.Table.from_pylist([row], schema=TRIP_SCHEMA), store.trip_path(spec["key"]))
    except Exception as e:  # recorded, the batch goes on
        msg = f"{type(e).__name__}: {e}"
        write_error(store, spec["path"], spec["digest"], stage, msg, spec["bus"], spec["district"])
        return {"status": "failed", "key": spec["key"], "source": spec["path"], "stage": stage, "message": msg,
                "trace": traceback.format_exc(limit=3)}
    store.error_path(error_id(spec["path"])).unlink(missing_ok=True)
    return {"status": "done", "key": spec["key"], "source": spec["path"], "bus": spec["bus"], "district": spec["district"],
            "date": date, "kwh_per_mile": row["kwh_per_mile"], "pack_kwh_per_mile": row["pack_kwh_per_mile"],
            "seconds": time.perf_counter() - t_start, "bytes": spec["size"]}


def gap_task(spec: dict) -> dict:
    """The gap diagnosis of one bus over its trips (in this process: the fleet parallelizes buses)."""
    from ..gap.diagnose import diagnose

    store = Store(spec["store"])
    s = spec["settings"]
    row = {"key": spec["key"], "bus": spec["bus"], "district": spec["district"], "trips": len(spec["paths"]),
           "trip_keys": ",".join(spec["trip_keys"])}
    try:
        g = diagnose(spec["paths"], vehicle=s.get("vehicle"), dbc_paths=s.get("dbc") or None, workers=1)
        S = g.summary
        gp = S["gap"]
        row.update(effects="+".join(S["effects"]), answer=S["answer"], fitted=json.dumps(S["fitted"], default=float),
                   gap_before_pct=gp.get("before_pct"), gap_after_pct=gp.get("after_pct"), shrink=gp.get("shrink"),
                   objective_shrink_heldout=gp.get("objective_shrink_heldout"),
                   objective_floor_heldout=gp.get("objective_floor_heldout"),
                   objective_shrink_heldout_above_floor=gp.get("objective_shrink_heldout_above_floor"),
                   kwh_per_mile_logged=gp.get("kwh_per_mile_logged"), kwh_per_mile_sim_before=gp.get("kwh_per_mile_sim_before"),
                   kwh_per_mile_sim_after=gp.get("kwh_per_mile_sim_after"), holdout=S.get("holdout"))
        status = "done"
    except Exception as e:
        row["error"] = f"{type(e).__name__}: {e}".splitlines()[0]
        status = "failed"
    atomic_write_table(pa.Table.from_pylist([row], schema=GAP_SCHEMA), store.gap_path(spec["key"]))
    return {"status": status, "key": spec["key"], "bus": spec["bus"], "district": spec["district"],
            "effects": row.get("effects"), "error": row.get("error")}


def settings_key(settings: dict) -> str:
    """The analysis settings as canonical JSON, DBC files by their content."""
    from .sources import file_digest

    s = dict(settings)
    if s.get("dbc"):
        s["dbc"] = [file_digest(Path(p)) for p in s["dbc"]]
    if s.get("signal_map"):
        s["signal_map"] = file_digest(Path(s["signal_map"]))
    return json.dumps(s, sort_keys=True)
