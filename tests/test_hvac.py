"""An HVAC load that follows the logged ambient temperature (J1939 AMB, PGN 65269, SPN 171): the
model's draw against its own law, the plant's ambient through the DBC against cantools, and the
diagnosis's rules for when the effect can be a candidate."""

from __future__ import annotations

import json
from importlib import resources

import can
import cantools
import numpy as np
import pytest

from tcdiag.gap.diagnose import HVAC_MIN_EXCESS_K, _unsupported
from tcdiag.gap.trips import load_trip
from tcdiag.plant import ambient_at_hour, load_cycle, nominal_unit, simulate_trip, write_trip
from tcdiag.plant.can import databases
from tcdiag.vehicle.effects import LIBRARY, SPECS, apply_effects, RunConfig
from tcdiag.vehicle.model import simulate_trace
from tcdiag.vehicle.params import load_vehicle

DT = 0.1
AMB_ID = 0x18FEF500


def _trace():
    t = np.arange(0, 180.0 + DT / 2, DT)
    v = np.interp(t, [0, 20, 80, 100, 120, 180], [0, 12, 12, 0, 0, 0])  # a stop: the draw is there too
    return t, v


def test_the_draw_is_w_per_k_above_the_setpoint_and_nothing_else_changes():
    veh = load_vehicle()
    t, v = _trace()
    n = t.size - 1
    amb = np.linspace(15.0, 35.0, n)  # crosses the 22 °C setpoint
    plain = simulate_trace(t, v, vehicle=veh, ambient_c=amb)
    hvac = simulate_trace(t, v, vehicle=veh, ambient_c=amb, effects=["hvac_ambient:w_per_k=400"])
    # the draw, by the law, summed over the steps (Wh)
    want_wh = float(np.sum(400.0 * np.maximum(amb - 22.0, 0.0) * np.diff(t)) / 3600.0)
    assert hvac.ledger["sinks"]["accessories_wh"] - plain.ledger["sinks"]["accessories_wh"] == pytest.approx(want_wh, rel=1e-9)
    assert want_wh > 50.0
    assert abs(hvac.ledger["closure_error_pct"]) < 0.5  # the model's sources still meet its sinks
    # the extra draw reaches the pack: its terminal energy grows by it (plus the resistance's share)
    pt = lambda r: float(np.sum(r.trace.battery_terminal_power_w.to_numpy() * np.diff(t)) / 3600.0)  # noqa: E731
    assert pt(hvac) - pt(plain) == pytest.approx(want_wh, rel=1e-6)
    # the driveline does not see it
    np.testing.assert_allclose(hvac.trace.motor_torque_nm.to_numpy(), plain.trace.motor_torque_nm.to_numpy(), atol=1e-9)


def test_without_a_logged_ambient_or_below_the_setpoint_the_load_draws_nothing():
    veh = load_vehicle()
    t, v = _trace()
    n = t.size - 1
    plain = simulate_trace(t, v, vehicle=veh)
    unlogged = simulate_trace(t, v, vehicle=veh, effects=["hvac_ambient:w_per_k=400"])
    cool = simulate_trace(t, v, vehicle=veh, effects=["hvac_ambient:w_per_k=400"], ambient_c=np.full(n, 21.0))
    gaps = simulate_trace(t, v, vehicle=veh, effects=["hvac_ambient:w_per_k=400"], ambient_c=np.full(n, np.nan))
    for r in (unlogged, cool, gaps):
        assert r.ledger["sinks"]["accessories_wh"] == pytest.approx(plain.ledger["sinks"]["accessories_wh"], abs=1e-12)
    with pytest.raises(ValueError, match="ambient_c has"):
        simulate_trace(t, v, vehicle=veh, ambient_c=np.full(n - 1, 30.0))


