"""The bus model: energy conservation, cycle following, where overrun appears, synth round trip."""

import json
from pathlib import Path

import numpy as np
import pytest

from tcdiag.capture import read_capture
from tcdiag.decode import Decoder, load_dbcs
from tcdiag.errors import TcdiagError
from tcdiag.vehicle.effects import EFFECTS, parse_effect
from tcdiag.vehicle.model import simulate, simulate_trace
from tcdiag.vehicle.params import VehicleConfigError, load_vehicle
from tcdiag.synth.capture import synth_capture

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "candumps"
ALL = ["converter_overrun", "engine_braking", "accessory_load", "regen_limit", "rolling_resistance",
       "payload_mass", "battery_resistance", "final_drive"]


@pytest.mark.parametrize("cycle", ["wvu_suburban", "udds_hdv", "cbd_bus"])
@pytest.mark.parametrize("effects", [[], ["converter_overrun"], ["converter_overrun", "engine_braking"], ALL])
@pytest.mark.parametrize("formulation", ["physical", "seed"])
def test_ledger_closes(cycle, effects, formulation):
    L = simulate(cycle, effects=effects, formulation=formulation).ledger
    src = sum(L["sources"].values())
    sink = sum(L["sinks"].values())
    assert abs(sink - src) <= 0.005 * src, (sink, src)
    assert all(v >= -1e-6 for k, v in L["sinks"].items() if k not in ("kinetic_energy_change_wh", "grade_wh")), L["sinks"]
    # rest to rest: the kinetic energy change is (close to) zero
    assert abs(L["sinks"]["kinetic_energy_change_wh"]) < 0.01 * src


@pytest.mark.parametrize("cycle", ["wvu_suburban", "udds_hdv", "wvu_city", "bus_route"])
def test_cycle_following(cycle):
    for eff in ([], ["converter_overrun", "engine_braking"]):
        L = simulate(cycle, effects=eff).ledger
        assert L["cycle_following_rms_mph"] < 0.5, L["cycle_following_rms_mph"]


def test_falls_behind_only_where_the_powertrain_is_at_its_limit():
    # the New York bus cycle asks for launches this bus cannot make: it lags there, then catches up
    r = simulate("new_york_bus")
    tr = r.trace
    lag = (tr.cycle_speed_kph - tr.vehicle_speed_kph) / 1.609344
    assert lag.min() > -1e-9  # never ahead of the trace
    assert lag.max() > 1.0 and r.ledger["shortfall_time_s"] > 0
    assert abs(lag.iloc[-1]) < 1e-9
    # a lag only starts while the trace accelerates
    starts = np.flatnonzero((lag.to_numpy()[1:] > 1e-6) & (lag.to_numpy()[:-1] <= 1e-6)) + 1
    acc = np.gradient(tr.cycle_speed_kph.to_numpy(), tr.time_s.to_numpy())
    assert (acc[starts] > 0).all()


def test_overrun_appears_in_motor_launches_in_low_gears_at_idle():
    r = simulate("wvu_suburban", effects=["converter_overrun"])
    tr = r.trace
    idle = 700.0
    # motor-driven launches in 1st and 2nd with the engine not commanded (accelerator released)
    launch = (tr.motor_torque_nm > 0) & (tr.gear_current <= 2) & (tr.accelerator_pedal_pct == 0) & (tr.vehicle_speed_kph > 1)
    fast_turbine = launch & (tr.trans_input_speed_rpm > idle * 1.02)
    assert fast_turbine.sum() > 200
    assert (tr.state_code[fast_turbine] == 3).mean() > 0.99
    # there the engine sits at idle (this run pins it: engine_braking is off) and the turbine overruns it
    assert np.allclose(tr.engine_speed_rpm[fast_turbine], idle)
    # with engine braking the converter drags the impeller above idle
    eb = simulate("wvu_suburban", effects=["converter_overrun", "engine_braking"]).trace
    over = eb.state_code == 3
    pulled = over & (eb.engine_speed_rpm > idle + 1)
    assert pulled.sum() > 100
    assert (eb.engine_speed_rpm[over] < eb.trans_input_speed_rpm[over]).all()
    # there the fuel-cut engine's friction balances the converter: τ_i = −(60 + 0.03 rpm)
    fric = 60.0 + 0.03 * eb.engine_speed_rpm[pulled]
    np.testing.assert_allclose(-eb.impeller_torque_nm[pulled], fric, rtol=1e-6)
    # never overrun while locked, never overrun standing still
    assert not ((tr.tc_lockup_engaged == 1) & (tr.state_code == 3)).any()
    assert not ((tr.vehicle_speed_kph < 0.1) & (tr.state_code == 3)).any()


