"""Torque converter of the plant: the Allison TC-210 from its blade geometry (seed Table 3-2).

Written for the plant from the momentum and compatibility relations (seed ch. 2-3, Kotwicki 1982),
in *known speeds* form (the forward simulation integrates the impeller speed and knows the turbine's).
One generic routine covers every regime: the fluid runs round a ring of three bladed elements; each
element changes the fluid's angular momentum flux, shock losses occur where the fluid enters an element
at the wrong angle, friction is 1/2 rho Cf Q^2. Power balance (sum of element powers = Q x sum of pressure
losses) is a quadratic in the flow Q; the physical root is taken.

- regime 1 (SR below the coupling point): flow impeller -> turbine -> stator, stator held (omega_s = 0);
- regime 2 (coupling point .. SR 1): same ring, stator free (its torque zero -> its speed, linear in Q);
- regime 3 (overrun, SR > 1): reversed flow impeller -> stator -> turbine with the primed (back-face)
  geometry, stator free.

Similarity (torques scale with speed squared at a fixed speed ratio) makes two tables enough:
drive side tau/omega_i^2 against SR in [0, 1], overrun side tau/omega_t^2 against nu = omega_i/omega_t
in [0, 1]. The time loop interpolates those tables (pure Python, uniform grid).

The *clean* bus's overrun is ADVISOR's lookup converter (TX_AUTO4 coast table, K-factor against SR,
TR 1/0.987), held at its end values outside its SR range 1.04-1.11 and blended linearly to zero torque
between SR 1 and the table's first point: near-zero drag, as the seed's ADVISOR baseline.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from importlib import resources

import numpy as np

RHO = 844.3  # Dexron, kg/m^3 (seed)
CF = 0.5  # secondary-flow friction coefficient (seed 3.14)


@dataclass(frozen=True)
class Station:
    r: float  # radius, m
    tan_a: float  # tan of the blade angle
    area: float  # flow area, m^2

    @property
    def g(self) -> float:
        return self.tan_a / self.area


def _st(r, deg, a):
    return Station(r, math.tan(math.radians(deg)), a)


# seed Table 3-2: (entry, exit) of impeller, turbine, stator; positive flow and reversed (primed) flow
POSITIVE = {
    "i": (_st(0.0778, 0.0, 0.019), _st(0.1365, 38.0, 0.022)),
    "t": (_st(0.1365, 45.0, 0.022), _st(0.0778, -45.0, 0.019)),
    "s": (_st(0.0778, 43.0, 0.019), _st(0.0778, 75.0, 0.019)),
}
NEGATIVE = {
    "i": (_st(0.1365, 38.0, 0.022), _st(0.0778, 0.0, 0.019)),
    "t": (_st(0.0778, -45.0, 0.019), _st(0.1365, 45.0, 0.022)),
    "s": (_st(0.0778, 75.0, 0.019), _st(0.0778, 10.0, 0.019)),
}


def _ring(geom, order, w, Q, stator_free):
    """Element torques on the fluid (dict), and shock+friction pressure loss, for flow magnitude Q
    along ``order`` (a ring of element names) with element speeds ``w`` (stator speed solved when free)."""
    w = dict(w)
    ex = {k: geom[k][1] for k in order}
    en = {k: geom[k][0] for k in order}
    up = {order[k]: order[k - 1] for k in range(3)}
    if stator_free:  # tau_s = 0: the stator's exit angular momentum equals its inlet's
        p = up["s"]
        m_in = ex[p].r * (ex[p].r * w[p] + Q * ex[p].g)
        w["s"] = (m_in - ex["s"].r * Q * ex["s"].g) / ex["s"].r ** 2
    mom = {k: ex[k].r * (ex[k].r * w[k] + Q * ex[k].g) for k in order}  # r * v_theta at exits
    tau = {k: RHO * Q * (mom[k] - mom[up[k]]) for k in order}
    loss = 0.5 * RHO * CF * Q * Q
    for k in order:
        p = up[k]
        dv = (ex[p].r * w[p] + Q * ex[p].g) - (en[k].r * w[k] + Q * en[k].g)
        loss += 0.5 * RHO * dv * dv
    return tau, loss, w


def _residual(geom, order, w, Q, stator_free):
    tau, loss, w2 = _ring(geom, order, w, Q, stator_free)
    return loss - sum(tau[k] * w2[k] for k in order) / Q if Q != 0 else None


def solve_speeds(w_i: float, w_t: float, regime: int) -> dict:
    """Flow and torques of the converter at impeller/turbine speeds (rad/s) in a given regime.

    Returns tau_i (torque the impeller takes from its shaft, + in drive), tau_t (torque the turbine
    gives its shaft, + in drive), Q (signed: negative in regime 3), loss_w, w_s, tau_s."""
    if regime == 3:
        geom, order, free = NEGATIVE, ("i", "s", "t"), True
    else:
        geom, order, free = POSITIVE, ("i", "t", "s"), regime == 2
    w = {"i": w_i, "t": w_t, "s": 0.0}
    # the residual (losses - power per unit flow) is exactly quadratic in Q: fit it from three values
    r1, r2, r3 = (_residual(geom, order, w, q, free) for q in (1.0, 2.0, 3.0))
    a = (r3 - 2 * r2 + r1) / 2.0
    b = (r2 - r1) - 3 * a
    c = r1 - a - b
    disc = b * b - 4 * a * c
    if disc < 0:
        disc = 0.0
    Q = (-b + math.sqrt(disc)) / (2 * a)
    if Q < 0:
        Q = 0.0
    tau, loss, w2 = _ring(geom, order, w, Q, free)
    ti = tau["i"]
    tt = -tau["t"]
    return {"tau_i": ti, "tau_t": tt, "Q": -Q if regime == 3 else Q, "loss_w": ti * w_i - tt * w_t,
            "loss_dp_w": Q * loss, "w_s": w2["s"], "tau_s": tau["s"]}


def solve_known_speeds(w_i: float, w_t: float) -> dict:
    """The regime chosen by the physics: SR > 1 is regime 3; below, regime 1 while the held stator
    pushes back (its torque on the fluid >= 0, TR >= 1), else regime 2."""
    if w_t > w_i:
        out = solve_speeds(w_i, w_t, 3)
        out["regime"] = 3
        return out
    if w_t == w_i:
        return {"tau_i": 0.0, "tau_t": 0.0, "Q": 0.0, "loss_w": 0.0, "loss_dp_w": 0.0, "w_s": w_i, "tau_s": 0.0, "regime": 2}
    out = solve_speeds(w_i, w_t, 1)
    if out["tau_s"] >= 0:
        out["regime"] = 1
        return out
    out = solve_speeds(w_i, w_t, 2)
    out["regime"] = 2
    return out


@dataclass
class ConverterTables:
    """Dimensionless characteristics on uniform grids for the time loop.

    drive: ci[k], ct[k] = tau_i/w_i^2, tau_t/w_i^2 at SR = k/n (0..1);
    over_phys / over_adv: tau/w_t^2 (negative: torque flows turbine -> impeller) at nu = w_i/w_t = k/n."""
    n: int
    drive_ci: list
    drive_ct: list
    over_phys: list
    over_adv: list


def _advisor_coast():
    raw = json.loads(resources.files("tcdiag.data").joinpath("advisor_tx_auto4_torque_converter.json").read_text())
    c = raw["coast"]
    w_out = np.array(c["output_speed_rpm_at_minus80Nm_output_torque"], float) * math.pi / 30
    T = 80.0
    p_hp = w_out * T / 745.7
    sr = 1 + 2 / p_hp
    w_in = w_out / sr
    K = w_in / math.sqrt(T)
    o = np.argsort(sr)
    return sr[o], K[o], float(c["torque_ratio"])


def advisor_overrun_torque(w_i: float, w_t: float) -> float:
    """ADVISOR lookup converter in coast: turbine-side torque (negative = drag on the turbine) at SR > 1."""
    sr_tab, K_tab, tr = _advisor_coast()
    sr = w_t / max(w_i, 1e-9)
    K = float(np.interp(sr, sr_tab, K_tab))  # np.interp holds the end values outside the table
    t_in = (w_i / K) ** 2  # torque at the impeller, delivered to the engine
    # blend to zero torque between SR 1 and the table's first point (the table has no point there)
    if sr < sr_tab[0]:
        t_in *= max(0.0, (sr - 1.0) / (sr_tab[0] - 1.0))
    return -t_in / tr  # what the turbine must supply: T_in = TR * |T_t|


def build_tables(n: int = 2000) -> ConverterTables:
    ci, ct = [], []
    for k in range(n + 1):
        sr = k / n
        if k == n:
            ci.append(0.0)
            ct.append(0.0)
            continue
        o = solve_known_speeds(1.0, sr)
        ci.append(float(o["tau_i"]))
        ct.append(float(o["tau_t"]))
    op, oa = [], []
    for k in range(n + 1):
        nu = k / n
        if k == n:
            op.append(0.0)
            oa.append(0.0)
            continue
        o = solve_speeds(nu, 1.0, 3)
        op.append(float(o["tau_t"]))  # TR = 1 in regime 3: tau_i == tau_t (both negative)
        oa.append(float(advisor_overrun_torque(nu, 1.0) if nu > 0 else advisor_overrun_torque(1e-6, 1.0)))
    return ConverterTables(n, ci, ct, op, oa)


_TABLES: ConverterTables | None = None


def tables() -> ConverterTables:
    global _TABLES
    if _TABLES is None:
        _TABLES = build_tables()
    return _TABLES
