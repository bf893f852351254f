"""Allison TC-210 torque converter for plant B, from the seed's published curve fits.

Sign convention: ``tau_i`` is the torque the converter takes from the engine (impeller), ``tau_t``
the torque it delivers to the turbine shaft. Driving: both > 0. Overrun (turbine faster than
impeller, SR > 1): both < 0, the turbine drives the impeller. Slip loss = tau_i*w_i - tau_t*w_t >= 0.

Drive (seed Table 3-3, Appendix 2 interpretation, converter-model.md errata): the K-fits are of
*turbine* torque over impeller speed squared, tau_t / w_i^2 = k_a SR^2 + k_b SR + k_c:
  regime 1 (SR < cp = 0.93): K1 = (-0.0068, -0.0048, 0.0148), TR = -0.5017 SR^2 - 0.6634 SR + 2.0546,
  regime 2 (cp <= SR < 1):   K2 = (-0.1631, 0.2715, -0.1070), TR = 1.
The printed fits do not meet exactly at cp nor vanish at SR = 1 (physics: no slip, no torque); plant
B adds linear corrections so the curve is continuous at cp and passes through zero at SR = 1.

Overrun, two forms:
  * real (effect ``converter_overrun``): the seed's regime-3 fit K3 = (-0.0064, -0.0054, 0.0094),
    TR = 1, blended to zero over SR 1..1.1 (the raw fit gives -0.0024 w_i^2 at SR = 1);
  * clean (ADVISOR TX_AUTO4 coast table): |tau| = (w_i / K_coast(SR))^2 with K_coast from the
    JSON's -80 N.m coast line, turbine torque / impeller torque = 1/0.987; held at the table's end
    values beyond its SR range (1.045..1.109) and ramped linearly to zero torque between SR = 1 and
    the table's first point. At idle this transmits under ~20 N.m.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

CP = 0.93
K1 = (-0.0068, -0.0048, 0.0148)
K2 = (-0.1631, 0.2715, -0.1070)
K3 = (-0.0064, -0.0054, 0.0094)
TRF = (-0.5017, -0.6634, 2.0546)


def _poly(k, s):
    return (k[0] * s + k[1]) * s + k[2]


_K1_CP = _poly(K1, CP)
_K2_CP = _poly(K2, CP)
_K2_1 = _poly(K2, 1.0)
_K3_1 = _poly(K3, 1.0)


def _coast_table():
    p = Path(__file__).resolve().parent.parent / "data" / "advisor_tx_auto4_torque_converter.json"
    d = json.loads(p.read_text())
    c = d["coast"]
    w_out = np.asarray(c["output_speed_rpm_at_minus80Nm_output_torque"], float) * math.pi / 30.0
    t_out = 80.0
    p_hp = w_out * t_out / 745.7
    sr = 1.0 + 2.0 / p_hp
    w_in = w_out / sr
    k = w_in / math.sqrt(t_out)
    order = np.argsort(sr)
    return sr[order], k[order], float(c["torque_ratio"])


COAST_SR, COAST_K, COAST_TR = _coast_table()
_CSR = [float(x) for x in COAST_SR]
_CK = [float(x) for x in COAST_K]


def coast_k(sr: float) -> float:
    """ADVISOR's coast K-factor at speed ratio ``sr`` (held at the table ends)."""
    if sr <= _CSR[0]:
        return _CK[0]
    if sr >= _CSR[-1]:
        return _CK[-1]
    for j in range(1, len(_CSR)):
        if sr <= _CSR[j]:
            f = (sr - _CSR[j - 1]) / (_CSR[j] - _CSR[j - 1])
            return _CK[j - 1] + f * (_CK[j] - _CK[j - 1])
    return _CK[-1]


def torques(w_i: float, w_t: float, real_overrun: bool, k_scale: float = 1.0):
    """(tau_i, tau_t, regime) of the converter at impeller speed ``w_i`` and turbine speed ``w_t``
    (rad/s). Regime 1, 2 (drive), 3 (overrun)."""
    wi = w_i if w_i > 1.0 else 1.0
    sr = w_t / wi
    wi2 = wi * wi * k_scale
    if sr < CP:
        tt = wi2 * _poly(K1, sr)
        tr = _poly(TRF, sr)
        return tt / tr, tt, 1
    if sr < 1.0:
        u = (sr - CP) / (1.0 - CP)
        f = _poly(K2, sr) + (_K1_CP - _K2_CP) * (1.0 - u) - _K2_1 * u
        tt = wi2 * f
        return tt, tt, 2
    if real_overrun:
        f = _poly(K3, sr) - _K3_1 * max(0.0, 1.0 - (sr - 1.0) / 0.1)
        tt = wi2 * f
        return tt, tt, 3
    # ADVISOR coast table
    k = coast_k(sr)
    mag = (wi / k) ** 2 * k_scale
    if sr < _CSR[0]:
        mag *= (sr - 1.0) / (_CSR[0] - 1.0)
    tt = -mag
    return tt / COAST_TR, tt, 3
