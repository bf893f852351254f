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
from ..units import rpm_to_rad_s
from .physics import LOCKED, NO_FLOW, REGIME_1, REGIME_2, REGIME_3, OperatingPoints, physics_for

SEED_Q_REFERENCE_SPEED = rpm_to_rad_s(1800.0)  # rad/s: impeller speed of the seed's Table 3-5 fits


@dataclass(frozen=True)
class Fit:
    """One polynomial curve fit y(SR) of the seed's tables: coefficients (highest power first), R², the
    SR range it was fitted on."""
    a: float
    b: float
    c: float
    r2: float = float("nan")
    domain: tuple[float, float] = (0.0, 1.0)


@dataclass(frozen=True)
class CurveFitSet:
    """The curve fits of one converter (regime 1-3 K-factor, regime-1 torque ratio, flow), regenerated
    or the seed's published ones."""
    turbine: dict  # regime -> Fit
    impeller: dict
    flow: dict
    trf: Fit
    coupling_point: float
    idle_speed: float
    source: str
    notes: tuple = field(default=(), compare=False)

    def table(self) -> list[dict]:
        """The fits as rows (name, coefficients, R², SR range) for the coefficient tables."""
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
    d1, d2, d3 = (0.0, 0.93), (0.93, 1.0), (1.0, 2.5)
    turbine = {1: Fit(-0.0068, -0.0048, 0.0148, 0.9998, d1), 2: Fit(-0.1631, 0.2715, -0.1070, 0.9999, d2),
               3: Fit(-0.0064, -0.0054, 0.0094, 0.9996, d3)}
    impeller = {1: Fit(0.0063, 0.00008, -0.0022, 0.9999, d1), 2: Fit(-0.3735, 0.8244, -0.45, 0.9892, d2),
                3: Fit(0.0116, -0.0084, -0.0035, 0.9974, d3)}
    # Table 3-5 prints k3a = +4.8074, which makes Q(SR=1) = 9.6 m³/s; with −4.8074 regime 3 continues
    # regime 2 through Q = 0 at SR = 1. Used with that sign fixed; Q per unit ω_i at 1800 rpm.
    flow = {
        1: Fit(-0.0855 / w, 0.0106 / w, 0.124 / w, 0.9965, d1),
        2: Fit(-4.8074 / w, 8.6769 / w, -3.8579 / w, 0.9994, d2),
        3: Fit(-4.8074 / w, 8.6769 / w, -3.8579 / w, 0.9976, d3),
    }
    return CurveFitSet(
        turbine, impeller, flow, Fit(-0.5017, -0.6634, 2.0546, 0.9999, d1), coupling_point=0.93,
        idle_speed=73.3038, source="seed Tables 3-3, 3-4, 3-5 and Appendix 2 (published)",
        notes=("Table 3-5 k3a sign taken as −4.8074", "Table 3-5 Q fits referred to ω_i = 1800 rpm"),
    )


SEED = _seed_set()


# -- the fast procedures --------------------------------------------------------------------
#
# Vectorized and blocked (CHUNK samples at a time, so temporaries stay in cache): every candidate
# root is computed for every sample and the regime logic selects among them with array-only
# np.where. Which of a quadratic's two roots is the physical one is fixed per fit (checked once at
# the middle of the regime's SR range), so no per-sample root search is needed.

CHUNK = 1 << 15


def _root_sign_turbine(f: Fit) -> float:
    """Sign s so that ω_i = (−b ω_t + s√D)/(2c) lands inside the fit's SR range."""
    lo, hi = f.domain
    sr = 0.5 * (lo + hi) if np.isfinite(hi) else lo + 0.5
    wt = 100.0
    wi = wt / sr if sr > 0 else 100.0
    tt = wi * wi * (f.a * sr * sr + f.b * sr + f.c)
    D = (f.b * wt) ** 2 - 4 * f.c * (f.a * wt * wt - tt)
    r = [(-f.b * wt + sg * math.sqrt(max(D, 0.0))) / (2 * f.c) for sg in (1.0, -1.0)]
    return 1.0 if abs(r[0] - wi) <= abs(r[1] - wi) else -1.0


