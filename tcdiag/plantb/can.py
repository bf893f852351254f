"""CAN capture writer of plant B: DBC-packed frames, vectorized per message, with bus artefacts.

Every message of ``j1939_bus.dbc`` (channel can0) and ``enova_hybrid.dbc`` (can1) is sent at its
GenMsgCycleTime by its ECU, whose clock drifts (tens of ppm) with a random phase; each frame gets
send-time jitter (arbitration wait), a few are dropped, the engine and transmission controllers
send J1939 "not available" for their first ~1 s after power-up, sensors carry per-trip gain/offset
errors and noise (all scaled by ``sensor_noise``) and every value is quantized by its DBC scale.
EC1 (40 bytes) travels by the J1939 transport protocol, BAM (TP.CM + TP.DT), every 5 s. ERC1 is
optional (units without a retarder controller, ``Unit.has_erc1``); VDS and SSI only when the bus
has a GPS / an inclinometer (``grade_signals=True``).
"""

from __future__ import annotations

import json
import math
from datetime import datetime
from functools import lru_cache
from pathlib import Path

import cantools
import numpy as np

from tcdiag.capture.candump import write_candump_log
from tcdiag.capture.frames import build_frames

_DBC = Path(__file__).resolve().parent.parent / "data" / "dbc"
RPM = math.pi / 30.0


@lru_cache(maxsize=1)
def _dbs():
    return (cantools.database.load_file(str(_DBC / "j1939_bus.dbc")),
            cantools.database.load_file(str(_DBC / "enova_hybrid.dbc")))


