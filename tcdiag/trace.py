"""The per-sample trace and the trip ledger, declared once for the simulation and the analysis.

A *trace* is a table of samples of one trip: the simulation's ``SimResult.trace`` and the analysis's
``Analysis.states`` are both traces, and so are the gap diagnosis's residual inputs and the fleet
store's states parts. Every column they share is declared here, once: its name, unit and meaning,
and for electrical power and energy its **basis**:

* ``terminal``: at the pack terminals, V·I (what a logger measures, what a charger refills);
* ``cell``: inside the cells, OCV·I (the terminal power plus the pack's resistive loss; only a model
  knows it).

A name never changes its quantity between the two sides: ``battery_terminal_power_w`` is V·I on both,
``battery_cell_power_w`` exists only where the OCV is known (the simulation), and there is no bare
``battery_power_w``. The converter state has one encoding, :class:`tcdiag.converter.states.ConverterState`,
in one column, ``state_code`` (int8; the analysis adds its categorical view ``state``).

:func:`trip_ledger` turns any trace into the entries of the trip ledger that both sides share, by
one definition, so a synthesized capture and its own simulation give the same entries by
construction of the definition (``tests/test_trace.py`` shows it on the numbers).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .converter.states import STATE_NAMES
from .units import KPH, MILE_M, WH_PER_KWH, wh


@dataclass(frozen=True)
class Column:
    """One per-sample column: unit, meaning, the basis of an electrical quantity, which sides have it."""

    name: str
    unit: str
    meaning: str
    basis: str = ""  # "terminal" | "cell" for battery power; "" otherwise
    sides: tuple = ("simulation", "analysis")


_C = [
    Column("vehicle_speed_kph", "km/h", "road speed (logged: CCVS1 wheel-based speed)"),
    Column("engine_speed_rpm", "rpm", "engine speed = converter impeller speed"),
    Column("motor_torque_nm", "N·m", "motor shaft torque: + drives the wheels, − regenerates"),
    Column("motor_speed_rpm", "rpm", "motor shaft speed"),
    Column("motor_power_w", "W", "mechanical power at the motor shaft, torque × speed (+ driving)"),
    Column("battery_terminal_power_w", "W", "pack power at the terminals, V·I (+ discharging)", basis="terminal"),
    Column("battery_cell_power_w", "W", "pack power inside the cells, OCV·I (+ discharging): terminal power plus the I²R loss",
           basis="cell", sides=("simulation",)),
    Column("state_code", "", "converter state, tcdiag.converter.states.ConverterState (int8)"),
    Column("converter_loss_w", "W", "fluid (slip) loss in the converter, τ_i·ω_i − τ_t·ω_t ≥ 0"),
    Column("engine_braking_w", "W", "power the driveline spends dragging the unfuelled engine (friction + pumping) ≥ 0"),
    Column("turbine_torque_nm", "N·m", "converter turbine torque"),
    Column("impeller_torque_nm", "N·m", "converter impeller torque"),
]
COLUMNS = {c.name: c for c in _C}
"""Every shared per-sample column by name."""


def column(name: str) -> Column:
    """The declaration of a trace column (KeyError names the known ones)."""
    try:
        return COLUMNS[name]
    except KeyError:
        raise KeyError(f"{name!r} is not a declared trace column; known: {', '.join(COLUMNS)}") from None


MOTOR_ACTIVE_W = 1000.0
"""Motor shaft power (W) beyond which the motor counts as driving (or, negative, regenerating)."""


energy_wh = wh
"""Energy (Wh) of a power series (W) over steps ``dt_s`` (s, scalar or per sample); NaN counts as 0
(:func:`tcdiag.units.wh`, the one integrator)."""


def _wh_or_none(p, dt):
    """None when not computed (no finite sample): never a 0 that was not measured."""
    p = np.asarray(p, float)
    return energy_wh(p, dt) if np.isfinite(p).any() else None


def _pct(a, b):
    return 100.0 * a / b if (a is not None and b) else None


LEDGER_ENTRIES = {
    "duration_s": "s: the sum of the sample steps",
    "distance_mi": "mi: the integral of vehicle_speed_kph",
    "battery_energy_wh": "Wh, terminal basis: the integral of battery_terminal_power_w (net: discharge minus charge)",
    "kwh_per_mile": "kWh/mi, terminal basis: battery_energy_wh / 1000 / distance_mi",
    "motor_traction_wh": "Wh: the integral of motor_power_w where positive (the motor driving)",
    "motor_regen_wh": "Wh: the integral of −motor_power_w where negative (the motor regenerating)",
    "converter_loss_wh": "Wh: the integral of converter_loss_w",
    "engine_braking_wh": "Wh: the integral of engine_braking_w",
    "converter_loss_while_motor_drives_wh": "Wh: converter_loss_w where the motor drives (motor_power_w > 1 kW)",
    "engine_braking_while_motor_drives_wh": "Wh: engine_braking_w where the motor drives (motor_power_w > 1 kW)",
    "engine_braking_while_motor_regenerates_wh": "Wh: engine_braking_w where the motor regenerates (motor_power_w < −1 kW)",
    "converter_loss_share_of_battery_pct": "%: converter_loss_wh of battery_energy_wh (terminal); can exceed 100 on a trip whose "
                                           "regeneration refills most of what the pack gave",
    "converter_loss_share_of_traction_pct": "%: converter_loss_while_motor_drives_wh of motor_traction_wh: the part of the motor's "
                                            "work the converter burns",
    "engine_braking_share_of_traction_pct": "%: engine_braking_while_motor_drives_wh of motor_traction_wh: the part of the motor's "
                                            "work spent dragging the engine (with the converter's share, at most 100)",
}
"""The shared entries of :func:`trip_ledger`, each with its one definition."""


def trip_ledger(trace, dt_s, speed_kph=None) -> dict:
    """The shared trip-ledger entries of a trace (:data:`LEDGER_ENTRIES`), ``None`` where a column is
    missing or has no finite sample; plus ``by_state`` (time, converter loss and engine braking per
    converter state). ``trace``: a DataFrame or mapping of the declared columns; ``dt_s``: the step
    of every sample (s, array or scalar)."""
    def col(name):
        if name in trace:
            return np.asarray(trace[name], float)
        return None

    n = len(np.asarray(trace["state_code"])) if "state_code" in trace else len(next(iter(trace.values())))
    dt = np.broadcast_to(np.asarray(dt_s, float), (n,))
    nan = np.full(n, np.nan)
    v = col("vehicle_speed_kph") if speed_kph is None else np.asarray(speed_kph, float)
    loss = col("converter_loss_w")
    eb = col("engine_braking_w")
    pm = col("motor_power_w")
    pb = col("battery_terminal_power_w")
    loss = nan if loss is None else loss
    eb = nan if eb is None else eb
    pm = nan if pm is None else pm
    pb = nan if pb is None else pb
    loss_ok, eb_ok, pm_ok = bool(np.isfinite(loss).any()), bool(np.isfinite(eb).any()), bool(np.isfinite(pm).any())
    # the motor drives or regenerates by its shaft power beyond 1 kW: a torque sign alone would count
    # a standing bus's sensor noise (±2 N·m at zero speed) as driving, and the stall loss with it
    pm0 = np.nan_to_num(pm)
    drives, regen = pm0 > MOTOR_ACTIVE_W, pm0 < -MOTOR_ACTIVE_W
    miles = float(np.nansum(v * KPH * dt) / MILE_M) if v is not None else None
    batt = _wh_or_none(pb, dt)
    trac = energy_wh(np.maximum(np.nan_to_num(pm), 0.0), dt) if pm_ok else None
    cl_drive = energy_wh(np.where(drives, loss, 0.0), dt) if loss_ok else None
    eb_drive = energy_wh(np.where(drives, eb, 0.0), dt) if eb_ok else None
    out = {
        "duration_s": float(np.sum(dt)),
        "distance_mi": miles,
        "battery_energy_wh": batt,
        "kwh_per_mile": (batt / WH_PER_KWH / miles) if (batt is not None and miles) else None,
        "motor_traction_wh": trac,
        "motor_regen_wh": energy_wh(np.maximum(-np.nan_to_num(pm), 0.0), dt) if pm_ok else None,
        "converter_loss_wh": _wh_or_none(loss, dt),
        "engine_braking_wh": _wh_or_none(eb, dt),
        "converter_loss_while_motor_drives_wh": cl_drive,
        "engine_braking_while_motor_drives_wh": eb_drive,
        "engine_braking_while_motor_regenerates_wh": energy_wh(np.where(regen, eb, 0.0), dt) if eb_ok else None,
    }
    out["converter_loss_share_of_battery_pct"] = _pct(out["converter_loss_wh"], batt) if loss_ok else None
    out["converter_loss_share_of_traction_pct"] = _pct(cl_drive, trac)
    out["engine_braking_share_of_traction_pct"] = _pct(eb_drive, trac)
    code = np.asarray(trace["state_code"]) if "state_code" in trace else np.full(n, len(STATE_NAMES) - 1)
    by_state = {}
    for i, name in enumerate(STATE_NAMES):
        m = code == i
        by_state[name] = {"time_s": float(np.sum(dt[m])),
                          "converter_loss_wh": energy_wh(np.where(m, loss, 0.0), dt) if loss_ok else None,
                          "engine_braking_wh": energy_wh(np.where(m, eb, 0.0), dt) if eb_ok else None}
    out["by_state"] = by_state
    return out
