"""Parameters of plant B: the production unit (a bus, a few % off nominal), the effects, ambient.

Every number here is stated with its source or reason in ``docs/plantb.md``. SI units inside
unless the name says otherwise.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

# ---------------------------------------------------------------------------------------------
# Effects: name -> {param: (default, low, high, unit)}; an empty dict is a switch.
EFFECTS: dict[str, dict[str, tuple]] = {
    "converter_overrun": {},
    "engine_braking": {"retarder_spin_nm": (15.0, 5.0, 30.0, "N.m at the output shaft")},
    "accessory_load": {"kw": (3.0, 1.5, 6.0, "kW")},
    "regen_limit": {"kw": (25.0, 15.0, 40.0, "kW")},
    "rolling_resistance": {"crr": (0.012, 0.0105, 0.015, "")},
    "payload_mass": {"kg": (3000.0, 1800.0, 4500.0, "kg")},
    "battery_resistance": {"factor": (2.0, 1.6, 3.0, "x")},
    "final_drive": {"ratio": (5.57, 4.1, 5.9, "")},
    "aero_drag": {"cda_m2": (7.0, 6.0, 8.0, "m^2")},
    "motor_degradation": {"loss_factor": (2.0, 1.5, 3.0, "x losses")},
    "road_grade": {"amplitude_pct": (4.0, 2.0, 6.0, "%")},
    "brake_drag": {"force_n": (700.0, 300.0, 1200.0, "N")},
    "hvac_ambient": {"ambient_c": (34.0, 28.0, 40.0, "degC")},
    "clutch_slip": {"slip_pct": (3.0, 1.5, 5.0, "%")},
}


def draw_effect_params(rng: np.random.Generator, name: str) -> dict:
    """Parameters of effect ``name`` drawn uniformly in their (low, high) ranges ({} for a switch)."""
    if name not in EFFECTS:
        raise ValueError(f"unknown effect {name!r}; known effects: {', '.join(EFFECTS)}")
    return {p: float(rng.uniform(lo, hi)) for p, (_d, lo, hi, _u) in EFFECTS[name].items()}


def resolve_effects(effects: dict | None) -> dict:
    """Effects with every parameter filled from its default; ValueError (one line) on unknown names
    or parameters. Accepts a list/tuple of names as a shorthand for defaults."""
    if effects is None:
        return {}
    if isinstance(effects, (list, tuple, set)):
        effects = {n: {} for n in effects}
    if not isinstance(effects, dict):
        raise ValueError(f"effects must be a dict name -> params; known effects: {', '.join(EFFECTS)}")
    out = {}
    for name, params in effects.items():
        if name not in EFFECTS:
            raise ValueError(f"unknown effect {name!r}; known effects: {', '.join(EFFECTS)}")
        spec = EFFECTS[name]
        params = {} if params in (None, True) else params
        if not isinstance(params, dict):
            raise ValueError(f"effect {name!r} takes a dict of parameters ({', '.join(spec) or 'none'})")
        for p in params:
            if p not in spec:
                raise ValueError(f"effect {name!r} has no parameter {p!r}; known: {', '.join(spec) or 'none (a switch)'}")
        full = {}
        for p, (d, _lo, _hi, _u) in spec.items():
            v = params.get(p, d)
            try:
                v = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"effect {name!r} parameter {p!r} must be a number, got {v!r}") from None
            if not math.isfinite(v) or v < 0:
                raise ValueError(f"effect {name!r} parameter {p!r} must be a finite number >= 0, got {v!r}")
            full[p] = v
        out[name] = full
    return out


def ambient_at_hour(peak_c: float, hour: float) -> float:
    """Ambient temperature (degC) at local ``hour`` on a day peaking at ``peak_c``: a diurnal
    cosine with its minimum (peak - 10 K) at 06:00 near sunrise and its maximum at 15:00 (a rising
    half-cosine over 9 h and a falling one over the other 15 h)."""
    swing = 10.0
    h = float(hour) % 24.0
    if 6.0 <= h <= 15.0:
        return peak_c - swing * 0.5 * (1.0 + math.cos(math.pi * (h - 6.0) / 9.0))
    u = ((h - 15.0) % 24.0) / 15.0
    return peak_c - swing * 0.5 * (1.0 - math.cos(math.pi * u))


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Unit:
    """One production bus. Nominal values describe the IC Bus PHEV of the study; a drawn unit
    scatters each by a few % (tolerances, wear, build options). Units: SI unless named."""

    # vehicle
    mass_kg: float = 12000.0            # laden type C bus (10.9 t curb + ~40 pupils + driver)
    crr: float = 0.0080                 # tyre rolling resistance coefficient at ~40 km/h
    cd: float = 0.65
    frontal_area_m2: float = 7.5
    wheel_radius_m: float = 0.500       # true rolling radius (worn tyres differ from the ECU's)
    speedo_radius_m: float = 0.500      # radius the ECUs assume for wheel-based speed
    final_drive: float = 4.88
    wheel_inertia_kgm2: float = 60.0    # 6 wheels + tyres + hubs + brake drums
    driveline_inertia_kgm2: float = 0.75  # motor rotor + output shaft + prop shaft
    # engine (7.6 L I6 diesel)
    displacement_m3: float = 7.6e-3
    idle_rpm: float = 700.0
    engine_inertia_kgm2: float = 2.3    # crank + flywheel + converter impeller and its fluid
    fmep_scale: float = 1.0             # friction mean effective pressure factor (unit scatter)
    engine_acc_w: float = 900.0     # engine-driven fan (clutch off), small alternator, steering pump
    ref_torque_nm: float = 1100.0       # J1939 engine reference torque (EC1)
    # converter / transmission
    k_scale: float = 1.0                # converter capacity factor (torque at given speeds)
    gear_ratios: tuple = (3.10, 1.81, 1.41, 1.00, 0.71)
    gear_loss_scale: float = 1.0
    shift_time_s: float = 0.85
    # motor / inverter (Enova 120 kW peak, 80 kW continuous, induction)
    motor_tmax_nm: float = 800.0
    motor_pmax_w: float = 120e3
    motor_pcont_w: float = 80e3
    motor_reduction: float = 1.0
    motor_loss_scale: float = 1.0
    # battery (NMC, 90s, ~105 Ah)
    cells_series: int = 90
    cell_ah: float = 105.0
    r0_cell_ohm: float = 0.85e-3
    soc0: float = 0.90
    bms_current_gain: float = 1.004     # BMS shunt gain error (coulomb counter drifts)
    bms_current_offset_a: float = 0.25
    bms_soc0_err: float = 0.005
    # standby loads on the pack
    dcdc_w: float = 1100.0
    pumps_w: float = 350.0
    blower_w: float = 400.0
    compressor_w: float = 3200.0        # electric air compressor while it runs
    # controls
    regen_kw: float = 60.0              # regen power limit at the pack (clean)
    regen_fade_hi_kph: float = 12.0
    regen_fade_lo_kph: float = 4.0
    # CAN
    has_erc1: bool = True               # some units lack a retarder controller (no ERC1)
    serial: str = "nominal"

    def as_dict(self) -> dict:
        d = asdict(self)
        d["gear_ratios"] = list(self.gear_ratios)
        return d


_SCATTER = {  # relative 1-sigma scatter of a production unit
    "mass_kg": 0.03, "crr": 0.05, "cd": 0.03, "frontal_area_m2": 0.01, "wheel_radius_m": 0.012,
    "wheel_inertia_kgm2": 0.05, "driveline_inertia_kgm2": 0.05, "idle_rpm": 0.015,
    "engine_inertia_kgm2": 0.05, "fmep_scale": 0.06, "engine_acc_w": 0.10, "k_scale": 0.025,
    "gear_loss_scale": 0.08, "shift_time_s": 0.10, "motor_loss_scale": 0.05, "cell_ah": 0.02,
    "r0_cell_ohm": 0.07, "dcdc_w": 0.12, "pumps_w": 0.10, "blower_w": 0.10, "compressor_w": 0.06,
    "regen_kw": 0.03,
}


def nominal_unit() -> Unit:
    """The nominal bus (every parameter at its design value)."""
    return Unit()


def draw_unit(rng: np.random.Generator) -> Unit:
    """A production unit: every parameter a few % off nominal (normal scatter, clipped at 2.5 sigma)."""
    base = Unit()
    kw = {}
    for f in fields(Unit):
        if f.name in _SCATTER:
            z = float(np.clip(rng.standard_normal(), -2.5, 2.5))
            kw[f.name] = getattr(base, f.name) * (1.0 + _SCATTER[f.name] * z)
    kw["soc0"] = float(rng.uniform(0.80, 0.95))
    kw["bms_current_gain"] = 1.0 + float(rng.normal(0.0, 0.004))
    kw["bms_current_offset_a"] = float(rng.normal(0.0, 0.3))
    kw["bms_soc0_err"] = float(rng.normal(0.0, 0.008))
    kw["has_erc1"] = bool(rng.uniform() > 0.3)
    kw["serial"] = f"PB{int(rng.integers(100000, 999999))}"
    return replace(base, **kw)