def _bit_positions(sig) -> list[tuple[int, int]]:
    """(byte, bit) of each raw bit of ``sig``, least significant first (DBC bit numbering)."""
    if sig.byte_order == "little_endian":
        return [((sig.start + k) // 8, (sig.start + k) % 8) for k in range(sig.length)]
    seq = []
    p = sig.start
    for _ in range(sig.length):
        seq.append(p)
        p = p + 15 if p % 8 == 0 else p - 1
    return [(q // 8, q % 8) for q in reversed(seq)]


def _pack(msg, n: int, values: dict, j1939: bool, na_mask=None) -> np.ndarray:
    """(n, length) payloads of ``msg`` from physical ``values`` (arrays), quantized by each signal's
    scale, clipped to its range (J1939: to the valid range below the error/not-available codes).
    ``na_mask`` (bool, n) sets the listed signals to all ones (not available)."""
    data = np.full((n, msg.length), 0xFF if j1939 else 0x00, np.uint8)
    for sig in msg.signals:
        if sig.name not in values:
            continue
        val = np.broadcast_to(np.asarray(values[sig.name], float), (n,))
        raw = np.rint((val - sig.offset) / sig.scale)
        if sig.is_signed:
            lo, hi = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
        else:
            lo, hi = 0, (1 << sig.length) - 1
            if j1939 and sig.length == 8:
                hi = 0xFA
            elif j1939 and sig.length == 16:
                hi = 0xFAFF
        raw = np.clip(raw, lo, hi).astype(np.int64) & ((1 << sig.length) - 1)
        if na_mask is not None and sig.name in na_mask[1]:
            raw = np.where(na_mask[0], (1 << sig.length) - 1, raw)
        for k, (byte, bit) in enumerate(_bit_positions(sig)):
            b = ((raw >> k) & 1).astype(np.uint8) << bit
            data[:, byte] = (data[:, byte] & np.uint8(~(1 << bit) & 0xFF)) | b
    return data


def _schedule(rng, period_s: float, t_end: float, drift_ppm: float, start_s: float = 0.0):
    """Send times of a periodic message: ECU clock drift, random phase, jitter (arbitration wait)."""
    phase = rng.uniform(0.0, period_s) + start_s
    step = period_s * (1.0 + drift_ppm * 1e-6)
    k = np.arange(int(max(0.0, (t_end - phase)) / step) + 1)
    t = phase + k * step
    jit = np.abs(rng.normal(0.0, 0.00012, t.size)) + rng.exponential(0.00018, t.size)
    t = t + np.minimum(jit, 0.4 * period_s)
    return t[t <= t_end]


def _start_epoch(start_utc: str) -> float:
    s = start_utc.strip().replace("Z", "+00:00")
    return datetime.fromisoformat(s).timestamp()


def write_trip(result, path, seed: int = 0, start_utc: str = "2025-10-09T07:00:00Z", bus: str = "bus-1",
               district: str = "d1", grade_signals: bool = False, sensor_noise: float = 1.0) -> dict:
    """Write ``result`` (a TripResult) as a candump -l log at ``path`` (plain, .gz or .xz by suffix)
    and a sibling ``NAME.truth.json``; returns what was written."""
    j1939, enova = _dbs()
    tr = result.trace
    unit = result.unit
    rng = np.random.default_rng([int(seed), 0xCA4])
    sn = float(sensor_noise)
    t_tr = tr["time_s"].to_numpy()
    t_end = float(t_tr[-1])
    epoch = _start_epoch(start_utc)

    def col(name, ts):
        return np.interp(ts, t_tr, tr[name].to_numpy())

    def step(name, ts):
        i = np.clip(np.searchsorted(t_tr, ts, "right") - 1, 0, len(t_tr) - 1)
        return tr[name].to_numpy()[i]

    def noise(ts, sd):
        return rng.normal(0.0, sd * sn, ts.size) if sn > 0 else 0.0

    drift = {ecu: float(rng.normal(0.0, 35.0)) for ecu in ("eng", "tcu", "ret", "mcu", "bms", "nav", "inc")}
    pwr = {"eng": rng.uniform(0.6, 1.2), "tcu": rng.uniform(0.4, 1.0), "mcu": rng.uniform(0.05, 0.3),
           "bms": rng.uniform(0.05, 0.3), "ret": rng.uniform(0.5, 1.5), "nav": rng.uniform(1.0, 3.0),
           "inc": rng.uniform(0.5, 1.5)}
    err = {  # per-trip sensor errors (gain as a fraction, offsets in signal units)
        "speed_gain": (unit.speedo_radius_m / unit.wheel_radius_m - 1.0),
        "eng_tq_gain": float(rng.normal(0.0, 0.02)), "mot_tq_gain": float(rng.normal(0.0, 0.015)),
        "mot_tq_off": float(rng.normal(0.0, 2.0)), "mot_i_gain": float(rng.normal(0.0, 0.01)),
        "vbat_gain": float(rng.normal(0.0, 0.002)), "vdc_gain": float(rng.normal(0.0, 0.003)),
        "ibat_gain": unit.bms_current_gain - 1.0, "ibat_off": unit.bms_current_offset_a,
        "t_bat_off": float(rng.normal(0.0, 0.7)), "t_mot_off": float(rng.normal(0.0, 1.0)),
        "t_inv_off": float(rng.normal(0.0, 1.0)), "amb_off": float(rng.normal(0.0, 0.4)),
        "pitch_off": float(rng.normal(0.0, 0.15)),
    }
    parts = []  # (times, channel code, id, dlc, data)

    def emit(db, name, ecu, values_fn, chan, na=None):
        msg = db.get_message_by_name(name)
        ts = _schedule(rng, msg.cycle_time / 1000.0, t_end, drift[ecu], start_s=0.0)
        vals = values_fn(ts)
        na_mask = None
        if na:
            na_mask = (ts < pwr[ecu], na)
        data = _pack(msg, ts.size, vals, chan == 0, na_mask)
        keep = rng.uniform(size=ts.size) > 3e-4                 # dropped frames (bus errors)
        parts.append((ts[keep], chan, msg.frame_id, msg.length, data[keep]))

    ref = unit.ref_torque_nm
    # ---- J1939 (can0)
    emit(j1939, "EEC1", "eng", lambda ts: {
        "engine_demand_torque_pct": step("engine_demand_torque_nm", ts) / ref * 100.0,
        "engine_torque_pct": col("engine_indicated_torque_nm", ts) * (1 + sn * err["eng_tq_gain"]) / ref * 100.0 + noise(ts, 0.3),
        "engine_speed_rpm": col("engine_speed_rpm", ts) + noise(ts, 0.4)}, 0,
        na=("engine_demand_torque_pct", "engine_torque_pct", "engine_speed_rpm"))
    emit(j1939, "EEC2", "eng", lambda ts: {"accelerator_pedal_pct": np.clip(step("pedal", ts) * 100.0 + noise(ts, 0.2), 0, 100)}, 0,
         na=("accelerator_pedal_pct",))
    emit(j1939, "EEC3", "eng", lambda ts: {"engine_friction_torque_pct": step("engine_friction_torque_nm", ts) / ref * 100.0}, 0,
         na=("engine_friction_torque_pct",))

    def etc1(ts):
        out_rpm = col("output_speed_rpm", ts)
        return {"driveline_engaged": np.ones(ts.size), "tc_lockup_engaged": step("lockup", ts),
                "shift_in_process": step("shift_in_process", ts),
                "trans_output_speed_rpm": np.maximum(0, out_rpm + noise(ts, 0.3) * (out_rpm > 1)),
                "trans_input_speed_rpm": np.maximum(0, col("turbine_speed_rpm", ts) + noise(ts, 0.4) * (out_rpm > 1))}
    emit(j1939, "ETC1", "tcu", etc1, 0, na=("trans_output_speed_rpm", "trans_input_speed_rpm", "tc_lockup_engaged"))

    def etc2(ts):
        ratio = step("gear_ratio", ts)
        return {"gear_selected": step("gear_selected", ts), "gear_ratio_actual": ratio, "gear_current": step("gear", ts)}
    emit(j1939, "ETC2", "tcu", etc2, 0, na=("gear_selected", "gear_ratio_actual", "gear_current"))
    emit(j1939, "CCVS1", "eng", lambda ts: {
        "vehicle_speed_kph": np.maximum(0.0, col("speed", ts) * 3.6 * (1 + sn * err["speed_gain"]) + noise(ts, 0.02) * (col("speed", ts) > 0.05)),
        "brake_switch": step("brake_switch", ts)}, 0, na=("vehicle_speed_kph",))
    if unit.has_erc1:
        emit(j1939, "ERC1", "ret", lambda ts: {"retarder_torque_pct": np.zeros(ts.size)}, 0)
    emit(j1939, "AMB", "eng", lambda ts: {
        "barometric_pressure_kpa": np.full(ts.size, 101.0), "cab_interior_temp_c": step("cabin_temp_c", ts) + noise(ts, 0.1),
        "ambient_temp_c": step("ambient_c", ts) + sn * err["amb_off"] + noise(ts, 0.05)}, 0)
    if grade_signals:
        def vds(ts):
            dist = col("distance_m", ts)
            bearing = (90.0 + 140.0 * np.sin(dist / 2300.0) + 40.0 * np.sin(dist / 610.0)) % 360.0
            return {"compass_bearing_deg": bearing,
                    "nav_speed_kph": np.maximum(0.0, col("speed", np.maximum(ts - 0.8, 0)) * 3.6 + noise(ts, 0.15)),
                    "vehicle_pitch_deg": np.degrees(np.arctan(col("grade", ts))) + noise(ts, 0.1),
                    "altitude_m": 310.0 + col("altitude_m", ts) + noise(ts, 1.0)}
        emit(j1939, "VDS", "nav", vds, 0)

        def ssi(ts):
            z = np.zeros(ts.size)
            return {"slope_pitch_deg": np.degrees(np.arctan(col("grade", ts))) + sn * err["pitch_off"] + noise(ts, 0.05),
                    "slope_roll_deg": noise(ts, 0.05) + z, "slope_pitch_rate_dps": np.gradient(np.degrees(np.arctan(col("grade", ts))), ts) if ts.size > 1 else z,
                    "slope_pitch_fom": z, "slope_roll_fom": z, "slope_pitch_rate_fom": z, "slope_compensated": z + 1,
                    "slope_latency_ms": z + 10.0}
        emit(j1939, "SSI", "inc", ssi, 0)
    # ---- EC1 by BAM every 5 s
    ec1 = j1939.get_message_by_name("EC1")
    payload = _pack(ec1, 1, {"engine_reference_torque_nm": [ref]}, True)[0].copy()
    payload[0:2] = np.frombuffer(int(round(unit.idle_rpm / 0.125)).to_bytes(2, "little"), np.uint8)
    npk = math.ceil(ec1.length / 7)
    body = np.full(npk * 7, 0xFF, np.uint8)
    body[: ec1.length] = payload
    pgn = (ec1.frame_id >> 8) & 0x3FFFF
    cm = np.array([32, ec1.length & 0xFF, ec1.length >> 8, npk, 0xFF, pgn & 0xFF, (pgn >> 8) & 0xFF, pgn >> 16], np.uint8)
    t_bam = _schedule(rng, 5.0, t_end - 0.5, drift["eng"], start_s=0.0)
    t_bam = t_bam[t_bam > pwr["eng"]]
    prio_sa = 0x1C000000 | (0xFF << 8) | 0x00
    cm_id = prio_sa | (0xEC << 16)
    dt_id = prio_sa | (0xEB << 16)
    if t_bam.size:
        parts.append((t_bam, 0, cm_id, 8, np.tile(cm, (t_bam.size, 1))))
        for i in range(npk):
            d = np.concatenate([[i + 1], body[7 * i: 7 * i + 7]]).astype(np.uint8)
            parts.append((t_bam + 0.05 * (i + 1) + rng.uniform(0, 0.004, t_bam.size), 0, dt_id, 8, np.tile(d, (t_bam.size, 1))))
    # ---- Enova (can1)

    def motor(ts):
        k = np.arange(ts.size)
        tq = col("motor_torque_nm", ts)
        return {"motor_speed_rpm": col("motor_speed_rpm", ts) + noise(ts, 0.3),
                "motor_torque_nm": tq * (1 + sn * err["mot_tq_gain"]) + sn * err["mot_tq_off"] * (np.abs(tq) > 0.5) + noise(ts, 0.8),
                "motor_current_a": np.maximum(0, col("motor_current_a", ts) * (1 + sn * err["mot_i_gain"]) + noise(ts, 0.4)),
                "dc_bus_voltage_v": col("dc_bus_voltage_v", ts) * (1 + sn * err["vdc_gain"]) + noise(ts, 0.3),
                "motor_status_counter": k % 16}
    emit(enova, "MOTOR_STATUS", "mcu", motor, 1)

    def battery(ts):
        k = np.arange(ts.size)
        soc = col("battery_soc", ts) + sn * (col("bms_soc", ts) - col("battery_soc", ts))
        return {"battery_voltage_v": col("battery_voltage_v", ts) * (1 + sn * err["vbat_gain"]) + noise(ts, 0.1),
                "battery_current_a": col("battery_current_a", ts) * (1 + sn * err["ibat_gain"]) + sn * err["ibat_off"] + noise(ts, 0.3),
                "battery_soc_pct": np.clip(soc * 100.0, 0, 100), "hybrid_mode": np.where(ts < pwr["bms"], 0, step("hybrid_mode", ts)),
                "battery_status_counter": k % 16}
    emit(enova, "BATTERY_STATUS", "bms", battery, 1)
    emit(enova, "THERMAL_STATUS", "mcu", lambda ts: {
        "battery_temp_c": step("battery_temp_c", ts) + sn * err["t_bat_off"],
        "motor_temp_c": step("motor_temp_c", ts) + sn * err["t_mot_off"],
        "inverter_temp_c": step("inverter_temp_c", ts) + sn * err["t_inv_off"]}, 1)

    # ---- assemble, sort, write
    ts = np.concatenate([p[0] for p in parts])
    ch = np.concatenate([np.full(p[0].size, p[1], np.int16) for p in parts])
    ids = np.concatenate([np.full(p[0].size, p[2], np.uint32) for p in parts])
    dlc = np.concatenate([np.full(p[0].size, p[3], np.uint8) for p in parts])
    data = np.concatenate([p[4] for p in parts], axis=0)
    ext = ch == 0
    order = np.argsort(ts, kind="stable")
    n = ts.size
    fr = build_frames(epoch + ts[order], ch[order], ["can0", "can1"], ids[order], ext[order], np.zeros(n, bool),
                      np.zeros(n, bool), np.zeros(n, bool), dlc[order], data[order])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_candump_log(fr, path)
    stem = path.name.split(".")[0]
    truth_path = path.with_name(stem + ".truth.json")
    truth = {
        "plant": "tcdiag.plantb", "seed": int(seed), "sim_seed": result.seed, "cycle": result.cycle_name,
        "bus": bus, "district": district, "start_utc": start_utc, "grade_signals": bool(grade_signals),
        "sensor_noise": sn, "effects": result.effects, "unit": unit.as_dict(),
        "ledger_j": {k: float(v) for k, v in result.ledger.items()}, "info": result.info,
        "summary": result.summary(), "sensor_errors": err if sn > 0 else {},
        "messages_absent": ([] if unit.has_erc1 else ["ERC1"]) + ([] if grade_signals else ["VDS", "SSI"]),
    }
    truth_path.write_text(json.dumps(truth, indent=1, default=float))
    counts = {}
    for p in parts:
        counts[hex(p[2])] = counts.get(hex(p[2]), 0) + int(p[0].size)
    return {"path": str(path), "truth": str(truth_path), "frames": int(n), "duration_s": t_end,
            "frames_by_id": counts, "messages_absent": truth["messages_absent"]}
