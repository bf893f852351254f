"""Plant B (tcdiag.plantb): capture decodes, ledger closes, effects act in the right direction,
determinism and input errors. Independent references: cantools per-frame decode, energy
conservation, the effect's own parameter (kW x time)."""

from __future__ import annotations

import json
import math

import cantools
import numpy as np
import pytest

from tcdiag.plantb import (EFFECTS, Cycle, ambient_at_hour, cycle_names, draw_effect_params, draw_unit, load_cycle,
                           nominal_unit, random_route, simulate_trip, write_trip)

DBC = "tcdiag/data/dbc/"


def _cycle():
    return load_cycle("cbd_bus")


@pytest.fixture(scope="module")
def clean():
    return simulate_trip(_cycle(), nominal_unit(), None, seed=1)


def _miles(r):
    return r.info["distance_m"] / 1609.344


def _read_log(path):
    rows = []
    for line in open(path):
        ts, ch, frame = line.split()
        fid, data = frame.split("#")
        rows.append((float(ts[1:-1]), ch, int(fid, 16), bytes.fromhex(data)))
    return rows


# ----------------------------------------------------------------------------------------------- 1
def test_capture_decodes_and_follows_trace(tmp_path, clean):
    from tcdiag.gap.trips import load_trip
    p = tmp_path / "bus7.log"
    info = write_trip(clean, p, seed=5, grade_signals=True, sensor_noise=0.0)
    assert (tmp_path / "bus7.truth.json").is_file()
    truth = json.loads((tmp_path / "bus7.truth.json").read_text())
    assert truth["seed"] == 5 and "ledger_j" in truth
    tr = load_trip(p)
    t = np.asarray(tr.t, float)
    t = t - t[0] if t[0] > 1e6 else t
    v_trace = np.interp(t, clean.trace.time_s, clean.trace.speed)
    v_log = np.asarray(tr.v, float)
    ok = np.isfinite(v_log)
    assert ok.mean() > 0.95
    assert np.sqrt(np.mean((v_log[ok] - v_trace[ok]) ** 2)) < 0.15
    assert abs(np.nanmax(v_log) - clean.trace.speed.max()) < 0.2

    j1939 = cantools.database.load_file(DBC + "j1939_bus.dbc")
    enova = cantools.database.load_file(DBC + "enova_hybrid.dbc")
    rows = _read_log(p)
    start = 1759993200.0  # 2025-10-09T07:00:00Z
    tr_t = clean.trace.time_s.to_numpy()

    def at(col, ts):
        return np.interp(ts, tr_t, clean.trace[col].to_numpy())

    by = {}
    for ts, ch, fid, data in rows:
        by.setdefault(fid, []).append((ts - start, ch, data))
    # EEC1 engine speed
    eec1 = j1939.get_message_by_name("EEC1")
    n_ok = 0
    for ts, ch, data in by[eec1.frame_id][200::1500]:
        d = eec1.decode(data, decode_choices=False)
        assert ch == "can0"
        assert abs(d["engine_speed_rpm"] - at("engine_speed_rpm", ts)) < 2.0
        n_ok += 1
    assert n_ok > 5
    # MOTOR_STATUS torque (+ drives) and BATTERY_STATUS current (+ discharges), SOC
    ms = enova.get_message_by_name("MOTOR_STATUS")
    bs = enova.get_message_by_name("BATTERY_STATUS")
    for ts, ch, data in by[ms.frame_id][50::997]:
        d = ms.decode(data, decode_choices=False)
        assert ch == "can1"
        assert abs(d["motor_torque_nm"] - at("motor_torque_nm", ts)) < 25.0
        assert abs(d["motor_speed_rpm"] - at("motor_speed_rpm", ts)) < 15.0
    signs = []
    for ts, ch, data in by[bs.frame_id][20::37]:
        d = bs.decode(data, decode_choices=False)
        i_tr = at("battery_current_a", ts)
        assert abs(d["battery_current_a"] - i_tr) < 0.06 * abs(i_tr) + 3.0
        assert abs(d["battery_soc_pct"] - 100 * at("battery_soc", ts)) < 0.6
        assert abs(d["battery_voltage_v"] - at("battery_voltage_v", ts)) < 2.0
        tq = at("motor_torque_nm", ts)
        if abs(tq) > 150:
            signs.append(np.sign(d["battery_current_a"]) == np.sign(tq))
    assert len(signs) > 3 and np.mean(signs) > 0.9
    # ETC2 gear
    etc2 = j1939.get_message_by_name("ETC2")
    tr_gear = clean.trace.gear.to_numpy()
    good = 0
    frames = by[etc2.frame_id][30:]
    for ts, ch, data in frames:
        d = etc2.decode(data, decode_choices=False)
        i = max(0, np.searchsorted(tr_t, ts, "right") - 1)
        good += d["gear_current"] == tr_gear[i]
    assert good / len(frames) > 0.97
    # EC1 by BAM: TP.CM announcing PGN 65251, 40 bytes, then TP.DT packets
    cm = [r for r in rows if r[2] & 0x00FFFF00 == 0x00ECFF00]
    dt_ = [r for r in rows if r[2] & 0x00FFFF00 == 0x00EBFF00]
    assert cm and cm[0][3][0] == 32 and cm[0][3][1] == 40 and cm[0][3][5:8] == bytes([0xE3, 0xFE, 0x00])
    body = b"".join(r[3][1:] for r in dt_[:6])
    assert int.from_bytes(body[19:21], "little") == 1100
    # AMB at 1 s, VDS/SSI present with grade_signals
    amb = j1939.get_message_by_name("AMB")
    ta = np.array([r[0] for r in by[amb.frame_id]])
    assert abs(np.median(np.diff(ta)) - 1.0) < 0.01
    assert j1939.get_message_by_name("SSI").frame_id in by and j1939.get_message_by_name("VDS").frame_id in by
    # cycle times of the always-present messages
    for name, period in (("EEC1", 0.01), ("ETC1", 0.01), ("CCVS1", 0.1), ("ETC2", 0.1)):
        m = j1939.get_message_by_name(name)
        tt = np.array([r[0] for r in by[m.frame_id]])
        assert abs(np.median(np.diff(tt)) - period) < 0.002 * period + 5e-4
    assert info["frames"] == len(rows)


