"""A bus of its own: the spec sheet (tcdiag/data/vehicles/ic_bus_phev.toml, nominal values only) and
unit-to-unit variation, drawn as real units vary (tolerances from production spread, not effects)."""

from __future__ import annotations

import tomllib
from dataclasses import asdict, dataclass, fields
from importlib import resources

import numpy as np


def spec_sheet() -> dict:
    """The bus's spec sheet: nominal mass, ratios, ratings (the TOML's loss forms are not used)."""
    txt = resources.files("tcdiag.data").joinpath("vehicles", "ic_bus_phev.toml").read_text()
    return tomllib.loads(txt)


@dataclass
class Unit:
    """Every parameter of one bus. Units in the names; see docs/plant.md for each source."""
    name: str = "nominal"
    # body and road load
    mass_kg: float = 12000.0           # laden type C school bus (spec sheet)
    crr: float = 0.008                 # rolling resistance at the reference speed (spec sheet)
    crr_speed_rel_per_mps: float = 0.0075  # crr(v) = crr (1 + k (v - 10 m/s)): mild speed dependence (SAE J2452 form, linearized)
    cda_m2: float = 4.875              # Cd 0.65 x 7.5 m^2 (spec sheet)
    wheel_radius_m: float = 0.5        # 11R22.5 rolling radius
    j_wheels_kgm2: float = 66.0        # 6 x 11 kg m^2: 22.5 in steel wheel + tyre (~90 kg, r_g ~0.35 m)
    j_driveshaft_kgm2: float = 0.45    # propeller shaft + axle pinion, at the motor/output shaft
    j_motor_kgm2: float = 0.35         # Enova rotor
    j_turbine_kgm2: float = 0.16       # turbine + half fluid (ADVISOR 0.056 scaled to a bus converter) + input clutch drums
    j_engine_kgm2: float = 1.45        # 7.6 L crank, flywheel, impeller + half fluid
    # driveline
    final_drive: float = 4.88
    final_drive_eff: float = 0.97
    gear_ratios: tuple = (3.10, 1.81, 1.41, 1.00, 0.71)
    gear_eff: tuple = (0.955, 0.96, 0.965, 0.985, 0.965)  # planetary sets: direct drive best
    trans_spin_nm: float = 3.0         # transmission spin loss at the output (pump, churning), + per rad/s
    trans_spin_nm_per_rads: float = 0.012
    retarder_spin_nm: float = 0.0      # a disengaged retarder's drag (engine_braking effect)
    has_retarder: bool = False
    # shift schedule (mph at light pedal; heavier pedal delays upshifts), lockup
    upshift_mph: tuple = (8.0, 15.0, 24.0, 37.0)
    downshift_mph: tuple = (4.5, 11.0, 19.0, 31.0)
    shift_time_s: float = 0.65
    min_time_in_gear_s: float = 2.0
    lockup_on_mph: float = 26.0
    lockup_off_mph: float = 22.0
    lockup_min_gear: int = 3
    lockup_delay_s: float = 0.8
    # engine: 7.6 L I6 diesel, bore 116.6 x stroke 118.9 mm
    displacement_l: float = 7.6
    stroke_m: float = 0.1189
    idle_rpm: float = 700.0
    reference_torque_nm: float = 1100.0
    max_torque_rpm: tuple = (700.0, 1200.0, 1400.0, 2000.0, 2600.0)
    max_torque_nm: tuple = (500.0, 900.0, 950.0, 800.0, 590.0)
    governed_rpm: float = 2600.0
    fmep_a_bar: float = 0.50           # Chen-Flynn: a + b p_max + c S_p + d S_p^2
    fmep_b: float = 0.005
    fmep_c_bar_s_m: float = 0.09
    fmep_d_bar_s2_m2: float = 0.0009
    pmep_bar: float = 0.22             # pumping at idle, grows with speed
    engine_acc_nm: float = 8.0         # engine-driven accessories (alternator, fan clutch off, steering pump)
    friction_scale: float = 1.0
    fuel_lhv_j_kg: float = 42.8e6
    # motor/inverter (Enova 80 kW continuous / 120 kW peak)
    motor_cont_kw: float = 80.0
    motor_peak_kw: float = 120.0
    motor_max_torque_nm: float = 800.0
    motor_kt_nm_per_a: float = 2.0     # torque per rms phase ampere below base speed
    motor_rs_ohm: float = 0.016        # phase resistance (warm)
    motor_kh_w_per_rads: float = 3.0   # hysteresis iron loss ~ w
    motor_ke_w_per_rads2: float = 0.010  # eddy + windage ~ w^2
    motor_fixed_w: float = 180.0       # controls, gate drives, resolver, cooling fan
    inv_v0_v: float = 0.9              # IGBT/diode threshold voltage
    inv_ron_ohm: float = 0.0025
    inv_esw_j: float = 0.030           # switching energy per pulse at 400 A, 600 V
    inv_fsw_hz: float = 8000.0
    motor_loss_scale: float = 1.0
    regen_max_kw: float = 60.0
    regen_min_mph: float = 3.0
    # battery: Li-ion, 96s pack
    capacity_kwh: float = 35.0
    ocv_empty_v: float = 310.0
    ocv_full_v: float = 370.0
    ocv_offset_v: float = 0.0
    r0_ohm: float = 0.062              # at 25 C, mid SOC
    r1_ohm: float = 0.038
    tau1_s: float = 35.0
    coulombic_eff: float = 0.995
    pack_heat_j_k: float = 2.6e5       # ~260 kg of cells and modules
    pack_ua_w_k: float = 45.0          # to ambient (liquid loop to a radiator)
    i_discharge_max_a: float = 420.0
    i_charge_max_a: float = 220.0
    v_min_v: float = 285.0
    v_max_v: float = 395.0
    soc_initial: float = 0.9
    # standby electric loads on the pack
    standby_kw: float = 0.25           # DC/DC 12 V base (controls, lights), inverter idle
    compressor_kw: float = 0.6         # electric air compressor (brakes, doors)
    pump_kw: float = 0.12              # coolant pumps
    ambient_c: float = 20.0
    # controller
    creep_mps: float = 0.0

    def as_dict(self) -> dict:
        d = asdict(self)
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}

    def copy(self, **kw) -> "Unit":
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d.update(kw)
        return Unit(**d)


