"""The sim-to-real gap diagnosis: where the model and the bus disagree, which effect explains it.

Method (docs/gap.md):

1. **Same inputs.** Each trip's logged road speed drives the backward-facing model on the capture's
   own grid; where the capture logs the gear (ETC2) and the lockup (ETC1) the model follows them, so
   that a shift calibration other than the preset's does not pose as a physical effect. The
   controller's torque split is *not* followed: in this driveline the motor torque is the main
   carrier of every mechanical effect, and imposing the logged one would hide them. The model's
   pack starts at the logged SOC.
2. **Residuals.** Logged minus simulated, per step, of every quantity both sides have (battery
   power, voltage, current, SOC; motor torque, speed, power; motor/vehicle speed ratio; engine
   speed), averaged over 1-s observations. The objective J is the sum of squares of five of them,
   each divided by a scale of ordinary disagreement (:data:`OBJECTIVE`); the battery voltage
   residual has its per-trip offset and drift removed (pack OCV calibration is not an effect).
3. **Response maps, not brute force.** Each candidate effect is simulated at a few values of its
   parameter (:data:`tcdiag.vehicle.effects.SPECS`); the residual of every observation is
   interpolated linearly between them, so the fit is a search over a fine grid of cheap
   evaluations; one more simulation at the optimum refines the map. Pairs use superposition of
   the single-effect changes (coordinate descent), verified by a real simulation of the pair.
4. **Held out.** Parameters are fitted on training blocks and scored on the held-out ones (by
   default four contiguous time folds of every trip; leave-one-trip-out on request; without a
   district the candidates are ranked with the other null-band parameters free within their
   bands, :func:`_helped_heldout`). The held-out improvement is
   tested by a bootstrap over 60-s blocks; the parameter's interval by a bootstrap of the fit.
5. **Accepted** only when the held-out improvement's 5th percentile is above zero, it removes at
   least :data:`MIN_SHRINK` of the held-out J, and the fitted parameter lies outside the effect's
   null band (the values unit-to-unit variation reaches) for at least 90 % of the bootstrap fits.
   Forward selection adds a second effect on the same terms against the first one's remainder.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from ..converter.states import STATE_NAMES
from ..errors import TcdiagError, option
from ..units import J_PER_WH, M_S_TO_KPH, RPM, WH_PER_KWH, rpm_to_rad_s
from ..vehicle.effects import LIBRARY, SPECS, RunConfig, apply_effects
from ..vehicle.model import ENGINE_DELIVERS_NM
from ..vehicle.params import Vehicle, load_vehicle
from .trips import CHANNELS, Trip, TripError, advance_speed, load_trip

ALL_CHANNELS = tuple(CHANNELS)
OBJECTIVE = {"battery_terminal_power_w": 1500.0, "battery_voltage_v": 1.5, "motor_torque_nm": 15.0, "engine_speed_rpm": 40.0,
             "motor_speed_ratio": 0.005}  # scales; the ratio's is relative to its median
RELATIVE = {"motor_torque_nm": 0.0, "battery_terminal_power_w": 0.0}  # proportional part of the scales (see _weights)
POWER_VIA_TORQUE_NM = 15.0  # battery power's scale widened by the motor torque's (see _weights); 0: off
SHIFT_MASK_S = 1.5  # observations this close to a logged gear change are left out of the objective (_near_shift)
DRIVE_WEIGHT = 0.0  # weight of observations where the logged engine drives through the unlocked converter (_converter_drive)
OBS_S = 1.0     # observation length (s): residuals are averaged over it
BLOCK_S = 60.0  # bootstrap / time-fold block (s)
MIN_SHRINK = 0.25
AUTO_HOLDOUT = "blocks"  # "auto" holdout with two trips or more (see _folds)
RANK_HELPED = True  # without a district, rank by the held-out shrink with the null bands' help (_helped_heldout)
EXPLAINS_MOST = 0.5  # an answer naming effects must remove at least half the held-out objective above the type's floor
EXPLAINS_MOST_NO_FLOOR = 0.35  # without a floor (no district): of the whole held-out objective (see _summary)
# a pair's second effect without a floor: of the first's whole remainder, the quarter scaled as the
# answer's half is (0.175; see _with_first)
MIN_SHRINK_SECOND_NO_FLOOR = MIN_SHRINK * EXPLAINS_MOST_NO_FLOOR / EXPLAINS_MOST
REAL_SECONDS = ("converter_overrun",)  # tried as every first's second on real simulations, as a switch is (_select)
TIE_MARGIN = 0.05  # without a floor: a single ranked less than this far above the next candidate is not named (_summary)
UNEXPLAINED_PCT = 12.0  # an energy gap above this that no effect explains is "unexplained", not "none"
BOOT = 400
RATIO_CALIBRATION = 0.03  # a tyre's rolling radius varies this much (wear 2-3 %, pressure, load): not an effect
FINE = 81
METRICS = {"battery_energy": "battery_terminal_power_w", "motor_energy": "motor_power_w", "motor_power": "motor_power_w",
           "battery_power": "battery_terminal_power_w"}


class GapError(TcdiagError, ValueError):
    """The diagnosis cannot run as asked (the message says why)."""


@dataclass
class GapResult:
    """``summary``: gap.json as a dict; ``residuals``: per-observation DataFrame (trip, time, bins,
    logged, simulated before and after); ``traces``: per trip the logged and simulated series the
    report draws."""

    summary: dict
    residuals: pd.DataFrame
    traces: dict = field(default_factory=dict)


# -- simulation tasks (run in worker processes forked after the trips are loaded) -------------------

_CTX: dict = {}


def _trip_vehicle(veh: Vehicle, trip: Trip) -> Vehicle:
    soc = trip.logged.get("battery_soc_pct")
    if soc is not None and np.isfinite(soc).any():
        s0 = float(soc[np.flatnonzero(np.isfinite(soc))[0]]) / 100.0
        veh = veh.replace("battery", soc_initial=min(max(s0, 0.02), 1.0))
    return veh


def _effect_args(items) -> list:
    """(name, value) pairs as :func:`apply_effects` takes them: the values themselves, never text."""
    out = []
    for name, value in items:
        spec = SPECS[name]
        out.append((name, {} if spec.param is None or value is None else {spec.param: float(value)}))
    return out


def sim_channels(trip: Trip, veh: Vehicle, items, formulation="physical") -> dict:
    """Simulate one trip with effects ``items`` [(name, value)]; the simulated channels per step."""
    from ..vehicle.model import simulate_trace

    cfg = apply_effects(RunConfig(vehicle=_trip_vehicle(veh, trip), formulation=formulation), _effect_args(items))
    r = simulate_trace(trip.t, trip.v, gear=trip.gear, locked=trip.locked, config=cfg, name=trip.name, grade_pct=trip.grade,
                      engine=trip.engine, battery_temp_c=trip.battery_temp_c, ambient_c=trip.ambient_c)
    tr = r.trace
    ms = tr.motor_speed_rpm.to_numpy()
    vk = 0.5 * (trip.v[1:] + trip.v[:-1]) * M_S_TO_KPH
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(vk > 10.0, ms / vk, np.nan)
    return {
        "battery_terminal_power_w": tr.battery_terminal_power_w.to_numpy(), "battery_voltage_v": tr.battery_voltage_v.to_numpy(),
        "battery_current_a": tr.battery_current_a.to_numpy(), "battery_soc_pct": tr.battery_soc_pct.to_numpy(),
        "motor_torque_nm": tr.motor_torque_nm.to_numpy(), "motor_speed_rpm": ms,
        "motor_power_w": rpm_to_rad_s(tr.motor_torque_nm.to_numpy() * ms), "motor_speed_ratio": ratio,
        "engine_speed_rpm": tr.engine_speed_rpm.to_numpy(), "state": tr.state_code.to_numpy(),
    }


def _obs_index(trip: Trip):
    """Observation id of every step (1-s groups) and the observation count."""
    tm = 0.5 * (trip.t[1:] + trip.t[:-1])
    ob = np.floor(tm / OBS_S).astype(np.int64)
    ob -= ob[0]
    return ob, int(ob[-1]) + 1


def _obs_mean(x, ob, n):
    ok = np.isfinite(x)
    s = np.bincount(ob[ok], weights=x[ok], minlength=n)
    c = np.bincount(ob[ok], minlength=n)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(c > 0, s / np.maximum(c, 1), np.nan)


def nominal_ratio(veh: Vehicle) -> float:
    """The motor/vehicle speed ratio (rpm per km/h) the vehicle's gearing gives: the final drive and
    the motor's reduction over the wheel's rolling radius."""
    return float(veh.driveline.final_drive * veh.motor.reduction / veh.body.wheel_radius_m * 60.0 / (2 * np.pi) / M_S_TO_KPH)


def residual_obs(trip: Trip, sim: dict, ratio_ref: float) -> np.ndarray:
    """Logged − simulated, averaged per observation: (n_obs, len(ALL_CHANNELS)), NaN where absent.
    ``ratio_ref``: the vehicle's own motor/vehicle speed ratio (:func:`nominal_ratio`), which the
    tyre's offset is read against."""
    ob, n = _obs_index(trip)
    out = np.full((n, len(ALL_CHANNELS)), np.nan)
    for j, c in enumerate(ALL_CHANNELS):
        if c in trip.logged:
            out[:, j] = _obs_mean(trip.logged[c] - sim[c], ob, n)
    # a tyre's rolling radius is not an effect: the motor/vehicle speed ratio's per-trip offset goes
    # when it is within what wear, pressure and load do to the radius (RATIO_CALIBRATION); beyond
    # it the axle ratio differs and the offset stays, the final drive's signature. The offset is the
    # logged ratio's against the vehicle's gearing (ratio_ref), the same for every simulation of the
    # trip: read against each simulation's own ratio, it switched on and off between simulations a
    # hair's breadth apart (a payload that moved the simulated motor speed 0.1 % at the bound:
    # one trip's objective 22,400 at 3,600 kg, 8,400 at 3,700 kg), and clipped to the bound instead,
    # it let an axle ratio 3 % off fit the motor's torque for free (fifteenth session of issue 22)
    j = ALL_CHANNELS.index("motor_speed_ratio")
    y = out[:, j]
    if RATIO_CALIBRATION > 0 and np.isfinite(y).sum() > 10 and "motor_speed_ratio" in trip.logged:
        logged = float(np.nanmedian(trip.logged["motor_speed_ratio"]))
        off = logged - float(ratio_ref)
        if np.isfinite(logged) and logged > 0 and np.isfinite(off) and abs(off) <= RATIO_CALIBRATION * logged:
            out[:, j] = y - off
    # the pack's OCV calibration is not an effect: the voltage residual's offset and drift go
    j = ALL_CHANNELS.index("battery_voltage_v")
    y = out[:, j]
    ok = np.isfinite(y)
    if ok.sum() > 10:
        x = np.arange(n, dtype=float)
        A = np.stack([np.ones(ok.sum()), x[ok]], axis=1)
        coef, *_ = np.linalg.lstsq(A, y[ok], rcond=None)
        out[:, j] = y - (coef[0] + coef[1] * x)
    return out


def _task(args):
    ti, items = args
    trip, veh, form = _CTX["trips"][ti], _CTX["vehicle"], _CTX["formulation"]
    try:
        sim = sim_channels(trip, veh, items, form)
    except Exception as e:  # a trip the model cannot run: reported, the others go on
        return ti, items, None, f"{type(e).__name__}: {e}"
    R = residual_obs(trip, sim, nominal_ratio(veh))
    delta = _CTX.get("delta", {}).get(id(trip))
    if delta is not None:  # the type's model correction of this trip's drive (gap/correction.py)
        R = R - delta
    return ti, items, (R, sim), None


def _make_data(out: dict, trips) -> "_Data":
    """The observations' bookkeeping (blocks, weights) of the baseline simulations in ``out``."""
    n_obs = [out[(i, ())][0].shape[0] for i in range(len(trips))]
    trip_of = np.concatenate([np.full(n, i) for i, n in enumerate(n_obs)])
    blk, btrip, off = [], [], 0
    for i, n in enumerate(n_obs):
        b = np.arange(n) // int(BLOCK_S / OBS_S)
        blk.append(b + off)
        btrip += [i] * (int(b[-1]) + 1)
        off += int(b[-1]) + 1
    return _Data(trips, n_obs, trip_of, np.concatenate(blk), np.array(btrip), _weights(trips, n_obs), None)


