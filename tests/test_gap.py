"""The gap diagnosis, checked where it could be wrong.

The fixtures were made by the vehicle model with effects the diagnosis is not told (their truth JSON
holds them); `gap validate` makes buses of their own (mass, rolling resistance, drag and motor losses
off the preset), hidden effects with random parameters, noise and drops, and scores the answers.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tcdiag.capture import read_capture
from tcdiag.capture.candump import write_candump_log
from tcdiag.gap.diagnose import GapError, diagnose
from tcdiag.gap.trips import TripError
from tcdiag.gap.validate import validate

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "candumps"
OB = [FIX / "wvu_suburban_overrun_braking.log.xz", FIX / "udds_hdv_overrun_braking.log.xz"]
BASE = [FIX / "wvu_suburban_baseline.log.xz", FIX / "udds_hdv_baseline.log.xz"]


@pytest.fixture(scope="module")
def ob():
    return diagnose([str(p) for p in OB])


def test_overrun_and_braking_named_and_the_gap_shrinks(ob):
    s = ob.summary
    truth = json.loads(OB[0].with_name("wvu_suburban_overrun_braking.truth.json").read_text())
    assert sorted(truth["effects"]) == ["converter_overrun", "engine_braking"]  # default retarder spin 15 N·m
    from tcdiag.vehicle.effects import EFFECTS, RunConfig
    from tcdiag.vehicle.params import load_vehicle

    assert EFFECTS["engine_braking"](RunConfig(vehicle=load_vehicle())).retarder_spin_nm == 15.0
    assert sorted(s["effects"]) == ["converter_overrun", "engine_braking"]
    assert s["ranking"][0]["effect"] == "engine_braking"
    # within 25 %: with the converter's drive out of the objective (docs/gap.md step 2d) the spin is
    # read where the motor drives alone, and fitted at 17.5 N·m (17.0 with the drive weighed); since
    # the overrun converter has a scale (seventeenth session of issue 22) the pair's refit trades a
    # little of the converter's drag for the spin's: 18.5 N·m beside a scale of 0.95
    assert s["fitted"]["engine_braking"]["value"] == pytest.approx(15.0, rel=0.25)
    # the capture's converter is the model's own (scale 1): found so
    assert s["fitted"]["converter_overrun"]["param"] == "scale"
    assert s["fitted"]["converter_overrun"]["value"] == pytest.approx(1.0, abs=0.15)
    # a pair's values are its refit beside the other effect: the interval reported with them is the
    # pair's spread over the folds, and it holds the value (the single's bootstrap interval, kept
    # apart, need not: engine braking 18.5 N·m beside the single's [23.5, 36])
    for name, f in s["fitted"].items():
        lo, hi = f["interval"]
        assert lo <= f["value"] <= hi and f["interval_kind"].startswith("the pair's"), (name, f)
        assert f["single_interval"] == next(r for r in s["ranking"] if r["effect"] == name)["param_interval"][f["param"]]
    g = s["gap"]
    assert g["before_pct"] > 15  # the baseline (lookup converter, idle floor) misses a fifth of the energy
    assert abs(g["after"]) < 0.2 * abs(g["before"])
    assert g["objective_shrink_heldout"] >= 0.8
    # the signature: the gap lies where the engine is dragged, locked coasting and overrun
    top = [(w["by"], w["bin"]) for w in s["where"][:3]]
    assert ("converter_state", "locked") in top
    assert s["holdout"] == "four contiguous time folds"
    # step 20: the drag of the engine, fitted as an accessory load, draws kilowatts moving and nothing
    # at the stops, where a load on the pack would draw the same: refused, and ranked last
    acc = s["ranking"][-1]
    assert acc["effect"] == "accessory_load" and not acc["accepted"] and acc["signature_failed"]
    assert acc["stop_reading"]["move"] > 3.0 and acc["stop_reading"]["stop"] < 0.5, acc["stop_reading"]
    assert any("step 20" in n for n in s["notes"])
    # the residuals table: per observation, both trips, logged and simulated before/after
    r = ob.residuals
    assert set(r.trip.unique()) == {p.name for p in OB}
    e_before = np.nansum(r.battery_terminal_power_w_logged - r.battery_terminal_power_w_sim_before) / 3600
    assert e_before == pytest.approx(g["before"], rel=1e-6)


def test_heldout_energy_gap_is_the_headline_gap_split_by_folds(ob):
    """Each ranking row's held-out energy gap: the baseline's, summed over the folds' test
    observations, is the whole headline gap (the folds partition the trips), for every effect; with
    the true effect fitted on training blocks only, the energy gap closes (the fixture's answer
    removes 98 % of it in-sample, held out it must still remove most)."""
    s = ob.summary
    g = s["gap"]
    for r in s["ranking"]:
        assert r["heldout_gap_before_wh"] == pytest.approx(g["before"], rel=1e-9)
        assert r["heldout_gap_shrink"] == pytest.approx(1 - abs(r["heldout_gap_after_wh"]) / abs(g["before"]))
    eb = next(r for r in s["ranking"] if r["effect"] == "engine_braking")
    assert eb["heldout_gap_shrink"] >= 0.8
    # an effect with no energy signature in the battery's terminal power closes none of it
    br = next(r for r in s["ranking"] if r["effect"] == "battery_resistance")
    assert abs(br["heldout_gap_shrink"]) < 0.05
    # the held-out energy gap of the answer is not the in-sample one (the fit saw other blocks)
    assert eb["heldout_gap_after_wh"] != pytest.approx(g["after"], abs=1.0)

def test_clean_bus_gets_no_diagnosis():
    g = diagnose([str(p) for p in BASE])
    s = g.summary
    assert s["effects"] == ["none"], s["ranking"][:3]
    # the sim runs at the capture's own 10 Hz grid: no resampling residual
    assert abs(s["gap"]["before_pct"]) < 1.0


def test_one_trip_uses_time_folds_and_says_so(monkeypatch):
    import tcdiag.gap.diagnose as D

    seen = []
    check = D._road_load_check
    monkeypatch.setattr(D, "_road_load_check", lambda chosen, *a: seen.append(list(chosen)) or check(chosen, *a))
    s = diagnose([str(OB[1])], effects="engine_braking,accessory_load,converter_overrun").summary
    assert seen == [["engine_braking", "converter_overrun"]]  # step 18 sees every answer (and lets this one be)
    assert s["holdout"] == "four contiguous time folds"
    assert any("one trip only" in n for n in s["notes"])
    # the fixture's bus has both (its truth JSON): found together, listed in their single ranking
    assert s["effects"] == ["engine_braking", "converter_overrun"], s["answer"]


def test_bad_trips_are_named(tmp_path):
    fr = read_capture(OB[1])
    # only the hybrid bus (can1): no CCVS1 vehicle speed
    keep = np.flatnonzero(fr.channel == fr.channels.index("can1"))[:20000]
    p = tmp_path / "no_speed.log"
    write_candump_log(fr.take(keep), p)
    with pytest.raises(TripError, match="vehicle speed"):
        diagnose([str(p)])
    # two buses in one call
    import shutil

    for name, bus, src in (("a", "bus-1", OB[0]), ("b", "bus-2", OB[1])):
        shutil.copy(src, tmp_path / f"{name}.log.xz")
        (tmp_path / f"{name}.truth.json").write_text(json.dumps({"bus": bus}))
    with pytest.raises(GapError, match="different buses.*bus-1.*bus-2"):
        diagnose([str(tmp_path / "a.log.xz"), str(tmp_path / "b.log.xz")])
    with pytest.raises(GapError, match="unknown effect"):
        diagnose([str(OB[1])], effects="no_such_effect")


def test_bad_input_is_refused_or_noted(tmp_path):
    """Found by trying it: the same trip twice (under two names) was held out against itself; a
    5-second trip or 8 s at a stop answered `none` with a fitted −1800 kg; a J1939-only trip
    printed "kWh/mi logged 0.000"."""
    import shutil

    shutil.copy(OB[1], tmp_path / "copy.log.xz")
    with pytest.raises(GapError, match="same trip given twice"):
        diagnose([str(OB[1]), str(tmp_path / "copy.log.xz")])
    fr = read_capture(OB[1])
    t = fr.timestamp_s - fr.timestamp_s[0]
    for name, sel in (("five_s", t < 5.0), ("stop", t < 8.0)):  # the cycle starts at a stop
        p = tmp_path / f"{name}.log"
        write_candump_log(fr.take(np.flatnonzero(sel)), p)
        with pytest.raises((GapError, TripError), match="cannot decide|too short"):
            diagnose([str(p)])
    # J1939 only (can0): no battery, no motor; engine speed is compared, kWh/mi is not invented
    p = tmp_path / "j1939_only.log"
    write_candump_log(fr.take(np.flatnonzero((fr.channel == fr.channels.index("can0")) & (t < 600))), p)
    g = diagnose([str(p)], effects="engine_braking,rolling_resistance", pairs=False)
    assert g.summary["gap"]["kwh_per_mile_logged"] is None and g.summary["gap"]["logged_wh"] is None
    assert any("battery_voltage_v and battery_current_a not logged" in n for n in g.summary["notes"])
    r = subprocess.run([sys.executable, "-m", "tcdiag.cli", "gap", "diagnose", str(p), "--effects", "rolling_resistance"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "0.000" not in r.stdout and "not logged" in r.stdout, r.stdout


def test_blind_validation_small():
    """CI's small `gap validate`: a clean control, single effects and a pair on withheld buses."""
    s = validate(cases=5, seed=3)
    assert s["n_clean"] == 1 and s["n_single"] == 3 and s["n_pair"] == 1
    assert s["clean_none"] == 1.0, s["results"][0]
    assert s["single_top1"] == 1.0, [(r["effects"], r["answer"]) for r in s["results"]]
    assert s["pair_both_found"] == 1.0
    assert s["median_heldout_shrink_true_effect"] >= 0.8
    assert s["median_param_rel_error"] <= 0.15


