"""The bus's ECUs on CAN: J1939 engine/transmission/retarder/navigation/inclinometer on can0, the
Enova motor controller and BMS on can1, as a candump -l log.

Frames are packed with numpy straight from the cantools signal definitions of the bundled DBCs (bit
positions, byte order, scale/offset, signedness), one vectorized pass per message; J1939 bytes no
signal covers are 0xFF (J1939-71 "not available"). EC1 (40 bytes) travels as a J1939-21 BAM session
(TP.CM + TP.DT) every ~5 s. Sensor errors, jitter, dropouts and power-up not-available values are
drawn from the trip's seed (docs/plant.md, "Sensors and J1939").
"""

from __future__ import annotations

import json
import math
from datetime import datetime, timezone
from functools import lru_cache
from importlib import resources
from pathlib import Path

import cantools
import numpy as np

from tcdiag.capture.candump import write_candump_log
from tcdiag.capture.frames import build_frames

RPM = math.pi / 30.0


@lru_cache(maxsize=None)
def databases():
    d = resources.files("tcdiag.data").joinpath("dbc")
    j = cantools.database.load_string(d.joinpath("j1939_bus.dbc").read_text(), database_format="dbc", strict=False)
    h = cantools.database.load_string(d.joinpath("enova_hybrid.dbc").read_text(), database_format="dbc", strict=False)
    return j, h


def _bit_positions(sig) -> list[int]:
    """Message bit index (byte*8 + bit-in-byte) of each value bit, LSB first."""
    if sig.byte_order == "little_endian":
        return [sig.start + i for i in range(sig.length)]
    seq = []
    b = sig.start  # DBC start of a Motorola signal: its most significant bit
    for _ in range(sig.length):
        seq.append(b)
        b = b + 15 if b % 8 == 0 else b - 1
    return seq[::-1]


def pack_message(msg, values: dict, na: dict | None = None, fill: int = 0) -> np.ndarray:
    """Pack physical signal arrays into (n, length) payload bytes. ``na`` maps a signal name to a
    boolean mask of rows sent as not-available (all ones). Values are rounded to the signal's
    resolution and clipped to its raw range."""
    n = len(next(iter(values.values())))
    nbytes = msg.length
    data = np.full((n, nbytes), fill, dtype=np.uint8)
    for sig in msg.signals:
        if sig.name not in values:
            continue
        phys = np.asarray(values[sig.name], dtype=np.float64)
        scale = float(sig.scale)
        off = float(sig.offset)
        raw = np.rint((phys - off) / scale)
        L = sig.length
        if sig.is_signed:
            lo, hi = -(1 << (L - 1)), (1 << (L - 1)) - 1
        else:
            lo, hi = 0, (1 << L) - 1
        if not sig.is_signed and L >= 8:
            hi = min(hi, (0xFA << (L - 8)) | ((1 << (L - 8)) - 1))  # J1939 valid range ends below 0xFB..
        raw = np.clip(np.nan_to_num(raw, nan=hi), lo, hi).astype(np.int64)
        if na is not None and sig.name in na:
            raw = np.where(na[sig.name], (1 << L) - 1 if not sig.is_signed else -1, raw)
        raw = raw & ((1 << L) - 1)
        for i, pos in enumerate(_bit_positions(sig)):
            by, bi = divmod(pos, 8)
            bit = ((raw >> i) & 1).astype(np.uint8)
            data[:, by] = (data[:, by] & np.uint8(~(1 << bi) & 0xFF)) | (bit << np.uint8(bi))
    return data


def _times(rng, t0, t1, period, jitter_s):
    """Send times of a periodic message: a random phase, the ECU clock's own rate error, jitter."""
    ppm = rng.uniform(-80e-6, 80e-6)
    per = period * (1 + ppm)
    start = t0 + rng.uniform(0, period)
    n = max(0, int((t1 - start) / per))
    t = start + np.arange(n) * per
    t = t + np.abs(rng.normal(0, jitter_s, n)) + rng.exponential(jitter_s * 0.5, n)
    return t[t < t1]


def _interp(trace, col, t):
    return np.interp(t, trace["time_s"].to_numpy(), trace[col].to_numpy())


def _hold(trace, col, t):
    ts = trace["time_s"].to_numpy()
    i = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, len(ts) - 1)
    return trace[col].to_numpy()[i]


