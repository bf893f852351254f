"""The converter states at their boundaries, as the table of tcdiag.converter.states states them:
regime 1 below the coupling point, regime 2 from it to the no-flow band, no-flow within the band
around SR = 1 (and both speeds at rest), regime 3 above it; neutral > stall-at-stop > locked >
the regimes; a sample without its speeds is unknown. Speeds and bands are binary fractions, so a
speed ratio exactly on a boundary is exactly on it."""

import numpy as np
import pytest

from tcdiag.converter.states import ConverterState as S
from tcdiag.converter.states import classify

CP, BAND = 0.5, 0.25


@pytest.mark.parametrize("wt, want", [
    (0.0, S.REGIME_1), (1.999, S.REGIME_1),
    (2.0, S.REGIME_2), (2.999, S.REGIME_2),          # the coupling point itself is regime 2
    (3.0, S.NO_FLOW), (4.0, S.NO_FLOW), (5.0, S.NO_FLOW),  # |SR - 1| <= band, edges included
    (5.001, S.REGIME_3), (40.0, S.REGIME_3),
])
def test_regimes_by_speed_ratio_with_a_no_flow_band(wt, want):
    assert classify([4.0], [wt], CP, no_flow_band=BAND)[0] == want


@pytest.mark.parametrize("wt, want", [(1.999, S.REGIME_1), (2.0, S.REGIME_2), (3.999, S.REGIME_2), (4.0, S.REGIME_2),
                                      (4.001, S.REGIME_3)])
def test_regimes_with_exact_speeds_have_no_band(wt, want):
    assert classify([4.0], [wt], CP, no_flow_band=0.0)[0] == want


def test_speeds_at_rest_and_a_turbine_driving_a_stopped_impeller():
    for band in (0.0, BAND):
        st = classify([0.0, 0.0], [0.0, 3.0], CP, no_flow_band=band)
        assert st.tolist() == [S.NO_FLOW, S.REGIME_3]


def test_precedence_neutral_then_stall_then_locked_then_regimes_and_unknown_over_all():
    n = 6
    wi, wt = np.full(n, 4.0), np.full(n, 1.0)  # regime 1 by speeds
    neutral = np.array([1, 0, 0, 0, 0, 1], bool)
    stopped = np.array([1, 1, 0, 0, 0, 1], bool)
    locked = np.array([1, 1, 1, 0, 0, 1], bool)
    no_flow = np.array([1, 1, 1, 1, 0, 1], bool)
    valid = np.array([1, 1, 1, 1, 1, 0], bool)
    st = classify(wi, wt, CP, locked=locked, neutral=neutral, stopped=stopped, no_flow=no_flow, valid=valid,
                  no_flow_band=BAND)
    assert st.tolist() == [S.NEUTRAL, S.STALL_AT_STOP, S.LOCKED, S.NO_FLOW, S.REGIME_1, S.UNKNOWN]


def test_the_analysis_holds_a_bus_stalled_at_a_stop_by_road_speed_or_else_by_turbine_speed():
    """As tcdiag/analysis/analyze.py states it (STOP_KPH, step 2): at rest in gear below 0.2 km/h of
    logged road speed; with no road speed (nor an output shaft or motor speed to derive it from), a
    turbine below 1 % of the impeller speed."""
    from tcdiag.analysis.analyze import analyze_wide
    from tcdiag.converter.states import STATE_NAMES

    n = 8
    w = {"timestamp_s": np.arange(n) * 0.1, "engine_speed_rpm": np.full(n, 700.0), "gear_current": np.ones(n),
         "trans_input_speed_rpm": np.array([0.0, 3.0, 6.9, 7.1, 20.0, 100.0, 300.0, 500.0])}
    names = lambda a: [STATE_NAMES[c] for c in a.states["state_code"]]  # noqa: E731
    held = ["stall-at-stop"] * 3 + ["regime-1"] * 5  # 6.9 rpm < 1 % of 700 rpm < 7.1 rpm
    assert names(analyze_wide(w, ledger=False, as_frame=False)) == held
    w["trans_input_speed_rpm"] = np.full(n, 50.0)  # a creeping launch: 7 % of the impeller speed
    w["vehicle_speed_kph"] = np.array([0.0, 0.1, 0.19, 0.21, 0.5, 2.0, 5.0, 10.0])
    assert names(analyze_wide(w, ledger=False, as_frame=False)) == held
