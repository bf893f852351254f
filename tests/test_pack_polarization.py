"""The pack's RC branch (Battery.polarization_share: the Thevenin circuit's polarization) and how the
diagnosis fits it as a part of the bus type's model form (docs/gap.md, fourteenth session).

Checked against the circuit's own law (a step of current: R₀·I at once, R·I once the branch has
charged, with the branch's time constant), the exact first-order recurrence, the energy balance of
every step, and buses of the diagnosis's own model synthesized with a known split: the joint fit
must find both the resistance and its split (coordinate descent alone stops between them), and the
form fitted on the bus may move the pack's resistance into the branch but never add to it: an aged
pack stays the library's effect.
"""

import numpy as np
import pytest

from tcdiag.vehicle.effects import RunConfig
from tcdiag.vehicle.model import BusModel, first_order_lag
from tcdiag.vehicle.params import load_vehicle


def _loop(x, dt, tau):
    y, s = np.zeros_like(x), 0.0
    for i in range(x.size):
        a = np.exp(-dt[i] / tau)
        s = a * s + (1 - a) * x[i]
        y[i] = s
    return y


def test_the_lag_is_the_exact_first_order_recurrence():
    rng = np.random.default_rng(3)
    n = 30_000  # 3,000 s at 10 Hz: 75 time constants, beyond one closed-form chunk's range
    x = rng.normal(100.0, 80.0, n)
    dt = np.full(n, 0.1)
    dt[5_000] = 60.0   # a dropout: the branch relaxes over it
    dt[9_000] = 5e4    # a gap of half a day: the branch forgets everything
    dt[12_000:12_010] = 0.0  # repeated stamps
    tau = 40.0
    y = first_order_lag(x, dt, tau)
    np.testing.assert_allclose(y, _loop(x, dt, tau), rtol=1e-9, atol=1e-9)
    # a step settles to its value with the time constant
    s = first_order_lag(np.ones(4001), np.full(4001, 0.1), tau)
    assert s[399] == pytest.approx(1 - np.exp(-1.0), rel=1e-9) and s[-1] == pytest.approx(1.0, abs=1e-4)
    assert first_order_lag(np.zeros(0), 0.1, tau).size == 0


def _step(veh, kw=40.0, n=4000, dt=0.1):
    p = np.r_[np.zeros(100), np.full(n - 100, kw * 1e3)]
    I, soc, ocv, v, p_chem, p_r = BusModel(RunConfig(vehicle=veh))._battery(p, np.full(n, dt))
    return p, I, ocv, v, p_chem, p_r


@pytest.mark.parametrize("share", [0.0, 0.4])
def test_a_step_of_current_sags_by_R0_at_once_and_by_R_after_the_branch_has_charged(share):
    base = load_vehicle(None)
    veh = base.replace("battery", polarization_share=share)
    R = veh.battery.resistance_ohm
    tau = veh.battery.polarization_tau_s
    p, I, ocv, v, p_chem, p_r = _step(veh)
    r_app = (ocv - v)[100:] / I[100:]  # the apparent resistance after the step
    t = (np.arange(r_app.size) + 1) * 0.1
    # the branch charged through each step (the current is not quite a step: the OCV falls as the
    # pack discharges, 40 kW draws a little more current by the end, which the branch follows)
    want = R * (1 - share) + R * share * (1 - np.exp(-t / tau))
    np.testing.assert_allclose(r_app, want, rtol=2e-3)
    assert r_app[0] == pytest.approx(R * (1 - share), rel=3e-3)  # at once: the ohmic part
    assert r_app[-1] == pytest.approx(R, rel=2e-3)
    # every step's energy: what the cells give is what the terminals take plus what the pack loses
    np.testing.assert_allclose(p_chem - p_r, I * v, rtol=1e-12, atol=1e-6)
    np.testing.assert_allclose(I * v, p, rtol=1e-9, atol=1e-3)
    if share == 0.0:  # the plain resistance: the preset's pack, as before the branch
        np.testing.assert_allclose(p_r, I * I * R, rtol=1e-12)


