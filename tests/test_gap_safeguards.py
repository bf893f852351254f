"""The gap diagnosis's newer safeguards on data built by hand (no simulation of the bus): the pair
stage's held-out score (the first effect refitted per fold on the training trip only, the second
fitted on the training trip only), the backward check of a pair, the rule that an accepted model
explaining less than half the held-out objective is not a diagnosis, the `unexplained` threshold,
the nuisance fit staying within the null bands, duplicate trips, and the minimum driving.

Where the pair stage asks for simulations of both effects on, a "world" answers: the residual of
each observation as an explicit function of the two parameters (linear, so that the response maps'
interpolation is exact and every fit can be re-done here by brute force on the world itself)."""

import dataclasses

import numpy as np
import pytest

from tcdiag.gap import diagnose as D
from tcdiag.gap.trips import Trip
from tcdiag.vehicle.params import load_vehicle

VEH = load_vehicle(None)
# the preset as a district's calibration would write it: the null bands between the units of one type
# (against the preset itself the accessories' band is the type's, STANDBY_TYPE_KW above it)
VEH_D = dataclasses.replace(VEH, description=VEH.description + " (tcdiag gap calibrate)")
CH = D.ALL_CHANNELS.index("battery_terminal_power_w")
SC = D.OBJECTIVE["battery_terminal_power_w"]
PER_BLOCK = int(D.BLOCK_S / D.OBS_S)
K_CRR = 4e6  # W per unit crr (a 12 t bus at ~10 m/s: m g v)
CRR0 = VEH.body.crr


def _data(blocks_per_trip=(6, 6), trips=None):
    n_obs = [b * PER_BLOCK for b in blocks_per_trip]
    trip_of = np.concatenate([np.full(n, i) for i, n in enumerate(n_obs)])
    block_of = np.arange(sum(n_obs)) // PER_BLOCK
    block_trip = np.concatenate([np.full(b, i) for i, b in enumerate(blocks_per_trip)])
    w = np.zeros((sum(n_obs), len(D.ALL_CHANNELS)))
    w[:, CH] = 1.0 / SC
    return D._Data(trips or [None] * len(n_obs), n_obs, trip_of, block_of, block_trip, w, None)


def _R(per_obs):
    R = np.full((per_obs.size, len(D.ALL_CHANNELS)), np.nan)
    R[:, CH] = per_obs
    return R


def _folds(d):
    return [(d.block_trip != i, d.block_trip == i) for i in range(len(d.n_obs))]


def _fine(name):
    sp = D.SPECS[name]
    return np.unique(np.concatenate([np.linspace(sp.lo, sp.hi, D.FINE), sp.grid]))


class World:
    """Battery-power residual (W) of every observation for rolling resistance ``crr`` and an
    accessory load ``kw`` in the model: crr acts through a speed-like shape, the accessories as a
    constant draw; the bus's own values (per trip) are ``crr_true`` and ``kw_true``."""

    def __init__(self, d, crr_true, kw_true, noise, seed, offset=0.3):
        self.d = d
        self.trip_of = d.trip_of
        j = np.arange(d.trip_of.size)
        # ten periods a trip: with offset 0, orthogonal to the accessories' constant on every trip
        self.shape = np.sin(2 * np.pi * j / 36.0) + offset
        self.crr_true = np.asarray(crr_true, float)[d.trip_of]
        self.kw_true = np.asarray(kw_true, float)[d.trip_of]
        self.noise = np.random.default_rng(seed).normal(0.0, noise, d.trip_of.size)

    def __call__(self, crr=CRR0, kw=0.0):
        return K_CRR * self.shape * (self.crr_true - crr) + 1000.0 * (self.kw_true - kw) + self.noise

    def J(self, mask, **p):
        """The objective over the observations of ``mask``, by its definition."""
        return float(np.sum((self(**p)[mask] / SC) ** 2))

    def map(self, name):
        key = {"rolling_resistance": "crr", "accessory_load": "kw"}[name]
        grid = D.SPECS[name].grid
        return D._build_map(name, list(grid), np.stack([_R(self(**{key: v})) for v in grid]), self.d)

    def run_tasks(self, tasks, workers):
        """Stands in for D._run_tasks: each (trip, ((effect, value), ...)) answered from the world."""
        key = {"rolling_resistance": "crr", "accessory_load": "kw"}
        out = []
        for ti, items in tasks:
            r = self(**{key[n]: v for n, v in items})[self.trip_of == ti]
            out.append((ti, items, (_R(r), None), None))
        return out


def _scored(world, names, d, veh=VEH):
    J0b = D._J_blocks(_R(world()), d)
    maps, dbs, rows = {}, {}, []
    for n in names:
        m = world.map(n)
        row, d_b, after_b, fidx = D._score_single(m, d, J0b, _folds(d), np.random.default_rng(0), veh)
        maps[n], dbs[n] = m, (d_b, after_b, fidx)
        rows.append(row)
    return maps, dbs, D._rank(rows), J0b


def test_pair_heldout_refits_the_first_per_fold_and_fits_the_second_on_training_trips_only(monkeypatch):
    """The second effect's held-out score on trip A is the objective on A of the model whose first
    effect was fitted on trip B alone, and whose second was then fitted on trip B alone with that
    first on: brute force on the world over the same fine grids gives the same blocks. Built so that
    the all-trips value of the first, or the second fitted on the test trip, each give another score."""
    d = _data()
    w = World(d, crr_true=[0.011, 0.015], kw_true=[2.0, 5.0], noise=150.0, seed=5)
    monkeypatch.setattr(D, "_run_tasks", w.run_tasks)
    m1 = w.map("rolling_resistance")
    J0b = D._J_blocks(_R(w()), d)
    folds = _folds(d)
    _, after1_b, _ = D._heldout(m1.Jb, J0b, folds)
    v1 = float(m1.fine[D._fit_idx(m1.Jb, np.ones(J0b.size, bool))])
    test_all = np.ones(J0b.size, bool)
    c = D._with_first(m1, v1, "rolling_resistance", "accessory_load", d, J0b, folds, test_all, [None, None], 1,
                      np.random.default_rng(0), VEH, after1_b)
    crr_f, kw_f = _fine("rolling_resistance"), _fine("accessory_load")

    def fit_kw(on, crr):
        return kw_f[np.argmin([w.J(on, crr=crr, kw=k) for k in kw_f])]

    p2 = []
    for test in (0, 1):
        te, tr = d.trip_of == test, d.trip_of != test
        crr_b = crr_f[np.argmin([w.J(tr, crr=q) for q in crr_f])]  # the first, on the training trip alone
        kw_b = fit_kw(tr, crr_b)
        p2.append(kw_b)
        honest = w.J(te, crr=crr_b, kw=kw_b)
        got = c["after_b"][d.block_trip == test]
        np.testing.assert_allclose(got, [w.J(te & (d.block_of == b), crr=crr_b, kw=kw_b) for b in np.flatnonzero(d.block_trip == test)],
                                   rtol=1e-9)
        # the first at its all-trips value, or the second fitted on the test trip: other (better) scores
        first_all = w.J(te, crr=v1, kw=fit_kw(tr, v1))
        second_on_test = w.J(te, crr=crr_b, kw=fit_kw(te, crr_b))
        assert honest > 1.2 * first_all and honest > 1.2 * second_on_test, (honest, first_all, second_on_test)
    assert c["fold_params"] == pytest.approx(p2)
    gain = after1_b - c["after_b"]
    assert c["remainder_shrink"] == pytest.approx(gain.sum() / after1_b.sum())


