"""ADVISOR's lookup-table torque converter (TX_AUTO4.m), behind the same interface as the physics.

Drive side (SR ≤ 1): TR(SR) and the K-factor K(SR) = ω_i/√τ_i, tabulated as the input speed at
100 N·m input torque. Coast side (SR > 1): a table of output speeds at −80 N·m output torque, from
which SR_coast = 1 + 2/|P_out,hp| and K_coast = ω_i/√|τ_t| follow (the formulas restated in the JSON),
with TR_coast = 1/0.987.

Outside its tables the lookup is extended by holding the end values (np.interp's rule): the coast
table covers SR 1.04–1.11 only. That choice is itself a model of overrun, and a weak one: at idle it
transmits under 20 N·m however far the turbine overruns (see docs/converter-model.md).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from importlib import resources

import numpy as np

from ..units import RPM
from .physics import LOCKED, NO_FLOW, REGIME_1, REGIME_2, REGIME_3, OperatingPoints



@dataclass(frozen=True)
class LookupTables:
    """ADVISOR's lookup converter (TX_AUTO4): speed ratio points with torque ratio and K-factor
    (rpm/√N·m)."""
    sr: np.ndarray
    tr: np.ndarray
    k: np.ndarray  # rad/s/√(N·m)
    coast_sr: np.ndarray
    coast_k: np.ndarray
    coast_tr: float
    source: str


def load_advisor(path=None) -> LookupTables:
    """The ADVISOR TX_AUTO4 torque-converter tables bundled with tcdiag."""
    if path is None:
        text = resources.files("tcdiag.data").joinpath("advisor_tx_auto4_torque_converter.json").read_text()
    else:
        text = open(path).read()
    d = json.loads(text)
    dr = d["drive"]
    sr = np.asarray(dr["speed_ratio"], dtype=float)
    tr = np.asarray(dr["torque_ratio"], dtype=float)
    k = np.asarray(dr["input_speed_rpm_at_100Nm_input_torque"], dtype=float) * RPM / math.sqrt(100.0)
    co = d["coast"]
    w_out = np.asarray(co["output_speed_rpm_at_minus80Nm_output_torque"], dtype=float) * RPM
    p_hp = w_out * (-80.0) / 745.7
    sr_c = 1.0 - 2.0 / p_hp
    w_in = w_out / sr_c
    k_c = w_in / math.sqrt(80.0)
    order = np.argsort(sr_c)
    if not np.all(np.diff(k_c[order]) < 0):
        raise ValueError("ADVISOR coast table: K_coast must fall as SR_coast rises")
    return LookupTables(sr, tr, k, sr_c[order], k_c[order], float(co["torque_ratio"]), d.get("source", ""))


class AdvisorLookup:
    """The ADVISOR lookup converter with the physics model's methods."""

    name = "advisor-lookup"

    def __init__(self, tables: LookupTables | None = None, idle_speed: float = 700.0 * RPM):
        self.t = tables or load_advisor()
        self.idle_speed = idle_speed
        # TR reaches 1 at the table's coupling point
        self.coupling_point = float(self.t.sr[np.argmax(self.t.tr <= 1.0)])
        # monotone K for inversion (the table dips by 1 rpm between SR 0 and 0.01)
        self._k_mono = np.maximum.accumulate(self.t.k)
        fine = np.linspace(0.0, 1.0, 20001)
        self._fine = fine
        with np.errstate(divide="ignore", over="ignore"):
            self._h = np.interp(fine, self.t.sr, self.t.tr) / (fine * np.interp(fine, self.t.sr, self.t.k)) ** 2

    # -- helpers -------------------------------------------------------------------------
    def _regime(self, sr):
        tr = np.interp(np.minimum(sr, 1.0), self.t.sr, self.t.tr)
        return np.where(sr > 1, REGIME_3, np.where(tr > 1.0, REGIME_1, REGIME_2)).astype(np.int8)

    def _drive(self, wi, sr):
        k = np.interp(sr, self.t.sr, self.t.k)
        tr = np.interp(sr, self.t.sr, self.t.tr)
        ti = (wi / k) ** 2
        return ti, tr * ti

    def _coast(self, wi, sr):
        kc = np.interp(sr, self.t.coast_sr, self.t.coast_k)
        tt = -((wi / kc) ** 2)
        return tt / self.t.coast_tr, tt

    def _pack(self, wi, wt, ti, tt, locked):
        with np.errstate(divide="ignore", invalid="ignore"):
            sr = np.where(wi > 0, wt / wi, np.where(wt > 0, np.inf, 0.0))
        reg = self._regime(sr)
        reg = np.where((wi == 0) & (wt == 0), NO_FLOW, reg).astype(np.int8)
        if locked is not None:
            reg = np.where(np.broadcast_to(np.asarray(locked, bool), reg.shape), LOCKED, reg).astype(np.int8)
        nan = np.full(wi.shape, np.nan)
        return OperatingPoints(reg, wi, wt, nan, nan.copy(), ti, tt, tt - ti)

    # -- modes ---------------------------------------------------------------------------
    def known_speeds(self, omega_i, omega_t, locked=None) -> OperatingPoints:
        """Torques (N·m) from impeller and turbine speeds (rad/s) by the tables: drive below SR 1, coast above."""
        wi = np.atleast_1d(np.asarray(omega_i, dtype=float))
        wt = np.atleast_1d(np.asarray(omega_t, dtype=float))
        wi, wt = np.broadcast_arrays(wi, wt)
        with np.errstate(divide="ignore", invalid="ignore"):
            sr = np.where(wi > 0, wt / wi, np.where(wt > 0, np.inf, 0.0))
        ti_d, tt_d = self._drive(wi, np.minimum(sr, 1.0))
        ti_c, tt_c = self._coast(wi, sr)
        over = sr > 1
        ti = np.where(over, ti_c, ti_d)
        tt = np.where(over, tt_c, tt_d)
        if locked is not None:
            lk = np.broadcast_to(np.asarray(locked, bool), ti.shape)
            ti = np.where(lk, np.nan, ti)
            tt = np.where(lk, np.nan, tt)
        return self._pack(wi, wt, ti, tt, locked)

    def known_turbine(self, tau_t, omega_t, idle_floor: bool = True, locked=None) -> OperatingPoints:
        """Impeller speed and torque from turbine torque (N·m) and speed (rad/s) by the table, idle
        floor optional."""
        tt = np.atleast_1d(np.asarray(tau_t, dtype=float))
        wt = np.atleast_1d(np.asarray(omega_t, dtype=float))
        tt, wt = np.broadcast_arrays(tt, wt)
        with np.errstate(divide="ignore", invalid="ignore"):
            h = np.where(wt > 0, tt / (wt * wt), np.inf)
        # drive: H(SR) = TR/(SR K)² = τ_t/ω_t², decreasing in SR
        sr_d = np.interp(-h, -self._h[1:], self._fine[1:])  # beyond the table: SR→0 or 1
        with np.errstate(divide="ignore", invalid="ignore"):
            wi_d = np.where(wt > 0, wt / np.maximum(sr_d, 1e-12), np.sqrt(np.maximum(tt, 0) / (self.t.tr[0] / self.t.k[0] ** 2)))
        # coast: ω_t/√|τ_t| = SR · K_coast(SR), increasing in SR
        srg = np.concatenate([np.linspace(1.0, self.t.coast_sr[-1], 200), np.geomspace(self.t.coast_sr[-1], 1e4, 400)[1:]])
        gk = srg * np.interp(srg, self.t.coast_sr, self.t.coast_k)
        with np.errstate(divide="ignore", invalid="ignore"):
            target = np.where(tt < 0, wt / np.sqrt(np.abs(tt)), 0.0)
        sr_c = np.interp(target, gk, srg)
        wi_c = wt / sr_c
        wi = np.where(tt > 0, wi_d, np.where(tt < 0, wi_c, wt))
        if idle_floor:
            wi = np.maximum(wi, self.idle_speed)
        with np.errstate(divide="ignore", invalid="ignore"):
            sr = np.where(wi > 0, wt / wi, 0.0)
        tr = np.where(sr > 1, self.t.coast_tr, np.interp(np.minimum(sr, 1.0), self.t.sr, self.t.tr))
        ti = tt / tr
        if locked is not None:
            lk = np.broadcast_to(np.asarray(locked, bool), ti.shape)
            wi = np.where(lk, wt, wi)
            ti = np.where(lk, tt, ti)
        return self._pack(wi, wt, ti, tt.astype(float), locked)

    def known_impeller(self, tau_i, omega_i, locked=None) -> OperatingPoints:
        """Turbine speed and torque from impeller torque (N·m) and speed (rad/s) by the table."""
        ti = np.atleast_1d(np.asarray(tau_i, dtype=float))
        wi = np.atleast_1d(np.asarray(omega_i, dtype=float))
        ti, wi = np.broadcast_arrays(ti, wi)
        with np.errstate(divide="ignore", invalid="ignore"):
            kt = np.where(ti != 0, wi / np.sqrt(np.abs(ti)), np.inf)
        sr_d = np.interp(kt, self._k_mono, self.t.sr)  # stall below K(0), SR 1 above K(1)
        tt_c = ti * self.t.coast_tr
        with np.errstate(divide="ignore", invalid="ignore"):
            kc = np.where(tt_c != 0, wi / np.sqrt(np.abs(tt_c)), np.inf)
        # K_coast decreases with SR: invert on the reversed table
        sr_c = np.interp(-kc, -self.t.coast_k, self.t.coast_sr)
        sr = np.where(ti > 0, sr_d, np.where(ti < 0, sr_c, 1.0))
        wt = sr * wi
        tr = np.where(sr > 1, self.t.coast_tr, np.interp(np.minimum(sr, 1.0), self.t.sr, self.t.tr))
        tt = tr * ti
        if locked is not None:
            lk = np.broadcast_to(np.asarray(locked, bool), ti.shape)
            wt = np.where(lk, wi, wt)
            tt = np.where(lk, ti, tt)
        return self._pack(wi, wt, ti, tt, locked)
