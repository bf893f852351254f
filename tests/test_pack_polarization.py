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
    """Buses whose pack has 40 % of its resistance in the RC branch, clean and aged (× 2), one
    with half of it there on two other cycles, one whose pack is 1.4 × the preset's with all of
    the excess in the branch (R₀ 0.06, R₁ 0.08 Ω: a pack of another type, not an aged one), and a
    plain pack (no branch) aged 1.5 ×."""
    from tcdiag.synth.capture import synth_capture

    d = tmp_path_factory.mktemp("rc")
    base = load_vehicle(None)
    out = {}
    for name, share, extra, cycles in (("clean", 0.4, [], ("udds_hdv", "new_york_bus")),
                                       ("aged", 0.4, ["battery_resistance:factor=2.0"], ("udds_hdv", "new_york_bus")),
                                       ("half", 0.5, [], ("wvu_suburban", "cbd_bus")),
                                       ("excess", 0.08 / 0.14, [], ("udds_hdv", "new_york_bus")),
                                       ("aged_plain", 0.0, ["battery_resistance:factor=1.5"], ("udds_hdv", "new_york_bus"))):
        out[name] = []
        r = 0.14 if name == "excess" else base.battery.resistance_ohm
        for k, cyc in enumerate(cycles):
            p = d / f"{name}_{cyc}.log"
            synth_capture(cyc, p, effects=extra, vehicle=base.replace("battery", polarization_share=share, resistance_ohm=r),
                          seed=60 + k, bus=name)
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
    pack needs more of it), with no excess lag (its level beyond the band): the ageing is the
    library's battery_resistance, found."""
    from tcdiag.gap.diagnose import diagnose

    kw = dict(workers=1, pairs=False, align=False, effects=["battery_resistance", "payload_mass", "accessory_load"])
    clean = diagnose(buses["clean"], **kw).summary
    aged = diagnose(buses["aged"], **kw).summary
    assert clean["model_form"]["battery_polarization"]["value"] == pytest.approx(0.04, abs=0.008), clean["model_form"]
    assert clean["model_form"]["battery_polarization"]["preset"] == pytest.approx(0.0)
    assert clean["model_form"]["battery_lag_excess"]["value"] < 0.04, clean["model_form"]  # none needed
    assert aged["model_form"]["battery_polarization"]["value"] < 0.01, aged["model_form"]
    # the aged pack's level, fitted free beside the form, is an aged pack's (1.90 × here): its
    # sag is no lag of the type's (without this gate the excess took it: 0.25 here)
    assert aged["model_form"]["battery_lag_excess"]["value"] == 0.0, aged["model_form"]
    assert any("an aged pack's" in n and "battery_lag_excess held at 0" in n for n in aged["notes"]), aged["notes"]
    assert not any("battery_lag_excess held at 0" in n for n in clean["notes"]), clean["notes"]
    assert clean["effects"] == ["none"], clean["ranking"][:2]
    assert aged["effects"] == ["battery_resistance"], aged["ranking"][:2]
    # fitted as a plain resistance, the aged branch shows only in part: 1.55 here, short of the 2 its
    # whole resistance was raised by (what holding the level costs an aged pack with a branch)
    assert 1.4 < aged["fitted"]["battery_resistance"]["value"] < 2.2


def test_the_form_on_the_bus_adds_to_the_branch_the_lag_beyond_the_resistance(buses):
    """A pack 1.4 × the preset's, the excess all in the branch (R₀ 0.06, R₁ 0.08 Ω against the preset's
    plain 0.10 Ω): with the resistance held, the share alone can only move 0.04 of 0.10 into the
    branch, and the excess lag stays (plant B's packs, fifteenth session of issue 22). The form's
    battery_lag_excess adds it (up to half the resistance again): found near 0.4, the pack not
    taken for an aged one (its ohmic part 0.6 ×), and the bus is clean."""
    from tcdiag.gap.diagnose import diagnose

    kw = dict(workers=1, pairs=False, align=False, effects=["battery_resistance", "payload_mass", "accessory_load"])
    s = diagnose(buses["excess"], **kw).summary
    f = s["model_form"]
    assert f["battery_lag_excess"]["value"] == pytest.approx(0.4, abs=0.07), f
    assert not any("battery_lag_excess held at 0" in n for n in s["notes"]), s["notes"]
    assert f["battery_lag_excess"]["preset"] == 0.0
    # the branch as the model ends with it: R₁ = m + x·R of R (1 + x)
    r1 = f["battery_polarization"]["value"] + f["battery_lag_excess"]["value"] * 0.10
    assert r1 == pytest.approx(0.08, abs=0.012), f
    assert s["effects"] == ["none"], s["ranking"][:2]


def test_the_lag_excess_adds_to_the_branch_and_to_the_resistance_alike():
    """battery_lag_excess x on a pack of R with R₁ = s·R: R becomes (1 + x) R, R₁ becomes s·R + x·R,
    the ohmic part (1 − s) R is unchanged."""
    from tcdiag.vehicle.effects import apply_effects

    base = load_vehicle(None)
    cfg = apply_effects(RunConfig(vehicle=base), [("battery_polarization", {"ohm": 0.04}), ("battery_lag_excess", {"share": 0.2})])
    b = cfg.vehicle.battery
    assert b.resistance_ohm == pytest.approx(0.12)
    assert b.polarization_share * b.resistance_ohm == pytest.approx(0.06)
    assert (1 - b.polarization_share) * b.resistance_ohm == pytest.approx(0.06)


def test_an_aged_pack_without_a_branch_keeps_no_excess_lag(buses):
    """A plain pack aged 1.5 × (the model plant's aged packs: no branch): with its level free beside
    the form its ohmic part lies beyond the resistance's band though the whole stays under
    diagnose.AGED_PACK_FACTOR, so the excess is held at 0 (with the level held, the excess takes its
    sag at the bound) and the ageing is the library's battery_resistance, found."""
    from tcdiag.gap import diagnose as D

    assert D.AGED_PACK_FACTOR > 1.5
    kw = dict(workers=1, pairs=False, align=False, effects=["battery_resistance", "payload_mass", "accessory_load"])
    s = D.diagnose(buses["aged_plain"], **kw).summary
    assert s["model_form"]["battery_lag_excess"]["value"] == 0.0, s["model_form"]
    assert any("ohmic resistance" in n and "battery_lag_excess held at 0" in n for n in s["notes"]), s["notes"]
    assert s["effects"] == ["battery_resistance"], s["ranking"][:2]
    assert s["fitted"]["battery_resistance"]["value"] == pytest.approx(1.5, abs=0.2)


def test_the_aged_pack_gate_reads_the_whole_and_the_ohmic_part():
    """_aged_pack: a whole resistance at AGED_PACK_FACTOR or an ohmic part beyond the band is aged; a
    pack of 1.4 × whose difference sits in the branch (ohmic 0.8 ×) is not."""
    from tcdiag.gap import diagnose as D

    veh = load_vehicle(None)
    r = veh.battery.resistance_ohm
    assert D._aged_pack({"battery_resistance": D.AGED_PACK_FACTOR, "battery_polarization": 0.9 * r}, veh)[0]
    assert D._aged_pack({"battery_resistance": 1.4, "battery_polarization": 0.0}, veh)[0]
    assert not D._aged_pack({"battery_resistance": 1.4, "battery_polarization": 0.6 * r}, veh)[0]
    assert not D._aged_pack({"battery_resistance": 1.0, "battery_polarization": 0.0}, veh)[0]
    assert D._aged_pack({"battery_resistance": 1.3, "battery_polarization": 0.04 * r}, veh)[0]  # ohmic 1.26
