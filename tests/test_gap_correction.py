"""The type's model correction (tcdiag.gap.correction), on residuals whose structure is known.

Rows are made the way :func:`tcdiag.gap.correction.district_rows` makes them (bus, features,
residuals, the objective's weights), with residuals built from the features: a part every bus
shares (what the correction must learn), a part each bus has alone (what it must not learn) and
noise. Checked against the construction: the shared part is recovered, a bus-specific part gets no
correction, it does not extrapolate, and a broken one is refused.
"""

import numpy as np
import pytest

from tcdiag.gap import correction as C

CH = ("torque", "power", "own")
K = len(C.FEATURES)


def _rows(seed=0, buses=5, n=900, shared=None, own_sd=3.0, noise=1.0):
    rng = np.random.default_rng(seed)
    shared = np.zeros(K) if shared is None else shared
    rows = []
    for b in range(buses):
        X = rng.normal(0, 1, (n, K))
        X[:, 0] = 1.0
        own = rng.normal(0, own_sd, K)  # this bus's own structure: different on every bus
        R = np.column_stack([X @ shared + rng.normal(0, noise, n), 0.5 * X @ shared + rng.normal(0, noise, n),
                             X @ own + rng.normal(0, noise, n)])
        W = np.ones((n, len(CH)))
        W[rng.random(n) < 0.1] = 0.0  # the shift mask
        rows.append((f"bus-{b}", X, R, W))
    return rows


def _shared(seed=1):
    s = np.zeros(K)
    idx = np.random.default_rng(seed).choice(K, 6, replace=False)
    s[idx] = np.random.default_rng(seed + 1).normal(0, 4, 6)
    return s


def test_what_every_bus_shares_is_learned_and_what_one_bus_has_is_not():
    rows = _rows(shared=_shared())
    corr = C.fit(rows, CH)
    assert set(corr["ridge"]) == {"torque", "power"}, corr["channels"]
    assert "own" not in corr["beta"]
    # fitted on the other buses, it removes nearly all but the noise of each bus's shared channels
    for c in ("torque", "power"):
        assert corr["channels"][c]["removed_loo"] > 0.9 and corr["channels"][c]["buses_worse"] == 0
    assert corr["channels"]["own"]["removed_loo"] < 0  # learned on the others, it only hurts
    assert all(0 < share < 0.5 for share in corr["removed_loo"].values())  # the own channel dominates each bus
    # and its prediction is the shared part (within the noise's reach)
    X = rows[0][1]
    pred = C.predict(corr, X, CH)
    truth = X @ _shared()
    assert np.corrcoef(pred[:, 0], truth)[0, 1] > 0.99
    assert np.allclose(pred[:, 1], 0.5 * pred[:, 0], atol=0.3 + 0.05 * np.abs(pred[:, 0]).max())
    assert np.all(pred[:, 2] == 0)


def test_no_shared_structure_no_correction():
    corr = C.fit(_rows(shared=None, own_sd=0.0), CH)  # pure noise on every channel
    assert corr["beta"] == {} or all(np.abs(np.asarray(b)).max() < 0.1 for b in corr["beta"].values())
    assert "own" not in corr["beta"]


def test_corrected_residuals_are_the_noise():
    rows = _rows(shared=_shared())
    corr = C.fit(rows, CH)
    X, R = rows[1][1], rows[1][2]
    P = C.predict(corr, X, CH)
    assert P.shape == R.shape and np.all(P[:, 2] == 0)
    # what is left of the shared channels is the noise (sd 1), not the structure (sd ~10)
    assert np.std(R[:, 0] - P[:, 0]) < 1.2 < 5 < np.std(R[:, 0])


def test_it_does_not_extrapolate_beyond_what_the_district_drove():
    rows = _rows(shared=_shared())
    corr = C.fit(rows, CH)
    hi = np.asarray(corr["hi"])
    X = np.tile(hi, (3, 1))
    far = X.copy()
    far[1, 1:] *= 10.0
    far[2, 1:] *= 1000.0
    p = C.predict(corr, far, CH)
    assert np.allclose(p[1], p[0]) and np.allclose(p[2], p[0])


def test_the_bus_out_correction_is_the_chosen_one_without_that_bus():
    rows = _rows(shared=_shared())
    corr = C.fit(rows, CH)
    lo = C.leave_out(rows, CH, corr, "bus-0")
    assert set(lo["beta"]) == set(corr["beta"])
    assert lo == C.leave_out(rows[1:], CH, corr, "nobody")  # bus-0's rows took no part
    assert lo["beta"]["torque"] != corr["beta"]["torque"]
    # fitted without bus-0, it still predicts bus-0's shared part
    X, R, W = rows[0][1], rows[0][2], rows[0][3]
    J0 = ((R * W)[:, :2] ** 2).sum()
    J1 = (((R - C.predict(lo, X, CH)) * W)[:, :2] ** 2).sum()
    assert J1 < 0.1 * J0


def test_too_few_buses_is_refused():
    with pytest.raises(ValueError, match="at least 3"):
        C.fit(_rows(buses=2), CH)


def test_a_broken_correction_is_refused():
    corr = C.fit(_rows(shared=_shared()), CH)
    assert C.check(corr) is corr
    with pytest.raises(ValueError, match="needs"):
        C.check({"beta": {}})
    with pytest.raises(ValueError, match="other features"):
        C.check({**corr, "features": corr["features"][:-1]})
    bad = {**corr, "beta": {**corr["beta"], "torque": [float("nan")] * K}}
    with pytest.raises(ValueError, match="finite"):
        C.check(bad)


def test_features_of_a_trip_have_one_row_per_observation():
    from tcdiag.demo import sample_capture
    from tcdiag.gap.diagnose import _obs_index, nominal_ratio, residual_obs, sim_channels
    from tcdiag.gap.trips import load_trip
    from tcdiag.vehicle.params import load_vehicle

    veh = load_vehicle(None)
    trip = load_trip(sample_capture(), vehicle=veh)
    sim = sim_channels(trip, veh, ())
    R = residual_obs(trip, sim, nominal_ratio(veh))
    X = C.features(trip, sim, R.shape[0])
    assert X.shape == (R.shape[0], K) == (_obs_index(trip)[1], K)
    assert np.isfinite(X).all()
    assert np.all(X[:, 0] == 1.0)

