"""The gap diagnosis's statistics on response maps built by hand (no simulation): each safeguard —
held-out fits, ranking by held-out shrink, the acceptance rule's three conditions, the backward check
of a pair — shown to be the reason for an answer, so that a bug in any of them fails here.

Residuals are one channel (battery power, scale 1500 W); each observation is one second, 60 per block.
"""

import numpy as np
import pytest

from tcdiag.gap import diagnose as D
from tcdiag.vehicle.params import load_vehicle

VEH = load_vehicle(None)
CH = D.ALL_CHANNELS.index("battery_terminal_power_w")
SC = D.OBJECTIVE["battery_terminal_power_w"]


def _data(blocks_per_trip=(6, 6)):
    n_obs = [b * int(D.BLOCK_S / D.OBS_S) for b in blocks_per_trip]
    trip_of = np.concatenate([np.full(n, i) for i, n in enumerate(n_obs)])
    block_of = np.arange(sum(n_obs)) // int(D.BLOCK_S / D.OBS_S)
    block_trip = np.concatenate([np.full(b, i) for i, b in enumerate(blocks_per_trip)])
    w = np.zeros((sum(n_obs), len(D.ALL_CHANNELS)))
    w[:, CH] = 1.0 / SC
    return D._Data([None] * len(n_obs), n_obs, trip_of, block_of, block_trip, w, None)


def _resid(d, per_obs):
    R = np.full((len(d.trip_of), len(D.ALL_CHANNELS)), np.nan)
    R[:, CH] = per_obs
    return R


def _map(name, d, values, residual_at):
    """A response map of ``name`` simulated at ``values``: ``residual_at(v)`` -> per-observation residual."""
    R = np.stack([_resid(d, residual_at(v)) for v in values])
    return D._build_map(name, list(values), R, d)


def _folds(d):
    return [(d.block_trip != i, d.block_trip == i) for i in range(2)]


def _crr_case(d, rng, true_a, true_b, noise=200.0):
    """Rolling resistance whose 'true' value differs between the two trips: the residual is
    k·(c_true − c) per observation plus noise; c in the map's grid."""
    k = 4e6  # W per unit crr (a 12 t bus at ~10 m/s: m g v)
    c_true = np.where(d.trip_of == 0, true_a, true_b)
    e = rng.normal(0, noise, d.trip_of.size)
    return lambda c: k * (c_true - c) + e


def test_heldout_fit_never_sees_its_test_trip():
    """Fold fits on the training blocks only: the held-out score of trip B uses the value fitted on
    trip A. Built so that fitting on all blocks (or on the test block) gives another value."""
    d = _data()
    rng = np.random.default_rng(1)
    m = _map("rolling_resistance", d, D.SPECS["rolling_resistance"].grid, _crr_case(d, rng, 0.010, 0.016))
    R0 = _resid(d, _crr_case(d, np.random.default_rng(1), 0.010, 0.016)(VEH.body.crr))
    J0b = D._J_blocks(R0, d)
    folds = _folds(d)
    d_b, after_b, idx = D._heldout(m.Jb, J0b, folds)
    on_a = int(np.argmin(m.Jb[:, d.block_trip == 0].sum(axis=1)))
    on_b = int(np.argmin(m.Jb[:, d.block_trip == 1].sum(axis=1)))
    assert m.fine[on_a] == pytest.approx(0.010, abs=4e-4) and m.fine[on_b] == pytest.approx(0.016, abs=4e-4)
    # fold 0 trains on trip 1 (B) and tests on trip 0 (A): its value is B's, never A's
    assert idx == [on_b, on_a]
    np.testing.assert_allclose(after_b[d.block_trip == 0], m.Jb[on_b, d.block_trip == 0])
    np.testing.assert_allclose(d_b, J0b - after_b)
    # the leak would score each trip with its own fit: a better held-out number than the honest one
    leak = J0b[d.block_trip == 0].sum() - m.Jb[on_a, d.block_trip == 0].sum()
    assert leak > d_b[d.block_trip == 0].sum() + 1.0