def build_frames_for_trip(res, seed: int = 0, grade_signals: bool = False, sensor_noise: float = 1.0,
                          t_offset: float = 0.0):
    """All frames of a trip (times relative to the trip start plus ``t_offset``), and a report."""
    rng = np.random.default_rng([int(seed), 0xCA7])
    tr = res.trace
    u = res.unit
    t_end = float(tr["time_s"].iloc[-1])
    jdb, hdb = databases()
    sn = float(sensor_noise)
    ref = u.reference_torque_nm
    parts = []  # (t, channel, id, ext, data)
    report = {"messages": {}}
    # sensor errors of this bus (fixed for the trip)
    err = {
        "engine_speed_noise_rpm": 1.0 * sn, "output_speed_gain": 1 + rng.normal(0, 0.002) * sn,
        "turbine_speed_noise_rpm": 1.5 * sn, "wheel_speed_gain": 1 + rng.uniform(0.0, 0.03) * min(sn, 1.0),
        "motor_torque_gain": 1 + rng.normal(0, 0.02) * sn, "motor_torque_offset_nm": rng.normal(0, 2.0) * sn,
        "motor_current_gain": 1 + rng.normal(0, 0.01) * sn, "dc_voltage_gain": 1 + rng.normal(0, 0.004) * sn,
        "battery_current_offset_a": rng.normal(0, 0.5) * sn, "battery_current_gain": 1 + rng.normal(0, 0.01) * sn,
        "pedal_gain": 1 + rng.normal(0, 0.015) * sn, "soc_offset_pct": rng.normal(0, 1.0) * sn,
        "pitch_offset_deg": rng.normal(0, 0.15) * sn,
    }
    report["sensor_errors"] = err
    power_up_na_s = float(rng.uniform(0.3, 1.2))

    def noise(sd, n):
        return rng.normal(0, sd * sn, n) if sn > 0 else np.zeros(n)

    def emit(db, name, t, values, na=None, channel=0, fill=None):
        msg = db.get_message_by_name(name)
        if fill is None:
            fill = 0xFF if db is jdb else 0x00
        data = pack_message(msg, values, na, fill=fill)
        fid = msg.frame_id
        parts.append((t, np.full(len(t), channel, np.int16), np.full(len(t), fid, np.uint32),
                      np.full(len(t), msg.is_extended_frame, bool), data))
        report["messages"][name] = int(len(t))

    J = 0.15e-3
    # ---- EEC1 (10 ms): engine speed, actual (indicated) and demand percent torque
    t = _times(rng, 0, t_end, 0.010, J)
    on = _hold(tr, "engine_on", t) > 0
    spd = _interp(tr, "engine_speed_rads", t) / RPM
    spd = np.where(on, spd + noise(1.0, len(t)), 0.0)
    tq = _interp(tr, "engine_indicated_nm", t) / ref * 100
    dem = _interp(tr, "engine_demand_nm", t) / ref * 100
    dem = np.maximum(dem, tq)  # the governor's request counts as demand (idle, driver's pedal: max-select)
    pu = t < power_up_na_s
    emit(jdb, "EEC1", t, {"engine_demand_torque_pct": np.where(on, dem, 0), "engine_torque_pct": np.where(on, tq, 0),
                          "engine_speed_rpm": np.clip(spd, 0, None)},
         na={"engine_demand_torque_pct": pu, "engine_torque_pct": pu, "engine_speed_rpm": pu})
    # ---- EEC2 (50 ms): accelerator pedal
    t = _times(rng, 0, t_end, 0.050, J)
    emit(jdb, "EEC2", t, {"accelerator_pedal_pct": np.clip(_interp(tr, "accel_pedal", t) * 100 * err["pedal_gain"], 0, 100)})
    # ---- EEC3 (250 ms): nominal friction percent torque (the ECU's own friction model)
    t = _times(rng, 0, t_end, 0.250, J)
    on = _hold(tr, "engine_on", t) > 0
    emit(jdb, "EEC3", t, {"engine_friction_torque_pct": np.where(on, _interp(tr, "engine_friction_nominal_nm", t) / ref * 100, 0)})
    # ---- ETC1 (10 ms): speeds, lockup, shift, driveline
    t = _times(rng, 0, t_end, 0.010, J)
    w_out = _interp(tr, "output_speed_rads", t) / RPM * err["output_speed_gain"]
    w_in = _interp(tr, "turbine_speed_rads", t) / RPM
    emit(jdb, "ETC1", t, {
        "driveline_engaged": 1 - _hold(tr, "neutral", t), "tc_lockup_engaged": _hold(tr, "lockup", t),
        "shift_in_process": _hold(tr, "shifting", t),
        "trans_output_speed_rpm": np.clip(w_out + noise(0.5, len(t)) * (w_out > 1), 0, None),
        "trans_input_speed_rpm": np.clip(w_in + noise(1.5, len(t)) * (w_in > 1), 0, None)},
        na={"trans_input_speed_rpm": t < power_up_na_s * 0.5})
    # ---- ETC2 (100 ms): gears and the actual ratio (input/output as the TCM measures it)
    t = _times(rng, 0, t_end, 0.100, J)
    neut = _hold(tr, "neutral", t) > 0
    gcur = np.where(neut, 0, _hold(tr, "gear", t))
    emit(jdb, "ETC2", t, {"gear_selected": np.full(len(t), 5), "gear_current": gcur,
                          "gear_ratio_actual": np.where(neut, 0, _interp(tr, "gear_ratio", t))},
         na={"gear_ratio_actual": (t < 0.6) | neut, "gear_current": t < 0.6})
    # ---- CCVS1 (100 ms): wheel-based speed, brake switch
    t = _times(rng, 0, t_end, 0.100, J)
    vk = _interp(tr, "speed_mps", t) * 3.6 * err["wheel_speed_gain"]
    emit(jdb, "CCVS1", t, {"vehicle_speed_kph": np.clip(vk + noise(0.05, len(t)) * (vk > 0.5), 0, None),
                           "brake_switch": _hold(tr, "brake_on", t)})
    # ---- ERC1 (100 ms): a disengaged retarder reports 0 %; without a retarder the field is not available
    t = _times(rng, 0, t_end, 0.100, J)
    emit(jdb, "ERC1", t, {"retarder_torque_pct": np.zeros(len(t))}, na={"retarder_torque_pct": np.full(len(t), not u.has_retarder)})
    # ---- grade signals: VDS (1 s) and SSI (100 ms), only on a bus with GPS / inclinometer
    if grade_signals:
        t = _times(rng, 0, t_end, 1.0, J)
        pitch = np.degrees(np.arctan(_interp(tr, "grade", t)))
        hdg = (np.cumsum(rng.normal(0, 2.0, len(t))) + rng.uniform(0, 360)) % 360
        emit(jdb, "VDS", t, {"compass_bearing_deg": hdg, "nav_speed_kph": np.clip(_interp(tr, "speed_mps", t) * 3.6 + noise(0.3, len(t)), 0, None),
                             "vehicle_pitch_deg": pitch + noise(0.3, len(t)),
                             "altitude_m": 180.0 + _interp(tr, "altitude_m", t) + noise(1.5, len(t))})
        t = _times(rng, 0, t_end, 0.100, J)
        grade = _interp(tr, "grade", t)
        pitch = np.degrees(np.arctan(grade))
        # (a compensated inclinometer: longitudinal acceleration removed, slope_compensated = 1)
        pr = np.gradient(pitch, t) if len(t) > 2 else np.zeros(len(t))
        emit(jdb, "SSI", t, {"slope_pitch_deg": pitch + err["pitch_offset_deg"] + noise(0.05, len(t)),
                             "slope_roll_deg": rng.normal(0, 0.2, len(t)) + 0.8, "slope_pitch_rate_dps": np.clip(pr, -60, 60),
                             "slope_pitch_fom": np.zeros(len(t)), "slope_roll_fom": np.zeros(len(t)),
                             "slope_pitch_rate_fom": np.zeros(len(t)), "slope_compensated": np.ones(len(t)),
                             "slope_latency_ms": np.full(len(t), 10.0)})
    # ---- EC1 by BAM every ~5 s
    ec1 = jdb.get_message_by_name("EC1")
    body = np.full(40, 0xFF, np.uint8)
    idle = int(round(u.idle_rpm / 0.125))
    body[0:2] = [idle & 0xFF, idle >> 8]  # SPN 188 engine speed at idle, point 1
    body[2] = 125 + 10  # SPN 539 percent torque at idle point 1
    hi = int(round(u.governed_rpm / 0.125))
    body[3:5] = [hi & 0xFF, hi >> 8]  # SPN 528 speed at point 2 (high idle)
    body[19:21] = [int(ref) & 0xFF, int(ref) >> 8]  # SPN 544 reference torque (bytes 20-21)
    chk = pack_message(ec1, {"engine_reference_torque_nm": np.array([ref])}, fill=0xFF)
    assert int(chk[0, 19]) | (int(chk[0, 20]) << 8) == int(ref)
    npk = math.ceil(40 / 7)
    cm_t, dt_t, cm_d, dt_d = [], [], [], []
    ts = rng.uniform(0.5, 5.0)
    while ts < t_end - 1.0:
        cm_t.append(ts)
        cm_d.append([32, 40, 0, npk, 0xFF, 0xE3, 0xFE, 0x00])
        tp = ts
        for k in range(npk):
            tp += rng.uniform(0.050, 0.065)  # J1939-21: 50-200 ms between BAM packets
            chunk = list(body[k * 7:(k + 1) * 7]) + [0xFF] * (7 - len(body[k * 7:(k + 1) * 7]))
            dt_t.append(tp)
            dt_d.append([k + 1] + chunk)
        ts += 5.0 + rng.normal(0, 0.01)
    if cm_t:
        for tt, dd, fid in ((cm_t, cm_d, 0x1CECFF00), (dt_t, dt_d, 0x1CEBFF00)):
            tt = np.array(tt)
            parts.append((tt, np.zeros(len(tt), np.int16), np.full(len(tt), fid, np.uint32), np.ones(len(tt), bool),
                          np.array(dd, np.uint8)))
    report["messages"]["EC1_BAM_sessions"] = len(cm_t)

    # ---- hybrid bus (can1)
    t = _times(rng, 0, t_end, 0.010, J)
    ms = _interp(tr, "output_speed_rads", t) / RPM
    mt = _interp(tr, "motor_torque_nm", t) * err["motor_torque_gain"] + err["motor_torque_offset_nm"] * (np.abs(_interp(tr, "motor_current_a", t)) > 1)
    mc = _interp(tr, "motor_current_a", t) * err["motor_current_gain"]
    vdc = _interp(tr, "dc_bus_voltage_v", t) * err["dc_voltage_gain"]
    emit(hdb, "MOTOR_STATUS", t, {"motor_speed_rpm": ms + noise(0.7, len(t)), "motor_torque_nm": mt + noise(1.5, len(t)),
                                  "motor_current_a": np.clip(mc + noise(1.0, len(t)), 0, None),
                                  "dc_bus_voltage_v": vdc + noise(0.4, len(t)), "motor_status_counter": np.arange(len(t)) % 16},
         channel=1)
    t = _times(rng, 0, t_end, 0.100, J)
    ib = _interp(tr, "battery_current_a", t) * err["battery_current_gain"] + err["battery_current_offset_a"]
    mode = np.where(_interp(tr, "motor_torque_nm", t) < -5, 3, _hold(tr, "hybrid_mode", t))  # regen, else depleting/sustaining
    emit(hdb, "BATTERY_STATUS", t, {"battery_voltage_v": _interp(tr, "battery_voltage_v", t) + noise(0.2, len(t)),
                                    "battery_current_a": ib + noise(0.5, len(t)),
                                    "battery_soc_pct": np.clip(_interp(tr, "battery_soc", t) * 100 + err["soc_offset_pct"], 0, 100),
                                    "hybrid_mode": mode, "battery_status_counter": np.arange(len(t)) % 16}, channel=1)
    t = _times(rng, 0, t_end, 1.0, J)
    emit(hdb, "THERMAL_STATUS", t, {"battery_temp_c": _interp(tr, "battery_temp_c", t), "motor_temp_c": _interp(tr, "motor_temp_c", t),
                                    "inverter_temp_c": _interp(tr, "inverter_temp_c", t)}, channel=1)

    # ---- assemble, then lose frames as a logger does: single drops, rarely a burst
    t = np.concatenate([p[0] for p in parts])
    ch = np.concatenate([p[1] for p in parts])
    ids = np.concatenate([p[2] for p in parts])
    ext = np.concatenate([p[3] for p in parts])
    data = np.zeros((len(t), 8), np.uint8)
    dlc = np.zeros(len(t), np.uint8)
    o = 0
    for p in parts:
        w = p[4].shape[1]
        data[o:o + len(p[0]), :w] = p[4]
        dlc[o:o + len(p[0])] = w
        o += len(p[0])
    keep = rng.random(len(t)) >= 3e-4 * min(sn, 3.0)
    n_bursts = rng.poisson(t_end / 900.0) if sn > 0 else 0
    bursts = []
    for _ in range(n_bursts):
        b0 = rng.uniform(0, t_end)
        b1 = b0 + rng.uniform(0.05, 0.4)
        c = int(rng.integers(0, 2))
        keep &= ~((t >= b0) & (t < b1) & (ch == c))
        bursts.append([round(b0, 3), round(b1 - b0, 3), c])
    report["dropped_frames"] = int((~keep).sum())
    report["bursts"] = bursts
    report["power_up_na_s"] = power_up_na_s
    # ---- AMB (1 s, the engine controller): ambient air temperature from its own sensor (an offset
    # of its own, 0.1 °C noise), drawn from a stream of its own so that adding it left every other
    # frame and every drop of a trip as it was; it loses frames as the rest do
    arng = np.random.default_rng([int(seed), 0xA3B])
    ta = _times(arng, 0, t_end, 1.0, J)
    amb_off = float(arng.normal(0, 0.5)) * sn
    amb = _interp(tr, "ambient_c", ta) + amb_off + (arng.normal(0, 0.1 * sn, len(ta)) if sn > 0 else 0.0)
    amb_msg = jdb.get_message_by_name("AMB")
    amb_d = pack_message(amb_msg, {"ambient_temp_c": amb, "barometric_pressure_kpa": np.full(len(ta), 101.0)}, fill=0xFF)
    amb_keep = arng.random(len(ta)) >= 3e-4 * min(sn, 3.0)
    for b0, blen, c in bursts:
        if c == 0:
            amb_keep &= ~((ta >= b0) & (ta < b0 + blen))
    report["messages"]["AMB"] = int(len(ta))
    report["sensor_errors"]["ambient_offset_c"] = amb_off
    report["dropped_frames"] += int((~amb_keep).sum())
    t = np.concatenate([t[keep], ta[amb_keep]])
    ch = np.concatenate([ch[keep], np.zeros(int(amb_keep.sum()), np.int16)])
    ids = np.concatenate([ids[keep], np.full(int(amb_keep.sum()), amb_msg.frame_id, np.uint32)])
    ext = np.concatenate([ext[keep], np.ones(int(amb_keep.sum()), bool)])
    data = np.concatenate([data[keep], amb_d[amb_keep]])
    dlc = np.concatenate([dlc[keep], np.full(int(amb_keep.sum()), 8, np.uint8)])
    idx = np.argsort(t, kind="stable")
    fr = build_frames(t[idx] + t_offset, ch[idx], ["can0", "can1"], ids[idx], ext[idx], np.zeros(len(idx), bool),
                      np.zeros(len(idx), bool), np.zeros(len(idx), bool), dlc[idx], data[idx])
    return fr, report


