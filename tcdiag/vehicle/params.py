"""Vehicle parameters: a TOML preset loaded into frozen dataclasses."""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from ..errors import TcdiagError


class VehicleConfigError(TcdiagError, ValueError):
    """A vehicle preset is incomplete or out of range."""


@dataclass(frozen=True)
class Body:
    """Mass (kg), inertia factor, rolling resistance C_rr, drag area C_dA (m²), air density (kg/m³),
    wheel radius (m), grade (%)."""
    mass_kg: float
    inertia_factor: float
    crr: float
    cda_m2: float
    air_density_kg_m3: float
    wheel_radius_m: float
    grade_pct: float = 0.0


@dataclass(frozen=True)
class Driveline:
    """Final drive ratio and efficiency, gear ratios and efficiency, shift speeds (mph), shift time
    (s), lockup rules."""
    final_drive: float
    final_drive_efficiency: float
    gear_ratios: tuple
    gear_efficiency: float
    upshift_mph: tuple
    downshift_mph: tuple
    shift_time_s: float
    lockup_min_gear: int
    lockup_min_mph: float
    lockup_when_motor_drives: bool = True
    idle_in_gear_at_stop: bool = True
    converter_capacity_factor: float = 1.0  # the drive converter's torques at given speeds × this (a K-factor / √this)


@dataclass(frozen=True)
class Engine:
    """Idle (rpm), reference torque (N·m), full-load curve (rpm, N·m), friction a + b·rpm (N·m),
    Willans efficiency, fuel LHV (J/kg) and density (kg/L)."""
    idle_rpm: float
    reference_torque_nm: float
    max_torque_rpm: tuple
    max_torque_nm: tuple
    friction_a_nm: float
    friction_b_nm_per_rpm: float
    willans_efficiency: float
    fuel_lhv_j_kg: float
    fuel_density_kg_l: float


@dataclass(frozen=True)
class Motor:
    """Continuous and peak power (kW), maximum torque (N·m), reduction to the output shaft, losses:
    fixed (W), copper (W/N·m²), iron (W per rad/s) and linear in torque (W/N·m: an inverter's
    conduction and switching losses, which grow with the phase current, i.e. with the torque)."""
    continuous_kw: float
    peak_kw: float
    max_torque_nm: float
    reduction: float
    loss_fixed_w: float
    loss_copper_w_per_nm2: float
    loss_iron_w_per_rad_s: float
    loss_linear_w_per_nm: float = 0.0


@dataclass(frozen=True)
class Battery:
    """Capacity (kWh), open-circuit voltage at 0 and 100 % SOC (V), internal resistance (Ω) at
    ``resistance_ref_c``, initial SOC (0-1). Where a run is given the pack's logged temperature
    (``simulate_trace(battery_temp_c=...)``) the resistance follows it by Arrhenius's law,
    R(T) = R · exp(B (1/T − 1/T_ref)), with ``resistance_temp_k`` = B = E_a/R_gas; elsewhere it is
    ``resistance_ohm``. B = 3,000 K is E_a ≈ 25 kJ/mol, within the 20-35 kJ/mol published Arrhenius
    fits of Li-ion cells' DC (pulse) resistance report: the resistance about doubles from 25 to 5 °C
    and falls by a third from 25 to 40 °C.

    ``polarization_share`` of that resistance sits in one RC branch of time constant
    ``polarization_tau_s`` (the Thevenin equivalent circuit: an ohmic R₀ = (1 − s)·R in series with
    R₁ = s·R ∥ C₁, τ = R₁C₁): a step of current sags the voltage by R₀·I at once and by R·I only once
    the branch has charged, the diffusion and charge-transfer polarization of a cell. 0 (the preset)
    is the plain resistance; the temperature and ageing (the ``battery_resistance`` effect) scale R,
    so both parts. τ = 40 s lies within the tens of seconds published one-RC fits of Li-ion cells
    report, and where both independent plants' clean buses read it (30-60 s; docs/gap.md,
    fourteenth session)."""
    capacity_kwh: float
    ocv_empty_v: float
    ocv_full_v: float
    resistance_ohm: float
    soc_initial: float
    resistance_temp_k: float = 3000.0
    resistance_ref_c: float = 25.0
    polarization_share: float = 0.0
    polarization_tau_s: float = 40.0


@dataclass(frozen=True)
class Control:
    """Energy management. ``strategy``: ``charge_depleting`` (the motor takes the demand up to its
    continuous rating, the engine what remains) or ``advisor_parallel`` (ADVISOR's parallel
    electric-assist strategy, its ``cs_*`` parameters below with ADVISOR's PTC_PAR_AUTO defaults;
    docs/vehicle-model.md). ``acc_mech_kw``: accessories driven by the engine (ADVISOR ``acc_mech_pwr``).
    ``hvac_w_per_k``: an air conditioner's electric draw per kelvin of logged ambient temperature above
    ``hvac_setpoint_c`` (the cooling load through the body and the fresh air grows with that difference;
    the compressor's power with the load); 0 without an HVAC load, and off where no ambient is logged."""

    regen_max_kw: float
    regen_min_mph: float
    accessory_kw: float
    strategy: str = "charge_depleting"
    cs_hi_soc: float = 0.7
    cs_lo_soc: float = 0.6
    cs_electric_launch_spd_lo_m_s: float = 0.0
    cs_electric_launch_spd_hi_m_s: float = 0.0
    cs_off_trq_frac: float = 0.0
    cs_min_trq_frac: float = 0.4
    cs_charge_trq_nm: float = 0.0
    cs_charge_deplete: bool = False
    acc_mech_kw: float = 0.0
    hvac_w_per_k: float = 0.0
    hvac_setpoint_c: float = 22.0


