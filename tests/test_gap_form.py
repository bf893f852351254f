"""The type's model form fitted on the bus itself when no district calibration tells it
(tcdiag.gap.diagnose._fit_form, docs/gap.md method step 14).

Buses of the diagnosis's own model are synthesized with a drive converter of known capacity; the
diagnosis against the preset must find that capacity on the bus's own trips, leave the preset's
converter where the bus has it, keep an effect of the library (a payload) the library's, and stay
out of the way of a district calibration, which fits the form on its own buses.
"""

import pytest

from tcdiag.vehicle.params import load_vehicle

KW = dict(workers=1, pairs=False, align=False)


@pytest.fixture(scope="module")
def buses(tmp_path_factory):
    from tcdiag.synth.capture import synth_capture

    d = tmp_path_factory.mktemp("form")
    base = load_vehicle(None)
    out = {}
    low, fast = ("new_york_bus", "cbd_bus"), ("udds_hdv", "wvu_suburban")
    for name, veh, extra, cycles in (("preset", base, [], low),
                                     ("wide", base.replace("driveline", converter_capacity_factor=1.5), [], fast),
                                     ("heavy", base, ["payload_mass:kg=2500"], low)):
        trips = []
        for k, cyc in enumerate(cycles):
            p = d / f"{name}_{cyc}.log"
            synth_capture(cyc, p, effects=extra, vehicle=veh, seed=40 + k, bus=name)
            trips.append(p)
        out[name] = trips
    return out


def test_a_converter_other_than_the_presets_is_found_on_the_bus_itself(buses):
    """A converter 1.5 times the preset's capacity, on two faster cycles: the fit moves the model's
    towards it (not all the way: fitted beside the mass and the losses, part of it goes to them, a
    limit of what one bus's trips can separate) and the baseline's objective falls."""
    from tcdiag.gap.diagnose import diagnose

    s = diagnose(buses["wide"], effects=["payload_mass"], **KW).summary
    form = s["model_form"]
    assert set(form) == {"converter_capacity", "motor_linear_loss", "battery_polarization", "battery_lag_excess"}
    assert 1.15 < form["converter_capacity"]["value"] < 1.65
    assert form["converter_capacity"]["preset"] == pytest.approx(1.0)
    assert any("model form is fitted on this bus" in n for n in s["notes"])
    # the preset's own converter and motor: the fit leaves them (nearly) as they are
    s0 = diagnose(buses["preset"], effects=["payload_mass"], **KW).summary
    assert s0["model_form"]["converter_capacity"]["value"] == pytest.approx(1.0, abs=0.12)
    assert s0["model_form"]["motor_linear_loss"]["value"] == pytest.approx(0.0, abs=1.5)
    assert s0["model_form"]["battery_polarization"]["value"] == pytest.approx(0.0, abs=0.01)  # a plain resistance
    assert s0["model_form"]["battery_lag_excess"]["value"] == pytest.approx(0.0, abs=0.05)  # and no lag beyond it
    # and the fit lowers the baseline's objective where the converter differs
    s_off = diagnose(buses["wide"], effects=["payload_mass"], form=None, **KW).summary
    assert s_off["model_form"] is None
    assert s["gap"]["objective_before"] < 0.9 * s_off["gap"]["objective_before"]


def test_the_form_fit_leaves_an_effect_to_the_library(buses):
    """A 2.5 t payload on a bus with the preset's converter. Where the engine drives through the
    converter both its capacity and the mass set the motor's torque: fitted alone, the capacity
    takes the payload; fitted beside the library's parameters (as the diagnosis does), it stays the
    preset's and the payload is the library's, found and fitted."""
    from tcdiag.gap.calibrate import fit_joint
    from tcdiag.gap.diagnose import FORM_PARAMS, diagnose
    from tcdiag.gap.trips import load_trip

    base = load_vehicle(None)
    alone = fit_joint([load_trip(p, vehicle=base) for p in buses["heavy"]], base, FORM_PARAMS, workers=1, align=False)
    assert alone["converter_capacity"] < 0.85  # the capacity would stand in for the mass
    s = diagnose(buses["heavy"], effects=["payload_mass", "rolling_resistance", "accessory_load"], **KW).summary
    assert s["model_form"]["converter_capacity"]["value"] == pytest.approx(1.0, abs=0.12)
    assert s["effects"] == ["payload_mass"], s["ranking"][:3]
    assert s["fitted"]["payload_mass"]["value"] == pytest.approx(2500.0, rel=0.25)
    # without a district the candidates are ranked with the null bands' help (step 15), and one that
    # fails its signature (step 20: a 2.5 t payload's extra power read as an accessory load moving
    # only) after every other
    assert all(r.get("heldout_shrink_helped") is not None for r in s["ranking"])
    key = lambda r: (bool(r.get("signature_failed")), -r["heldout_shrink_helped"])  # noqa: E731
    assert [r["effect"] for r in s["ranking"]] == [r["effect"] for r in sorted(s["ranking"], key=key)]
    acc = next(r for r in s["ranking"] if r["effect"] == "accessory_load")
    assert acc.get("signature_failed") and s["ranking"][-1] is acc, acc.get("stop_reading")


def test_a_district_calibration_keeps_its_own_form(buses, tmp_path):
    """A vehicle from `gap calibrate` carries the type's form, fitted on its clean majority: the
    diagnosis does not fit it again on one bus (a floor or a correction in use says the same), nor
    ranks its candidates with the null bands' help."""
    from tcdiag.gap.calibrate import calibrated_vehicle, vehicle_toml
    from tcdiag.gap.diagnose import _is_district, diagnose

    base = load_vehicle(None)
    cal = calibrated_vehicle(base, {"converter_capacity": 1.5})
    assert _is_district(cal) and not _is_district(base)
    p = tmp_path / "vehicle.toml"
    p.write_text(vehicle_toml(cal))
    assert _is_district(load_vehicle(p))
    s = diagnose(buses["wide"], vehicle=str(p), effects=["payload_mass"], **KW).summary
    assert s["model_form"] is None
    # nor ranks with the bands' help, which stands in for the type's offsets a district knows
    assert all(r.get("heldout_shrink_helped") is None for r in s["ranking"])
    s = diagnose(buses["wide"], vehicle=str(p), effects=["payload_mass"], form=True, **KW).summary
    assert s["model_form"] is not None


def test_a_trip_the_model_cannot_run_leaves_the_vehicles_form_and_the_other_trip_diagnosed(buses):
    """One of two trips carries a pack temperature one sample short of its drive (what a truncated
    log can leave): the model refuses it. The form fit, which needs every trip, falls back to the
    vehicle's own form and says so; the diagnosis leaves the trip out, says why, and goes on with
    the other one, whose payload it still finds."""
    import dataclasses

    import numpy as np

    from tcdiag.gap.diagnose import diagnose
    from tcdiag.gap.trips import load_trip

    base = load_vehicle(None)
    good, bad = (load_trip(p, vehicle=base) for p in buses["heavy"])
    bad = dataclasses.replace(bad, battery_temp_c=np.full(bad.n_steps - 1, 25.0))
    s = diagnose([good, bad], effects=["payload_mass", "rolling_resistance"], **KW).summary
    assert s["model_form"] is None
    assert any("model form is not fitted" in n and "battery_temp_c" in n for n in s["notes"]), s["notes"]
    assert [f["trip"] for f in s["failed_trips"]] == [bad.name] and "battery_temp_c" in s["failed_trips"][0]["error"]
    assert [t["trip"] for t in s["trips"]] == [good.name]
    assert s["effects"] == ["payload_mass"], s["ranking"][:2]