def _truth_path(path: Path) -> Path:
    name = path.name
    for suf in (".xz", ".gz", ".bz2"):
        if name.endswith(suf):
            name = name[: -len(suf)]
    if name.endswith(".log"):
        name = name[:-4]
    return path.with_name(name + ".truth.json")


def write_trip(res, path, seed: int = 0, start_utc: str = "2025-10-09T07:00:00Z", bus: str = "bus", district: str = "",
               grade_signals: bool = False, sensor_noise: float = 1.0) -> dict:
    """Write the trip's CAN capture (candump -l; .gz/.xz by suffix) and NAME.truth.json beside it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    t0 = datetime.fromisoformat(start_utc.replace("Z", "+00:00")).astimezone(timezone.utc).timestamp()
    fr, rep = build_frames_for_trip(res, seed=seed, grade_signals=grade_signals, sensor_noise=sensor_noise, t_offset=t0)
    write_candump_log(fr, path)
    truth = {
        "format": "tcdiag.plant truth 1", "plant": "independent", "bus": bus, "district": district, "start_utc": start_utc,
        "seed_sim": res.seed, "seed_can": seed, "cycle": res.cycle.as_dict(), "unit": res.unit.as_dict(),
        "effects": res.effects, "clean": not res.effects, "ledger": res.ledger, "grade_signals": bool(grade_signals),
        "sensor_noise": sensor_noise, "can": rep, "frames": len(fr), "channels": {"can0": "j1939", "can1": "enova_hybrid"},
    }
    tp = _truth_path(path)
    tp.write_text(json.dumps(truth, indent=1, default=float))
    return {"path": str(path), "truth": str(tp), "frames": len(fr), "duration_s": res.duration_s,
            "messages": rep["messages"], "dropped_frames": rep["dropped_frames"]}
