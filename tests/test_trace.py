"""One trace, one ledger: a synthesized capture analysed from its frames gives the entries of its own
simulation's ledger, because both come from :func:`tcdiag.trace.trip_ledger`.

Measured (wvu_suburban, converter overrun + engine braking, the synth's default noise and jitter):
distance −0.0001 %, battery energy +0.03 %, kWh/mi +0.03 %, motor traction −0.05 %, converter loss
−0.66 % (regime 1 at launch, −1.1 %: the logged speeds' interpolation), engine braking +0.68 %:
all of it J1939's 1 % resolution of the percent torques (EEC1/EEC3 at 1 % of 1100 N·m) — the
simulation's own engine braking seen through that rounding is +0.96 % in lockup, and the
analysis agrees with *that* to 0.3 %. Before the step (kWh/mi on the cells in the simulation, on the
terminals in the analysis): kWh/mi −4.2 %, the converter-loss share +4.0 %.
"""

import numpy as np
import pytest

from tcdiag.analysis.analyze import analyze_capture
from tcdiag.converter.states import STATE_NAMES
from tcdiag.synth.capture import synth_capture
from tcdiag.trace import COLUMNS, LEDGER_ENTRIES, column, trip_ledger


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    d = tmp_path_factory.mktemp("trace")
    res = synth_capture("wvu_suburban", d / "c.log", effects=["converter_overrun", "engine_braking"], seed=3)
    # the analysis with the converter the simulation used (ADVISOR's table in drive, physics in overrun)
    a = analyze_capture(d / "c.log", drive_model="advisor-lookup", overrun_model="physics")[0]
    return res, a


def _rel(a, b):
    return abs(a - b) / abs(b)


def test_shared_entries_agree(pair):
    res, a = pair
    T, L = res["ledger"], a.ledger
    for k in ("distance_mi", "battery_energy_wh", "kwh_per_mile", "motor_traction_wh"):
        assert _rel(L[k], T[k]) < 0.005, (k, L[k], T[k])
    # the terminal basis on both sides: kWh/mi is the battery energy over the distance, not the cells'
    assert T["kwh_per_mile"] == pytest.approx(T["battery_energy_wh"] / 1000 / T["distance_mi"], rel=1e-12)
    assert T["battery_cell_kwh"] * 1000 > T["battery_energy_wh"]  # the cells give the I²R loss more
    for k in ("converter_loss_wh", "converter_loss_share_of_battery_pct", "converter_loss_share_of_traction_pct"):
        assert _rel(L[k], T[k]) < 0.012, (k, L[k], T[k])
    # shares on the traction base stay a share: converter loss and engine braking of the motor's work
    assert T["converter_loss_share_of_traction_pct"] + T["engine_braking_share_of_traction_pct"] < 100
    assert L["converter_loss_share_of_traction_pct"] + L["engine_braking_share_of_traction_pct"] < 100


def test_engine_braking_against_the_simulation_seen_through_j1939(pair):
    """The analysis's engine braking equals the simulation's once the simulation's torques are rounded
    to the 1 % of the reference torque that EEC1 and EEC3 carry (an independent reference: the rounding
    written here, the energy integrated here)."""
    res, a = pair
    tr = res["result"].trace
    ref = res["result"].config.vehicle.engine.reference_torque_nm
    w = tr.engine_speed_rpm.to_numpy() * np.pi / 30
    net_pct = np.round(tr.engine_friction_torque_pct.to_numpy()) - np.round(tr.engine_torque_pct.to_numpy())
    eb_true = tr.engine_braking_w.to_numpy()
    eb_seen = np.where(eb_true > 0, np.maximum(net_pct * ref / 100 * w, 0), 0)
    seen_wh = float(np.sum(eb_seen) * 0.1 / 3600)
    assert _rel(a.ledger["engine_braking_wh"], seen_wh) < 0.005, (a.ledger["engine_braking_wh"], seen_wh)
    assert _rel(a.ledger["engine_braking_wh"], res["ledger"]["engine_braking_wh"]) < 0.012