def test_physics_converter_costs_the_motor_more_in_overrun():
    base = simulate("wvu_suburban").ledger
    phys = simulate("wvu_suburban", effects=["converter_overrun"]).ledger
    both = simulate("wvu_suburban", effects=["converter_overrun", "engine_braking"]).ledger
    assert phys["by_state"]["regime-3"]["converter_loss_wh"] > 3 * base["by_state"]["regime-3"]["converter_loss_wh"]
    assert phys["battery_cell_kwh"] > base["battery_cell_kwh"]
    assert both["battery_cell_kwh"] > phys["battery_cell_kwh"]
    # realism, not targets: near 1.0 kWh/mi with the lookup, rising toward the 1.5 seen in service
    assert 0.8 < base["kwh_per_mile"] < 1.3
    assert both["kwh_per_mile"] > base["kwh_per_mile"] + 0.2
    # engine braking and slip are separate sinks
    assert both["sinks"]["engine_braking_wh"] > 0 and both["sinks"]["converter_loss_wh"] > 0


def test_the_overrun_converters_scale_scales_its_torques_and_loss():
    """converter_overrun:scale=s is a converter s times the seed's in capacity in overrun: at the
    same speeds (the engine pinned at idle: engine braking off) every overrun torque, and so the
    slip loss, is s times the scale-1 run's; the drive is untouched; energy still closes."""
    one = simulate("wvu_suburban", effects=["converter_overrun"])
    half = simulate("wvu_suburban", effects=["converter_overrun:scale=0.5"])
    t1, th = one.trace, half.trace
    # where both overrun at the same speeds (the control's split may differ elsewhere: the pack's state)
    over = ((t1.state_code == 3) & (th.state_code == 3)).to_numpy().copy()
    over &= np.isclose(t1.trans_input_speed_rpm, th.trans_input_speed_rpm) & np.isclose(t1.engine_speed_rpm, th.engine_speed_rpm)
    assert over.sum() > 0.9 * (t1.state_code == 3).sum() > 200
    np.testing.assert_allclose(th.impeller_torque_nm[over], 0.5 * t1.impeller_torque_nm[over], rtol=1e-9, atol=1e-9)
    drive = ((t1.state_code == 1) & (th.state_code == 1)).to_numpy().copy()
    drive &= np.isclose(t1.trans_input_speed_rpm, th.trans_input_speed_rpm) & np.isclose(t1.engine_speed_rpm, th.engine_speed_rpm)
    np.testing.assert_allclose(th.impeller_torque_nm[drive], t1.impeller_torque_nm[drive], rtol=1e-9)
    l1, lh = one.ledger, half.ledger
    r1 = l1["by_state"]["regime-3"]["converter_loss_wh"]
    # about half (the samples where the two runs' states part carry the rest: 0.56 measured)
    assert 0.45 * r1 < lh["by_state"]["regime-3"]["converter_loss_wh"] < 0.65 * r1
    base = simulate("wvu_suburban").ledger["battery_cell_kwh"]
    assert base < lh["battery_cell_kwh"] < l1["battery_cell_kwh"]
    assert abs(lh["closure_error_pct"]) < 0.5
    with pytest.raises(TcdiagError, match="scale must be a positive number"):
        simulate("wvu_suburban", effects=["converter_overrun:scale=-1"])
    with pytest.raises(TcdiagError, match="needs the physical formulation"):
        simulate("wvu_suburban", effects=["converter_overrun:scale=0.5"], formulation="seed")


