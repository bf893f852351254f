"""The converter physics against the seed's published numbers and its own fundamental relations."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tcdiag.converter import ConverterPhysics, Geometry, default_geometry, physics_for
from tcdiag.converter import fundamental as F
from tcdiag.converter.geometry import LOCATIONS, FlowPath
from tcdiag.errors import GeometryError

CV = physics_for(default_geometry())


def test_stall_torque_ratio_matches_allison():
    # seed: computed 2.0546, Allison publishes 2.05 for the TC-210
    op = CV.known_speeds(150.0, 0.0)
    assert abs(op.tr[0] - 2.05) < 0.01


def test_torque_ratio_follows_seed_fit_below_coupling():
    sr = np.linspace(0.0, 0.9, 91)
    op = CV.known_speeds(np.full_like(sr, 120.0), 120.0 * sr)
    trf = -0.5017 * sr**2 - 0.6634 * sr + 2.0546
    assert np.max(np.abs(op.tr - trf)) < 0.01


def test_coupling_point_near_seed_value():
    # Appendix 2 uses cp = 0.93; the stator reaction of Table 3-2's geometry vanishes at 0.926
    assert 0.90 < CV.coupling_point < 0.95
    c = CV.coef[1]
    q = float(CV._q_regime(1, 1.0, CV.coupling_point))
    tau_s = q * (c.ts_i + c.ts_t * CV.coupling_point) + c.ts_q * q * q
    assert abs(tau_s) < 1e-12


@pytest.mark.parametrize("regime,srs", [(1, [0.0, 0.2, 0.5, 0.8, 0.92]), (2, [0.93, 0.96, 0.999]), (3, [1.001, 1.2, 1.8, 3.0])])
def test_closed_form_solves_fundamental_compatibility(regime, srs):
    wi = 140.0
    for sr in srs:
        op = CV.known_speeds(wi, wi * sr)
        assert op.regime[0] == regime
        q = abs(op.Q[0])
        # residual of the fundamental (unsimplified) relations at the closed-form Q
        r = F.residual(default_geometry(), regime, q, wi, wi * sr)
        scale = default_geometry().rho * (wi * 0.1365) ** 2
        assert abs(r) < 1e-9 * scale
        tm = F.terms(default_geometry(), regime, q, wi, wi * sr)
        assert tm.tau_i == pytest.approx(op.tau_i[0], rel=1e-10, abs=1e-9)
        assert tm.tau_t == pytest.approx(op.tau_t[0], rel=1e-10, abs=1e-9)


def test_loss_equals_flow_times_pressure_losses_and_is_positive():
    g = default_geometry()
    sr = np.concatenate([np.linspace(0, 0.999, 300), np.linspace(1.001, 3, 300)])
    wi = np.full(sr.size, 160.0)
    op = CV.known_speeds(wi, wi * sr)
    for k in (1, 2, 3):
        m = op.regime == k
        q = np.abs(op.Q[m])
        tm = F.terms(g, k, q, wi[m], wi[m] * sr[m])
        # loss is a difference of two powers: compare on the scale of the power carried
        np.testing.assert_allclose(op.loss[m], q * tm.losses, rtol=0, atol=1e-8 * np.max(np.abs(op.tau_i[m] * wi[m])))
    assert np.all(op.loss >= -1e-9)


def test_torque_ratio_is_one_above_coupling():
    sr = np.array([0.94, 0.97, 1.05, 1.5, 2.2])
    op = CV.known_speeds(np.full(5, 100.0), 100.0 * sr)
    np.testing.assert_allclose(op.tau_t, op.tau_i, rtol=1e-12)
    assert np.all(op.Q[sr > 1] < 0) and np.all(op.Q[sr < 1] > 0)


def test_similarity_laws():
    sr = np.linspace(0, 2.5, 51)
    a = CV.known_speeds(np.full(51, 80.0), 80.0 * sr)
    b = CV.known_speeds(np.full(51, 240.0), 240.0 * sr)
    np.testing.assert_allclose(b.Q, 3 * a.Q, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(b.tau_i, 9 * a.tau_i, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(b.tr[sr != 1], a.tr[sr != 1], rtol=1e-10)


def test_continuity_at_coupling_point_and_sr_one():
    wi = 150.0
    cp = CV.coupling_point
    eps = 1e-9
    lo = CV.known_speeds([wi, wi], [wi * (cp - eps), wi * (cp + eps)]).as_dict()
    assert lo["regime"][0] == 1 and lo["regime"][1] == 2
    for key in ("Q", "tau_i", "tau_t", "loss"):
        assert abs(lo[key][0] - lo[key][1]) < 1e-5 * max(1.0, abs(lo[key][0]))
    op = CV.known_speeds([wi] * 3, [wi * (1 - 1e-9), wi, wi * (1 + 1e-9)])
    assert np.all(np.isfinite(op.Q)) and np.all(np.abs(op.Q) < 1e-3)
    assert np.all(np.abs(op.tau_i) < 0.05)
    assert op.Q[1] == 0.0 and op.tau_i[1] == 0.0


def test_zero_speeds_are_no_flow_not_nan():
    op = CV.known_speeds([0.0, 0.0], [0.0, 50.0])
    assert op.regime[0] == 0 and op.Q[0] == 0 and op.tau_i[0] == 0
    assert op.regime[1] == 3 and np.isfinite(op.tau_i[1]) and op.tau_i[1] < 0


def test_locked_state_has_no_loss():
    op = CV.known_speeds([100.0, 100.0], [100.0, 60.0], locked=[True, False])
    assert op.regime[0] == 4 and op.loss[0] == 0.0 and op.Q[0] == 0.0
    assert op.regime[1] == 1 and op.loss[1] > 0


def test_worked_example_of_vehicle_model_spec():
    # vehicle-model.md: turbine 1300 rpm, friction 60 + 0.03 rpm -> balance near 1070 rpm, ~92 N·m,
    # ~2 kW slip loss and ~10 kW engine braking
    from scipy.optimize import brentq

    wt = 1300 * math.pi / 30

    def bal(rpm):
        op = CV.known_speeds(rpm * math.pi / 30, wt)
        return -op.tau_i[0] - (60 + 0.03 * rpm)

    rpm = brentq(bal, 700, 1299)
    op = CV.known_speeds(rpm * math.pi / 30, wt)
    assert 1040 < rpm < 1100
    assert 85 < -op.tau_i[0] < 100
    assert 1.5e3 < op.loss[0] < 2.6e3
    assert 9e3 < (60 + 0.03 * rpm) * rpm * math.pi / 30 < 11.5e3


# -- geometry files ----------------------------------------------------------------------

def test_geometry_toml_round_trip(tmp_path):
    g = default_geometry()
    p = tmp_path / "g.toml"
    g.save(p)
    g2 = Geometry.load(p)
    assert g2 == g


def test_geometry_validation_names_bad_field(tmp_path):
    text = default_geometry().to_toml().replace("r_ix_m = 0.1365", "r_ix_m = -0.1", 1)
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(GeometryError, match="r_ix"):
        Geometry.load(p)
    p.write_text(default_geometry().to_toml().replace("area_te_m2 = 0.022\n", "", 1))
    with pytest.raises(GeometryError, match="area_te_m2"):
        Geometry.load(p)
    p.write_text(default_geometry().to_toml().replace("alpha_sx_deg = 75.0", "alpha_sx_deg = 95.0", 1))
    with pytest.raises(GeometryError, match="alpha_sx"):
        Geometry.load(p)


def test_angles_are_degrees_in_files_radians_inside():
    g = default_geometry()
    assert g.positive.alpha_ix == pytest.approx(math.radians(38))
    assert g.negative.alpha_sx == pytest.approx(math.radians(10))
    assert g.idle_speed == pytest.approx(73.3038, abs=1e-4)


# -- property tests over geometries near the preset ----------------------------------------

def _perturbed(angle_f, area_f, r_outer_f, r_inner_f):
    """A geometry near the TC-210: angles and areas ±20 % each, the two radii ±20 %.

    Radii keep the preset's structure: the impeller exit and turbine entrance share the outer
    radius, the four inner transitions share the inner radius, and the reversed flow passes the
    same physical points (primed entrance = unprimed exit). Without that the model's zero-flow
    point leaves SR = 1 (the stator's free vortex no longer meets the impeller blade speed).
    """
    g = default_geometry()
    ro = 0.1365 * r_outer_f
    ri = min(0.0778 * r_inner_f, 0.95 * ro)

    def path(fp: FlowPath, k0: int, outer_locs):
        kw = {}
        for j, loc in enumerate(LOCATIONS):
            kw[f"r_{loc}"] = ro if loc in outer_locs else ri
            kw[f"alpha_{loc}"] = getattr(fp, f"alpha_{loc}") * angle_f[k0 + j]
            kw[f"area_{loc}"] = getattr(fp, f"area_{loc}") * area_f[k0 + j]
        return FlowPath(**kw)

    return Geometry(path(g.positive, 0, ("ix", "te")), path(g.negative, 6, ("ie", "tx")), g.rho, g.cf, g.idle_speed, name="perturbed")


twelve = st.lists(st.floats(0.8, 1.2), min_size=12, max_size=12)
angles = st.lists(st.floats(0.8, 1.15), min_size=12, max_size=12)


@settings(max_examples=40, deadline=None)
@given(angles, twelve, st.floats(0.8, 1.2), st.floats(0.8, 1.2), st.floats(60.0, 300.0))
def test_properties_hold_for_perturbed_geometries(af, arf, ro, ri, wi):
    g = _perturbed(af, arf, ro, ri)
    cv = ConverterPhysics(g)
    sr = np.concatenate([np.linspace(0.0, 0.999, 120), np.linspace(1.001, 2.5, 120)])
    op = cv.known_speeds(np.full(sr.size, wi), wi * sr)
    assert np.all(np.isfinite(op.Q))
    # losses are non-negative in every regime
    assert np.all(op.loss >= -1e-9 * np.maximum(1.0, np.abs(op.tau_i * wi)))
    # the closed form satisfies the fundamental compatibility condition
    for k in (1, 2, 3):
        m = np.flatnonzero(op.regime == k)[::17]
        if m.size:
            r = F.residual(g, k, np.abs(op.Q[m]), wi, wi * sr[m])
            assert np.all(np.abs(r) < 1e-7 * g.rho * (wi * 0.2) ** 2)
    # similarity: doubling the speeds scales Q by 2 and torques by 4
    op2 = cv.known_speeds(np.full(sr.size, 2 * wi), 2 * wi * sr)
    np.testing.assert_allclose(op2.Q, 2 * op.Q, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(op2.tau_t, 4 * op.tau_t, rtol=1e-9, atol=1e-9)
    # continuity through the coupling point and SR = 1
    cp = cv.coupling_point
    pts = cv.known_speeds(np.full(4, wi), wi * np.array([cp - 1e-9, cp + 1e-9, 1 - 1e-9, 1 + 1e-9]))
    assert abs(pts.Q[0] - pts.Q[1]) < 1e-6 * max(abs(pts.Q[0]), 1e-3)
    assert abs(pts.Q[2]) < 1e-3 and abs(pts.Q[3]) < 1e-3