def test_no_grade_signals_and_compressed(tmp_path, clean):
    p = tmp_path / "b.log.gz"
    write_trip(clean, p, seed=2)
    import gzip
    text = gzip.open(p, "rt").read()
    assert "18FEE81C#" not in text and "18F013E2#" not in text
    assert "0CF00400#" in text and "220#" in text


# ----------------------------------------------------------------------------------------------- 2
@pytest.mark.parametrize("effects", [None, {"converter_overrun": {}, "engine_braking": {}},
                                     {"road_grade": {}, "payload_mass": {}, "regen_limit": {}},
                                     {"clutch_slip": {}, "hvac_ambient": {}, "battery_resistance": {}, "brake_drag": {}}])
def test_ledger_closes(effects):
    r = simulate_trip(_cycle(), draw_unit(np.random.default_rng(4)), effects, seed=3)
    L = r.ledger
    assert abs(L["closure_residual"]) < 0.005 * L["traction_energy"]
    # battery: chemical = terminal + internal; terminal = motor electric + accessories
    assert L["battery_chemical"] == pytest.approx(L["battery_terminal"] + L["battery_internal_loss"], rel=1e-9)
    assert L["battery_terminal"] == pytest.approx(L["motor_electric"] + L["accessories_electric"], rel=1e-6)
    assert L["motor_losses"] > 0 and L["converter_loss"] > 0 and L["battery_internal_loss"] > 0
    # cycle followed
    assert r.info["speed_rms_err_m_s"] < 0.4


# ----------------------------------------------------------------------------------------------- 3
def _run(effects, cycle=None):
    return simulate_trip(cycle or _cycle(), nominal_unit(), effects, seed=1)


def test_accessory_load_adds_kw_times_time(clean):
    r = _run({"accessory_load": {"kw": 4.0}})
    d = r.ledger["battery_chemical"] - clean.ledger["battery_chemical"]
    expect = 4000.0 * r.info["duration_s"]
    assert d == pytest.approx(expect, rel=0.08)


def test_payload_rolling_aero_drag_raise_energy(clean):
    base_tr = clean.ledger["traction_energy"]
    base_b = clean.ledger["battery_chemical"]
    for eff in ({"payload_mass": {}}, {"rolling_resistance": {}}, {"aero_drag": {}}, {"brake_drag": {}},
                {"motor_degradation": {}}, {"battery_resistance": {}}, {"hvac_ambient": {}}):
        r = _run(eff)
        assert r.ledger["battery_chemical"] > base_b * 1.01, eff
    assert _run({"payload_mass": {}}).ledger["traction_energy"] > base_tr * 1.08
    assert _run({"motor_degradation": {}}).ledger["motor_losses"] > 1.6 * clean.ledger["motor_losses"]
    assert _run({"battery_resistance": {}}).ledger["battery_internal_loss"] > 1.7 * clean.ledger["battery_internal_loss"]
    assert _run({"brake_drag": {"force_n": 800.0}}).ledger["brake_drag"] == pytest.approx(800.0 * clean.info["distance_m"], rel=0.05)
    h = _run({"hvac_ambient": {"ambient_c": 36.0}})
    assert h.ledger["hvac_electric"] > 0 and clean.ledger["hvac_electric"] == 0
    assert h.trace.ambient_c.iloc[0] == 36.0


