"""Named, parameterized effects a run can switch on (the causes the sim-to-real gap is tested for).

The baseline is the seed's original ADVISOR model: ADVISOR's lookup converter everywhere, the engine
held at idle by the idle floor with no friction reaching the driveline, no electric accessories, and
the vehicle parameters of the preset. Each effect changes one thing:

| effect | physics | parameter (default) |
|---|---|---|
| converter_overrun | the physics converter (seed ch. 3, regime 3) instead of the lookup table in overrun, its torques at the same speeds × scale (a converter of another size or blading than the seed's) | scale (1.0) |
| engine_braking | the impeller speed is the engine–converter balance τ_i(ω_i, ω_t) = −friction(ω_i) above idle; in lockup the motor drags the fuel-cut engine; a disengaged retarder adds spin loss | retarder_spin_nm (15 N·m at the output shaft) |
| accessory_load | electric accessories (HVAC blower, DC/DC, pumps) on the pack | kw (3.0) |
| regen_limit | a lower regeneration power limit (the seed saw little regeneration, Fig 1-5) | kw (30) |
| rolling_resistance | a higher tire rolling resistance (cold tires, road surface) | crr (0.010) |
| payload_mass | more passengers and load | kg (2000) |
| battery_resistance | an aged pack: internal resistance times a factor | factor (2.0) |
| final_drive | another axle ratio | ratio (5.57) |
| aero_drag | more aerodynamic drag (a roof rack, open windows, a damaged fairing) | cda_m2 (6.5) |
| motor_degradation | a degraded motor/inverter (weakened magnets, worn bearings, aged power stage): every loss term times a factor | loss_factor (2.0) |
| hvac_ambient | an air conditioner whose electric draw follows the logged ambient temperature (J1939 AMB, PGN 65269): w_per_k per kelvin above the cabin setpoint (22 °C); a candidate only where a trip logs an ambient above it | w_per_k (350) |

Four more are a bus *type's* model form, fitted on a district's buses by `tcdiag gap calibrate` (the
fourth only on one bus's own trips, when `gap diagnose` has no district) and never a diagnosis of one
bus (:data:`LIBRARY` leaves them out):

| converter_capacity | a torque converter of another capacity than the preset's table (another model of the transmission's converter family): its torques at given speeds times a factor | factor (1.4) |
| motor_linear_loss | an inverter's conduction and switching losses, which grow with the phase current (so with the torque), a form the fixed + copper (τ²) + iron (ω) terms lack | w_per_nm (4.0) |
| battery_polarization | the part of the pack's resistance in an RC branch (τ = 40 s; the Thevenin circuit's polarization), a form a plain resistance lacks: the voltage sags less at once and more after a minute of current | ohm (0.04) |
| battery_lag_excess | resistance in the RC branch beyond the pack's level, as a share of that level: the sag after a minute of current larger than the resistance gives, up to half the resistance again (a cell's polarization resistance is of the order of its ohmic one); fitted on the bus only, and held at 0 for an aged pack (`gap.diagnose._aged_pack`) | share (0.1) |

Causes real buses have that are *not* effects here, and why: a dragging brake is a constant force
while moving, the signature of rolling resistance in every signal a bus logs (the two cannot be told
apart from the logs: the diagnosis names rolling resistance and says so); road grade is an input, not
an effect (the logged pitch or altitude drives the model where the capture carries them, J1939 PGN
65256 / 61459; without them a hilly route is outside the library and comes out `unexplained`). An
HVAC load that follows the ambient temperature is `hvac_ambient` where the capture logs the ambient
(AMB); without it, it is an accessory load that differs from trip to trip.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ..errors import TcdiagError
from .params import Vehicle
from ..defaults import DEFAULT_GEOMETRY


@dataclass(frozen=True)
class RunConfig:
    """One simulation's configuration: vehicle, formulation, converter models, geometry and what the
    effects switched on (retarder spin N·m, engine braking)."""
    vehicle: Vehicle
    drive_model: str = "advisor-lookup"
    overrun_model: str = "advisor-lookup"
    overrun_scale: float = 1.0  # the physics converter's overrun torques times this (converter_overrun's scale)
    engine_braking: bool = False
    retarder_spin_nm: float = 0.0
    formulation: str = "physical"  # or "seed": ADVISOR-style known-turbine with the idle floor
    geometry: str = DEFAULT_GEOMETRY
    effects: tuple = field(default=())

    def with_(self, **kw) -> "RunConfig":
        """A copy with the given fields replaced."""
        return dataclasses.replace(self, **kw)


def _converter_overrun(cfg: RunConfig, scale: float = 1.0) -> RunConfig:
    if not (np.isfinite(scale) and scale > 0):
        raise EffectError(f"effect converter_overrun: scale must be a positive number (the physics converter's overrun torques times it), got {scale!r}")
    return cfg.with_(overrun_model="physics", overrun_scale=float(scale))


def _engine_braking(cfg: RunConfig, retarder_spin_nm: float = 15.0) -> RunConfig:
    return cfg.with_(engine_braking=True, retarder_spin_nm=float(retarder_spin_nm))


def _accessory_load(cfg: RunConfig, kw: float = 3.0) -> RunConfig:
    return cfg.with_(vehicle=cfg.vehicle.replace("control", accessory_kw=float(kw)))


def _regen_limit(cfg: RunConfig, kw: float = 30.0) -> RunConfig:
    return cfg.with_(vehicle=cfg.vehicle.replace("control", regen_max_kw=float(kw)))


def _rolling_resistance(cfg: RunConfig, crr: float = 0.010) -> RunConfig:
    return cfg.with_(vehicle=cfg.vehicle.replace("body", crr=float(crr)))


def _payload_mass(cfg: RunConfig, kg: float = 2000.0) -> RunConfig:
    return cfg.with_(vehicle=cfg.vehicle.replace("body", mass_kg=cfg.vehicle.body.mass_kg + float(kg)))


def _battery_resistance(cfg: RunConfig, factor: float = 2.0) -> RunConfig:
    b = cfg.vehicle.battery
    return cfg.with_(vehicle=cfg.vehicle.replace("battery", resistance_ohm=b.resistance_ohm * float(factor)))


def _final_drive(cfg: RunConfig, ratio: float = 5.57) -> RunConfig:
    return cfg.with_(vehicle=cfg.vehicle.replace("driveline", final_drive=float(ratio)))


def _aero_drag(cfg: RunConfig, cda_m2: float = 6.5) -> RunConfig:
    return cfg.with_(vehicle=cfg.vehicle.replace("body", cda_m2=float(cda_m2)))


def _motor_degradation(cfg: RunConfig, loss_factor: float = 2.0) -> RunConfig:
    m = cfg.vehicle.motor
    f = float(loss_factor)
    return cfg.with_(vehicle=cfg.vehicle.replace("motor", loss_fixed_w=m.loss_fixed_w * f, loss_copper_w_per_nm2=m.loss_copper_w_per_nm2 * f,
                                                 loss_iron_w_per_rad_s=m.loss_iron_w_per_rad_s * f))


def _hvac_ambient(cfg: RunConfig, w_per_k: float = 350.0) -> RunConfig:
    return cfg.with_(vehicle=cfg.vehicle.replace("control", hvac_w_per_k=float(w_per_k)))


def _converter_capacity(cfg: RunConfig, factor: float = 1.4) -> RunConfig:
    return cfg.with_(vehicle=cfg.vehicle.replace("driveline", converter_capacity_factor=float(factor)))


def _motor_linear_loss(cfg: RunConfig, w_per_nm: float = 4.0) -> RunConfig:
    return cfg.with_(vehicle=cfg.vehicle.replace("motor", loss_linear_w_per_nm=float(w_per_nm)))


def _battery_polarization(cfg: RunConfig, ohm: float = 0.04) -> RunConfig:
    # R₁ in ohms of the pack's resistance as it stands (an ageing factor applied before it included):
    # fitted beside the resistance's factor, R₁ in ohms keeps the two responses linear (the voltage
    # ≈ −f·R·I + R₁·(I − I lagged)), where a share would make them a product (calibrate.PAIRED)
    b = cfg.vehicle.battery
    share = float(ohm) / b.resistance_ohm if b.resistance_ohm > 0 else 0.0
    return cfg.with_(vehicle=cfg.vehicle.replace("battery", polarization_share=float(np.clip(share, 0.0, 0.9))))


def _battery_lag_excess(cfg: RunConfig, share: float = 0.1) -> RunConfig:
    # R₁ grows by share × R and R with it: the branch takes what the pack's resistance does not
    # have (applied after battery_polarization, which moves a part of R into the branch)
    b = cfg.vehicle.battery
    add = float(share) * b.resistance_ohm
    r = b.resistance_ohm + add
    r1 = b.polarization_share * b.resistance_ohm + add
    return cfg.with_(vehicle=cfg.vehicle.replace("battery", resistance_ohm=r,
                                                 polarization_share=float(np.clip(r1 / r, 0.0, 0.9)) if r > 0 else 0.0))


EFFECTS = {
    "converter_overrun": _converter_overrun,
    "engine_braking": _engine_braking,
    "accessory_load": _accessory_load,
    "regen_limit": _regen_limit,
    "rolling_resistance": _rolling_resistance,
    "payload_mass": _payload_mass,
    "battery_resistance": _battery_resistance,
    "final_drive": _final_drive,
    "aero_drag": _aero_drag,
    "motor_degradation": _motor_degradation,
    "hvac_ambient": _hvac_ambient,
    "converter_capacity": _converter_capacity,
    "motor_linear_loss": _motor_linear_loss,
    "battery_polarization": _battery_polarization,
    "battery_lag_excess": _battery_lag_excess,
}


class EffectError(TcdiagError, ValueError):
    """An unknown effect or a bad effect parameter."""


def parse_effect(text: str) -> tuple[str, dict]:
    """'payload_mass' or 'payload_mass:kg=3000' -> (name, params)."""
    name, _, rest = text.partition(":")
    name = name.strip()
    if name not in EFFECTS:
        raise EffectError(f"unknown effect {name!r}; choose from {', '.join(EFFECTS)}")
    params = {}
    if rest:
        for item in rest.split(","):
            k, eq, v = item.partition("=")
            if not eq:
                raise EffectError(f"effect {name}: parameters look like key=value, got {item!r}")
            try:
                params[k.strip()] = float(v)
            except ValueError:
                raise EffectError(f"effect {name}: {k.strip()} must be a number, got {v!r}") from None
    return name, params


def apply_effects(cfg: RunConfig, effects) -> RunConfig:
    """A RunConfig with the named effects applied in order (``name`` or ``name:param=value``)."""
    names = []
    for e in effects or ():
        name, params = parse_effect(e) if isinstance(e, str) else e
        try:
            cfg = EFFECTS[name](cfg, **params)
        except TypeError as ex:
            raise EffectError(f"effect {name}: {ex}") from None
        names.append(name if not params else f"{name}:" + ",".join(f"{k}={v:g}" for k, v in params.items()))
    return cfg.with_(effects=tuple(names))


@dataclass(frozen=True)
class EffectSpec:
    """What the gap diagnosis needs to know of an effect: its parameter, where to search for it, and
    the band of values an ordinary bus reaches without the effect (its *null band*).

    ``param``: the keyword of the effect function (None for a pure switch); ``lo``/``hi``: the
    search bounds, in the parameter's unit; ``grid``: the values simulated to map the response
    (the fit interpolates between them and refines at its optimum); ``null(vehicle)``: the
    parameter value that equals the preset; ``band(vehicle)``: (low, high) values within which the
    effect is indistinguishable from unit-to-unit variation (a few % of mass, rolling resistance,
    drag): a fitted value inside it is not a diagnosis. ``type_band(vehicle)``: where set, the band
    against a vehicle that is *not* a district's calibration (:attr:`Vehicle.district_calibrated`):
    a preset stands for a bus type it may not match, and where what a type may differ from the
    preset exceeds what its units differ from each other, the band is the type's
    (:meth:`null_band`). ``realistic``: the range `gap validate` draws hidden values from (away from
    ``band``). ``signature``: where the effect shows, for the report.
    """

    name: str
    param: str | None
    unit: str = ""
    lo: float = 0.0
    hi: float = 0.0
    grid: tuple = ()
    null: object = None
    band: object = None
    realistic: tuple = ()
    signature: str = ""
    calibration_only: bool = False  # a bus type's model form (gap calibrate), never a diagnosis of one bus
    fault: int = 0  # the side of the null band the cause lies on: +1 above, -1 below, 0 either (see beyond_band)
    needs: str = ""  # a logged input the effect acts through (a Trip attribute): without it in any trip, no candidate
    type_band: object = None  # the band against a preset, not a district's calibration (see null_band)

    def null_band(self, veh) -> tuple:
        """(low, high): the values within which the effect is not told from what the bus may be
        without it, against ``veh``: :attr:`type_band` against a preset where it is set, else
        :attr:`band` (a district's calibration, or an effect whose band is the same for both)."""
        if self.type_band is not None and not veh.district_calibrated:
            return self.type_band(veh)
        return self.band(veh)

    def beyond_band(self, veh, value) -> np.ndarray | bool:
        """Whether ``value`` (a number or an array) lies beyond the null band on the cause's side
        (:attr:`fault`): a rolling resistance 20 % *under* the type's is the type's spread (newer
        tyres), not the dragging or under-inflated tyre the effect stands for. Without a band: True."""
        if self.band is None:
            return True if np.ndim(value) == 0 else np.ones(np.shape(value), bool)
        blo, bhi = self.null_band(veh)
        v = np.asarray(value, float)
        out = v > bhi if self.fault > 0 else (v < blo if self.fault < 0 else (v < blo) | (v > bhi))
        return bool(out) if np.ndim(value) == 0 else out


STANDBY_TYPE_KW = 2.5
"""How far above a preset's electric base load the standby draw of a bus *type* may lie (kW):
accessory_load's band against a preset (:attr:`EffectSpec.type_band`). A hybrid school bus's pack
feeds the 12/24 V loads through the DC/DC (lights, flashers and stop arm, blowers and fans, the
electronics: 0.5-1.5 kW on average), the high-voltage coolant pumps (0.1-0.4 kW) and, on some
types, an electric air compressor or steering pump (2-4 kW, cycling): 0.5-3 kW in all, which a preset
that carries none (``accessory_kw = 0``) cannot know. Between the units of one type the draw varies
far less (±0.6 kW, the band against a district's calibration, which fits the type's base load)."""


def _rel_band(get, rel):
    return lambda v: (get(v) * (1 - rel), get(v) * (1 + rel))


SPECS = {
    # the seed's geometry is one converter (TC-210); a bus's may be another size or blading, so its
    # overrun torques at the same speeds are the physics model's times a scale (as converter_capacity
    # scales the drive). No null band: the effect off is the lookup table, whatever the scale
    "converter_overrun": EffectSpec("converter_overrun", "scale", "×", 0.25, 2.0, (0.25, 0.5, 1.0, 2.0),
                                    null=lambda v: 0.0, band=None, realistic=(1.0, 1.0), fault=+1,
                                    signature="motor drag in overrun (regime 3) at low gears"),
    "engine_braking": EffectSpec("engine_braking", "retarder_spin_nm", "N·m", 0.0, 40.0, (0.0, 20.0, 40.0),
                                 null=lambda v: 0.0, band=None, realistic=(5.0, 30.0), fault=+1,
                                 signature="motor drag while locked and in overrun, engine speed above idle when coasting"),
    "accessory_load": EffectSpec("accessory_load", "kw", "kW", 0.0, 10.0, (0.0, 5.0, 10.0),
                                 null=lambda v: v.control.accessory_kw, band=lambda v: (v.control.accessory_kw - 0.6, v.control.accessory_kw + 0.6),
                                 type_band=lambda v: (v.control.accessory_kw - 0.6, v.control.accessory_kw + STANDBY_TYPE_KW),
                                 realistic=(1.5, 6.0), fault=+1, signature="battery power without motor power, at stops above all"),
    "regen_limit": EffectSpec("regen_limit", "kw", "kW", 10.0, 70.0, (10.0, 30.0, 50.0, 70.0),
                              null=lambda v: v.control.regen_max_kw, band=lambda v: (v.control.regen_max_kw * 0.88, 1e9),
                              realistic=(15.0, 40.0), fault=-1, signature="regeneration clipped while braking"),
    "rolling_resistance": EffectSpec("rolling_resistance", "crr", "", 0.005, 0.018, (0.005, 0.0115, 0.018),
                                     null=lambda v: v.body.crr, band=_rel_band(lambda v: v.body.crr, 0.12),
                                     realistic=(0.0105, 0.015), fault=+1, signature="motor torque while moving, at every speed"),
    "payload_mass": EffectSpec("payload_mass", "kg", "kg", -2000.0, 6000.0, (-2000.0, 2000.0, 6000.0),
                               null=lambda v: 0.0, band=lambda v: (-0.08 * v.body.mass_kg, 0.08 * v.body.mass_kg),
                               realistic=(1800.0, 4500.0), fault=+1, signature="motor torque while accelerating and braking"),
    "battery_resistance": EffectSpec("battery_resistance", "factor", "×", 0.5, 4.0, (0.5, 2.0, 4.0),
                                     null=lambda v: 1.0, band=lambda v: (0.8, 1.25), realistic=(1.6, 3.0), fault=+1,
                                     signature="battery voltage sag under current"),
    "final_drive": EffectSpec("final_drive", "ratio", "", 3.6, 6.6, (3.6, 4.6, 5.6, 6.6),
                              null=lambda v: v.driveline.final_drive, band=_rel_band(lambda v: v.driveline.final_drive, 0.03),
                              realistic=(4.1, 5.9), signature="motor speed over vehicle speed"),
    "aero_drag": EffectSpec("aero_drag", "cda_m2", "m²", 3.0, 10.0, (3.0, 6.5, 10.0),
                            null=lambda v: v.body.cda_m2, band=_rel_band(lambda v: v.body.cda_m2, 0.15),
                            realistic=(6.2, 8.5), fault=+1, signature="motor torque growing with the square of speed, at cruise above all"),
    "motor_degradation": EffectSpec("motor_degradation", "loss_factor", "×", 0.5, 4.0, (0.5, 2.0, 4.0),
                                    null=lambda v: 1.0, band=lambda v: (0.7, 1.4), realistic=(1.8, 3.5), fault=+1,
                                    signature="battery power beyond the motor's shaft power, growing with torque and speed"),
    "hvac_ambient": EffectSpec("hvac_ambient", "w_per_k", "W/K", 0.0, 1000.0, (0.0, 500.0, 1000.0),
                               null=lambda v: v.control.hvac_w_per_k,
                               band=lambda v: (v.control.hvac_w_per_k - 60.0, v.control.hvac_w_per_k + 60.0),
                               realistic=(200.0, 600.0), fault=+1, needs="ambient_c",
                               signature="battery power without motor power that grows with the logged ambient temperature, "
                                         "the afternoon's trips above the morning's"),
    # a bus type's model form, fitted by `gap calibrate` on a district's buses, never named as one bus's cause
    "converter_capacity": EffectSpec("converter_capacity", "factor", "×", 0.6, 2.0, (0.6, 1.0, 1.4, 2.0),
                                     null=lambda v: v.driveline.converter_capacity_factor, calibration_only=True,
                                     signature="motor torque while the engine drives through the unlocked converter"),
    "motor_linear_loss": EffectSpec("motor_linear_loss", "w_per_nm", "W/N·m", 0.0, 8.0, (0.0, 4.0, 8.0),
                                    null=lambda v: v.motor.loss_linear_w_per_nm, calibration_only=True,
                                    signature="battery power beyond the motor's shaft power, in proportion to the torque"),
    "battery_polarization": EffectSpec("battery_polarization", "ohm", "Ω", 0.0, 0.08, (0.0, 0.04, 0.08),
                                       null=lambda v: v.battery.polarization_share * v.battery.resistance_ohm,
                                       calibration_only=True,
                                       signature="pack voltage that sags less than R·I at once and more after a "
                                                 "minute of current (the RC branch's lag)"),
    "battery_lag_excess": EffectSpec("battery_lag_excess", "share", "× R", 0.0, 0.5, (0.0, 0.25, 0.5),
                                     null=lambda v: 0.0, calibration_only=True,
                                     signature="pack voltage that sags more after a minute of current than the "
                                               "pack's resistance gives"),
}
"""The gap diagnosis's view of :data:`EFFECTS`: one spec per effect (add both when adding an effect)."""

LIBRARY = tuple(n for n in EFFECTS if not SPECS[n].calibration_only)
"""The effects a diagnosis names (the candidates of `gap diagnose`, the cases of `gap validate`); the
others are a bus type's model form, which `gap calibrate` fits on a district and no bus is diagnosed with."""
