"""The independent plant's physics on short drives up and down a constant grade (a second each):
the grade's work against m·g·Δh with Δh from the trace's own distance, the energy balance, every loss
non-negative, the cells' energy against OCV·I and the terminals' against V·I integrated here, the
state of charge against the charge drawn, and the pitch the capture carries against atan(grade)."""

import math

import numpy as np
import pytest

from tcdiag.plant import energy_balance, nominal_unit, simulate_trip, write_trip
from tcdiag.plant.routes import Cycle

G = 9.80665
GRADE = 0.05  # rise over run
LOSSES = ("battery_r0_wh", "battery_r1_wh", "coulombic_loss_wh", "engine_thermal_wh", "engine_friction_wh", "converter_loss_wh",
          "gear_loss_wh", "shift_clutch_wh", "trans_spin_wh", "retarder_spin_wh", "final_drive_loss_wh", "motor_loss_wh",
          "aero_wh", "rolling_wh", "brake_drag_wh", "friction_brake_wh")


def _drive(grade: float):
    """Two minutes: from a stop to 12 m/s, cruise, back to a stop, on a constant grade."""
    t = np.arange(0.0, 121.0)
    v = np.clip(np.minimum(np.minimum(0.8 * t, 12.0), 0.8 * (120.0 - t)), 0.0, None)
    cyc = Cycle(f"grade_{grade:+.2f}", t, v).with_grade(np.array([0.0, 1e7]), np.array([grade, grade]))
    return simulate_trip(cyc, nominal_unit(), seed=1)


@pytest.fixture(scope="module")
def drives():
    return {g: _drive(g) for g in (GRADE, 0.0, -GRADE)}


def _trapz(y, t):
    y, t = np.asarray(y, float), np.asarray(t, float)
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t)))


@pytest.mark.parametrize("grade", [GRADE, 0.0, -GRADE])
def test_grade_work_is_m_g_delta_h(drives, grade):
    """The grade's work (Wh) is m·g·Δh, Δh = distance · g / √(1 + g²) for a grade g of rise over run;
    the distance from the trace's speeds (not the plant's own altitude, which uses the same sine)."""
    r = drives[grade]
    tr = r.trace
    dist = _trapz(tr["speed_mps"], tr["time_s"])
    assert dist > 1000.0
    dh = dist * grade / math.sqrt(1.0 + grade * grade)
    want = r.unit.mass_kg * G * dh / 3600.0
    assert r.ledger["grade_wh"] == pytest.approx(want, rel=2e-3, abs=1e-6), (r.ledger["grade_wh"], want)
    assert tr["altitude_m"].iloc[-1] == pytest.approx(dh, rel=2e-3, abs=1e-6)


@pytest.mark.parametrize("grade", [GRADE, -GRADE])
def test_rolling_resistance_takes_the_normal_component_of_the_weight(drives, grade):
    """Rolling work = Σ crr(v)·m·g·cos θ·v̄·dt on the trace's 20-ms steps (cos θ = 1/√(1 + g²); at 5 %
    the cosine is 0.9988: the sum is computed exactly enough to tell)."""
    r = drives[grade]
    tr, u = r.trace, r.unit
    assert r.dt == pytest.approx(float(np.median(np.diff(tr["time_s"]))))  # one trace row per step
    v, g = tr["speed_mps"].to_numpy(), tr["grade"].to_numpy()
    crr = u.crr * (1.0 + u.crr_speed_rel_per_mps * (v[:-1] - 10.0))
    f = crr * u.mass_kg * G / np.sqrt(1.0 + g[:-1] ** 2) * (v[:-1] > 0)
    want = float(np.sum(f * 0.5 * (v[:-1] + v[1:]) * r.dt)) / 3600.0
    assert r.ledger["rolling_wh"] == pytest.approx(want, rel=2e-4)


@pytest.mark.parametrize("grade", [GRADE, 0.0, -GRADE])
def test_energy_balance_closes_and_every_loss_is_a_loss(drives, grade):
    r = drives[grade]
    b = energy_balance(r.ledger)
    assert abs(b["relative"]) < 1e-6, b
    for k in LOSSES:
        assert r.ledger[k] >= -1e-9, (k, r.ledger[k])
    assert r.ledger["final_drive_loss_wh"] > 0 and r.ledger["battery_r0_wh"] > 0


def test_climbing_takes_more_from_the_cells_than_descending(drives):
    up, flat, down = (drives[g].ledger["battery_cell_wh"] for g in (GRADE, 0.0, -GRADE))
    assert up > flat > down
    # the climb's extra is at least its potential energy, paid through the driveline's losses
    assert up - flat > drives[GRADE].ledger["grade_wh"]


@pytest.mark.parametrize("grade", [GRADE, -GRADE])
def test_cells_terminals_and_charge_against_the_trace(drives, grade):
    """The cells' energy is ∫OCV·I, the terminals' ∫V·I (the difference the pack's resistive losses);
    the state of charge falls by the charge drawn over the capacity."""
    r = drives[grade]
    tr, L, u = r.trace, r.ledger, r.unit
    t, i = tr["time_s"].to_numpy(), tr["battery_current_a"].to_numpy()
    cells = _trapz(tr["battery_ocv_v"] * i, t) / 3600.0
    terminals = _trapz(tr["battery_voltage_v"] * i, t) / 3600.0
    assert L["battery_cell_wh"] == pytest.approx(cells, rel=0.01, abs=1.0)
    assert L["battery_terminal_wh"] == pytest.approx(terminals, rel=0.01, abs=1.0)
    assert L["battery_cell_wh"] - L["battery_terminal_wh"] == pytest.approx(
        L["battery_r0_wh"] + L["battery_r1_wh"] + L["battery_c1_wh"], rel=1e-6, abs=1e-6)
    q_as = u.capacity_kwh * 1e3 / ((u.ocv_empty_v + u.ocv_full_v) / 2) * 3600.0
    drawn = _trapz(i, t)
    dsoc = tr["battery_soc"].iloc[-1] - tr["battery_soc"].iloc[0]
    assert np.sign(dsoc) == -np.sign(drawn)
    assert dsoc == pytest.approx(-drawn / q_as, rel=0.05)


def test_the_capture_carries_the_pitch_in_degrees(drives, tmp_path):
    """SSI's slope pitch (degrees) of a 5 % climb: atan(0.05) = 2.862°, within the inclinometer's
    offset and noise (the plant's sensor model: under 0.6°)."""
    from tcdiag.analysis.analyze import analyze_capture

    write_trip(drives[GRADE], tmp_path / "hill.log", seed=1, grade_signals=True)
    _, _, dec = analyze_capture(tmp_path / "hill.log")
    pitch = np.asarray(dec.signals["slope_pitch_deg"].value, float)
    want = math.degrees(math.atan(GRADE))
    assert np.isfinite(pitch).sum() > 1000
    assert np.nanmedian(pitch) == pytest.approx(want, abs=0.6)
    nav = np.asarray(dec.signals["vehicle_pitch_deg"].value, float)
    assert np.nanmedian(nav) == pytest.approx(want, abs=0.6)
