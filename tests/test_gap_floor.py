"""The type's objective floor (tcdiag.gap.floor) against hand-computed medians, and the rule that an
answer must explain half of what lies above it (diagnose._explained)."""

import numpy as np
import pytest

from tcdiag.gap import diagnose as D
from tcdiag.gap import floor as F
from tcdiag.gap.trips import Trip

DT = 0.1


def _bins(**kw):
    return {k.replace("__", "|").replace("_", " "): v for k, v in kw.items()}


def test_rates_are_medians_over_buses_of_each_buses_mean():
    per_bus = {
        "a": {"accelerating|20-40 km/h": [300.0, 100], "cruising|60+ km/h": [50.0, 100], "braking|0-20 km/h": [10.0, 5]},
        "b": {"accelerating|20-40 km/h": [500.0, 100], "cruising|60+ km/h": [20.0, 40], "braking|0-20 km/h": [40.0, 40]},
        "c": {"accelerating|20-40 km/h": [800.0, 200], "cruising|60+ km/h": [90.0, 60]},
    }
    f = F.rates(per_bus)
    assert f["bins"]["accelerating|20-40 km/h"] == pytest.approx(np.median([3.0, 5.0, 4.0]))
    assert f["bins"]["cruising|60+ km/h"] == pytest.approx(np.median([0.5, 0.5, 1.5]))
    # braking: one bus has MIN_OBS there (the other's 5 do not count), too few buses for a bin rate
    assert "braking|0-20 km/h" not in f["bins"] and "braking" not in f["phases"]
    # the overall rate: each bus's total over its observations, the median of those
    tot = [360 / 205, 560 / 180, 890 / 260]
    assert f["overall"] == pytest.approx(np.median(tot))
    assert F.rate_of(f, "braking|0-20 km/h") == pytest.approx(np.median(tot))  # falls back to the overall
    assert F.rate_of(f, "accelerating|0-20 km/h") == pytest.approx(f["phases"]["accelerating"])  # to the phase
    assert f["phases"]["accelerating"] == pytest.approx(4.0)
    # each bus over the floor of the other two
    loo_a = F.rates({"b": per_bus["b"], "c": per_bus["c"]})
    want = 360.0 / (100 * F.rate_of(loo_a, "accelerating|20-40 km/h") + 100 * F.rate_of(loo_a, "cruising|60+ km/h")
                    + 5 * F.rate_of(loo_a, "braking|0-20 km/h"))
    assert f["clean_ratio_loo"]["a"] == pytest.approx(want)
    assert f["buses"] == 3


def test_the_floor_of_a_trip_follows_its_own_observations():
    n = 600  # 60 s: 30 s cruising at 36 km/h, then 30 s accelerating from 72 km/h
    t = np.arange(n + 1) * DT
    v = np.where(t < 30.0, 10.0, 20.0 + 1.0 * (t - 30.0))
    tr = Trip(name="t", path="t", t=t, v=v, logged={}, gear=None, locked=None, state=np.zeros(n, np.int8),
              accel=np.diff(v) / DT, t0=0.0)
    f = {"bins": {"cruising|20-40 km/h": 2.0, "accelerating|60+ km/h": 30.0}, "phases": {}, "overall": 7.0}
    fo = F.floor_obs([tr], [60], f)
    assert fo.shape == (60,)
    assert (fo[:29] == 2.0).all() and (fo[31:] == 30.0).all()
    assert fo.sum() == pytest.approx(29 * 2.0 + 29 * 30.0 + fo[29] + fo[30])


def test_a_broken_floor_is_refused():
    with pytest.raises(ValueError, match="needs 'bins'"):
        F.check({"bins": {}})
    with pytest.raises(ValueError, match="finite"):
        F.check({"bins": {"x|y": float("nan")}, "phases": {}, "overall": 1.0})
    assert F.check({"bins": {}, "phases": {}, "overall": 1.0})["overall"] == 1.0


def test_an_answer_explains_half_of_what_lies_above_the_floor():
    # no floor: the plain share
    assert D._explained(100.0, 60.0) == (pytest.approx(0.4), None)
    # a floor of 40: 60 above it, 40 of them removed: two thirds
    ex, above = D._explained(100.0, 60.0, 40.0)
    assert ex == above == pytest.approx(40.0 / 60.0)
    assert ex >= D.EXPLAINS_MOST > 0.4  # named with the floor, not without it
    # the floor is not the answer's: an answer that removes little above it is still not the cause
    assert D._explained(100.0, 90.0, 40.0)[0] == pytest.approx(10.0 / 60.0)
    # below the floor: all there was above it, never more
    assert D._explained(100.0, 30.0, 40.0) == (1.0, 1.0)
    # a bus within its type's floor: the plain share decides
    assert D._explained(30.0, 20.0, 40.0) == (pytest.approx(1 / 3), None)
    assert D._explained(0.0, 0.0, 1.0) == (0.0, None)
