"""The pack's resistance follows its logged temperature (Arrhenius), checked against the law itself
through the simulated terminal voltage: R = (OCV − V) / I per step."""

import numpy as np
import pytest

from tcdiag.vehicle.model import simulate_trace
from tcdiag.vehicle.params import load_vehicle

DT = 0.1


def _trace():
    t = np.arange(0, 120.0 + DT / 2, DT)
    # accelerate, cruise, brake: discharge and charge currents both occur
    v = np.interp(t, [0, 20, 60, 80, 100, 120], [0, 12, 12, 0, 0, 0])
    return t, v


def _R(res):
    tr = res.trace
    i = tr.battery_current_a.to_numpy()
    # the model's OCV at the simulated SOC (linear between empty and full)
    bat = res.config.vehicle.battery
    ocv = bat.ocv_empty_v + (bat.ocv_full_v - bat.ocv_empty_v) * tr.battery_soc_pct.to_numpy() / 100.0
    ok = np.abs(i) > 20.0
    return ((ocv - tr.battery_voltage_v.to_numpy())[ok] / i[ok]), ok


def test_the_resistance_follows_the_logged_temperature():
    veh = load_vehicle()
    t, v = _trace()
    n = t.size - 1
    plain = simulate_trace(t, v, vehicle=veh)
    at_ref = simulate_trace(t, v, vehicle=veh, battery_temp_c=np.full(n, veh.battery.resistance_ref_c))
    # at the reference temperature the run is the run without a temperature
    np.testing.assert_array_equal(plain.trace.battery_voltage_v.to_numpy(), at_ref.trace.battery_voltage_v.to_numpy())
    assert (plain.trace.battery_temp_c == veh.battery.resistance_ref_c).all()
    R_ref, _ = _R(plain)
    # the SOC the OCV is read at is the one after a step's charge: allow that step's difference
    assert np.median(R_ref) == pytest.approx(veh.battery.resistance_ohm, rel=2e-3)
    B = veh.battery.resistance_temp_k
    assert 2000.0 <= B <= 4500.0  # E_a 17-37 kJ/mol: the published range of Li-ion DC resistance
    for tc in (5.0, 40.0):
        cold = simulate_trace(t, v, vehicle=veh, battery_temp_c=np.full(n, tc))
        want = veh.battery.resistance_ohm * np.exp(B * (1 / (tc + 273.15) - 1 / (veh.battery.resistance_ref_c + 273.15)))
        R, _ = _R(cold)
        assert np.median(R) == pytest.approx(want, rel=2e-3), tc
        assert (cold.trace.battery_temp_c == tc).all()
    # 5 °C about doubles it, 40 °C takes about a third off (the docstring's numbers)
    f5 = np.exp(B * (1 / 278.15 - 1 / 298.15))
    f40 = np.exp(B * (1 / 313.15 - 1 / 298.15))
    assert 1.8 < f5 < 2.4 and 0.55 < f40 < 0.7


def test_a_temperature_per_step_and_unlogged_steps():
    veh = load_vehicle()
    t, v = _trace()
    n = t.size - 1
    tc = np.linspace(10.0, 50.0, n)
    tc[:100] = np.nan  # not logged there: the reference temperature
    res = simulate_trace(t, v, vehicle=veh, battery_temp_c=tc)
    got = res.trace.battery_temp_c.to_numpy()
    assert (got[:100] == veh.battery.resistance_ref_c).all() and np.allclose(got[100:], tc[100:])
    R, ok = _R(res)
    T = np.where(np.isfinite(tc), tc, veh.battery.resistance_ref_c)[ok] + 273.15
    want = veh.battery.resistance_ohm * np.exp(veh.battery.resistance_temp_k * (1 / T - 1 / 298.15))
    assert np.median(np.abs(R / want - 1)) < 2e-3
    with pytest.raises(ValueError, match="battery_temp_c has"):
        simulate_trace(t, v, vehicle=veh, battery_temp_c=np.full(n - 1, 25.0))