@pytest.mark.parametrize("crr_true, noise, why", [
    (0.00825, 300.0, "in its null band"),
    (0.0090625, 9000.0, "a sliver of the remainder"),
])
def test_a_pair_whose_first_is_not_needed_given_the_second_is_not_kept(monkeypatch, crr_true, noise, why):
    """An 8 kW accessory load on both trips and a rolling resistance that either lies inside its null
    band or, outside it, explains under MIN_SHRINK_SECOND_NO_FLOOR of what the accessories leave. Forward from rolling
    resistance the accessories earn their place; backward, rolling resistance given the accessories
    does not. The pair scores better held out than the accessories alone, so only the backward check
    keeps it out: the answer is the accessories alone. (crr values on the fine grid.)"""
    d = _data()
    w = World(d, crr_true=[crr_true] * 2, kw_true=[8.0, 8.0], noise=noise, seed=7, offset=0.0)
    monkeypatch.setattr(D, "_run_tasks", w.run_tasks)
    names = ["rolling_resistance", "accessory_load"]
    maps, dbs, ranking, J0b = _scored(w, names, d)
    by = {r["effect"]: r for r in ranking}
    assert by["accessory_load"]["accepted"] and by["rolling_resistance"]["heldout_shrink"] > 0
    assert [r["effect"] for r in ranking] == ["accessory_load", "rolling_resistance"]  # by held-out shrink
    folds, test_all = _folds(d), np.ones(J0b.size, bool)
    m1, m2 = maps["rolling_resistance"], maps["accessory_load"]
    v1 = float(m1.fine[D._fit_idx(m1.Jb, test_all)])
    fwd = D._with_first(m1, v1, "rolling_resistance", "accessory_load", d, J0b, folds, test_all, [None, None], 1,
                        np.random.default_rng(0), VEH, dbs["rolling_resistance"][1])
    assert fwd["accepted"]
    assert fwd["after_b"].sum() < dbs["accessory_load"][1].sum()  # the pair would win on the held-out score
    v2 = float(m2.fine[D._fit_idx(m2.Jb, test_all)])
    back = D._with_first(m2, v2, "accessory_load", "rolling_resistance", d, J0b, folds, test_all, [None, None], 1,
                         np.random.default_rng(0), VEH, dbs["accessory_load"][1])
    assert not back["accepted"]
    if why == "in its null band":
        lo, hi = D.SPECS["rolling_resistance"].band(VEH)
        assert lo <= back["v2"] <= hi and back["remainder_shrink"] > D.MIN_SHRINK, back["remainder_shrink"]
    else:
        assert 0 < back["remainder_shrink"] < D.MIN_SHRINK_SECOND_NO_FLOOR, back["remainder_shrink"]
    notes = []
    pair_rows = [{"effect": "+".join(names), "effects": names, "train_shrink": 0.9}]
    chosen, second, refined, _ = D._select(maps, dbs, ranking, d, J0b, folds, test_all, [None, None], 1,
                                        np.random.default_rng(0), VEH, notes, pair_rows)
    assert chosen == ["accessory_load"] and second is None, (chosen, notes)
    assert any("first not needed" in n for n in notes), notes


def test_a_pair_that_each_effect_needs_is_kept(monkeypatch):
    """Both effects real and transferring (crr 0.013, 6 kW on both trips): forward and backward each
    earn their place, and the pair is the answer, listed in the single ranking's order."""
    d = _data()
    w = World(d, crr_true=[0.013, 0.013], kw_true=[6.0, 6.0], noise=300.0, seed=8, offset=0.0)
    monkeypatch.setattr(D, "_run_tasks", w.run_tasks)
    names = ["rolling_resistance", "accessory_load"]
    maps, dbs, ranking, J0b = _scored(w, names, d)
    folds, test_all = _folds(d), np.ones(J0b.size, bool)
    pair_rows = [{"effect": "+".join(names), "effects": names, "train_shrink": 0.9}]
    chosen, second, refined, _ = D._select(maps, dbs, ranking, d, J0b, folds, test_all, [None, None], 1,
                                        np.random.default_rng(0), VEH, [], pair_rows)
    assert chosen == [r["effect"] for r in ranking] and second is not None
    assert refined["rolling_resistance"] == pytest.approx(0.013, abs=3e-4)
    assert refined["accessory_load"] == pytest.approx(6.0, abs=0.3)


# -- the answer: EXPLAINS_MOST and UNEXPLAINED_PCT (tcdiag/gap/diagnose.py: _summary) ---------------

def _trip(name, v, dt=1.0, p_w=20000.0):
    """A trip at road speeds ``v`` (m/s, one per node, ``dt`` apart) drawing ``p_w`` from the battery."""
    v = np.asarray(v, float)
    n = v.size - 1
    return Trip(name, f"/captures/{name}.log", np.arange(v.size) * dt, v, {"battery_terminal_power_w": np.full(n, p_w)},
                None, None, np.zeros(n, int), np.zeros(n), 1.76e9)


def _answer(chosen, heldout, r0=3000.0, r_cal=None, floor=None):
    """The summary of two 6-minute trips (2000 Wh logged each) whose baseline leaves ``r0`` W of battery
    power unexplained, an accepted model ``chosen`` removing ``heldout`` of the held-out objective, and a
    calibration within the null bands leaving ``r_cal`` W: the gap is r0 / 200 % (r0 = 3000: 15 %).
    ``floor``: the type's floor as a share of the baseline's objective in every block (None: none).
    The model's residual is r0 (1 - heldout), so its objective is J0 (1 - heldout)², the share of the
    part above a floor f is (1 - (1 - heldout)²) / (1 - f)."""
    trips = [_trip("a", np.full(361, 8.0)), _trip("b", np.full(361, 8.0))]
    d = _data(trips=trips)
    R0 = _R(np.full(d.trip_of.size, r0))
    R1 = _R(np.full(d.trip_of.size, r0 * (1 - heldout)))
    J0b, J1b = D._J_blocks(R0, d), D._J_blocks(R1, d)
    ranking = [{"effect": "accessory_load", "params": {"kw": 3.0}, "param_interval": {"kw": [2.5, 3.5]},
                "heldout_shrink": heldout, "train_shrink": heldout, "accepted": True}]
    calib = None if r_cal is None else {"nuisance": {}, "R": _R(np.full(d.trip_of.size, r_cal))}
    final = (("accessory_load", 3.0),) if chosen else ()
    return D._summary(trips=trips, d=d, R0=R0, R1=R1, J0b=J0b, J1b=J1b, after_b=J1b, test_all=np.ones(J0b.size, bool),
                      ranking=ranking, pair_rows=[], chosen=list(chosen), final_items=final, metric="battery_energy",
                      heldout_shrink_total=heldout, fold_kind="leave-one-trip-out", notes=[], failed=[], veh=VEH,
                      cands=["accessory_load"], second=None, calib=calib, Fb=None if floor is None else floor * J0b)


def test_the_gap_is_what_the_sketch_says():
    s = _answer([], 0.0)
    assert s["gap"]["before_pct"] == pytest.approx(15.0) and s["gap"]["logged_wh"] == pytest.approx(4000.0)


@pytest.mark.parametrize("heldout, r_cal, floor, effects, partial", [
    # without the type's floor: 35 % of the held-out objective (EXPLAINS_MOST_NO_FLOOR)
    (0.35, None, None, ["accessory_load"], []),               # a diagnosis
    (0.90, None, None, ["accessory_load"], []),
    (0.34, None, None, ["unexplained"], ["accessory_load"]),  # less: not the cause; 15 % left: unexplained
    (0.34, 2380.0, None, ["none"], ["accessory_load"]),       # ... and the null bands reach 11.9 %: none
    (0.34, 2420.0, None, ["unexplained"], ["accessory_load"]),  # ... they reach 12.1 % only: unexplained
    # with a floor: half of what lies above it (EXPLAINS_MOST), whatever the plain share
    (0.30, None, 0.10, ["accessory_load"], []),               # 0.51 / 0.9 = 0.57 above the floor; 0.30 plain
    (0.20, None, 0.20, ["unexplained"], ["accessory_load"]),  # 0.36 / 0.8 = 0.45 above it, though over 0.35
])
def test_an_accepted_model_explaining_too_little_is_not_a_diagnosis(heldout, r_cal, floor, effects, partial):
    s = _answer(["accessory_load"], heldout, r_cal=r_cal, floor=floor)
    assert s["effects"] == effects and s["partial_effects"] == partial, (s["effects"], s["notes"])
    assert s["unexplained"] == (effects == ["unexplained"])
    if floor is not None:
        assert s["gap"]["objective_shrink_heldout_above_floor"] == pytest.approx((1 - (1 - heldout) ** 2) / (1 - floor))


@pytest.mark.parametrize("r0, r_cal, effects", [
    (3000.0, None, ["unexplained"]),     # 15 %, no calibration: the preset's gap decides
    (3000.0, 2420.0, ["unexplained"]),   # the bands take it to 12.1 %: still beyond 12 %
    (3000.0, 2380.0, ["none"]),          # to 11.9 %: within
    (3000.0, -2420.0, ["unexplained"]),  # a gap of either sign
    (-3000.0, -2380.0, ["none"]),
    (2200.0, 2600.0, ["none"]),          # a calibration leaving a larger energy gap (13 %) than the preset's
                                         # (11 %): the preset's is what the bus's own variation reaches
])
def test_no_effect_accepted_none_or_unexplained_by_the_gap_the_null_bands_leave(r0, r_cal, effects):
    s = _answer([], 0.0, r0=r0, r_cal=r_cal)
    assert s["effects"] == effects and s["partial_effects"] == [], (s["effects"], s["notes"])


