"""The speed signal's own errors and the shifts, on trips built by hand (no simulation of the bus):
the lag of the logged speed is found and removed, a tyre's radius offset of the speed ratio is
removed within 3 % and kept beyond it, and observations near a logged gear change weigh nothing."""

import numpy as np
import pytest

from tcdiag.gap import diagnose as D
from tcdiag.gap.trips import Trip, advance_speed

DT = 0.1


def _trip(n=3000, gear=None, ratio=None, motor_rpm=None, v=None):
    t = np.arange(n + 1) * DT
    v = np.full(n + 1, 10.0) if v is None else v
    logged = {}
    if motor_rpm is not None:
        logged["motor_speed_rpm"] = motor_rpm
    if ratio is not None:
        logged["motor_speed_ratio"] = ratio
    return Trip(name="t", path="t", t=t, v=v, logged=logged, gear=gear, locked=None, state=np.zeros(n, np.int8),
                accel=np.diff(v) / DT, t0=0.0)


def test_the_ratio_offset_of_a_tyre_goes_and_an_axles_stays():
    n = 3000
    k = 100.0  # motor rpm per km/h
    for rel, kept in ((0.02, False), (-0.029, False), (0.05, True), (-0.04, True)):
        tr = _trip(n, ratio=np.full(n, k * (1 + rel)))
        sim = {c: np.zeros(n) for c in D.ALL_CHANNELS}
        sim["motor_speed_ratio"] = np.full(n, k)
        y = D.residual_obs(tr, sim, k)[:, D.ALL_CHANNELS.index("motor_speed_ratio")]
        if kept:
            assert np.nanmedian(y) == pytest.approx(rel * k, rel=1e-9), rel
        else:
            assert np.nanmax(np.abs(y)) < 1e-9, rel
    # the variation around the offset stays: only the per-trip offset is a tyre's
    wob = np.sin(np.arange(n) / 50.0)
    tr = _trip(n, ratio=k * 1.02 + wob)
    sim = {c: np.zeros(n) for c in D.ALL_CHANNELS}
    sim["motor_speed_ratio"] = np.full(n, k)
    y = D.residual_obs(tr, sim, k)[:, D.ALL_CHANNELS.index("motor_speed_ratio")]
    assert np.nanstd(y) == pytest.approx(np.std(wob), rel=0.05)


def test_the_tyres_offset_is_the_same_for_every_simulation_of_a_trip():
    """Read against the vehicle's gearing, the tyre's offset is one number per trip: two simulations
    a hair's breadth apart, with the logged offset at the bound, keep their difference. Read against
    each simulation's own ratio, the offset went for one and stayed for the other: a payload that
    moved the simulated motor speed 0.1 % turned a trip's objective from 22,400 to 8,400
    (independent plant seed 11 case 23), and the response map between two grid values reported a
    held-out shrink of 0.74 that the re-simulation gave as 0.41. An axle 2 % off is not a tyre
    then: its simulation keeps the whole difference from the vehicle's gearing."""
    n, k, c = 3000, 100.0, D.RATIO_CALIBRATION
    logged = k / (1 + c) * (1 + 1e-4)  # the logged offset just within the bound (3 % of the logged ratio)
    tr = _trip(n, ratio=np.full(n, logged))
    j = D.ALL_CHANNELS.index("motor_speed_ratio")
    med = []
    for sim_k in (k * 0.9995, k * 1.0005, k * 1.02):
        sim = {c_: np.zeros(n) for c_ in D.ALL_CHANNELS}
        sim["motor_speed_ratio"] = np.full(n, sim_k)
        med.append(float(np.nanmedian(D.residual_obs(tr, sim, k)[:, j])))
    assert med[0] == pytest.approx(k - k * 0.9995, rel=1e-6) and med[1] == pytest.approx(k - k * 1.0005, rel=1e-6), med
    assert med[2] == pytest.approx(-0.02 * k, rel=1e-6), med
    # read against each simulation's own ratio (the old way), the two close ones straddle the bound
    own = []
    for sim_k in (k * 0.9995, k * 1.0005):
        sim = {c_: np.zeros(n) for c_ in D.ALL_CHANNELS}
        sim["motor_speed_ratio"] = np.full(n, sim_k)
        own.append(float(np.nanmedian(D.residual_obs(tr, sim, sim_k)[:, j])))
    assert abs(own[0]) < 1e-9 and abs(own[1]) > 0.02 * k, own


