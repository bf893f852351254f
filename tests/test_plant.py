"""The independent plant (tcdiag.plant): physics references, CAN encoding against cantools and the
decoder run as a process, energy balance, driver, effects, the seed's numbers."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tcdiag.plant import EFFECTS, draw_unit, energy_balance, load_cycle, nominal_unit, random_route, simulate_trip, write_trip
from tcdiag.plant.can import databases, pack_message
from tcdiag.plant.converter import solve_known_speeds, solve_speeds
from tcdiag.plant.routes import KINDS, Cycle

RPM = math.pi / 30
REPO = Path(__file__).resolve().parents[1]


def _tcdiag(*args, cwd=None):
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-c", "from tcdiag.cli import run; run()", *args], capture_output=True, text=True,
                          env=env, cwd=cwd, timeout=600)


_CACHE: dict = {}


def trip(cycle="udds_hdv", effects=None, unit=None, seed=1):
    key = (cycle, json.dumps(effects or {}, sort_keys=True), id(unit) if unit is not None else None, seed)
    if key not in _CACHE:
        cyc = load_cycle(cycle) if isinstance(cycle, str) else cycle
        _CACHE[key] = simulate_trip(cyc, unit or nominal_unit(), effects=effects, seed=seed)
    return _CACHE[key]


# ---------------------------------------------------------------- converter physics (seed ch. 3)

def test_converter_stall_ratio_and_torque_ratio_fit():
    o = solve_known_speeds(100.0, 0.0)
    assert o["regime"] == 1
    assert abs(o["tau_t"] / o["tau_i"] - 2.05) < 0.01  # Allison's published stall ratio (seed 3.3)
    for sr in np.linspace(0.0, 0.9, 19):
        o = solve_known_speeds(120.0, 120.0 * sr)
        if o["regime"] == 1:
            fit = -0.5017 * sr * sr - 0.6634 * sr + 2.0546  # seed Table 3-3
            assert abs(o["tau_t"] / o["tau_i"] - fit) < 0.01, sr


@pytest.mark.parametrize("w_i,w_t", [(100, 0), (100, 50), (100, 92), (100, 97), (80, 120), (73.3, 136), (150, 160)])
def test_converter_loss_equals_flow_times_pressure_losses(w_i, w_t):
    o = solve_known_speeds(w_i, w_t)
    assert o["loss_w"] >= -1e-9
    assert o["loss_w"] == pytest.approx(o["loss_dp_w"], rel=1e-9, abs=1e-9)
    if o["regime"] in (2, 3):
        assert o["tau_i"] == pytest.approx(o["tau_t"], rel=1e-9)  # coupling: TR = 1
    # similarity: torque ~ speed^2, flow ~ speed at a fixed SR
    o2 = solve_speeds(2 * w_i, 2 * w_t, o["regime"])
    assert o2["tau_i"] == pytest.approx(4 * o["tau_i"], rel=1e-9)
    assert o2["Q"] == pytest.approx(2 * o["Q"], rel=1e-9)


def test_converter_overrun_worked_example():
    # vehicle-model.md: turbine 1300 rpm, fuel-cut friction 60 + 0.03 rpm -> about 1070 rpm, ~92 N.m
    wt = 1300 * RPM
    lo, hi = 700 * RPM, 1299 * RPM
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        o = solve_known_speeds(mid, wt)
        if -o["tau_i"] > 60 + 0.03 * mid / RPM:
            lo = mid
        else:
            hi = mid
    o = solve_known_speeds(lo, wt)
    assert o["regime"] == 3 and o["Q"] < 0
    assert 1040 < lo / RPM < 1100
    assert 85 < -o["tau_t"] < 100
    assert 1500 < o["loss_w"] < 3000  # ~2 kW slip loss; the engine takes ~10 kW
    assert 9000 < -o["tau_i"] * lo < 11500


# ---------------------------------------------------------------- CAN encoding

def test_numpy_packing_equals_cantools_decode():
    rng = np.random.default_rng(5)
    for db in databases():
        for msg in db.messages:
            n = 40
            vals = {}
            for s in msg.signals:
                lo = s.minimum if s.minimum is not None else s.offset
                hi = s.maximum if s.maximum is not None else s.offset + s.scale * ((1 << s.length) - 1)
                hi = min(hi, s.offset + s.scale * ((0xFA << max(0, s.length - 8)) if s.length >= 8 and not s.is_signed else (1 << s.length) - 1))
                vals[s.name] = rng.uniform(lo, hi, n)
            data = pack_message(msg, vals, fill=0xFF if msg.is_extended_frame else 0)
            for i in range(n):
                dec = msg.decode(bytes(data[i]), decode_choices=False, scaling=True)
                for s in msg.signals:
                    want = round((vals[s.name][i] - s.offset) / s.scale) * s.scale + s.offset
                    assert dec[s.name] == pytest.approx(want, abs=s.scale * 1e-6 + 1e-9), (msg.name, s.name)
                    assert abs(dec[s.name] - vals[s.name][i]) <= s.scale / 2 + 1e-9


def test_not_available_is_all_ones():
    j, h = databases()
    m = j.get_message_by_name("EEC1")
    data = pack_message(m, {"engine_speed_rpm": np.array([800.0, 800.0]), "engine_torque_pct": np.array([10.0, 10.0]),
                            "engine_demand_torque_pct": np.array([0.0, 0.0])},
                        na={"engine_speed_rpm": np.array([True, False])}, fill=0xFF)
    assert data[0, 3] == 0xFF and data[0, 4] == 0xFF
    assert int(data[1, 3]) | int(data[1, 4]) << 8 == 6400


# ---------------------------------------------------------------- capture through the decoder

@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    d = tmp_path_factory.mktemp("plant")
    res = simulate_trip(load_cycle("cbd_bus"), draw_unit(np.random.default_rng(11)),
                        effects={"road_grade": {"amplitude_pct": 4.0}}, seed=11)
    info = write_trip(res, d / "trip.log", seed=11, start_utc="2025-10-09T07:00:00Z", bus="bus-7", district="d1",
                      grade_signals=True)
    out = d / "dec"
    r = _tcdiag("decode", str(d / "trip.log"), "-o", str(out), "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    return res, info, summary, out, d


def test_capture_decodes_without_unknowns_or_errors(capture):
    res, info, summary, out, d = capture
    st = summary["stats"]
    assert st["unknown_frames"] == 0 and not st["unknown_ids"]
    assert not st["undecodable_frames"] and st["short_frames"] == 0 and st["error_frames"] == 0
    assert st["transport"]["complete"] >= 0.9 * info["messages"]["EC1_BAM_sessions"] > 0
    assert st["messages"]["EC1"] == st["transport"]["complete"]
    for name in ("EEC1", "EEC2", "EEC3", "ETC1", "ETC2", "CCVS1", "ERC1", "VDS", "SSI", "MOTOR_STATUS", "BATTERY_STATUS",
                 "THERMAL_STATUS", "AMB"):
        assert st["messages"][name] > 0, name
    truth = json.loads((d / "trip.truth.json").read_text())
    assert truth["effects"] == {"road_grade": {"amplitude_pct": 4.0}} and truth["bus"] == "bus-7"
    assert truth["ledger"]["distance_mi"] == pytest.approx(res.ledger["distance_mi"])


def test_info_reports_reference_torque(capture):
    res, info, summary, out, d = capture
    r = _tcdiag("info", str(d / "trip.log"))
    assert r.returncode == 0, r.stderr
    assert "EC1" in r.stdout and "engine_reference_torque_nm" in r.stdout
    s = pd.read_parquet(out / "signals.parquet")
    ref = s.loc[s["signal"] == "engine_reference_torque_nm", "value"].dropna()
    assert len(ref) > 10 and (ref == res.unit.reference_torque_nm).all()


def _decoded(out, name):
    s = pd.read_parquet(out / "signals.parquet")
    x = s.loc[s["signal"] == name, ["timestamp_s", "value"]].dropna()
    return x["timestamp_s"].to_numpy(), x["value"].to_numpy()


@pytest.mark.parametrize("signal,col,conv,tol,rel", [
    ("engine_speed_rpm", "engine_speed_rads", 1 / RPM, 5.0, 0.0),
    ("trans_input_speed_rpm", "turbine_speed_rads", 1 / RPM, 6.0, 0.005),
    ("trans_output_speed_rpm", "output_speed_rads", 1 / RPM, 3.0, 0.008),
    ("motor_speed_rpm", "output_speed_rads", 1 / RPM, 3.0, 0.0),
    ("motor_torque_nm", "motor_torque_nm", 1.0, 8.0, 0.06),
    ("battery_current_a", "battery_current_a", 1.0, 3.0, 0.04),
    ("battery_voltage_v", "battery_voltage_v", 1.0, 1.5, 0.0),
    ("dc_bus_voltage_v", "dc_bus_voltage_v", 1.0, 1.5, 0.012),
    ("vehicle_speed_kph", "speed_mps", 3.6, 0.5, 0.035),
    ("slope_pitch_deg", "grade", None, 0.6, 0.0),
    ("ambient_temp_c", "ambient_c", 1.0, 1.6, 0.0),  # the sensor's offset: 0.5 °C sd
])
def test_decoded_values_match_truth(capture, signal, col, conv, tol, rel):
    res, info, summary, out, d = capture
    t, val = _decoded(out, signal)
    t = t - datetime(2025, 10, 9, 7, 0, 0, tzinfo=timezone.utc).timestamp()  # trip time (start_utc)
    assert t.min() > -0.01 and t.max() < res.duration_s + 0.1
    tr = res.trace
    truth = np.interp(t, tr["time_s"], tr[col])
    truth = np.degrees(np.arctan(truth)) if conv is None else truth * conv
    err = np.abs(val - truth)
    # within sensor noise, gain errors and quantization (95 % of samples: torque steps and shifts are fast
    # against the 20 ms plant step the frames are interpolated from)
    ok = err <= tol + rel * np.abs(truth)
    assert ok.mean() > 0.95, (signal, ok.mean(), np.percentile(err, 95))
    assert np.median(err) < tol + rel * np.median(np.abs(truth))


def test_capture_is_deterministic(tmp_path):
    res = simulate_trip(load_cycle("cbd_bus"), nominal_unit(), seed=4)
    res2 = simulate_trip(load_cycle("cbd_bus"), nominal_unit(), seed=4)
    assert res.ledger == res2.ledger
    write_trip(res, tmp_path / "a.log", seed=4)
    write_trip(res2, tmp_path / "b.log", seed=4)
    assert (tmp_path / "a.log").read_bytes() == (tmp_path / "b.log").read_bytes()
    res3 = simulate_trip(load_cycle("cbd_bus"), nominal_unit(), seed=5)
    assert res3.ledger["battery_terminal_wh"] != res.ledger["battery_terminal_wh"]


def test_grade_signals_only_when_asked(tmp_path):
    res = simulate_trip(load_cycle("cbd_bus"), nominal_unit(), seed=2)
    info = write_trip(res, tmp_path / "t.log.gz", seed=2, grade_signals=False)
    assert "VDS" not in info["messages"] and "SSI" not in info["messages"]
    assert (tmp_path / "t.truth.json").is_file()


# ---------------------------------------------------------------- energy, driver

@pytest.mark.parametrize("effects", [{}, {"converter_overrun": {}, "engine_braking": {}}, {"road_grade": {}, "hvac_ambient": {}},
                                     {"control_strategy": {}, "payload_mass": {}}])
def test_energy_balance_closes(effects):
    res = trip("udds_hdv", effects)
    b = energy_balance(res.ledger)
    assert abs(b["relative"]) < 0.005, b
    # independent checks from the trace (trapezoid on the 20 ms samples against the in-loop ledger)
    tr = res.trace
    t = tr["time_s"].to_numpy()
    u = res.unit
    pb = np.trapezoid(tr["battery_power_w"], t) / 3600
    assert pb == pytest.approx(res.ledger["battery_terminal_wh"], rel=0.005)
    v = tr["speed_mps"].to_numpy()
    rho = 101325.0 / (287.05 * (tr["ambient_c"].iloc[0] + 273.15))
    cda = effects.get("aero_drag", {}).get("cda_m2", u.cda_m2)
    aero = np.trapezoid(0.5 * rho * cda * v ** 3, t) / 3600
    assert aero == pytest.approx(res.ledger["aero_wh"], rel=0.01)
    m = u.mass_kg + (res.effects["payload_mass"]["kg"] if "payload_mass" in res.effects else 0.0)
    crr = u.crr * (1 + u.crr_speed_rel_per_mps * (v - 10.0)) * (v > 0) / np.sqrt(1 + tr["grade"].to_numpy() ** 2)
    roll = np.trapezoid(crr * m * 9.80665 * v, t) / 3600
    assert roll == pytest.approx(res.ledger["rolling_wh"], rel=0.01)
    pot = np.trapezoid(m * 9.80665 * v * tr["grade"].to_numpy() / np.sqrt(1 + tr["grade"].to_numpy() ** 2), t) / 3600
    assert pot == pytest.approx(res.ledger["grade_wh"], rel=0.02, abs=2.0)
    assert res.ledger["vehicle_kinetic_wh"] == pytest.approx(0.0, abs=5.0)  # stands at the start and the end


def test_driver_follows_udds_hdv():
    res = trip("udds_hdv")
    assert res.ledger["speed_rms_error_kph"] < 1.5
    assert res.ledger["speed_rms_error_kph"] > 0.2  # a human, not a replay of the cycle
    assert res.ledger["distance_mi"] == pytest.approx(float(np.trapezoid(load_cycle("udds_hdv").speed_mps, load_cycle("udds_hdv").time_s)) / 1609.344, rel=0.02)
    tr = res.trace
    stops = tr["cycle_speed_mps"] == 0
    assert (tr.loc[stops & (tr["speed_mps"] == 0), "brake_on"] == 1).mean() > 0.95  # held in Drive with the brake
    assert (tr.loc[stops & (tr["speed_mps"] == 0), "gear"] == 1).all()


# ---------------------------------------------------------------- effects move what they should

def _ratio(a, b):
    return a / max(b, 1e-9)


def test_effect_payload_and_road_loads():
    c = trip("udds_hdv")
    L0 = c.ledger
    assert trip("udds_hdv", {"payload_mass": {"kg": 3500}}).ledger["traction_accel_wh"] > 1.1 * L0["traction_accel_wh"]
    assert trip("udds_hdv", {"rolling_resistance": {"crr": 0.013}}).ledger["rolling_wh"] > 1.5 * L0["rolling_wh"]
    assert trip("udds_hdv", {"aero_drag": {"cda_m2": 7.5}}).ledger["aero_wh"] > 1.45 * L0["aero_wh"]
    bd = trip("udds_hdv", {"brake_drag": {"force_n": 800}}).ledger
    assert bd["brake_drag_wh"] == pytest.approx(800 * bd["distance_mi"] * 1609.344 / 3600, rel=0.05)
    for e in ("payload_mass", "rolling_resistance", "aero_drag", "brake_drag"):
        assert trip("udds_hdv", {e: {}}).ledger["battery_terminal_wh"] > L0["battery_terminal_wh"], e


def test_effect_accessory_and_hvac_draw_at_stops():
    c = trip("udds_hdv").trace
    for e, lo in (("accessory_load", 2500), ("hvac_ambient", 1500)):
        tr = trip("udds_hdv", {e: {}}).trace
        st = (tr["speed_mps"] == 0) & (c["speed_mps"] == 0)
        assert (tr.loc[st, "battery_power_w"].mean() - c.loc[st, "battery_power_w"].mean()) > lo, e


def test_effect_regen_limit_clips_regen_power():
    tr0 = trip("udds_hdv").trace
    tr = trip("udds_hdv", {"regen_limit": {"kw": 20}}).trace
    p0 = -(tr0["motor_torque_nm"] * tr0["output_speed_rads"]).min()
    p = -(tr["motor_torque_nm"] * tr["output_speed_rads"]).min()
    assert p0 > 35e3 and p <= 20e3 * 1.001


def test_effect_final_drive_changes_motor_speed():
    tr0 = trip("udds_hdv").trace
    tr = trip("udds_hdv", {"final_drive": {"ratio": 5.6}}).trace
    m = tr0["speed_mps"] > 5
    k0 = np.median(tr0.loc[m, "output_speed_rads"] / tr0.loc[m, "speed_mps"])
    m = tr["speed_mps"] > 5
    k = np.median(tr.loc[m, "output_speed_rads"] / tr.loc[m, "speed_mps"])
    assert k0 == pytest.approx(4.88 / 0.5, rel=1e-6) and k == pytest.approx(5.6 / 0.5, rel=1e-6)


def test_effect_battery_resistance_and_motor_degradation():
    L0 = trip("udds_hdv").ledger
    L = trip("udds_hdv", {"battery_resistance": {"factor": 2.5}}).ledger
    assert L["battery_r0_wh"] > 2.2 * L0["battery_r0_wh"]
    L = trip("udds_hdv", {"motor_degradation": {"loss_factor": 2.0}}).ledger
    assert 1.6 < _ratio(L["motor_loss_wh"], L0["motor_loss_wh"]) < 2.2


def test_effect_engine_braking_and_overrun():
    L0 = trip("wvu_suburban").ledger
    Lc = trip("wvu_suburban", {"converter_overrun": {}}).ledger
    Le = trip("wvu_suburban", {"engine_braking": {"retarder_spin_nm": 20}}).ledger
    assert Lc["converter_overrun_loss_wh"] > 5 * L0["converter_overrun_loss_wh"]
    assert Le["engine_braking_wh"] > 4 * L0["engine_braking_wh"]
    assert Le["retarder_spin_wh"] > 0 and L0["retarder_spin_wh"] == 0
    assert Le["idle_hold_wh"] == 0  # the engine is free: dragged above idle, never held
    tr = trip("wvu_suburban", {"engine_braking": {}, "converter_overrun": {}}).trace
    ov = (tr["converter_regime"] == 3) & (tr["turbine_speed_rads"] > 1300 * RPM)
    assert ov.sum() > 500
    assert (tr.loc[ov, "engine_speed_rads"] / RPM).median() > 950  # dragged well above the ~700 rpm idle
    tr0 = trip("wvu_suburban", {"converter_overrun": {}}).trace
    quiet = tr0["engine_demand_nm"].rolling(150, min_periods=1).max() == 0  # no engine assist for 3 s
    ov0 = (tr0["converter_regime"] == 3) & (tr0["turbine_speed_rads"] > 1300 * RPM) & quiet
    assert ov0.sum() > 200
    assert (tr0.loc[ov0, "engine_speed_rads"] / RPM).median() < 730  # held at idle without engine_braking


def test_seed_numbers_wvu_suburban():
    """The seed's bus on its cycle: converter_overrun + engine_braking against the clean (ADVISOR-table) bus.
    Seed: lookup converter 36 Wh, physical 683 Wh; ~1.0 kWh/mi expected, ~1.5 measured."""
    L0 = trip("wvu_suburban").ledger
    L = trip("wvu_suburban", {"converter_overrun": {}, "engine_braking": {}}).ledger
    assert 15 < L0["converter_overrun_loss_wh"] < 120  # the seed's ADVISOR table: 36 Wh
    assert L["overrun_drag_wh"] > 2.5 * L0["overrun_drag_wh"]
    assert L["converter_overrun_loss_wh"] > 1.8 * L0["converter_overrun_loss_wh"]
    assert 1.0 <= L0["kwh_per_mile"] <= 1.25
    assert 1.3 <= L["kwh_per_mile"] <= 1.6
    assert L["fuel_g"] < L0["fuel_g"]  # fuel cut instead of fuelled zero torque


def test_charge_sustaining_keeps_the_pack_off_empty():
    u = nominal_unit().copy(soc_initial=0.25)
    res = simulate_trip(random_route(np.random.default_rng(1), "interstate", length_m=35000), u, seed=1)
    tr = res.trace
    assert (tr["hybrid_mode"] == 2).mean() > 0.3
    assert tr["battery_soc"].min() > 0.05 and res.ledger["shortfall_time_s"] == 0
    assert abs(energy_balance(res.ledger)["relative"]) < 0.005


def test_control_strategy_turns_the_engine_off():
    L = trip("udds_hdv", {"control_strategy": {}}).ledger
    assert L["engine_off_time_s"] > 100 and L["starter_wh"] > 0


# ---------------------------------------------------------------- units, routes, errors

def test_plant_imports_no_model_of_tcdiag():
    """Independence: tcdiag.plant imports from tcdiag only the CAN layer (capture), no shared helper either."""
    import ast

    pkg = REPO / "tcdiag" / "plant"
    got = set()
    for f in pkg.glob("*.py"):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("tcdiag"):
                got.add(node.module)
            elif isinstance(node, ast.ImportFrom) and node.level > 1:
                got.add("relative-up:" + str(node.module))
            elif isinstance(node, ast.Import):
                got |= {a.name for a in node.names if a.name.startswith("tcdiag")}
    assert got and all(m.startswith("tcdiag.capture.") for m in got), got


def test_draw_unit_varies_within_spread():
    rng = np.random.default_rng(0)
    units = [draw_unit(rng) for _ in range(200)]
    m = np.array([x.mass_kg for x in units])
    assert m.min() >= 12000 * 0.97 - 1e-6 and m.max() <= 12000 * 1.03 + 1e-6 and m.std() > 50
    assert all(0.1 <= x.standby_kw <= 0.4 for x in units)
    assert all(abs(x.idle_rpm - 700) <= 15 for x in units)
    assert len({x.name for x in units}) > 190
    d = units[0].as_dict()
    assert isinstance(d["gear_ratios"], list) and d["final_drive"] == 4.88


@pytest.mark.parametrize("kind", list(KINDS))
def test_random_routes(kind):
    c = random_route(np.random.default_rng(3), kind)
    assert isinstance(c, Cycle) and c.speed_mps.min() >= 0
    v = c.speed_mps
    stops = np.sum((v[1:] == 0) & (v[:-1] > 0))
    assert stops >= 1
    a = np.diff(v) / np.diff(c.time_s)
    assert a.max() < 1.2 and a.min() > -2.0  # a loaded bus
    lim = {"urban": 31, "suburban": 47, "rural": 57, "interstate": 64}[kind]
    assert v.max() / 0.44704 < lim


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="unknown effect"):
        simulate_trip(load_cycle("cbd_bus"), nominal_unit(), effects={"warp_drive": {}})
    with pytest.raises(ValueError, match="unknown parameter"):
        simulate_trip(load_cycle("cbd_bus"), nominal_unit(), effects={"payload_mass": {"lbs": 3}})
    with pytest.raises(ValueError, match="time_s must increase"):
        simulate_trip((np.array([0.0, 0.0]), np.array([1.0, 1.0])), nominal_unit())
    c = load_cycle("cbd_bus")
    r = simulate_trip((c.time_s[:200], c.speed_mps[:200]), nominal_unit(), seed=1)
    assert r.cycle.name == "custom" and r.duration_s == pytest.approx(199.0, abs=0.05)
    with pytest.raises(ValueError, match="no bundled cycle"):
        load_cycle("nope")
    with pytest.raises(ValueError, match="unknown route kind"):
        random_route(np.random.default_rng(0), "moon")
    assert set(EFFECTS) >= {"converter_overrun", "engine_braking", "accessory_load", "regen_limit", "rolling_resistance",
                            "payload_mass", "battery_resistance", "final_drive", "aero_drag", "road_grade",
                            "motor_degradation", "brake_drag", "hvac_ambient", "control_strategy"}


