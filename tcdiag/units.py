"""Unit conversions used across tcdiag: one definition each (SI inside, user units at the edges)."""

import math

RPM = math.pi / 30.0          # rad/s per rpm
RAD_S_TO_RPM = 30.0 / math.pi  # rpm per rad/s
MPH = 0.44704                  # m/s per mph (exact)
KPH = 1.0 / 3.6                # m/s per km/h
KM_PER_MILE = 1.609344         # km per international mile (exact)
MILE_M = 1609.344              # m per mile
G = 9.80665                    # standard gravity, m/s²
J_PER_WH = 3600.0              # J per Wh
L_PER_GAL = 3.785411784        # litres per US gallon (exact)


def wh(p_w, dt_s) -> float:
    """Energy in Wh of a power series p (W) over steps dt (s), NaN samples counting as zero."""
    import numpy as np

    return float(np.nansum(np.asarray(p_w, float) * dt_s) / J_PER_WH)