def test_the_effect_is_in_the_library_with_its_input():
    assert "hvac_ambient" in LIBRARY
    sp = SPECS["hvac_ambient"]
    veh = load_vehicle()
    assert sp.needs == "ambient_c" and sp.fault == +1
    assert sp.null(veh) == 0.0 and sp.lo <= min(sp.realistic) and max(sp.realistic) <= sp.hi
    assert not sp.beyond_band(veh, 50.0) and sp.beyond_band(veh, 300.0)
    cfg = apply_effects(RunConfig(vehicle=veh), ["hvac_ambient:w_per_k=250"])
    assert cfg.vehicle.control.hvac_w_per_k == 250.0


def test_a_day_runs_cooler_in_the_morning():
    assert ambient_at_hour(34.0, 15.0) == pytest.approx(34.0)
    assert ambient_at_hour(34.0, 3.0) == pytest.approx(24.0)
    # the plant's two trips of a case, 07:00 and 14:00, on a 10-K day
    assert ambient_at_hour(34.0, 14.0) - ambient_at_hour(34.0, 7.0) == pytest.approx(7.5 - 0.1704, abs=1e-3)


@pytest.fixture(scope="module")
def hot_trip(tmp_path_factory):
    d = tmp_path_factory.mktemp("hvac")
    amb = ambient_at_hour(33.0, 14.0)
    res = simulate_trip(load_cycle("cbd_bus"), nominal_unit(), effects={"hvac_ambient": {"ambient_c": amb}}, seed=3)
    path = d / "hot.log"
    write_trip(res, path, seed=3, start_utc="2025-07-09T14:00:00Z", bus="bus-1", district="d")
    return res, path, amb


def test_the_plants_ambient_decodes_as_cantools_decodes_it(hot_trip):
    res, path, amb = hot_trip
    j, _ = databases()
    msg = j.get_message_by_name("AMB")
    assert msg.frame_id == AMB_ID and msg.is_extended_frame
    # the reference: cantools itself, one frame at a time, on the bundled DBC file
    ref = cantools.database.load_file(str(resources.files("tcdiag.data") / "dbc" / "j1939_bus.dbc")).get_message_by_frame_id(AMB_ID)
    frames = [f for f in can.CanutilsLogReader(str(path)) if f.arbitration_id == AMB_ID]  # python-can reads the log
    assert len(frames) > 0.95 * res.duration_s
    by_cantools = np.array([ref.decode(bytes(f.data))["ambient_temp_c"] for f in frames])
    trip = load_trip(path)
    assert trip.ambient_c is not None and trip.ambient_c.size == trip.t.size - 1
    # the trip's grid holds the decoded values (a linear interpolation of them)
    assert np.nanmin(trip.ambient_c) >= by_cantools.min() - 1e-6 and np.nanmax(trip.ambient_c) <= by_cantools.max() + 1e-6
    assert np.median(trip.ambient_c) == pytest.approx(np.median(by_cantools), abs=0.05)
    # and the plant's air, within its sensor's offset (0.5 °C sd) and noise
    assert np.median(by_cantools) == pytest.approx(amb, abs=1.6)
    truth = json.loads(path.with_suffix(".truth.json").read_text())
    assert truth["effects"]["hvac_ambient"]["ambient_c"] == pytest.approx(amb)


def test_a_not_available_or_absurd_ambient_is_not_a_temperature(hot_trip, tmp_path):
    res, path, amb = hot_trip
    lines = path.read_text().splitlines()
    out, k = [], 0
    for ln in lines:
        if "18FEF500#" in ln:
            k += 1
            head, data = ln.split("#")
            if k % 3 == 0:  # SPN 171 not available (0xFFFF): the decoder's J1939 rule makes it no value
                ln = head + "#" + data[:6] + "FFFF" + data[10:]
            elif k % 7 == 0:  # a sensor fault: 90 °C (raw 0x2D60) is no air a bus drives in
                ln = head + "#" + data[:6] + "602D" + data[10:]
        out.append(ln)
    bad = tmp_path / "na.log"
    bad.write_text("\n".join(out) + "\n")
    trip = load_trip(bad)
    assert any(n.startswith(f"{k // 7 - k // 21} ambient temperature frames outside") for n in trip.notes), trip.notes
    assert np.nanmax(trip.ambient_c) < 40.0
    assert np.median(trip.ambient_c) == pytest.approx(np.median(load_trip(path).ambient_c), abs=0.1)