def test_blind_validation_small_independent_plant():
    """CI's small `gap validate --plant independent`: a clean bus and a single effect of a bus
    simulated by tcdiag.plant (not the diagnosis's model). The clean bus must not be given a library
    effect; every number of the table is computed from the cases."""
    s = validate(cases=2, seed=7, plant="independent")
    assert s["n_clean"] == 1 and s["n_single"] == 1 and s["cases"] == 2
    clean = next(r for r in s["results"] if r["kind"] == "none")
    assert clean["answer"] in (["none"], ["unexplained"]), clean
    assert s["false_positive_rate"] == (0.0 if clean["answer"] == ["none"] else 1.0)
    single = next(r for r in s["results"] if r["kind"] == "single")
    assert single["true_effect_heldout_shrink"] is not None  # the true effect was a candidate and scored
    assert sum(sum(row.values()) for row in s["confusion"].values()) == 2
    assert all(r["plant"] == "independent" for r in s["results"])


def test_blind_validation_small_second_independent_plant():
    """CI's small `gap validate --plant independent-b`: a clean bus and a single effect of a bus
    simulated by tcdiag.plantb, the second plant written apart from the diagnosis's model and from
    tcdiag.plant. The cases are that plant's (its own unit), and the clean bus is given no library
    effect against the preset."""
    s = validate(cases=2, seed=3, plant="independent-b")
    assert s["n_clean"] == 1 and s["n_single"] == 1 and s["cases"] == 2
    assert all(r["plant"] == "independent-b" for r in s["results"])
    assert all("speedo_radius_m" in r["unit"] for r in s["results"])  # plant B's unit, not tcdiag.plant's
    clean = next(r for r in s["results"] if r["kind"] == "none")
    assert clean["answer"] in (["none"], ["unexplained"]), clean
    single = next(r for r in s["results"] if r["kind"] == "single")
    assert single["true_effect_heldout_shrink"] is not None


