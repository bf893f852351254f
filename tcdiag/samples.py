"""Bundled drive cycles and a kinematic sample trace for demos and decode tests.

The kinematic trace is not the vehicle model: it turns a cycle into plausible canonical signals
(gear by a speed schedule, the engine at idle while the motor launches, the engine pulling above the
launch speed, lockup in the upper gears) so that captures carry every message with realistic
ranges and dynamics. Converter speeds come from the schedule; converter torque from the physics in
known-speeds mode.
"""

from __future__ import annotations

import math
from importlib import resources

import numpy as np
import pandas as pd

MPH = 0.44704
GEARS = (3.10, 1.81, 1.41, 1.00, 0.71)


def cycle_names() -> list[str]:
    root = resources.files("tcdiag.data").joinpath("cycles")
    return sorted(p.name[:-4] for p in root.iterdir() if p.name.endswith(".csv"))


def load_cycle(name_or_path: str) -> pd.DataFrame:
    """A drive cycle as ``time_s, speed_mph`` (bundled name or CSV path)."""
    from pathlib import Path

    if name_or_path in cycle_names():
        text = resources.files("tcdiag.data").joinpath("cycles", name_or_path + ".csv").read_text()
        import io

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
        v = df[cols["speed_kph"]].to_numpy(float) / 1.609344
    else:
        v = df[cols["speed_m_s"]].to_numpy(float) / MPH
    return pd.DataFrame({"time_s": t, "speed_mph": v})


def kinematic_trace(cycle: str = "wvu_suburban", duration_s: float | None = None, dt: float = 0.01,
                    mass_kg: float = 12000.0, final_drive: float = 4.88, wheel_radius_m: float = 0.5,
                    launch_mph: float = 22.0) -> pd.DataFrame:
    cyc = load_cycle(cycle)
    if duration_s is not None:
        cyc = cyc[cyc.time_s <= duration_s]
    t = np.arange(cyc.time_s.iloc[0], cyc.time_s.iloc[-1], dt)
    v = np.interp(t, cyc.time_s, cyc.speed_mph) * MPH
    a = np.gradient(v, t)
    mph = v / MPH
    # upshift schedule (mph) with hysteresis-free thresholds; neutral-like 1st at standstill
    gear = 1 + (mph > 9) + (mph > 17) + (mph > 27) + (mph > 40)
    ratio = np.asarray(GEARS)[gear - 1]
    w_out = v / wheel_radius_m * final_drive
    w_t = w_out * ratio
    idle = 700 * math.pi / 30
    engine_drives = (mph > launch_mph) & (a > -0.05)
    lock = (gear >= 3) & (mph > 25)
    w_i = np.where(lock, w_t, np.where(engine_drives, np.maximum(idle, w_t / 0.93), idle))
    from .converter import get_model

    op = get_model("physics").known_speeds(w_i, w_t, locked=lock)
    f_road = mass_kg * a + mass_kg * 9.81 * 0.008 + 0.5 * 1.2 * 0.65 * 7.5 * v * v
    w_tot = f_road * wheel_radius_m / final_drive  # torque at the output shaft
    tau_conv_out = np.where(lock, np.where(engine_drives, np.maximum(w_tot, 0) * 0.5 / ratio, 0.0), np.nan_to_num(op.tau_t))
    motor_t = w_tot - tau_conv_out * ratio
    motor_t = np.clip(motor_t, -900, 1200)
    p_m = motor_t * w_out
    volt = 340.0 - 0.04 * p_m / 340.0
    i_b = p_m / np.maximum(volt, 1) / 0.9
    eng_t = np.where(lock | engine_drives, np.clip(np.nan_to_num(op.tau_i, nan=150.0), 0, 1100), np.nan_to_num(op.tau_i))
    soc = 90 - np.cumsum(i_b * volt * dt) / 3.6e6 / 60 * 100
    return pd.DataFrame({
        "time_s": t,
        "vehicle_speed_kph": v * 3.6,
        "engine_speed_rpm": w_i * 30 / math.pi,
        "trans_input_speed_rpm": w_t * 30 / math.pi,
        "trans_output_speed_rpm": w_out * 30 / math.pi,
        "motor_speed_rpm": w_out * 30 / math.pi,
        "motor_torque_nm": motor_t,
        "motor_current_a": np.abs(p_m) / 300.0,
        "dc_bus_voltage_v": volt,
        "battery_voltage_v": volt,
        "battery_current_a": i_b,
        "battery_soc_pct": soc,
        "battery_temp_c": 28.0 + 0 * t,
        "motor_temp_c": 55.0 + 0 * t,
        "inverter_temp_c": 45.0 + 0 * t,
        "hybrid_mode": np.where(motor_t < 0, 3, 1),
        "gear_current": gear.astype(float),
        "gear_selected": gear.astype(float),
        "gear_ratio_actual": ratio,
        "tc_lockup_engaged": lock.astype(float),
        "shift_in_process": np.zeros_like(t),
        "driveline_engaged": np.ones_like(t),
        "engine_torque_pct": np.clip(eng_t / 1100 * 100, -125, 125),
        "engine_demand_torque_pct": np.clip(eng_t / 1100 * 100, -125, 125),
        "engine_friction_torque_pct": (60 + 0.03 * w_i * 30 / math.pi) / 1100 * 100,
        "accelerator_pedal_pct": np.where(engine_drives, 40.0, 0.0),
        "brake_switch": (a < -0.3).astype(float),
        "retarder_torque_pct": np.where(a < -0.5, -10.0, 0.0),
    })