def _root_sign_impeller(f: Fit) -> float:
    """Sign s so that ω_t = (−b ω_i + s√D)/(2c) lands inside the fit's SR range."""
    lo, hi = f.domain
    sr = 0.5 * (lo + hi) if np.isfinite(hi) else lo + 0.5
    wi = 100.0
    wt = sr * wi
    ti = wi * wi * (f.a + f.b * sr + f.c * sr * sr)
    D = (f.b * wi) ** 2 - 4 * f.c * (f.a * wi * wi - ti)
    r = [(-f.b * wi + sg * math.sqrt(max(D, 0.0))) / (2 * f.c) for sg in (1.0, -1.0)]
    return 1.0 if abs(r[0] - wt) <= abs(r[1] - wt) else -1.0


def _signs(fs: CurveFitSet):
    cache = fs.__dict__.setdefault("_signs_cache", {})
    if not cache:
        cache["t"] = {k: _root_sign_turbine(fs.turbine[k]) for k in (1, 2, 3)}
        cache["i"] = {k: _root_sign_impeller(fs.impeller[k]) for k in (1, 2, 3)}
    return cache


def _trf(fs: CurveFitSet, sr):
    return (fs.trf.a * sr + fs.trf.b) * sr + fs.trf.c


def _blocked(fn, n, *arrays):
    """Apply fn to CHUNK-sized slices of the arrays; fn returns a tuple of arrays."""
    if n <= CHUNK:
        return fn(*arrays)
    outs = None
    for lo in range(0, n, CHUNK):
        part = fn(*(a[lo:lo + CHUNK] for a in arrays))
        if outs is None:
            outs = [np.empty(n, dtype=p.dtype) for p in part]
        for o, p in zip(outs, part):
            o[lo:lo + CHUNK] = p
    return tuple(outs)


def _fit_root(f: Fit, sign: float, w, w2, known):
    """The unknown speed x of c x² + b w x + (a w² − known) = 0, the root of the given sign (NaN if none)."""
    bw = f.b * w
    D = bw * bw - 4.0 * f.c * (f.a * w2 - known)
    with np.errstate(invalid="ignore"):
        return (sign * np.sqrt(D) - bw) * (0.5 / f.c)


def _flow_of(fs: CurveFitSet, reg, wi, sr):
    f1, f2, f3 = fs.flow[1], fs.flow[2], fs.flow[3]
    q1 = (f1.a * sr + f1.b) * sr + f1.c
    q2 = (f2.a * sr + f2.b) * sr + f2.c
    q3 = (f3.a * sr + f3.b) * sr + f3.c
    q = np.where(reg == REGIME_1, q1, np.where(reg == REGIME_3, q3, q2)) * wi
    q[reg == NO_FLOW] = 0.0
    return q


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
    sg = _signs(fs)["t"]
    f1, f2, f3 = fs.turbine[1], fs.turbine[2], fs.turbine[3]
    cp = fs.coupling_point

    def block(tt, wt):
        wt2 = wt * wt

        def root(f, k):
            return _fit_root(f, sg[k], wt, wt2, tt)

        w1 = root(f1, 1)
        w1 = np.fmax(w1, idle)  # NaN (no real root) -> idle, as App. 2
        with np.errstate(divide="ignore", invalid="ignore"):
            sr1 = wt / w1
        pos = tt > 0
        coupled = pos & (sr1 > cp)
        w2 = root(f2, 2)
        w2 = np.where(np.isnan(w2), wt, np.fmax(w2, idle))
        w3 = root(f3, 3)
        w3 = np.fmax(w3, idle) if idle_floor else np.where(np.isnan(w3), 0.0, w3)
        wi = np.where(pos, np.where(coupled, w2, w1), w3)
        with np.errstate(divide="ignore", invalid="ignore"):
            ti = np.where(pos & ~coupled, tt / _trf(fs, sr1), tt)
            sr = wt / wi
        reg = np.where(pos, np.where(coupled, REGIME_2, REGIME_1), np.where(wt > wi, REGIME_3, REGIME_2)).astype(np.int8)
        reg[(tt == 0) & (wt == 0)] = NO_FLOW
        q = _flow_of(fs, reg, wi, np.where(np.isfinite(sr), sr, 0.0))
        return reg, wi, ti, q

    reg, wi, ti, q = _blocked(block, tt.size, tt.ravel(), wt.ravel())
    return OperatingPoints(reg, wi, wt.copy(), np.full(wi.shape, np.nan), q, ti, tt.copy(), tt - ti)


