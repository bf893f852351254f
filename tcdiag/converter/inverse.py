"""Exact inverse modes of the physics model (seed Table 3-1, modes 1 and 2), vectorized.

Known turbine (τ_t, ω_t → ω_i, τ_i) and known impeller (τ_i, ω_i → ω_t, τ_t) are solved by a
safeguarded Newton iteration on the closed-form physics: at fixed ω_t the turbine torque rises
monotonically with ω_i, and at fixed ω_i the impeller torque falls monotonically with ω_t (checked
over SR 0–50 for the presets and by the property tests for perturbed geometries). A table of the
similarity functions τ/ω² against SR gives each sample a bracket and a first guess; Newton steps
that leave the bracket fall back to bisection, so every sample converges.
"""

from __future__ import annotations

import numpy as np

from .physics import LOCKED, NO_FLOW, ConverterPhysics, OperatingPoints

# SR grid for brackets: dense near 0 and around the coupling point and SR = 1
_U = np.linspace(0.0, 1.0, 4097)[:-1]
SR_GRID = np.unique(np.concatenate([_U / (1.0 - _U) * 1.0, np.linspace(0.85, 1.15, 601)]))
SR_GRID = SR_GRID[SR_GRID <= 200.0]


class _Tables:
    def __init__(self, cv: ConverterPhysics):
        op = cv.known_speeds(np.ones_like(SR_GRID), SR_GRID)
        self.sr = SR_GRID
        self.g_t = op.tau_t  # τ_t / ω_i² at ω_i = 1, decreasing in SR
        self.f_i = op.tau_i  # τ_i / ω_i², decreasing in SR
        # at ω_i = 0 (engine stopped, turbine driven): τ/ω_t²
        op0 = cv.known_speeds(np.array([0.0]), np.array([1.0]))
        self.g_t_inf = float(op0.tau_t[0])
        self.f_i_inf = float(op0.tau_i[0])
        with np.errstate(divide="ignore"):
            self.h_t = np.where(SR_GRID > 0, self.g_t / SR_GRID**2, np.inf)  # τ_t / ω_t²


def _tables(cv: ConverterPhysics) -> _Tables:
    """The bracket tables of this model, built once and kept on the model itself."""
    tb = getattr(cv, "_inverse_tables", None)
    if tb is None:
        tb = _Tables(cv)
        cv._inverse_tables = tb
    return tb


def _safeguarded_newton(fun, x0, lo, hi, tol=1e-13, max_iter=80):
    """Vectorized root of an increasing function fun(x) -> (f, df) inside [lo, hi]."""
    x = np.clip(x0, lo, hi)
    lo = lo.copy()
    hi = hi.copy()
    active = np.arange(x.size)
    for _ in range(max_iter):
        if active.size == 0:
            break
        xa = x[active]
        f, df = fun(xa, active)
        # shrink the bracket (fun increasing)
        pos = f > 0
        hi[active[pos]] = xa[pos]
        lo[active[~pos]] = xa[~pos]
        with np.errstate(divide="ignore", invalid="ignore"):
            step = f / df
        xn = xa - step
        la, ha = lo[active], hi[active]
        bad = ~np.isfinite(xn) | (xn < la) | (xn > ha)
        xn = np.where(bad, 0.5 * (la + ha), xn)
        xn = np.where(f == 0, xa, xn)
        x[active] = xn
        scale = np.maximum(np.abs(xn), 1.0)
        done = (np.abs(xn - xa) <= tol * scale) | (ha - la <= tol * scale) | (f == 0)
        active = active[~done]
    return x