def test_cli_gap_validate_refuses_an_unknown_plant():
    r = subprocess.run([sys.executable, "-m", "tcdiag.cli", "gap", "validate", "--plant", "plant-c", "--cases", "1"],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert "independent-b" in r.stdout + r.stderr


def test_cli_gap_diagnose_writes_everything(tmp_path):
    r = subprocess.run([sys.executable, "-m", "tcdiag.cli", "gap", "diagnose", *map(str, OB), "-o", str(tmp_path), "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert sorted(s["effects"]) == ["converter_overrun", "engine_braking"]
    assert (tmp_path / "gap.json").exists() and (tmp_path / "residuals.parquet").exists()
    html = (tmp_path / "report.html").read_text()
    assert "engine_braking" in html and "plot-waterfall" in html and "plot-where" in html


def test_blind_validation_small_independent_plant_against_its_district():
    """CI's small `gap validate --plant independent --district 3`, the recommended use: three clean
    buses calibrate the type (learn its model correction, measure its objective floor), then a clean bus, a single effect
    and a cause outside the library, each diagnosed against the type."""
    s = validate(cases=3, seed=5, plant="independent", district=3)
    assert (s["n_clean"], s["n_single"], s["n_outside"]) == (1, 1, 1)
    fl = s["district_calibration"]["floor"]
    assert fl["buses"] == 3 and fl["overall"] > 0
    # the independent plant's form error is partly the type's: the correction learns it, and fitted on
    # two buses it removes part of the third's objective (gap/correction.py)
    corr = s["district_calibration"]["correction"]
    assert corr["buses"] == 3 and "motor_torque_nm" in corr["beta"]
    # every bus loses part of its objective to the correction the other two learned: measured 0.075,
    # 0.066, 0.19 (0.105, 0.064, 0.20 before the tyre's offset was read against the gearing, the
    # fifteenth session of issue 22; the answers the same)
    assert min(corr["removed_loo"].values()) > 0.05, corr["removed_loo"]
    assert s["clean_none"] == 1.0 and s["outside_unexplained"] == 1.0
    single = next(r for r in s["results"] if r["kind"] == "single")
    assert single["top1"] == single["effects"][0] and single["answer"] == single["effects"], single
    # the share above the floor is reported, and it is never less than the plain share
    assert single["true_effect_heldout_shrink_above_floor"] >= single["true_effect_heldout_shrink"] > 0.25
    assert s["median_heldout_shrink_true_effect_above_floor"] == single["true_effect_heldout_shrink_above_floor"]
    c = single["truth_ledger_shrink"]
    assert abs(c["reported"] - c["resimulated"]) <= 0.05 and abs(c["reported_above_floor"] - c["resimulated_above_floor"]) <= 0.05