def test_ledger_entries_by_their_definition():
    """trip_ledger against each entry's definition written out plainly on a random trace."""
    rng = np.random.default_rng(4)
    n = 500
    dt = np.full(n, 0.1)
    tr = {"vehicle_speed_kph": rng.uniform(0, 60, n), "motor_power_w": rng.normal(0, 20e3, n),
          "battery_terminal_power_w": rng.normal(5e3, 10e3, n), "converter_loss_w": rng.uniform(0, 3e3, n),
          "engine_braking_w": rng.uniform(0, 5e3, n), "state_code": rng.integers(0, len(STATE_NAMES), n).astype(np.int8)}
    L = trip_ledger(tr, dt)
    wh = lambda p: sum(float(x) * 0.1 for x in p) / 3600  # noqa: E731
    miles = sum(v / 3.6 * 0.1 for v in tr["vehicle_speed_kph"]) / 1609.344
    assert L["distance_mi"] == pytest.approx(miles, rel=1e-9)
    assert L["battery_energy_wh"] == pytest.approx(wh(tr["battery_terminal_power_w"]), rel=1e-9)
    assert L["kwh_per_mile"] == pytest.approx(wh(tr["battery_terminal_power_w"]) / 1000 / miles, rel=1e-9)
    drives = [p > 1000 for p in tr["motor_power_w"]]
    trac = wh([p if p > 0 else 0 for p in tr["motor_power_w"]])
    assert L["motor_traction_wh"] == pytest.approx(trac, rel=1e-9)
    cl_d = wh([c if d else 0 for c, d in zip(tr["converter_loss_w"], drives)])
    assert L["converter_loss_while_motor_drives_wh"] == pytest.approx(cl_d, rel=1e-9)
    assert L["converter_loss_share_of_traction_pct"] == pytest.approx(100 * cl_d / trac, rel=1e-9)
    for i, name in enumerate(STATE_NAMES):
        m = tr["state_code"] == i
        assert L["by_state"][name]["time_s"] == pytest.approx(0.1 * m.sum(), abs=1e-9)
        assert L["by_state"][name]["converter_loss_wh"] == pytest.approx(wh(tr["converter_loss_w"][m]), abs=1e-9)
    # a missing column is "not computed", never zero
    L2 = trip_ledger({k: v for k, v in tr.items() if k != "battery_terminal_power_w"}, dt)
    assert L2["battery_energy_wh"] is None and L2["kwh_per_mile"] is None
    assert set(LEDGER_ENTRIES) <= set(L)


def test_one_name_one_quantity(pair):
    """No bare battery_power_w on either side; each side's columns that the declaration names mean it."""
    res, a = pair
    for cols in (res["result"].trace.columns, a.states.columns):
        assert "battery_power_w" not in cols and "converter_state" not in cols
        assert "battery_terminal_power_w" in cols and "state_code" in cols
    assert column("battery_terminal_power_w").basis == "terminal"
    assert column("battery_cell_power_w").basis == "cell"
    assert "battery_cell_power_w" not in a.states.columns  # only a model knows the OCV
    for name in COLUMNS:
        if "analysis" in COLUMNS[name].sides and name not in ("turbine_torque_nm", "impeller_torque_nm"):
            assert name in a.states.columns, name