def known_turbine(cv: ConverterPhysics, tau_t, omega_t, idle_floor: float | None = None, locked=None):
    """Exact mode 1: impeller speed and torque from turbine torque and speed.

    Parameters
    ----------
    tau_t, omega_t : array_like
        Turbine torque (N·m, + drives the transmission) and speed (rad/s, ≥ 0).
    idle_floor : float, optional
        Engine idle speed, rad/s. Where the solution lies below it the impeller is held at idle
        and τ_i = τ_t / TR(SR) at that speed, as in the seed's Appendix 2.
    locked : array_like of bool, optional
        Lockup engaged: ω_i = ω_t, τ_i = τ_t.

    Returns
    -------
    (OperatingPoints, floored) : the solution and a boolean array marking idle-floored samples.
    Where |τ_t| exceeds what the converter can absorb with the engine stopped, ω_i = 0.
    """
    tt = np.atleast_1d(np.asarray(tau_t, dtype=float))
    wt = np.atleast_1d(np.asarray(omega_t, dtype=float))
    tt, wt = np.broadcast_arrays(tt, wt)
    tb = _tables(cv)
    n = tt.size
    wi = np.zeros(n)
    # bracket from the similarity table: h = τ_t/ω_t² decreasing in SR
    pos_wt = wt > 0
    h = np.full(n, np.inf)
    np.divide(tt, wt * wt, out=h, where=pos_wt)
    hh = tb.h_t[1:]
    srg = tb.sr[1:]
    # index j with hh[j] >= h > hh[j+1]
    j = np.searchsorted(-hh, -h, side="left")  # hh decreasing
    solvable = pos_wt & (h > tb.g_t_inf) & np.isfinite(h)
    jj = np.clip(j, 1, srg.size - 1)
    sr_lo = np.where(j <= 0, 0.0, srg[jj - 1])
    sr_hi = np.where(j >= srg.size, np.inf, srg[jj])
    with np.errstate(divide="ignore", invalid="ignore"):
        wi_hi = np.where(sr_lo > 0, wt / sr_lo, np.inf)
        wi_lo = np.where(np.isfinite(sr_hi), wt / sr_hi, 0.0)
    # stall side (h above the table) and ω_t = 0: ω_i ≈ sqrt(τ_t / g(0)) bounds it
    g0 = tb.g_t[0]
    stall = (tt > 0) & ~np.isfinite(wi_hi)
    wi_stall = np.sqrt(np.maximum(tt, 0.0) / g0)
    wi_hi = np.where(stall, np.maximum(wi_stall * 2.0 + wt, 1.0), wi_hi)
    solvable |= (wt <= 0) & (tt > 0)
    idx = np.flatnonzero(solvable)
    if idx.size:
        x0 = np.where(np.isfinite(wi_hi[idx]) & (wi_lo[idx] > 0), 0.5 * (wi_lo[idx] + wi_hi[idx]), wi_stall[idx])
        tt_s, wt_s = tt[idx], wt[idx]

        def fun(x, act):
            reg = cv.classify(x, wt_s[act])
            d = cv._state_and_derivs(reg, x, wt_s[act])
            return d["tt"] - tt_s[act], d["dtt_dwi"]

        wi[idx] = _safeguarded_newton(fun, x0, wi_lo[idx].copy(), wi_hi[idx].copy())
    # zero torque: no flow at SR = 1 (or both stopped)
    zero = (tt == 0)
    wi = np.where(zero, wt, wi)
    floored = np.zeros(n, dtype=bool)
    if idle_floor is not None:
        floored = wi < idle_floor
        wi = np.where(floored, idle_floor, wi)
    op = cv.known_speeds(wi, wt, locked=locked)
    tau_t_out = np.where(floored, tt, op.tau_t)
    tau_i_out = op.tau_i
    if floored.any():
        # Appendix 2: the turbine torque is imposed; the impeller torque follows from TR at idle
        tr = op.tr
        with np.errstate(divide="ignore", invalid="ignore"):
            tau_i_out = np.where(floored, np.where(tr != 0, tt / tr, 0.0), op.tau_i)
    if locked is not None:
        lk = op.regime == LOCKED
        wi = np.where(lk, wt, wi)
        tau_i_out = np.where(lk, tt, tau_i_out)
        tau_t_out = np.where(lk, tt, tau_t_out)
    out = OperatingPoints(op.regime, np.asarray(wi), wt, op.omega_s, op.Q, tau_i_out, tau_t_out,
                          tau_t_out - tau_i_out)
    return out, floored


def known_impeller(cv: ConverterPhysics, tau_i, omega_i, locked=None):
    """Exact mode 2: turbine speed and torque from impeller torque and speed.

    Parameters
    ----------
    tau_i, omega_i : array_like
        Impeller (engine) torque, N·m, and speed, rad/s (≥ 0).

    Returns
    -------
    (OperatingPoints, saturated) : where τ_i/ω_i² exceeds the stall value the converter cannot
    absorb the torque at that speed in steady state; ω_t = 0 (stall) is returned and flagged.
    """
    ti = np.atleast_1d(np.asarray(tau_i, dtype=float))
    wi = np.atleast_1d(np.asarray(omega_i, dtype=float))
    ti, wi = np.broadcast_arrays(ti, wi)
    tb = _tables(cv)
    n = ti.size
    wt = np.zeros(n)
    f = np.full(n, np.nan)
    pos_wi = wi > 0
    np.divide(ti, wi * wi, out=f, where=pos_wi)
    f0 = tb.f_i[0]
    saturated = pos_wi & (f > f0)
    # f decreasing in SR; bracket from the table
    j = np.searchsorted(-tb.f_i, -np.where(np.isfinite(f), f, 0.0), side="left")
    jj = np.clip(j, 1, tb.sr.size - 1)
    sr_lo = tb.sr[jj - 1]
    sr_hi = np.where(j >= tb.sr.size, np.inf, tb.sr[jj])
    solve = pos_wi & ~saturated
    idx = np.flatnonzero(solve)
    if idx.size:
        wi_s, ti_s = wi[idx], ti[idx]
        lo = sr_lo[idx] * wi_s
        hi = sr_hi[idx] * wi_s
        # beyond the table (extreme overrun): grow the bracket using τ_i ≈ f_inf ω_t² for ω_t >> ω_i
        far = ~np.isfinite(hi)
        hi = np.where(far, np.sqrt(np.abs(ti_s) / abs(tb.f_i_inf)) * 2.0 + 2.0 * wi_s, hi)
        x0 = 0.5 * (lo + hi)

        def fun(x, act):
            reg = cv.classify(wi_s[act], x)
            d = cv._state_and_derivs(reg, wi_s[act], x)
            # increasing function of x: the negative impeller-torque error
            return -(d["ti"] - ti_s[act]), -d["dti_dwt"]

        wt[idx] = _safeguarded_newton(fun, x0, lo.copy(), hi.copy())
    # engine stopped, turbine-driven: τ_i = f_inf ω_t² (τ_i ≤ 0)
    stopped = ~pos_wi
    wt = np.where(stopped, np.sqrt(np.maximum(-ti, 0.0) / abs(tb.f_i_inf)), wt)
    op = cv.known_speeds(wi, wt, locked=locked)
    tau_i_out = np.where(saturated, ti, op.tau_i)
    tau_t_out = np.where(saturated, op.tr * ti, op.tau_t)
    if locked is not None:
        lk = op.regime == LOCKED
        wt = np.where(lk, wi, wt)
        tau_i_out = np.where(lk, ti, tau_i_out)
        tau_t_out = np.where(lk, ti, tau_t_out)
    out = OperatingPoints(op.regime, wi, np.asarray(wt), op.omega_s, op.Q, tau_i_out, tau_t_out,
                          tau_t_out - tau_i_out)
    return out, saturated


__all__ = ["known_turbine", "known_impeller", "NO_FLOW"]