def test_the_diagnosis_reads_the_tyre_against_the_vehicles_gearing():
    """_task passes the vehicle's gearing: nominal_ratio is what the model's motor speed gives."""
    from tcdiag.vehicle.params import load_vehicle

    veh = load_vehicle(None)
    d = veh.driveline
    want = d.final_drive * veh.motor.reduction / veh.body.wheel_radius_m * 60.0 / (2 * np.pi) / 3.6
    assert D.nominal_ratio(veh) == pytest.approx(want, rel=1e-12)
    assert D.nominal_ratio(veh.replace("driveline", final_drive=2 * d.final_drive)) == pytest.approx(2 * want)


def test_advance_speed_moves_the_speed_and_recomputes_the_ratio():
    n = 600
    v = np.concatenate([np.zeros(100), np.linspace(0, 15, 301), np.full(200, 15.0)])
    rpm = np.full(n, 1500.0)
    tr = _trip(n, v=v, motor_rpm=rpm, ratio=np.zeros(n))
    assert advance_speed(tr, 0.0) is tr
    a = advance_speed(tr, 0.3)
    assert np.array_equal(a.v[:-3], v[3:]) and (a.v[-3:] == v[-1]).all()
    assert np.allclose(a.accel, np.diff(a.v) / DT)
    vmid = 0.5 * (a.v[1:] + a.v[:-1]) * 3.6
    ok = vmid > 10.0
    assert np.allclose(a.logged["motor_speed_ratio"][ok], 1500.0 / vmid[ok]) and np.isnan(a.logged["motor_speed_ratio"][~ok]).all()
    assert "lags the motion by 0.30 s" in a.notes[-1] and tr.notes == []


def test_the_lag_of_the_speed_is_found(monkeypatch):
    """The logged torque leads the simulation driven by the logged speed by 0.4 s: found."""
    n = 3000
    rng = np.random.default_rng(3)
    base = np.convolve(rng.normal(0, 100, n + 50), np.ones(20) / 20, mode="same")[:n + 10]
    lag = 4
    tr = _trip(n, motor_rpm=np.full(n, 1500.0))
    tr.logged["motor_torque_nm"] = base[lag:lag + n]
    monkeypatch.setattr(D, "sim_channels", lambda trip, veh, items, formulation="physical": {
        **{c: np.zeros(n) for c in D.ALL_CHANNELS}, "motor_torque_nm": base[:n], "state": np.zeros(n)})
    assert D._speed_lag(tr, None) == pytest.approx(lag * DT)
    tr.logged["motor_torque_nm"] = base[:n]  # no lag: none found
    assert D._speed_lag(tr, None) == 0.0


def test_battery_power_weighs_less_where_the_motor_turns_fast():
    """Battery power's scale: √(1.5 kW² + (15 N·m · ω_m)²), ω_m the logged motor speed of the
    observation (a torque mismatch reaches the battery as power through the speed); the other
    channels keep their scales, and without a logged motor speed the power keeps 1.5 kW."""
    n = 1000
    rpm = np.repeat(np.linspace(0.0, 2400.0, 100), 10)  # one speed per 1-s observation
    tr = _trip(n, motor_rpm=rpm)
    tr.logged["battery_terminal_power_w"] = np.zeros(n)
    tr.logged["motor_torque_nm"] = np.zeros(n)
    w = D._weights([tr], [100])
    wm = np.linspace(0.0, 2400.0, 100) * np.pi / 30.0
    want = 1.0 / np.sqrt(D.OBJECTIVE["battery_terminal_power_w"] ** 2 + (D.POWER_VIA_TORQUE_NM * wm) ** 2)
    np.testing.assert_allclose(w[:, D.ALL_CHANNELS.index("battery_terminal_power_w")], want, rtol=1e-12)
    assert w[-1, D.ALL_CHANNELS.index("battery_terminal_power_w")] == pytest.approx(1 / np.hypot(1500.0, 15 * 2400 * np.pi / 30))
    assert (w[:, D.ALL_CHANNELS.index("motor_torque_nm")] == 1 / 15.0).all()
    tr2 = _trip(n)
    tr2.logged["battery_terminal_power_w"] = np.zeros(n)
    assert (D._weights([tr2], [100])[:, D.ALL_CHANNELS.index("battery_terminal_power_w")] == 1 / 1500.0).all()


