"""Bundled drive cycles (ADVISOR 2003 data files, NREL; the WVU cycles from West Virginia University).

A drive cycle made from a capture's logged speed is the decoder's (:func:`tcdiag.decode.cycle_from_capture`):
this module sits on the vehicle model's floor and imports nothing of the CAN side."""

from __future__ import annotations

import io
from importlib import resources
from pathlib import Path

import pandas as pd

from .units import KM_PER_MILE, MPH


def cycle_names() -> list[str]:
    """Names of the bundled drive cycles."""
    root = resources.files("tcdiag.data").joinpath("cycles")
    return sorted(p.name[:-4] for p in root.iterdir() if p.name.endswith(".csv"))


def load_cycle(name_or_path: str) -> pd.DataFrame:
    """A drive cycle as ``time_s, speed_mph`` (bundled name or CSV path)."""
    if name_or_path in cycle_names():
        text = resources.files("tcdiag.data").joinpath("cycles", name_or_path + ".csv").read_text()
        df = pd.read_csv(io.StringIO(text))
    else:
        p = Path(name_or_path)
        if not p.exists():
            raise FileNotFoundError(f"unknown cycle {name_or_path!r}: not one of {', '.join(cycle_names())} nor a file")
        df = pd.read_csv(p)
    cols = {c.lower().strip(): c for c in df.columns}
    if "time_s" not in cols or not ({"speed_mph", "speed_kph", "speed_m_s"} & set(cols)):
        raise ValueError(f"{name_or_path}: a cycle CSV needs columns time_s and speed_mph (or speed_kph, speed_m_s)")
    t = df[cols["time_s"]].to_numpy(float)
    if "speed_mph" in cols:
        v = df[cols["speed_mph"]].to_numpy(float)
    elif "speed_kph" in cols:
        v = df[cols["speed_kph"]].to_numpy(float) / KM_PER_MILE
    else:
        v = df[cols["speed_m_s"]].to_numpy(float) / MPH
    return pd.DataFrame({"time_s": t, "speed_mph": v})
