"""Drive cycles: the bundled ones by name, and random routes (urban, suburban, rural, interstate)."""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources

import numpy as np

MPH = 0.44704

KINDS = {
    # cruise speed limits (mph), stop spacing (m: mean), dwell (s), accel (m/s^2), decel
    "urban": dict(limits=(20, 25, 30), spacing=(250, 700), dwell=(8, 35), accel=0.75, decel=1.1, length_m=9000),
    "suburban": dict(limits=(30, 35, 40, 45), spacing=(500, 1800), dwell=(10, 40), accel=0.65, decel=1.0, length_m=14000),
    "rural": dict(limits=(45, 50, 55), spacing=(1500, 5000), dwell=(15, 45), accel=0.55, decel=0.9, length_m=22000),
    "interstate": dict(limits=(55, 60, 62), spacing=(6000, 16000), dwell=(20, 60), accel=0.45, decel=0.8, length_m=35000),
}


@dataclass
class Cycle:
    """A speed target: time_s (s) and speed_mps (m/s), 1 Hz or finer; grade profile along distance."""
    name: str
    time_s: np.ndarray
    speed_mps: np.ndarray
    grade_x_m: np.ndarray = field(default_factory=lambda: np.array([0.0, 1e7]))
    grade_frac: np.ndarray = field(default_factory=lambda: np.zeros(2))  # rise/run

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1] - self.time_s[0])

    def with_grade(self, x_m, grade_frac) -> "Cycle":
        return Cycle(self.name, self.time_s, self.speed_mps, np.asarray(x_m, float), np.asarray(grade_frac, float))

    def as_dict(self) -> dict:
        return {"name": self.name, "duration_s": self.duration_s,
                "distance_m": float(np.trapezoid(self.speed_mps, self.time_s))}


def cycle_names() -> list[str]:
    d = resources.files("tcdiag.data").joinpath("cycles")
    return sorted(p.name[:-4] for p in d.iterdir() if p.name.endswith(".csv"))


def load_cycle(name: str) -> Cycle:
    """A bundled cycle (tcdiag/data/cycles/NAME.csv: time_s, speed_mph)."""
    d = resources.files("tcdiag.data").joinpath("cycles")
    p = d.joinpath(f"{name}.csv")
    if not p.is_file():
        raise ValueError(f"no bundled cycle {name!r}; have {', '.join(cycle_names())}")
    a = np.loadtxt(p.open(), delimiter=",", skiprows=1, ndmin=2)
    return Cycle(name, a[:, 0].astype(float), a[:, 1].astype(float) * MPH)


def random_route(rng: np.random.Generator, kind: str = "urban", length_m: float | None = None) -> Cycle:
    """A stop-and-go route: segments between stops, each with its speed limit, the loaded bus's
    accelerations (falling with speed) and decelerations, dwell times at stops, traffic slow-downs."""
    if kind not in KINDS:
        raise ValueError(f"unknown route kind {kind!r}; one of {', '.join(KINDS)}")
    k = KINDS[kind]
    total = float(length_m or k["length_m"] * rng.uniform(0.8, 1.2))
    dt = 0.5
    v_out = [0.0] * int(rng.uniform(10, 30) / dt)  # warm-up standstill
    x = 0.0
    while x < total:
        seg = float(rng.uniform(*k["spacing"]))
        vmax = float(rng.choice(k["limits"])) * MPH * rng.uniform(0.9, 1.03)
        slow = rng.random() < 0.35  # a traffic slow-down inside the segment
        xs = 0.0
        v = 0.0
        slow_at = seg * rng.uniform(0.3, 0.7)
        slow_to = vmax * rng.uniform(0.3, 0.7)
        slowed = False
        while xs < seg:
            remain = seg - xs
            target = vmax
            if slow and not slowed and abs(xs - slow_at) < 60:
                target = slow_to
                if v <= slow_to + 0.3:
                    slowed = True
            a_lim = k["accel"] * (1.0 - 0.6 * v / 30.0)
            v_stop = np.sqrt(max(0.0, 2 * k["decel"] * 0.85 * remain))
            if v_stop < v:
                v = max(0.0, v - k["decel"] * dt)
            elif v < target:
                v = min(target, v + a_lim * dt, v_stop)
            else:
                v = max(target, v - 0.7 * dt)
            xs += v * dt
            v_out.append(v)
            if v <= 0.01 and remain < 5:
                break
            if len(v_out) > 200000:
                break
        v_out.extend([0.0] * int(rng.uniform(*k["dwell"]) / dt))
        x += xs
    v_arr = np.array(v_out)
    # smooth the corners (drivers do not jerk): 2 s moving average, stops kept at zero
    w = int(2.0 / dt)
    vs = np.convolve(v_arr, np.ones(w) / w, mode="same")
    vs[vs < 0.05] = 0.0
    t = np.arange(len(vs)) * dt
    return Cycle(f"random_{kind}", t, vs)


def hills(rng: np.random.Generator, length_m: float, amplitude_pct: float, wavelength_m=(400.0, 1500.0)) -> tuple:
    """A hilly grade profile along distance: a sum of random sinusoids scaled to the amplitude (%)."""
    x = np.arange(0.0, length_m + 2000.0, 10.0)
    g = np.zeros_like(x)
    for _ in range(5):
        lam = rng.uniform(*wavelength_m)
        g += rng.uniform(0.4, 1.0) * np.sin(2 * np.pi * x / lam + rng.uniform(0, 2 * np.pi))
    g *= amplitude_pct / 100.0 / max(np.max(np.abs(g)), 1e-9)
    return x, g