def test_every_effect_changes_the_run():
    base = simulate("udds_hdv").ledger
    for name in EFFECTS:
        L = simulate("udds_hdv", effects=[name], ambient_c=32.0 if name == "hvac_ambient" else None).ledger
        assert L["battery_cell_kwh"] != pytest.approx(base["battery_cell_kwh"], rel=1e-6) or L["fuel_gal"] != pytest.approx(base["fuel_gal"], rel=1e-6), name
    heavy = simulate("udds_hdv", effects=["payload_mass:kg=4000"]).ledger
    assert heavy["battery_cell_kwh"] > simulate("udds_hdv", effects=["payload_mass:kg=1000"]).ledger["battery_cell_kwh"]


def test_effect_and_preset_errors(tmp_path):
    with pytest.raises(TcdiagError, match="unknown effect"):
        parse_effect("warp_drive")
    with pytest.raises(TcdiagError, match="key=value"):
        parse_effect("payload_mass:3000")
    with pytest.raises(TcdiagError, match="unknown vehicle"):
        load_vehicle("no_such_bus")
    bad = tmp_path / "v.toml"
    text = (Path(__file__).resolve().parents[1] / "tcdiag/data/vehicles/ic_bus_phev.toml").read_text()
    bad.write_text(text.replace("mass_kg = 12000.0", "mass_kg = -5.0"))
    with pytest.raises(VehicleConfigError, match="mass_kg"):
        load_vehicle(bad)
    # the pack's RC branch: a share of the resistance in [0, 0.9] and a time constant above zero
    for line, field in (("polarization_share = 1.5", "polarization_share"), ("polarization_share = -0.1", "polarization_share"),
                        ("polarization_tau_s = 0.0", "polarization_tau_s")):
        bad.write_text(text.replace("resistance_ohm = 0.10", "resistance_ohm = 0.10\n" + line))
        with pytest.raises(VehicleConfigError, match=field):
            load_vehicle(bad)
    ok = tmp_path / "rc.toml"
    ok.write_text(text.replace("resistance_ohm = 0.10", "resistance_ohm = 0.10\npolarization_share = 0.4"))
    assert load_vehicle(ok).battery.polarization_share == 0.4


def test_synth_decode_round_trip_within_quantization(tmp_path):
    res = synth_capture("cbd_bus", tmp_path / "cbd.log", seed=5, jitter_ms=0.0, drop_rate=0.0, noise={})
    truth = json.loads((tmp_path / "cbd.truth.json").read_text())
    assert truth["cycle"] == "cbd_bus" and truth["district"] == "demo-district" and truth["ledger"]["distance_mi"] > 0
    fr = read_capture(tmp_path / "cbd.log")
    assert len(fr) == res["frames"]
    out = Decoder().decode(fr)
    tr = res["result"].trace
    t0 = truth["start_epoch_s"]
    dbcs = load_dbcs()
    for sig, name in [("engine_speed_rpm", "EEC1"), ("trans_input_speed_rpm", "ETC1"), ("motor_torque_nm", "MOTOR_STATUS"),
                      ("vehicle_speed_kph", "CCVS1"), ("battery_current_a", "BATTERY_STATUS"), ("gear_current", "ETC2")]:
        s = out.signals[sig]
        q = [x for x in dbcs.by_name(name).signals if x.name == sig][0].scale
        want = np.interp(s.timestamp_s - t0, tr.time_s, tr[sig])
        ok = np.isfinite(s.value)
        err = np.abs(s.value[ok] - want[ok])
        # timestamps are written to the microsecond and read back as epoch doubles (ulp 0.24 µs)
        slope = np.max(np.abs(np.diff(tr[sig]) / np.diff(tr.time_s)))
        assert err.max() <= q / 2 + slope * 1.5e-6 + 1e-9, (sig, err.max(), q)  # µs rounding + epoch ulp


