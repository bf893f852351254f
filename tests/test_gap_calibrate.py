"""The district-calibrated baseline (tcdiag.gap.calibrate), checked on buses whose type is known.

Three buses of one type that is not the preset (1.2 t heavier, a 1.5 kW base load) are synthesized
by the vehicle model; a third of them also carries a real effect (a rolling resistance 60 % above
the type's). The calibration must find the type's mass and base load, and the median over buses
must keep the one bus's effect out of the type.
"""

import json

import pytest

from tcdiag.gap.calibrate import CalibrationError, calibrate, vehicle_toml, write_calibration
from tcdiag.vehicle.params import load_vehicle

TYPE_KG, TYPE_KW = 1200.0, 1.5


@pytest.fixture(scope="module")
def district(tmp_path_factory):
    from tcdiag.synth.capture import synth_capture

    d = tmp_path_factory.mktemp("district")
    base = load_vehicle(None)
    typ = base.replace("body", mass_kg=base.body.mass_kg + TYPE_KG).replace("control", accessory_kw=TYPE_KW)
    buses = {}
    for k, extra in enumerate(([], [], ["rolling_resistance:crr=0.0128"])):
        p = d / f"bus{k}_new_york_bus.log"
        synth_capture("new_york_bus", p, effects=extra, vehicle=typ, seed=10 + k, bus=f"bus-{k}")
        q = d / f"bus{k}_cbd_bus.log"
        synth_capture("cbd_bus", q, effects=extra, vehicle=typ, seed=20 + k, bus=f"bus-{k}")
        buses[f"bus-{k}"] = [str(p), str(q)]
    veh, report = calibrate(buses, workers=1)
    return base, veh, report, d


def test_the_types_mass_and_base_load_are_found(district):
    base, veh, report, _ = district
    assert veh.body.mass_kg - base.body.mass_kg == pytest.approx(TYPE_KG, abs=400.0)
    assert veh.control.accessory_kw == pytest.approx(TYPE_KW, abs=0.3)
    # per bus too, each on its own trips
    for bus, vals in report["per_bus"].items():
        assert vals["accessory_load"] == pytest.approx(TYPE_KW, abs=0.4), bus


def test_the_types_model_form_is_found_and_kept_out_of_the_library(district):
    """The converter's capacity and the inverter's linear loss are the type's (calibrated), never a
    diagnosis of one bus; a type that has the preset's converter and motor keeps them."""
    from tcdiag.gap.diagnose import GapError, diagnose
    from tcdiag.vehicle.effects import LIBRARY, SPECS

    base, veh, report, d = district
    assert veh.driveline.converter_capacity_factor == pytest.approx(1.0, abs=0.1)
    assert report["values"]["motor_linear_loss"] == pytest.approx(0.0, abs=1.5)  # the type has none
    assert report["values"]["battery_polarization"] == pytest.approx(0.0, abs=0.01)  # nor an RC branch
    assert veh.battery.polarization_share == pytest.approx(0.0, abs=0.1)
    form = {"converter_capacity", "motor_linear_loss", "battery_polarization", "battery_lag_excess"}
    assert {n for n in SPECS if SPECS[n].calibration_only} == form
    assert not set(LIBRARY) & form
    # the lag beyond the resistance is the form on the bus only: a district fits the pack's level
    from tcdiag.gap.calibrate import PARAMS

    assert "battery_lag_excess" not in PARAMS and "battery_lag_excess" not in report["values"]
    with pytest.raises(GapError, match="unknown effect"):
        diagnose([d / "bus0_new_york_bus.log", d / "bus0_cbd_bus.log"], effects="converter_capacity")


def test_one_buses_effect_stays_out_of_the_type(district):
    base, veh, report, _ = district
    crr = {b: v["rolling_resistance"] for b, v in report["per_bus"].items()}
    assert crr["bus-2"] > max(crr["bus-0"], crr["bus-1"]) + 0.002  # the bus with the effect shows it
    assert veh.body.crr == pytest.approx(base.body.crr, rel=0.12)  # the median does not


def test_the_calibrated_vehicle_is_a_vehicle_file_the_diagnosis_reads(district, tmp_path):
    _, veh, report, _ = district
    paths = write_calibration(veh, report, tmp_path)
    assert load_vehicle(paths["vehicle"]) == veh
    rep = json.loads((tmp_path / "calibration.json").read_text())
    assert rep["buses"] == 3 and set(rep["values"]) == set(report["values"])
    assert vehicle_toml(load_vehicle(paths["vehicle"])) == vehicle_toml(veh)


