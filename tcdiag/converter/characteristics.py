"""Characteristic curves and fast-versus-exact errors (seed Fig 3-5, 3-6, 3-9, 3-11, 3-14)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..units import rad_s_to_rpm, rpm_to_rad_s
from .models import get_model

SR_BANDS = ((0.0, 0.25), (0.25, 0.5), (0.5, 0.75), (0.75, 0.85), (0.85, 0.95), (0.95, 1.0), (1.0, 1.5), (1.5, 2.5))


def characteristic_curves(geometry=None, speeds_rpm=(800.0, 1200.0, 1600.0, 2000.0), sr_max=2.5, n=501,
                          models=("physics", "advisor-lookup")) -> pd.DataFrame:
    """TR, K-factor, Q, efficiency and loss against SR at several impeller speeds, per model."""
    sr = np.linspace(0.0, sr_max, n)
    rows = []
    for name in models:
        m = get_model(name, geometry)
        for rpm in speeds_rpm:
            wi = np.full(n, rpm_to_rad_s(rpm))
            op = m.known_speeds(wi, sr * wi)
            rows.append(pd.DataFrame(dict(
                model=name, impeller_rpm=rpm, sr=sr, regime=op.regime, tr=op.tr, q_m3_s=op.Q,
                tau_i_nm=op.tau_i, tau_t_nm=op.tau_t, k_factor=op.k_factor,
                k_factor_rpm_per_sqrt_nm=rad_s_to_rpm(op.k_factor),
                efficiency=op.efficiency, loss_w=op.loss,
            )))
    return pd.concat(rows, ignore_index=True)


def fast_vs_exact(geometry=None, fast="curvefit", omega_i=150.0, sr=None) -> pd.DataFrame:
    """Relative error of a fast model against the exact physics, per mode, across SR.

    The exact operating points come from the physics in known-speeds mode at a fixed impeller speed
    (the seed drives its validation the same way: "the impeller speed is fixed and the turbine speed
    is varied"); each mode is then fed the knowns of those points.
    """
    if sr is None:
        sr = np.concatenate([np.linspace(0.0, 0.99, 100), np.linspace(1.01, 2.5, 150)])
    ex = get_model("physics", geometry)
    fm = get_model(fast, geometry)
    wi = np.full(sr.size, float(omega_i))
    wt = sr * wi
    op = ex.known_speeds(wi, wt)

    def rel(a, b):
        # relative error; where the exact value is 0 (SR = 0: ω_t = 0) relative to the column's
        # scale instead, so a NaN here is always a model that gave no answer, never 0/0
        scale = max(float(np.nanmax(np.abs(b))), 1e-9)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(np.abs(b) > 1e-9 * scale, (a - b) / np.maximum(np.abs(b), 1e-300), (a - b) / scale)

    kt = fm.known_turbine(op.tau_t, wt, idle_floor=False)
    ki = fm.known_impeller(op.tau_i, wi)
    ks = fm.known_speeds(wi, wt)
    return pd.DataFrame(dict(
        sr=sr, regime=op.regime,
        known_turbine_omega_i=rel(kt.omega_i, wi), known_turbine_tau_i=rel(kt.tau_i, op.tau_i),
        known_impeller_omega_t=rel(ki.omega_t, wt), known_impeller_tau_t=rel(ki.tau_t, op.tau_t),
        known_speeds_tau_i=rel(ks.tau_i, op.tau_i), known_speeds_tau_t=rel(ks.tau_t, op.tau_t),
    ))


def error_bands(df: pd.DataFrame, bands=SR_BANDS) -> pd.DataFrame:
    """Maximum absolute relative error of each column per SR band. A NaN result (a mode that gave no
    answer at some point) stays NaN in its band: it is a failure, not hidden by a nan-aware max."""
    cols = [c for c in df.columns if c not in ("sr", "regime")]
    out = []
    for lo, hi in bands:
        m = (df.sr >= lo) & (df.sr < hi) if hi < 2.5 else (df.sr >= lo) & (df.sr <= hi)
        row = {"sr_band": f"{lo:.2f}-{hi:.2f}"}
        for c in cols:
            v = np.abs(df.loc[m, c].to_numpy())
            row[c] = float(np.max(v)) if v.size else np.nan
        out.append(row)
    return pd.DataFrame(out)