def test_fixtures_match_their_truth():
    for p in sorted(FIX.glob("*.truth.json")):
        t = json.loads(p.read_text())
        cap = FIX / t["capture"]
        assert cap.exists(), cap
        L = simulate(t["cycle"], effects=t["effects"], formulation=t["formulation"]).ledger
        assert L["converter_loss_wh"] == pytest.approx(t["ledger"]["converter_loss_wh"], rel=1e-9)
        assert L["battery_cell_kwh"] == pytest.approx(t["ledger"]["battery_cell_kwh"], rel=1e-9)


def test_simulation_driven_by_a_logged_speed_trace():
    from tcdiag.decode import cycle_from_capture

    cyc = cycle_from_capture(FIX / "udds_hdv_baseline.log.xz")
    assert cyc.time_s.iloc[0] == 0 and cyc.time_s.diff().dropna().max() == pytest.approx(1.0)
    L = simulate(cyc).ledger
    ref = simulate("udds_hdv").ledger
    assert L["distance_mi"] == pytest.approx(ref["distance_mi"], rel=0.01)
    assert L["battery_cell_kwh"] == pytest.approx(ref["battery_cell_kwh"], rel=0.05)


def test_seed_advisor_table():
    """The seed's ADVISOR table as this model reproduces it (docs/vehicle-model.md): pinned, so a
    change that moves it is seen; the figures it reaches within 15 % of the seed's are asserted so."""
    from tcdiag.vehicle.model import simulate

    got = {}
    for key, eff in (("lookup", []), ("model", ["converter_overrun"])):
        L = simulate("wvu_suburban", "seed_advisor", effects=eff, formulation="seed").ledger
        assert abs(L["closure_error_pct"]) < 0.1
        assert L["cycle_following_rms_mph"] < 0.5
        got[key] = L
    pins = {"lookup": (7.15, 841.0, 8.77), "model": (6.41, 683.0, 8.62)}
    for key, (kwh, conv, mpg) in pins.items():
        L = got[key]
        assert L["battery_cell_kwh"] == pytest.approx(kwh, rel=0.01)
        assert L["converter_loss_wh"] == pytest.approx(conv, rel=0.01)
        assert L["mpg"] == pytest.approx(mpg, rel=0.01)
    # reached within 15 % of the seed: fuel economy in both cases, the modelled converter's loss
    assert got["lookup"]["mpg"] == pytest.approx(9.1, rel=0.15)
    assert got["model"]["mpg"] == pytest.approx(8.8, rel=0.15)
    assert got["model"]["converter_loss_wh"] == pytest.approx(683.0, rel=0.15)


def test_advisor_parallel_control_follows_its_soc_rules():
    """Below cs_lo_soc the engine charges the pack (minimum torque + charging torque); above it,
    charge depleting, it never does; the demand below cs_off_trq_frac is the motor's."""
    from tcdiag.vehicle.model import simulate
    from tcdiag.vehicle.params import load_vehicle

    v = load_vehicle("seed_advisor")
    hi = simulate("udds_hdv", v, formulation="seed").ledger
    low = simulate("udds_hdv", v.replace("battery", soc_initial=0.45), formulation="seed").ledger
    assert hi["battery_cell_kwh"] > 3.0                      # depleting: the pack supplies traction
    assert low["battery_cell_kwh"] < 0.0                     # sustaining below cs_lo_soc: the engine recharges it
    assert low["soc_final_pct"] > 45.0 and low["mpg"] < hi["mpg"]
    all_engine = simulate("udds_hdv", v.replace("control", cs_off_trq_frac=0.0), formulation="seed").ledger
    assert all_engine["battery_cell_kwh"] < 0.5 * hi["battery_cell_kwh"]   # the engine drives whenever the bus does
    for L in (hi, low, all_engine):
        assert abs(L["closure_error_pct"]) < 0.1


