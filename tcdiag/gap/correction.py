"""The type's model correction: the part of the model's form error its clean buses share.

A backward model is not the bus: its inertia is lumped, its motor/inverter loss and its pack are
forms with a few parameters, its shifts take no time. Calibrating the type (``gap calibrate``) fits
those parameters; what the form itself gets wrong stays, and no effect of the library reaches it
(the type's floor, :mod:`tcdiag.gap.floor`, measures it). Part of it is systematic: on the
independent plant's clean buses the motor torque's residual follows the acceleration and the gear
(the driver's lag, the wheel and driveline inertia), the pack power's follows the motor's torque and
speed (its loss map), the voltage's the pack current (its RC branch). That part is the same on every
bus of the type, so the district's clean majority can learn it.

The correction is a linear model per residual channel, δ_c(x) = x·β_c, over features x of each 1-s
observation: the logged drive (speed, acceleration and its neighbours, gear, phase) and the
baseline simulation's state on that drive (motor torque and speed, pack current, engine speed:
functions of the logged drive alone). It is fitted on the district's buses against the calibrated
type by weighted least squares with the objective's own weights (so it minimizes the objective the
diagnosis reads), ridge-regularized on standardized features with the penalty chosen bus-out, and
subtracted from the residuals of every simulation of a trip, the same δ for each (:func:`deltas`).
Features outside the range the district drove are clipped to it: the correction does not
extrapolate. Since it is learned on clean buses only, a bus's own effect is not in it.

Used by :func:`tcdiag.gap.calibrate.calibrate` (writes it into calibration.json, with how much of
each bus's objective it removes when fitted on the *other* buses) and by
:func:`tcdiag.gap.diagnose.diagnose` (``correction=``); docs/gap.md, method step 12.
"""

from __future__ import annotations

import numpy as np

MIN_ROWS = 200    # weighted observations a channel needs on the district for a correction
GEARS = 6
FEATURES = (
    ["one", "v", "v2", "a", "a_v", "a_pos_v", "a_neg_v", "a2", "a_next", "a_prev"]
    + [f"gear{g}" for g in range(1, GEARS + 1)] + [f"gear{g}_v" for g in range(1, GEARS + 1)]
    + [f"gear{g}_a" for g in range(1, GEARS + 1)]
    + ["stopped", "accelerating", "braking",
       "T", "T2", "absT", "T_w", "absT_w", "w", "w2", "I", "I2", "I_absI", "E", "dT", "dT_w"])


def features(trip, sim: dict, n: int) -> np.ndarray:
    """The correction's features of each observation of ``trip`` simulated as ``sim``: (n, len(FEATURES))."""
    from .diagnose import _obs_index, _obs_mean

    ob, nn = _obs_index(trip)

    def om(x):
        return np.nan_to_num(_obs_mean(np.asarray(x, float), ob, nn)[:n])

    v = om(0.5 * (trip.v[1:] + trip.v[:-1])) / 10.0  # m/s / 10
    a = om(trip.accel)
    a_next, a_prev = np.r_[a[1:], 0.0], np.r_[0.0, a[:-1]]
    if trip.gear is not None:
        g = np.round(om(trip.gear)).astype(int)
    else:
        g = np.zeros(n, int)
    G = np.stack([g == k for k in range(1, GEARS + 1)], axis=1).astype(float)
    P = np.stack([v < 0.02, a > 0.1, a < -0.3], axis=1).astype(float)
    T = om(sim["motor_torque_nm"]) / 100.0
    w = om(sim["motor_speed_rpm"]) / 1000.0
    Ib = om(sim["battery_current_a"]) / 100.0
    E = om(sim["engine_speed_rpm"]) / 1000.0
    dT = np.r_[T[1:], T[-1:]] - np.r_[T[:1], T[:-1]] if n > 1 else np.zeros(n)
    X = np.column_stack([np.ones(n), v, v ** 2, a, a * v, np.maximum(a, 0) * v, np.minimum(a, 0) * v, a ** 2, a_next, a_prev,
                         G, G * v[:, None], G * a[:, None], P,
                         T, T ** 2, np.abs(T), T * w, np.abs(T) * w, w, w ** 2, Ib, Ib ** 2, Ib * np.abs(Ib), E, dT, dT * w])
    return X