def test_ranking_is_by_heldout_shrink_not_training_shrink():
    """Two candidates whose train and held-out orders differ: the one that transfers between trips
    ranks first, whatever it does on the data it was fitted on."""
    d = _data()
    rr = _crr_case(d, np.random.default_rng(2), 0.005, 0.018, noise=100)
    crr0 = VEH.body.crr
    # rolling resistance: trip A wants 0.005, trip B 0.018 (fits each, transfers to neither), over a
    # constant 2 kW accessory load on both trips (explains less, but the same on both)
    m_rr = _map("rolling_resistance", d, D.SPECS["rolling_resistance"].grid, lambda c: rr(c) + 2000.0)
    m_acc = _map("accessory_load", d, D.SPECS["accessory_load"].grid, lambda kw: rr(crr0) + 2000.0 - 1000.0 * kw)
    R0 = _resid(d, rr(crr0) + 2000.0)
    J0b = D._J_blocks(R0, d)
    rows = {}
    for m in (m_rr, m_acc):
        row, *_ = D._score_single(m, d, J0b, _folds(d), np.random.default_rng(0), VEH)
        rows[m.name] = row
    assert rows["rolling_resistance"]["train_shrink"] > rows["accessory_load"]["train_shrink"]
    assert rows["rolling_resistance"]["heldout_shrink"] < rows["accessory_load"]["heldout_shrink"]
    ranked = D._rank(list(rows.values()))
    assert [r["effect"] for r in ranked] == ["accessory_load", "rolling_resistance"]


def _single(d, name, residual_at, base):
    m = _map(name, d, D.SPECS[name].grid, residual_at)
    J0b = D._J_blocks(_resid(d, base), d)
    row, *_ = D._score_single(m, d, J0b, _folds(d), np.random.default_rng(0), VEH)
    return row


def test_each_acceptance_condition_is_the_reason_a_case_is_rejected():
    d = _data()
    n = d.trip_of.size
    rng = np.random.default_rng(3)
    noise = rng.normal(0, 300.0, n)
    k = 4e6

    def crr_effect(c_true, extra=None):
        def f(c):
            r = k * (c_true - c) + noise
            return r if extra is None else r + extra
        return f

    # accepted: crr 0.013 on both trips, far outside the band, explaining most of the gap
    ok = _single(d, "rolling_resistance", crr_effect(0.013), crr_effect(0.013)(VEH.body.crr))
    assert ok["accepted"] and ok["heldout_shrink"] > 0.8 and ok["heldout_improvement_p05"] > 0
    # (1) the null band: a real, transferring improvement, but the value lies inside the band
    inb = _single(d, "rolling_resistance", crr_effect(0.0086), crr_effect(0.0086)(VEH.body.crr))
    assert inb["heldout_shrink"] > D.MIN_SHRINK and inb["heldout_improvement_p05"] > 0
    assert not inb["param_outside_null_band"] and not inb["accepted"]
    # (2) the minimum shrink: the effect explains a little of a gap that is mostly something else
    other = 40000.0 * np.sin(np.arange(n) / 7.0)  # a large residual the effect cannot touch
    small = _single(d, "rolling_resistance", crr_effect(0.0112, other), crr_effect(0.0112, other)(VEH.body.crr))
    assert 0.1 < small["heldout_shrink"] < D.MIN_SHRINK, small["heldout_shrink"]
    assert small["heldout_improvement_p05"] > 0 and small["param_outside_null_band"] and not small["accepted"]
    # (3) the bootstrap: the whole improvement sits in one block of each trip; every other block wants
    # a smaller value (still above the band) and gets worse at the fitted one. Shrink, band (every
    # refit lands beyond it on the cause's side) pass: only the bootstrap's 5th percentile says no
    spike = np.zeros(n)
    spike[(d.block_of == 2)] = 1.0
    spike[(d.block_of == 8)] = 1.0

    def lumpy(c):
        return 8e7 * spike * (0.016 - c) + 1.25e5 * (1 - spike) * (0.0105 - c) + noise
    lump = _single(d, "rolling_resistance", lumpy, lumpy(VEH.body.crr))
    assert lump["heldout_shrink"] >= D.MIN_SHRINK and lump["param_outside_null_band"]
    lo, hi = lump["param_interval"]["crr"]
    band = D.SPECS["rolling_resistance"].band(VEH)
    assert lo > band[1], (lo, hi, band)
    assert lump["null_band_boot_share"] <= 0.1
    boot = lump["heldout_improvement_p05"]
    assert boot <= 0 and not lump["accepted"], boot


def test_min_shrink_is_a_quarter():
    """The stated rule (docs/gap.md: at least 25 % of the held-out J): the constant itself."""
    assert D.MIN_SHRINK == 0.25