def _refine_tasks(maps: dict, nb: int, n_trips: int) -> list:
    """One simulation per trip at each parameterized map's fitted optimum off its grid."""
    refine = []
    for name, m in maps.items():
        if SPECS[name].param is None:
            continue
        p = float(m.fine[_fit_idx(m.Jb, np.ones(nb, bool))])
        if np.min(np.abs(m.values - p)) > 1e-9 * max(1.0, abs(p)):
            refine += [(i, ((name, p),)) for i in range(n_trips)]
    return refine


def _run_tasks(tasks, workers):
    if workers <= 1 or len(tasks) < 4:
        return [_task(t) for t in tasks]
    from .._procs import map_forked

    # forked per call: the workers see this call's trips in _CTX
    return map_forked(_task, tasks, workers)


# -- the statistics -------------------------------------------------------------------------------

@dataclass
class _Data:
    trips: list
    n_obs: list             # per trip
    trip_of: np.ndarray     # per observation
    block_of: np.ndarray    # per observation: global 60-s block id
    block_trip: np.ndarray  # per block
    weights: np.ndarray     # per observation × channel: 1/scale (0 off the objective)
    base: np.ndarray        # residual of the baseline (n_obs_total, channels)
    floor_b: np.ndarray | None = None  # per block: the type's objective floor (gap/floor.py), if known


def _weights(trips, n_obs, form: bool = False):
    """1/scale per observation and channel: the channel's scale of ordinary disagreement, widened
    where the logged value is large by the sensor's proportional error (:data:`RELATIVE`): a torque
    estimate 3 % off at 500 N·m is 15 N·m of residual no effect is responsible for. The widening
    is taken from the *logged* value, so every simulation is scored on the same weights.
    ``form``: the weights of the type's model-form fit (:mod:`tcdiag.gap.calibrate`), which keeps
    the converter's drive observations (:func:`_converter_drive`): its capacity is read there."""
    rows = []
    for tr, n in zip(trips, n_obs):
        w = np.zeros((n, len(ALL_CHANNELS)))
        ob = None
        for c, sc in OBJECTIVE.items():
            if c in tr.logged:
                if c == "motor_speed_ratio":
                    med = np.nanmedian(tr.logged[c]) if np.isfinite(tr.logged[c]).any() else np.nan
                    sc = sc * med if np.isfinite(med) and med > 0 else np.nan
                if not np.isfinite(sc):
                    continue
                rel = RELATIVE.get(c, 0.0)
                if c == "battery_terminal_power_w" and POWER_VIA_TORQUE_NM > 0 and "motor_speed_rpm" in tr.logged:
                    # the motor torque's ordinary disagreement reaches the battery as power through the
                    # motor's speed: at 2,400 rpm 15 N·m is 3.8 kW. Without this, a mismatch of torque
                    # counts twice, and at highway speed the power channel (scale 1.5 kW) weighs it as
                    # a torque scale of 6 N·m: measured on the independent plant's clean interstate
                    # trips, 70-82 % of the objective, the residual 99 % correlated with the motor's
                    # mechanical power mismatch.
                    if ob is None:
                        ob, nn = _obs_index(tr)
                    wm = np.nan_to_num(np.abs(_obs_mean(tr.logged["motor_speed_rpm"], ob, nn)))[:n] * RPM
                    w[:, ALL_CHANNELS.index(c)] = 1.0 / np.sqrt(sc ** 2 + (POWER_VIA_TORQUE_NM * wm) ** 2)
                elif rel > 0:
                    if ob is None:
                        ob, nn = _obs_index(tr)
                    x = np.nan_to_num(_obs_mean(tr.logged[c], ob, nn))[:n]
                    w[:, ALL_CHANNELS.index(c)] = 1.0 / np.sqrt(sc ** 2 + (rel * x) ** 2)
                else:
                    w[:, ALL_CHANNELS.index(c)] = 1.0 / sc
        if SHIFT_MASK_S > 0 and tr.gear is not None:
            w[_near_shift(tr, n)] = 0.0
        if not form and DRIVE_WEIGHT != 1.0:
            w[_converter_drive(tr, n)] *= DRIVE_WEIGHT
        rows.append(w)
    return np.concatenate(rows)


def _converter_drive(trip: Trip, n: int) -> np.ndarray:
    """Observations where the logged engine drives (net torque above the model's
    :data:`~tcdiag.vehicle.model.ENGINE_DELIVERS_NM`) through the unlocked converter (ETC1's
    lockup, or the lockup the trip infers): the converter's torque multiplication, the part of a bus's model that is least known (its K-factor and torque-ratio
    curves are the transmission maker's; the model has ADVISOR's table scaled by one capacity).
    No effect of the library lives there alone: the overrun converter and engine braking act where
    the engine does not drive, a payload in every acceleration, the road load in all motion. On the
    independent plant's clean buses these observations held 27-43 % of the objective in 7-18 % of
    the time (seed 7, cases 0, 6, 10). Stops are not marked. Without a logged engine torque nothing is."""
    eng = trip.engine
    if eng is None or trip.locked is None:
        return np.zeros(n, bool)
    ob, nn = _obs_index(trip)
    net = np.asarray(eng["net_torque_nm"], float)[:ob.size]
    lk = np.asarray(trip.locked, float)[:ob.size]
    vm = 0.5 * (trip.v[1:] + trip.v[:-1])[:net.size]
    # moving: at a stop in gear the idling engine holds the converter's stall torque (40-50 N·m),
    # and there an accessory load is read
    mark = (np.nan_to_num(net, nan=0.0) > ENGINE_DELIVERS_NM) & (np.nan_to_num(lk, nan=1.0) < 0.5) & (vm > MOVING_M_S)
    return (np.bincount(ob[:net.size], weights=mark.astype(float), minlength=nn) > 0)[:n]


def _near_shift(trip: Trip, n: int) -> np.ndarray:
    """Observations within :data:`SHIFT_MASK_S` of a logged gear change (ETC2). A backward model
    shifts at once; a real shift ramps the ratio over half a second or more, dips the torque and
    exchanges the turbine's and engine's momentum through the clutches. No effect of the library
    lives there alone, and there model-form error is largest (on the independent plant's clean
    buses 40-75 % of the objective in 12-26 % of the urban trips' time)."""
    g = np.nan_to_num(np.asarray(trip.gear, float), nan=-1.0)
    t_mid = 0.5 * (trip.t[1:] + trip.t[:-1])
    ch = np.flatnonzero(np.diff(g) != 0) + 1
    ch = ch[(g[ch] > 0) & (g[ch - 1] > 0)]  # a change between two known gears, not a gap in the log
    near = np.zeros(t_mid.size, bool)
    if ch.size:
        tc = t_mid[ch]
        i = np.searchsorted(tc, t_mid)
        d = np.minimum(np.abs(t_mid - tc[np.clip(i, 0, tc.size - 1)]), np.abs(t_mid - tc[np.clip(i - 1, 0, tc.size - 1)]))
        near = d < SHIFT_MASK_S
    ob, nn = _obs_index(trip)
    return (np.bincount(ob, weights=near.astype(float), minlength=nn) > 0)[:n]


def _J_blocks(R, d: _Data):
    """J of each block for residual matrices R (..., n_obs, channels) -> (..., n_blocks)."""
    z = R * d.weights
    np.multiply(z, z, out=z)
    z[np.isnan(z)] = 0.0  # a channel not logged, a dropout (as np.nan_to_num, 4x faster: the fits' inner loop)
    per_obs = z.sum(axis=-1)
    nb = d.block_trip.size
    if per_obs.ndim == 1:
        return np.bincount(d.block_of, weights=per_obs, minlength=nb)
    out = np.zeros(per_obs.shape[:-1] + (nb,))
    for i in range(per_obs.shape[0]):
        out[i] = np.bincount(d.block_of, weights=per_obs[i], minlength=nb)
    return out


@dataclass
class _Map:
    """The response map of one effect: residuals at simulated values, interpolated on a fine grid."""

    name: str
    values: np.ndarray   # simulated parameter values (sorted); [nan] for a switch
    R: np.ndarray        # (len(values), n_obs, channels)
    fine: np.ndarray     # fine parameter grid
    Jb: np.ndarray       # (len(fine), n_blocks)

    def at(self, p):
        """Interpolated residual matrix at parameter p."""
        if self.values.size == 1:
            return self.R[0]
        k = int(np.clip(np.searchsorted(self.values, p) - 1, 0, self.values.size - 2))
        a, b = self.values[k], self.values[k + 1]
        w = float(np.clip((p - a) / (b - a), 0.0, 1.0))
        return (1 - w) * self.R[k] + w * self.R[k + 1]


def _build_map(name, values, R, d: _Data) -> _Map:
    spec = SPECS[name]
    order = np.argsort(values)
    values, R = np.asarray(values, float)[order], R[order]
    if spec.param is None:
        fine = np.array([np.nan])
        Jb = _J_blocks(R, d)
    else:
        fine = np.unique(np.concatenate([np.linspace(spec.lo, spec.hi, FINE), values]))
        m = _Map(name, values, R, fine, None)
        Jb = np.stack([_J_blocks(m.at(p), d) for p in fine])
    return _Map(name, values, R, fine, Jb)