RIDGES = (0.001, 0.01, 0.1, 1.0, 10.0, 100.0)  # the ridge penalties tried per channel (leave-one-bus-out)


def _stack(sel):
    X = np.concatenate([r[1] for r in sel])
    return X, np.concatenate([r[2] for r in sel]), np.concatenate([r[3] for r in sel])


def _solve(X, R, W, channels, ridge: dict) -> dict:
    lo, hi = X.min(axis=0), X.max(axis=0)
    mu, sd = X.mean(axis=0), X.std(axis=0)
    sd = np.where(sd > 1e-9, sd, 1.0)
    mu[0], sd[0] = 0.0, 1.0  # the intercept stays
    beta = {}
    for j, c in enumerate(channels):
        lam = ridge.get(c)
        if lam is None:
            continue
        w = W[:, j]
        ok = (w > 0) & np.isfinite(R[:, j])
        if ok.sum() < MIN_ROWS:
            continue
        Z = (X[ok] - mu) / sd * w[ok, None]
        y = R[ok, j] * w[ok]
        pen = lam * np.eye(Z.shape[1])
        pen[0, 0] = 0.0
        beta[c] = np.linalg.solve(Z.T @ Z + pen, Z.T @ y).tolist()
    return {"features": list(FEATURES), "mean": mu.tolist(), "scale": sd.tolist(), "lo": lo.tolist(), "hi": hi.tolist(),
            "beta": beta}


def _channel_J(rows, corr, channels) -> np.ndarray:
    """Per channel: the objective of ``rows`` with ``corr`` subtracted."""
    out = np.zeros(len(channels))
    for _, X, R, W in rows:
        out += (np.nan_to_num((R - predict(corr, X, channels)) * W) ** 2).sum(axis=0)
    return out


def fit(rows, channels) -> dict:
    """The correction from the district's observations: ``rows`` [(bus, X, R, W)] per trip (features,
    raw residuals, the objective's weights).

    Each channel's ridge penalty is chosen by leave-one-bus-out: fitted on the other buses, the
    penalty of :data:`RIDGES` that leaves the least objective on the bus left out, summed over the
    buses; a channel whose every penalty leaves more than no correction at all, or that makes a
    majority of the buses worse, gets none. So the correction is only what generalizes from bus to
    bus of the type, and a regime one bus alone drove (the district's one interstate trip) is not
    learned from it. Reported: the share of each bus's objective the chosen correction, fitted on
    the *other* buses, removes."""
    buses = sorted({r[0] for r in rows})
    if len(buses) < 3:
        raise ValueError(f"{len(buses)} bus(es): the model correction needs at least 3 (it is chosen bus-out)")
    held = {}  # bus -> (J without, {ridge: J per channel with})
    for b in buses:
        tr, te = [r for r in rows if r[0] != b], [r for r in rows if r[0] == b]
        X, R, W = _stack(tr)
        base = _channel_J(te, {"beta": {}, "lo": X.min(0), "hi": X.max(0), "mean": np.zeros(X.shape[1]), "scale": np.ones(X.shape[1])}, channels)
        held[b] = (base, {lam: _channel_J(te, _solve(X, R, W, channels, {c: lam for c in channels}), channels) for lam in RIDGES})
    chosen, per_channel = {}, {}
    for j, c in enumerate(channels):
        J0 = sum(held[b][0][j] for b in buses)
        if J0 <= 0:
            continue
        tot = {lam: sum(held[b][1][lam][j] for b in buses) for lam in RIDGES}
        lam = min(tot, key=tot.get)
        worse = sum(held[b][1][lam][j] > held[b][0][j] for b in buses)
        per_channel[c] = {"ridge": lam, "removed_loo": 1.0 - tot[lam] / J0, "buses_worse": int(worse)}
        if tot[lam] < J0 and worse <= (len(buses) - 1) // 2:
            chosen[c] = lam
    X, R, W = _stack(rows)
    corr = _solve(X, R, W, channels, chosen)
    removed = {}
    for b in buses:
        J0 = float(held[b][0].sum())
        J1 = float(sum(held[b][1][chosen[c]][j] if c in chosen else held[b][0][j] for j, c in enumerate(channels)))
        removed[b] = 1.0 - J1 / J0 if J0 > 0 else None
    corr.update(buses=len(buses), ridge=chosen, channels=per_channel, removed_loo=removed,
                unit="residual per channel (the channel's unit) from standardized features; lo/hi: the district's range")
    return corr