# -- the nuisance fit stays within the null bands ---------------------------------------------------

@pytest.mark.parametrize("crr_true, kw_true", [(0.013, 3.0), (0.0086, 0.0), (0.004, -2.0)])
def test_nuisance_fit_stays_within_the_null_bands(crr_true, kw_true):
    """The bus's own calibration: each null-band parameter fitted within its band, never beyond it —
    a value outside lands on the band's nearest edge (to the fine grid; the accessories' band reaches
    below 0 kW, their range does not), one inside is found; a parameter left at its preset is not
    reported."""
    d = _data()
    w = World(d, crr_true=[crr_true] * 2, kw_true=[kw_true] * 2, noise=100.0, seed=3, offset=0.0)
    maps = {n: w.map(n) for n in ("rolling_resistance", "accessory_load")}
    got = D._nuisance_fit(maps, _R(w()), d, VEH)
    assert set(got) <= set(maps)
    for name, truth, key in (("rolling_resistance", crr_true, "crr"), ("accessory_load", kw_true, "kw")):
        lo, hi = D.SPECS[name].null_band(VEH)  # against a preset: the type band where an effect has one
        v = got.get(name, float(D.SPECS[name].null(VEH)))
        assert lo <= v <= hi, (name, v, (lo, hi))
        step = float(np.max(np.diff(_fine(name))))
        sp = D.SPECS[name]
        want = min(max(truth, lo, sp.lo), hi, sp.hi)  # the band, within the effect's own range
        assert abs(v - want) <= step, (name, v, want)
    assert ("accessory_load" in got) == (kw_true > 0)  # at 0 kW (the preset, and its range's floor): not reported


# -- refused and left-out input -------------------------------------------------------------------

def test_the_same_trip_twice_is_refused_by_content_not_name(tmp_path):
    a, b, c = tmp_path / "a.log", tmp_path / "copy_of_a.log", tmp_path / "other" / "a.log"
    a.write_bytes(b"(1.0) can0 0CF00400#FF7D7DC0120000FF\n")
    b.write_bytes(a.read_bytes())
    c.parent.mkdir()
    c.write_bytes(b"(2.0) can0 0CF00400#FF7D7DC0120000FF\n")
    with pytest.raises(D.GapError, match="same trip given twice"):
        D._refuse_duplicates([str(a), str(b)])
    D._refuse_duplicates([str(a), str(c)])  # same name, other content: two trips
    D._refuse_duplicates([str(a), str(tmp_path / "missing.log")])  # load_trip says what is wrong with it
    t = _trip("x", np.full(10, 5.0))
    D._refuse_duplicates([t, t, str(a)])  # Trip objects are the caller's business


def _cruise(s, v):
    """A trip at ``v`` m/s for ``s`` seconds (1-s steps)."""
    return np.full(int(s) + 1, float(v))


@pytest.mark.parametrize("speeds, ok", [
    ([_cruise(125, 10.0)], True),                                      # 125 s, 0.78 mi
    ([_cruise(115, 10.0)], False),                                     # 115 s: too little time
    ([_cruise(280, 1.5)], True),                                       # 0.261 mi
    ([_cruise(250, 1.5)], False),                                      # 0.233 mi: too little distance
    ([np.concatenate([np.full(200, 0.8), _cruise(100, 10.0)])], False),  # creeping at 0.8 m/s is not driving
    ([_cruise(70, 10.0), _cruise(70, 10.0)], True),                    # enough in all
])
def test_a_diagnosis_needs_enough_driving_in_all(speeds, ok):
    trips = [_trip(f"t{i}", v) for i, v in enumerate(speeds)]
    notes = []
    if ok:
        assert D._enough_driving(trips, notes) == trips and notes == []
    else:
        with pytest.raises(D.GapError, match="cannot decide"):
            D._enough_driving(trips, notes)


def test_a_trip_with_too_little_driving_is_left_out_and_noted():
    """Under a quarter of either minimum (30 s, 0.0625 mi), a trip is left out; at a quarter it stays."""
    long = _trip("long", _cruise(300, 10.0))
    short_t = _trip("short_time", _cruise(29, 10.0))      # 29 s, 0.18 mi
    short_mi = _trip("short_mi", _cruise(60, 1.6))        # 60 s, 0.06 mi
    kept_t = _trip("quarter_time", _cruise(31, 10.0))
    kept_mi = _trip("quarter_mi", _cruise(70, 1.6))       # 0.0696 mi
    notes = []
    keep = D._enough_driving([long, short_t, short_mi, kept_t, kept_mi], notes)
    assert [t.name for t in keep] == ["long", "quarter_time", "quarter_mi"]
    assert len(notes) == 2 and notes[0].startswith("short_time: ") and notes[1].startswith("short_mi: ")
    # the totals are of the trips kept: two left-out trips do not make up the minimum
    with pytest.raises(D.GapError, match="cannot decide"):
        D._enough_driving([_trip("a", _cruise(100, 10.0)), short_t], [])


# -- the folds, the singles' choice, one bus ------------------------------------------------------

