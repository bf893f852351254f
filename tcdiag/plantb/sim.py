"""Plant B: a forward, driver-in-the-loop simulation of the IC Bus post-transmission PHEV.

One explicit step of ``DT`` s integrates: the driver (preview + lag + jerk and pedal-rate limits),
the hybrid supervisor (motor first, engine assist on high demand or low SOC, regen blending), the
transmission controller (load-dependent schedule, minimum time in gear, timed shifts with a torque
phase and an inertia phase, lockup with delay / slip ramp / hysteresis), the engine speed state
(inertia, idle governor, fuel cut, oil-temperature friction), the converter (seed fits), the
vehicle (lumped inertia of everything rigidly geared to the wheels), the motor/inverter (loss
model, temperatures), the pack (OCV(SOC), R0 + 2 RC, Arrhenius resistance, thermal state, BMS
limits and its own SOC estimate) and the standby loads.

Energy bookkeeping: every torque is fixed over a step and multiplied by the step's mid-point speed,
so each node's balance closes exactly (explicit Euler with mid-point power accounting). A ratio
change of a rigidly coupled inertia (shift inertia phase, lockup engagement) is an inelastic
impulse through a slipping clutch: momentum is kept and the kinetic-energy drop is booked as that
clutch's loss.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from . import converter as tc
from .cycles import Cycle
from .params import Unit, resolve_effects

DT = 0.05
G = 9.80665
RPM = math.pi / 30.0
KPH = 1.0 / 3.6
MPH = 0.44704

# NMC cell open-circuit voltage vs SOC (generic NMC/graphite shape)
_SOC_PTS = [0.0, 0.05, 0.10, 0.20, 0.30, 0.40, 0.50, 0.60, 0.70, 0.80, 0.90, 1.00]
_OCV_PTS = [3.00, 3.40, 3.50, 3.59, 3.65, 3.70, 3.76, 3.84, 3.92, 3.99, 4.07, 4.17]
_OCV_TAB = [float(x) for x in np.interp(np.linspace(0, 1, 1001), _SOC_PTS, _OCV_PTS)]

# engine full-load brake torque (N.m) vs rpm: 7.6 L I6, ~950 N.m peak at 1400 rpm, governed 2600
_TQ_RPM = [500, 700, 900, 1100, 1300, 1400, 1600, 1800, 2000, 2200, 2400, 2600]
_TQ_MAX = [350, 560, 760, 890, 940, 950, 935, 890, 830, 760, 620, 0]

# Allison 2000 shift schedule, vehicle speed (mph) at light (L = 0) / full (L = 1) load
_UP = [(8.0, 14.0), (15.0, 24.0), (24.0, 34.0), (38.0, 46.0)]       # n -> n+1
_DOWN = [(5.0, 8.0), (11.0, 16.0), (19.0, 25.0), (33.0, 38.0)]      # n+1 -> n
_GEAR_LOAD_LOSS = (0.035, 0.030, 0.025, 0.010, 0.022)               # load-proportional loss per gear


def ocv_cell(soc: float) -> float:
    s = 0.0 if soc < 0.0 else (1.0 if soc > 1.0 else soc)
    x = s * 1000.0
    i = int(x)
    if i >= 1000:
        return _OCV_TAB[1000]
    f = x - i
    return _OCV_TAB[i] + f * (_OCV_TAB[i + 1] - _OCV_TAB[i])


def _interp(x, xs, ys):
    if x <= xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    for j in range(1, len(xs)):
        if x <= xs[j]:
            return ys[j - 1] + (x - xs[j - 1]) / (xs[j] - xs[j - 1]) * (ys[j] - ys[j - 1])
    return ys[-1]


def grade_profile(amplitude_pct: float):
    """Grade (rad-free fraction) as a function of distance x (m): two superposed sines peaking at
    about ``amplitude_pct`` %, mean ~zero over a route."""
    a = amplitude_pct / 100.0

    def grade(x):
        return a * (0.62 * math.sin(2 * math.pi * x / 1450.0 + 0.4) + 0.38 * math.sin(2 * math.pi * x / 530.0 + 2.1))

    def altitude(x):
        return a * (-0.62 * 1450.0 / (2 * math.pi) * (math.cos(2 * math.pi * x / 1450.0 + 0.4) - math.cos(0.4))
                    - 0.38 * 530.0 / (2 * math.pi) * (math.cos(2 * math.pi * x / 530.0 + 2.1) - math.cos(2.1)))
    return grade, altitude


@dataclass
class TripResult:
    """A simulated trip: ``trace`` (DataFrame at DT), ``ledger`` (J), and what made it."""

    trace: pd.DataFrame
    ledger: dict
    cycle_name: str
    unit: Unit
    effects: dict
    seed: int
    info: dict = field(default_factory=dict)

    def summary(self) -> dict:
        mi = self.info["distance_m"] / 1609.344
        L = self.ledger
        return {"distance_mi": mi, "battery_kwh": L["battery_chemical"] / 3.6e6,
                "battery_kwh_per_mi": L["battery_chemical"] / 3.6e6 / max(mi, 1e-9),
                "converter_loss_wh": L["converter_loss"] / 3600.0, "engine_fuel_kwh": L["engine_fuel"] / 3.6e6,
                "closure_rel": L["closure_residual"] / max(L["traction_energy"], 1.0),
                "speed_rms_err_m_s": self.info["speed_rms_err_m_s"]}


def _speed_losses(w_m: float, t_m: float) -> tuple:
    """The motor's iron loss (hysteresis + eddy, scaled with the flux the torque asks) and its
    windage and bearing loss (W) at rotor speed ``w_m`` (rad/s) and torque ``t_m`` (N·m)."""
    p_fe = (2.0 * w_m + 0.010 * w_m * w_m) * (0.35 + 0.65 * min(1.0, abs(t_m) / 400.0))
    return p_fe, 0.02 * w_m + 1.0e-4 * w_m * w_m


def simulate_trip(cycle: Cycle, unit: Unit, effects: dict | None = None, seed: int = 0) -> TripResult:
    """Drive ``cycle`` with bus ``unit`` under ``effects`` (name -> params; see EFFECTS). Deterministic
    for a seed (the seed sets the trip's small randomness: wind, driver, load noise)."""
    eff = resolve_effects(effects)
    rng = np.random.default_rng([int(seed), 0xB0B])
    u = unit
    # ---------------- parameters after effects
    real_overrun = "converter_overrun" in eff
    eng_brake = "engine_braking" in eff
    ret_spin = eff["engine_braking"]["retarder_spin_nm"] if eng_brake else 0.0
    acc_extra = eff["accessory_load"]["kw"] * 1e3 if "accessory_load" in eff else 0.0
    regen_lim_w = eff["regen_limit"]["kw"] * 1e3 if "regen_limit" in eff else u.regen_kw * 1e3
    crr = eff["rolling_resistance"]["crr"] * (u.crr / 0.008) if "rolling_resistance" in eff else u.crr
    mass = u.mass_kg + (eff["payload_mass"]["kg"] if "payload_mass" in eff else 0.0)
    rfac = eff["battery_resistance"]["factor"] if "battery_resistance" in eff else 1.0
    fd = eff["final_drive"]["ratio"] if "final_drive" in eff else u.final_drive
    cda = eff["aero_drag"]["cda_m2"] * (u.cd * u.frontal_area_m2 / (0.65 * 7.5)) if "aero_drag" in eff else u.cd * u.frontal_area_m2
    mlf = u.motor_loss_scale * (eff["motor_degradation"]["loss_factor"] if "motor_degradation" in eff else 1.0)
    grade_amp = eff["road_grade"]["amplitude_pct"] if "road_grade" in eff else 0.0
    drag_n = eff["brake_drag"]["force_n"] if "brake_drag" in eff else 0.0
    ambient = eff["hvac_ambient"]["ambient_c"] if "hvac_ambient" in eff else 20.0
    hvac_on = ambient > 22.0
    slip_frac = eff["clutch_slip"]["slip_pct"] / 100.0 if "clutch_slip" in eff else 0.0
    idle_hold = real_overrun and not eng_brake   # idealized governor holds idle against the converter

    r = u.wheel_radius_m
    gears = u.gear_ratios
    rho_air = 101325.0 / (287.05 * (ambient + 273.15))
    wind = float(rng.normal(0.0, 1.0))        # head-wind component, m/s, for this trip
    grade_fn, alt_fn = grade_profile(grade_amp)
    m_rot = u.wheel_inertia_kgm2 / r**2 + u.driveline_inertia_kgm2 * (fd / r) ** 2
    J_t = 0.056 * 1.05                        # turbine + half fluid (ADVISOR inertia data) + input shaft
    J_e = u.engine_inertia_kgm2
    w_idle = u.idle_rpm * RPM
    vd4pi = u.displacement_m3 / (4 * math.pi)
    # battery
    ns = u.cells_series
    cap_as = u.cell_ah * 3600.0
    r0_25 = ns * u.r0_cell_ohm * rfac
    r1_25, tau1 = 0.45 * r0_25, 12.0
    r2_25, tau2 = 0.55 * r0_25, 240.0
    ea = 3600.0                               # Arrhenius Ea/R (K)
    # motor
    kt = 2.3                                  # N.m per A rms (torque-producing current)
    w_base = u.motor_pmax_w / u.motor_tmax_nm
    # driver (knows the nominal bus, not this load)
    m_est = 12000.0 + 450.0
    crr_est, cda_est = 0.008, 4.9

    # ---------------- reference speed at DT with preview
    t_end = float(cycle.t[-1])
    n = int(round(t_end / DT)) + 1
    tt = np.arange(n) * DT
    vref = np.interp(tt, cycle.t, cycle.v)
    n_prev = int(round(1.3 / DT))
    vprev = np.concatenate([vref[n_prev:], np.full(n_prev, vref[-1])])
    n_prev2 = int(round(4.0 / DT))
    vfar = np.concatenate([vref[n_prev2:], np.full(n_prev2, vref[-1])])
    vref_l = vref.tolist()
    vprev_l = vprev.tolist()
    vfar_l = vfar.tolist()
    noise_l = rng.normal(0.0, 1.0, n).tolist()

    # ---------------- state
    v = 0.0
    x = 0.0
    a_cmd = 0.0
    a_int = 0.0
    pedal = 0.0
    brake = 0.0
    gear = 1
    gear_target = 1
    t_in_gear = 10.0
    shifting = False
    sh_t = 0.0
    sh_T = 0.0
    sh_from = 1
    rho = gears[0]
    locked = False
    lu_ramp = -1.0                            # <0 off; 0..1 slip ramp in progress
    lu_cond_t = 0.0
    w_e = w_idle
    gov_i = 0.0
    te_cmd = 0.0
    t_oil = ambient + 2.0
    t_mot = ambient + 5.0
    t_inv = ambient + 5.0
    t_bat = ambient + 3.0
    soc = u.soc0
    soc_bms = u.soc0 + u.bms_soc0_err
    v1c = 0.0
    v2c = 0.0
    v_bat_prev = ns * ocv_cell(soc)
    p_air = 8.2
    comp_on = False
    t_cab = ambient + (6.0 if hvac_on else 0.0)
    stop_t = 0.0
    tau_t_prev = 0.0
    sigma = 0.0
    cs_mode = False

    E = dict(battery_chemical=0.0, battery_terminal=0.0, battery_internal_loss=0.0, accessories_electric=0.0,
             hvac_electric=0.0, accessory_effect_electric=0.0, motor_electric=0.0, motor_losses=0.0, motor_mechanical=0.0,
             regen_electric=0.0, engine_fuel=0.0, engine_indicated_work=0.0, engine_friction=0.0,
             engine_accessories=0.0, trans_pump=0.0, engine_idle_hold=0.0, engine_braking=0.0,
             converter_loss=0.0, lockup_clutch_loss=0.0, shift_loss=0.0, clutch_slip_loss=0.0, gear_loss=0.0,
             final_drive_loss=0.0, retarder_spin_loss=0.0, rolling_resistance=0.0, aero_drag=0.0,
             grade_potential=0.0, friction_brakes=0.0, brake_drag=0.0, traction_energy=0.0, kinetic_change=0.0)

    def m_eq_of(rho_, locked_):
        m = mass + m_rot + J_t * (rho_ * fd / r) ** 2
        if locked_:
            m += J_e * (rho_ * fd / r) ** 2
        return m

    def kinetic():
        ke = 0.5 * m_eq_of(rho, locked) * v * v
        if not locked:
            ke += 0.5 * J_e * w_e * w_e
        return ke

    ke0 = kinetic()
    cols = {k: [] for k in (
        "time_s", "speed", "speed_ref", "accel", "distance_m", "grade", "altitude_m", "gear", "gear_selected", "gear_ratio",
        "shift_in_process", "lockup", "engine_speed_rpm", "engine_torque_nm", "engine_indicated_torque_nm",
        "engine_demand_torque_nm", "engine_friction_torque_nm", "oil_temp_c", "turbine_speed_rpm", "turbine_torque_nm",
        "converter_regime", "converter_loss_w", "output_speed_rpm", "motor_speed_rpm", "motor_torque_nm",
        "motor_current_a", "motor_loss_w", "dc_bus_voltage_v", "battery_voltage_v", "battery_current_a", "battery_soc",
        "bms_soc", "battery_temp_c", "motor_temp_c", "inverter_temp_c", "ambient_c", "cabin_temp_c", "pedal", "brake",
        "brake_switch", "friction_brake_n", "accessory_w", "hvac_w", "hybrid_mode", "fuel_w")}
    ap = {k: c.append for k, c in cols.items()}
    gsum_err2 = 0.0
    ng_err = 0

    for k in range(n):
        t = k * DT
        vr = vref_l[k]
        vp = vprev_l[k]
        vf = vfar_l[k]
        # ================= driver =================
        stopping = vr < 0.05 and vp < 0.05 and v < 0.8
        if v <= 0.0 and vp < 0.05:
            a_des = -1.2
            a_int = 0.0
        else:
            a_des = (vp - vr) / 1.3 + 0.9 * (vr - v)
            if vf < 0.05 and v > 0.3:        # anticipate the stop: plan a smooth approach
                a_des = min(a_des, -(v * v) / (2.0 * max(vr * 1.3 + 2.0, 3.0)))
            a_int += 0.06 * (vr - v) * DT
            a_int = -0.35 if a_int < -0.35 else (0.35 if a_int > 0.35 else a_int)
        a_lag = a_cmd + (a_des - a_cmd) * (DT / 0.35)
        jmax = 1.6 * DT
        da = a_lag - a_cmd
        a_cmd += jmax if da > jmax else (-jmax if da < -jmax else da)
        f_res_est = m_est * G * crr_est + 0.5 * 1.2 * cda_est * v * v
        f_dem = m_est * (a_cmd + a_int) + (f_res_est if v > 0.05 or a_cmd > 0 else 0.0)
        if stopping or (v <= 0.0 and vp < 0.05):
            f_dem = min(f_dem, -8000.0)
        # ================= supervisor limits =================
        w_os = v / r * fd
        w_m = w_os * u.motor_reduction
        ocv = ns * ocv_cell(soc)
        tk = t_bat + 273.15
        arr = math.exp(ea * (1.0 / tk - 1.0 / 298.15))
        sfac = 1.0 + (0.8 * (0.2 - soc) / 0.2 if soc < 0.2 else 0.0) + (0.15 * (soc - 0.9) / 0.1 if soc > 0.9 else 0.0)
        r0 = r0_25 * arr * sfac
        fT = min(1.0, max(0.15, (t_bat + 10.0) / 25.0), max(0.1, (58.0 - t_bat) / 10.0))
        i_dis = 380.0 * fT * min(1.0, max(0.0, (soc_bms - 0.04) / 0.08))
        i_chg = 240.0 * fT * min(1.0, max(0.0, (0.985 - soc_bms) / 0.05))
        p_peak = u.motor_pmax_w if t_mot < 130.0 else max(u.motor_pcont_w, u.motor_pmax_w - (u.motor_pmax_w - u.motor_pcont_w) * (t_mot - 130.0) / 35.0)
        # standby loads (electric, on the pack)
        dcdc = u.dcdc_w * (1.0 + 0.12 * math.sin(2 * math.pi * t / 173.0) + 0.04 * noise_l[k])
        if v < 0.05:
            stop_t += DT
            if stop_t > 3.0:
                dcdc += 550.0                 # stop arm, red flashers, door motor at a pupil stop
        else:
            stop_t = 0.0
        pumps = u.pumps_w + (300.0 if t_mot > 70.0 or t_inv > 60.0 else 0.0)
        p_air -= 0.0012 * DT + 0.0
        if comp_on:
            p_air += 0.045 * DT
            if p_air >= 8.6:
                comp_on = False
        elif p_air <= 7.6:
            comp_on = True
        comp = u.compressor_w if comp_on else 0.0
        hvac = 0.0
        if hvac_on:
            q_load = 320.0 * (ambient - t_cab) + 1500.0 + 2400.0
            q_ac = min(16000.0, max(0.0, q_load + 2500.0 * (t_cab - 22.0)))
            cop = max(1.6, 3.3 - 0.06 * (ambient - 25.0))
            hvac = q_ac / cop + 450.0
            t_cab += (q_load - q_ac) * DT / 3.0e5
        p_acc = dcdc + pumps + u.blower_w * (1.6 if hvac_on else 1.0) + comp + hvac + acc_extra
        p_el_max = min(p_peak * 1.06, v_bat_prev * i_dis - p_acc)
        p_rg_max = min(regen_lim_w, v_bat_prev * i_chg + p_acc)
        wm_eff = w_m if w_m > 5.0 else 5.0
        t_m_cap = min(u.motor_tmax_nm, max(0.0, p_el_max) * 0.93 / wm_eff)
        fade = (v / KPH - u.regen_fade_lo_kph) / (u.regen_fade_hi_kph - u.regen_fade_lo_kph)
        fade = 0.0 if fade < 0.0 else (1.0 if fade > 1.0 else fade)
        t_rg_cap = min(u.motor_tmax_nm, max(0.0, p_rg_max) / 0.92 / wm_eff) * fade
        # pedal / brake from the force demand (rate limited)
        t_eng_path = 650.0 * gears[gear - 1] * (1.5 if not locked and v < 6.0 else 1.0)
        f_cap = (t_m_cap + t_eng_path) * fd / r
        p_tgt = f_dem / f_cap if f_dem > 0 else 0.0
        p_tgt = 1.0 if p_tgt > 1.0 else p_tgt
        b_tgt = -f_dem / (0.55 * G * mass) if f_dem < 0 else 0.0
        b_tgt = 1.0 if b_tgt > 1.0 else b_tgt
        dp = p_tgt - pedal
        pedal += 1.8 * DT if dp > 1.8 * DT else (-2.5 * DT if dp < -2.5 * DT else dp)
        db = b_tgt - brake
        brake += 2.5 * DT if db > 2.5 * DT else (-3.0 * DT if db < -3.0 * DT else db)
        t_os_dem = pedal * f_cap * r / fd
        f_neg = brake * 0.55 * G * mass
        # ================= transmission controller =================
        vmph = v / MPH
        load = pedal
        t_in_gear += DT
        if shifting:
            sh_t += DT
            if sh_t >= sh_T:
                shifting = False
                gear = gear_target
                t_in_gear = 0.0
        else:
            want = gear
            if gear < 5:
                lo_, hi_ = _UP[gear - 1]
                if vmph > lo_ + (hi_ - lo_) * load:
                    want = gear + 1
            if gear > 1:
                lo_, hi_ = _DOWN[gear - 2]
                if vmph < lo_ + (hi_ - lo_) * load:
                    want = gear - 1
            if want != gear and (t_in_gear > 2.0 or (want < gear and vmph < 3.0)):
                shifting = True
                sh_from = gear
                gear_target = want
                sh_t = 0.0
                sh_T = u.shift_time_s * (0.8 + 0.45 * load)
                locked = False                # the lockup clutch opens for every shift
                lu_ramp = -1.0
        # kinematic ratio this step
        if shifting:
            phase = sh_t / sh_T
            if phase < 0.35:
                g_kin = gears[sh_from - 1]
                phi = 1.0 - 0.35 * math.sin(math.pi * phase / 0.35) if tau_t_prev > 0 else 1.0
            else:
                s_ = (phase - 0.35) / 0.65
                g_kin = gears[sh_from - 1] + (gears[gear_target - 1] - gears[sh_from - 1]) * min(1.0, s_)
                phi = 1.0
            g_trq = g_kin * phi
        else:
            g_kin = gears[gear - 1]
            g_trq = g_kin
        sigma = slip_frac * min(1.0, max(0.0, tau_t_prev / 150.0)) if (slip_frac > 0 and not locked) else 0.0
        if locked and slip_frac > 0 and tau_t_prev > 0:
            sigma = slip_frac * min(1.0, tau_t_prev / 150.0)
        rho_new = g_kin * (1.0 + sigma)
        shift_k = 0.0
        slip_k = 0.0
        if rho_new != rho:
            # inelastic impulse: the turbine (and a locked engine) re-geared to the output shaft
            j_ring = J_t + (J_e if locked else 0.0)
            m_rest = mass + m_rot
            w_ring = rho * w_os
            m_new = j_ring * (rho_new * fd / r) ** 2
            ke_b = 0.5 * (m_rest + j_ring * (rho * fd / r) ** 2) * v * v
            p_mom = m_rest * v + j_ring * w_ring * rho_new * fd / r
            v_n = p_mom / (m_rest + m_new)
            ke_a = 0.5 * (m_rest + m_new) * v_n * v_n
            dke = ke_b - ke_a
            if abs(rho_new - g_kin) > 1e-12 or sigma > 0:
                slip_k += dke
            else:
                shift_k += dke
            v = v_n
            rho = rho_new
            w_os = v / r * fd
            w_m = w_os * u.motor_reduction
        w_t = rho * w_os
        # lockup schedule
        lu_ok = (not shifting) and ((gear == 3 and vmph > 21.0) or gear >= 4) and t_in_gear > 0.8
        lu_keep = (not shifting) and gear >= 3 and vmph > 17.5
        if locked and not lu_keep:
            locked = False
            lu_ramp = -1.0
        if not locked:
            if lu_ok:
                lu_cond_t += DT
                if lu_ramp < 0 and lu_cond_t > 0.6:
                    lu_ramp = 0.0
            else:
                lu_cond_t = 0.0
                lu_ramp = -1.0
        # ================= engine command =================
        t_fr_nom = vd4pi * 1e5 * (0.90 + 0.15 * (w_e / RPM / 1000.0) + 0.05 * (w_e / RPM / 1000.0) ** 2)
        visc = 1.0 + 0.007 * max(0.0, 90.0 - t_oil)
        t_fric = t_fr_nom * u.fmep_scale * visc
        t_pump = 4.0 + 0.02 * w_e
        t_acc_e = u.engine_acc_w / max(w_e, 30.0)
        t_loss = t_fric + t_pump + t_acc_e
        t_emax = _interp(w_e / RPM, _TQ_RPM, _TQ_MAX)
        if soc_bms < 0.16:
            cs_mode = True
        elif soc_bms > 0.22:
            cs_mode = False
        if t_os_dem > 0.92 * t_m_cap or (cs_mode and t_os_dem > 0):
            excess = t_os_dem - (0.92 * t_m_cap if not cs_mode else 0.3 * t_m_cap)
            te_req = max(0.0, excess) / (g_kin * (1.0 if locked else 1.4))
        else:
            te_req = 0.0
        te_req = min(te_req, t_emax)
        dte = te_req - te_cmd
        te_cmd += 900.0 * DT if dte > 900.0 * DT else (-1500.0 * DT if dte < -1500.0 * DT else dte)
        # ================= converter / lockup / engine dynamics =================
        w_t0 = w_t
        if locked:
            tau_i = tau_t = 0.0
            regime = 0
            if te_cmd > 1.0:
                t_ind = te_cmd + t_loss
            elif eng_brake and w_e > w_idle + 5.0:
                t_ind = 0.0                   # fuel cut: the driveline drags the engine
            else:
                t_ind = t_loss                # torque-neutral engine (fuelled to zero brake torque)
            t_ind = min(t_ind, t_emax + t_loss)
            t_e_brake = t_ind - t_loss
            t_in_trans = t_e_brake            # engine torque straight into the transmission
            t_c = 0.0
        else:
            tau_i, tau_t, regime = tc.torques(w_e, w_t, real_overrun, u.k_scale)
            t_c = 0.0
            if lu_ramp >= 0.0:
                lu_ramp = min(1.0, lu_ramp + DT / 0.7)
                slip = w_e - w_t
                t_c = (1.0 if slip > 0 else -1.0) * 1400.0 * lu_ramp * min(1.0, abs(slip) / 8.0 + 0.15)
            t_in_trans = tau_t + t_c
            # engine speed: semi-implicit idle governor / torque command
            kp = 18.0
            if te_cmd > 1.0:
                t_ind = min(te_cmd + t_loss, t_emax + t_loss)
                w_e1 = w_e + DT / J_e * (t_ind - t_loss - tau_i - t_c)
                gov_i = 0.0
            else:
                base = t_loss + gov_i
                w_e1 = (w_e + DT / J_e * (base + kp * w_idle - t_loss - tau_i - t_c)) / (1.0 + DT * kp / J_e)
                t_ind = base + kp * (w_idle - w_e1)
                floor = -1e9 if idle_hold else 0.0
                cap = t_emax + t_loss
                if t_ind < floor or t_ind > cap:
                    t_ind = floor if t_ind < floor else cap
                    w_e1 = w_e + DT / J_e * (t_ind - t_loss - tau_i - t_c)
                gov_i += 6.0 * (w_idle - w_e1) * DT
                gov_i = max(-40.0, min(40.0, gov_i))
            t_e_brake = t_ind - t_loss
        # ================= transmission output torque =================
        spin = (2.5 + 0.012 * w_os) * min(1.0, w_os / 2.0)
        l_gear = (spin + _GEAR_LOAD_LOSS[(gear_target if shifting and g_kin != gears[sh_from - 1] else gear) - 1]
                  * g_trq * abs(t_in_trans) * min(1.0, w_os / 2.0)) * u.gear_loss_scale
        t_to = g_trq * t_in_trans - l_gear
        l_ret = ret_spin * min(1.0, w_os / 5.0)
        # ================= motor torque =================
        if pedal > 0.0 and t_os_dem > 0.0:
            t_m = t_os_dem - t_to
            if t_m > t_m_cap:
                t_m = t_m_cap
            elif t_m < -t_rg_cap:
                t_m = -t_rg_cap
        else:
            t_neg = -f_neg * r / fd          # desired (negative) output-shaft torque
            t_m = t_neg - t_to
            if t_m > 0.0:
                t_m = 0.0 if v < 0.05 else min(t_m, t_m_cap)
            if t_m < -t_rg_cap:
                t_m = -t_rg_cap
        if v <= 0.0 and t_m < 0.0:
            t_m = 0.0
        # exact electric regen cap at the pack side (motor DC power >= -limit)
        # (losses evaluated at the start speed)
        # ================= vehicle =================
        th = grade_fn(x) if grade_amp > 0 else 0.0
        cth = 1.0 / math.sqrt(1.0 + th * th)
        sth = th * cth
        f_roll_c = mass * G * crr * (0.9 + 0.2 * v / 22.35) * cth
        va = v + wind
        f_aero = 0.5 * rho_air * cda * va * abs(va)
        f_gr = mass * G * sth
        t_os = t_to + t_m - l_ret
        l_fd = (0.022 * fd * abs(t_os) + 18.0 + 0.1 * v / r) * min(1.0, v / 0.3)
        f_trac = (fd * t_os - l_fd) / r
        f_fb = 0.0
        if not (pedal > 0.0 and t_os_dem > 0.0):
            f_fb = f_neg + f_trac if f_neg + f_trac > 0 else 0.0
            if v <= 0.0:
                f_fb = 0.55 * G * mass * max(brake, 0.3)
        f_dr = drag_n if v > 0.0 else 0.0
        m_eq = m_eq_of(rho, locked)
        if v <= 0.0:
            f_drive = f_trac - f_gr
            f_stat = f_roll_c + f_fb + (drag_n if drag_n > 0 else 0.0)
            if abs(f_drive) <= f_stat or f_drive < 0:
                acc = 0.0
                v1 = 0.0
                f_fb_eff = 0.0
                f_roll = 0.0
                f_dr_eff = 0.0
                f_aero = 0.0 if wind == 0 else f_aero
            else:
                f_net = f_drive - f_roll_c - f_aero - f_fb - f_dr
                acc = f_net / m_eq
                v1 = v + acc * DT
                f_fb_eff, f_roll, f_dr_eff = f_fb, f_roll_c, f_dr
                if v1 < 0.0:
                    v1 = 0.0
                    acc = 0.0
                    f_fb_eff = f_drive - f_roll_c - f_aero - f_dr
        else:
            f_net = f_trac - f_roll_c - f_aero - f_gr - f_fb - f_dr
            acc = f_net / m_eq
            v1 = v + acc * DT
            f_fb_eff, f_roll, f_dr_eff = f_fb, f_roll_c, f_dr
            if v1 < 0.0:
                v1 = 0.0
                acc = -v / DT
                # what stopped it: the brake if applied, else rolling resistance
                excess = f_net - m_eq * acc
                if f_fb > 0:
                    f_fb_eff = f_fb + excess
                else:
                    f_roll = f_roll_c + excess
        vm = 0.5 * (v + v1)
        w_os_m = vm / r * fd
        w_m_m = w_os_m * u.motor_reduction
        w_t_m = rho * w_os_m
        # engine update and mid speed
        if locked:
            w_e1 = rho * v1 / r * fd
            w_e_m = w_t_m
        else:
            w_e_m = 0.5 * (w_e + w_e1)
            if lu_ramp >= 0.0:
                w_t1 = rho * v1 / r * fd
                if (w_e1 - w_t1) * (w_e - w_t0) <= 0.0 or abs(w_e1 - w_t1) < 4.0:
                    lock_now = True
                else:
                    lock_now = False
            else:
                lock_now = False
        # ================= motor electric =================
        i_q = abs(t_m) / kt * (max(1.0, w_m / w_base) ** 0.5)
        if w_m < 1.0 and abs(t_m) < 0.5:
            i_ph = 0.0
        else:
            i_mag = 45.0 if w_m < w_base else 45.0 * w_base / w_m
            i_ph = math.sqrt(i_q * i_q + i_mag * i_mag)
        rph = 0.011 * (1.0 + 0.00393 * (t_mot - 20.0))
        p_cu = 3.0 * i_ph * i_ph * rph
        p_fe, p_wind = _speed_losses(w_m_m, t_m)
        p_inv = 60.0 + (60.0 + 1.9 * i_ph * (v_bat_prev / 350.0) + 3.0 * 0.0022 * i_ph * i_ph if i_ph > 0 else 0.0)
        p_mloss = (p_cu + p_fe + p_wind + p_inv) * mlf
        p_mech = t_m * w_m_m
        p_mel = p_mech + p_mloss
        if p_mel < -p_rg_max and t_m < 0.0 and w_m_m > 1.0:
            # the pack-side regen limit: cut the regen torque (friction brakes take the rest next step)
            t_m_new = (-p_rg_max - p_mloss) / w_m_m
            t_m_new = min(0.0, max(t_m, t_m_new))
            d_f = (t_m_new - t_m) * fd / r
            t_m = t_m_new
            # re-solve this step's vehicle with the smaller regen (the brake blends in next step)
            f_net2 = (d_f / m_eq) * DT
            v1 = v1 + f_net2
            if v1 < 0.0:
                v1 = 0.0
            vm = 0.5 * (v + v1)
            acc = (v1 - v) / DT
            # recompute everything that depends on vm or on t_m
            w_os_m = vm / r * fd
            w_m_m = w_os_m * u.motor_reduction
            w_t_m = rho * w_os_m
            if locked:
                w_e1 = rho * v1 / r * fd
                w_e_m = w_t_m
            t_os = t_to + t_m - l_ret
            l_fd = (0.022 * fd * abs(t_os) + 18.0 + 0.1 * v / r) * min(1.0, v / 0.3)
            f_trac = (fd * t_os - l_fd) / r
            p_fe, p_wind = _speed_losses(w_m_m, t_m)
            p_mloss = (p_cu + p_fe + p_wind + p_inv) * mlf
            p_mech = t_m * w_m_m
            p_mel = p_mech + p_mloss
            # close the vehicle balance with the friction-brake / road terms at this v1
            f_fb_eff = f_trac - f_roll - f_aero - f_gr - f_dr_eff - m_eq * acc
            if f_fb_eff < 0.0:
                f_fb_eff = 0.0
                acc = (f_trac - f_roll - f_aero - f_gr - f_dr_eff) / m_eq
                v1 = max(0.0, v + acc * DT)
                vm = 0.5 * (v + v1)
                acc = (v1 - v) / DT
                f_fb_eff = f_trac - f_roll - f_aero - f_gr - f_dr_eff - m_eq * acc
                w_os_m = vm / r * fd
                w_m_m = w_os_m * u.motor_reduction
                w_t_m = rho * w_os_m
                if locked:
                    w_e1 = rho * v1 / r * fd
                    w_e_m = w_t_m
                p_fe, p_wind = _speed_losses(w_m_m, t_m)
                p_mloss = (p_cu + p_fe + p_wind + p_inv) * mlf
                p_mech = t_m * w_m_m
                p_mel = p_mech + p_mloss
        # ================= battery =================
        p_term = p_mel + p_acc
        vth = ocv - v1c - v2c
        disc = vth * vth - 4.0 * r0 * p_term
        if disc < 0.0:
            disc = 0.0
        i_b = (vth - math.sqrt(disc)) / (2.0 * r0)
        v_term = vth - i_b * r0
        p_term = v_term * i_b               # equal to the demand unless clipped
        r1 = r1_25 * arr * sfac
        r2 = r2_25 * arr * sfac
        e1 = math.exp(-DT / tau1)
        e2 = math.exp(-DT / tau2)
        v1c = v1c * e1 + i_b * r1 * (1.0 - e1)
        v2c = v2c * e2 + i_b * r2 * (1.0 - e2)
        q_bat = (i_b * i_b * r0 + v1c * v1c / r1 + v2c * v2c / r2)
        soc -= i_b * DT / cap_as
        i_meas_bms = i_b * u.bms_current_gain + u.bms_current_offset_a
        soc_bms -= i_meas_bms * DT / cap_as
        if abs(i_b) < 2.0 and stop_t > 60.0:          # rest: the BMS nudges its estimate towards the OCV
            soc_bms += (soc - soc_bms) * DT / 900.0
        chiller = t_bat > 32.0
        t_bat += DT * (q_bat - 25.0 * (t_bat - ambient) - (220.0 * (t_bat - 26.0) if chiller else 0.0)) / (2.7e5)
        # ================= thermal: motor, inverter, oil =================
        t_cool = 45.0 if ambient < 30 else ambient + 15.0
        t_mot += DT * ((p_cu + p_fe + p_wind) * mlf - (t_mot - t_cool) / 0.022) / 2.5e4
        t_inv += DT * (p_inv * mlf - (t_inv - t_cool) / 0.018) / 6.0e3
        # fuel: indicated efficiency falls at light load
        ti_pos = t_ind if t_ind > 0.0 else 0.0
        p_ind = ti_pos * w_e_m
        eta_i = 0.46 * (1.0 - 0.35 * math.exp(-ti_pos / 120.0))
        p_fuel = p_ind / eta_i if p_ind > 0 else 0.0
        q_oil = 0.28 * p_fuel + 0.5 * t_fric * w_e_m * (1.0 if ti_pos <= 0.0 else 0.0)
        t_oil += DT * (q_oil - 18.0 * (t_oil - ambient) - (900.0 * (t_oil - 88.0) if t_oil > 88.0 else 0.0)) / 1.6e5
        # ================= ledger =================
        E["battery_chemical"] += ocv * i_b * DT
        E["battery_terminal"] += p_term * DT
        E["battery_internal_loss"] += (ocv - v_term) * i_b * DT
        E["accessories_electric"] += p_acc * DT
        E["hvac_electric"] += hvac * DT
        E["accessory_effect_electric"] += acc_extra * DT
        E["motor_electric"] += p_mel * DT
        E["motor_losses"] += p_mloss * DT
        E["motor_mechanical"] += p_mech * DT
        if p_mel < 0:
            E["regen_electric"] += -p_mel * DT
        E["engine_fuel"] += p_fuel * DT
        E["engine_indicated_work"] += p_ind * DT
        if t_ind < 0.0:
            E["engine_idle_hold"] += -t_ind * w_e_m * DT
        E["engine_friction"] += t_fric * w_e_m * DT
        E["engine_accessories"] += t_acc_e * w_e_m * DT
        E["trans_pump"] += t_pump * w_e_m * DT
        if t_e_brake < 0.0 and ti_pos <= 0.0:
            E["engine_braking"] += -t_e_brake * w_e_m * DT
        if not locked:
            E["converter_loss"] += (tau_i * w_e_m - tau_t * w_t_m) * DT
            E["lockup_clutch_loss"] += t_c * (w_e_m - w_t_m) * DT
        # turbine-to-output: torque-phase dip and worn-clutch slip (exact split of tau*(rho - g_trq))
        p_gap = t_in_trans * (rho - g_trq) * w_os_m
        if sigma > 0.0:
            p_slip = t_in_trans * g_kin * sigma * w_os_m
        else:
            p_slip = 0.0
        E["clutch_slip_loss"] += p_slip * DT + slip_k
        E["shift_loss"] += (p_gap - p_slip) * DT + shift_k
        E["gear_loss"] += l_gear * w_os_m * DT
        E["retarder_spin_loss"] += l_ret * w_os_m * DT
        E["final_drive_loss"] += l_fd * vm / r * DT
        E["rolling_resistance"] += f_roll * vm * DT
        E["aero_drag"] += f_aero * vm * DT
        E["grade_potential"] += f_gr * vm * DT
        E["friction_brakes"] += f_fb_eff * vm * DT
        E["brake_drag"] += f_dr_eff * vm * DT
        if f_trac > 0:
            E["traction_energy"] += f_trac * vm * DT
        # ================= record =================
        sw = 1 if (brake > 0.08 or (v <= 0.0 and vp < 0.05)) else 0
        hm = 3 if (t_m < -5.0) else (2 if cs_mode else 1)
        ap["time_s"](t)
        ap["speed"](v)
        ap["speed_ref"](vr)
        ap["accel"](acc)
        ap["distance_m"](x)
        ap["grade"](th)
        ap["altitude_m"](alt_fn(x) if grade_amp > 0 else 0.0)
        ap["gear"](gear if not (shifting and g_kin != gears[sh_from - 1]) else gear_target)
        ap["gear_selected"](gear_target if shifting else gear)
        ap["gear_ratio"](rho)
        ap["shift_in_process"](1 if shifting else 0)
        ap["lockup"](1 if locked else 0)
        ap["engine_speed_rpm"](w_e / RPM)
        ap["engine_torque_nm"](t_e_brake)
        ap["engine_indicated_torque_nm"](ti_pos)
        ap["engine_demand_torque_nm"](te_cmd + t_loss if te_cmd > 1.0 else ti_pos)
        ap["engine_friction_torque_nm"](t_fr_nom * (1.0 + 0.008 * max(0.0, 90.0 - t_oil)))
        ap["oil_temp_c"](t_oil)
        ap["turbine_speed_rpm"](w_t / RPM)
        ap["turbine_torque_nm"](t_in_trans)
        ap["converter_regime"](regime)
        ap["converter_loss_w"](tau_i * w_e_m - tau_t * w_t_m if not locked else 0.0)
        ap["output_speed_rpm"](w_os / RPM)
        ap["motor_speed_rpm"](w_m / RPM)
        ap["motor_torque_nm"](t_m)
        ap["motor_current_a"](i_ph)
        ap["motor_loss_w"](p_mloss)
        ap["dc_bus_voltage_v"](v_term - 0.004 * i_b)
        ap["battery_voltage_v"](v_term)
        ap["battery_current_a"](i_b)
        ap["battery_soc"](soc)
        ap["bms_soc"](soc_bms)
        ap["battery_temp_c"](t_bat)
        ap["motor_temp_c"](t_mot)
        ap["inverter_temp_c"](t_inv)
        ap["ambient_c"](ambient)
        ap["cabin_temp_c"](t_cab if hvac_on else 21.0)
        ap["pedal"](pedal)
        ap["brake"](brake)
        ap["brake_switch"](sw)
        ap["friction_brake_n"](f_fb_eff)
        ap["accessory_w"](p_acc)
        ap["hvac_w"](hvac)
        ap["hybrid_mode"](hm)
        ap["fuel_w"](p_fuel)
        if vr > 0.5 or v > 0.5:
            gsum_err2 += (v - vr) ** 2
            ng_err += 1
        # ================= advance =================
        tau_t_prev = t_in_trans
        v_bat_prev = v_term
        x += vm * DT
        v = v1
        w_e = w_e1
        # air use by braking (brake chamber fills) and doors at stops
        if brake > 0.05:
            p_air -= 0.004 * brake * DT
        if not locked and lu_ramp >= 0.0 and lock_now:
            # the lockup clutch closes: engine joins the turbine (inelastic, momentum kept)
            m_rest = m_eq_of(rho, False)
            m_e = J_e * (rho * fd / r) ** 2
            ke_b = 0.5 * m_rest * v * v + 0.5 * J_e * w_e * w_e
            v_n = (m_rest * v + J_e * w_e * rho * fd / r) / (m_rest + m_e)
            ke_a = 0.5 * (m_rest + m_e) * v_n * v_n
            E["lockup_clutch_loss"] += ke_b - ke_a
            v = v_n
            w_e = rho * v / r * fd
            locked = True
            lu_ramp = -1.0
        if v <= 0.0:
            v = 0.0

    ke1 = kinetic()
    E["kinetic_change"] = ke1 - ke0
    sources = E["battery_chemical"] + E["engine_indicated_work"]
    sinks = (E["battery_internal_loss"] + E["accessories_electric"] + E["motor_losses"] + E["engine_friction"]
             + E["engine_accessories"] + E["trans_pump"] + E["engine_idle_hold"] + E["converter_loss"]
             + E["lockup_clutch_loss"] + E["shift_loss"] + E["clutch_slip_loss"] + E["gear_loss"]
             + E["final_drive_loss"] + E["retarder_spin_loss"] + E["rolling_resistance"] + E["aero_drag"]
             + E["grade_potential"] + E["friction_brakes"] + E["brake_drag"] + E["kinetic_change"])
    E["closure_residual"] = sources - sinks
    trace = pd.DataFrame({k: np.asarray(c) for k, c in cols.items()})
    dist = float(trace["distance_m"].iloc[-1])
    info = {"distance_m": dist, "duration_s": float(tt[-1]), "dt_s": DT, "ambient_c": ambient, "wind_m_s": wind,
            "speed_rms_err_m_s": math.sqrt(gsum_err2 / max(ng_err, 1)), "cycle": cycle.name,
            "soc_start": u.soc0, "soc_end": soc, "final_drive": fd, "mass_kg": mass}
    return TripResult(trace, E, cycle.name, u, eff, int(seed), info)