def fast_known_impeller(fs: CurveFitSet, geom: Geometry, tau_i, omega_i):
    """Seed 3.3.3, vectorized: ω_t, τ_t from τ_i, ω_i with the forward-facing fits.

    ω_t solves k_c ω_t² + k_b ω_i ω_t + (k_a ω_i² − τ_i) = 0 (Eq. 3.67–3.69). With k_c < 0 the printed
    root ``(-b + sqrt(D)) / 2c`` is the negative one; the root inside the regime's SR range is taken.
    τ_t = TR(SR) τ_i in regime 1 (Eq. 3.70 prints the ratio inverted), τ_t = τ_i above.
    """
    ti = np.atleast_1d(np.asarray(tau_i, dtype=float))
    wi = np.atleast_1d(np.asarray(omega_i, dtype=float))
    ti, wi = np.broadcast_arrays(ti, wi)
    sg = _signs(fs)["i"]
    f1, f2, f3 = fs.impeller[1], fs.impeller[2], fs.impeller[3]
    cp = fs.coupling_point

    def block(ti, wi):
        wi2 = wi * wi

        def root(f, k):
            return _fit_root(f, sg[k], wi, wi2, ti)

        w1 = np.fmax(root(f1, 1), 0.0)  # beyond stall (no real root): ω_t = 0
        with np.errstate(divide="ignore", invalid="ignore"):
            sr1 = w1 / wi
        pos = ti > 0
        coupled = pos & (sr1 > cp)
        w2 = root(f2, 2)
        w2 = np.where(np.isnan(w2), wi, w2)
        w3 = root(f3, 3)
        w3 = np.where(np.isnan(w3), wi, w3)
        wt = np.where(pos, np.where(coupled, w2, w1), np.where(ti < 0, w3, wi))
        reg = np.where(pos, np.where(coupled, REGIME_2, REGIME_1), np.where(ti < 0, REGIME_3, REGIME_2)).astype(np.int8)
        reg[(ti == 0) & (wi == 0)] = NO_FLOW
        with np.errstate(divide="ignore", invalid="ignore"):
            sr = np.where(wi > 0, wt / wi, 0.0)
        tt = np.where(reg == REGIME_1, _trf(fs, sr) * ti, ti)
        q = _flow_of(fs, reg, wi, sr)
        return reg, wt, tt, q

    reg, wt, tt, q = _blocked(block, ti.size, ti.ravel(), wi.ravel())
    return OperatingPoints(reg, wi.copy(), wt, np.full(wt.shape, np.nan), q, ti.copy(), tt, tt - ti)


def fast_known_speeds(fs: CurveFitSet, geom: Geometry, omega_i, omega_t, locked=None):
    """Seed 3.3.4: Q from the flow fit, τ_i from Eq. 3.73–3.75, τ_t = TR τ_i."""
    wi = np.atleast_1d(np.asarray(omega_i, dtype=float))
    wt = np.atleast_1d(np.asarray(omega_t, dtype=float))
    wi, wt = np.broadcast_arrays(wi, wt)
    cv = physics_for(geom)
    c1, c2, c3 = cv.coef[1], cv.coef[2], cv.coef[3]
    cp = fs.coupling_point

    def block(wi, wt):
        over = wt > wi
        below = wt < cp * wi
        reg = (over.view(np.int8) + np.int8(2)) - below.view(np.int8)
        reg[(wi == 0) & (wt == 0)] = NO_FLOW
        with np.errstate(divide="ignore", invalid="ignore"):
            sr = wt / wi
        sr[~np.isfinite(sr)] = 0.0
        q = _flow_of(fs, reg, wi, sr)
        qm = np.abs(q)
        t1 = qm * (c1.ti_i * wi + c1.ti_t * wt + c1.ti_q * qm)
        t2 = qm * (c2.ti_i * wi + c2.ti_t * wt + c2.ti_q * qm)
        t3 = qm * (c3.ti_i * wi + c3.ti_t * wt + c3.ti_q * qm)
        ti = np.where(reg == REGIME_1, t1, np.where(reg == REGIME_3, t3, t2))
        tt = np.where(reg == REGIME_1, _trf(fs, sr) * ti, ti)
        return reg, q, ti, tt

    reg, q, ti, tt = _blocked(block, wi.size, wi.ravel(), wt.ravel())
    ws = np.full(wi.shape, np.nan)
    if locked is not None:
        lk = np.broadcast_to(np.asarray(locked, dtype=bool), reg.shape)
        reg = np.where(lk, LOCKED, reg).astype(np.int8)
        q = np.where(lk, 0.0, q)
        ti = np.where(lk, np.nan, ti)
        tt = np.where(lk, np.nan, tt)
    return OperatingPoints(reg, wi.copy(), wt.copy(), ws, q, ti, tt, tt - ti)