def test_too_few_buses_is_an_error(district):
    with pytest.raises(CalibrationError, match="at least 3 buses"):
        calibrate({"a": [], "b": []})


def test_cli_calibrate_groups_by_bus_and_writes_the_vehicle(district, tmp_path):
    import subprocess
    import sys

    _, veh, _, d = district
    caps = sorted(str(p) for p in d.glob("bus*.log"))
    r = subprocess.run([sys.executable, "-m", "tcdiag", "gap", "calibrate", *caps, "-o", str(tmp_path / "cal"), "--workers", "1",
                        "--json"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads(r.stdout)
    assert rep["buses"] == 3 and sorted(rep["per_bus"]) == ["bus-0", "bus-1", "bus-2"]  # from the captures' sidecars
    assert load_vehicle(tmp_path / "cal" / "vehicle.toml") == veh  # the same as the library's calibration
    # the diagnosis reads the type's floor from the calibration beside the vehicle; --no-floor does not
    bus0 = [str(d / "bus0_new_york_bus.log"), str(d / "bus0_cbd_bus.log")]
    for flag, has in (([], True), (["--no-floor"], False)):
        r = subprocess.run([sys.executable, "-m", "tcdiag", "gap", "diagnose", *bus0, "--vehicle", str(tmp_path / "cal" / "vehicle.toml"),
                            "--effects", "accessory_load,payload_mass", "--workers", "1", "--json", *flag],
                           capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, r.stderr[-2000:]
        assert (json.loads(r.stdout)["gap"]["objective_floor_heldout"] is not None) is has, flag
    r = subprocess.run([sys.executable, "-m", "tcdiag", "gap", "calibrate", *caps[:4], "-o", str(tmp_path / "two")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "at least 3 buses" in r.stderr


def test_the_calibration_measures_the_types_floor_and_the_diagnosis_reads_it(district, tmp_path):
    """What the model's form leaves on the type's buses against the calibrated type (gap/floor.py):
    written with the calibration, read back with its vehicle.toml, used and reported by the diagnosis."""
    from tcdiag.gap.calibrate import read_floor
    from tcdiag.gap.diagnose import diagnose

    _, veh, report, d = district
    fl = report["floor"]
    assert fl["buses"] == 3 and fl["overall"] > 0 and fl["bins"]
    assert set(fl["clean_ratio_loo"]) == {"bus-0", "bus-1", "bus-2"}
    # a bin's rate is the median over the buses: never outside their range
    assert all(v >= 0 for v in fl["bins"].values())
    paths = write_calibration(veh, report, tmp_path)
    assert read_floor(paths["vehicle"]) == json.loads(json.dumps(fl))
    assert read_floor(None) is None and read_floor("ic_bus_phev") is None
    g = diagnose([d / "bus0_new_york_bus.log", d / "bus0_cbd_bus.log"], vehicle=paths["vehicle"], workers=1,
                 effects=["accessory_load", "payload_mass"], pairs=False, correction=None)
    gp = g.summary["gap"]
    assert gp["objective_floor_heldout"] is not None and gp["objective_floor_heldout"] > 0
    assert sum(t["objective_floor"] for t in g.summary["trips"]) == pytest.approx(gp["objective_floor_heldout"])
    assert any("objective floor" in n for n in g.summary["notes"])
    # the same vehicle as a Vehicle object: no floor unless given
    g2 = diagnose([d / "bus0_new_york_bus.log", d / "bus0_cbd_bus.log"], vehicle=veh, workers=1,
                  effects=["accessory_load", "payload_mass"], pairs=False)
    assert g2.summary["gap"]["objective_floor_heldout"] is None
    assert g2.summary["gap"]["objective_before"] == pytest.approx(gp["objective_before"])


def test_the_calibration_learns_the_model_correction_and_the_diagnosis_subtracts_it(district, tmp_path):
    """The type's model correction (gap/correction.py): chosen bus-out, written with the
    calibration, read back with its vehicle.toml and subtracted from every simulation's residuals.
    On buses of the diagnosis's own model there is little form error to share: it removes little."""
    from tcdiag.gap.calibrate import read_correction
    from tcdiag.gap.correction import FEATURES
    from tcdiag.gap.diagnose import diagnose

    _, veh, report, d = district
    corr = report["correction"]
    assert corr["buses"] == 3 and corr["features"] == list(FEATURES)
    assert set(corr["removed_loo"]) == {"bus-0", "bus-1", "bus-2"}
    assert all(v is not None and -0.05 < v < 0.35 for v in corr["removed_loo"].values()), corr["removed_loo"]
    assert set(corr["beta"]) == set(corr["ridge"]) and corr["beta"], corr["channels"]
    paths = write_calibration(veh, report, tmp_path)
    assert read_correction(paths["vehicle"]) == json.loads(json.dumps(corr))
    assert read_correction(None) is None and read_correction("ic_bus_phev") is None
    trips = [d / "bus0_new_york_bus.log", d / "bus0_cbd_bus.log"]
    kw = dict(workers=1, effects=["accessory_load", "payload_mass"], pairs=False, floor=None)
    g = diagnose(trips, vehicle=paths["vehicle"], **kw)
    g0 = diagnose(trips, vehicle=paths["vehicle"], correction=None, **kw)
    assert any("model correction" in n for n in g.summary["notes"])
    assert not any("model correction" in n for n in g0.summary["notes"])
    J, J0 = g.summary["gap"]["objective_before"], g0.summary["gap"]["objective_before"]
    assert J < J0  # bus-0 is one of the district's: the type's form error it shares goes
    # the same answer on a bus of the model's own type
    assert g.summary["effects"] == g0.summary["effects"]


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_a_correction_of_the_drive_is_subtracted_from_every_simulation_alike(district, sign):
    """A correction made by hand to look like a payload (motor torque in proportion to the
    acceleration, ±150 N·m per m/s²) is the type's form error on this drive: subtracted alike from
    every simulation of the trip, it moves the payload the bus is fitted with the other way (the
    model is told it under-reads the torque an acceleration takes, so the bus needs less mass),
    and by a good part of the mass it stands for: the correction moves the motor's torque only,
    while a payload also moves the battery's power wherever the motor accelerates the bus, so the
    fit settles between the two (with the converter's drive out of the objective, docs/gap.md step
    2d, 500-600 kg of the 1,460 each way, on the 100-kg grid of the fit; 1,100 kg with it weighed)."""
    from tcdiag.gap.correction import FEATURES, check
    from tcdiag.gap.diagnose import diagnose

    _, veh, _, d = district
    k = len(FEATURES)
    beta = [0.0] * k
    beta[FEATURES.index("a")] = sign * 150.0
    corr = check({"features": list(FEATURES), "mean": [0.0] * k, "scale": [1.0] * k, "lo": [-1e9] * k, "hi": [1e9] * k,
                  "beta": {"motor_torque_nm": beta}, "buses": 0})
    trips = [d / "bus0_new_york_bus.log", d / "bus0_cbd_bus.log"]
    kw = dict(workers=1, effects=["payload_mass"], pairs=False, floor=None, calibrate=False)
    g = diagnose(trips, vehicle=veh, correction=corr, **kw).summary
    g0 = diagnose(trips, vehicle=veh, correction=None, **kw).summary
    kg, kg0 = g["ranking"][0]["params"]["kg"], g0["ranking"][0]["params"]["kg"]
    # 150 N·m at the motor per m/s²: the motor's torque to the wheel (its ratio over the wheel radius)
    # divided by the acceleration is the mass it stands for
    assert sign * (kg0 - kg) > 0, (kg, kg0)  # the other way, and by a good part of what it stands for:
    stands_for = 150.0 * veh.driveline.final_drive / veh.body.wheel_radius_m
    assert 0.3 * stands_for < abs(kg0 - kg) < 1.2 * stands_for, (kg, kg0, stands_for)


def test_a_broken_floor_in_a_calibration_is_named(tmp_path, district):
    from tcdiag.gap.calibrate import read_floor

    _, veh, report, _ = district
    paths = write_calibration(veh, {**report, "floor": {"bins": {}}}, tmp_path)
    with pytest.raises(CalibrationError, match="calibration.json: the objective floor needs"):
        read_floor(paths["vehicle"])
    (tmp_path / "calibration.json").write_text("{not json")
    with pytest.raises(CalibrationError, match="cannot be read"):
        read_floor(paths["vehicle"])


def test_cli_a_broken_calibration_beside_the_vehicle_is_one_line(district, tmp_path):
    import subprocess
    import sys

    _, veh, report, d = district
    paths = write_calibration(veh, report, tmp_path)
    (tmp_path / "calibration.json").write_text("{broken")
    r = subprocess.run([sys.executable, "-m", "tcdiag", "gap", "diagnose", str(d / "bus0_cbd_bus.log"), "--vehicle", paths["vehicle"]],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr + r.stdout, r.stderr[-2000:]
    assert "calibration.json: cannot be read" in r.stderr + r.stdout
