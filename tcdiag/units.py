"""Unit conversions used across tcdiag: one definition each (SI inside, user units at the edges).

Constants are "SI per user unit" (``x_rpm * RPM`` is rad/s, ``w / RPM`` rpm), their inverses are
named ``A_TO_B``. The two speed helpers compute ``rpm·π/30`` and ``ω·30/π`` in that order, the
order of the inline conversions they replaced (so their outputs stayed byte-equal): ``x * RPM``
multiplies by the rounded π/30 and may differ from :func:`rpm_to_rad_s` in the last bit.
"""

import math

RPM = math.pi / 30.0          # rad/s per rpm
RAD_S_TO_RPM = 30.0 / math.pi  # rpm per rad/s
MPH = 0.44704                  # m/s per mph (exact)
KPH = 1.0 / 3.6                # m/s per km/h
M_S_TO_KPH = 3.6               # km/h per m/s (exact; 1 / KPH up to rounding)
KM_PER_MILE = 1.609344         # km per international mile (exact)
MILE_M = 1609.344              # m per mile
G = 9.80665                    # standard gravity, m/s²
S_PER_H = 3600.0               # s per hour
J_PER_WH = 3600.0              # J per Wh
WH_PER_KWH = 1000.0            # Wh per kWh
W_PER_KW = 1000.0              # W per kW
L_PER_GAL = 3.785411784        # litres per US gallon (exact)
NM_PER_LBFT = 0.3048 * 0.45359237 * G  # N·m per pound-force foot (international foot and pound)
C_TO_K = 273.15                # kelvin at 0 °C (exact)


def rpm_to_rad_s(rpm):
    """Rotational speed in rad/s of ``rpm`` (scalar or array), as ``rpm * π / 30``."""
    return rpm * math.pi / 30.0


def rad_s_to_rpm(w):
    """Rotational speed in rpm of ``w`` rad/s (scalar or array), as ``w * 30 / π``."""
    return w * 30.0 / math.pi


def wh(p_w, dt_s) -> float:
    """Energy in Wh of a power series p (W) over steps dt (s, scalar or per sample), NaN samples
    counting as zero."""
    import numpy as np

    return float(np.nansum(np.asarray(p_w, float) * np.asarray(dt_s, float)) / J_PER_WH)