def test_ageing_and_temperature_scale_both_parts():
    base = load_vehicle(None).replace("battery", polarization_share=0.4)
    from tcdiag.vehicle.effects import apply_effects

    aged = apply_effects(RunConfig(vehicle=base), [("battery_resistance", {"factor": 2.0})]).vehicle
    _, I1, ocv1, v1, *_ = _step(base)
    _, I2, ocv2, v2, *_ = _step(aged)
    r1, r2 = (ocv1 - v1)[100:] / I1[100:], (ocv2 - v2)[100:] / I2[100:]
    np.testing.assert_allclose(r2, 2 * r1, rtol=3e-3)  # the same curve, twice as deep
    assert aged.battery.polarization_share == 0.4


@pytest.fixture(scope="module")
def buses(tmp_path_factory):
    """Buses whose pack has 40 % of its resistance in the RC branch, clean and aged (× 2), and one
    with half of it there on two other cycles."""
    from tcdiag.synth.capture import synth_capture

    d = tmp_path_factory.mktemp("rc")
    base = load_vehicle(None)
    out = {}
    for name, share, extra, cycles in (("clean", 0.4, [], ("udds_hdv", "new_york_bus")),
                                       ("aged", 0.4, ["battery_resistance:factor=2.0"], ("udds_hdv", "new_york_bus")),
                                       ("half", 0.5, [], ("wvu_suburban", "cbd_bus"))):
        out[name] = []
        for k, cyc in enumerate(cycles):
            p = d / f"{name}_{cyc}.log"
            synth_capture(cyc, p, effects=extra, vehicle=base.replace("battery", polarization_share=share), seed=60 + k, bus=name)
            out[name].append(p)
    return out


def test_the_joint_fit_finds_the_resistance_and_its_split_together(buses, monkeypatch):
    """Fitted on the preset (a plain 0.10 Ω) beside every parameter a calibration fits, the pack with
    half its resistance in the branch is 1.0 × with R₁ = 0.05 Ω. One parameter after the other the
    fit stops in the valley between the two (their responses nearly collinear): 0.72 × and 0.023 Ω
    on these trips. The pair is fitted on a grid of both (calibrate.PAIRED); it lands a fine-grid
    step or so low in the factor (0.94 ×: the maps are linear interpolations of a response that
    is not quite linear, through the current's feedback)."""
    from tcdiag.gap import calibrate
    from tcdiag.gap.trips import load_trip

    base = load_vehicle(None)
    trips = [load_trip(p, vehicle=base) for p in buses["half"]]
    got = calibrate.fit_joint(trips, base, calibrate.PARAMS, workers=1, align=False)
    assert got["battery_resistance"] == pytest.approx(1.0, abs=0.08)
    assert got["battery_polarization"] == pytest.approx(0.05, abs=0.006)
    monkeypatch.setattr(calibrate, "PAIRED", ())
    alone = calibrate.fit_joint(trips, base, calibrate.PARAMS, workers=1, align=False)
    assert alone["battery_polarization"] < 0.035 and alone["battery_resistance"] < 0.8, alone


def test_the_form_on_the_bus_moves_the_resistance_into_the_branch_and_never_adds_to_it(buses):
    """On the bus itself (no district) the split is fitted with the pack's resistance held at the
    vehicle's (diagnose.FORM_HELD): the clean bus's branch is found (0.04 Ω of the preset's 0.10),
    and the aged pack's form stays a plain resistance (a branch would lower the ohmic part where the
    pack needs more of it): the ageing is the library's battery_resistance, found."""
    from tcdiag.gap.diagnose import diagnose

    kw = dict(workers=1, pairs=False, align=False, effects=["battery_resistance", "payload_mass", "accessory_load"])
    clean = diagnose(buses["clean"], **kw).summary
    aged = diagnose(buses["aged"], **kw).summary
    assert clean["model_form"]["battery_polarization"]["value"] == pytest.approx(0.04, abs=0.008), clean["model_form"]
    assert clean["model_form"]["battery_polarization"]["preset"] == pytest.approx(0.0)
    assert aged["model_form"]["battery_polarization"]["value"] < 0.01, aged["model_form"]
    assert clean["effects"] == ["none"], clean["ranking"][:2]
    assert aged["effects"] == ["battery_resistance"], aged["ranking"][:2]
    # fitted as a plain resistance, the aged branch shows only in part: 1.55 here, short of the 2 its
    # whole resistance was raised by (what holding the level costs an aged pack with a branch)
    assert 1.4 < aged["fitted"]["battery_resistance"]["value"] < 2.2
