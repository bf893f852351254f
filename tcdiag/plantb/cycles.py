"""Drive cycles (package CSVs) and plant B's own school-bus route generator."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

MPH = 0.44704
_CYCLES = Path(__file__).resolve().parent.parent / "data" / "cycles"


@dataclass
class Cycle:
    """A speed trace: ``t`` (s, increasing) and ``v`` (m/s), with a name."""

    name: str
    t: np.ndarray
    v: np.ndarray

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0])

    @property
    def distance_m(self) -> float:
        return float(np.trapezoid(self.v, self.t))


def cycle_names() -> list[str]:
    """Names of the packaged drive cycles (``tcdiag/data/cycles/*.csv``)."""
    return sorted(p.stem for p in _CYCLES.glob("*.csv"))


def load_cycle(name: str) -> Cycle:
    """The packaged cycle ``name`` (CSV ``time_s,speed_mph`` at 1 Hz) in SI."""
    p = _CYCLES / f"{name}.csv"
    if not p.is_file():
        raise ValueError(f"unknown cycle {name!r}; known cycles: {', '.join(cycle_names())}")
    raw = np.genfromtxt(p, delimiter=",", names=True)
    t = np.asarray(raw["time_s"], float)
    v = np.clip(np.asarray(raw["speed_mph"], float) * MPH, 0.0, None)
    t = t - t[0]
    return Cycle(name, t, v)


_KINDS = {
    # stop spacing (m), speed limit (mph), dwell (s), extra signal stops per km, target minutes
    "urban": dict(spacing=(180, 550), limit=(20, 35), dwell=(15, 45), lights=1.2, minutes=(12, 27)),
    "suburban": dict(spacing=(350, 1400), limit=(30, 45), dwell=(12, 40), lights=0.6, minutes=(12, 27)),
    "rural": dict(spacing=(900, 4000), limit=(40, 55), dwell=(10, 35), lights=0.1, minutes=(12, 27)),
    "interstate": dict(spacing=(6000, 16000), limit=(55, 62), dwell=(20, 60), lights=0.0, minutes=(15, 27)),
}


def random_route(rng: np.random.Generator, kind: str = "suburban") -> Cycle:
    """A school-bus route of ``kind`` (urban, suburban, rural, interstate), 10-30 min, at 1 Hz.

    Built segment by segment between pupil stops (and signal stops): a dwell with the doors open,
    a launch whose acceleration tapers with speed (a bus driver's 1.0-1.3 m/s^2 from rest falling
    to ~0.3 m/s^2 near the limit), a cruise at the segment's speed limit with slow drift, speed
    changes when the limit changes, and a braking approach at 0.8-1.4 m/s^2 planned from the
    remaining distance. Interstate routes reach the highway through an urban leg.
    """
    if kind not in _KINDS:
        raise ValueError(f"unknown route kind {kind!r}; known: {', '.join(_KINDS)}")
    k = _KINDS[kind]
    target_s = rng.uniform(*k["minutes"]) * 60.0
    dt = 0.1
    ts = [0.0]
    vs = [0.0]
    t = 0.0
    v = 0.0

    def dwell(sec):
        nonlocal t
        n = max(1, int(sec / dt))
        for _ in range(n):
            t += dt
            ts.append(t)
            vs.append(0.0)

    dwell(rng.uniform(20, 40))  # warm-up idle in Drive before leaving the depot
    leg = 0
    while t < target_s:
        if kind == "interstate" and leg in (0,):
            spacing, limit = rng.uniform(600, 1500), rng.uniform(30, 40)
        else:
            spacing, limit = rng.uniform(*k["spacing"]), rng.uniform(*k["limit"])
        vlim = limit * MPH
        spacing = min(spacing, max(300.0, (target_s - t - 60.0) * vlim * 0.75))  # keep within 30 min
        seg = spacing
        a_dec = rng.uniform(0.8, 1.4)
        a0 = rng.uniform(1.0, 1.3)
        x = 0.0
        drift_phase = rng.uniform(0, 2 * np.pi)
        drift_period = rng.uniform(40, 120)
        # intermediate limit change
        change_at = rng.uniform(0.3, 0.7) * seg if rng.uniform() < 0.4 else np.inf
        vlim2 = np.clip(vlim + rng.uniform(-8, 8) * MPH, 15 * MPH, 65 * MPH)
        while x < seg - 0.05:
            lim = vlim if x < change_at else vlim2
            lim = lim * (1.0 + 0.03 * np.sin(2 * np.pi * t / drift_period + drift_phase))
            remaining = seg - x
            v_brake = np.sqrt(max(0.0, 2.0 * a_dec * remaining))
            if v >= v_brake - 0.05 and remaining < 400:
                a = -min(a_dec * 1.3, v * v / max(2 * remaining, 0.05))
            elif v < lim - 0.2:
                a = a0 * max(0.25, 1.0 - 0.75 * v / max(lim, 1.0))
            elif v > lim + 0.2:
                a = -0.4
            else:
                a = (lim - v) * 0.5
            v = max(0.0, v + a * dt)
            x += v * dt
            t += dt
            ts.append(t)
            vs.append(v)
            if v <= 0.0 and remaining < 2.0:
                break
        v = 0.0
        vs[-1] = 0.0
        leg += 1
        # a pupil stop, or a short signal stop
        if rng.uniform() < k["lights"] * spacing / 1000.0 / (1 + k["lights"] * spacing / 1000.0):
            dwell(rng.uniform(8, 30))
        else:
            dwell(rng.uniform(*k["dwell"]))
    dwell(5.0)
    tt = np.arange(0.0, np.floor(ts[-1]) + 1.0, 1.0)
    vv = np.interp(tt, np.asarray(ts), np.asarray(vs))
    vv[vv < 0.05] = 0.0
    return Cycle(f"route_{kind}", tt, vv)