def nominal_unit() -> Unit:
    """The spec sheet's bus."""
    s = spec_sheet()
    return Unit(
        mass_kg=float(s["body"]["mass_kg"]), crr=float(s["body"]["crr"]), cda_m2=float(s["body"]["cda_m2"]),
        wheel_radius_m=float(s["body"]["wheel_radius_m"]), final_drive=float(s["driveline"]["final_drive"]),
        gear_ratios=tuple(float(x) for x in s["driveline"]["gear_ratios"]), idle_rpm=float(s["engine"]["idle_rpm"]),
        reference_torque_nm=float(s["engine"]["reference_torque_nm"]),
        max_torque_rpm=tuple(float(x) for x in s["engine"]["max_torque_rpm"]),
        max_torque_nm=tuple(float(x) for x in s["engine"]["max_torque_nm"]),
        motor_cont_kw=float(s["motor"]["continuous_kw"]), motor_peak_kw=float(s["motor"]["peak_kw"]),
        motor_max_torque_nm=float(s["motor"]["max_torque_nm"]), capacity_kwh=float(s["battery"]["capacity_kwh"]),
        ocv_empty_v=float(s["battery"]["ocv_empty_v"]), ocv_full_v=float(s["battery"]["ocv_full_v"]),
        soc_initial=float(s["battery"]["soc_initial"]), regen_max_kw=float(s["control"]["regen_max_kw"]),
        regen_min_mph=float(s["control"]["regen_min_mph"]),
    )


def draw_unit(rng: np.random.Generator, name: str | None = None) -> Unit:
    """One production unit: spec-sheet values varied within production spread (docs/plant.md)."""
    u = nominal_unit()

    def tri(lo, hi):  # bounded spread, mode at the middle
        return float(rng.triangular(lo, (lo + hi) / 2, hi))

    cal = tri(-1.5, 1.5)  # shift calibration offset, mph (one TCM calibration: all points together)
    lk = tri(-1.5, 1.5)
    eta = tri(-0.005, 0.005)
    return u.copy(
        name=name or f"unit-{int(rng.integers(0, 1_000_000)):06d}",
        mass_kg=u.mass_kg * (1 + tri(-0.03, 0.03)),
        crr=u.crr * (1 + tri(-0.04, 0.04)),
        cda_m2=u.cda_m2 * (1 + tri(-0.04, 0.04)),
        motor_loss_scale=1 + tri(-0.12, 0.12),
        friction_scale=1 + tri(-0.08, 0.08),
        idle_rpm=u.idle_rpm + tri(-15, 15),
        r0_ohm=u.r0_ohm * (1 + tri(-0.06, 0.06)),
        r1_ohm=u.r1_ohm * (1 + tri(-0.06, 0.06)),
        capacity_kwh=u.capacity_kwh * (1 + tri(-0.05, 0.05)),
        ocv_offset_v=tri(-3, 3),
        upshift_mph=tuple(x + cal for x in u.upshift_mph),
        downshift_mph=tuple(x + cal for x in u.downshift_mph),
        lockup_on_mph=u.lockup_on_mph + lk, lockup_off_mph=u.lockup_off_mph + lk,
        standby_kw=float(rng.uniform(0.1, 0.4)),
        final_drive_eff=u.final_drive_eff + eta,
        gear_eff=tuple(min(0.99, g + eta) for g in u.gear_eff),
        has_retarder=bool(rng.random() < 0.5),
        soc_initial=float(rng.uniform(0.82, 0.95)),
    )


def air_density(ambient_c: float, pressure_pa: float = 101325.0) -> float:
    """Dry air, ideal gas."""
    return pressure_pa / (287.05 * (ambient_c + 273.15))


