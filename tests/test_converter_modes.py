"""The four application modes, the curve fits and the ADVISOR baseline."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from tcdiag.converter import get_model, solve
from tcdiag.converter import curvefit as CF
from tcdiag.converter.lookup import load_advisor
from tcdiag.converter.characteristics import error_bands, fast_vs_exact
from tcdiag.errors import IndeterminateModeError

PHYS = get_model("physics")
RNG = np.random.default_rng(20261212)


def _points(n=20000):
    wi = RNG.uniform(40.0, 300.0, n)
    sr = np.concatenate([RNG.uniform(0.0, 2.5, n - 6), [0.0, 0.5, PHYS.coupling_point, 0.999, 1.001, 2.5]])
    return wi, sr * wi


def test_exact_known_turbine_inverts_known_speeds():
    wi, wt = _points()
    op = PHYS.known_speeds(wi, wt)
    kt = PHYS.known_turbine(op.tau_t, wt, idle_floor=False)
    np.testing.assert_allclose(kt.omega_i, wi, rtol=1e-9)
    ok = np.abs(op.tau_i) > 1e-6
    np.testing.assert_allclose(kt.tau_i[ok], op.tau_i[ok], rtol=1e-9)
    np.testing.assert_array_equal(kt.regime, op.regime)


def test_exact_known_impeller_inverts_known_speeds():
    wi, wt = _points()
    op = PHYS.known_speeds(wi, wt)
    ki = PHYS.known_impeller(op.tau_i, wi)
    # relative to the impeller speed: at stall ω_t → 0 and τ_i is flat in ω_t (ill-conditioned)
    np.testing.assert_allclose(ki.omega_t, wt, rtol=1e-9, atol=1e-9 * wi.max())
    ok = np.abs(op.tau_t) > 1e-6
    np.testing.assert_allclose(ki.tau_t[ok], op.tau_t[ok], rtol=1e-8)


def test_idle_floor_of_known_turbine():
    idle = PHYS.geom.idle_speed
    op = PHYS.known_turbine([5.0, -3.0], [10.0, 60.0], idle_floor=True)
    assert np.all(op.omega_i == pytest.approx(idle))
    assert op.tau_t[0] == 5.0 and op.tau_t[1] == -3.0
    # τ_i = τ_t / TR(SR at idle): Appendix 2's rule
    tr = PHYS.known_speeds(idle, 10.0).tr[0]
    assert op.tau_i[0] == pytest.approx(5.0 / tr)


def test_known_torques_is_indeterminate():
    for model in ("physics", "curvefit", "seed-curvefit", "advisor-lookup"):
        with pytest.raises(IndeterminateModeError, match="torque ratio is identically 1"):
            solve("known-torques", model=model, tau_i=100.0, tau_t=100.0)


def test_solve_checks_its_knowns():
    with pytest.raises(ValueError, match="missing omega_t"):
        solve("known-speeds", omega_i=100.0)
    with pytest.raises(ValueError, match="over-determine"):
        solve("known-turbine", tau_t=10.0, omega_t=50.0, omega_i=70.0)
    with pytest.raises(ValueError, match="unknown converter model"):
        solve("known-speeds", model="nope", omega_i=1.0, omega_t=1.0)


def test_regenerated_fits_reach_seed_r2():
    fs = CF.generate()
    # Table 3-3 (known turbine) and the TR fit: the seed reports R² ≥ 0.9996 for all four
    for k in (1, 2, 3):
        assert fs.turbine[k].r2 >= 0.999, (k, fs.turbine[k].r2)
    assert fs.trf.r2 >= 0.999
    # regenerated TR fit close to the published one
    assert fs.trf.c == pytest.approx(2.0546, abs=0.01)
    assert fs.trf.b == pytest.approx(-0.6634, abs=0.03)
    assert fs.trf.a == pytest.approx(-0.5017, abs=0.03)


def test_coefficient_table_has_both_sides():
    from tcdiag.converter.tables import coefficient_comparison

    df = coefficient_comparison()
    assert {"regenerated_a", "published_a", "regenerated_r2", "published_r2"} <= set(df.columns)
    assert len(df) == 10


def test_fast_mode_errors_against_the_seeds_stated_errors(tmp_path):
    """The fast (curve-fit) modes against the exact physics at ω_i = 150 rad/s.

    Asserted against an independent source, the seed's own stated errors for the known-impeller
    model (section 4): torque error rising from ~2 % at SR 0.74 to under 10 % at 0.84 and ~19 % at
    0.89, 0.8 % on average in regime 2, 0.9 % over the whole dataset. Every mode must answer at every
    point (a NaN fails). The other modes' errors per band — including known speeds' 123 % at SR
    1.01, where the flow is tiny — are reported (test-artifacts/converter_error_bands.csv and
    docs/converter-model.md), not asserted.
    """
    df = fast_vs_exact(fast="curvefit")
    errs = df.drop(columns=["sr", "regime"])
    assert np.isfinite(errs.to_numpy()).all(), errs.columns[~np.isfinite(errs.to_numpy()).all(axis=0)].tolist()
    b = error_bands(df).set_index("sr_band")
    assert np.isfinite(b.to_numpy()).all()
    art = Path(__file__).resolve().parents[1] / "test-artifacts"
    art.mkdir(exist_ok=True)
    b.to_csv(art / "converter_error_bands.csv")
    e = np.abs(df.known_impeller_tau_t.to_numpy())
    sr = df.sr.to_numpy()
    assert e[(sr >= 0.70) & (sr <= 0.78)].max() <= 0.03      # ~2 % at 0.74
    assert e[(sr > 0.78) & (sr <= 0.84)].max() < 0.10        # under 10 % at 0.84
    assert e[(sr > 0.84) & (sr <= 0.89)].max() <= 0.19       # ~19 % at 0.89
    assert e[df.regime.to_numpy() == 2].mean() <= 0.008       # regime 2 average 0.8 %
    assert e.mean() <= 0.009                                  # the whole sweep: 0.9 %
    # with the published coefficients the known-impeller torque error near coupling is several %
    s = error_bands(fast_vs_exact(fast="seed-curvefit")).set_index("sr_band")
    assert 0.03 < s.loc["0.85-0.95", "known_impeller_tau_t"] < 0.2


def test_advisor_lookup_reproduces_its_table_points():
    d = json.loads(Path(__file__).resolve().parents[1].joinpath("tcdiag/data/advisor_tx_auto4_torque_converter.json").read_text())
    m = get_model("advisor-lookup")
    sr = np.asarray(d["drive"]["speed_ratio"])
    rpm = np.asarray(d["drive"]["input_speed_rpm_at_100Nm_input_torque"], dtype=float)
    wi = rpm * math.pi / 30
    op = m.known_speeds(wi, sr * wi)
    np.testing.assert_allclose(op.tau_i, 100.0, rtol=1e-12)
    np.testing.assert_allclose(op.tr, d["drive"]["torque_ratio"], rtol=1e-12)
    # coast: each table speed at −80 N·m output torque
    w_out = np.asarray(d["coast"]["output_speed_rpm_at_minus80Nm_output_torque"], dtype=float) * math.pi / 30
    sr_c = 1 - 2 / (w_out * -80 / 745.7)
    op = m.known_speeds(w_out / sr_c, w_out)
    np.testing.assert_allclose(op.tau_t, -80.0, rtol=1e-12)
    np.testing.assert_allclose(op.tau_t / op.tau_i, d["coast"]["torque_ratio"], rtol=1e-12)
    t = load_advisor()
    assert t.coast_sr.min() == pytest.approx(1.0445, abs=1e-3) and t.coast_sr.max() == pytest.approx(1.109, abs=1e-3)


def test_advisor_lookup_weak_in_overrun_at_idle():
    # vehicle-model.md: held at its end values the coast table transmits under 20 N·m at idle
    m = get_model("advisor-lookup")
    idle = 700 * math.pi / 30
    op = m.known_speeds(np.full(4, idle), idle * np.array([1.2, 1.6, 2.0, 3.0]))
    assert np.all(np.abs(op.tau_t) < 20.0)
    phys = PHYS.known_speeds(np.full(4, idle), idle * np.array([1.2, 1.6, 2.0, 3.0]))
    assert np.all(np.abs(phys.tau_t) > 2 * np.abs(op.tau_t))


@pytest.mark.parametrize("model", ["physics", "curvefit", "seed-curvefit", "advisor-lookup"])
def test_every_model_gives_every_mode(model):
    m = get_model(model)
    a = m.known_speeds([100.0, 100.0, 100.0], [30.0, 95.0, 140.0])
    b = m.known_turbine([150.0, 20.0, -40.0], [30.0, 95.0, 140.0])
    c = m.known_impeller([50.0, 10.0, -40.0], [100.0, 100.0, 100.0])
    for op in (a, b, c):
        assert len(op) == 3
        assert np.all(np.isfinite(op.omega_i)) and np.all(np.isfinite(op.omega_t))
    lk = m.known_turbine([100.0], [120.0], locked=[True])
    assert lk.regime[0] == 4 and lk.omega_i[0] == 120.0 and lk.loss[0] == 0.0
