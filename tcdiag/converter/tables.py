"""Converter results as data: the seed's curve-fit coefficients beside the ones fitted here, and one
operating point solved in any mode (what `tcdiag converter solve` prints)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..units import rad_s_to_rpm
from . import curvefit as CF
from .geometry import load_geometry
from .models import solve
from .physics import REGIME_NAMES


def coefficient_comparison(geometry=None) -> pd.DataFrame:
    """Regenerated coefficients beside the seed's published ones (Tables 3-3, 3-4, 3-5)."""
    geom = load_geometry(geometry)
    regen = pd.DataFrame(CF.generate(geom).table())
    pub = pd.DataFrame(CF.SEED.table())
    df = regen.merge(pub, on=["family", "label", "regime"], suffixes=("_regen", "_pub"))
    out = pd.DataFrame({
        "family": df.family, "label": df.label, "regime": df.regime,
        "regenerated_a": df.a_regen, "published_a": df.a_pub,
        "regenerated_b": df.b_regen, "published_b": df.b_pub,
        "regenerated_c": df.c_regen, "published_c": df.c_pub,
        "regenerated_r2": df.r2_regen, "published_r2": df.r2_pub,
    })
    # the flow fits are stored per unit impeller speed; show the published ones at their 1800 rpm
    flow = out.family == "flow"
    w = CF.SEED_Q_REFERENCE_SPEED
    for col in ("regenerated_a", "published_a", "regenerated_b", "published_b", "regenerated_c", "published_c"):
        out.loc[flow, col] = out.loc[flow, col] * w
    out.loc[flow, "label"] = "known speeds Q at 1800 rpm (m³/s)"
    return out


def solve_point(mode: str, model: str, geometry, knowns: dict, idle_floor: bool = True) -> dict:
    """`tcdiag converter solve`: one operating point in the given mode as a dict (rad/s, N·m, W)."""
    op = solve(mode, model=model, geometry=geometry, idle_floor=idle_floor, **knowns)
    d = op.as_dict()
    row = {k: (float(v[0]) if np.ndim(v) else float(v)) for k, v in d.items()}
    row["regime"] = int(row["regime"])
    row["regime_name"] = REGIME_NAMES[row["regime"]]
    row["omega_i_rpm"] = rad_s_to_rpm(row["omega_i"])
    row["omega_t_rpm"] = rad_s_to_rpm(row["omega_t"])
    row["omega_s_rpm"] = rad_s_to_rpm(row["omega_s"])
    row["mode"] = mode
    row["model"] = model
    return row
