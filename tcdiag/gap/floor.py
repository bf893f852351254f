"""The type's objective floor: what the model's form alone leaves of the objective on a clean bus.

Diagnosed against its district's calibration, a clean bus of the type still leaves an objective:
the model is not the bus (a lumped inertia, its loss forms, no standby draws, shifts that take no
time). No effect of the library reaches that part, so "the share of the gap an effect explains" is
only meaningful above it. The floor is measured on the district's own buses, against the type's
calibrated vehicle: the objective per 1-s observation in each operating bin (vehicle phase × speed
band: an accelerating observation at 50 km/h leaves ten times a cruising one's), the median over
the buses of each bus's mean. A diagnosed bus's floor is that rate summed over its own observations,
so an interstate trip gets an interstate floor. Bins the district did not drive enough fall back to
the phase's rate, then to the overall one.

Used by :func:`tcdiag.gap.diagnose.diagnose` (``floor=``) for the rule that an answer must explain
most of the gap (half of what lies above the floor) and reported beside the plain shrink; docs/gap.md.
"""

from __future__ import annotations

import numpy as np

MIN_OBS = 30  # observations a bus needs in a bin for its mean there to count
SEP = "|"


def _labels(trip) -> np.ndarray:
    from .diagnose import _obs_bins

    b = _obs_bins(trip)
    return np.char.add(np.char.add(b["vehicle_phase"].astype(str), SEP), b["speed_band"].astype(str))


def bus_bins(trips, veh, workers: int = 1, align: bool = True, correction: dict | None = None) -> dict:
    """One bus's baseline objective against ``veh`` per operating bin: {"phase|band": [sum, count]}.
    The trips are conditioned as the diagnosis conditions them (the speed's lag, the shift mask, the
    type's model ``correction`` if it has one)."""
    from . import diagnose as D

    if align:
        trips = [D.advance_speed(t, D._speed_lag(t, veh)) for t in trips]
    D._CTX.clear()  # nothing of an earlier call (its trips' corrections) stays
    D._CTX.update(trips=trips, vehicle=veh, formulation="physical")
    if correction:
        from .correction import deltas

        D._CTX["delta"] = deltas(trips, veh, correction)
    try:
        res = D._run_tasks([(i, ()) for i in range(len(trips))], workers)
    finally:
        D._CTX.clear()
    out: dict = {}
    for ti, _, o, err in sorted(res, key=lambda r: r[0]):
        if o is None:
            raise ValueError(f"{trips[ti].name}: cannot be simulated: {err}")
        R = o[0]
        n = R.shape[0]
        J = D._per_obs_J(R, D._Data([trips[ti]], [n], np.zeros(n, int), np.zeros(n, int), np.zeros(1, int),
                                     D._weights([trips[ti]], [n]), None))
        lab = _labels(trips[ti])[:n]
        for k in np.unique(lab):
            m = lab == k
            s = out.setdefault(str(k), [0.0, 0])
            s[0] += float(J[m].sum())
            s[1] += int(m.sum())
    return out


def rates(per_bus: dict) -> dict:
    """The floor from each bus's bins ({bus: bus_bins(...)}): per bin, per phase and overall, the
    median over the buses (with :data:`MIN_OBS` there) of the bus's mean objective per observation;
    and each bus's objective over the floor the *other* buses give it (how far a clean bus of the
    type strays from the floor)."""
    def build(buses):
        per_bin, per_phase, tot = {}, {}, []
        for b in buses:
            ph = {}
            for k, (s, c) in b.items():
                if c >= MIN_OBS:
                    per_bin.setdefault(k, []).append(s / c)
                p = ph.setdefault(k.split(SEP)[0], [0.0, 0])
                p[0] += s
                p[1] += c
            for p, (s, c) in ph.items():
                if c >= MIN_OBS:
                    per_phase.setdefault(p, []).append(s / c)
            n = sum(c for _, c in b.values())
            if n:
                tot.append(sum(s for s, _ in b.values()) / n)
        need = max(2, (len(buses) + 1) // 2)  # a bin most buses drove
        return {"bins": {k: float(np.median(v)) for k, v in sorted(per_bin.items()) if len(v) >= need},
                "phases": {k: float(np.median(v)) for k, v in sorted(per_phase.items()) if len(v) >= need},
                "overall": float(np.median(tot)) if tot else 0.0}

    f = build(list(per_bus.values()))
    ratio = {}
    if len(per_bus) >= 3:
        for bus, b in per_bus.items():
            loo = build([x for k, x in per_bus.items() if k != bus])
            F = sum(c * rate_of(loo, k) for k, (_, c) in b.items())
            J = sum(s for s, _ in b.values())
            ratio[bus] = float(J / F) if F > 0 else None
    return {**f, "by": "vehicle_phase|speed_band", "buses": len(per_bus), "clean_ratio_loo": ratio,
            "unit": "objective per 1-s observation"}


def rate_of(floor: dict, key: str) -> float:
    """The floor's rate for one bin: the bin's, else its phase's, else the overall."""
    if key in floor["bins"]:
        return floor["bins"][key]
    return floor["phases"].get(key.split(SEP)[0], floor["overall"])


def floor_obs(trips, n_obs, floor: dict) -> np.ndarray:
    """The floor per observation of the diagnosed trips (concatenated as the diagnosis stacks them)."""
    out = []
    for t, n in zip(trips, n_obs):
        lab = _labels(t)[:n]
        u, inv = np.unique(lab, return_inverse=True)
        out.append(np.array([rate_of(floor, str(k)) for k in u])[inv] if u.size else np.zeros(n))
    return np.concatenate(out) if out else np.zeros(0)


def check(floor) -> dict:
    """A floor as read from a calibration.json, checked (ValueError naming what is wrong)."""
    if not isinstance(floor, dict) or not {"bins", "phases", "overall"} <= set(floor):
        raise ValueError("the objective floor needs 'bins', 'phases' and 'overall' (tcdiag gap calibrate writes it)")
    vals = [floor["overall"], *floor["bins"].values(), *floor["phases"].values()]
    if not all(isinstance(v, (int, float)) and np.isfinite(v) and v >= 0 for v in vals):
        raise ValueError("the objective floor's rates must be finite and ≥ 0")
    return floor


__all__ = ["bus_bins", "rates", "rate_of", "floor_obs", "check", "MIN_OBS"]