def test_a_capture_without_eec3_takes_the_presets_friction_line(tmp_path):
    """An engine that sends no EEC3 (nominal friction percent torque, SPN 514): the logged engine
    is still followed, its net torque the indicated torque (EEC1) less the preset's friction line,
    as the analysis takes it (analysis.analyze.engine_net_torque), and the trip says so. Before,
    the engine was dropped and the model's controller decided where it drives (on a clean bus of
    the independent plant the objective was 4 times larger). The bundled fixture's engine has the
    preset's friction, so its EEC3 and the line agree within its 1 % quantization; a preset with
    another line moves the net torque by exactly the difference of the lines."""
    import dataclasses
    import lzma
    from pathlib import Path

    from tcdiag.gap.trips import load_trip
    from tcdiag.vehicle.params import load_vehicle

    fix = Path(__file__).resolve().parents[1] / "fixtures" / "candumps" / "wvu_suburban_baseline.log.xz"
    full = load_trip(fix)
    lines = [ln for ln in lzma.open(fix, "rt") if " 18FEDF00#" not in ln]  # EEC3 (PGN 65247, SA 0)
    assert len(lines) < sum(1 for _ in lzma.open(fix, "rt"))
    p = tmp_path / "no_eec3.log"
    p.write_text("".join(lines))
    veh = load_vehicle()
    tr = load_trip(p, vehicle=veh)
    assert tr.engine is not None and any("EEC3 SPN 514) not logged" in n for n in tr.notes), tr.notes
    ref = tr.engine["reference_torque_nm"]
    assert ref == full.engine["reference_torque_nm"]
    d = tr.engine["net_torque_nm"] - full.engine["net_torque_nm"]
    assert np.nanmax(np.abs(d)) < 0.02 * ref, np.nanmax(np.abs(d))
    e = veh.engine
    other = dataclasses.replace(veh, engine=dataclasses.replace(e, friction_a_nm=e.friction_a_nm + 30.0,
                                                                  friction_b_nm_per_rpm=e.friction_b_nm_per_rpm * 2))
    tr2 = load_trip(p, vehicle=other)
    w = tr.engine["speed_rpm"]
    np.testing.assert_allclose(tr.engine["net_torque_nm"] - tr2.engine["net_torque_nm"],
                               30.0 + e.friction_b_nm_per_rpm * w, rtol=1e-9, atol=1e-9)
    # without EEC1 (the indicated torque) there is no logged engine to follow
    lines = [ln for ln in lines if " 0CF00400#" not in ln]
    p.write_text("".join(lines))
    tr3 = load_trip(p, vehicle=veh)
    assert tr3.engine is None and any("EEC1) not logged" in n for n in tr3.notes), tr3.notes