@pytest.mark.parametrize("cycle", ["wvu_suburban", "udds_hdv"])
def test_road_energies_from_the_cycle_alone(cycle):
    """Road load, kinetic energy and braking computed from the cycle in a few lines here, not
    through the model, against the ledger's entries (the closure test cannot see these: every
    ledger loss is a difference of the model's own powers)."""
    from tcdiag.cycles import load_cycle

    veh = load_vehicle(None)
    b = veh.body
    L = simulate(cycle).ledger
    cyc = load_cycle(cycle)
    t = np.arange(cyc.time_s.iloc[0], cyc.time_s.iloc[-1] + 0.05, 0.1)
    vn = np.interp(t, cyc.time_s, cyc.speed_mph) * 0.44704
    v, a, dt = 0.5 * (vn[1:] + vn[:-1]), np.diff(vn) / 0.1, np.full(t.size - 1, 0.1)
    moving = v > 0.05
    roll = np.sum(np.where(moving, b.crr * b.mass_kg * 9.80665 * v, 0.0) * dt) / 3600
    aero = np.sum(0.5 * b.air_density_kg_m3 * b.cda_m2 * v**3 * dt) / 3600
    kin = np.sum(b.mass_kg * a * v * dt) / 3600
    p_wheel = (b.mass_kg * a + np.where(moving, b.crr * b.mass_kg * 9.80665, 0.0) + 0.5 * b.air_density_kg_m3 * b.cda_m2 * v**2) * v
    e_neg = np.sum(np.maximum(-p_wheel, 0.0) * dt) / 3600  # what braking must take away, by any means
    s = L["sinks"]
    assert s["rolling_wh"] == pytest.approx(roll, rel=0.01)
    assert s["aero_wh"] == pytest.approx(aero, rel=0.01)
    assert s["kinetic_energy_change_wh"] == pytest.approx(kin, abs=0.002 * e_neg + 1.0)
    # friction brakes take what regeneration and the driveline's drag do not: never more than e_neg,
    # never less than e_neg minus everything that could have absorbed it
    absorbers = L["motor_regen_wh"] + s["engine_braking_wh"] + s["final_drive_losses_wh"] + s["transmission_gear_losses_wh"] \
        + s["converter_loss_wh"] + s["motor_inverter_losses_wh"] + s["retarder_spin_wh"]
    assert s["friction_brakes_wh"] <= e_neg * 1.01 + 1.0
    assert s["friction_brakes_wh"] >= e_neg - absorbers - 1.0
    assert s["friction_brakes_wh"] > 0.2 * e_neg  # the 60 kW regeneration limit leaves the hard stops to the brakes


def test_battery_energy_from_the_logged_volts_and_amps(tmp_path):
    """The truth ledger's battery (terminal) energy against ∫V·I of the capture written through the
    DBCs and decoded again: an independent path through quantization, jitter and drops."""
    res = synth_capture("udds_hdv", tmp_path / "b.log", effects=["converter_overrun"], seed=3)
    fr = read_capture(tmp_path / "b.log")
    dec = Decoder(load_dbcs()).decode(fr)
    vs, cs = dec.signals["battery_voltage_v"], dec.signals["battery_current_a"]
    t = cs.timestamp_s
    volts = np.interp(t, vs.timestamp_s, vs.value)
    p = volts * cs.value
    e = np.sum(0.5 * (p[1:] + p[:-1]) * np.diff(t)) / 3600
    assert e == pytest.approx(res["ledger"]["battery_energy_wh"], rel=0.01)


def test_motor_linear_loss_adds_exactly_its_term_to_the_losses():
    """The inverter's loss linear in torque: the motor's losses grow by w·|τ| integrated, and nothing
    else of the run moves (the torque the road asks does not depend on the losses)."""
    w = 4.0
    base = simulate("udds_hdv")
    lin = simulate("udds_hdv", effects=[f"motor_linear_loss:w_per_nm={w}"])
    tau = base.trace.motor_torque_nm.to_numpy()
    np.testing.assert_array_equal(lin.trace.motor_torque_nm.to_numpy(), tau)
    expected = w * np.abs(tau).sum() * 0.1 / 3600.0  # dt = 0.1 s
    got = lin.ledger["sinks"]["motor_inverter_losses_wh"] - base.ledger["sinks"]["motor_inverter_losses_wh"]
    assert got == pytest.approx(expected, rel=1e-6)
    assert lin.ledger["battery_cell_kwh"] > base.ledger["battery_cell_kwh"]