def leave_out(rows, channels, corr: dict, bus) -> dict:
    """The correction ``corr`` (its chosen penalties) fitted without ``bus``: what the type's
    correction is for a bus it has not seen, so the floor measured on the district with it is the
    floor a diagnosed bus meets."""
    X, R, W = _stack([r for r in rows if r[0] != bus])
    return _solve(X, R, W, channels, corr.get("ridge", {}))


def district_rows(trips_of: dict, veh, workers: int = 1) -> list:
    """The rows :func:`fit` takes, from the district's trips ({bus: [Trip]}) simulated as ``veh``
    and conditioned as the diagnosis conditions them (the speed's lag, the shift mask)."""
    from . import diagnose as D

    rows = []
    for bus, trips in sorted(trips_of.items()):
        trips = [D.advance_speed(t, D._speed_lag(t, veh)) for t in trips]
        D._CTX.clear()  # nothing of an earlier call (its trips' corrections) stays
        D._CTX.update(trips=trips, vehicle=veh, formulation="physical")
        try:
            res = D._run_tasks([(i, ()) for i in range(len(trips))], workers)
        finally:
            D._CTX.clear()
        for ti, _, o, err in sorted(res, key=lambda r: r[0]):
            if o is None:
                raise ValueError(f"{trips[ti].name}: cannot be simulated: {err}")
            R, sim = o
            n = R.shape[0]
            rows.append((bus, features(trips[ti], sim, n), R, D._weights([trips[ti]], [n])))
    return rows


def predict(corr: dict, X: np.ndarray, channels) -> np.ndarray:
    """δ(x) for each observation and channel (0 where the correction has no channel)."""
    Xc = np.clip(X, np.asarray(corr["lo"]), np.asarray(corr["hi"]))
    Z = (Xc - np.asarray(corr["mean"])) / np.asarray(corr["scale"])
    out = np.zeros((X.shape[0], len(channels)))
    for j, c in enumerate(channels):
        b = corr["beta"].get(c)
        if b is not None:
            out[:, j] = Z @ np.asarray(b)
    return out


def deltas(trips, veh, corr: dict) -> dict:
    """The correction of each trip's drive, {id(trip): δ (n_obs, channels)}: from the trip's logged
    drive and its *baseline* simulation (``veh`` without effects), so every simulation of a trip
    (each effect, each value) has the same δ subtracted. Learned on clean buses as a function of the
    baseline's state, a δ that followed each candidate's own state would answer an effect's change
    of that state as the type's form error (a final drive's motor speed, a payload's torque) and
    take part of its gain away."""
    from .diagnose import ALL_CHANNELS, nominal_ratio, residual_obs, sim_channels

    out = {}
    for t in trips:
        try:
            sim = sim_channels(t, veh, ())
        except Exception:  # the trip the model cannot run is reported by the diagnosis itself
            continue
        n = residual_obs(t, sim, nominal_ratio(veh)).shape[0]
        out[id(t)] = predict(corr, features(t, sim, n), ALL_CHANNELS)
    return out


def check(corr) -> dict:
    """A correction as read from a calibration.json, checked (ValueError naming what is wrong)."""
    need = {"features", "mean", "scale", "lo", "hi", "beta"}
    if not isinstance(corr, dict) or not need <= set(corr):
        raise ValueError(f"the model correction needs {', '.join(sorted(need))} (tcdiag gap calibrate writes it)")
    if list(corr["features"]) != list(FEATURES):
        raise ValueError("the model correction was written with other features (another tcdiag version): "
                         "re-run tcdiag gap calibrate")
    k = len(FEATURES)
    arrs = [corr["mean"], corr["scale"], corr["lo"], corr["hi"], *corr["beta"].values()]
    if not all(isinstance(a, list) and len(a) == k and all(isinstance(x, (int, float)) and np.isfinite(x) for x in a) for a in arrs):
        raise ValueError(f"the model correction's arrays must each hold {k} finite numbers")
    return corr


__all__ = ["features", "district_rows", "fit", "leave_out", "deltas", "predict", "check", "FEATURES", "RIDGES"]