def _folds(d: _Data, holdout, trips):
    nb = d.block_trip.size
    ntrip = len(trips)
    if isinstance(holdout, (list, tuple)) and holdout:
        names = {str(h) for h in holdout}
        test_trips = [i for i, t in enumerate(trips) if t.path in names or t.name in names or any(t.path.endswith(h) for h in names)]
        if not test_trips or len(test_trips) == ntrip:
            raise GapError(f"{option('holdout')} {', '.join(names)}: must name some but not all of the trips")
        test = np.isin(d.block_trip, test_trips)
        return [(~test, test)], "held-out files"
    mode = holdout or "auto"
    if mode == "auto":
        mode = AUTO_HOLDOUT if ntrip >= 2 else "blocks"
    if mode == "leave-one-out":
        if ntrip < 2:
            raise GapError("leave-one-out needs at least two trips")
        return [(d.block_trip != i, d.block_trip == i) for i in range(ntrip)], "leave-one-trip-out"
    if mode == "blocks":
        k = 4
        fold = np.zeros(nb, int)
        for i in range(ntrip):
            idx = np.flatnonzero(d.block_trip == i)
            fold[idx] = np.minimum((np.arange(idx.size) * k) // max(idx.size, 1), k - 1)
        return [(fold != f, fold == f) for f in range(k)], "four contiguous time folds"
    raise GapError(f"{option('holdout')} {mode!r}: choose auto, leave-one-out, blocks or trip files")


def _fit_idx(Jb, train):
    return int(np.argmin(Jb[:, train].sum(axis=1)))


def _heldout(maps_Jb, J0b, folds):
    """Per-block held-out improvement with fold-specific fits; the fine-grid index per fold."""
    d_b = np.zeros(J0b.size)
    after_b = np.zeros(J0b.size)
    idx = []
    for train, test in folds:
        k = _fit_idx(maps_Jb, train)
        idx.append(k)
        after_b[test] = maps_Jb[k, test]
        d_b[test] = J0b[test] - maps_Jb[k, test]
    return d_b, after_b, idx


def _boot_counts(nb, rng, B=BOOT, blocks=None):
    sel = np.arange(nb) if blocks is None else np.flatnonzero(blocks)
    C = np.zeros((B, nb))
    picks = rng.integers(0, sel.size, size=(B, sel.size))
    for i in range(B):
        np.add.at(C[i], sel[picks[i]], 1.0)
    return C


def _score_single(m: _Map, d: _Data, J0b, folds, rng, veh):
    spec = SPECS[m.name]
    nb = J0b.size
    d_b, after_b, fold_idx = _heldout(m.Jb, J0b, folds)
    test_all = np.zeros(nb, bool)
    for _, te in folds:
        test_all |= te
    before = J0b[test_all].sum()
    shrink = float(d_b[test_all].sum() / before) if before > 0 else 0.0
    C = _boot_counts(nb, rng, blocks=test_all)
    boot_d = C @ d_b
    p05 = float(np.percentile(boot_d, 5))
    k_all = _fit_idx(m.Jb, np.ones(nb, bool))
    train_shrink = float(1 - m.Jb[k_all].sum() / J0b.sum()) if J0b.sum() > 0 else 0.0
    row = {"effect": m.name, "params": {}, "param_interval": {}, "train_shrink": train_shrink, "heldout_shrink": shrink,
           "heldout_improvement_p05": p05, "signature": spec.signature}
    in_band_frac = 0.0
    if spec.param is not None:
        p = float(m.fine[k_all])
        Cb = _boot_counts(nb, rng, B=200)
        pb = m.fine[np.argmin(Cb @ m.Jb.T, axis=1)]
        lo, hi = np.percentile(pb, [5, 95])
        row["params"] = {spec.param: p}
        row["param_interval"] = {spec.param: [float(lo), float(hi)]}
        row["param_unit"] = spec.unit
        row["fold_params"] = [float(m.fine[k]) for k in fold_idx]
        if spec.band is not None:
            # a value counts only beyond the band on the cause's side (EffectSpec.fault): a crr under
            # the type's is its spread, not a dragging tyre
            blo, bhi = spec.null_band(veh)
            beyond = spec.beyond_band(veh, p)
            in_band_frac = float((~spec.beyond_band(veh, pb)).mean()) if beyond else 1.0
            row["null_band"] = [float(blo), float(bhi) if bhi < 1e8 else None]
            row["param_outside_null_band"] = bool(beyond)
    row["null_band_boot_share"] = in_band_frac
    row["accepted"] = bool(p05 > 0 and shrink >= MIN_SHRINK and in_band_frac <= 0.1)
    return row, d_b, after_b, fold_idx


def _heldout_gap(m: _Map, fold_idx, folds, d: _Data, R0, ch) -> dict:
    """The headline gap (the metric's energy, Wh) held out: per fold the effect at the value fitted
    on the training blocks, its energy residual summed over the fold's test observations; beside
    the baseline's over the same observations. ``heldout_gap_shrink`` = 1 − |after| / |before|: how
    far the sim-to-real gap in energy closes once the effect is added, where the objective's
    shrink says how far its shape does (the objective also holds the model-form error of every
    second, which cancels in a trip's energy)."""
    j = ALL_CHANNELS.index(ch)
    before = after = 0.0
    for (_, test), k in zip(folds, fold_idx):
        obs = test[d.block_of]
        R = m.R[0] if SPECS[m.name].param is None else m.at(m.fine[k])
        before += float(np.nansum(R0[obs, j])) * OBS_S / J_PER_WH
        after += float(np.nansum(R[obs, j])) * OBS_S / J_PER_WH
    return {"heldout_gap_before_wh": before, "heldout_gap_after_wh": after,
            "heldout_gap_shrink": float(1 - abs(after) / abs(before)) if abs(before) > 1e-9 else None}


def _helped_heldout(name, maps, R0, d, J0b, folds, veh, rounds=2):
    """The held-out shrink of ``name`` with the null bands' help: per fold, on its training blocks
    only, ``name`` fitted over its whole range together with every *other* null-band parameter
    within its band (superposed response maps, coordinate descent), the model then scored on the
    fold's test blocks. What a candidate is ranked by (:func:`_rank`): a type's offsets within its
    bands (tyres at the top of their spread, a drag area a tenth above the preset's) are then no
    candidate's, and the candidate that wins is the one that explains what they leave. Returns the
    shrink, the held-out J per block and, per fold, the fitted {effect: value}."""
    others = [n for n in _nuisance_names() if n in maps and n != name]
    m0, sp0 = maps[name], SPECS[name]
    after_b = np.zeros(J0b.size)
    test_all = np.zeros(J0b.size, bool)
    fold_vals = []
    for train, test in folds:
        test_all |= test
        delta = {n: np.zeros_like(R0) for n in others}
        val = {n: float(SPECS[n].null(veh)) for n in others}
        p0 = float(m0.fine[_fit_idx(m0.Jb, train)]) if sp0.param is not None else None
        d0 = (m0.at(p0) if sp0.param is not None else m0.R[0]) - R0
        for _ in range(rounds):
            for n in others:
                m, sp = maps[n], SPECS[n]
                # the units' band, never the type's (EffectSpec.type_band): the help is what one bus's
                # own spread does beside the candidate; given a type's 2.5 kW of standby draw free, a
                # final drive took half of a 5.4 kW accessory load and ranked above it (seed 7 case 33)
                blo, bhi = sp.band(veh)
                grid = m.fine[(m.fine >= max(blo, sp.lo)) & (m.fine <= min(bhi, sp.hi))]
                grid = np.unique(np.concatenate([grid, [min(max(float(sp.null(veh)), sp.lo), sp.hi)]]))
                rest = R0 + d0 + sum((delta[o] for o in others if o != n), np.zeros_like(R0))
                J = [float(_J_blocks(rest + (m.at(q) - R0), d)[train].sum()) for q in grid]
                val[n] = float(grid[int(np.argmin(J))])
                delta[n] = m.at(val[n]) - R0
            if sp0.param is not None:
                rest = R0 + sum(delta.values(), np.zeros_like(R0))
                J = [float(_J_blocks(rest + (m0.at(q) - R0), d)[train].sum()) for q in m0.fine]
                p0 = float(m0.fine[int(np.argmin(J))])
                d0 = m0.at(p0) - R0
        after_b[test] = _J_blocks(R0 + d0 + sum(delta.values(), np.zeros_like(R0)), d)[test]
        fold_vals.append({**({name: p0} if p0 is not None else {}), **val})
    tot = J0b[test_all].sum()
    return (float(1 - after_b[test_all].sum() / tot) if tot > 0 else 0.0), after_b, fold_vals


def _rank(rows: list) -> list:
    """Candidates by their held-out shrink, best first (never by what they did on their own fit)."""
    return sorted(rows, key=lambda r: -r.get("heldout_shrink_helped", r["heldout_shrink"]))


def _pair_Jb(m1: _Map, m2: _Map, k1: int, d: _Data, R0):
    """J blocks of the superposed pair over m2's fine grid with m1 fixed at fine index k1."""
    base1 = m1.at(m1.fine[k1]) - R0
    return np.stack([_J_blocks(m2.at(p) + base1, d) for p in m2.fine])


def _fit_pair(m1, m2, d, R0, train, rounds=2):
    k1 = _fit_idx(m1.Jb, train)
    k2 = 0
    for _ in range(rounds):
        J2 = _pair_Jb(m1, m2, k1, d, R0)
        k2 = _fit_idx(J2, train)
        J1 = _pair_Jb(m2, m1, k2, d, R0)
        k1 = _fit_idx(J1, train)
    J2 = _pair_Jb(m1, m2, k1, d, R0)
    return k1, k2, J2[k2]


# -- the diagnosis ---------------------------------------------------------------------------------

def _check_one_bus(trips):
    buses = sorted({t.bus for t in trips if t.bus})
    if len(buses) > 1:
        by = {b: [t.name for t in trips if t.bus == b] for b in buses}
        raise GapError("trips of different buses in one diagnosis (use `tcdiag fleet` for a fleet): "
                       + "; ".join(f"{b}: {', '.join(v)}" for b, v in by.items()))


def _candidates(effects):
    if effects in (None, "all", ("all",), ["all"]):
        return list(LIBRARY)
    names = effects.split(",") if isinstance(effects, str) else list(effects)
    names = [n.strip() for n in names if n.strip()]
    bad = [n for n in names if n not in LIBRARY]
    if bad:
        raise GapError(f"unknown effect(s) {', '.join(bad)}; choose from {', '.join(LIBRARY)} or all")
    return names


NEEDS_LOGGED = {"ambient_c": "the ambient air temperature (J1939 AMB, PGN 65269, SPN 171)"}  # what a Trip attribute is
HVAC_MIN_EXCESS_K = 2.0  # hvac_ambient is a candidate where some trip's logged ambient exceeds the setpoint this much


def _unsupported(name: str, trips, veh: Vehicle) -> str | None:
    """Why effect ``name`` cannot act on these trips (None: it can): the logged input it acts through
    (:attr:`EffectSpec.needs`) is in no trip, or, for an HVAC load, the air never gets warm enough
    for it to cool. A candidate that cannot act has no signature; mapping it only costs simulations."""
    need = SPECS[name].needs
    if not need:
        return None
    have = [t for t in trips if getattr(t, need, None) is not None]
    if not have:
        return f"{name} left out: no trip logs {NEEDS_LOGGED.get(need, need)}"
    if name == "hvac_ambient":
        top = max(float(np.nanmax(t.ambient_c)) for t in have)
        if top < veh.control.hvac_setpoint_c + HVAC_MIN_EXCESS_K:
            return (f"{name} left out: the logged ambient air stays at or under {top:.1f} °C, within "
                    f"{HVAC_MIN_EXCESS_K:g} K of the cabin setpoint ({veh.control.hvac_setpoint_c:g} °C): an air conditioner has little to cool")
    return None


MIN_DRIVING_S = 120.0   # moving time a diagnosis needs in all (s): below it the data cannot decide
MIN_DRIVING_MI = 0.25   # and distance (mi)
MOVING_M_S = 1.0        # a step counts as driving above this road speed (m/s)


def _refuse_duplicates(trips) -> None:
    """The same trip given twice (same content, whatever its name) would be held out against itself."""
    from .._hashing import file_sha256

    seen = {}
    for tp in trips:
        if isinstance(tp, Trip):
            continue
        try:
            h = file_sha256(tp)
        except OSError:
            continue  # load_trip says what is wrong with it
        if h in seen:
            raise GapError(f"the same trip given twice: {seen[h]} and {tp} have the same content "
                           "(a trip held out against itself would score its own fit)")
        seen[h] = str(tp)


def _driving(trip: Trip) -> tuple:
    moving = 0.5 * (trip.v[1:] + trip.v[:-1]) > MOVING_M_S
    return float(np.sum(trip.dt[moving])), float(trip.miles)


def _enough_driving(trips, notes) -> list:
    """Trips with too little driving to tell an effect from noise are left out (noted); with too
    little in all, the data cannot decide and the diagnosis says so instead of answering `none`."""
    keep = []
    for t in trips:
        s, mi = _driving(t)
        if s < MIN_DRIVING_S / 4 or mi < MIN_DRIVING_MI / 4:
            notes.append(f"{t.name}: only {s:.0f} s and {mi:.2f} mi of driving: left out")
        else:
            keep.append(t)
    tot_s = sum(_driving(t)[0] for t in keep)
    tot_mi = sum(_driving(t)[1] for t in keep)
    if tot_s < MIN_DRIVING_S or tot_mi < MIN_DRIVING_MI:
        all_s = sum(_driving(t)[0] for t in trips)
        all_mi = sum(_driving(t)[1] for t in trips)
        raise GapError(f"the data cannot decide: {all_s:.0f} s and {all_mi:.2f} mi of driving in "
                       f"{len(trips)} trip(s); a diagnosis needs at least {MIN_DRIVING_S:.0f} s and {MIN_DRIVING_MI} mi "
                       f"(above {MOVING_M_S * M_S_TO_KPH:.1f} km/h)")
    return keep


# -- the speed signal's own lag --------------------------------------------------------------------

LAG_MAX_S = 1.0  # the longest lag of the logged road speed behind the motion that is looked for (s)


def _speed_lag(trip: Trip, veh: Vehicle) -> float:
    """How far the logged road speed lags the bus's motion (s, ≥ 0): the shift of the baseline
    simulation (driven by that speed) that best matches the logged torques, power and speeds. A
    speed computed from filtered wheel pulses, or sent after the ECU's own averaging, lags; no
    effect of the library moves a residual in time, so this is the sensor's, not the bus's. The
    motor/vehicle speed ratio is left out (it is the speed signal itself)."""
    sim = sim_channels(trip, veh, ())
    dt = float(np.median(trip.dt))
    w = _weights([trip], [_obs_index(trip)[1]])
    w[:, ALL_CHANNELS.index("motor_speed_ratio")] = 0.0
    best, best_J = 0, np.inf
    for n in range(int(round(LAG_MAX_S / dt)) + 1):
        sh = {c: (np.concatenate([a[n:], np.repeat(a[-1:], n)]) if isinstance(a, np.ndarray) and a.size == trip.n_steps else a)
              for c, a in sim.items()}
        R = residual_obs(trip, sh, np.nan)  # no tyre's offset read: the ratio channel weighs nothing here
        J = float((np.nan_to_num(R * w) ** 2).sum())
        if J < best_J * (1 - 1e-3):  # the shortest lag unless a longer one is clearly better
            best, best_J = n, J
    return best * dt


# -- the type's model form, fitted on the bus when no district tells it ----------------------------

FORM_PARAMS = ("converter_capacity", "motor_linear_loss", "battery_polarization", "battery_lag_excess")
"""The parameters of a bus type's model form that are no effect of one bus (``calibration_only``
in :data:`SPECS`): the drive converter's capacity, the inverter's loss linear in torque, the
share of the pack's resistance in its RC branch (fourteenth session of issue 22) and, on the bus
only (:data:`FORM_ON_BUS`) and unless the pack is aged (:func:`_aged_pack`), the branch's
resistance beyond the pack's level (sixteenth). A
district calibration fits them on its buses; without one, :func:`_fit_form` fits them on the bus
itself (docs/gap.md, method step 14)."""


FORM_HELD = ("battery_resistance",)
"""Library parameters held at the vehicle's value while :func:`_fit_form` fits the form beside the
others (the RC branch's share of the pack's resistance against that resistance's level)."""


FORM_ON_BUS = ("battery_lag_excess",)
"""Form parameters :func:`_fit_form` fits that a district's calibration does not (there the pack's
level is free, and with the RC branch's share it says all of the pack)."""


def _is_district(veh: Vehicle) -> bool:
    """A vehicle written by ``gap calibrate`` (its description says so)."""
    return veh.district_calibrated


AGED_PACK_FACTOR = 1.6
"""A pack whose resistance, fitted with its level free beside the form, is at least this many times
the vehicle's is an aged one (:func:`_aged_pack`): a pack's end of life is commonly set where its
resistance has grown by half to double; plant B's packs of another type than the preset's fit at
1.2-1.55 × (their difference a lag), aged ones at 1.64-2.2 ×."""


def _aged_pack(free: dict, veh: Vehicle) -> tuple:
    """Whether the pack of a joint fit with its level free (``free``: battery_resistance's factor and
    battery_polarization's ohms among it) is an aged one, and why: its whole resistance at least
    :data:`AGED_PACK_FACTOR` × the vehicle's, or its ohmic part alone (the factor less the branch's
    share of the vehicle's resistance) beyond the resistance's null band. A pack of
    another type than the preset's carries its difference in the branch (plant B's: 1.2-1.55 × in
    all, an ohmic part of 0.71-0.91); an aged one in both parts or in the ohmic one (the model
    plant's 1.68 × pack without a branch: 1.42 × all ohmic; the first plant's 1.94 ×: 1.81 ×, ohmic
    1.06; sixteenth session of issue 22)."""
    sp = SPECS["battery_resistance"]
    lvl = float(free["battery_resistance"])
    r = float(veh.battery.resistance_ohm)
    ohmic = lvl - (float(free.get("battery_polarization", 0.0)) / r if r > 0 else 0.0)
    blo, bhi = sp.null_band(veh)
    if lvl >= AGED_PACK_FACTOR:
        return True, f"the pack's resistance fitted beside the form is {lvl:.2f} × the vehicle's, an aged pack's (≥ {AGED_PACK_FACTOR:g} ×)"
    if ohmic > bhi:
        return True, f"the pack's ohmic resistance fitted beside the form is {ohmic:.2f} × the vehicle's, beyond its null band ({blo:g}-{bhi:g})"
    return False, ""


def _fit_form(trips, veh: Vehicle, workers: int, notes: list) -> tuple:
    """The type's model form (:data:`FORM_PARAMS`) on the bus's own trips: ``gap calibrate``'s
    joint fit of one bus (the form *and* the library's parameters, over their whole ranges), of
    which only the form is kept; the vehicle with it, and {name: {param, value, unit, preset}}
    (None when a trip cannot be simulated: the vehicle stays). The library's parameters are fitted
    beside it so that the form does not take what is theirs: fitted alone, the converter's capacity
    took a 2.5 t payload on two low-speed trips whole (capacity 0.69, the payload then fitted at
    −200 kg), since where the engine drives through the converter both set the motor's torque.
    The effects are then mapped, fitted and scored as always, against that vehicle."""
    from .calibrate import PARAMS, CalibrationError, calibrated_vehicle, fit_joint

    try:
        # the pack's resistance stays the vehicle's while its split is fitted: the branch can then
        # only move a part of that resistance into the lag, never add to it, so it cannot take an
        # aged pack (the library's battery_resistance). Fitted beside the resistance's factor, the
        # split is the pack's own (R₁ / (f·R)) but, kept without f, it leaves a pack of another
        # level than the preset's worse off: plant B's packs are 1.2-1.3 × the preset's and took
        # battery_resistance as a second effect and on clean buses (fourteenth session)
        #
        # the branch's excess over that resistance (battery_lag_excess) is the type's only where the
        # pack is not aged: fitted on the same simulations with the level free, an aged pack (its
        # whole or its ohmic part, _aged_pack) keeps the excess at 0 (with the level held, an aged pack's
        # ohmic sag went to the excess: the model plant's 1.68 × pack without a branch was taken at
        # the excess's bound and its pair lost, fifteenth session)
        free, held, plain = fit_joint(trips, veh, PARAMS + FORM_ON_BUS, workers, align=False,
                                      holds=[(), FORM_HELD, FORM_HELD + FORM_ON_BUS])
        aged, why = _aged_pack(free, veh)
        vals = {n: (plain if aged else held)[n] for n in FORM_PARAMS}
        if aged and held["battery_lag_excess"] > 0:
            notes.append(f"{why}: its lag beyond the resistance is not read as the type's form (battery_lag_excess held at 0)")
    except CalibrationError as e:
        notes.append(f"the type's model form is not fitted ({e}): the vehicle's own is used")
        return veh, None
    out = {n: {"param": SPECS[n].param, "value": float(v), "unit": SPECS[n].unit, "preset": float(SPECS[n].null(veh))}
           for n, v in vals.items()}
    notes.append("no district calibration: the type's model form is fitted on this bus's trips first ("
                 + ", ".join(f"{n} {v:.2f} {SPECS[n].unit} (the vehicle's {float(SPECS[n].null(veh)):.2f})" for n, v in vals.items())
                 + "); `gap calibrate` on the bus type's fleet fits it, and more, on the clean majority")
    v2 = calibrated_vehicle(veh, vals, name=veh.name)
    import dataclasses

    return dataclasses.replace(v2, description=veh.description), out


# -- the bus's own calibration: nuisance parameters within their null bands ----------------------

NUISANCE_ROUNDS = 3


def _nuisance_names():
    return [n for n, sp in SPECS.items() if sp.param is not None and sp.band is not None]


def _nuisance_fit(maps, R0, d, veh) -> dict:
    """Every effect with a null band fitted *within* its band on all trips at once (superposition of
    the single-effect response maps, coordinate descent): how far the bus's own unit variation, and
    the model-form error that looks like it, can take the model. It decides `none` against
    `unexplained` when no effect is accepted; it never makes or unmakes an effect. (As the baseline
    effects are scored against, it was tried and measured: all bands at their edges together absorb
    a real pair — the seed's case on UDDS-HDV + New York bus went from a 19.4 % gap to 3.9 % and was
    answered `none`.)"""
    names = [n for n in _nuisance_names() if n in maps]
    val = {n: float(SPECS[n].null(veh)) for n in names}
    delta = {n: np.zeros_like(R0) for n in names}
    allb = np.ones(d.block_trip.size, bool)
    for _ in range(NUISANCE_ROUNDS):
        for n in names:
            m, sp = maps[n], SPECS[n]
            blo, bhi = sp.null_band(veh)
            grid = m.fine[(m.fine >= max(blo, sp.lo)) & (m.fine <= min(bhi, sp.hi))]
            grid = np.unique(np.concatenate([grid, [min(max(val[n], sp.lo), sp.hi)]]))
            rest = R0 + sum(delta[k] for k in names if k != n)
            J = [float(_J_blocks(rest + (m.at(q) - R0), d)[allb].sum()) for q in grid]
            q = float(grid[int(np.argmin(J))])
            val[n], delta[n] = q, m.at(q) - R0
    return {n: v for n, v in val.items() if abs(v - float(SPECS[n].null(veh))) > 1e-12}


def diagnose(trips, vehicle=None, effects="all", holdout="auto", metric="battery_energy", dbc_paths=None,
             workers: int | None = None, seed: int = 0, pairs: bool = True, progress=None, calibrate: bool = True, align: bool = True,
             floor="auto", correction="auto", form="auto") -> GapResult:
    """Diagnose the gap between the model and the logged trips of one bus.

    ``trips``: capture paths or :class:`Trip` objects; ``effects``: "all" or names; ``holdout``:
    "auto" (= "blocks": four contiguous time folds of every trip), "leave-one-out" or a list of
    trip files to hold out; ``metric``: the headline
    quantity (battery_energy, motor_energy); ``workers``: simulation processes (default: cores);
    ``align``: move each trip's logged speed earlier by the lag it shows against the baseline
    simulation (:func:`_speed_lag`); ``floor``: the type's objective floor (:mod:`tcdiag.gap.floor`):
    an answer must then explain half of the held-out objective *above* it, and the shrink above it
    is reported beside the plain one. "auto": the floor of the calibration a ``vehicle.toml`` path
    was written with (``tcdiag gap calibrate``), none for a preset; None: none. ``correction``: the
    type's model correction (:mod:`tcdiag.gap.correction`), subtracted from every simulation's
    residuals; "auto" and None as for ``floor``. ``form``: the type's model-form parameters
    (:data:`FORM_PARAMS`, effects of no bus) fitted on the bus's own trips before any effect is
    mapped, when no district calibration tells them (:func:`_fit_form`); "auto": unless a floor or a
    correction is in use or the vehicle is a district calibration; True: always; None: never.
    """
    if isinstance(floor, str) and floor == "auto":
        from .calibrate import read_floor

        floor = read_floor(vehicle) if isinstance(vehicle, (str, os.PathLike)) else None
    if isinstance(correction, str) and correction == "auto":
        from .calibrate import read_correction

        correction = read_correction(vehicle) if isinstance(vehicle, (str, os.PathLike)) else None
    veh = vehicle if isinstance(vehicle, Vehicle) else load_vehicle(vehicle)
    if metric not in METRICS:
        raise GapError(f"{option('metric')} {metric!r}: choose from {', '.join(METRICS)}")
    notes = []
    loaded, failed = [], []
    _refuse_duplicates(trips)
    for tp in trips:
        if isinstance(tp, Trip):
            loaded.append(tp)
            continue
        loaded.append(load_trip(tp, dbc_paths, vehicle=veh))  # TripError names the missing signal
    if not loaded:
        raise GapError("no trips given")
    loaded = _enough_driving(loaded, notes)
    _check_one_bus(loaded)
    if align:
        loaded = [advance_speed(t, _speed_lag(t, veh)) for t in loaded]
    if len(loaded) == 1:
        notes.append("one trip only: parameters are fitted and scored on contiguous time folds of it (no trip held out)")
    cands = _candidates(effects)
    for name in list(cands):
        why = _unsupported(name, loaded, veh)
        if why:
            cands.remove(name)
            notes.append(why)
    if not cands:
        raise GapError("no candidate effect can act on these trips: " + "; ".join(notes[-3:]))
    workers = workers if workers is not None else min(2, os.cpu_count() or 1)
    if isinstance(form, str) and form == "auto":
        form = floor is None and not correction and not _is_district(veh)
    # the bands' help in the ranking (step 15) stands in for the type's calibration: a district's
    # vehicle carries the type's offsets already, and there the help only adds free parameters
    helped = RANK_HELPED and floor is None and not correction and not _is_district(veh)
    form_fit = None
    if form:
        veh, form_fit = _fit_form(loaded, veh, workers, notes)
    rng = np.random.default_rng(seed)
    _CTX.clear()  # nothing of an earlier call (its trips' corrections) stays
    _CTX.update(trips=loaded, vehicle=veh, formulation="physical")
    if correction:
        from .correction import deltas

        _CTX["delta"] = deltas(loaded, veh, correction)
        notes.append(f"the type's model correction (its district calibration, {correction.get('buses', '?')} buses) "
                     "is subtracted from every simulation's residuals")
    mapped = list(cands) + ([n for n in _nuisance_names() if n not in cands and not _unsupported(n, loaded, veh)]
                            if calibrate else [])

    # baseline and the response maps: all simulations at once
    tasks = [(i, ()) for i in range(len(loaded))]
    for name in mapped:
        spec = SPECS[name]
        for v in (spec.grid if spec.param else (None,)):
            tasks += [(i, ((name, v),)) for i in range(len(loaded))]
    res = _run_tasks(tasks, workers)
    if progress:
        progress(f"{len(tasks)} simulations")
    bad_trips = sorted({ti for ti, _, out, err in res if out is None})
    for ti in bad_trips:
        err = next(e for t, _, o, e in res if t == ti and o is None)
        failed.append({"trip": loaded[ti].name, "error": err})
        notes.append(f"{loaded[ti].name} could not be simulated and is left out: {err}")
    keep = [i for i in range(len(loaded)) if i not in bad_trips]
    if not keep:
        raise GapError("no trip could be simulated: " + "; ".join(f["error"] for f in failed))
    remap = {old: new for new, old in enumerate(keep)}
    trips_k = [loaded[i] for i in keep]
    _CTX["trips"] = trips_k
    out = {(remap[ti], items): o for ti, items, o, _ in res if ti in remap}
    d = _make_data(out, trips_k)
    n_obs = d.n_obs

    def stack(items):
        return np.concatenate([out[(i, items)][0] for i in range(len(trips_k))])

    R0 = stack(())
    d.base = R0
    J0b = _J_blocks(R0, d)
    folds, fold_kind = _folds(d, holdout, trips_k)
    Fb = None
    if floor is not None:
        from .floor import floor_obs

        Fb = np.bincount(d.block_of, weights=floor_obs(trips_k, n_obs, floor), minlength=J0b.size)
        d.floor_b = Fb
        notes.append(f"the type's objective floor (its district calibration, {floor.get('buses', '?')} buses): "
                     f"{Fb.sum():.4g} of the baseline's {J0b.sum():.4g}")

    maps = {}
    for name in mapped:
        spec = SPECS[name]
        vals = list(spec.grid) if spec.param else [np.nan]
        Rs = np.stack([stack(((name, None if spec.param is None else v),)) for v in (spec.grid if spec.param else (None,))])
        maps[name] = _build_map(name, vals, Rs, d)
    calib = None
    if calibrate:
        # what the bus's own unit variation reaches: every null-band parameter within its band at
        # once; decides `none` against `unexplained` when no effect is accepted (never an effect)
        nuis = _nuisance_fit(maps, R0, d, veh)
        R_cal = R0 + sum((maps[n].at(v) - R0 for n, v in nuis.items()), np.zeros_like(R0))
        calib = {"nuisance": nuis, "R": R_cal}
    allmaps = dict(maps)
    maps = {n: m for n, m in maps.items() if n in cands}
    # refine each parameterized map with one simulation at its fitted optimum
    refine = _refine_tasks(maps, J0b.size, len(trips_k))
    if refine:
        for ti, items, o, err in _run_tasks(refine, workers):
            if o is not None:
                out[(ti, items)] = o
    for name, m in list(maps.items()):
        extra = sorted({items[0][1] for (ti, items) in out if items and items[0][0] == name and len(items) == 1
                        and not np.isnan(items[0][1] if items[0][1] is not None else np.nan)} - set(m.values.tolist()))
        if extra and all((i, ((name, extra[0]),)) in out for i in range(len(trips_k))):
            vals = np.concatenate([m.values, extra[:1]])
            Rs = np.concatenate([m.R, stack(((name, extra[0]),))[None]])
            maps[name] = _build_map(name, vals, Rs, d)

    ranking, dbs = [], {}
    gap_ch = METRICS[metric] if METRICS[metric] in ALL_CHANNELS else None
    for name, m in maps.items():
        row, d_b, after_b, fidx = _score_single(m, d, J0b, folds, rng, veh)
        if gap_ch is not None:
            row.update(_heldout_gap(m, fidx, folds, d, R0, gap_ch))
        if helped:
            row["heldout_shrink_helped"], _, _ = _helped_heldout(name, {**allmaps, **maps}, R0, d, J0b, folds, veh)
        ranking.append(row)
        dbs[name] = (d_b, after_b, fidx)
    ranking = _rank(ranking)
    ranking = _accessory_check(ranking, maps, R0, d, trips_k, veh, notes)
    notes += _type_band_notes(ranking, veh)

    pair_rows = []
    test_all = np.zeros(J0b.size, bool)
    for _, te in folds:
        test_all |= te
    if pairs and len(maps) > 1:
        all_blocks = np.ones(J0b.size, bool)
        names = list(maps)
        for a in range(len(names)):
            for b in range(a + 1, len(names)):
                m1, m2 = maps[names[a]], maps[names[b]]
                k1, k2, Jp = _fit_pair(m1, m2, d, R0, all_blocks, rounds=1)
                row = {"effect": f"{names[a]}+{names[b]}", "effects": [names[a], names[b]],
                       "params": {**({SPECS[names[a]].param: float(m1.fine[k1])} if SPECS[names[a]].param else {}),
                                  **({SPECS[names[b]].param: float(m2.fine[k2])} if SPECS[names[b]].param else {})},
                       "train_shrink": float(1 - Jp.sum() / J0b.sum()) if J0b.sum() > 0 else 0.0}
                pair_rows.append(row)
        pair_rows.sort(key=lambda r: -r["train_shrink"])
    chosen, second, refined, dominant = _select(maps, dbs, ranking, d, J0b, folds, test_all, trips_k, workers, rng, veh,
                                                notes, pair_rows if pairs else None)
    chosen, second, refined = _road_load_check(chosen, second, maps, refined, d, J0b, R0, trips_k, veh, notes, ranking)

    # the final model: accepted effects at their fitted values (all trips), simulated for real
    final_items = _chosen_items(chosen, maps, refined, J0b)
    if final_items:
        for ti, items, o, err in _run_tasks([(i, final_items) for i in range(len(trips_k))], workers):
            if o is not None:
                out[(ti, items)] = o
        R1 = stack(final_items) if all((i, final_items) in out for i in range(len(trips_k))) else R0
    else:
        R1 = R0
    J1b = _J_blocks(R1, d)
    # held-out "after": the single's fold fits, or the pair's
    if second is not None:
        after_b = second["after_b"]
    elif chosen:
        after_b = dbs[chosen[0]][1]
    else:
        after_b = J0b.copy()
    heldout_shrink_total = float(1 - after_b[test_all].sum() / J0b[test_all].sum()) if J0b[test_all].sum() > 0 else 0.0
    if second is not None:  # a pair's real simulation, scored on all trips, is the check of superposition
        real_shrink = float(1 - J1b.sum() / J0b.sum()) if J0b.sum() > 0 else 0.0
        notes.append(f"pair {chosen[0]}+{chosen[1]}: held-out J shrink {1 - second['after_b'][test_all].sum() / J0b[test_all].sum():.2f}, "
                     f"the final simulation of the pair {real_shrink:.2f} (all trips)")

    summary = _summary(trips_k, d, R0, R1, J0b, J1b, after_b, test_all, ranking, pair_rows, chosen, final_items, metric,
                       heldout_shrink_total, fold_kind, notes, failed, veh, cands, second, calib, Fb, dominant)
    summary["model_form"] = form_fit
    resid = _residual_table(trips_k, d, R0, R1)
    traces = {}
    for i, tr in enumerate(trips_k):
        traces[tr.name] = {"t": tr.t, "logged": tr.logged, "before": out[(i, ())][1],
                           "after": out[(i, final_items)][1] if final_items and (i, final_items) in out else None}
    _CTX.clear()
    return GapResult(summary, resid, traces)


def _type_band_notes(ranking, veh: Vehicle) -> list:
    """A note for each candidate fitted beyond its band between the units of a type but within what
    a type may differ from the preset (:attr:`EffectSpec.type_band`): against a preset the two cannot
    be told apart, against a district's calibration they can."""
    out = []
    for r in ranking:
        sp = SPECS[r["effect"]]
        if sp.type_band is None or veh.district_calibrated or not r.get("params"):
            continue
        p = float(r["params"][sp.param])
        ulo, uhi = sp.band(veh)
        tlo, thi = sp.type_band(veh)
        if (uhi < p <= thi) or (tlo <= p < ulo):
            out.append(f"{r['effect']} fitted at {p:.3g} {sp.unit}: beyond what the units of one type differ by "
                       f"({ulo:.3g}-{uhi:.3g}) but within what a bus type may differ from the preset ({tlo:.3g}-{thi:.3g}), "
                       "so against a preset it is not named; `gap calibrate` on the type's clean buses tells the two apart")
    return out


SPLIT_KPH = 40.0  # the speed that parts the slow from the fast observations (_speed_split)
SPLIT_MIN_OBS = 120  # observations each side needs for the split to say anything


def _obs_speed(trips, d: _Data) -> np.ndarray:
    """Each observation's mean road speed (km/h), in the order of the data's observations."""
    out = []
    for i, tr in enumerate(trips):
        ob, n = _obs_index(tr)
        v = _obs_mean(0.5 * (tr.v[1:] + tr.v[:-1]) * M_S_TO_KPH, ob, n)
        out.append(v[: d.n_obs[i]])
    return np.concatenate(out)


def _split_fit(name, maps, R0, d: _Data, sides, items=(), min_obs=SPLIT_MIN_OBS) -> dict | None:
    """``name``'s parameter fitted on each of ``sides`` ({side: observation mask}) apart, the other
    effects of ``items`` held at their values: {side: value, side_obs: count}; None when a side has
    fewer than ``min_obs`` observations or the effect has no parameter."""
    m = maps[name]
    if SPECS[name].param is None:
        return None
    other = np.zeros_like(R0)  # the other named effects' change of the residuals (superposed)
    for n2, val in items:
        if n2 != name and n2 in maps:
            other = other + ((maps[n2].R[0] if SPECS[n2].param is None else maps[n2].at(val)) - R0)
    out = {}
    for side, sel in sides.items():
        if sel.sum() < min_obs:
            return None
        ms, sub, other_s = _Map(m.name, m.values, m.R[:, sel], m.fine, None), _sub(d, sel), other[sel]
        J = np.array([float(_per_obs_J(other_s + ms.at(q), sub).sum()) for q in m.fine])
        out[side] = float(m.fine[int(np.argmin(J))])
        out[side + "_obs"] = int(sel.sum())
    return out


def _speed_split(name, maps, R0, d: _Data, trips, items) -> dict | None:
    """``name``'s parameter fitted on the slow and on the fast observations apart (below and above
    :data:`SPLIT_KPH`, moving), the other effects of ``items`` held at their values: a rolling
    resistance reads the same at every speed, a drag area's excess force grows with its square."""
    v = _obs_speed(trips, d)
    moving = v > MOVING_M_S * M_S_TO_KPH
    return _split_fit(name, maps, R0, d, {"slow": moving & (v < SPLIT_KPH), "fast": moving & (v >= SPLIT_KPH)}, items)


STOP_KPH = 0.5  # an observation at a stop: its mean road speed under this (km/h)
STOP_MIN_OBS = 60  # stopped (and moving) observations the accessory check needs (_accessory_check)
STOP_SHARE_MIN = 0.5  # an accessory load's excess read at stops at least this share of the one read moving


ENGINE_DRAG = ("engine_braking", "converter_overrun")  # the firsts beside which step 20 reads a second again


def _accessory_reading(maps, R0, d: _Data, trips, veh, items=()) -> tuple:
    """The accessory load's kW fitted at stops and moving apart (``items`` held at their values):
    (reading {stop, move, stop_obs, move_obs} or None when either side has under
    :data:`STOP_MIN_OBS` observations, whether it draws while moving only: step 20's rule)."""
    name = "accessory_load"
    v = _obs_speed(trips, d)
    sp = _split_fit(name, maps, R0, d, {"stop": v < STOP_KPH, "move": v > MOVING_M_S * M_S_TO_KPH}, items, STOP_MIN_OBS)
    if sp is None:
        return None, False
    null = float(SPECS[name].null(veh))
    lo, hi = SPECS[name].band(veh)
    e_s, e_m = sp["stop"] - null, sp["move"] - null
    return sp, bool(e_m > 0 and e_s < STOP_SHARE_MIN * e_m and e_m - e_s > hi - lo)


def _accessory_check(ranking, maps, R0, d: _Data, trips, veh, notes) -> list:
    """Step 20: a named accessory load must draw at a stop what it draws moving. Its parameter is
    fitted on the stopped and on the moving observations apart (:func:`_accessory_reading`, alone
    against the baseline). A load on the pack (a DC/DC's low-voltage loads, pumps, a blower, an
    electric compressor) draws whether the wheels turn or not; a loss seen only while moving (the
    motor's or the inverter's, the converter's, the engine's drag) fitted as one reads as a load
    where the bus moves and as none at its stops. When the excess over the vehicle's draw read at
    stops is less than :data:`STOP_SHARE_MIN` of the one read moving (and the difference is beyond
    the units' band), the accessory load is not accepted and is ranked after every other candidate:
    it is no first effect of a pair, and a second only beside the engine's drag (:data:`ENGINE_DRAG`)
    where, with that on, it passes the rule (:func:`_select`). Rows get ``stop_reading`` {stop, move,
    stop_obs, move_obs} (kW)."""
    name = "accessory_load"
    row = next((r for r in ranking if r["effect"] == name), None)
    if row is None or name not in maps:
        return ranking
    sp, fails = _accessory_reading(maps, R0, d, trips, veh)
    if sp is None:
        notes.append(f"{name}: fewer than {STOP_MIN_OBS} s at stops (or moving), its draw at a stop is not read against "
                     "the one moving (step 20 not applied)")
        return ranking
    row["stop_reading"] = sp
    if fails:
        row["accepted"] = False
        row["signature_failed"] = "draws while moving only"
        notes.append(f"{name} not accepted: fitted at {sp['move']:.2f} kW on the moving observations and {sp['stop']:.2f} kW "
                     f"at stops (the vehicle's {float(SPECS[name].null(veh)):.2f}): a load on the pack draws at a stop too; "
                     "what is seen only while moving is a loss of the drive (step 20)")
        ranking = [r for r in ranking if r is not row] + [row]
    return ranking


def _chosen_items(chosen, maps, refined, J0b) -> tuple:
    """(name, value) of each chosen effect: its refined optimum, else its map's fit on all blocks."""
    return tuple((n, None if SPECS[n].param is None
                  else refined.get(n, float(maps[n].fine[_fit_idx(maps[n].Jb, np.ones(J0b.size, bool))]))) for n in chosen)


ROLLING_GROWTH_MAX = 3.0  # a rolling resistance's excess read above SPLIT_KPH at most this times the one below it


def _road_load_check(chosen, second, maps, refined, d: _Data, J0b, R0, trips, veh, notes, ranking=()):
    """Step 18: a named rolling resistance must read as one at every speed. Its parameter is fitted
    on the slow and on the fast observations apart (:func:`_speed_split`); a tyre's extra rolling
    resistance is a force nearly constant in speed (SAE J2452: its coefficient grows a few tens of
    per cent from town to highway speeds), while a force that grows as drag does is nine times
    larger at 60 km/h than at 20. When the excess over the vehicle's crr read on the fast
    observations is more than :data:`ROLLING_GROWTH_MAX` times the one read on the slow, the extra
    road load is not the tyres': rolling resistance is not named. A pair's other effect then stands
    as the single it is: at its own fit (not the value the pair's refit gave it beside rolling
    resistance), and only if the single was accepted. Returns (chosen, second, refined)."""
    name = "rolling_resistance"
    if name not in chosen or name not in maps:
        return chosen, second, refined
    sp = _speed_split(name, maps, R0, d, trips, _chosen_items(chosen, maps, refined, J0b))
    if sp is None:
        return chosen, second, refined
    null = float(SPECS[name].null(veh))
    slow, fast = sp["slow"] - null, sp["fast"] - null
    if fast > 0 and fast > ROLLING_GROWTH_MAX * max(slow, 0.0):
        notes.append(f"{name} not named: its crr read {sp['fast']:.4f} above {SPLIT_KPH:g} km/h and {sp['slow']:.4f} below "
                     f"(the vehicle's {null:.4f}): an extra road load {fast / max(slow, 1e-6):.1f} times larger at speed "
                     f"grows as drag does, not as a tyre's (step 18)" if slow > 0 else
                     f"{name} not named: its crr read {sp['fast']:.4f} above {SPLIT_KPH:g} km/h and {sp['slow']:.4f} below "
                     f"(the vehicle's {null:.4f}): the extra road load is there at speed only, as drag's is, not a tyre's (step 18)")
        # the other of a pair as its single: kept the pair's refit, the final simulation reported a
        # value the held-out shrink was not scored at (plant B seed 3 case 21: a degraded motor at
        # 2.16 beside rolling resistance, 3.52 alone; reported 0.42 held out, re-simulated 0.31)
        accepted = {r["effect"] for r in ranking if r.get("accepted")}
        rest = [n for n in chosen if n != name and n in accepted]
        dropped = [n for n in chosen if n != name and n not in accepted]
        if dropped:
            notes.append(f"{', '.join(dropped)} not named without {name}: not accepted as a single")
        return rest, None, {}
    return chosen, second, refined


def _sub(d: _Data, sel):
    """The data's weights restricted to the observations ``sel`` (for :func:`_per_obs_J`)."""
    import dataclasses

    return dataclasses.replace(d, weights=d.weights[sel])


BEAM = 3  # first effects tried by forward selection: the best three singles by held-out shrink
SECOND_IN_BAND_MAX = 0.1  # a second effect's block-bootstrap refits within its null band: at most this share (as a single's)
SECONDS = 4  # second effects simulated with each first: its best partners by superposition


def _fold_fit_first(m1: _Map, v1, folds):
    """Per fold, the first effect's parameter fitted on the training blocks only, and the shift of
    the residual from its all-trips value (superposition): the held-out score of a second effect
    never sees a parameter fitted on its own test blocks."""
    out = []
    for train, test in folds:
        if SPECS[m1.name].param is None:
            out.append(None)
            continue
        k = _fit_idx(m1.Jb, train)
        out.append(m1.at(m1.fine[k]) - m1.at(v1))
    return out


def _with_first(m1, v1, first_name, name, d, J0b, folds, test_all, trips_k, workers, rng, veh, after1_b):
    """The second effect ``name`` mapped on real simulations with the first on at ``v1``; its gain on
    the first's held-out remainder (fold fits on training blocks only, the first refitted per fold)."""
    spec2 = SPECS[name]
    vals = list(spec2.grid) if spec2.param else [None]
    tasks = [(i, ((first_name, v1), (name, v))) for v in vals for i in range(len(trips_k))]
    got = {(ti, items): o for ti, items, o, err in _run_tasks(tasks, workers) if o is not None}
    if len(got) < len(tasks):
        return None
    Rs = np.stack([np.concatenate([got[(i, ((first_name, v1), (name, v)))][0] for i in range(len(trips_k))]) for v in vals])
    cm = _build_map(name, [np.nan if v is None else v for v in vals], Rs, d)
    shifts = _fold_fit_first(m1, v1, folds)
    after_b = np.zeros(J0b.size)
    fold_p2 = []
    for (train, test), sh in zip(folds, shifts):
        Jb = cm.Jb if sh is None else np.stack([_J_blocks(cm.at(p) + sh, d) for p in cm.fine])
        k = _fit_idx(Jb, train)
        fold_p2.append(float(cm.fine[k]) if spec2.param else None)
        after_b[test] = Jb[k, test]
    gain_b = after1_b - after_b
    rem = after1_b[test_all].sum()
    gshr = float(gain_b[test_all].sum() / rem) if rem > 0 else 0.0
    # with the type's floor, the share of the first's remainder *above* it (what an effect can reach)
    g_rule, g_above = _explained(rem, rem - gain_b[test_all].sum(), None if d.floor_b is None else d.floor_b[test_all].sum())
    # Without the type's floor the remainder still holds the model-form error the floor would take
    # out, most of it once the first effect is fitted: the share is scaled as the answer's rule is
    # (EXPLAINS_MOST_NO_FLOOR / EXPLAINS_MOST); docs/gap.md step 6
    need = MIN_SHRINK if d.floor_b is not None else MIN_SHRINK_SECOND_NO_FLOOR
    C = _boot_counts(J0b.size, rng, blocks=test_all)
    p05 = float(np.percentile(C @ gain_b, 5))
    ka = _fit_idx(cm.Jb, np.ones(J0b.size, bool))
    p2 = float(cm.fine[ka]) if spec2.param else None
    ok_band = True
    in_band = 0.0
    if spec2.param and spec2.band is not None:
        # beyond the band on the cause's side, and as a single's must be (_score_single): at most a
        # tenth of the block bootstrap's refits within it
        ok_band = spec2.beyond_band(veh, p2)
        if ok_band:
            Cb = _boot_counts(J0b.size, rng, B=200)
            pb = cm.fine[np.argmin(Cb @ cm.Jb.T, axis=1)]
            in_band = float((~spec2.beyond_band(veh, pb)).mean())
            ok_band = in_band <= SECOND_IN_BAND_MAX
    return {"effect": name, "with": first_name, "remainder_shrink": gshr, "remainder_shrink_above_floor": g_above, "p05": p05,
            "null_band_boot_share": in_band,
            "accepted": bool(p05 > 0 and g_rule >= need and ok_band), "v1": v1, "v2": p2, "after_b": after_b,
            "fold_params": fold_p2}


def _select(maps, dbs, ranking, d, J0b, folds, test_all, trips_k, workers, rng, veh, notes, pair_rows=None):
    """Forward selection from each of the :data:`BEAM` best singles, then backward: a pair is kept
    only when each of its effects earns its place given the other (held-out gain on the other's
    remainder, p05 > 0, at least MIN_SHRINK of it — MIN_SHRINK_SECOND_NO_FLOOR without the type's
    floor —, parameter outside the null band); among the models that pass (singles accepted on
    their own, pairs), the one with the largest held-out shrink of J.

    Why a beam and not the best single: when the cause is a pair whose effects interact (the overrun
    converter sets the impeller balance that engine braking acts through), neither effect alone
    explains much, and a single that absorbs a part of both (rolling resistance: a drag while moving)
    could rank first, and nothing would be added to it. Measured on two synthesized trips (UDDS-HDV +
    New York bus) of the seed's case: singles rolling resistance 0.67, engine braking 0.61, overrun
    0.25 held out; the old first-then-second answer was rolling resistance alone."""
    nb = J0b.size
    tot0 = J0b[test_all].sum()
    best = None  # (shrink, chosen, second, refined)
    by_name = {r["effect"]: r for r in ranking}
    # the single: the first accepted in the ranking's order (step 15: with the bands' help), scored
    # against the pairs by its own held-out shrink
    for r in ranking:
        if r["accepted"]:
            sh = 1 - dbs[r["effect"]][1][test_all].sum() / tot0 if tot0 > 0 else 0.0
            best = (sh, [r["effect"]], None, {})
            break
    failed = {r["effect"] for r in ranking if r.get("signature_failed")}  # step 20: no first, a second beside ENGINE_DRAG
    firsts = [r["effect"] for r in ranking if r["effect"] not in failed][:BEAM] if pair_rows is not None else []
    firsts = [f for f in firsts if by_name[f]["heldout_shrink"] > 0]
    tried, seen = [], set()
    dominant = {}  # first -> the second that makes it redundant (stepwise selection's backward step)
    for first in firsts:
        m1 = maps[first]
        v1 = float(m1.fine[_fit_idx(m1.Jb, np.ones(nb, bool))]) if SPECS[first].param else None
        after1_b = dbs[first][1]
        cand = None
        # the seconds worth real simulations: the best by superposition with this first (the
        # superposed pairs cost no simulation; an interaction they miss still ranks its partner high)
        # a second refused by step 20 is read again only beside the engine's drag (ENGINE_DRAG: an
        # accessory load beside engine braking reads the engine's drag moving until that is fitted);
        # read again beside a payload or a drag area, which take a part of a degraded motor's loss,
        # the rest read as a load evenly enough (plant B: outside 12 -> 10 of 16)
        ok2 = {e: e not in failed or (first in ENGINE_DRAG and not _accessory_reading(maps, d.base, d, trips_k, veh,
                                                                                        ((first, v1),))[1])
               for e in maps}
        seconds = [e for r in pair_rows if first in r["effects"] for e in r["effects"] if e != first and ok2[e]][:SECONDS]
        # and every switch (one simulation per trip) and the overrun converter (REAL_SECONDS, its
        # scale's grid: four per trip): they change the regimes the first acts in
        # (the overrun converter sets the impeller balance engine braking drags through), which is
        # what superposition cannot see. Measured on the independent plant's seed pair (overrun +
        # engine braking 28.6 N·m, New York bus + an urban route): the superposed ranking put the
        # converter 12th of engine braking's partners, and engine braking alone was fitted at 40 N·m
        seconds += [e for e in maps if (SPECS[e].param is None or e in REAL_SECONDS) and e != first and e not in seconds]
        for name in seconds:
            c = _with_first(m1, v1, first, name, d, J0b, folds, test_all, trips_k, workers, rng, veh, after1_b)
            if c is not None and c["accepted"] and (cand is None or c["remainder_shrink"] > cand["remainder_shrink"]):
                cand = c
        if cand is None or frozenset((first, cand["effect"])) in seen:
            continue
        seen.add(frozenset((first, cand["effect"])))
        # backward: the first must earn its place given the second (its gain on the second's own
        # held-out remainder, the first refitted with the second on)
        sec = cand["effect"]
        m2 = maps[sec]
        back = _with_first(m2, float(m2.fine[_fit_idx(m2.Jb, np.ones(nb, bool))]) if SPECS[sec].param else None,
                           sec, first, d, J0b, folds, test_all, trips_k, workers, rng, veh, dbs[sec][1])
        keep_first = back is not None and back["accepted"]
        def gain(c):
            if c is None:
                return "nan"
            a = c.get("remainder_shrink_above_floor")
            return f"{c['remainder_shrink']:.2f}" + (f" ({a:.2f} above the floor)" if a is not None else "")

        tried.append(f"{first}+{sec}: second's gain {gain(cand)}, first's gain given the second {gain(back)}"
                     + ("" if keep_first else " (first not needed)"))
        if not keep_first:
            if back is not None:
                dominant[first] = sec
            continue
        sh = 1 - cand["after_b"][test_all].sum() / tot0 if tot0 > 0 else 0.0
        # a pair is a model like a single: it must remove MIN_SHRINK of the held-out objective.
        # Its effects each earning their place on the other's remainder is not enough where that
        # remainder is close to the type's floor (on the independent plant an ambient-following HVAC
        # load, a cause outside the library, came out as accessory load + rolling resistance, 0.18
        # of the held-out objective, 0.57 of the part above the floor; every real pair there: 0.70-0.91)
        if sh < MIN_SHRINK:
            tried[-1] += f" (the pair removes {sh:.2f} of the held-out objective: under {MIN_SHRINK:.2f})"
            continue
        if best is None or sh > best[0]:
            refined = {sec: cand["v2"], first: back["v2"] if SPECS[first].param else None}
            # the first's fits per fold beside the second (its backward check): with the second's
            # own, the spread of the pair's values that gap.json reports (_summary's fitted)
            best = (sh, [first, sec], {**cand, "first_fold_params": back["fold_params"]}, refined)
    if tried:
        notes.append("forward selection from the best singles, each pair checked backward: " + "; ".join(tried))
    if best is None:
        return [], None, {}, dominant
    _, chosen, second, refined = best
    # backward elimination, as stepwise selection does it: a single made redundant by another
    # accepted single (it adds nothing given the other, the other a cause's share given it) gives
    # way to it, unless the two are redundant both ways (then the ranking's order stands and the
    # tie rule decides)
    if second is None and len(chosen) == 1:
        b = dominant.get(chosen[0])
        if b is not None and by_name.get(b, {}).get("accepted") and dominant.get(b) != chosen[0]:
            notes.append(f"{chosen[0]} gives way to {b}: given {b} it adds nothing a cause needs, {b} given it does "
                         "(the backward check above)")
            chosen = [b]
    rank = {r["effect"]: i for i, r in enumerate(ranking)}
    chosen = sorted(chosen, key=lambda e: rank[e])  # the answer lists a pair's effects in their single ranking
    if second is not None:
        notes.append("pair fitted on real simulations of each effect with the other on: "
                     + ", ".join(f"{k} = {v:.4g}" for k, v in refined.items() if v is not None))
        for a, b in ((chosen[0], chosen[1]), (chosen[1], chosen[0])):
            if not by_name[a]["accepted"]:
                notes.append(f"{a} explains little alone; with {b} each earns its place (an interaction)")
    return chosen, second, refined, dominant


# -- where the gap lies ----------------------------------------------------------------------------

def _obs_bins(trip: Trip):
    ob, n = _obs_index(trip)
    mid_kph = 0.5 * (trip.v[1:] + trip.v[:-1]) * M_S_TO_KPH
    a = _obs_mean(trip.accel, ob, n)
    v = _obs_mean(mid_kph, ob, n)
    # the state, gear at each observation's first step
    first = np.searchsorted(ob, np.arange(n))
    st = trip.state[np.minimum(first, trip.state.size - 1)]
    phase = np.where(v < 0.2, "stopped", np.where(a > 0.1, "accelerating", np.where(a < -0.3, "braking",
                                                                                   np.where(a < -0.05, "coasting", "cruising"))))
    edges = np.array([0.2, 20.0, 40.0, 60.0])
    band = np.array(["stopped", "0-20 km/h", "20-40 km/h", "40-60 km/h", "60+ km/h"])[np.searchsorted(edges, v, side="right")]
    bins = {"vehicle_phase": phase, "converter_state": np.array(STATE_NAMES)[st], "speed_band": band}
    if trip.gear is not None:
        g = _obs_mean(trip.gear, ob, n)
        bins["gear"] = np.where(np.isfinite(g), np.char.add("gear ", np.round(np.nan_to_num(g)).astype(int).astype(str)), "unknown")
    mt = trip.logged.get("motor_torque_nm")
    if mt is not None:
        m = _obs_mean(mt, ob, n)
        bins["motor"] = np.where(m > 5, "driving", np.where(m < -5, "regenerating", "idle"))
    cur = trip.logged.get("battery_current_a")
    if cur is not None:
        c = _obs_mean(cur, ob, n)
        cb = np.array(["< -50 A", "-50-0 A", "0-50 A", "50-150 A", "> 150 A"])[np.searchsorted(np.array([-50.0, 0.0, 50.0, 150.0]), np.nan_to_num(c))]
        bins["battery_current"] = cb
    return bins


def _where(trips, d: _Data, R, Jb_obs):
    rows = []
    allbins = [_obs_bins(t) for t in trips]
    keys = sorted(set().union(*[b.keys() for b in allbins]))
    tot = Jb_obs.sum()
    j_bp = ALL_CHANNELS.index("battery_terminal_power_w")
    e_obs = np.nan_to_num(R[:, j_bp]) * OBS_S / J_PER_WH
    for k in keys:
        lab = np.concatenate([b.get(k, np.full(n, "unknown")) for b, n in zip(allbins, d.n_obs)])
        for v in np.unique(lab):
            m = lab == v
            rows.append({"by": k, "bin": str(v), "share_of_gap": float(Jb_obs[m].sum() / tot) if tot > 0 else 0.0,
                         "share_of_time": float(m.mean()), "residual_wh": float(e_obs[m].sum())})
    rows.sort(key=lambda r: -(r["share_of_gap"] - r["share_of_time"]))
    return rows, allbins


def _per_obs_J(R, d):
    return (np.nan_to_num(R * d.weights) ** 2).sum(axis=1)


def _segments(trips, d, R, top=5, win_s=30.0):
    j_bp = ALL_CHANNELS.index("battery_terminal_power_w")
    segs = []
    off = 0
    J = _per_obs_J(R, d)
    for i, (tr, n) in enumerate(zip(trips, d.n_obs)):
        e = np.nan_to_num(R[off:off + n, j_bp]) * OBS_S / J_PER_WH
        jj = J[off:off + n]
        off += n
        w = int(win_s / OBS_S)
        if n < w:
            continue
        cs = np.concatenate([[0.0], np.cumsum(jj)])
        roll = cs[w:] - cs[:-w]
        ce = np.concatenate([[0.0], np.cumsum(e)])
        taken = np.zeros(n, bool)
        for k in np.argsort(-roll)[: 50]:
            if taken[k:k + w].any():
                continue
            taken[k:k + w] = True
            segs.append({"trip": tr.name, "start_s": float(k * OBS_S), "end_s": float((k + w) * OBS_S),
                         "residual_wh": float(ce[k + w] - ce[k]), "share_of_gap": float(roll[k] / max(J.sum(), 1e-12))})
            if sum(1 for s in segs if s["trip"] == tr.name) >= top:
                break
    segs.sort(key=lambda s: -s["share_of_gap"])
    return segs[:top]


def _energy(R, d, ch, mask=None):
    j = ALL_CHANNELS.index(ch)
    e = np.nan_to_num(R[:, j]) * OBS_S / J_PER_WH
    return float(e.sum() if mask is None else e[mask].sum())


def _logged_energy(trips, ch):
    """Logged energy (Wh) of a channel over the trips; None when no trip logs it (never a 0 not measured)."""
    if not any(ch in t.logged for t in trips):
        return None
    out = 0.0
    for t in trips:
        x = t.logged.get(ch)
        if x is not None:
            out += float(np.nansum(x * t.dt) / J_PER_WH)
    return out


def _summary(trips, d, R0, R1, J0b, J1b, after_b, test_all, ranking, pair_rows, chosen, final_items, metric,
             heldout_shrink_total, fold_kind, notes, failed, veh, cands, second, calib=None, Fb=None, dominant=None):
    ch = METRICS[metric]
    have = sorted({c for t in trips for c in t.logged})
    if not any(ch in t.logged for t in trips):
        need = " and ".join(CHANNELS[ch])
        notes.append(f"metric {metric}: {ch} cannot be computed: {need} not logged (the hybrid bus's "
                     f"{'BATTERY_STATUS' if ch.startswith('battery') else 'MOTOR_STATUS'}); the gap is reported in the "
                     "objective only, no kWh/mi")
    logged_e = _logged_energy(trips, ch)
    miles = sum(t.miles for t in trips)
    test_obs = test_all[d.block_of]
    before = _energy(R0, d, ch, test_obs)
    # held-out after, in energy: the fold fits' interpolated residuals are not kept per observation;
    # the real final simulation (fitted on all trips) stands in, over the held-out observations
    after = _energy(R1, d, ch, test_obs)
    J0_obs, J1_obs = _per_obs_J(R0, d), _per_obs_J(R1, d)
    where, _ = _where(trips, d, R0, J0_obs)
    where_after, _ = _where(trips, d, R1, J1_obs) if final_items else (None, None)
    shrink_e = float(1 - abs(after) / abs(before)) if abs(before) > 1e-9 else 0.0
    per_trip = []
    off = 0
    for i, (t, n) in enumerate(zip(trips, d.n_obs)):
        sl = slice(off, off + n)
        le = _logged_energy([t], ch)
        b = float(np.nansum(np.nan_to_num(R0[sl, ALL_CHANNELS.index(ch)])) * OBS_S / J_PER_WH)
        a = float(np.nansum(np.nan_to_num(R1[sl, ALL_CHANNELS.index(ch)])) * OBS_S / J_PER_WH)
        mi = t.miles
        per_trip.append({"trip": t.name, "miles": mi, "logged_wh": le, "before_wh": b, "after_wh": a,
                         "kwh_per_mile_logged": le / WH_PER_KWH / mi if (le is not None and mi > 0) else None,
                         "kwh_per_mile_sim_before": (le - b) / WH_PER_KWH / mi if (le is not None and mi > 0) else None,
                         "kwh_per_mile_sim_after": (le - a) / WH_PER_KWH / mi if (le is not None and mi > 0) else None,
                         "objective_before": float(J0_obs[sl].sum()), "objective_after": float(J1_obs[sl].sum()),
                         "objective_floor": float(Fb[d.block_trip == i].sum()) if Fb is not None else None,
                         "notes": t.notes})
        off += n
    J0_per_obs = float(J0b.sum() / max(sum(d.n_obs), 1))
    gap_pct = 100 * before / logged_e if logged_e else None
    # `none` or `unexplained` when no effect is accepted: by the gap that remains once the bus's own
    # unit variation (every null band at once) has done what it can
    cal_pct, calibration = gap_pct, None
    if calib is not None and ch in ALL_CHANNELS:
        cal_e = _energy(calib["R"], d, ch, test_obs)
        cal_pct = 100 * cal_e / logged_e if logged_e else None
        # the calibration minimizes the objective, not the energy gap: where it leaves a larger
        # energy gap than the preset, the preset's is what the bus's own variation can reach
        if cal_pct is not None and gap_pct is not None and abs(cal_pct) > abs(gap_pct):
            cal_e, cal_pct = before, gap_pct
        calibration = {"nuisance": {n: {"param": SPECS[n].param, "value": v, "unit": SPECS[n].unit,
                                        "preset": float(SPECS[n].null(veh))} for n, v in calib["nuisance"].items()},
                       "gap_wh": cal_e, "gap_pct": cal_pct}
    if chosen:
        effects = list(chosen)
    elif cal_pct is not None and abs(cal_pct) > UNEXPLAINED_PCT:
        effects = ["unexplained"]
    else:
        effects = ["none"]
    if not chosen and calibration is not None and gap_pct is not None and cal_pct is not None:
        desc = ", ".join(f"{n} {SPECS[n].param} = {v:.4g}" for n, v in calib["nuisance"].items()) or "the preset"
        notes.append(f"no effect accepted; within the null bands the bus's own variation takes the gap from {gap_pct:+.1f} % to "
                     f"{cal_pct:+.1f} % ({desc}): " + ("beyond" if effects == ["unexplained"] else "within")
                     + f" the {UNEXPLAINED_PCT:.0f} % that `unexplained` needs")
    # a cause the library lacks must not come out as the library effect that looks most like it: an
    # accepted model that leaves most of the held-out objective is not the cause, only its shadow.
    # With the type's floor (what the model's form leaves on its clean buses) "most" is of the part
    # above the floor: no effect reaches the floor itself (gap/floor.py)
    J0_t, A_t = float(J0b[test_all].sum()), float(after_b[test_all].sum())
    F_t = float(Fb[test_all].sum()) if Fb is not None else None
    _, above = _explained(J0_t, A_t, F_t)
    explained = above if above is not None else heldout_shrink_total
    if above is not None:
        for r in ranking:
            r["heldout_shrink_above_floor"] = _explained(J0_t, J0_t * (1 - r["heldout_shrink"]), F_t)[1]
    elif F_t is not None:
        notes.append(f"the held-out objective ({J0_t:.4g}) is within the type's floor ({F_t:.4g}): the plain shrink decides")
    partial = []
    # Without the type's floor the objective still holds the model-form error a floor would take
    # out, and half of all of it is more than a real effect reaches against the preset; the lower
    # share and how it was chosen (seeds 7 and 11, checked on 13): docs/gap.md step 9, sixth session
    need = EXPLAINS_MOST if F_t is not None else EXPLAINS_MOST_NO_FLOOR
    if chosen and explained < need:
        # not the cause; and the gap is `none` when what the bus's own variation reaches covers it
        small = cal_pct is None or abs(cal_pct) <= UNEXPLAINED_PCT
        partial, effects = list(chosen), (["none"] if small else ["unexplained"])
        notes.append(f"the best the library has ({' + '.join(chosen)}) removes only {100 * explained:.0f} % of the "
                     f"held-out objective{' above the type’s floor' if above is not None else ''} (a cause needs {100 * need:.0f} %): "
                     + (f"not a diagnosis, and the gap that remains within the null bands ({cal_pct if cal_pct is not None else float('nan'):+.1f} %) "
                        f"is under the {UNEXPLAINED_PCT:.0f} % that `unexplained` needs" if small else
                        "the gap is unexplained by the library; where_after shows where the remainder lies"))
    effects, partial, tie = _untie(chosen, effects, partial, ranking, F_t, cal_pct, notes, dominant)
    unexplained = effects == ["unexplained"]
    fitted = {}
    for name, v in final_items:
        spec = SPECS[name]
        r = next(x for x in ranking if x["effect"] == name)
        single = r["param_interval"].get(spec.param) if spec.param else None
        fitted[name] = {"param": spec.param, "value": v, "unit": spec.unit, "interval": single,
                        "interval_kind": "bootstrap 5-95 % of the single" if single is not None else None}
        if second is not None and spec.param and name in (second["effect"], second["with"]):
            # a pair's value is its refit beside the other effect, not the single's: the single's
            # bootstrap interval need not hold it (engine braking 18.5 N·m beside [23.5, 36] on the
            # bundled sample). The pair's spread is its fits on each fold's training blocks
            folds = second["fold_params"] if name == second["effect"] else second.get("first_fold_params")
            fv = [float(x) for x in (folds or []) if x is not None]
            fitted[name].update({"interval": [min(fv + [v]), max(fv + [v])] if fv else None,
                                 "interval_kind": "the pair's fits per fold, with its value" if fv else None,
                                 "single_interval": single})
    return {
        "effects": effects,
        "answer": _answer(effects, fitted, heldout_shrink_total, where_after if partial and where_after else where, partial, above, tie),
        "partial_effects": partial,
        "tie": tie,
        "ranking": [{k: v for k, v in r.items()} for r in ranking],
        "pairs": pair_rows[:10],
        "fitted": fitted,
        "gap": {"metric": metric if ch in have else "objective", "channel": ch, "before": before, "after": after,
                "shrink": shrink_e, "before_pct": gap_pct, "after_pct": 100 * after / logged_e if logged_e else None,
                "logged_wh": logged_e, "miles": miles,
                "kwh_per_mile_logged": logged_e / WH_PER_KWH / miles if (logged_e is not None and miles > 0) else None,
                "kwh_per_mile_sim_before": (logged_e - before) / WH_PER_KWH / miles if (logged_e is not None and miles > 0) else None,
                "kwh_per_mile_sim_after": (logged_e - after) / WH_PER_KWH / miles if (logged_e is not None and miles > 0) else None,
                "objective_before": float(J0b[test_all].sum()), "objective_after_heldout": float(after_b[test_all].sum()),
                "objective_shrink_heldout": heldout_shrink_total, "objective_per_obs_before": J0_per_obs,
                "objective_floor_heldout": F_t, "objective_shrink_heldout_above_floor": above},
        "where": where[:12],
        "where_after": where_after[:8] if where_after else None,
        "segments": _segments(trips, d, R0),
        "unexplained": unexplained,
        "calibration": calibration,
        "trips": per_trip,
        "failed_trips": failed,
        "channels_compared": have,
        "objective_channels": {c: s for c, s in OBJECTIVE.items() if c in have},
        "holdout": fold_kind,
        "candidates": cands,
        "vehicle": veh.name,
        "notes": notes,
    }


def _untie(chosen, effects, partial, ranking, floor_t, cal_pct, notes, dominant=None):
    """A single the ranking cannot tell from the next candidate is not a diagnosis either: against the
    preset (the ranking with the bands' help, no floor) the lookalikes of the drag family tie under
    the model-form error: below :data:`TIE_MARGIN` 4 of the 7 answers seeds 7 and 11 named were the
    wrong effect (docs/gap.md step 16). Then the answer is `none` or `unexplained` as for an answer
    that explains too little (the gap within the null bands decides), the single is listed as a
    partial effect and the tie is reported. A runner-up the chosen single dominates (``dominant``,
    from :func:`_select`'s backward checks: it adds nothing given the chosen, the chosen adds a
    cause's share given it) is no tie when the chosen ranks first. Returns (effects, partial, tie)."""
    tie = _tied(chosen, ranking, floor_t, dominant) if list(effects) == list(chosen) else None
    if tie is None:
        return effects, partial, None
    small = cal_pct is None or abs(cal_pct) <= UNEXPLAINED_PCT
    notes.append(f"{chosen[0]} and {tie['effects'][1]} explain the held-out objective alike (ranking scores "
                 f"{tie['scores'][0]:.3f} and {tie['scores'][1]:.3f}, within the {TIE_MARGIN} a named cause needs): "
                 "these trips do not tell them apart, so neither is named (their signatures differ by speed and phase: "
                 "docs/gap.md, the library; a trip in another speed range may separate them)")
    return (["none"] if small else ["unexplained"]), [chosen[0]], tie


def _tied(chosen, ranking, floor_t, dominant=None):
    """A single answer the ranking cannot tell from the next candidate (docs/gap.md step 16): with
    the null bands' help in the ranking and no floor, the chosen single's ranking score less than
    :data:`TIE_MARGIN` above the best other candidate's. Returns {effects: [chosen, runner-up],
    margin, scores} or None (a pair, a floor, a ranking without the bands' help, a clear margin)."""
    if len(chosen) != 1 or floor_t is not None:
        return None
    ra = next((r for r in ranking if r["effect"] == chosen[0]), None)
    rb = next((r for r in ranking if r["effect"] != chosen[0]), None)
    if ra is None or rb is None or "heldout_shrink_helped" not in ra or "heldout_shrink_helped" not in rb:
        return None
    sa, sb = float(ra["heldout_shrink_helped"]), float(rb["heldout_shrink_helped"])
    # an accepted runner-up the chosen single makes redundant (step 17) is no tie, where the chosen
    # ranks first: two causes the data accept, of which one leaves the other nothing to add. Ranked
    # below it, the chosen's lead is not established (a clean interstate bus of the independent
    # plant, seed 7 case 26: rolling resistance, accepted, below a final drive that was not, would
    # have been named); over a runner-up that is no cause, redundancy says nothing (seed 13 case 8:
    # a withheld drag area, rolling resistance over a pack not accepted, would have been named)
    if sa - sb >= TIE_MARGIN or (sa >= sb and rb.get("accepted") and (dominant or {}).get(rb["effect"]) == chosen[0]):
        return None
    return {"effects": [chosen[0], rb["effect"]], "margin": sa - sb, "scores": [sa, sb]}


def _explained(J0, after, floor=None) -> tuple:
    """The share of the held-out objective ``J0`` an answer removes (``after`` left), and the share of
    the part above the type's ``floor`` (None without a floor, or when J0 does not exceed it; at most
    1: an answer that goes below the floor removed all there was above it): (the one the rule of
    :data:`EXPLAINS_MOST` reads, the share above the floor)."""
    plain = float(1 - after / J0) if J0 > 0 else 0.0
    if floor is None or not J0 > floor:
        return plain, None
    above = min(float((J0 - after) / (J0 - floor)), 1.0)
    return above, above


def _answer(effects, fitted, shrink, where, partial=(), above=None, tie=None):
    if tie is not None:
        a, b = tie["effects"]
        return (f"{a} or {b}: the two explain the held-out gap alike (ranking scores {tie['scores'][0]:.2f} and "
                f"{tie['scores'][1]:.2f}) and these trips do not tell them apart; neither is named: "
                + (f"none (within the null bands the bus's own variation leaves under {UNEXPLAINED_PCT:.0f} % of the energy gap)"
                   if effects == ["none"] else "unexplained"))
    if effects == ["none"]:
        return "no effect of the library explains a gap beyond the noise floor: none"
    if effects == ["unexplained"]:
        top = where[0] if where else None
        return ("the gap is unexplained by the library"
                + (f" (the closest, {' + '.join(partial)}, removes only {100 * (shrink if above is None else above):.0f} % of it"
                   + (" above the type's floor" if above is not None else "") + ")" if partial else "") + (f"; it lies above all in {top['by']} = {top['bin']} "
                                                          f"({100 * top['share_of_gap']:.0f} % of the gap in {100 * top['share_of_time']:.0f} % of the time)" if top else ""))
    parts = []
    for e in effects:
        f = fitted.get(e, {})
        if f.get("param"):
            parts.append(f"{e} ({f['param']} = {f['value']:.4g}{(' ' + f['unit']) if f['unit'] else ''})")
        else:
            parts.append(e)
    tail = f" ({100 * above:.0f} % of what lies above the type's floor)" if above is not None else ""
    return f"{' + '.join(parts)}: the held-out gap shrinks by {100 * shrink:.0f} %{tail}"


def _residual_table(trips, d, R0, R1):
    cols = {"trip": np.concatenate([np.full(n, t.name) for t, n in zip(trips, d.n_obs)]),
            "time_s": np.concatenate([np.arange(n) * OBS_S for n in d.n_obs])}
    allbins = [_obs_bins(t) for t in trips]
    for k in ("vehicle_phase", "converter_state", "speed_band", "gear", "motor", "battery_current"):
        cols[k] = np.concatenate([b.get(k, np.full(n, "unknown")) for b, n in zip(allbins, d.n_obs)])
    logged = []
    for t, n in zip(trips, d.n_obs):
        ob, nn = _obs_index(t)
        logged.append(np.stack([_obs_mean(t.logged[c], ob, nn) if c in t.logged else np.full(nn, np.nan) for c in ALL_CHANNELS], axis=1))
    L = np.concatenate(logged)
    for j, c in enumerate(ALL_CHANNELS):
        cols[f"{c}_logged"] = L[:, j]
        cols[f"{c}_sim_before"] = L[:, j] - R0[:, j]
        cols[f"{c}_sim_after"] = L[:, j] - R1[:, j]
    cols["objective_before"] = _per_obs_J(R0, d)
    cols["objective_after"] = _per_obs_J(R1, d)
    df = pd.DataFrame(cols)
    for k in ("trip", "vehicle_phase", "converter_state", "speed_band", "gear", "motor", "battery_current"):
        df[k] = df[k].astype("category")
    return df


__all__ = ["diagnose", "GapResult", "GapError", "TripError", "OBJECTIVE"]