def test_converter_capacity_scales_the_drive_converters_torques_at_given_speeds():
    """A converter of another capacity: at the same speeds every torque times the factor (a K-factor
    over √factor), its inverse (turbine torque given) consistent with it, the torque ratio unchanged."""
    from tcdiag.converter import get_model
    from tcdiag.vehicle.model import _ScaledConverter

    cv = get_model("advisor-lookup")
    big = _ScaledConverter(cv, 1.5)
    wi = np.full(5, 150.0)
    wt = np.array([0.0, 40.0, 80.0, 120.0, 140.0])
    a, b = cv.known_speeds(wi, wt), big.known_speeds(wi, wt)
    np.testing.assert_allclose(b.tau_i, 1.5 * a.tau_i)
    np.testing.assert_allclose(b.tau_t, 1.5 * a.tau_t)
    ok = a.tau_i > 1
    np.testing.assert_allclose((b.tau_t / b.tau_i)[ok], (a.tau_t / a.tau_i)[ok])
    inv = big.known_turbine(b.tau_t[1:4], wt[1:4])
    np.testing.assert_allclose(inv.omega_i, wi[1:4], rtol=1e-3)
    # and the run: the bigger converter lets the engine deliver more where it drives unlocked
    base = simulate("udds_hdv").ledger
    cap = simulate("udds_hdv", effects=["converter_capacity:factor=1.5"]).ledger
    assert cap != base


def test_a_logged_engine_that_does_not_drive_is_not_driven_by_the_model():
    """Where the capture shows the engine not delivering (a valid net torque at or below the
    threshold), the model's own split must not run it, even where the motor's power envelope would
    have handed the engine the rest: the motor takes the demand. Where the log is missing (NaN) the
    model's controller decides; a log of the model's own engine reproduces it. Found on the
    independent plant: on an interstate trip of a clean bus the model's engine delivered 75 N·m on
    average in 811 s the log showed it not driving, the motor's torque 16 % short."""
    t = np.arange(0, 400.0, 0.5)
    v = np.minimum(t * 0.8, 85 / 3.6)  # to 85 km/h, then cruise up a 2 % grade: beyond the envelope
    n = t.size - 1
    g = np.full(n, 2.0)
    own = simulate_trace(t, v, grade_pct=g)
    tr = own.trace
    cru = (tr.time_s > 100).to_numpy()
    assert tr.impeller_torque_nm[cru].mean() > 150  # the model's engine drives here
    idle_log = {"speed_rpm": tr.engine_speed_rpm.to_numpy(), "net_torque_nm": np.zeros(n)}
    r = simulate_trace(t, v, grade_pct=g, engine=idle_log)
    assert np.abs(r.trace.impeller_torque_nm[cru]).max() < 1e-9
    # the motor takes what the engine had: the output torque it lost, through the gear, at the motor
    assert r.trace.motor_torque_nm[cru].mean() > tr.motor_torque_nm[cru].mean() + 100
    assert r.ledger["battery_energy_wh"] > own.ledger["battery_energy_wh"] * 1.3
    missing = {"speed_rpm": np.full(n, np.nan), "net_torque_nm": np.full(n, np.nan)}
    assert simulate_trace(t, v, grade_pct=g, engine=missing).trace.impeller_torque_nm[cru].mean() > 150
    same = {"speed_rpm": tr.engine_speed_rpm.to_numpy(), "net_torque_nm": tr.impeller_torque_nm.to_numpy()}
    np.testing.assert_allclose(simulate_trace(t, v, grade_pct=g, engine=same).trace.impeller_torque_nm[cru],
                               tr.impeller_torque_nm[cru], rtol=1e-6)