def test_without_etc2_or_the_lockup_bit_the_simulation_follows_the_logged_speeds(tmp_path):
    """A capture without ETC2 (the current gear) or without ETC1 (the lockup bit): the gap's
    simulation follows what the logged speeds say, not the preset's schedule. The gear is the one
    ETC1's input/output shaft speed ratio matches (held through a shift), lockup is where the engine
    turns with the turbine. Checked against the capture's own ETC2 and ETC1 on a vehicle whose shift
    schedule is not the bus's (upshifts 4 mph later), where the schedule would be wrong between
    shift points; outside 1.5 s of a logged gear change (what the objective leaves out, step 2c)
    the gear is the logged one."""
    import dataclasses
    import lzma
    from pathlib import Path

    from tcdiag.gap.trips import load_trip
    from tcdiag.vehicle.params import load_vehicle

    fix = Path(__file__).resolve().parents[1] / "fixtures" / "candumps" / "udds_hdv_overrun_braking.log.xz"
    veh = load_vehicle()
    d = veh.driveline
    other = dataclasses.replace(veh, driveline=dataclasses.replace(
        d, upshift_mph=tuple(u + 4.0 for u in d.upshift_mph), downshift_mph=tuple(x + 4.0 for x in d.downshift_mph)))
    full = load_trip(fix, vehicle=other)
    lines = list(lzma.open(fix, "rt"))
    (tmp_path / "no_etc2.log").write_text("".join(ln for ln in lines if " 18F00503#" not in ln))  # ETC2, SA 3
    (tmp_path / "no_etc1.log").write_text("".join(ln for ln in lines if " 0CF00203#" not in ln))  # ETC1, SA 3
    g0 = np.nan_to_num(full.gear)
    moving = full.v[:-1] > 1.0
    ch = np.flatnonzero(np.diff(g0) != 0)
    far = np.min(np.abs(np.arange(g0.size)[:, None] - ch[None, :]), axis=1) * np.median(np.diff(full.t)) > 1.5
    sel = moving & far
    tr = load_trip(tmp_path / "no_etc2.log", vehicle=other)
    assert any("input/output shaft speed ratio" in n for n in tr.notes), tr.notes
    assert np.mean(np.round(tr.gear[sel]) == g0[sel]) > 0.999
    assert (np.round(tr.gear[moving]) != g0[moving]).mean() < 0.03  # the rest: within a shift
    # what the schedule alone would have given (the simulation before): wrong in a good part of it
    from tcdiag.analysis.analyze import _schmitt_gear
    from tcdiag.units import MPH
    sched = _schmitt_gear(full.v[:-1] / MPH, other)
    assert (sched[sel] != g0[sel]).mean() > 0.05
    tr1 = load_trip(tmp_path / "no_etc1.log", vehicle=other)
    assert any("locks where the engine turns with the turbine" in n for n in tr1.notes), tr1.notes
    l0 = np.nan_to_num(full.locked) > 0.5
    l1 = np.nan_to_num(tr1.locked) > 0.5
    assert l0.mean() > 0.2 and np.mean(l0 == l1) > 0.99
    np.testing.assert_array_equal(tr1.gear, full.gear)  # ETC2 is there


def test_the_engine_driving_through_the_unlocked_converter_weighs_nothing_outside_the_form_fit():
    n = 1000  # 100 s: 100 observations
    v = np.full(n + 1, 8.0)
    v[:101] = 0.0   # a stop for the first 10 s (the engine holds the converter's stall torque there)
    net = np.full(n, 10.0)
    net[0:100] = 60.0    # at the stop: not marked
    net[200:300] = 150.0  # driving, unlocked: marked
    net[400:500] = 150.0  # driving, locked: not marked
    net[600:700] = 35.0   # below 40 N·m: not delivering
    net[800:850] = np.nan  # not logged: not marked
    locked = np.zeros(n)
    locked[400:500] = 1.0
    tr = _trip(n, v=v)
    tr.logged["battery_terminal_power_w"] = np.zeros(n)
    tr.engine = {"speed_rpm": np.full(n, 1200.0), "net_torque_nm": net, "reference_torque_nm": 1000.0}
    tr.locked = locked
    m = D._converter_drive(tr, 100)
    want = np.zeros(100, bool)
    want[20:30] = True
    assert (m == want).all()
    j = D.ALL_CHANNELS.index("battery_terminal_power_w")
    w, wf = D._weights([tr], [100]), D._weights([tr], [100], form=True)
    assert (w[m, j] == D.DRIVE_WEIGHT / 1500.0).all() and (w[~m, j] == 1 / 1500.0).all()
    assert (wf[:, j] == 1 / 1500.0).all()  # the form fit reads the converter's capacity there
    tr.engine = None
    assert not D._converter_drive(tr, 100).any()


