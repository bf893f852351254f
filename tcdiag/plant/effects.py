"""The effects (causes of a sim-to-real gap) the plant can switch on, with their parameters."""

from __future__ import annotations

import numpy as np

# name -> {param: (default, low, high, unit)}; an empty dict is a switch
EFFECTS: dict[str, dict] = {
    "converter_overrun": {},
    "engine_braking": {"retarder_spin_nm": (15.0, 5.0, 30.0, "N.m at the output shaft")},
    "accessory_load": {"kw": (3.0, 1.5, 6.0, "kW")},
    "regen_limit": {"kw": (25.0, 15.0, 40.0, "kW")},
    "rolling_resistance": {"crr": (0.012, 0.0105, 0.015, "")},
    "payload_mass": {"kg": (3000.0, 1800.0, 4500.0, "kg")},
    "battery_resistance": {"factor": (2.0, 1.6, 3.0, "x R0, R1")},
    "final_drive": {"ratio": (5.57, 4.1, 5.9, "")},
    "aero_drag": {"cda_m2": (7.0, 6.0, 8.0, "m^2")},
    "road_grade": {"amplitude_pct": (4.0, 2.0, 6.0, "%")},
    "motor_degradation": {"loss_factor": (2.0, 1.5, 3.0, "x losses")},
    "brake_drag": {"force_n": (700.0, 300.0, 1200.0, "N")},
    "hvac_ambient": {"ambient_c": (34.0, 28.0, 40.0, "degC")},
    "control_strategy": {},  # out-of-library: engine start-stop (neutral when off) and earlier engine assist
}


def resolve_effects(effects: dict | None) -> dict:
    """Effects with every parameter filled in (defaults), checked: unknown names or parameters are
    refused with one line naming the known ones."""
    out = {}
    for name, params in (effects or {}).items():
        if name not in EFFECTS:
            raise ValueError(f"unknown effect {name!r}; known: {', '.join(EFFECTS)}")
        spec = EFFECTS[name]
        params = dict(params or {})
        bad = set(params) - set(spec)
        if name == "control_strategy":
            bad -= {"start_stop", "assist_threshold"}
        if bad:
            raise ValueError(f"effect {name}: unknown parameter(s) {', '.join(sorted(bad))}; has {', '.join(spec) or 'none'}")
        full = {k: float(params.get(k, v[0])) for k, v in spec.items()}
        if name == "control_strategy":
            full["start_stop"] = bool(params.get("start_stop", True))
            full["assist_threshold"] = float(params.get("assist_threshold", 0.55))
        out[name] = full
    return out


def draw_effect_params(rng: np.random.Generator, name: str) -> dict:
    """Parameters of an effect drawn uniformly in its realistic range."""
    return {k: float(rng.uniform(lo, hi)) for k, (_d, lo, hi, _u) in EFFECTS[name].items()}


DIURNAL_SWING_C = 10.0  # a clear summer day's range of air temperature, minimum near sunrise, maximum mid-afternoon
PEAK_HOUR = 15.0


def ambient_at_hour(peak_c: float, hour: float, swing_c: float = DIURNAL_SWING_C) -> float:
    """The air temperature (°C) at a local ``hour`` of a day whose afternoon maximum is ``peak_c``:
    a cosine over the day, its minimum ``swing_c`` below the maximum, 12 h from it. A bus's morning
    trip (07:00) runs 7.5 °C cooler than its afternoon one (14:00) on a 10 °C day, which is why an HVAC
    load that follows the ambient temperature is not the same load on both."""
    return float(peak_c - swing_c * (1.0 - np.cos(2.0 * np.pi * (hour - PEAK_HOUR) / 24.0)) / 2.0)