def test_folds_never_train_on_what_they_test():
    """By default (auto), four contiguous time folds of every trip: each fold tests the same quarter
    of each trip and trains on the other three quarters of all of them (neighbouring minutes are
    alike: an interleaved fold would score on its own neighbours); leave-one-out: each trip tested
    once, trained on the others only; named held-out files: those trips tested, the rest trained."""
    trips = [_trip(n, np.full(10, 5.0)) for n in ("a", "b", "c")]
    d = _data((4, 8, 5), trips=trips)
    for ho in ("auto", "blocks"):
        folds, kind = D._folds(d, ho, trips)
        assert kind == "four contiguous time folds" and len(folds) == 4
        for f, (train, test) in enumerate(folds):
            assert not (train & test).any() and (train | test).all()
            for i, nb in enumerate((4, 8, 5)):
                own = np.flatnonzero(test & (d.block_trip == i)) - np.flatnonzero(d.block_trip == i)[0]
                assert own.size >= 1 and (np.diff(own) == 1).all()  # a contiguous piece of every trip
                assert own.tolist() == [k for k in range(nb) if min(k * 4 // nb, 3) == f]
    folds, kind = D._folds(d, "leave-one-out", trips)
    assert kind == "leave-one-trip-out" and len(folds) == 3
    for i, (train, test) in enumerate(folds):
        assert not (train & test).any() and (train | test).all()
        assert (test == (d.block_trip == i)).all()
    one = [trips[0]]
    d1 = _data((8,), trips=one)
    folds, kind = D._folds(d1, "auto", one)
    assert kind == "four contiguous time folds" and len(folds) == 4
    tests = [np.flatnonzero(te).tolist() for _, te in folds]
    assert tests == [[0, 1], [2, 3], [4, 5], [6, 7]]
    for train, test in folds:
        assert not (train & test).any() and (train | test).all()
    with pytest.raises(D.GapError, match="at least two trips"):
        D._folds(d1, "leave-one-out", one)
    (train, test), = D._folds(d, ["/captures/b.log"], trips)[0]
    assert (test == (d.block_trip == 1)).all() and (train == (d.block_trip != 1)).all()
    with pytest.raises(D.GapError, match="some but not all"):
        D._folds(d, ["/captures/a.log", "/captures/b.log", "/captures/c.log"], trips)


def test_a_rejected_single_is_never_the_answer_however_much_it_explains():
    """Rolling resistance explains most of the gap but its value lies inside the null band (ordinary
    unit variation); the accessory load explains less and is accepted: with pairs off the answer is
    the accessories."""
    d = _data()
    w = World(d, crr_true=[0.00895] * 2, kw_true=[2.0] * 2, noise=100.0, seed=11, offset=0.0)
    names = ["rolling_resistance", "accessory_load"]
    maps, dbs, ranking, J0b = _scored(w, names, d, VEH_D)
    by = {r["effect"]: r for r in ranking}
    assert ranking[0]["effect"] == "rolling_resistance" and not by["rolling_resistance"]["accepted"]
    assert by["accessory_load"]["accepted"]
    chosen, second, _, _ = D._select(maps, dbs, ranking, d, J0b, _folds(d), np.ones(J0b.size, bool), [None, None], 1,
                                  np.random.default_rng(0), VEH_D, [], None)
    assert chosen == ["accessory_load"] and second is None


def test_the_answers_single_is_the_rankings_first_accepted_not_the_largest_alone():
    """Both singles accepted; rolling resistance removes more held out alone, the accessory load ranks
    first with the bands' help (as in the ranking test above): the answer follows the ranking, and
    with the ranking reversed it follows that."""
    d = _data()
    w = World(d, crr_true=[0.0089] * 2, kw_true=[3.0] * 2, noise=300.0, seed=3, offset=0.6)
    names = ["rolling_resistance", "accessory_load"]
    maps, dbs, ranking, J0b = _scored(w, names, d)
    by = {r["effect"]: r for r in ranking}
    assert all(r["accepted"] for r in ranking)
    assert by["rolling_resistance"]["heldout_shrink"] > by["accessory_load"]["heldout_shrink"]
    for r in ranking:
        r["heldout_shrink_helped"], _, _ = D._helped_heldout(r["effect"], maps, _R(w()), d, J0b, _folds(d), VEH)
    ranking = D._rank(ranking)
    assert ranking[0]["effect"] == "accessory_load"
    for order in (ranking, ranking[::-1]):
        chosen, second, _, _ = D._select(maps, dbs, order, d, J0b, _folds(d), np.ones(J0b.size, bool), [None, None], 1,
                                      np.random.default_rng(0), VEH, [], None)
        assert chosen == [order[0]["effect"]] and second is None


def test_a_single_another_makes_redundant_gives_way_to_it(monkeypatch):
    """Stepwise selection's backward step. The bus has a 12 kW accessory load and no tyre change;
    rolling resistance, whose shape here carries a constant part, takes two thirds of it alone (and
    is accepted, beyond its band). With rolling resistance first in the ranking, the forward step
    finds the accessories given it, the backward step finds rolling resistance adding nothing given
    the accessories: it gives way, and the answer is the accessories, not the lookalike; a runner-up
    the answer makes redundant is no tie either."""
    d = _data()
    w = World(d, crr_true=[CRR0] * 2, kw_true=[12.0] * 2, noise=300.0, seed=4, offset=1.0)
    monkeypatch.setattr(D, "_run_tasks", w.run_tasks)
    names = ["rolling_resistance", "accessory_load"]
    maps, dbs, ranking, J0b = _scored(w, names, d)
    by = {r["effect"]: r for r in ranking}
    assert by["rolling_resistance"]["accepted"] and by["accessory_load"]["accepted"]
    assert 0.5 < by["rolling_resistance"]["heldout_shrink"] < by["accessory_load"]["heldout_shrink"]
    order = [by["rolling_resistance"], by["accessory_load"]]  # as if the bands' help had put it first
    pair_rows = [{"effect": "+".join(names), "effects": names, "train_shrink": 0.9}]
    notes = []
    chosen, second, _, dominant = D._select(maps, dbs, order, d, J0b, _folds(d), np.ones(J0b.size, bool), [None, None], 1,
                                            np.random.default_rng(0), VEH, notes, pair_rows)
    assert chosen == ["accessory_load"] and second is None, notes
    assert dominant == {"rolling_resistance": "accessory_load"}
    assert any("rolling_resistance gives way to accessory_load" in n for n in notes), notes
    # the tie rule: the runner-up the answer makes redundant is no tie, an undecided one is
    rows = [{"effect": "accessory_load", "heldout_shrink_helped": 0.80, "accepted": True},
            {"effect": "rolling_resistance", "heldout_shrink_helped": 0.79, "accepted": True}]
    assert D._tied(["accessory_load"], rows, None, dominant) is None
    assert D._tied(["accessory_load"], rows, None, {})["effects"] == ["accessory_load", "rolling_resistance"]
    # a runner-up the data do not accept: redundancy over it says nothing, still a tie
    rows[1]["accepted"] = False
    assert D._tied(["accessory_load"], rows, None, dominant)["effects"] == ["accessory_load", "rolling_resistance"]
    # ranked below the runner-up, the answer's lead is not established: still a tie
    rows[1]["accepted"], rows[0]["heldout_shrink_helped"] = True, 0.78
    assert D._tied(["accessory_load"], rows, None, dominant)["effects"] == ["accessory_load", "rolling_resistance"]


def test_trips_of_two_buses_are_refused():
    a, b, c = (_trip(n, np.full(10, 5.0)) for n in "abc")
    a.bus, b.bus, c.bus = "bus-1", "bus-1", "bus-2"
    D._check_one_bus([a, b])
    with pytest.raises(D.GapError, match="different buses"):
        D._check_one_bus([a, b, c])


@pytest.mark.parametrize("heldout, floor, effects", [
    (0.30, None, ["unexplained"]),         # 30 % of the objective, no floor: not the cause
    (0.40, None, ["accessory_load"]),      # 40 %, no floor: 35 % of it is enough (EXPLAINS_MOST_NO_FLOOR)
    (0.40, 0.30, ["accessory_load"]),      # 40 of the 70 % above the type's floor: 57 %, the cause
    (0.40, 0.10, ["unexplained"]),         # 40 of 90 %: 44 %, not
    (0.40, 1.20, ["unexplained"]),         # the bus is within its type's floor: the plain share decides
])
def test_with_the_types_floor_an_answer_explains_half_of_what_lies_above_it(heldout, floor, effects):
    trips = [_trip("a", np.full(361, 8.0)), _trip("b", np.full(361, 8.0))]
    d = _data(trips=trips)
    R0 = _R(np.full(d.trip_of.size, 3000.0))
    J0b = D._J_blocks(R0, d)
    after_b = J0b * (1 - heldout)
    Fb = None if floor is None else J0b * floor
    ranking = [{"effect": "accessory_load", "params": {"kw": 3.0}, "param_interval": {"kw": [2.5, 3.5]},
                "heldout_shrink": heldout, "train_shrink": heldout, "accepted": True}]
    s = D._summary(trips=trips, d=d, R0=R0, R1=R0, J0b=J0b, J1b=J0b, after_b=after_b, test_all=np.ones(J0b.size, bool),
                   ranking=ranking, pair_rows=[], chosen=["accessory_load"], final_items=(("accessory_load", 3.0),),
                   metric="battery_energy", heldout_shrink_total=heldout, fold_kind="leave-one-trip-out", notes=[], failed=[],
                   veh=VEH, cands=["accessory_load"], second=None, calib=None, Fb=Fb)
    assert s["effects"] == effects, s["notes"]
    g = s["gap"]
    if floor is None or floor >= 1:
        assert g["objective_shrink_heldout_above_floor"] is None
    else:
        want = heldout / (1 - floor)
        assert g["objective_shrink_heldout_above_floor"] == pytest.approx(want)
        assert s["ranking"][0]["heldout_shrink_above_floor"] == pytest.approx(want)
        assert g["objective_floor_heldout"] == pytest.approx(floor * J0b.sum())
    assert g["objective_shrink_heldout"] == heldout


def test_with_the_types_floor_a_second_effect_is_scored_on_what_lies_above_it(monkeypatch):
    """The second of a pair must remove MIN_SHRINK of what the first leaves *above the type's floor*
    (what model-form error leaves on a clean bus of the type, which no effect reaches): a sliver of
    the whole remainder can be half of what lies above the floor, and then it is accepted; with a
    lower floor the same gain is not."""
    d = _data()
    w = World(d, crr_true=[0.0090625] * 2, kw_true=[8.0, 8.0], noise=9000.0, seed=7, offset=0.0)
    monkeypatch.setattr(D, "_run_tasks", w.run_tasks)
    names = ["rolling_resistance", "accessory_load"]
    maps, dbs, ranking, J0b = _scored(w, names, d)
    folds, test_all = _folds(d), np.ones(J0b.size, bool)
    m2 = maps["accessory_load"]
    v2 = float(m2.fine[D._fit_idx(m2.Jb, test_all)])
    after1_b = dbs["accessory_load"][1]

    def back():
        return D._with_first(m2, v2, "accessory_load", "rolling_resistance", d, J0b, folds, test_all, [None, None], 1,
                             np.random.default_rng(0), VEH, after1_b)

    plain = back()
    rs = plain["remainder_shrink"]
    assert 0 < rs < D.MIN_SHRINK_SECOND_NO_FLOOR and not plain["accepted"] and plain["p05"] > 0
    assert plain["remainder_shrink_above_floor"] is None
    for above, accepted in ((0.5, True), (0.2, False)):
        d.floor_b = after1_b * (1 - rs / above)  # the floor under which `above` of the rest is the gain
        c = back()
        assert c["remainder_shrink_above_floor"] == pytest.approx(above)
        assert c["remainder_shrink"] == pytest.approx(rs)  # the plain share is unchanged, and reported
        assert c["accepted"] is accepted
    d.floor_b = after1_b * 1.5  # the first left less than the floor: the plain share decides
    c = back()
    assert c["remainder_shrink_above_floor"] is None and not c["accepted"]


@pytest.mark.parametrize("noise", [7000.0, 8000.0])
def test_without_a_floor_a_second_effect_needs_less_of_the_whole_remainder(monkeypatch, noise):
    """A gain between the two shares (0.175 and 0.25 of what the accessories leave): without the
    type's floor the remainder still holds the model-form error, and the second effect's share is
    MIN_SHRINK_SECOND_NO_FLOOR of all of it, so it is accepted; with a floor of zero the same gain
    is the share above the floor, and the floor's rule, MIN_SHRINK, refuses it."""
    d = _data()
    w = World(d, crr_true=[0.0090625] * 2, kw_true=[8.0, 8.0], noise=noise, seed=7, offset=0.0)
    monkeypatch.setattr(D, "_run_tasks", w.run_tasks)
    maps, dbs, ranking, J0b = _scored(w, ["rolling_resistance", "accessory_load"], d)
    folds, test_all = _folds(d), np.ones(J0b.size, bool)
    m2 = maps["accessory_load"]
    v2 = float(m2.fine[D._fit_idx(m2.Jb, test_all)])

    def back():
        return D._with_first(m2, v2, "accessory_load", "rolling_resistance", d, J0b, folds, test_all, [None, None], 1,
                             np.random.default_rng(0), VEH, dbs["accessory_load"][1])

    assert D.MIN_SHRINK_SECOND_NO_FLOOR == pytest.approx(0.175)  # a quarter, scaled as the answer's half (0.35 / 0.5)
    plain = back()
    rs = plain["remainder_shrink"]
    assert D.MIN_SHRINK_SECOND_NO_FLOOR <= rs < D.MIN_SHRINK and plain["p05"] > 0, rs
    assert plain["accepted"] and plain["remainder_shrink_above_floor"] is None
    d.floor_b = np.zeros(J0b.size)
    c = back()
    assert c["remainder_shrink_above_floor"] == pytest.approx(rs) and not c["accepted"]


def test_every_switch_is_tried_as_a_second_effect_whatever_superposition_says(monkeypatch):
    """Forward selection simulates, with each first effect on, its best partners by superposition
    and every switch (an effect without a parameter) and the overrun converter (``REAL_SECONDS``,
    a parameter since its scale): they change the regimes the first acts in, which superposition
    cannot see. Here the superposed pairs never name the converter."""
    d = _data()
    w = World(d, crr_true=[0.013, 0.013], kw_true=[6.0, 6.0], noise=300.0, seed=8, offset=0.0)
    names = ["rolling_resistance", "accessory_load"]
    maps, dbs, ranking, J0b = _scored(w, names, d)
    R = maps["accessory_load"].R[:1]
    maps["converter_overrun"] = D._Map("converter_overrun", np.array([np.nan]), R, np.array([np.nan]), D._J_blocks(R, d))
    dbs["converter_overrun"] = (np.zeros(J0b.size), J0b.copy(), [0, 0])
    tried = []
    monkeypatch.setattr(D, "_with_first", lambda m1, v1, first, name, *a, **k: tried.append((first, name)))
    pair_rows = [{"effect": "+".join(names), "effects": names, "train_shrink": 0.9}]
    folds, test_all = _folds(d), np.ones(J0b.size, bool)
    D._select(maps, dbs, ranking, d, J0b, folds, test_all, [None, None], 1, np.random.default_rng(0), VEH, [], pair_rows)
    firsts = [r["effect"] for r in ranking if r["heldout_shrink"] > 0][:D.BEAM]
    assert set(firsts) == set(names)
    for f in firsts:
        assert (f, "converter_overrun") in tried, tried
    assert ("accessory_load", "rolling_resistance") in tried and ("rolling_resistance", "accessory_load") in tried


@pytest.mark.parametrize("pair_shrink, kept", [(0.18, False), (0.30, True)])
def test_a_pair_must_remove_a_quarter_of_the_objective_as_a_single_must(monkeypatch, pair_shrink, kept):
    """Each effect of a pair earning its place on the other's remainder (above the type's floor) is
    not enough: the pair as a model must remove MIN_SHRINK of the held-out objective."""
    d = _data()
    w = World(d, crr_true=[0.013, 0.013], kw_true=[6.0, 6.0], noise=300.0, seed=8, offset=0.0)
    names = ["rolling_resistance", "accessory_load"]
    maps, dbs, ranking, J0b = _scored(w, names, d)
    for r in ranking:
        r["accepted"] = False  # neither accepted alone: only the pair could be the answer

    def fake(m1, v1, first, name, *a, **k):
        return {"effect": name, "with": first, "remainder_shrink": 0.3, "remainder_shrink_above_floor": 0.6, "p05": 1.0,
                "accepted": True, "v1": v1, "v2": 1.0, "after_b": J0b * (1 - pair_shrink), "fold_params": []}

    monkeypatch.setattr(D, "_with_first", fake)
    pair_rows = [{"effect": "+".join(names), "effects": names, "train_shrink": 0.9}]
    notes = []
    chosen, second, _, _ = D._select(maps, dbs, ranking, d, J0b, _folds(d), np.ones(J0b.size, bool), [None, None], 1,
                                  np.random.default_rng(0), VEH, notes, pair_rows)
    if kept:
        assert sorted(chosen) == sorted(names) and second is not None
    else:
        assert chosen == [] and second is None
        assert any("under 0.25" in n for n in notes), notes


@pytest.mark.parametrize("factor, accepted", [(0.6, False), (1.6, True)])
def test_an_effect_counts_only_beyond_its_band_on_the_causes_side(factor, accepted):
    """A rolling resistance 40 % *under* the preset's fits as well as one 60 % over it, and removes as
    much of the objective; but newer tyres are the type's spread, not the dragging or under-inflated
    tyre the effect stands for (EffectSpec.fault): only the one over it is a diagnosis."""
    d = _data()
    w = World(d, crr_true=[CRR0 * factor] * 2, kw_true=[0.0, 0.0], noise=300.0, seed=9)
    maps, dbs, ranking, J0b = _scored(w, ["rolling_resistance"], d)
    row = ranking[0]
    assert row["params"]["crr"] == pytest.approx(CRR0 * factor, rel=0.05)
    assert row["heldout_shrink"] > 0.9 and row["heldout_improvement_p05"] > 0  # it explains the gap either way
    assert row["accepted"] is accepted and row["param_outside_null_band"] is accepted


def test_the_causes_side_of_each_effect():
    sp = D.SPECS
    lo, hi = sp["rolling_resistance"].band(VEH)
    assert sp["rolling_resistance"].beyond_band(VEH, hi * 1.01) and not sp["rolling_resistance"].beyond_band(VEH, lo * 0.9)
    np.testing.assert_array_equal(sp["rolling_resistance"].beyond_band(VEH, np.array([lo * 0.9, CRR0, hi * 1.01])), [False, False, True])
    lo, hi = sp["regen_limit"].band(VEH)
    assert sp["regen_limit"].beyond_band(VEH, lo * 0.9) and not sp["regen_limit"].beyond_band(VEH, VEH.control.regen_max_kw)
    lo, hi = sp["final_drive"].band(VEH)  # an axle ratio is a cause either way
    assert sp["final_drive"].beyond_band(VEH, lo * 0.95) and sp["final_drive"].beyond_band(VEH, hi * 1.05)
    assert sp["engine_braking"].beyond_band(VEH, 0.0)  # no band: the held-out gain decides
    assert {n for n in D.LIBRARY if sp[n].param and sp[n].fault == 0} == {"final_drive"}


@pytest.mark.parametrize("factor, accepted", [(0.6, False), (1.6, True)])
def test_a_second_effect_counts_only_beyond_its_band_on_the_causes_side(monkeypatch, factor, accepted):
    """The same for the second effect of a pair: beside an accessory load, a rolling resistance
    under the type's removes the remainder as well as one over it, and is not named."""
    d = _data()
    w = World(d, crr_true=[CRR0 * factor] * 2, kw_true=[6.0, 6.0], noise=300.0, seed=10, offset=0.0)
    monkeypatch.setattr(D, "_run_tasks", w.run_tasks)
    maps, dbs, ranking, J0b = _scored(w, ["rolling_resistance", "accessory_load"], d)
    folds, test_all = _folds(d), np.ones(J0b.size, bool)
    m1 = maps["accessory_load"]
    v1 = float(m1.fine[D._fit_idx(m1.Jb, test_all)])
    c = D._with_first(m1, v1, "accessory_load", "rolling_resistance", d, J0b, folds, test_all, [None, None], 1,
                      np.random.default_rng(0), VEH, dbs["accessory_load"][1])
    assert c["v2"] == pytest.approx(CRR0 * factor, rel=0.05)
    assert c["remainder_shrink"] > 0.9 and c["p05"] > 0
    assert c["accepted"] is accepted


# -- the ranking: each effect with the null bands' help ---------------------------------------------

@pytest.mark.parametrize("crr_true, kw_true, offset", [(0.0089, 3.0, 0.6), (0.0086, 2.0, 0.6), (0.0086, 2.0, 1.0)])
def test_effects_are_ranked_with_the_other_parameters_free_within_their_null_bands(crr_true, kw_true, offset):
    """An accessory load of 2-3 kW on a bus whose tyres are at the type's upper edge (crr within the
    null band): alone, rolling resistance takes the constant draw through its own mean and the tyres'
    part and ranks first; with the other parameter free within its band beside each candidate, the
    accessories rank first. The helped score is the world's own objective at the fold's fitted
    values (the candidate over its range, the other within its band), on the held-out trip."""
    d = _data()
    w = World(d, crr_true=[crr_true] * 2, kw_true=[kw_true] * 2, noise=300.0, seed=3, offset=offset)
    names = ("rolling_resistance", "accessory_load")
    key = {"rolling_resistance": "crr", "accessory_load": "kw"}
    maps = {n: w.map(n) for n in names}
    R0 = _R(w())
    J0b = D._J_blocks(R0, d)
    rows = []
    for n in names:
        row, *_ = D._score_single(maps[n], d, J0b, _folds(d), np.random.default_rng(0), VEH_D)
        rows.append(dict(row))
    assert max(rows, key=lambda r: r["heldout_shrink"])["effect"] == "rolling_resistance"  # the plain score misranks
    for row in rows:
        n = row["effect"]
        o = next(x for x in names if x != n)
        row["heldout_shrink_helped"], after_b, fold_vals = D._helped_heldout(n, maps, R0, d, J0b, _folds(d), VEH_D)
        lo, hi = D.SPECS[o].band(VEH_D)
        after, tot = 0.0, 0.0
        for i, vals in enumerate(fold_vals):  # fold i tests trip i
            assert lo - 1e-12 <= vals[o] <= hi + 1e-12, (o, vals)
            test = w.trip_of == i
            after += w.J(test, **{key[k]: v for k, v in vals.items()})
            tot += w.J(test)
        assert row["heldout_shrink_helped"] == pytest.approx(1 - after / tot, rel=1e-6)
        assert after_b[d.block_trip == 0].sum() == pytest.approx(w.J(w.trip_of == 0, **{key[k]: v for k, v in fold_vals[0].items()}), rel=1e-6)
    assert D._rank(rows)[0]["effect"] == "accessory_load"


def test_the_bands_help_is_fitted_on_the_training_trips_only():
    """Two buses alike on trip 0 and unlike on trip 1 (tyres at either edge of their band, another
    accessory load): the fold that trains on trip 0 fits the same values on both, the one that trains
    on trip 1 does not."""
    d = _data()
    a = World(d, crr_true=[0.0089, 0.0089], kw_true=[3.0, 3.0], noise=300.0, seed=3, offset=0.6)
    b = World(d, crr_true=[0.0089, 0.0072], kw_true=[3.0, 1.5], noise=300.0, seed=3, offset=0.6)
    got = []
    for w in (a, b):
        maps = {n: w.map(n) for n in ("rolling_resistance", "accessory_load")}
        R0 = _R(w())
        got.append(D._helped_heldout("accessory_load", maps, R0, d, D._J_blocks(R0, d), _folds(d), VEH)[2])
    assert got[0][0] != got[1][0], got  # fold 0 trains on trip 1: the buses differ there
    assert got[0][1] == got[1][1], got  # fold 1 trains on trip 0, alike on both


def test_a_single_the_ranking_cannot_tell_from_the_next_is_not_named():
    """Against the preset (the ranking with the bands' help, no floor), a single ranked less than
    TIE_MARGIN above the next candidate is not named: on the independent plant below that margin 4
    of 7 named answers of seeds 7 and 11 were the wrong effect (docs/gap.md step 16). A clear margin,
    a pair, a floor or a ranking without the bands' help leave the answer as it is."""
    def row(e, helped):
        return {"effect": e, "heldout_shrink": helped - 0.02, "heldout_shrink_helped": helped}

    tied = [row("aero_drag", 0.683), row("rolling_resistance", 0.641), row("engine_braking", 0.638)]
    t = D._tied(["aero_drag"], tied, None)
    assert t["effects"] == ["aero_drag", "rolling_resistance"] and t["margin"] == pytest.approx(0.042)
    clear = [row("aero_drag", 0.70), row("rolling_resistance", 0.70 - D.TIE_MARGIN - 1e-9)]
    assert D._tied(["aero_drag"], clear, None) is None
    assert D._tied(["aero_drag"], tied, 5000.0) is None  # a district's floor: not measured there, not applied
    assert D._tied(["aero_drag", "rolling_resistance"], tied, None) is None  # a pair
    plain = [{k: v for k, v in r.items() if k != "heldout_shrink_helped"} for r in tied]
    assert D._tied(["aero_drag"], plain, None) is None
    # the answer says which two and names neither
    txt = D._answer(["none"], {}, 0.66, [], ["aero_drag"], None, t)
    assert "aero_drag or rolling_resistance" in txt and txt.endswith("none (within the null bands the bus's own variation leaves under 12 % of the energy gap)")
    assert D.TIE_MARGIN == 0.05
    # in the summary's answer: `none` or `unexplained` by the gap within the null bands, the single partial
    notes = []
    eff, part, t2 = D._untie(["aero_drag"], ["aero_drag"], [], tied, None, 8.0, notes)
    assert eff == ["none"] and part == ["aero_drag"] and t2 == t and "do not tell them apart" in notes[0]
    eff, part, _ = D._untie(["aero_drag"], ["aero_drag"], [], tied, None, -15.0, [])
    assert eff == ["unexplained"] and part == ["aero_drag"]
    eff, part, t3 = D._untie(["aero_drag"], ["unexplained"], ["aero_drag"], tied, None, -15.0, [])
    assert (eff, part, t3) == (["unexplained"], ["aero_drag"], None)  # already not named: no tie to report
    assert D._untie(["aero_drag"], ["aero_drag"], [], clear, None, 8.0, []) == (["aero_drag"], [], None)


def test_validations_score_counts_wrong_names_and_ties_apart():
    """`gap validate`'s score: a single named with another effect is counted as named wrongly, and
    one not named for a tie (step 16) with the hidden effect among the two is counted apart; neither
    is 'answered exactly'."""
    from tcdiag.gap.validate import score

    def res(effects, answer, tie=None):
        return {"kind": "single", "effects": effects, "answer": answer, "top1": (tie or answer)[0],
                "truth_label": effects[0], "answer_label": answer[0], "true_effect_heldout_shrink": 0.5,
                "param_rel_error": {}, "energy_gap_before_pct": 5.0, "truth_ledger_shrink": None, "tie": tie}

    s = score([res(["rolling_resistance"], ["rolling_resistance"]),
               res(["rolling_resistance"], ["aero_drag"]),
               res(["rolling_resistance"], ["none"], tie=["aero_drag", "rolling_resistance"]),
               res(["payload_mass"], ["none"], tie=["aero_drag", "engine_braking"])])
    assert s["single_exact"] == 0.25 and s["single_named_wrong"] == 0.25 and s["single_tie_with_truth"] == 0.25


def test_the_energy_readings_median_leaves_out_an_effect_that_cannot_move_the_energy():
    """The energy-gap shrink of an aged pack is 0 by construction (its resistance never changes the
    terminal energy V·I the metric counts): the second median leaves such singles out, and only
    them; the plain one keeps them."""
    from tcdiag.gap.validate import _moves_energy, score

    assert _moves_energy({"heldout_gap_before_wh": 800.0, "heldout_gap_after_wh": 800.0}) is False
    assert _moves_energy({"heldout_gap_before_wh": 800.0, "heldout_gap_after_wh": 120.0}) is True
    assert _moves_energy({"heldout_gap_before_wh": -50.0, "heldout_gap_after_wh": -51.0}) is True
    assert _moves_energy(None) is None

    def res(effect, gap_shrink, moves):
        return {"kind": "single", "effects": [effect], "answer": [effect], "top1": effect, "truth_label": effect,
                "answer_label": effect, "true_effect_heldout_shrink": 0.5, "true_effect_heldout_gap_shrink": gap_shrink,
                "true_effect_moves_energy": moves, "param_rel_error": {}, "energy_gap_before_pct": 5.0,
                "truth_ledger_shrink": None, "tie": None}

    rows = [res("battery_resistance", 0.0, False), res("battery_resistance", 0.0, False), res("payload_mass", 0.7, True),
            res("aero_drag", 0.9, True), res("accessory_load", 0.95, True)]
    s = score(rows)
    assert s["median_heldout_gap_shrink_true_effect"] == 0.7
    assert s["median_heldout_gap_shrink_true_effect_on_energy"] == 0.9 and s["n_single_on_energy"] == 3


def _road_world(monkeypatch, extra_slow, extra_fast):
    """A bus whose extra road load, read as a crr, is ``extra_slow`` below 40 km/h and
    ``extra_fast`` above: the battery-power residual of each observation for a model crr."""
    d = _data((6, 6))
    n = d.trip_of.size
    v = np.where((np.arange(n) // PER_BLOCK) % 2 == 0, 20.0, 70.0)  # blocks at town and at highway speed
    monkeypatch.setattr(D, "_obs_speed", lambda trips, dd: v)
    truth = CRR0 + np.where(v < D.SPLIT_KPH, extra_slow, extra_fast)
    res = lambda crr: _R(K_CRR * (truth - crr))  # noqa: E731
    grid = D.SPECS["rolling_resistance"].grid
    maps = {"rolling_resistance": D._build_map("rolling_resistance", list(grid), np.stack([res(g) for g in grid]), d)}
    R0 = res(CRR0)
    return d, maps, R0, D._J_blocks(R0, d)


def test_the_speed_split_reads_a_rolling_resistance_at_each_speed(monkeypatch):
    d, maps, R0, J0b = _road_world(monkeypatch, 0.001, 0.005)
    sp = D._speed_split("rolling_resistance", maps, R0, d, [None, None], [("rolling_resistance", CRR0 + 0.003)])
    step = (D.SPECS["rolling_resistance"].hi - D.SPECS["rolling_resistance"].lo) / (D.FINE - 1)
    assert sp["slow"] == pytest.approx(CRR0 + 0.001, abs=step) and sp["fast"] == pytest.approx(CRR0 + 0.005, abs=step)
    assert sp["slow_obs"] == sp["fast_obs"] == 360


@pytest.mark.parametrize("slow,fast,named", [
    (0.003, 0.004, True),    # a tyre: nearly the same at both speeds
    (0.003, 0.0085, True),   # growing, under three times
    (0.001, 0.005, False),   # five times larger at speed: drag's signature
    (-0.001, 0.004, False),  # there at speed only
    (0.004, 0.0005, True),   # larger in town (launches): not drag's
])
def test_a_rolling_resistance_that_grows_as_drag_does_is_not_named(monkeypatch, slow, fast, named):
    d, maps, R0, J0b = _road_world(monkeypatch, slow, fast)
    notes = []
    val = CRR0 + 0.5 * (slow + fast)
    chosen, second, _ = D._road_load_check(["rolling_resistance"], None, maps, {"rolling_resistance": val}, d, J0b, R0,
                                           [None, None], VEH, notes)
    assert (chosen == ["rolling_resistance"]) is named
    assert bool(notes) is (not named) and all("step 18" in n for n in notes)
    # in a pair the other effect stays as its single (accepted alone), the pair's fit dropped with
    # the rolling resistance: the other's value the pair's refit gave it too
    maps["accessory_load"] = D._build_map("accessory_load", [0.0, 5.0, 10.0], np.stack([R0, R0, R0]), d)
    pair_fit = {"rolling_resistance": val, "accessory_load": 2.5}
    for accepted in (True, False):
        ranking = [{"effect": "accessory_load", "accepted": accepted}, {"effect": "rolling_resistance", "accepted": True}]
        notes = []
        chosen, second, refined = D._road_load_check(["accessory_load", "rolling_resistance"], {"after_b": J0b}, maps, dict(pair_fit),
                                                     d, J0b, R0, [None, None], VEH, notes, ranking)
        if named:
            assert chosen == ["accessory_load", "rolling_resistance"] and second is not None and refined == pair_fit
        else:
            assert chosen == (["accessory_load"] if accepted else []) and second is None
            assert refined == {}  # the single's own fit (_chosen_items), not the pair's 2.5 kW
            assert any("not accepted as a single" in n for n in notes) is (not accepted)


def test_without_enough_driving_on_either_side_the_split_says_nothing(monkeypatch):
    d, maps, R0, J0b = _road_world(monkeypatch, -0.001, 0.004)
    monkeypatch.setattr(D, "_obs_speed", lambda trips, dd: np.full(d.trip_of.size, 20.0))  # a town bus: no fast side
    assert D._speed_split("rolling_resistance", maps, R0, d, [None, None], [("rolling_resistance", CRR0)]) is None
    assert D._road_load_check(["rolling_resistance"], None, maps, {"rolling_resistance": CRR0 + 0.002}, d, J0b, R0,
                              [None, None], VEH, [])[0] == ["rolling_resistance"]


# -- against a preset, a type's standby draw is not an accessory load -------------------------------

def test_accessories_within_a_types_standby_draw_are_named_against_a_district_not_a_preset():
    """2 kW more electric draw than the preset: against a district's calibration (its units differ by
    ±0.6 kW) an accessory load, accepted; against the preset, which carries no standby draw at all,
    within what a bus type may draw (STANDBY_TYPE_KW) and not accepted, with a note saying why. At
    4 kW it is beyond both, and accepted against either."""
    from tcdiag.vehicle.effects import STANDBY_TYPE_KW

    assert D.SPECS["accessory_load"].null_band(VEH) == (-0.6, STANDBY_TYPE_KW)
    assert D.SPECS["accessory_load"].null_band(VEH_D) == (-0.6, 0.6)
    d = _data()
    for kw, preset_ok in ((2.0, False), (4.0, True)):
        w = World(d, crr_true=[0.008] * 2, kw_true=[kw] * 2, noise=100.0, seed=5, offset=0.0)
        for veh, want in ((VEH_D, True), (VEH, preset_ok)):
            _, _, ranking, _ = _scored(w, ["accessory_load"], d, veh)
            row = ranking[0]
            assert abs(row["params"]["kw"] - kw) < 0.3, row["params"]
            assert row["accepted"] is want, (kw, veh.district_calibrated, row)
            notes = D._type_band_notes(ranking, veh)
            assert bool(notes) is (not veh.district_calibrated and not preset_ok), notes
            if notes:
                assert "within what a bus type may differ from the preset" in notes[0] and "gap calibrate" in notes[0]


def test_against_a_preset_the_bands_help_is_the_units_spread_not_the_types():
    """The ranking's help (step 15) is what one bus's own spread does beside a candidate: against a
    preset too the accessories help within ±0.6 kW, not the type's STANDBY_TYPE_KW, or a candidate
    would take half of a real accessory load for free (a final drive ranked above a 5.4 kW load)."""
    d = _data()
    w = World(d, crr_true=[0.008] * 2, kw_true=[5.0] * 2, noise=100.0, seed=7, offset=0.0)
    maps = {n: w.map(n) for n in ("rolling_resistance", "accessory_load")}
    R0 = _R(w())
    _, _, fold_vals = D._helped_heldout("rolling_resistance", maps, R0, d, D._J_blocks(R0, d), _folds(d), VEH)
    lo, hi = D.SPECS["accessory_load"].band(VEH)
    assert hi < D.SPECS["accessory_load"].null_band(VEH)[1]
    for vals in fold_vals:
        assert lo - 1e-12 <= vals["accessory_load"] <= hi + 1e-12, vals
    assert max(v["accessory_load"] for v in fold_vals) == pytest.approx(hi, abs=0.2)  # it uses the units' edge


# -- step 20: an accessory load draws at a stop what it draws moving ---------------------------------

def _stop_world(monkeypatch, at_stop_kw, moving_kw, stop_blocks=None):
    """A bus whose extra electric draw, read as an accessory load, is ``at_stop_kw`` where it stands
    and ``moving_kw`` where it drives: alternate minutes at a stop and at 30 km/h (or stops only in
    the blocks ``stop_blocks``). The battery-power residual of each observation for a model load."""
    d = _data((6, 6))
    n = d.trip_of.size
    blk = np.arange(n) // PER_BLOCK
    stop = (blk % 2 == 0) if stop_blocks is None else np.isin(blk, stop_blocks)
    v = np.where(stop, 0.0, 30.0)
    monkeypatch.setattr(D, "_obs_speed", lambda trips, dd: v)
    truth = np.where(stop, at_stop_kw, moving_kw)
    res = lambda kw: _R(1000.0 * (truth - kw))  # noqa: E731
    grid = D.SPECS["accessory_load"].grid
    m = D._build_map("accessory_load", list(grid), np.stack([res(g) for g in grid]), d)
    return d, {"accessory_load": m}, res(0.0)


@pytest.mark.parametrize("at_stop, moving, passes", [
    (4.0, 4.0, True),    # a load on the pack: the same standing and driving
    (7.7, 5.7, True),    # a 5.5 kW load beside a type's standby draw that the model lacks at stops
    (2.4, 7.2, False),   # a type's standby draw at stops, a drive loss (degraded motor) fitted as a load moving
    (0.0, 5.0, False),   # there while moving only
    (4.0, 6.5, True),    # more while moving, but most of it there at a stop too: a load (beside a smaller loss)
    (0.2, 1.2, True),    # a difference within the units' band says nothing
])
def test_an_accessory_load_seen_only_while_moving_is_not_named(monkeypatch, at_stop, moving, passes):
    d, maps, R0 = _stop_world(monkeypatch, at_stop, moving)
    rows = [{"effect": "accessory_load", "accepted": True, "heldout_shrink": 0.8},
            {"effect": "motor_degradation", "accepted": True, "heldout_shrink": 0.7}]
    notes = []
    ranking = D._accessory_check(rows, maps, R0, d, [None, None], VEH, notes)
    acc = next(r for r in ranking if r["effect"] == "accessory_load")
    step = (D.SPECS["accessory_load"].hi - D.SPECS["accessory_load"].lo) / (D.FINE - 1)
    assert acc["stop_reading"]["stop"] == pytest.approx(at_stop, abs=step)
    assert acc["stop_reading"]["move"] == pytest.approx(moving, abs=step)
    assert acc["accepted"] is passes
    assert [r["effect"] for r in ranking][0] == ("accessory_load" if passes else "motor_degradation")
    assert bool(notes) is (not passes) and all("step 20" in n for n in notes)


def test_without_enough_time_at_stops_the_accessory_check_says_nothing(monkeypatch):
    d, maps, R0 = _stop_world(monkeypatch, 0.0, 5.0, stop_blocks=[])  # an interstate trip: no stop
    rows = [{"effect": "accessory_load", "accepted": True, "heldout_shrink": 0.8}]
    notes = []
    ranking = D._accessory_check(rows, maps, R0, d, [None, None], VEH, notes)
    assert ranking[0]["accepted"] and "stop_reading" not in ranking[0]
    assert len(notes) == 1 and "not applied" in notes[0]


@pytest.mark.parametrize("first, load_at_stops, second_tried", [
    ("rolling_resistance", True, False),   # a 2 kW load beside a tyre's drag: alone it reads the drag moving too
    ("rolling_resistance", False, False),  # a draw only while moving, tyres or not
    ("engine_braking", True, True),        # beside the engine's drag it is read again, and with that on it is a load
    ("engine_braking", False, False),      # read again, still a draw only while moving
])
def test_an_accessory_load_failing_its_signature_is_no_first_and_a_second_only_beside_the_engines_drag(
        monkeypatch, first, load_at_stops, second_tried):
    """Forward selection never starts from an accessory load step 20 turned down, however well
    superposition pairs it. As a second it is read again with the first on only beside the engine's
    drag (ENGINE_DRAG), and tried where it then passes: alone, a load beside engine braking reads the
    engine's drag too where the bus moves. (Read again beside any first, a load the first leaves was
    measured: on plant B a wrong first, a payload or a drag area, took part of a degraded motor's loss
    and the rest read as a load evenly enough; docs/gap.md, the thirteenth session.)"""
    d = _data()
    n = d.trip_of.size
    stop = (np.arange(n) // PER_BLOCK) % 2 == 0
    monkeypatch.setattr(D, "_obs_speed", lambda trips, dd: np.where(stop, 0.0, 30.0))
    kw_true = np.where(stop, 2.0 if load_at_stops else 0.0, 2.0 if load_at_stops else 3.0)
    sp1 = D.SPECS[first]
    null = float(sp1.null(VEH)) if first == "rolling_resistance" else 0.0
    p_true, k = (CRR0 + 0.0015, K_CRR) if first == "rolling_resistance" else (15.0, 400.0)  # 6 kW where it moves
    shape = np.where(stop, 0.0, 1.0 + 3.0 * np.sin(2 * np.pi * np.arange(n) / 30.0))  # its own shape, not a constant's
    res = lambda p=null, kw=0.0: _R(k * (p_true - p) * shape + 1000.0 * (kw_true - kw))  # noqa: E731
    maps = {first: D._build_map(first, list(sp1.grid), np.stack([res(p=g) for g in sp1.grid]), d),
            "accessory_load": D._build_map("accessory_load", list(D.SPECS["accessory_load"].grid),
                                           np.stack([res(kw=g) for g in D.SPECS["accessory_load"].grid]), d)}
    R0 = res()
    d.base = R0
    J0b = D._J_blocks(R0, d)
    folds = _folds(d)
    dbs, rows = {}, []
    for name, m in maps.items():
        row, d_b, after_b, fidx = D._score_single(m, d, J0b, folds, np.random.default_rng(0), VEH)
        dbs[name] = (d_b, after_b, fidx)
        rows.append(row)
    ranking = D._accessory_check(D._rank(rows), maps, R0, d, [None, None], VEH, [])
    acc = next(r for r in ranking if r["effect"] == "accessory_load")
    assert acc["signature_failed"] and ranking[-1] is acc  # alone it reads the first's drag moving
    tried = []
    monkeypatch.setattr(D, "_with_first", lambda m1, v1, first, name, *a, **k: tried.append((first, name)))
    pair_rows = [{"effect": f"{first}+accessory_load", "effects": [first, "accessory_load"], "train_shrink": 0.9}]
    chosen, _, _, _ = D._select(maps, dbs, ranking, d, J0b, folds, np.ones(J0b.size, bool), [None, None], 1,
                                np.random.default_rng(0), VEH, [], pair_rows)
    assert all(f != "accessory_load" for f, _ in tried), tried  # never a first
    assert ((first, "accessory_load") in tried) is second_tried, tried
    assert "accessory_load" not in chosen


@pytest.mark.parametrize("rel_hi, accepted", [((1.6, 1.6), True), ((0.9, 1.15), False)])
def test_a_second_effect_beyond_its_band_only_on_the_whole_is_not_named_as_a_single_would_not_be(
        monkeypatch, rel_hi, accepted):
    """The second effect of a pair is held to the single's band rule (_score_single): at most a tenth
    of its block-bootstrap refits may fall within the null band. Beside an accessory load, a rolling
    resistance inside the band on one trip and 15 % beyond it on the other is fitted beyond the
    band on the whole, but a fifth of the resamples put it inside: not named (plant B's clean bus, seed 5
    case 36, was answered aero_drag + a payload of 1,000 kg against a band of 960); one 60 % beyond
    on both trips is."""
    d = _data()
    lo, hi = D.SPECS["rolling_resistance"].null_band(VEH)
    w = World(d, crr_true=[hi * r for r in rel_hi], kw_true=[6.0, 6.0], noise=300.0, seed=12, offset=0.0)
    monkeypatch.setattr(D, "_run_tasks", w.run_tasks)
    maps, dbs, ranking, J0b = _scored(w, ["rolling_resistance", "accessory_load"], d)
    b = np.arange(J0b.size)  # time folds across both trips (the method's default), so that the held-out
    folds = [(b % 3 != k, b % 3 == k) for k in range(3)]  # gain is there and the band rule decides
    test_all = np.ones(J0b.size, bool)
    m1 = maps["accessory_load"]
    v1 = float(m1.fine[D._fit_idx(m1.Jb, test_all)])
    c = D._with_first(m1, v1, "accessory_load", "rolling_resistance", d, J0b, folds, test_all, [None, None], 1,
                      np.random.default_rng(0), VEH, dbs["accessory_load"][1])
    assert c["v2"] > hi  # beyond the band on the whole, either way
    assert c["p05"] > 0
    if accepted:
        assert c["null_band_boot_share"] <= D.SECOND_IN_BAND_MAX and c["accepted"]
    else:
        assert c["null_band_boot_share"] > 2 * D.SECOND_IN_BAND_MAX and not c["accepted"], c["null_band_boot_share"]