def test_the_form_fit_reads_the_converters_drive(monkeypatch):
    """`gap calibrate`'s joint fit (the type's model form, on a district or on the bus itself) keeps
    the observations the diagnosis leaves out: a parameter whose only evidence lies where the engine
    drives through the unlocked converter is found there (the converter's capacity is read so)."""
    from tcdiag.gap.calibrate import fit_joint
    from tcdiag.vehicle.params import load_vehicle

    n = 1000
    v = np.full(n + 1, 8.0)
    net = np.full(n, 10.0)
    net[200:500] = 150.0  # 30 s of the engine driving through the unlocked converter
    tr = _trip(n, v=v)
    tr.logged["battery_terminal_power_w"] = np.zeros(n)
    tr.engine = {"speed_rpm": np.full(n, 1200.0), "net_torque_nm": net, "reference_torque_nm": 1000.0}
    tr.locked = np.zeros(n)
    drive = D._converter_drive(tr, 100)
    assert drive.sum() == 30
    rng = np.random.default_rng(3)
    noise = rng.normal(0.0, 200.0, 100)

    def run_tasks(tasks, workers):
        out = []
        for ti, items in tasks:
            kw = dict((nm, val) for nm, val in items).get("accessory_load", 0.0)
            R = np.full((100, len(D.ALL_CHANNELS)), np.nan)
            R[:, D.ALL_CHANNELS.index("battery_terminal_power_w")] = np.where(drive, 1000.0 * (4.0 - kw), 0.0) + noise
            out.append((ti, items, (R, None), None))
        return out

    monkeypatch.setattr(D, "_run_tasks", run_tasks)
    got = fit_joint([tr], load_vehicle(None), ["accessory_load"], workers=1, align=False)
    assert got["accessory_load"] == pytest.approx(4.0, abs=0.2)


def test_the_joint_fit_holds_each_set_on_the_same_simulations(monkeypatch):
    """fit_joint(..., holds=[...]): one fit per set of held names on one set of simulations (the
    form on the bus reads the pack's level free and held so): a held name stays at the vehicle's
    value, the others are fitted as alone; without holds, one dict as always."""
    from tcdiag.gap.calibrate import fit_joint
    from tcdiag.vehicle.params import load_vehicle

    n = 600
    tr = _trip(n, v=np.full(n + 1, 8.0))
    tr.logged["battery_terminal_power_w"] = np.zeros(n)
    calls = []

    def run_tasks(tasks, workers):
        calls.append(len(tasks))
        out = []
        for ti, items in tasks:
            it = dict((nm, val) for nm, val in items)
            R = np.full((60, len(D.ALL_CHANNELS)), np.nan)
            j = D.ALL_CHANNELS.index("battery_terminal_power_w")
            R[:30, j] = 1000.0 * (3.0 - it.get("accessory_load", 0.0))  # the load's evidence
            R[30:, j] = 2.0 * (2500.0 - it.get("payload_mass", 0.0))   # the payload's, elsewhere
            out.append((ti, items, (R, None), None))
        return out

    monkeypatch.setattr(D, "_run_tasks", run_tasks)
    veh = load_vehicle(None)
    one = fit_joint([tr], veh, ["accessory_load", "payload_mass"], workers=1, align=False)
    free, held = fit_joint([tr], veh, ["accessory_load", "payload_mass"], workers=1, align=False,
                           holds=[(), ("payload_mass",)])
    assert calls[0] == calls[1]  # the same simulations for both fits
    assert free == one
    assert one["accessory_load"] == pytest.approx(3.0, abs=0.2) and one["payload_mass"] == pytest.approx(2500, abs=150)
    assert held["payload_mass"] == 0.0
    assert held["accessory_load"] == pytest.approx(one["accessory_load"])


def test_a_simulation_task_reads_the_tyre_against_the_vehicles_gearing(monkeypatch):
    """What the diagnosis runs (_task) passes the vehicle's gearing to residual_obs: a simulation
    whose ratio is 0.05 % off the gearing keeps that difference, where the logged offset sits just
    within the bound of it and just beyond the bound of the simulation's own ratio."""
    from tcdiag.vehicle.params import load_vehicle

    veh = load_vehicle(None)
    n, k, c = 3000, D.nominal_ratio(veh), D.RATIO_CALIBRATION
    tr = _trip(n, ratio=np.full(n, k / (1 + c) * (1 + 1e-4)))
    sim = {c_: np.zeros(n) for c_ in D.ALL_CHANNELS}
    sim["motor_speed_ratio"] = np.full(n, k * 1.0005)
    monkeypatch.setattr(D, "sim_channels", lambda *a, **kw: sim)
    monkeypatch.setitem(D._CTX, "trips", [tr])
    monkeypatch.setitem(D._CTX, "vehicle", veh)
    monkeypatch.setitem(D._CTX, "formulation", "physical")
    _, _, (R, _), err = D._task((0, ()))
    assert err is None
    assert np.nanmedian(R[:, D.ALL_CHANNELS.index("motor_speed_ratio")]) == pytest.approx(-0.0005 * k, rel=1e-6)