def test_the_diagnosis_leaves_it_out_without_a_warm_logged_ambient(hot_trip):
    res, path, amb = hot_trip
    veh = load_vehicle()
    trip = load_trip(path)
    assert _unsupported("hvac_ambient", [trip], veh) is None
    assert _unsupported("accessory_load", [trip], veh) is None
    import dataclasses

    unlogged = dataclasses.replace(trip, ambient_c=None)
    assert "no trip logs the ambient" in _unsupported("hvac_ambient", [unlogged], veh)
    mild = dataclasses.replace(trip, ambient_c=np.full(trip.ambient_c.size, 22.0 + HVAC_MIN_EXCESS_K - 0.5))
    assert "little to cool" in _unsupported("hvac_ambient", [mild], veh)
    # one warm trip is enough
    assert _unsupported("hvac_ambient", [mild, trip], veh) is None


def test_the_diagnosis_simulates_the_trip_in_its_logged_air(hot_trip):
    from tcdiag.gap.diagnose import sim_channels

    res, path, amb = hot_trip
    veh = load_vehicle()
    trip = load_trip(path)
    base = sim_channels(trip, veh, [])
    hot = sim_channels(trip, veh, [("hvac_ambient", 400.0)])
    want = 400.0 * np.maximum(trip.ambient_c - veh.control.hvac_setpoint_c, 0.0)
    assert want.mean() > 2000.0  # 33 °C air: about 11 K to cool
    # the pack's terminal power carries the draw, step by step; the motor does not
    np.testing.assert_allclose(hot["battery_terminal_power_w"] - base["battery_terminal_power_w"], want, rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(hot["motor_torque_nm"], base["motor_torque_nm"], atol=1e-9)


def test_validates_hvac_cause_is_withheld_and_each_trip_runs_at_its_hours_air(tmp_path):
    from tcdiag.gap.validate import EFFECTS as DRAWN, OUTSIDE, make_case_independent

    assert "hvac_ambient" not in DRAWN and "hvac_ambient" in OUTSIDE  # not drawn: the model plant logs no AMB
    case = make_case_independent(0, np.random.default_rng(4), tmp_path, kind="outside", effect="hvac_ambient")
    assert "hvac_ambient" not in case["candidates"] and case["effects"] == ["hvac_ambient"]
    peak = case["params"]["hvac_ambient"]["ambient_c"]
    assert 28.0 <= peak <= 40.0
    got = []
    for p in case["trips"]:
        truth = json.loads((tmp_path / (p.split("/")[-1].split(".")[0] + ".truth.json")).read_text())
        got.append(truth["effects"]["hvac_ambient"]["ambient_c"])
    assert got == pytest.approx([ambient_at_hour(peak, 7.0), ambient_at_hour(peak, 14.0)])
    # and each trip's capture logs its own air
    amb = [float(np.median(load_trip(p).ambient_c)) for p in case["trips"]]
    assert amb[1] - amb[0] == pytest.approx(got[1] - got[0], abs=1.5)


def test_simulate_on_a_cycle_asks_for_the_air_and_draws_by_it():
    import subprocess
    import sys

    run = lambda *a: subprocess.run([sys.executable, "-c", "from tcdiag.cli import run; run()", "simulate", "--cycle", "udds_hdv", *a],  # noqa: E731
                                    capture_output=True, text=True)
    r = run("-e", "hvac_ambient")
    assert r.returncode != 0 and "--ambient" in r.stderr + r.stdout
    r = run("-e", "hvac_ambient:w_per_k=400", "--ambient", "33", "--json")
    assert r.returncode == 0, r.stderr
    L = json.loads(r.stdout)
    assert L["sinks"]["accessories_wh"] == pytest.approx(400.0 * 11.0 * L["duration_s"] / 3600.0, rel=1e-9)
