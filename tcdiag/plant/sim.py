"""The forward, driver-in-the-loop simulation of the hybrid school bus (fixed step, 20 ms).

The time loop is plain Python on floats (numpy scalars are slower per operation); tables are looked
up on uniform grids. Every energy flow is integrated in the loop on the same step values, each term
on its own, so the trip's energy balance can be closed (docs/plant.md, "Energy ledger").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from .converter import tables
from .effects import resolve_effects
from .routes import MPH, Cycle, hills
from .unit import Unit, air_density

G = 9.80665
RPM = math.pi / 30.0


@dataclass
class TripResult:
    """What simulate_trip returns: the physical trace, the energy ledger, and what was run."""
    trace: pd.DataFrame
    ledger: dict
    unit: Unit
    effects: dict
    cycle: Cycle
    seed: int
    dt: float

    @property
    def duration_s(self) -> float:
        return float(self.trace["time_s"].iloc[-1])


def _ocv_shape(s: float) -> float:
    """Normalized Li-ion (NMC/graphite) pack OCV shape on SOC 0..1: steep knee when empty, a slope
    through the middle, a rise when full (docs/plant.md)."""
    s = 0.0 if s < 0.0 else (1.0 if s > 1.0 else s)
    return 0.13 * (1.0 - math.exp(-s / 0.045)) + 0.70 * s + 0.17 * s ** 6


def _interp_uniform(tab, n, x):
    """Linear interpolation of tab (n+1 points on [0, 1]) at x in [0, 1]."""
    if x <= 0.0:
        return tab[0]
    if x >= 1.0:
        return tab[n]
    f = x * n
    k = int(f)
    a = f - k
    return tab[k] + (tab[k + 1] - tab[k]) * a


def simulate_trip(cycle: Cycle, unit: Unit, effects: dict | None = None, seed: int = 0, dt: float = 0.02,
                  trace_every: int = 1) -> TripResult:
    """Drive ``cycle`` with ``unit`` and the given effects; deterministic for a seed.

    effects: {name: {param: value}} (see tcdiag.plant.EFFECTS); a bus with none is clean."""
    eff = resolve_effects(effects)
    if not isinstance(cycle, Cycle):
        t_in, v_in = (np.asarray(a, float) for a in cycle)  # (time_s, speed_mps) arrays
        if t_in.ndim != 1 or t_in.shape != v_in.shape or t_in.size < 2 or np.any(np.diff(t_in) <= 0) or np.any(v_in < 0):
            raise ValueError("cycle: time_s must increase and speed_mps be >= 0, equal lengths")
        cycle = Cycle("custom", t_in - t_in[0], v_in)
    rng = np.random.default_rng(seed)
    u = unit
    # ---- effects as physical changes of the unit / controller
    mass = u.mass_kg + eff.get("payload_mass", {}).get("kg", 0.0)
    crr = eff["rolling_resistance"]["crr"] if "rolling_resistance" in eff else u.crr
    cda = eff["aero_drag"]["cda_m2"] if "aero_drag" in eff else u.cda_m2
    fd = eff["final_drive"]["ratio"] if "final_drive" in eff else u.final_drive
    rfac = eff.get("battery_resistance", {}).get("factor", 1.0)
    lf_m = eff.get("motor_degradation", {}).get("loss_factor", 1.0)
    regen_kw = eff["regen_limit"]["kw"] if "regen_limit" in eff else u.regen_max_kw
    acc_kw = eff.get("accessory_load", {}).get("kw", 0.0)
    drag_n = eff.get("brake_drag", {}).get("force_n", 0.0)
    ambient = eff["hvac_ambient"]["ambient_c"] if "hvac_ambient" in eff else u.ambient_c
    hvac_on = "hvac_ambient" in eff
    phys_overrun = "converter_overrun" in eff
    eng_brake = "engine_braking" in eff
    ret_nm = eff["engine_braking"]["retarder_spin_nm"] if eng_brake else u.retarder_spin_nm
    cs = eff.get("control_strategy")
    start_stop = bool(cs and cs["start_stop"])
    assist_thr = cs["assist_threshold"] if cs else 0.92
    rho = air_density(ambient)
    # grade profile
    cyc = cycle
    if "road_grade" in eff:
        dist = float(np.trapezoid(cyc.speed_mps, cyc.time_s))
        gx, gg = hills(np.random.default_rng([seed, 7]), dist, eff["road_grade"]["amplitude_pct"])
        cyc = cyc.with_grade(gx, gg)
    gx_l = cyc.grade_x_m.tolist()
    gg_l = cyc.grade_frac.tolist()
    g_dx = gx_l[1] - gx_l[0] if len(gx_l) > 1 else 1e7
    graded = bool(np.any(cyc.grade_frac != 0))

    # ---- constants
    rw = u.wheel_radius_m
    ratios = list(u.gear_ratios)
    geff = list(u.gear_eff)
    up_mps = [x * MPH for x in u.upshift_mph]
    dn_mps = [x * MPH for x in u.downshift_mph]
    lk_on = u.lockup_on_mph * MPH
    lk_off = u.lockup_off_mph * MPH
    w_idle = u.idle_rpm * RPM
    w_gov = u.governed_rpm * RPM
    Je = u.j_engine_kgm2
    Jt = u.j_turbine_kgm2
    m_base = mass + u.j_wheels_kgm2 / rw ** 2 + (u.j_driveshaft_kgm2 + u.j_motor_kgm2) * (fd / rw) ** 2
    vd = u.displacement_l * 1e-3
    fm_k = vd / (4 * math.pi) * 1e5  # N.m per bar of mean effective pressure (four-stroke)
    mt_rpm = list(u.max_torque_rpm)
    mt_nm = list(u.max_torque_nm)
    T = tables()
    tn = T.n
    dci, dct = T.drive_ci, T.drive_ct
    otab = T.over_phys if phys_overrun else T.over_adv
    eta_fd = u.final_drive_eff
    # motor
    kt = u.motor_kt_nm_per_a / math.sqrt(eff.get("motor_degradation", {}).get("loss_factor", 1.0))
    t_mmax = u.motor_max_torque_nm
    p_mpk = u.motor_peak_kw * 1e3
    w_base = p_mpk / t_mmax
    # battery
    q_as = u.capacity_kwh * 1e3 / ((u.ocv_empty_v + u.ocv_full_v) / 2) * 3600.0  # A.s
    v_e, v_span = u.ocv_empty_v + u.ocv_offset_v, u.ocv_full_v - u.ocv_empty_v
    r0_25, r1_25 = u.r0_ohm * rfac, u.r1_ohm * rfac
    c1 = u.tau1_s / u.r1_ohm
    # driver (knows a nominal bus, not this one)
    m_drv = 12000.0 * 1.04
    kp_drv, ki_drv = 0.9, 0.12
    t_prev = 0.7 + 0.3 * rng.random()
    react = 0.25
    # ---- cycle lookups on the step grid
    t_end = float(cyc.time_s[-1])
    n = int(t_end / dt) + 1
    tg = np.arange(n) * dt
    vref_prev = np.interp(tg + t_prev, cyc.time_s, cyc.speed_mps).tolist()
    aref = ((np.interp(tg + t_prev + 0.5, cyc.time_s, cyc.speed_mps) - np.interp(tg + t_prev - 0.5, cyc.time_s, cyc.speed_mps))).tolist()
    vcyc = np.interp(tg, cyc.time_s, cyc.speed_mps).tolist()
    ou = 0.0
    nz = rng.normal(0, 1, n).tolist()
    nz2 = rng.normal(0, 1, n).tolist()

    # ---- state
    v = 0.0
    x = 0.0
    h = 0.0
    gear = 1
    shifting = False
    s_el = 0.0
    r_from = r_to = ratios[0]
    t_in_gear = 10.0
    locked = False
    lk_timer = 0.0
    we = w_idle
    eng_on = True
    neutral = False
    eng_off_timer = 0.0
    start_timer = -1.0
    gov_i = 80.0
    soc = u.soc_initial
    v1 = 0.0
    tb = ambient + 3.0 if hvac_on else 25.0
    tm = tb + 5.0
    ti_c = tb + 3.0
    di = 0.0
    acc = 0.0
    brk = 0.3
    acc_lag = 0.0
    brk_lag = 0.3
    air_bar = 8.0
    comp_on = False
    hv_on = False
    hv_t = 0.0
    dcdc = 0.0
    prev_brk_on = False
    w_t_free = 0.0  # turbine speed in neutral (spinning down)
    assist_on = False
    sustain = False
    assist_t = 0.0
    eng_dem_frac = 0.0

    L = dict(battery_terminal_wh=0.0, battery_cell_wh=0.0, battery_r0_wh=0.0, battery_r1_wh=0.0, battery_c1_wh=0.0,
             coulombic_loss_wh=0.0, fuel_g=0.0, fuel_energy_wh=0.0, engine_indicated_wh=0.0, engine_thermal_wh=0.0,
             engine_friction_wh=0.0, engine_braking_wh=0.0, idle_hold_wh=0.0, engine_kinetic_wh=0.0,
             converter_loss_wh=0.0, converter_overrun_loss_wh=0.0, converter_drive_loss_wh=0.0, overrun_drag_wh=0.0,
             overrun_engine_braking_wh=0.0, lockup_engine_braking_wh=0.0, gear_loss_wh=0.0,
             shift_clutch_wh=0.0, trans_spin_wh=0.0, retarder_spin_wh=0.0, final_drive_loss_wh=0.0, motor_loss_wh=0.0,
             motor_mech_out_wh=0.0, motor_regen_wh=0.0, aux_wh=0.0, accessory_wh=0.0, hvac_wh=0.0, starter_wh=0.0,
             aero_wh=0.0, rolling_wh=0.0, grade_wh=0.0, brake_drag_wh=0.0, friction_brake_wh=0.0, vehicle_kinetic_wh=0.0,
             traction_wh=0.0, traction_accel_wh=0.0, overrun_time_s=0.0, lockup_time_s=0.0, engine_off_time_s=0.0,
             shortfall_time_s=0.0)
    J2WH = 1.0 / 3600.0
    rows = []
    m_eq = m_base + Jt * (ratios[0] * fd / rw) ** 2
    r_prev = ratios[0]
    v_dc_prev = u.ocv_empty_v + (u.ocv_full_v - u.ocv_empty_v) * _ocv_shape(u.soc_initial)

    for k in range(n):
        t = k * dt
        # ---------------- driver: preview PI with feed-forward, reaction lag, pedal rate limits
        vr = vref_prev[k]
        ou += (-ou / 20.0) * dt + 0.035 * nz2[k] * math.sqrt(dt)  # slow attention drift, m/s
        vr_d = vr + (ou if vr > 1.0 else 0.0)
        stop = vr < 0.05 and v < 0.4
        e = vr_d - v
        if stop:
            di = 0.0
            acc_c, brk_c = 0.0, 0.35
        else:
            a_des = 0.85 * aref[k] + kp_drv * e + ki_drv * di
            f_est = m_drv * a_des + 0.008 * m_drv * G + 0.5 * 1.2 * 4.9 * v * v
            f_scale = min(7400.0, 118000.0 / max(v, 1.0))
            ucmd = f_est / f_scale
            if ucmd > 0.0:
                acc_c, brk_c = min(ucmd, 1.0), 0.0
            elif ucmd > -0.04:
                acc_c, brk_c = 0.0, 0.0
            else:
                acc_c, brk_c = 0.0, min(-ucmd * f_scale / (0.5 * m_drv * G), 1.0)
            if -1.0 < ucmd < 1.0:
                di += e * dt
                di = max(-3.0, min(3.0, di))
        # reaction lag then pedal rate limits
        acc_lag += (acc_c - acc_lag) * dt / react
        brk_lag += (brk_c - brk_lag) * dt / react
        da = acc_lag - acc
        acc += max(-3.0 * dt, min(1.6 * dt, da))
        db = brk_lag - brk
        brk += max(-4.0 * dt, min(2.5 * dt, db))
        acc = 0.0 if acc < 0.0 else (1.0 if acc > 1.0 else acc)
        brk = 0.0 if brk < 0.0 else (1.0 if brk > 1.0 else brk)
        brk_on = brk > 0.02

        # ---------------- kinematics
        w_out = v / rw * fd  # transmission output = motor shaft (reduction 1)
        # grade
        gi = int(x / g_dx)
        if gi >= len(gg_l) - 1:
            grade = gg_l[-1]
        else:
            a_ = (x - gi * g_dx) / g_dx
            grade = gg_l[gi] + (gg_l[gi + 1] - gg_l[gi]) * a_
        cth = 1.0 / math.sqrt(1.0 + grade * grade)
        sth = grade * cth

        # ---------------- transmission: shift schedule (speed and pedal), shift in progress, lockup
        t_in_gear += dt
        if shifting:
            s_el += dt
            if s_el >= u.shift_time_s:
                shifting = False
                t_in_gear = 0.0
        if not shifting and not neutral:
            pf = 1.0 + 0.55 * acc
            if gear < 5 and t_in_gear > u.min_time_in_gear_s and v > up_mps[gear - 1] * pf:
                shifting, s_el, r_from, r_to = True, 0.0, ratios[gear - 1], ratios[gear]
                gear += 1
            elif gear > 1 and (v < dn_mps[gear - 2] * (1.0 + 0.35 * acc)) and t_in_gear > 0.8:
                shifting, s_el, r_from, r_to = True, 0.0, ratios[gear - 1], ratios[gear - 2]
                gear -= 1
        if v < 0.05 and not shifting:
            gear = 1
            r_from = r_to = ratios[0]
        if shifting:
            sp = s_el / u.shift_time_s
            r = r_from + (r_to - r_from) * sp * sp * (3.0 - 2.0 * sp)
            dip = 1.0 - 0.4 * math.sin(math.pi * sp)
        else:
            r = ratios[gear - 1]
            dip = 1.0
        ge = geff[gear - 1]
        # lockup with hysteresis and delay
        if locked and (v < lk_off or gear < u.lockup_min_gear or shifting or neutral):
            # the clutch opens: the engine leaves the vehicle's inertia at its speed (no loss)
            k_p = r_prev * fd / rw
            m_eq -= Je * k_p * k_p
            L["engine_kinetic_wh"] += 0.5 * Je * we * we * J2WH
            L["vehicle_kinetic_wh"] -= 0.5 * Je * k_p * k_p * v * v * J2WH
            locked = False
            lk_timer = 0.0
        elif not locked and gear >= u.lockup_min_gear and v > lk_on and not shifting and not neutral and eng_on:
            lk_timer += dt
        else:
            lk_timer = 0.0

        # ---------------- hybrid controller
        # motor torque limits: rating curve, then BMS
        wm = w_out
        t_lim_m = t_mmax if wm <= w_base else p_mpk / wm
        ocv = v_e + v_span * _ocv_shape(soc)
        tk = tb + 273.15
        r_t = math.exp(3300.0 * (1.0 / tk - 1.0 / 298.15))
        r_s = 1.0 + (0.9 * (0.2 - soc) / 0.2 if soc < 0.2 else 0.0) + (0.15 * (soc - 0.9) / 0.1 if soc > 0.9 else 0.0)
        r0 = r0_25 * r_t * r_s
        r1 = r1_25 * r_t * r_s
        der_d = 1.0 if soc > 0.15 else max(0.0, (soc - 0.05) / 0.10)
        der_c = 1.0 if soc < 0.92 else max(0.05, (1.0 - soc) / 0.08)
        if tb < 5.0:
            der_c *= max(0.1, (tb + 10.0) / 15.0)
            der_d *= max(0.3, (tb + 20.0) / 25.0)
        vo = ocv - v1
        i_dis = min(u.i_discharge_max_a * der_d, (vo - u.v_min_v) / r0)
        i_chg = min(u.i_charge_max_a * der_c, (u.v_max_v - vo) / r0)
        p_dis = i_dis * (vo - i_dis * r0)
        p_chg = i_chg * (vo + i_chg * r0)

        # electric standby / accessories (W)
        dcdc += (-(dcdc) / 30.0) * dt + 25.0 * nz[k] * math.sqrt(dt)
        p12 = u.standby_kw * 1e3 + max(-0.6 * u.standby_kw * 1e3, dcdc)
        if prev_brk_on and not brk_on:
            air_bar -= 0.12 + 0.25 * brk  # a brake application's air use
        air_bar -= 0.0004 * dt  # leaks, door cycles
        if air_bar < 7.6:
            comp_on = True
        if comp_on:
            air_bar += 0.05 * dt * 1.0
            if air_bar >= 8.6:
                comp_on = False
        prev_brk_on = brk_on
        p_pump = u.pump_kw * 1e3 * (1.0 if tm > 35.0 else 0.5)
        p_acc = acc_kw * 1e3 * (1.0 + 0.04 * math.sin(t / 47.0))
        p_hvac = 0.0
        if hvac_on:
            load = max(0.0, ambient - 22.0) * 330.0
            hv_t += dt
            duty_on = 25.0 + 2.5 * (ambient - 22.0)
            period = 60.0
            if hv_t >= period:
                hv_t -= period
            hv_on = hv_t < min(period, duty_on)
            p_hvac = 600.0 + (load if hv_on else 0.0)  # blower always, compressor cycling
        p_start = 0.0
        p_aux = p12 / 0.92 + p_pump + (u.compressor_kw * 1e3 if comp_on else 0.0) + p_acc + p_hvac

        # motor torque available from the pack
        p_avail = p_dis - p_aux
        t_bms = t_lim_m if wm < 5.0 else max(0.0, p_avail * 0.88 / wm)
        t_mot_max = min(t_lim_m, t_bms)
        p_gen_avail = p_chg + p_aux
        t_gen_bms = t_lim_m if wm < 5.0 else max(0.0, p_gen_avail / 0.92 / wm)

        # traction demand at the output shaft from the pedal: the motor first, engine assist beyond
        t_nom = t_mmax if wm <= w_base else p_mpk / max(wm, 1.0)
        t_dem = acc * t_nom * 1.25
        # charge sustaining below 15 % SOC (back to depleting above 20 %): the engine drives, the
        # motor helps little and charges while the engine delivers
        if sustain and soc > 0.20:
            sustain = False
        elif not sustain and soc < 0.15:
            sustain = True
        thr = 0.3 if sustain else assist_thr
        t_m = min(t_dem, t_mot_max * (0.3 if sustain else 1.0))
        surplus = t_dem - t_m
        want = 0.0
        if acc > thr:
            want = min(1.0, (acc - thr) / max(1.0 - thr, 1e-6) + surplus / max(t_nom, 1.0))
        elif surplus > 1.0:
            want = min(1.0, surplus / max(t_nom, 1.0) * 2.0)
        # assist with hysteresis: on after 0.4 s of need, off after 1.5 s without; demand rate-limited
        if want > 0.0:
            assist_t = assist_t + dt if assist_t > 0 else dt
        else:
            assist_t = assist_t - dt if assist_t < 0 else -dt
        if not assist_on and assist_t > 0.4:
            assist_on = True
        elif assist_on and assist_t < -1.5:
            assist_on = False
        target = max(want, 0.1) if assist_on else 0.0
        eng_dem_frac += max(-1.2 * dt, min(0.8 * dt, target - eng_dem_frac))
        if not assist_on and eng_dem_frac < 0.02:
            eng_dem_frac = 0.0
        if sustain and (eng_dem_frac > 0.05 or locked) and wm > 20.0 and acc > 0.0:
            # the motor generates up to 12 kW while the engine drives (more the emptier the pack)
            t_m -= min(12e3 / wm, t_lim_m, t_gen_bms) * (1.0 - 0.5 * min(1.0, soc / 0.2))
            if eng_dem_frac < 0.1:
                eng_dem_frac = 0.1  # the engine carries the charging load
        # engine start-stop (control_strategy): off when not needed, transmission neutral (no pump pressure)
        if start_stop:
            if eng_on and eng_dem_frac == 0.0 and not locked:
                eng_off_timer += dt
                if eng_off_timer > 4.0:
                    eng_on = False
                    neutral = True
                    we = 0.0
                    gov_i = 0.0
                    locked = False
            else:
                eng_off_timer = 0.0
            if not eng_on and eng_dem_frac > 0.0 and start_timer < 0.0:
                start_timer = 0.0
            if start_timer >= 0.0:
                start_timer += dt
                p_start = 5500.0  # starter through the DC/DC
                we = w_idle * min(1.0, start_timer / 0.6)
                if start_timer >= 0.6:
                    eng_on = True
                    start_timer = -1.0
                    gov_i = 90.0
        # regenerative braking, blended with the friction brakes (series)
        f_brk_dem = brk * 0.5 * mass * G if not stop else 0.0
        t_regen_req = f_brk_dem * rw * eta_fd / fd
        fade = (v / MPH - u.regen_min_mph) / 2.0
        fade = 0.0 if fade < 0.0 else (1.0 if fade > 1.0 else fade)
        t_regen_lim = min(t_lim_m, t_gen_bms, regen_kw * 1e3 / max(wm, 1.0)) * fade
        t_regen = min(t_regen_req, t_regen_lim)
        if brk_on:
            t_m = -t_regen
        f_fric_brk = max(0.0, f_brk_dem - t_regen * fd / (rw * eta_fd)) if brk_on else 0.0
        if stop:
            f_fric_brk = brk * 0.5 * mass * G

        # ---------------- engine + converter
        w_t = w_out * r
        t_fr = u.friction_scale * (fm_k * (u.fmep_a_bar + u.fmep_b * 50.0 + u.fmep_c_bar_s_m * (2 * u.stroke_m * we / (2 * math.pi))
                                           + u.fmep_d_bar_s2_m2 * (2 * u.stroke_m * we / (2 * math.pi)) ** 2
                                           + u.pmep_bar * (0.6 + 0.4 * we / w_idle)) + u.engine_acc_nm) if eng_on else 0.0
        # max indicated torque at this speed
        rpm_e = we / RPM
        if rpm_e <= mt_rpm[0]:
            t_max_b = mt_nm[0]
        elif rpm_e >= mt_rpm[-1]:
            t_max_b = mt_nm[-1]
        else:
            j = 1
            while mt_rpm[j] < rpm_e:
                j += 1
            t_max_b = mt_nm[j - 1] + (mt_nm[j] - mt_nm[j - 1]) * (rpm_e - mt_rpm[j - 1]) / (mt_rpm[j] - mt_rpm[j - 1])
        t_fr_nom = (fm_k * (u.fmep_a_bar + u.fmep_b * 50.0 + u.fmep_c_bar_s_m * (2 * u.stroke_m * we / (2 * math.pi))
                            + u.fmep_d_bar_s2_m2 * (2 * u.stroke_m * we / (2 * math.pi)) ** 2 + u.pmep_bar * (0.6 + 0.4 * we / w_idle))
                    + u.engine_acc_nm) if eng_on else 0.0
        t_dem_ind = (t_fr_nom + eng_dem_frac * t_max_b) if eng_dem_frac > 0 else 0.0
        t_ind = 0.0
        t_i = 0.0
        t_tb = 0.0  # turbine torque delivered to the gearbox
        hold = 0.0
        regime = 0
        we0 = we
        if not eng_on or neutral:
            # transmission in neutral (engine off: no line pressure); turbine spins down freely
            w_t_free *= math.exp(-dt / 1.5)
            w_t = w_t_free
            we_mid = we
            if neutral and eng_on:
                neutral = False  # pump pressure back: clutches apply (inertia merge below)
        if eng_on and not neutral:
            if locked:
                we = w_t
                if t_dem_ind > 0:
                    t_ind = min(t_dem_ind, t_max_b + t_fr_nom)
                elif eng_brake:
                    t_ind = 0.0  # fuel cut: the friction is a load on the driveline
                else:
                    t_ind = t_fr_nom  # the ECU fuels to zero brake torque (its nominal friction)
                if we > w_gov:
                    t_ind = 0.0
                t_tb = t_ind - t_fr
                we_mid = we
                regime = 4
            else:
                # governor (PI on idle speed) and driver demand: max-select
                e_w = w_idle - we
                gov_i += 25.0 * e_w * dt
                gov_i = -40.0 if gov_i < -40.0 else (400.0 if gov_i > 400.0 else gov_i)
                g_p = 5.0 * e_w + gov_i
                if g_p < 0.0:
                    g_p = 0.0
                t_ind = max(g_p, t_dem_ind)
                t_ind = min(t_ind, t_max_b + t_fr_nom)
                if we > w_gov:
                    t_ind = 0.0

                def conv(wi, wt):
                    if wt <= wi:
                        sr = wt / wi if wi > 1e-6 else 0.0
                        return _interp_uniform(dci, tn, sr) * wi * wi, _interp_uniform(dct, tn, sr) * wi * wi, (1 if sr < 0.93 else 2)
                    nu = wi / wt
                    tq = _interp_uniform(otab, tn, nu) * wt * wt
                    return tq, tq, 3
                t_i, t_tb, regime = conv(we, w_t)
                overrun_pin = (not eng_brake) and regime == 3 and t_dem_ind == 0.0
                # semi-implicit step of the engine/impeller speed (the converter is stiff)
                d = 1e-3 * max(we, 1.0)
                t_i2, _, _ = conv(we + d, w_t)
                dtdw = (t_i2 - t_i) / d + 0.05
                f = (t_ind - t_fr - t_i) / Je
                we_new = we + dt * f / (1.0 + dt * dtdw / Je)
                if we_new < 0.3 * w_idle:
                    we_new = 0.3 * w_idle
                # the converter's impeller torque over the step, as the engine saw it
                t_i = t_ind - t_fr - Je * (we_new - we) / dt
                if overrun_pin:
                    # without engine_braking the converter cannot pull the engine up: it falls at least as
                    # fast as its friction alone would make it, down to idle; an idealized idle hold takes
                    # the rest of what the converter pushes in (less fuel first, as a governor would)
                    cap = max(w_idle, we - dt * t_fr / Je) if we > w_idle else w_idle
                    if we_new > cap:
                        hold = Je * (we_new - cap) / dt
                        we_new = cap
                we_mid = 0.5 * (we + we_new)
                we = we_new
        # ---------------- output shaft and wheels
        # turbine torque through the gears (efficiency by power direction), the shift's torque dip
        if (not eng_on) or neutral:
            t_tr_out = 0.0
        elif t_tb >= 0.0:
            t_tr_out = t_tb * r * ge * dip  # the dip's share goes into the shift clutches
        else:
            t_tr_out = t_tb * r / ge  # power flows back: the output pays the gear losses
        t_spin = (u.trans_spin_nm + u.trans_spin_nm_per_rads * w_out) * (w_out / (w_out + 2.0))
        t_ret = ret_nm * (w_out / (w_out + 5.0)) if (eng_brake or u.retarder_spin_nm > 0) else 0.0
        # motor: limits on the command, then the shaft
        t_sh = t_tr_out + t_m - t_spin - t_ret
        if t_sh >= 0.0:
            f_tr = t_sh * fd * eta_fd / rw
        else:
            f_tr = t_sh * fd / (eta_fd * rw)
        crr_v = crr * (1.0 + u.crr_speed_rel_per_mps * (v - 10.0))
        f_roll = crr_v * mass * G * cth if v > 0.0 else 0.0
        f_aero = 0.5 * rho * cda * v * v
        f_grade = mass * G * sth
        f_drag = drag_n * (v / (v + 0.3)) if v > 0.0 else 0.0
        f_net = f_tr - f_roll - f_aero - f_grade - f_drag - f_fric_brk
        if v <= 0.0 and f_net <= 0.0:
            # standing: static friction (held brake) or rolling resistance hold the bus
            f_fric_brk += f_net
            if f_fric_brk < 0.0:
                f_fric_brk = 0.0  # (no rollback modelled on the brake-released uphill case)
            f_net = 0.0
        v_new = v + dt * f_net / m_eq
        if v_new < 0.0:
            # the brakes stop the bus within the step: they take exactly the rest of its energy
            f_fric_brk += v_new * m_eq / dt
            v_new = 0.0
        v_mid = 0.5 * (v + v_new)
        w_out_mid = v_mid / rw * fd
        # ---------------- motor electrical side
        i_ph = abs(t_m) / kt
        if wm > w_base:
            i_ph = math.sqrt(i_ph * i_ph + (0.35 * t_mmax / kt * (wm - w_base) / wm) ** 2)  # field weakening current
        p_cu = 3.0 * u.motor_rs_ohm * i_ph * i_ph
        p_fe = (u.motor_kh_w_per_rads * w_out_mid + u.motor_ke_w_per_rads2 * w_out_mid * w_out_mid)
        vdc = max(v_dc_prev, 1.0)
        p_cond = 3.0 * (u.inv_v0_v * i_ph * 0.9 + u.inv_ron_ohm * i_ph * i_ph)
        p_sw = 3.0 * u.inv_fsw_hz * u.inv_esw_j * (i_ph / 400.0) * (vdc / 600.0) / 3.0 * 3.0 / 3.0
        # degradation (a weaker rotor field): more current per torque (kt / sqrt(f): copper and conduction
        # x f), iron and switching losses x f
        p_mloss = u.motor_loss_scale * (p_cu + p_cond + (p_fe + p_sw) * lf_m) + u.motor_fixed_w * u.motor_loss_scale
        if i_ph < 0.5 and w_out_mid < 0.5:
            p_mloss = u.motor_fixed_w * 0.5 * u.motor_loss_scale  # standing, zero torque: controls only
        p_mech_m = t_m * w_out_mid
        p_mdc = p_mech_m + p_mloss
        # ---------------- battery
        p_bat = p_mdc + p_aux + p_start
        disc = vo * vo - 4.0 * r0 * p_bat
        if disc < 0.0:
            disc = 0.0
            L["shortfall_time_s"] += dt
        i_b = (vo - math.sqrt(disc)) / (2.0 * r0)
        v_term = vo - i_b * r0
        p_term = v_term * i_b
        v_dc_prev = v_term - 0.004 * i_b  # cables, contactors, fuse to the inverter's DC link
        # RC branch (explicit, tau >> dt)
        dv1 = dt * (i_b / c1 - v1 / (r1 * c1))
        L["battery_r1_wh"] += v1 * v1 / r1 * dt * J2WH
        L["battery_c1_wh"] += 0.5 * c1 * ((v1 + dv1) ** 2 - v1 * v1) * J2WH - 0.5 * c1 * dv1 * dv1 * J2WH
        L["battery_cell_wh"] += ocv * i_b * dt * J2WH
        L["battery_r0_wh"] += i_b * i_b * r0 * dt * J2WH
        L["battery_terminal_wh"] += p_term * dt * J2WH
        v1_old = v1
        v1 += dv1
        if i_b < 0:
            soc -= u.coulombic_eff * i_b * dt / q_as
            L["coulombic_loss_wh"] += (1 - u.coulombic_eff) * ocv * (-i_b) * dt * J2WH
        else:
            soc -= i_b * dt / q_as
        q_heat = i_b * i_b * r0 + v1_old * v1_old / r1
        tb += dt * (q_heat - u.pack_ua_w_k * (tb - ambient)) / u.pack_heat_j_k
        tm += dt * (p_mloss * 0.6 - 180.0 * (tm - ambient - 8.0)) / 6.0e4
        ti_c += dt * (p_mloss * 0.4 - 150.0 * (ti_c - ambient - 6.0)) / 2.5e4

        # ---------------- energy ledger (each flow on its own, mid-step speeds)
        L["aero_wh"] += f_aero * v_mid * dt * J2WH
        L["rolling_wh"] += f_roll * v_mid * dt * J2WH
        L["grade_wh"] += f_grade * v_mid * dt * J2WH
        L["brake_drag_wh"] += f_drag * v_mid * dt * J2WH
        L["friction_brake_wh"] += f_fric_brk * v_mid * dt * J2WH
        L["vehicle_kinetic_wh"] += 0.5 * m_eq * (v_new * v_new - v * v) * J2WH
        L["final_drive_loss_wh"] += (t_sh * w_out_mid - f_tr * v_mid) * dt * J2WH
        L["trans_spin_wh"] += t_spin * w_out_mid * dt * J2WH
        L["retarder_spin_wh"] += t_ret * w_out_mid * dt * J2WH
        L["motor_loss_wh"] += p_mloss * dt * J2WH
        if p_mech_m >= 0:
            L["motor_mech_out_wh"] += p_mech_m * dt * J2WH
        else:
            L["motor_regen_wh"] += -p_mech_m * dt * J2WH
        L["aux_wh"] += (p_aux - p_acc - p_hvac) * dt * J2WH
        L["accessory_wh"] += p_acc * dt * J2WH
        L["hvac_wh"] += p_hvac * dt * J2WH
        L["starter_wh"] += p_start * dt * J2WH
        trac = f_tr * v_mid
        if trac > 0:
            L["traction_wh"] += trac * dt * J2WH
            if v_new > v:
                L["traction_accel_wh"] += trac * dt * J2WH
        if eng_on and not neutral:
            w_t_mid = w_out_mid * r
            p_gear_out = t_tr_out * w_out_mid
            if t_tb >= 0.0:
                gl = t_tb * w_t_mid * (1.0 - ge)
                cl = t_tb * w_t_mid * ge - p_gear_out
            else:
                gl = -t_tb * w_t_mid * (1.0 / ge - 1.0)
                cl = 0.0
            L["gear_loss_wh"] += gl * dt * J2WH
            L["shift_clutch_wh"] += cl * dt * J2WH
            if locked:
                wem = w_t_mid
                L["engine_friction_wh"] += t_fr * wem * dt * J2WH
                L["engine_indicated_wh"] += t_ind * wem * dt * J2WH
                if t_ind < t_fr:
                    L["engine_braking_wh"] += (t_fr - t_ind) * wem * dt * J2WH
                    L["lockup_engine_braking_wh"] += (t_fr - t_ind) * wem * dt * J2WH
                L["lockup_time_s"] += dt
                fuel_w = t_ind * wem
            else:
                wem = we_mid
                p_imp = t_i * wem
                closs = p_imp - t_tb * w_t_mid
                L["converter_loss_wh"] += closs * dt * J2WH
                if regime == 3:
                    L["converter_overrun_loss_wh"] += closs * dt * J2WH
                    L["overrun_drag_wh"] += -t_tb * w_t_mid * dt * J2WH
                    L["overrun_engine_braking_wh"] += (t_fr - t_ind) * wem * dt * J2WH if t_ind < t_fr else 0.0
                    L["overrun_time_s"] += dt
                else:
                    L["converter_drive_loss_wh"] += closs * dt * J2WH
                L["engine_friction_wh"] += t_fr * wem * dt * J2WH
                L["engine_indicated_wh"] += t_ind * wem * dt * J2WH
                L["idle_hold_wh"] += hold * wem * dt * J2WH
                if t_ind < t_fr:
                    L["engine_braking_wh"] += (t_fr - t_ind) * wem * dt * J2WH
                L["engine_kinetic_wh"] += 0.5 * Je * (we * we - we0 * we0) * J2WH
                fuel_w = t_ind * wem
        else:
            fuel_w = 0.0
            wem = 0.0
            if not eng_on:
                L["engine_off_time_s"] += dt
        if fuel_w > 0.0:
            lf = t_ind / 300.0
            eta_i = 0.47 - 0.035 * ((wem / RPM - 1300.0) / 1000.0) ** 2 - 0.07 / (1.0 + 8.0 * lf)
            L["fuel_energy_wh"] += fuel_w / eta_i * dt * J2WH
            L["fuel_g"] += fuel_w / eta_i / u.fuel_lhv_j_kg * 1000.0 * dt
            L["engine_thermal_wh"] += fuel_w * (1.0 / eta_i - 1.0) * dt * J2WH

        # ---------------- trace
        if k % trace_every == 0:
            rows.append((t, v, vcyc[k], x, h, grade, acc, brk, gear, r, 1 if shifting else 0, 1 if locked else 0,
                         we if eng_on else 0.0, (w_out * r) if (eng_on and not neutral) else w_t_free, w_out, t_ind, t_fr,
                         t_fr_nom, t_dem_ind, t_i, t_tb, regime, t_m, i_ph, v_dc_prev, p_mloss, i_b, v_term, ocv, soc, tb, tm, ti_c,
                         p_aux + p_start, f_tr, f_fric_brk, t_ret, 1 if eng_on else 0, 1 if brk_on else 0, p_term, ambient,
                         1 if neutral else 0, 2 if sustain else 1))
        # ---------------- integrate the vehicle; inertia changes at shifts/lockup (clutch impulse)
        x += v_mid * dt
        h += v_mid * dt * sth
        if eng_on and not neutral:
            w_t_free = w_out * r
        v = v_new
        # next step's equivalent mass (turbine side reflected at the next ratio; the engine when locked)
        r_next = r
        if shifting:
            sp2 = min(1.0, (s_el + dt) / u.shift_time_s)
            r_next = r_from + (r_to - r_from) * sp2 * sp2 * (3.0 - 2.0 * sp2)
        r_prev = r_next
        conn = eng_on and not neutral
        if locked and not conn:
            locked = False
        k_n = r_next * fd / rw
        if not locked and conn and lk_timer >= u.lockup_delay_s:
            # lockup clutch closes: engine and vehicle merge (angular momentum kept, the rest is clutch heat)
            m_next = m_base + (Jt + Je) * k_n * k_n
            p_mom = m_eq * v + Je * we * k_n
            v_after = p_mom / m_next
            ke_b = 0.5 * m_eq * v * v + 0.5 * Je * we * we
            ke_a = 0.5 * m_next * v_after * v_after
            L["shift_clutch_wh"] += (ke_b - ke_a) * J2WH
            L["engine_kinetic_wh"] -= 0.5 * Je * we * we * J2WH
            L["vehicle_kinetic_wh"] += (ke_a - 0.5 * m_eq * v * v) * J2WH
            v = v_after
            locked = True
        else:
            m_next = m_base + ((Jt * k_n * k_n) if conn else 0.0) + ((Je * k_n * k_n) if locked else 0.0)
            if m_next > m_eq + 1e-9:
                # inertia coming in (downshift, clutch re-apply): momentum kept, the rest is clutch heat
                v_after = m_eq * v / m_next
                loss = 0.5 * m_eq * v * v - 0.5 * m_next * v_after * v_after
                L["shift_clutch_wh"] += loss * J2WH
                L["vehicle_kinetic_wh"] -= loss * J2WH
                v = v_after
            elif m_next < m_eq - 1e-9:
                # inertia going out (upshift, neutral): its energy is released into the clutch / fluid
                rel = 0.5 * (m_eq - m_next) * v * v
                L["shift_clutch_wh"] += rel * J2WH
                L["vehicle_kinetic_wh"] -= rel * J2WH
        if locked:
            we = v * k_n
        m_eq = m_next

    cols = ["time_s", "speed_mps", "cycle_speed_mps", "distance_m", "altitude_m", "grade", "accel_pedal", "brake_pedal",
            "gear", "gear_ratio", "shifting", "lockup", "engine_speed_rads", "turbine_speed_rads", "output_speed_rads",
            "engine_indicated_nm", "engine_friction_nm", "engine_friction_nominal_nm", "engine_demand_nm",
            "impeller_torque_nm", "turbine_torque_nm", "converter_regime", "motor_torque_nm", "motor_current_a",
            "dc_bus_voltage_v", "motor_loss_w", "battery_current_a", "battery_voltage_v", "battery_ocv_v", "battery_soc",
            "battery_temp_c", "motor_temp_c", "inverter_temp_c", "aux_power_w", "tractive_force_n", "friction_brake_n",
            "retarder_spin_nm", "engine_on", "brake_on", "battery_power_w", "ambient_c", "neutral", "hybrid_mode"]
    tr = pd.DataFrame(rows, columns=cols)
    dist_m = x
    L["distance_mi"] = dist_m / 1609.344
    L["duration_s"] = n * dt
    L["kwh_per_mile"] = (L["battery_terminal_wh"] / 1000.0) / max(L["distance_mi"], 1e-9)
    L["soc_start"] = u.soc_initial
    L["soc_end"] = soc
    err = (tr["speed_mps"] - tr["cycle_speed_mps"]).to_numpy()
    L["speed_rms_error_kph"] = float(np.sqrt(np.mean(err ** 2)) * 3.6)
    L["graded"] = graded
    L["potential_wh"] = mass * G * h * J2WH
    return TripResult(tr, {k_: (float(v_) if not isinstance(v_, bool) else v_) for k_, v_ in L.items()}, u, eff, cyc, seed, dt)


def energy_balance(ledger: dict) -> dict:
    """Sources and sinks of a trip (Wh) and the residual. Sources: the cells (OCV I) and the fuel;
    sinks: road loads, brakes, every loss, accessories, and the changes of stored energy."""
    src = ledger["battery_cell_wh"] + ledger["fuel_energy_wh"]
    sinks = {k: ledger[k] for k in (
        "battery_r0_wh", "battery_r1_wh", "battery_c1_wh", "engine_thermal_wh", "engine_friction_wh", "idle_hold_wh",
        "engine_kinetic_wh", "converter_loss_wh", "gear_loss_wh", "shift_clutch_wh", "trans_spin_wh", "retarder_spin_wh",
        "final_drive_loss_wh", "motor_loss_wh", "aux_wh", "accessory_wh", "hvac_wh", "starter_wh", "aero_wh",
        "rolling_wh", "grade_wh", "brake_drag_wh", "friction_brake_wh", "vehicle_kinetic_wh")}
    tot = sum(sinks.values())
    return {"sources_wh": src, "sinks_wh": tot, "residual_wh": src - tot, "sinks": sinks,
            "relative": (src - tot) / max(abs(src), 1e-9)}