@dataclass(frozen=True)
class Vehicle:
    """A vehicle preset: body, driveline, engine, motor, battery, control (see each section)."""
    name: str
    body: Body
    driveline: Driveline
    engine: Engine
    motor: Motor
    battery: Battery
    control: Control
    description: str = field(default="", compare=False)

    @property
    def district_calibrated(self) -> bool:
        """Written by ``tcdiag gap calibrate`` on a district's clean buses (its description says so):
        the type's own values, not a preset's."""
        return "(tcdiag gap calibrate)" in (self.description or "")

    def replace(self, section: str, **kw) -> "Vehicle":
        """A copy with fields of one section replaced: ``veh.replace('body', mass_kg=13000)``."""
        return dataclasses.replace(self, **{section: dataclasses.replace(getattr(self, section), **kw)})

    def as_dict(self) -> dict:
        """The preset as nested dicts (TOML-shaped)."""
        return dataclasses.asdict(self)


_SECTIONS = {"body": Body, "driveline": Driveline, "engine": Engine, "motor": Motor, "battery": Battery, "control": Control}


def vehicle_from_dict(d: dict, source: str = "<dict>") -> Vehicle:
    """A Vehicle from a parsed TOML dict; incomplete or out-of-range values are errors naming the
    section and key."""
    kw = {}
    for name, cls in _SECTIONS.items():
        if name not in d:
            raise VehicleConfigError(f"{source}: missing section [{name}]")
        sec = dict(d[name])
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = set(sec) - fields
        if unknown:
            raise VehicleConfigError(f"{source}: [{name}] has unknown keys {sorted(unknown)}")
        missing = {f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING} - set(sec)
        if missing:
            raise VehicleConfigError(f"{source}: [{name}] is missing {sorted(missing)}")
        for k, v in sec.items():
            if isinstance(v, list):
                sec[k] = tuple(float(x) for x in v)
        kw[name] = cls(**sec)
    v = Vehicle(name=str(d.get("name", "custom")), description=str(d.get("description", "")), **kw)
    _validate(v, source)
    return v


def _validate(v: Vehicle, source: str) -> None:
    pos = [("body", "mass_kg"), ("body", "wheel_radius_m"), ("body", "cda_m2"), ("driveline", "final_drive"),
           ("engine", "idle_rpm"), ("motor", "peak_kw"), ("motor", "max_torque_nm"), ("battery", "capacity_kwh"),
           ("battery", "resistance_ohm"), ("battery", "polarization_tau_s")]
    for sec, name in pos:
        x = getattr(getattr(v, sec), name)
        if not (x > 0):
            raise VehicleConfigError(f"{source}: [{sec}] {name} must be > 0, got {x!r}")
    for sec, name in (("driveline", "final_drive_efficiency"), ("driveline", "gear_efficiency"), ("engine", "willans_efficiency")):
        x = getattr(getattr(v, sec), name)
        if not (0 < x <= 1):
            raise VehicleConfigError(f"{source}: [{sec}] {name} must be in (0, 1], got {x!r}")
    if not (0 <= v.battery.polarization_share <= 0.9):
        raise VehicleConfigError(f"{source}: [battery] polarization_share must be in [0, 0.9] (the share of the "
                                 f"resistance in the RC branch), got {v.battery.polarization_share!r}")
    if v.control.strategy not in ("charge_depleting", "advisor_parallel"):
        raise VehicleConfigError(f"{source}: [control] strategy must be charge_depleting or advisor_parallel, got {v.control.strategy!r}")
    if not (0 <= v.control.cs_lo_soc < v.control.cs_hi_soc <= 1):
        raise VehicleConfigError(f"{source}: [control] needs 0 <= cs_lo_soc < cs_hi_soc <= 1")
    d = v.driveline
    if len(d.upshift_mph) != len(d.gear_ratios) - 1 or len(d.downshift_mph) != len(d.gear_ratios) - 1:
        raise VehicleConfigError(f"{source}: [driveline] needs one up- and one downshift speed per gear change")
    if any(dn >= up for dn, up in zip(d.downshift_mph, d.upshift_mph)):
        raise VehicleConfigError(f"{source}: [driveline] each downshift speed must lie below its upshift speed")


def load_vehicle(name_or_path: str | Path | None = None) -> Vehicle:
    """A vehicle preset by name (default ``ic_bus_phev``) or a TOML file."""
    s = str(name_or_path or "ic_bus_phev")
    root = resources.files("tcdiag.data").joinpath("vehicles")
    presets = {p.name[:-5]: p for p in root.iterdir() if p.name.endswith(".toml")}
    if s in presets:
        return vehicle_from_dict(tomllib.loads(presets[s].read_text()), source=f"preset {s}")
    p = Path(s)
    if not p.exists():
        raise VehicleConfigError(f"unknown vehicle {s!r}: not a preset ({', '.join(sorted(presets))}) nor a file")
    try:
        d = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise VehicleConfigError(f"{p}: not valid TOML: {e}") from None
    return vehicle_from_dict(d, source=str(p))