def test_a_vehicle_without_a_temperature_law_keeps_its_resistance():
    veh = load_vehicle().replace("battery", resistance_temp_k=0.0)
    t, v = _trace()
    n = t.size - 1
    a = simulate_trace(t, v, vehicle=veh)
    b = simulate_trace(t, v, vehicle=veh, battery_temp_c=np.full(n, 0.0))
    np.testing.assert_array_equal(a.trace.battery_voltage_v.to_numpy(), b.trace.battery_voltage_v.to_numpy())


def test_a_trip_carries_the_logged_pack_temperature(tmp_path):
    """THERMAL_STATUS battery_temp_c reaches the trip per step and the diagnosis's simulation; a
    capture without it is noted."""
    from pathlib import Path

    from tcdiag.gap.trips import load_trip

    fix = Path(__file__).resolve().parents[1] / "fixtures" / "candumps" / "wvu_suburban_baseline.log.xz"
    tr = load_trip(fix)
    assert tr.battery_temp_c is not None and tr.battery_temp_c.size == tr.n_steps
    assert np.all(tr.battery_temp_c == 28.0)  # what the fixture's bus logged
    assert not any("pack temperature" in n for n in tr.notes)
    # the same capture without THERMAL_STATUS (id 0x320 in the bundled DBC)
    import lzma

    lines = [ln for ln in lzma.open(fix, "rt") if " 320#" not in ln]
    assert len(lines) < sum(1 for _ in lzma.open(fix, "rt"))
    p = tmp_path / "no_thermal.log"
    p.write_text("".join(lines))
    tr2 = load_trip(p)
    assert tr2.battery_temp_c is None
    assert any("pack temperature (battery_temp_c) not logged" in n for n in tr2.notes)


def test_the_diagnosis_simulates_the_pack_at_its_logged_temperature():
    """sim_channels (every simulation of the gap diagnosis) runs the pack at the trip's logged
    temperature: the same trip logged colder sags more under the same current."""
    import dataclasses
    from pathlib import Path

    from tcdiag.gap.diagnose import sim_channels
    from tcdiag.gap.trips import load_trip

    fix = Path(__file__).resolve().parents[1] / "fixtures" / "candumps" / "wvu_suburban_baseline.log.xz"
    tr = load_trip(fix)
    veh = load_vehicle()
    warm = sim_channels(dataclasses.replace(tr, battery_temp_c=np.full(tr.n_steps, 25.0)), veh, ())
    cold = sim_channels(dataclasses.replace(tr, battery_temp_c=np.full(tr.n_steps, 5.0)), veh, ())
    i = warm["battery_current_a"]
    ok = np.abs(i) > 50.0
    f5 = np.exp(veh.battery.resistance_temp_k * (1 / 278.15 - 1 / 298.15))
    # OCV - V = I R: the sag at 5 °C is f5 times the sag at 25 °C (same OCV path within a step's charge)
    bat = veh.battery

    def sag(s):
        ocv = bat.ocv_empty_v + (bat.ocv_full_v - bat.ocv_empty_v) * s["battery_soc_pct"] / 100.0
        with np.errstate(divide="ignore", invalid="ignore"):
            return (ocv - s["battery_voltage_v"]) / s["battery_current_a"]

    assert np.median(sag(cold)[ok] / sag(warm)[ok]) == pytest.approx(f5, rel=0.01)


def test_an_absurd_pack_temperature_is_not_a_temperature(tmp_path):
    """THERMAL_STATUS samples a cell cannot survive (0xFF: 215 °C with the DBC's offset, an unmarked
    not-available byte) are counted and taken as not logged; the good samples around them stay."""
    import lzma
    from pathlib import Path

    from tcdiag.gap.trips import load_trip

    fix = Path(__file__).resolve().parents[1] / "fixtures" / "candumps" / "wvu_suburban_baseline.log.xz"
    out, k = [], 0
    for ln in lzma.open(fix, "rt"):
        if " 320#" in ln and k < 50:
            head, data = ln.rstrip("\n").split("#")
            ln = f"{head}#FF{data[2:]}\n"
            k += 1
        out.append(ln)
    p = tmp_path / "faulty_thermal.log"
    p.write_text("".join(out))
    tr = load_trip(p)
    assert "50 pack temperature frames outside -40..90 °C taken as not logged" in tr.notes, tr.notes
    assert tr.battery_temp_c is not None and np.all(tr.battery_temp_c == 28.0)  # the good samples, held over the bad