def test_every_entry_by_its_definition_on_irregular_steps_with_gaps():
    """Every entry of LEDGER_ENTRIES against its definition written out sample by sample, on steps of
    0.05–0.3 s with a 5-s logger pause, missing samples in every column, both power bases present
    (the ledger's battery energy is the terminals', never the cells'), and motor powers exactly at,
    just inside and just beyond ±MOTOR_ACTIVE_W (strictly beyond counts as driving / regenerating)."""
    from tcdiag.trace import MOTOR_ACTIVE_W

    assert MOTOR_ACTIVE_W == 1000.0  # the documented 1 kW
    rng = np.random.default_rng(9)
    n = 800
    dt = rng.uniform(0.05, 0.3, n)
    dt[400] = 5.0
    pm = rng.normal(0, 20e3, n)
    pm[:8] = [1000.0, -1000.0, 999.0, -999.0, 1001.0, -1001.0, 0.0, 1000.0]
    tr = {"vehicle_speed_kph": rng.uniform(0, 60, n), "motor_power_w": pm,
          "battery_terminal_power_w": rng.normal(5e3, 10e3, n), "converter_loss_w": rng.uniform(0, 3e3, n),
          "engine_braking_w": rng.uniform(0, 5e3, n), "state_code": rng.integers(0, len(STATE_NAMES), n).astype(np.int8)}
    tr["battery_cell_power_w"] = tr["battery_terminal_power_w"] + 800.0
    for k in ("vehicle_speed_kph", "motor_power_w", "battery_terminal_power_w", "converter_loss_w", "engine_braking_w"):
        tr[k][rng.choice(np.arange(8, n), 20, replace=False)] = np.nan
    L = trip_ledger(tr, dt)

    def wh(p, keep=None):
        s = 0.0
        for i in range(n):
            x = float(p[i])
            if x == x and (keep is None or keep[i]):
                s += x * float(dt[i])
        return s / 3600.0

    pm_ = [0.0 if p != p else float(p) for p in pm]
    drives = [p > 1000.0 for p in pm_]
    regen = [p < -1000.0 for p in pm_]
    miles = sum(float(v) / 3.6 * float(d) for v, d in zip(tr["vehicle_speed_kph"], dt) if v == v) / 1609.344
    batt = wh(tr["battery_terminal_power_w"])
    trac = wh([max(p, 0.0) for p in pm_])
    cl, eb = wh(tr["converter_loss_w"]), wh(tr["engine_braking_w"])
    cl_d, eb_d = wh(tr["converter_loss_w"], drives), wh(tr["engine_braking_w"], drives)
    want = {
        "duration_s": float(sum(dt)), "distance_mi": miles, "battery_energy_wh": batt, "kwh_per_mile": batt / 1000 / miles,
        "motor_traction_wh": trac, "motor_regen_wh": wh([max(-p, 0.0) for p in pm_]),
        "converter_loss_wh": cl, "engine_braking_wh": eb,
        "converter_loss_while_motor_drives_wh": cl_d, "engine_braking_while_motor_drives_wh": eb_d,
        "engine_braking_while_motor_regenerates_wh": wh(tr["engine_braking_w"], regen),
        "converter_loss_share_of_battery_pct": 100 * cl / batt,
        "converter_loss_share_of_traction_pct": 100 * cl_d / trac,
        "engine_braking_share_of_traction_pct": 100 * eb_d / trac,
    }
    assert set(want) == set(LEDGER_ENTRIES)
    for k, v in want.items():
        assert L[k] == pytest.approx(v, rel=1e-9), (k, L[k], v)
    for i, name in enumerate(STATE_NAMES):
        m = tr["state_code"] == i
        assert L["by_state"][name]["time_s"] == pytest.approx(float(dt[m].sum()), rel=1e-12, abs=1e-12)
        assert L["by_state"][name]["converter_loss_wh"] == pytest.approx(wh(tr["converter_loss_w"], m), rel=1e-9, abs=1e-12)
        assert L["by_state"][name]["engine_braking_wh"] == pytest.approx(wh(tr["engine_braking_w"], m), rel=1e-9, abs=1e-12)
    # a column with no finite sample: not computed, never a zero
    L2 = trip_ledger({**tr, "converter_loss_w": np.full(n, np.nan)}, dt)
    assert L2["converter_loss_wh"] is None and L2["converter_loss_share_of_battery_pct"] is None