def test_converter_overrun_and_engine_braking():
    cyc = load_cycle("wvu_suburban")
    c0 = _run(None, cyc)
    c1 = _run({"converter_overrun": {}}, cyc)
    c2 = _run({"converter_overrun": {}, "engine_braking": {}}, cyc)
    e1 = _run({"engine_braking": {"retarder_spin_nm": 20.0}}, cyc)

    def ov_loss(r):
        tr = r.trace
        m = (tr.converter_regime == 3) & (tr.lockup == 0) & (tr.speed > 0.5)
        return float((tr.converter_loss_w[m]).sum() * 0.05), m
    l0, m0 = ov_loss(c0)
    l1, m1 = ov_loss(c1)
    assert l1 > 3.0 * l0
    # clean overrun converter torque stays small near idle (ADVISOR coast table)
    idle = m0 & (c0.trace.engine_speed_rpm < 760)
    assert c0.trace.turbine_torque_nm[idle].abs().quantile(0.95) < 21.0
    # engine braking: the overrunning converter pulls the engine above idle
    _, m2 = ov_loss(c2)
    assert c2.trace.engine_speed_rpm[m2].quantile(0.9) > c1.trace.engine_speed_rpm[m1].quantile(0.9) + 80
    assert c2.ledger["engine_braking"] > 3 * c1.ledger["engine_braking"]
    assert e1.ledger["retarder_spin_loss"] > 0 and c0.ledger["retarder_spin_loss"] == 0
    assert e1.ledger["battery_chemical"] > c0.ledger["battery_chemical"] * 1.05


def test_regen_limit_caps_power(clean):
    r = _run({"regen_limit": {"kw": 20.0}})
    tr = r.trace
    p_el = tr.motor_torque_nm * tr.motor_speed_rpm * math.pi / 30 + tr.motor_loss_w
    assert p_el.min() > -20e3 * 1.01
    tr0 = clean.trace
    p0 = tr0.motor_torque_nm * tr0.motor_speed_rpm * math.pi / 30 + tr0.motor_loss_w
    assert p0.min() < -40e3
    assert r.ledger["regen_electric"] < clean.ledger["regen_electric"]
    assert r.ledger["friction_brakes"] > clean.ledger["friction_brakes"]


def test_final_drive_grade_clutch(clean):
    fd = _run({"final_drive": {"ratio": 5.57}})
    assert fd.trace.motor_speed_rpm.max() > clean.trace.motor_speed_rpm.max() * 1.1
    g = _run({"road_grade": {"amplitude_pct": 5.0}})
    assert g.trace.grade.abs().max() > 0.035 and clean.trace.grade.abs().max() == 0
    # gravity work = m g (altitude change), and hills cost energy (regen and motor losses)
    dh = g.trace.altitude_m.iloc[-1] - g.trace.altitude_m.iloc[0]
    assert g.ledger["grade_potential"] == pytest.approx(g.info["mass_kg"] * 9.80665 * dh, abs=0.003 * g.ledger["traction_energy"])
    assert g.ledger["battery_chemical"] > clean.ledger["battery_chemical"]
    cs = _run({"clutch_slip": {"slip_pct": 4.0}}, load_cycle("wvu_suburban"))
    assert cs.ledger["clutch_slip_loss"] > 0
    drive = (cs.trace.turbine_torque_nm > 150) & (cs.trace.lockup == 0) & (cs.trace.shift_in_process == 0) & (cs.trace.speed > 2)
    ratio = cs.trace.turbine_speed_rpm[drive] / cs.trace.output_speed_rpm[drive]
    nominal = np.array(nominal_unit().gear_ratios)[cs.trace.gear[drive].to_numpy() - 1]
    assert np.median(ratio / nominal) == pytest.approx(1.04, abs=0.005)


# ----------------------------------------------------------------------------------------------- 4
def test_deterministic_and_errors(clean):
    r = simulate_trip(_cycle(), nominal_unit(), None, seed=1)
    assert r.trace.equals(clean.trace) and r.ledger == clean.ledger
    with pytest.raises(ValueError, match="known effects"):
        simulate_trip(_cycle(), nominal_unit(), {"warp_drive": {}})
    with pytest.raises(ValueError, match="no parameter"):
        simulate_trip(_cycle(), nominal_unit(), {"payload_mass": {"tons": 3}})
    with pytest.raises(ValueError):
        simulate_trip(_cycle(), nominal_unit(), {"payload_mass": {"kg": "lots"}})
    with pytest.raises(ValueError):
        load_cycle("nope")


def test_api_helpers():
    rng = np.random.default_rng(0)
    for name, spec in EFFECTS.items():
        p = draw_effect_params(rng, name)
        assert set(p) == set(spec)
        for k, (d, lo, hi, _u) in spec.items():
            assert lo <= p[k] <= hi and lo <= d <= hi
    assert ambient_at_hour(30, 15) == pytest.approx(30) and ambient_at_hour(30, 6) == pytest.approx(20)
    assert ambient_at_hour(30, 10) < 30 and ambient_at_hour(30, 22) > 20
    u1, u2 = draw_unit(np.random.default_rng(1)), draw_unit(np.random.default_rng(2))
    assert u1 != u2 and abs(u1.mass_kg / nominal_unit().mass_kg - 1) < 0.1 and "mass_kg" in u1.as_dict()
    assert "wvu_suburban" in cycle_names()
    for kind in ("urban", "suburban", "rural", "interstate"):
        c = random_route(np.random.default_rng(7), kind)
        assert isinstance(c, Cycle) and 600 <= c.t[-1] <= 1900 and c.v.max() < 30
        assert (c.v == 0).sum() > 20
