"""The seed's curve-fit procedures (3.3.2–3.3.4) and their coefficients, regenerated for any geometry.

Four families of second-order polynomials in SR, one per regime (and TR in regime 1):

* known turbine (Table 3-3):  τ_t/ω_i² = k_a SR² + k_b SR + k_c              (Eq. 3.60, as App. 2 uses it)
* known impeller (Table 3-4): τ_i/ω_i² = k_a + k_b SR + k_c SR²              (the form Eq. 3.67 solves)
* known speeds (Table 3-5):   Q/ω_i   = k_a SR² + k_b SR + k_c              (similarity: Q ∝ ω_i)
* torque ratio (all tables):  TR = trf_a SR² + trf_b SR + trf_c, regime 1    (Eq. 3.63, 3.71)

The seed's Table 3-5 fits Q itself at one impeller speed; its numbers match the physics at about
1800 rpm (188.5 rad/s), which is how :data:`SEED` converts them to Q/ω_i. See docs/converter-model.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .geometry import Geometry, default_geometry
from .physics import LOCKED, NO_FLOW, REGIME_1, REGIME_2, REGIME_3, OperatingPoints, physics_for

SEED_Q_REFERENCE_SPEED = 1800.0 * math.pi / 30.0  # rad/s: impeller speed of the seed's Table 3-5 fits


@dataclass(frozen=True)
class Fit:
    a: float
    b: float
    c: float
    r2: float = float("nan")
    domain: tuple[float, float] = (0.0, 1.0)


@dataclass(frozen=True)
class CurveFitSet:
    turbine: dict  # regime -> Fit
    impeller: dict
    flow: dict
    trf: Fit
    coupling_point: float
    idle_speed: float
    source: str
    notes: tuple = field(default=(), compare=False)

    def table(self) -> list[dict]:
        rows = []
        for fam, label in (("turbine", "known turbine τ_t/ω_i²"), ("impeller", "known impeller τ_i/ω_i²"), ("flow", "known speeds Q/ω_i")):
            for k in (1, 2, 3):
                f = getattr(self, fam)[k]
                rows.append(dict(family=fam, label=label, regime=k, a=f.a, b=f.b, c=f.c, r2=f.r2))
        rows.append(dict(family="trf", label="torque ratio (regime 1)", regime=1, a=self.trf.a, b=self.trf.b, c=self.trf.c, r2=self.trf.r2))
        return rows


def _r2(y, yhat):
    ss_res = float(np.sum((y - yhat) ** 2))
    ss_tot = float(np.sum((y - np.mean(y)) ** 2))
    return 1.0 - ss_res / ss_tot if ss_tot > 0 else 1.0


def generate(geom: Geometry | None = None, regime3_max_sr: float = 2.5, n: int = 200,
             sr1_gap: float = 0.01) -> CurveFitSet:
    """Fit the seed's polynomial families to the physics of a geometry.

    Each regime is sampled uniformly in SR over its own domain: [0, cp], [cp, 1 − gap] and
    [1 + gap, regime3_max_sr]. SR = 1 itself is left out, as the seed did ("undefined at the
    speed ratio of 1", 3.3): Q behaves like √(1 − SR) there, which no quadratic follows (with the
    end point included the regime-2 R² drops from 0.9997 to 0.995 for the TC-210).
    """
    geom = geom or default_geometry()
    cv = physics_for(geom)
    cp = cv.coupling_point
    doms = {1: (0.0, cp), 2: (cp, 1.0 - sr1_gap), 3: (1.0 + sr1_gap, regime3_max_sr)}
    turbine, impeller, flow = {}, {}, {}
    trf = None
    for k, (lo, hi) in doms.items():
        # stay a hair inside the regime so classification is unambiguous at the ends
        sr = np.linspace(lo, hi, n)
        if k == 1:
            sr[-1] = cp * (1 - 1e-12)  # stay inside regime 1 at its end
        elif k == 2:
            sr[0] = cp * (1 + 1e-12)
        op = cv.known_speeds(np.ones_like(sr), sr)
        y_t, y_i, y_q = op.tau_t, op.tau_i, op.Q
        ct = np.polyfit(sr, y_t, 2)  # [a SR², b SR, c]
        turbine[k] = Fit(ct[0], ct[1], ct[2], _r2(y_t, np.polyval(ct, sr)), (lo, hi))
        ci = np.polyfit(sr, y_i, 2)  # τ_i/ω_i² = c2 SR² + c1 SR + c0 -> (a, b, c) = (c0, c1, c2)
        impeller[k] = Fit(ci[2], ci[1], ci[0], _r2(y_i, np.polyval(ci, sr)), (lo, hi))
        cq = np.polyfit(sr, y_q, 2)
        flow[k] = Fit(cq[0], cq[1], cq[2], _r2(y_q, np.polyval(cq, sr)), (lo, hi))
        if k == 1:
            tr = op.tr
            c = np.polyfit(sr, tr, 2)
            trf = Fit(c[0], c[1], c[2], _r2(tr, np.polyval(c, sr)), (lo, hi))
    return CurveFitSet(turbine, impeller, flow, trf, cp, geom.idle_speed, source=f"regenerated from physics ({geom.name})")


def _seed_set() -> CurveFitSet:
    w = SEED_Q_REFERENCE_SPEED
    turbine = {1: Fit(-0.0068, -0.0048, 0.0148, 0.9998), 2: Fit(-0.1631, 0.2715, -0.1070, 0.9999), 3: Fit(-0.0064, -0.0054, 0.0094, 0.9996)}
    impeller = {1: Fit(0.0063, 0.00008, -0.0022, 0.9999), 2: Fit(-0.3735, 0.8244, -0.45, 0.9892), 3: Fit(0.0116, -0.0084, -0.0035, 0.9974)}
    # Table 3-5 prints k3a = +4.8074, which makes Q(SR=1) = 9.6 m³/s; with −4.8074 regime 3 continues
    # regime 2 through Q = 0 at SR = 1. Used with that sign fixed; Q per unit ω_i at 1800 rpm.
    flow = {
        1: Fit(-0.0855 / w, 0.0106 / w, 0.124 / w, 0.9965),
        2: Fit(-4.8074 / w, 8.6769 / w, -3.8579 / w, 0.9994),
        3: Fit(-4.8074 / w, 8.6769 / w, -3.8579 / w, 0.9976),
    }
    return CurveFitSet(
        turbine, impeller, flow, Fit(-0.5017, -0.6634, 2.0546, 0.9999), coupling_point=0.93,
        idle_speed=73.3038, source="seed Tables 3-3, 3-4, 3-5 and Appendix 2 (published)",
        notes=("Table 3-5 k3a sign taken as −4.8074", "Table 3-5 Q fits referred to ω_i = 1800 rpm"),
    )


SEED = _seed_set()


# -- the fast procedures --------------------------------------------------------------------

def _quad_root(a, b, c, prefer_lo, prefer_hi):
    """Real root of a x² + b x + c nearest the interval [prefer_lo, prefer_hi] (NaN if none)."""
    a = np.asarray(a, dtype=float)
    D = b * b - 4 * a * c
    ok = D >= 0
    s = np.sqrt(np.where(ok, D, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        r1 = np.where(a != 0, (-b + s) / (2 * a), -c / b)
        r2 = np.where(a != 0, (-b - s) / (2 * a), -c / b)
    mid = 0.5 * (prefer_lo + prefer_hi)

    def dist(r):
        d = np.where(r < prefer_lo, prefer_lo - r, np.where(r > prefer_hi, r - prefer_hi, 0.0))
        return np.where(np.isfinite(r), d + 1e-12 * np.abs(r - mid), np.inf)

    r = np.where(dist(r1) <= dist(r2), r1, r2)
    return np.where(ok, r, np.nan), ok


def _trf(fs: CurveFitSet, sr):
    return fs.trf.a * sr * sr + fs.trf.b * sr + fs.trf.c


def fast_known_turbine(fs: CurveFitSet, geom: Geometry, tau_t, omega_t, idle_floor=True):
    """Seed 3.3.2 / Appendix 2, vectorized: ω_i, τ_i from τ_t, ω_t with the k and trf fits.

    ω_i solves k_c ω_i² + k_b ω_t ω_i + k_a ω_t² − τ_t = 0 (App. 2's quadratic; Eq. 3.61 as printed
    mixes k1a and k1b). Regime 1 is tried first; above the coupling point the regime-2 fit is used;
    negative torque uses the regime-3 fit. The engine idle speed floors ω_i (App. 2).
    """
    tt = np.atleast_1d(np.asarray(tau_t, dtype=float))
    wt = np.abs(np.atleast_1d(np.asarray(omega_t, dtype=float)))
    tt, wt = np.broadcast_arrays(tt, wt)
    idle = fs.idle_speed if idle_floor else 0.0
    big = 1e9

    def solve(k, lo_sr, hi_sr):
        f = fs.turbine[k]
        # in x = ω_i: c x² + b ω_t x + (a ω_t² − τ_t) = 0; prefer ω_i in [ω_t/hi_sr, ω_t/lo_sr]
        with np.errstate(divide="ignore", invalid="ignore"):
            lo = np.where(hi_sr > 0, wt / hi_sr, 0.0)
            hi = np.where(lo_sr > 0, wt / lo_sr, big)
        return _quad_root(f.c, f.b * wt, f.a * wt * wt - tt, lo, hi)

    w1, ok1 = solve(1, 0.0, fs.coupling_point)
    w1 = np.where(ok1, w1, idle)
    w1 = np.maximum(w1, idle)
    with np.errstate(divide="ignore", invalid="ignore"):
        sr1 = np.where(w1 > 0, wt / w1, 0.0)
    reg = np.full(tt.shape, REGIME_1, dtype=np.int8)
    wi = w1.copy()
    ti = np.where(_trf(fs, sr1) != 0, tt / _trf(fs, sr1), 0.0)
    coupled = (tt > 0) & (sr1 > fs.coupling_point)
    if coupled.any():
        w2, ok2 = solve(2, fs.coupling_point, 1.0)
        w2 = np.where(ok2, w2, wt)
        wi = np.where(coupled, np.maximum(w2, idle), wi)
        ti = np.where(coupled, tt, ti)
        reg = np.where(coupled, REGIME_2, reg).astype(np.int8)
    neg = tt <= 0
    if neg.any():
        w3, ok3 = solve(3, 1.0, 1e6)
        w3 = np.where(ok3, w3, idle)
        if idle_floor:
            w3 = np.maximum(w3, idle)
        wi = np.where(neg, w3, wi)
        ti = np.where(neg, tt, ti)
        reg = np.where(neg, np.where(wt > wi, REGIME_3, REGIME_2), reg).astype(np.int8)
    reg = np.where((tt == 0) & (wt == 0), NO_FLOW, reg).astype(np.int8)
    Q = _flow(fs, reg, wi, wt)
    return OperatingPoints(reg, wi, wt, np.full(wi.shape, np.nan), Q, ti, tt, tt - ti)


def fast_known_impeller(fs: CurveFitSet, geom: Geometry, tau_i, omega_i):
    """Seed 3.3.3, vectorized: ω_t, τ_t from τ_i, ω_i with the forward-facing fits.

    ω_t solves k_c ω_t² + k_b ω_i ω_t + (k_a ω_i² − τ_i) = 0 (Eq. 3.67–3.69). With k_c < 0 the printed
    root ``(-b + sqrt(D)) / 2c`` is the negative one; the root inside the regime's SR range is taken.
    τ_t = TR(SR) τ_i in regime 1 (Eq. 3.70 prints the ratio inverted), τ_t = τ_i above.
    """
    ti = np.atleast_1d(np.asarray(tau_i, dtype=float))
    wi = np.atleast_1d(np.asarray(omega_i, dtype=float))
    ti, wi = np.broadcast_arrays(ti, wi)

    def solve(k, lo_sr, hi_sr):
        f = fs.impeller[k]
        return _quad_root(f.c, f.b * wi, f.a * wi * wi - ti, lo_sr * wi, hi_sr * wi)

    w1, ok1 = solve(1, 0.0, fs.coupling_point)
    w1 = np.where(ok1, np.maximum(w1, 0.0), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        sr = np.where(wi > 0, w1 / wi, 0.0)
    reg = np.full(ti.shape, REGIME_1, dtype=np.int8)
    wt = w1
    coupled = (ti > 0) & (sr > fs.coupling_point)
    if coupled.any():
        w2, ok2 = solve(2, fs.coupling_point, 1.0)
        wt = np.where(coupled, np.where(ok2, w2, wi), wt)
        reg = np.where(coupled, REGIME_2, reg).astype(np.int8)
    neg = ti < 0
    if neg.any():
        w3, ok3 = solve(3, 1.0, 1e6)
        wt = np.where(neg, np.where(ok3, w3, wi), wt)
        reg = np.where(neg, REGIME_3, reg).astype(np.int8)
    zero = ti == 0
    wt = np.where(zero, wi, wt)
    reg = np.where(zero, np.where(wi == 0, NO_FLOW, REGIME_2), reg).astype(np.int8)
    with np.errstate(divide="ignore", invalid="ignore"):
        sr = np.where(wi > 0, wt / wi, 0.0)
    tt = np.where(reg == REGIME_1, _trf(fs, sr) * ti, ti)
    Q = _flow(fs, reg, wi, wt)
    return OperatingPoints(reg, wi, wt, np.full(wi.shape, np.nan), Q, ti, tt, tt - ti)


def _flow(fs: CurveFitSet, reg, wi, wt):
    with np.errstate(divide="ignore", invalid="ignore"):
        sr = np.where(wi > 0, wt / wi, 0.0)
    Q = np.zeros(np.shape(wi))
    for k in (1, 2, 3):
        f = fs.flow[k]
        m = reg == k
        Q = np.where(m, (f.a * sr * sr + f.b * sr + f.c) * wi, Q)
    # the fits are of the signed flow; regime 3's is negative
    return Q


def fast_known_speeds(fs: CurveFitSet, geom: Geometry, omega_i, omega_t, locked=None):
    """Seed 3.3.4: Q from the flow fit, τ_i from Eq. 3.73–3.75, τ_t = TR τ_i."""
    wi = np.atleast_1d(np.asarray(omega_i, dtype=float))
    wt = np.atleast_1d(np.asarray(omega_t, dtype=float))
    wi, wt = np.broadcast_arrays(wi, wt)
    cv = physics_for(geom)
    with np.errstate(divide="ignore", invalid="ignore"):
        sr = np.where(wi > 0, wt / wi, np.where(wt > 0, np.inf, 0.0))
    reg = np.where(sr > 1, REGIME_3, np.where(sr < fs.coupling_point, REGIME_1, REGIME_2)).astype(np.int8)
    reg = np.where((wi == 0) & (wt == 0), NO_FLOW, reg).astype(np.int8)
    Q = _flow(fs, reg, wi, wt)
    Qm = np.abs(Q)
    ti = np.zeros(wi.shape)
    for k in (1, 2, 3):
        c = cv.coef[k]
        m = reg == k
        ti = np.where(m, Qm * (c.ti_i * wi + c.ti_t * wt + c.ti_q * Qm), ti)
    srf = np.where(np.isfinite(sr), sr, 0.0)
    tt = np.where(reg == REGIME_1, _trf(fs, srf) * ti, ti)
    ws = np.full(wi.shape, np.nan)
    if locked is not None:
        lk = np.broadcast_to(np.asarray(locked, dtype=bool), reg.shape)
        reg = np.where(lk, LOCKED, reg).astype(np.int8)
        Q = np.where(lk, 0.0, Q)
        ti = np.where(lk, np.nan, ti)
        tt = np.where(lk, np.nan, tt)
    return OperatingPoints(reg, wi, wt, ws, Q, ti, tt, tt - ti)
