"""Backward-facing model of the post-transmission parallel hybrid bus, ADVISOR style.

From the cycle speed the model computes the force at the wheel and walks back through the final
drive to the transmission output shaft, where the motor (through a fixed reduction) and the
transmission meet; through the gear to the converter turbine, through the converter to the
engine. Vectorized over the whole cycle (0.1 s steps); the only sequential part is the speed
tracking inside the rare episodes where the powertrain cannot deliver what the trace asks.

Two formulations of the converter (docs/vehicle-model.md):

* ``physical`` — in gear the turbine speed is fixed by the road; with the engine not commanded the
  impeller speed is the engine–converter balance: the governor holds idle while the converter
  load allows it; once the overrunning turbine pulls the impeller above idle the engine is
  fuel-cut and τ_i(ω_i, ω_t) = −friction(ω_i) (effect ``engine_braking``; without it the impeller is
  pinned at idle, ADVISOR's idle floor). The motor pays the drag τ_t·gear at the output.
* ``seed`` — the seed's ADVISOR modification: the turbine torque and speed come from the backward
  calculation (the engine's share of the demand), the impeller from the known-turbine mode with the
  idle floor (Appendix 2); ``converter_overrun`` switches the lookup table for the seed's curve fits.

Every energy sink is computed from its own physics, so the ledger closing (sources = sinks) checks
the implementation rather than defining a residual.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from ..converter import get_model
from ..converter.states import classify
from ..defaults import DEFAULT_GEOMETRY
from ..cycles import load_cycle
from ..units import C_TO_K, G, J_PER_WH, L_PER_GAL, M_S_TO_KPH, MPH, RAD_S_TO_RPM, RPM, W_PER_KW, WH_PER_KWH
from .effects import EffectError, RunConfig, apply_effects
from .params import Vehicle, load_vehicle


@dataclass
class SimResult:
    """A simulation: the per-step ``trace`` (DataFrame, SI units in the column names), the ``ledger``
    (Wh, mi, MPG) and the RunConfig."""
    trace: pd.DataFrame
    ledger: dict
    config: RunConfig = field(repr=False, default=None)

    @property
    def energy(self):
        """The typed :class:`tcdiag.ledger.EnergyLedger` of the entries the analysis shares."""
        from ..ledger import EnergyLedger

        return EnergyLedger.from_ledger(self.ledger, "simulation")


def _schmitt(x, on, off):
    """Hysteresis switch: 1 after x > on, 0 after x < off, else the previous state (vectorized)."""
    ev = np.full(x.size, -1, dtype=np.int8)
    ev[x > on] = 1
    ev[x < off] = 0
    idx = np.where(ev >= 0, np.arange(x.size), 0)
    np.maximum.accumulate(idx, out=idx)
    st = ev[idx]
    st[st < 0] = 0
    return st


def gear_schedule(mph, veh: Vehicle):
    """Gear per step from road speed (mph) by the preset's up/downshift speeds with hysteresis."""
    d = veh.driveline
    g = np.ones(mph.size, dtype=np.int64)
    for up, dn in zip(d.upshift_mph, d.downshift_mph):
        g += _schmitt(mph, up, dn)
    return g


def _since(change, t):
    """Seconds since the last True of change (inf before the first)."""
    idx = np.where(change, np.arange(change.size), -1)
    np.maximum.accumulate(idx, out=idx)
    out = np.full(change.size, np.inf)
    ok = idx >= 0
    out[ok] = t[ok] - t[idx[ok]]
    return out


def _fd_out_to_wheel(T_out, fd, eta):
    return np.where(T_out >= 0, T_out * fd * eta, T_out * fd / eta)


def _wheel_to_fd_out(T_w, fd, eta):
    return np.where(T_w >= 0, T_w / (fd * eta), T_w * eta / fd)


def _gear_turbine_to_out(tau_t, g, eta):
    return np.where(tau_t >= 0, tau_t * g * eta, tau_t * g / eta)


def _engine_tmax(veh: Vehicle, wi):
    e = veh.engine
    return np.interp(wi / RPM, e.max_torque_rpm, e.max_torque_nm, left=e.max_torque_nm[0], right=0.0)


def _friction(veh: Vehicle, wi):
    e = veh.engine
    return np.where(wi > 0, e.friction_a_nm + e.friction_b_nm_per_rpm * wi / RPM, 0.0)


ENGINE_DELIVERS_NM = 40.0  # a logged net engine torque above this, moving: the engine drives (not idling)
MOTOR_RATING_MARGIN = 1.1  # the motor's torque rating when it follows a log: sensor gain and overload allowance


def first_order_lag(x, dt, tau: float) -> np.ndarray:
    """y' = (x − y)/τ from y = 0, exact for x held over each step of length ``dt`` (s), vectorized:
    y_k = a_k·y_{k−1} + (1 − a_k)·x_k with a_k = exp(−dt_k/τ), solved in closed form within chunks
    of about 200 τ of time (so that the running products stay in floating-point range), the state
    carried across chunks."""
    x = np.asarray(x, float)
    n = x.size
    y = np.zeros(n)
    if n == 0 or tau <= 0:
        return x.copy() if tau <= 0 else y
    dt = np.broadcast_to(np.asarray(dt, float), (n,))
    # log a_k; a step longer than 50 τ (a gap in the log) forgets the state to within e⁻⁵⁰, so that
    # no chunk's running product leaves floating-point range
    la = np.maximum(-np.maximum(dt, 0.0) / float(tau), -50.0)
    b = -np.expm1(la) * x  # (1 − a_k)·x_k
    chunk = np.floor(np.cumsum(-la) / 200.0).astype(np.int64)
    starts = np.flatnonzero(np.r_[True, chunk[1:] != chunk[:-1]])
    ends = np.r_[starts[1:], n]
    y0 = 0.0
    for a0, a1 in zip(starts, ends):
        L = np.cumsum(la[a0:a1])  # log of a_{a0}···a_k
        # y_k = exp(L_k)·(y0 + Σ_{j≤k} b_j·exp(−L_j))
        y[a0:a1] = np.exp(L) * (y0 + np.cumsum(b[a0:a1] * np.exp(-L)))
        y0 = y[a1 - 1]
    return y


class _ScaledConverter:
    """A converter of another capacity than the model it wraps: at the same speeds every torque
    (impeller, turbine, and so the slip loss) times ``c``, as a converter whose K-factor is the
    wrapped one's over √c (same torque ratio and efficiency curves, another diameter or blading)."""

    def __init__(self, cv, c: float):
        self.cv, self.c = cv, float(c)

    def _scaled(self, op):
        return dataclasses.replace(op, tau_i=op.tau_i * self.c, tau_t=op.tau_t * self.c, tau_s=op.tau_s * self.c)

    def known_speeds(self, omega_i, omega_t, locked=None):
        return self._scaled(self.cv.known_speeds(omega_i, omega_t, locked=locked))

    def known_turbine(self, tau_t, omega_t, idle_floor=True, locked=None):
        return self._scaled(self.cv.known_turbine(np.asarray(tau_t, float) / self.c, omega_t, idle_floor=idle_floor, locked=locked))

    def known_impeller(self, tau_i, omega_i, locked=None):
        return self._scaled(self.cv.known_impeller(np.asarray(tau_i, float) / self.c, omega_i, locked=locked))

    def __getattr__(self, k):
        return getattr(self.cv, k)


class BusModel:
    """The vehicle and its converter models, ready to run cycles."""

    def __init__(self, cfg: RunConfig):
        self.cfg = cfg
        self.veh = cfg.vehicle
        if cfg.formulation == "seed":
            if cfg.overrun_scale != 1.0:
                # the seed's formulation is the seed's converter (one set of curve fits for both
                # directions): a scaled overrun would be silently run at scale 1
                raise EffectError(f"effect converter_overrun: scale {cfg.overrun_scale:g} needs the physical formulation "
                                  "(the seed formulation runs the seed's own converter)")
            name = "seed-curvefit" if cfg.overrun_model == "physics" else "advisor-lookup"
            self.drive = get_model(name, cfg.geometry)
            self.over = self.drive
        else:
            self.drive = get_model(cfg.drive_model, cfg.geometry)
            self.over = get_model(cfg.overrun_model, cfg.geometry)
        if self.veh.driveline.converter_capacity_factor != 1.0:
            self.drive = _ScaledConverter(self.drive, self.veh.driveline.converter_capacity_factor)
        if cfg.formulation != "seed" and cfg.overrun_model != "advisor-lookup" and cfg.overrun_scale != 1.0:
            self.over = _ScaledConverter(self.over, cfg.overrun_scale)
        self.idle = self.veh.engine.idle_rpm * RPM
        self.grade_pct = None  # per-step road grade (%), set from a logged trace; else the body's constant
        self.engine_log = None  # per-step logged engine (simulate_trace(engine=...)): followed where it delivers
        self.battery_temp_c = None  # per-step logged pack temperature (°C): the resistance follows it (Battery)
        self.ambient_c = None  # per-step logged ambient air temperature (°C): an HVAC load follows it (Control)

    # -- converter with the engine not commanded ---------------------------------------------
    def idle_state(self, wt, stopped, locked):
        """(ω_i, τ_i, τ_t) of the converter with the engine idling or dragged, per step."""
        n = wt.size
        cfg, veh = self.cfg, self.veh
        wi = np.full(n, self.idle)
        ti = np.zeros(n)
        tt = np.zeros(n)
        # below the idle speed: the converter works in drive at idle (creep), drive model
        drv = (wt <= self.idle) & ~locked
        if drv.any():
            op = self.drive.known_speeds(wi[drv], wt[drv])
            ti[drv], tt[drv] = np.nan_to_num(op.tau_i), np.nan_to_num(op.tau_t)
        ovr = (wt > self.idle) & ~locked
        if ovr.any():
            j = np.flatnonzero(ovr)
            op = self.over.known_speeds(wi[j], wt[j])
            ti0, tt0 = np.nan_to_num(op.tau_i), np.nan_to_num(op.tau_t)
            ti[j], tt[j] = ti0, tt0
            if cfg.engine_braking:
                fr = _friction(veh, wi[j])
                pull = ti0 < -fr  # the governor cannot hold idle: fuel cut, the impeller speeds up
                if pull.any():
                    k = j[pull]
                    w, a, b = self._balance(wt[k])
                    wi[k], ti[k], tt[k] = w, a, b
        if locked.any():
            wi[locked] = wt[locked]
            te = -_friction(veh, wt[locked]) if cfg.engine_braking else np.zeros(int(locked.sum()))
            ti[locked] = te
            tt[locked] = te
        if not veh.driveline.idle_in_gear_at_stop:
            ti[stopped] = 0.0
            tt[stopped] = 0.0
        return wi, ti, tt

    def _balance(self, wt):
        """Impeller speed where the overrunning converter's torque equals the fuel-cut engine's friction."""
        lo = np.full(wt.size, self.idle)
        hi = wt.copy()
        for _ in range(32):  # vectorized bisection: f(ω_i) = τ_i + friction rises with ω_i (2^-32 of the bracket)
            mid = 0.5 * (lo + hi)
            op = self.over.known_speeds(mid, wt)
            f = np.nan_to_num(op.tau_i) + _friction(self.veh, mid)
            up = f < 0
            lo = np.where(up, mid, lo)
            hi = np.where(up, hi, mid)
        w = 0.5 * (lo + hi)
        op = self.over.known_speeds(w, wt)
        return w, np.nan_to_num(op.tau_i), np.nan_to_num(op.tau_t)

    def _full_load(self, wt, locked):
        """Engine speed where the converter absorbs exactly the full-load torque (bisection)."""
        e = self.veh.engine
        lo = np.full(wt.size, self.idle)
        hi = np.full(wt.size, e.max_torque_rpm[-1] * RPM)
        for _ in range(32):
            mid = 0.5 * (lo + hi)
            op = self.drive.known_speeds(mid, np.minimum(wt, mid))
            f = np.nan_to_num(op.tau_i) - _engine_tmax(self.veh, mid)
            up = f < 0
            lo = np.where(up, mid, lo)
            hi = np.where(up, hi, mid)
        w = 0.5 * (lo + hi)
        op = self.drive.known_speeds(w, np.minimum(wt, w))
        ti, tt = np.nan_to_num(op.tau_i), np.nan_to_num(op.tau_t)
        if locked.any():  # locked: the engine turns with the turbine at its full-load torque
            w = np.where(locked, wt, w)
            ti = np.where(locked, _engine_tmax(self.veh, wt), ti)
            tt = np.where(locked, ti, tt)
        return w, ti, tt

    def engine_drives(self, tau_t, wt, locked):
        """Converter state with the engine supplying turbine torque τ_t > 0 (known-turbine mode)."""
        op = self.drive.known_turbine(tau_t, wt, idle_floor=True)
        wi, ti, tt = op.omega_i.copy(), op.tau_i.copy(), op.tau_t.copy()
        wi[locked], ti[locked], tt[locked] = wt[locked], tau_t[locked], tau_t[locked]
        return wi, ti, tt

    # -- one pass over a speed trace ---------------------------------------------------------
    def run_pass(self, t_nodes, v_nodes, gear_log=None, locked_log=None):
        """One vectorized pass over a speed trace (nodes t, v in s and m/s); the steps are the
        intervals between nodes. ``gear_log`` / ``locked_log`` (per step): the gear and lockup a
        capture logged, followed instead of the preset's shift and lockup schedule.

        The ``advisor_parallel`` control decides by state of charge, which the pass computes at
        its end: it is iterated to a fixed point of the SOC trajectory (three passes, the SOC
        thresholds met within a step or two of where a causal simulation meets them)."""
        if self.veh.control.strategy != "advisor_parallel":
            return self._pass(t_nodes, v_nodes, gear_log, locked_log)
        r = self._pass(t_nodes, v_nodes, gear_log, locked_log, soc_guess=None)
        for _ in range(2):
            r = self._pass(t_nodes, v_nodes, gear_log, locked_log, soc_guess=r["soc"])
        return r

    def _advisor_split(self, T_out_target, T_ret, ratio, w_t, v, moving, locked, soc, cap_out, regen_out):
        """ADVISOR's parallel electric-assist strategy (PTC_PAR*: the cs_* parameters), on this
        driveline: the engine's share as turbine torque (N·m) and where the engine is commanded.

        1. below the electric launch speed (interpolated between its low- and high-SOC values) the
           motor drives alone; 2. a demand below ``cs_off_trq_frac`` of the engine's torque
           capability leaves the engine idling while SOC > cs_lo_soc; 3. the engine carries the
           rest, plus the charging torque cs_charge_trq·((lo+hi)/2 − SOC)/(hi − lo) (none while
           charge depleting above cs_lo_soc), at least ``cs_min_trq_frac`` of its capability when
           SOC < cs_lo_soc, at most its capability; 4. the motor assists above it, or absorbs the
           surplus as a generator (within its regeneration limit); braking is the motor's."""
        c, d = self.veh.control, self.veh.driveline
        demand = T_out_target + T_ret  # what the driveline delivers at the output shaft
        eta = d.gear_efficiency
        tau_req = np.maximum(demand, 0.0) / (ratio * eta)
        w_e = np.where(locked, w_t, np.maximum(w_t, self.idle))
        tmax = _engine_tmax(self.veh, w_e)
        lo, hi = c.cs_lo_soc, c.cs_hi_soc
        launch = np.interp(soc, [lo, hi], [c.cs_electric_launch_spd_lo_m_s, c.cs_electric_launch_spd_hi_m_s])
        electric = (v < launch) | (demand <= 0) | ~moving
        off = (tau_req < c.cs_off_trq_frac * tmax) & (soc > lo)
        on = ~electric & ~off
        chg = c.cs_charge_trq_nm * ((lo + hi) / 2 - soc) / (hi - lo)
        if c.cs_charge_deplete:
            chg = np.where(soc > lo, 0.0, chg)
        tau_e = tau_req + chg
        tau_e = np.where(soc < lo, np.maximum(tau_e, c.cs_min_trq_frac * tmax), tau_e)
        tau_e = np.clip(tau_e, 0.0, tmax)
        # the motor absorbs the surplus only within its regeneration limit
        tau_e = np.minimum(tau_e, (demand + regen_out) / (ratio * eta))
        return np.where(on, np.maximum(tau_e, 0.0), 0.0), on

    def _kinematics(self, t_nodes, v_nodes, gear_log=None, locked_log=None):
        """Step 1: speeds (m/s, rad/s), accelerations (m/s²), gear, shifting and lockup per step."""
        veh = self.veh
        b, d, m = veh.body, veh.driveline, veh.motor
        dt = np.diff(t_nodes)
        v = 0.5 * (v_nodes[1:] + v_nodes[:-1])
        a = np.diff(v_nodes) / dt
        t = 0.5 * (t_nodes[1:] + t_nodes[:-1])
        n = v.size
        mph = v / MPH
        moving = v > 0.05
        stopped = ~moving
        if gear_log is not None:
            g = np.asarray(gear_log, float)
            ok = np.isfinite(g) & (g >= 1)
            gear = np.where(ok, np.clip(np.nan_to_num(g, nan=1.0), 1, len(d.gear_ratios)), gear_schedule(mph, veh)).astype(np.int64)
        else:
            gear = gear_schedule(mph, veh)
        gear[stopped] = 1
        change = np.zeros(n, bool)
        change[1:] = gear[1:] != gear[:-1]
        shifting = _since(change, t) < d.shift_time_s
        ratio = np.asarray(d.gear_ratios)[gear - 1]
        w_w = v / b.wheel_radius_m
        w_out = w_w * d.final_drive
        w_t = w_out * ratio
        w_m = w_out * m.reduction
        locked = (gear >= d.lockup_min_gear) & (mph > d.lockup_min_mph) & ~shifting
        if locked_log is not None:
            lk = np.asarray(locked_log, float)
            locked = np.where(np.isfinite(lk), lk > 0.5, locked) & moving
        return dt, v, a, t, n, mph, moving, stopped, gear, shifting, ratio, w_w, w_out, w_t, w_m, locked

    def _demand(self, v, a, moving):
        """Step 2: the road's demand: rolling, aero, grade, inertia forces (N), wheel and output-shaft
        torque (N·m), the retarder's spin torque (N·m)."""
        b, d, cfg = self.veh.body, self.veh.driveline, self.cfg
        # demand at the wheel
        g = self.grade_pct
        theta = np.arctan(np.asarray(g, float) / 100.0) if g is not None and np.size(g) == np.size(v) else math.atan(b.grade_pct / 100.0)
        f_roll = np.where(moving, b.mass_kg * G * b.crr * np.cos(theta), 0.0)
        f_aero = 0.5 * b.air_density_kg_m3 * b.cda_m2 * v * v
        f_grade = b.mass_kg * G * np.sin(theta) * np.ones_like(v)
        f_in = b.mass_kg * b.inertia_factor * a
        T_w_req = (f_roll + f_aero + f_grade + f_in) * b.wheel_radius_m
        T_out_target = _wheel_to_fd_out(T_w_req, d.final_drive, d.final_drive_efficiency)
        T_ret = np.where(moving, cfg.retarder_spin_nm, 0.0)
        return f_roll, f_aero, f_grade, f_in, T_w_req, T_out_target, T_ret

    def _motor_envelope(self, w_m, mph):
        """Step 3: the motor's traction and regeneration limits at the output shaft (N·m)."""
        m, c = self.veh.motor, self.veh.control
        # motor envelope at the output shaft
        with np.errstate(divide="ignore", invalid="ignore"):
            # the charge-depleting control asks the motor for up to its continuous rating (thermal: a
            # route is sustained operation); the peak rating is not used for traction
            # (ADVISOR's parallel strategy uses the motor's maximum-torque envelope, its peak rating)
            p_lim = (m.peak_kw if c.strategy == "advisor_parallel" else m.continuous_kw) * W_PER_KW
            t_peak = np.where(w_m > 1e-6, np.minimum(m.max_torque_nm, p_lim / w_m), m.max_torque_nm)
            t_regen = np.where((w_m > 1e-6) & (mph >= c.regen_min_mph),
                               np.minimum(m.max_torque_nm, c.regen_max_kw * W_PER_KW / w_m), 0.0)
        cap_out = t_peak * m.reduction
        regen_out = t_regen * m.reduction
        return cap_out, regen_out

    def _resistance_factor(self, n):
        """The pack resistance's factor per step from the logged temperature (Arrhenius, Battery); 1
        without a logged temperature."""
        bat, tc = self.veh.battery, self.battery_temp_c
        if tc is None or bat.resistance_temp_k == 0 or np.size(tc) != n:
            return 1.0
        tk = np.clip(np.asarray(tc, float), -30.0, 70.0) + C_TO_K
        return np.exp(bat.resistance_temp_k * (1.0 / tk - 1.0 / (bat.resistance_ref_c + C_TO_K)))

    def _battery(self, p_term, dt):
        """Step 6: pack current (A), SOC (0-1), open-circuit and terminal voltage (V), chemical power
        and resistance loss (W) for the terminal power ``p_term`` (W) over steps ``dt`` (s)."""
        bat = self.veh.battery
        # battery: OCV from SOC (one fixed-point pass on the charge drawn)
        cap_c = bat.capacity_kwh * 3.6e6 / (0.5 * (bat.ocv_empty_v + bat.ocv_full_v))  # coulombs
        kT = self._resistance_factor(p_term.size)
        R = bat.resistance_ohm * kT
        s = float(np.clip(bat.polarization_share, 0.0, 0.9))
        R0 = R * (1.0 - s)  # the ohmic part; R₁ = s·R in the RC branch (Battery)
        soc = np.full(p_term.size, bat.soc_initial)
        v1 = np.zeros(p_term.size)  # the RC branch's voltage
        for _ in range(3 if s > 0 else 2):
            ocv = bat.ocv_empty_v + (bat.ocv_full_v - bat.ocv_empty_v) * np.clip(soc, 0, 1)
            e = ocv - v1
            disc = np.maximum(e * e - 4 * R0 * p_term, 0.0)
            I = (e - np.sqrt(disc)) / (2 * R0)
            q = np.concatenate([[0.0], np.cumsum(I * dt)[:-1]])
            soc = bat.soc_initial - q / cap_c
            v1_used = v1
            if s > 0:  # the branch charged by this pass's current: the next pass's e
                v1 = first_order_lag(I * (R * s), dt, bat.polarization_tau_s)
        p_chem = ocv * I
        p_r = I * I * R0 + I * v1_used  # the ohmic loss and the power into the branch (its loss, but what C₁ holds)
        v_term = ocv - v1_used - I * R0
        return I, soc, ocv, v_term, p_chem, p_r

    def _converter_and_split(self, n, stopped, locked, ratio, w_t, v, moving, T_out_target, T_ret, cap_out, regen_out,
                             soc_guess=None):
        """The converter with the engine idling or dragged, and the split of the output-shaft demand
        between motor and engine: where the motor cannot (or the ADVISOR strategy says the engine
        runs) the engine drives through the converter, up to its torque curve. Returns impeller
        speed wi (rad/s), impeller and turbine torque ti, tt (N·m), the converter's torque at the
        output shaft, the motor's, the total output torque (N·m) and where the engine drives."""
        veh, cfg = self.veh, self.cfg
        d, bat, c = veh.driveline, veh.battery, veh.control
        if cfg.formulation == "seed":
            wi = np.full(n, self.idle)
            ti = np.zeros(n)
            tt = np.zeros(n)
            wi[locked] = w_t[locked]
        else:
            wi, ti, tt = self.idle_state(w_t, stopped, locked)
        # the engine not driving (copies: the split below writes into wi, ti, tt): what a log that
        # shows it not driving is followed with
        idle = (wi.copy(), ti.copy(), tt.copy()) if self.engine_log is not None else None
        T_conv_out = _gear_turbine_to_out(tt, ratio, d.gear_efficiency)
        T_m_out = T_out_target - (T_conv_out - T_ret)
        if c.strategy == "advisor_parallel":
            soc_now = np.full(n, bat.soc_initial) if soc_guess is None else np.asarray(soc_guess, float)
            tau_share, engine_on = self._advisor_split(T_out_target, T_ret, ratio, w_t, v, moving, locked, soc_now,
                                                       cap_out, regen_out)
            # the motor alone cannot: the engine takes the rest, as in the charge-depleting control
            short = ~engine_on & (T_m_out > cap_out + 1e-9)
            need = np.maximum(T_out_target - cap_out + T_ret, 0.0) / (ratio * d.gear_efficiency)
            tau_share = np.where(short, need, tau_share)
            engine_on = (engine_on | short) & (tau_share > 0)
        else:
            engine_on = T_m_out > cap_out + 1e-9
        if engine_on.any():
            j = np.flatnonzero(engine_on)
            if c.strategy == "advisor_parallel":
                tau_t = tau_share[j]
            else:
                # the engine takes what the motor cannot; if that is less than the idle drag it was
                # causing, it only fuels up to turbine speed (zero converter torque) and the motor drives
                need_out = np.maximum(T_out_target[j] - cap_out[j] + T_ret[j], 0.0)
                tau_t = need_out / (ratio[j] * d.gear_efficiency)
            wi_e, ti_e, tt_e = self.engine_drives(tau_t, w_t[j], locked[j])
            # engine torque limit: where the converter would need more than the torque curve gives,
            # the engine runs where the curve meets the converter's absorption (full load)
            tmax = _engine_tmax(veh, wi_e)
            over = ti_e > tmax
            if over.any():
                k = np.flatnonzero(over)
                w_fl, ti_fl, tt_fl = self._full_load(w_t[j][k], locked[j][k])
                wi_e[k], ti_e[k], tt_e[k] = w_fl, ti_fl, tt_fl
            wi[j], ti[j], tt[j] = wi_e, ti_e, tt_e
            T_conv_out[j] = _gear_turbine_to_out(tt_e, ratio[j], d.gear_efficiency)
            T_m_out[j] = np.minimum(cap_out[j], T_out_target[j] - (T_conv_out[j] - T_ret[j]))
        if self.engine_log is not None:
            return self._follow_engine(stopped, locked, ratio, w_t, moving, T_out_target, T_ret, cap_out, regen_out,
                                       wi, ti, tt, idle)
        T_m_out = np.clip(T_m_out, -regen_out, cap_out)
        T_out = T_m_out + T_conv_out - T_ret
        return wi, ti, tt, T_conv_out, T_m_out, T_out, engine_on

    def _follow_engine(self, stopped, locked, ratio, w_t, moving, T_out_target, T_ret, cap_out, regen_out, wi, ti, tt,
                       idle):
        """The split as the bus logged it: where the logged engine delivers torque (moving, its net
        torque above :data:`ENGINE_DELIVERS_NM`), it turns at its logged speed and the converter
        passes what the model's converter passes at the logged engine and the model's turbine
        speeds (in lockup, the engine's net torque itself); the motor takes the rest of the demand,
        within its torque rating (the bus did it: a power envelope of the model's would hand the
        rest to an engine the log shows idling). Where the log is there and shows the engine *not*
        delivering while the model's split would have it give more than :data:`ENGINE_DELIVERS_NM`
        beyond the logged torque, the engine does not drive, whatever the model's controller says
        (``idle``: the converter's state with the engine idling, dragged or locked at zero brake
        torque, so converter overrun and engine braking stay the model's physics); only where the
        log is missing (NaN) does the model's own controller decide."""
        d, m = self.veh.driveline, self.veh.motor
        log = self.engine_log
        # the log shows the engine not driving where the model's split has it give more than the
        # threshold beyond the logged torque: the bus did not, the engine idles
        off = log["ok"] & ~log["delivers"] & (ti - log["t_e"] > ENGINE_DELIVERS_NM)
        if off.any():
            wi, ti, tt = wi.copy(), ti.copy(), tt.copy()
            wi[off], ti[off], tt[off] = idle[0][off], idle[1][off], idle[2][off]
        on = log["delivers"] & moving & ~stopped
        if on.any():
            j = np.flatnonzero(on)
            w_e = np.maximum(log["w_e"][j], self.idle)
            lk = locked[j]
            op = self.drive.known_speeds(w_e, np.minimum(w_t[j], w_e))
            ti_j, tt_j = np.maximum(op.tau_i, 0.0), np.maximum(op.tau_t, 0.0)
            t_net = np.maximum(log["t_e"][j], 0.0)
            ti_j[lk], tt_j[lk] = t_net[lk], t_net[lk]
            wi_j = np.where(lk, w_t[j], w_e)
            wi, ti, tt = wi.copy(), ti.copy(), tt.copy()
            wi[j], ti[j], tt[j] = wi_j, ti_j, tt_j
        T_conv_out = _gear_turbine_to_out(tt, ratio, d.gear_efficiency)
        rating = m.max_torque_nm * m.reduction * MOTOR_RATING_MARGIN
        T_m_out = np.clip(T_out_target - (T_conv_out - T_ret), -regen_out, rating)
        T_out = T_m_out + T_conv_out - T_ret
        return wi, ti, tt, T_conv_out, T_m_out, T_out, on

    def _pass(self, t_nodes, v_nodes, gear_log=None, locked_log=None, soc_guess=None):
        """One pass: kinematics, demand, motor envelope, converter and the split of the demand
        between motor and engine, powers, battery."""
        veh = self.veh
        d, m, c = veh.driveline, veh.motor, veh.control
        dt, v, a, t, n, mph, moving, stopped, gear, shifting, ratio, w_w, w_out, w_t, w_m, locked = self._kinematics(t_nodes, v_nodes, gear_log, locked_log)
        f_roll, f_aero, f_grade, f_in, T_w_req, T_out_target, T_ret = self._demand(v, a, moving)
        cap_out, regen_out = self._motor_envelope(w_m, mph)
        wi, ti, tt, T_conv_out, T_m_out, T_out, engine_on = self._converter_and_split(
            n, stopped, locked, ratio, w_t, v, moving, T_out_target, T_ret, cap_out, regen_out, soc_guess)
        T_drv_w = _fd_out_to_wheel(T_out, d.final_drive, d.final_drive_efficiency)
        T_brake_w = T_w_req - T_drv_w  # ≤ 0: friction brakes; > 0: shortfall
        shortfall_w = np.maximum(T_brake_w, 0.0)
        T_brake_w = np.minimum(T_brake_w, 0.0)
        # powers (W)
        p_road = (f_roll + f_aero + f_grade) * v
        p_inertia = f_in * v
        p_brake = -T_brake_w * w_w
        p_out = T_out * w_out
        p_fd = p_out - T_drv_w * w_w  # both directions: what enters the axle minus what leaves it
        p_tt = tt * w_t
        p_gear = p_tt - T_conv_out * w_out  # turbine side minus output side, either direction
        p_ret = T_ret * w_out
        p_e = ti * wi
        p_slip = np.where(locked, 0.0, p_e - p_tt)
        fr = _friction(veh, wi)
        p_fric = fr * wi
        # engine-driven accessories (ADVISOR acc_mech_pwr) while the engine is fuelled; a fuel-cut,
        # dragged engine is taken to drive them from its own inertia (not modelled)
        fuelled = p_e + p_fric > 0
        p_accm = np.where(fuelled, c.acc_mech_kw * W_PER_KW, 0.0)
        p_fuel = np.maximum(p_e + p_fric + p_accm, 0.0) / veh.engine.willans_efficiency
        p_eb = np.maximum(-p_e, 0.0)
        p_eng_loss = p_fuel - np.maximum(p_e, 0.0) - p_accm
        tau_m = T_m_out / m.reduction
        p_mech = tau_m * w_m
        p_mloss = np.where(moving | (np.abs(tau_m) > 0), m.loss_fixed_w, 0.0) + m.loss_copper_w_per_nm2 * tau_m**2 + m.loss_iron_w_per_rad_s * w_m
        if m.loss_linear_w_per_nm:
            p_mloss = p_mloss + m.loss_linear_w_per_nm * np.abs(tau_m)
        p_elec = p_mech + p_mloss
        p_acc = np.full(n, c.accessory_kw * W_PER_KW)
        if c.hvac_w_per_k and self.ambient_c is not None and np.size(self.ambient_c) == n:
            p_acc = p_acc + c.hvac_w_per_k * np.maximum(np.asarray(self.ambient_c, float) - c.hvac_setpoint_c, 0.0)
        p_term = p_elec + p_acc
        I, soc, ocv, v_term, p_chem, p_r = self._battery(p_term, dt)
        # converter state: the one classification, exact speeds (no band); the engine fuelled to
        # turbine speed carries no torque (no flow)
        state = classify(wi, w_t, self.drive.coupling_point, locked=locked, no_flow=np.abs(ti) + np.abs(tt) == 0,
                         stopped=stopped if d.idle_in_gear_at_stop else None,
                         neutral=stopped if not d.idle_in_gear_at_stop else None, no_flow_band=0.0)
        return dict(
            t=t, dt=dt, v=v, a=a, mph=mph, gear=gear, ratio=ratio, shifting=shifting, locked=locked, w_w=w_w, w_out=w_out,
            w_t=w_t, w_m=w_m, wi=wi, ti=ti, tt=tt, tau_m=tau_m, T_out=T_out, T_w_req=T_w_req, T_brake_w=T_brake_w,
            shortfall_w=shortfall_w, engine_on=engine_on, state=state, fr=fr, I=I, soc=soc, ocv=ocv, v_term=v_term,
            p_road=p_road, p_inertia=p_inertia, p_brake=p_brake, p_fd=p_fd, p_gear=p_gear, p_ret=p_ret, p_slip=p_slip,
            p_e=p_e, p_fuel=p_fuel, p_eb=p_eb, p_eng_loss=p_eng_loss, p_mech=p_mech, p_mloss=p_mloss, p_elec=p_elec,
            p_acc=p_acc, p_accm=p_accm, p_chem=p_chem, p_r=p_r, f_aero=f_aero, f_roll=f_roll, p_term=p_term,
        )


_CAPABILITY: dict = {}


def _capability(model: BusModel, v_grid, locked_state: bool):
    """Largest wheel force the powertrain gives at each speed in each gear: motor at its traction
    limit plus the engine at full load through the converter, unlocked or locked. Shape (gears, v).
    Kept for the next run with the same powertrain (the gap diagnosis runs hundreds that differ
    only in the body, the pack or the loads)."""
    veh, cfg = model.veh, model.cfg
    key = (veh.engine, veh.driveline, veh.motor, veh.body.wheel_radius_m, cfg.retarder_spin_nm, cfg.drive_model,
           cfg.overrun_model, cfg.overrun_scale, cfg.engine_braking, cfg.formulation, cfg.geometry, bool(locked_state), float(v_grid[0]), float(v_grid[-1]), int(v_grid.size))
    hit = _CAPABILITY.get(key)
    if hit is None:
        if len(_CAPABILITY) >= 64:
            _CAPABILITY.clear()
        hit = _CAPABILITY[key] = _capability_of(model, v_grid, locked_state)
        hit.setflags(write=False)
    return hit


def _capability_of(model: BusModel, v_grid, locked_state: bool):
    veh = model.veh
    b, d, m = veh.body, veh.driveline, veh.motor
    w_out = v_grid / b.wheel_radius_m * d.final_drive
    w_m = w_out * m.reduction
    with np.errstate(divide="ignore", invalid="ignore"):
        t_cap = np.where(w_m > 1e-6, np.minimum(m.max_torque_nm, m.continuous_kw * W_PER_KW / w_m), m.max_torque_nm)
    out = []
    for gi, ratio in enumerate(d.gear_ratios):
        w_t = w_out * ratio
        locked = np.full(v_grid.size, locked_state)
        _, _, tt = model._full_load(w_t, locked)
        T_out = t_cap * m.reduction + _gear_turbine_to_out(tt, ratio, d.gear_efficiency) - model.cfg.retarder_spin_nm
        out.append(_fd_out_to_wheel(T_out, d.final_drive, d.final_drive_efficiency) / b.wheel_radius_m)
    return np.array(out)


def _track(model: BusModel, t_nodes, v_trace, max_iter: int = 4, gear_log=None, locked_log=None):
    """Follow the trace where the powertrain can; where it cannot, accelerate at its limit and catch up.

    Vectorized passes; between them the speed is integrated forward with the acceleration capped by
    the powertrain's capability at each speed (a sequential sum, needed only when some step fell
    short), with a margin that grows if a pass still falls short.
    """
    veh = model.veh
    b = veh.body
    m_eff = b.mass_kg * b.inertia_factor
    dt = np.diff(t_nodes)
    r = model.run_pass(t_nodes, v_trace, gear_log, locked_log)
    short = r["shortfall_w"] > 1e-6
    ever = short.copy()
    if not short.any():
        r["ever_short"] = ever
        return r, v_trace.copy()
    v_grid = np.linspace(0.0, max(float(v_trace.max()), 1.0) * 1.05, 400)
    caps = (_capability(model, v_grid, False), _capability(model, v_grid, True))
    th = (np.arctan(np.asarray(model.grade_pct, float) / 100.0) if model.grade_pct is not None
          else np.full(dt.size, math.atan(b.grade_pct / 100.0)))
    cos_th, sin_th = np.cos(th), np.sin(th)
    v_cur = v_trace.copy()
    margin = 0.995
    for _ in range(max_iter):
        gear = r["gear"]
        lk = r["locked"]
        start = int(np.argmax(ever))  # from the first step that ever fell short, every pass
        v_new = v_trace.copy()
        # where the bus is on the trace, the next step stays on it unless the trace asks for more
        # than the powertrain gives at the trace's speed: those steps found in whole arrays, the
        # sequential sum run only from each of them until the speed is back on the trace
        vt = v_trace[:-1]
        f_cap_t = np.empty(dt.size)
        sel = (lk.astype(int), gear - 1)
        for li in (0, 1):
            for gi in range(caps[li].shape[0]):
                mk = (sel[0] == li) & (sel[1] == gi)
                if mk.any():
                    f_cap_t[mk] = np.interp(vt[mk], v_grid, caps[li][gi])
        f_road_t = np.where(vt > 0.05, b.mass_kg * G * b.crr * cos_th, 0.0) + 0.5 * b.air_density_kg_m3 * b.cda_m2 * vt * vt \
            + b.mass_kg * G * sin_th
        falls = np.flatnonzero(vt + (margin * f_cap_t - f_road_t) / m_eff * dt < v_trace[1:])
        falls = falls[falls >= start]
        k = int(falls[0]) if falls.size else dt.size
        vn = v_trace[k] if k < dt.size else 0.0
        while k < dt.size:
            f_cap = np.interp(vn, v_grid, caps[int(lk[k])][gear[k] - 1])
            f_road = (b.mass_kg * G * b.crr * cos_th[k] if vn > 0.05 else 0.0) + 0.5 * b.air_density_kg_m3 * b.cda_m2 * vn * vn \
                + b.mass_kg * G * sin_th[k]
            a_max = (margin * f_cap - f_road) / m_eff
            vn = min(v_trace[k + 1], max(0.0, vn + a_max * dt[k]))
            v_new[k + 1] = vn
            k += 1
            if vn == v_trace[k]:  # back on the trace: on to the next step it cannot follow
                i = int(np.searchsorted(falls, k))
                k = int(falls[i]) if i < falls.size else dt.size
                vn = v_trace[k] if k < dt.size else vn
        v_cur = v_new
        r = model.run_pass(t_nodes, v_cur, gear_log, locked_log)
        short = r["shortfall_w"] > 1e-6
        ever |= short
        if not short.any():
            break
        margin -= 0.02
    r["ever_short"] = ever
    return r, v_cur


def simulate(cycle, vehicle=None, effects=(), formulation="physical", dt=0.1, geometry=DEFAULT_GEOMETRY,
             ambient_c: float | None = None) -> SimResult:
    """Run the bus on a drive cycle.

    Parameters
    ----------
    cycle : str or DataFrame
        Bundled cycle name, CSV path, or a DataFrame with ``time_s`` and ``speed_mph``.
    vehicle : Vehicle, str or None
        Preset name or TOML (default ``ic_bus_phev``).
    effects : iterable of str
        Effect names, optionally with parameters: ``"payload_mass:kg=3000"``.
    formulation : "physical" or "seed"
    ambient_c : float, optional
        The air temperature (°C) of the run, for an HVAC load (``hvac_ambient``); without it that
        load draws nothing.
    """
    veh = vehicle if isinstance(vehicle, Vehicle) else load_vehicle(vehicle)
    cfg = apply_effects(RunConfig(vehicle=veh, formulation=formulation, geometry=geometry), effects)
    cyc = cycle if isinstance(cycle, pd.DataFrame) else load_cycle(cycle)
    name = cycle if isinstance(cycle, str) else "custom"
    t0, t1 = float(cyc.time_s.iloc[0]), float(cyc.time_s.iloc[-1])
    t_nodes = np.arange(t0, t1 + dt / 2, dt)
    v_trace = np.interp(t_nodes, cyc.time_s.to_numpy(float), cyc.speed_mph.to_numpy(float)) * MPH
    model = BusModel(cfg)
    if ambient_c is not None:
        model.ambient_c = np.full(t_nodes.size - 1, float(ambient_c))
    r, v_act = _track(model, t_nodes, v_trace)
    trace = _trace(r, veh, v_trace)
    return SimResult(trace, _ledger(r, trace, v_trace, v_act, cfg, name), cfg)


def simulate_trace(t_s, v_m_s, vehicle=None, effects=(), gear=None, locked=None, formulation="physical",
                   geometry=DEFAULT_GEOMETRY, config: RunConfig | None = None, name: str = "logged trace",
                   grade_pct=None, engine=None, battery_temp_c=None, ambient_c=None) -> SimResult:
    """Run the bus on a logged speed trace at the trace's own resolution (no resampling).

    Parameters
    ----------
    t_s, v_m_s : array_like
        Node times (s, increasing) and road speeds (m/s); the steps are the intervals between
        nodes, so the result has ``len(t_s) - 1`` rows at the interval midpoints.
    engine : dict, optional
        The logged engine per *step*: ``speed_rpm`` and ``net_torque_nm`` (brake torque: actual minus
        friction percent torque of the reference torque, NaN where unknown). Where it delivers torque
        the split follows it (see ``BusModel._follow_engine``): a bus whose controller shares the
        demand otherwise than the model's does not pose as an effect.
    grade_pct : array_like, optional
        Road grade (%, + uphill) per *step*, from a logged pitch or altitude; else the body's constant.
    battery_temp_c : array_like, optional
        The pack's logged temperature (°C) per *step*: its resistance follows it (``Battery``); NaN
        steps take the reference temperature.
    ambient_c : array_like, optional
        The logged ambient air temperature (°C) per *step* (J1939 AMB): an HVAC load
        (``Control.hvac_w_per_k``) draws in proportion to its excess over the cabin setpoint; NaN
        steps draw nothing. Without it the HVAC load is off.
    gear, locked : array_like, optional
        The logged gear (1-based; NaN or 0 where unknown) and lockup state (0/1) per *step*:
        followed instead of the preset's shift and lockup schedule, so that a calibration differing
        from the preset's does not pose as a physical effect.
    config : RunConfig, optional
        A prepared run configuration (vehicle and effects already applied); overrides the rest.
    """
    if config is None:
        veh = vehicle if isinstance(vehicle, Vehicle) else load_vehicle(vehicle)
        config = apply_effects(RunConfig(vehicle=veh, formulation=formulation, geometry=geometry), effects)
    t_nodes = np.asarray(t_s, float)
    v_trace = np.maximum(np.nan_to_num(np.asarray(v_m_s, float), nan=0.0), 0.0)
    model = BusModel(config)
    if grade_pct is not None:
        g = np.nan_to_num(np.asarray(grade_pct, float), nan=config.vehicle.body.grade_pct)
        if g.size != t_nodes.size - 1:
            raise ValueError(f"grade_pct has {g.size} values for {t_nodes.size - 1} steps")
        model.grade_pct = g
    if engine is not None:
        w = np.asarray(engine["speed_rpm"], float)
        tq = np.asarray(engine["net_torque_nm"], float)
        if w.size != t_nodes.size - 1 or tq.size != w.size:
            raise ValueError(f"engine log has {w.size} values for {t_nodes.size - 1} steps")
        ok = np.isfinite(w) & np.isfinite(tq)
        model.engine_log = {"w_e": np.where(ok, w, 0.0) * RPM, "t_e": np.where(ok, tq, 0.0), "ok": ok,
                            "delivers": ok & (tq > ENGINE_DELIVERS_NM)}
    if battery_temp_c is not None:
        tb = np.asarray(battery_temp_c, float)
        if tb.size != t_nodes.size - 1:
            raise ValueError(f"battery_temp_c has {tb.size} values for {t_nodes.size - 1} steps")
        model.battery_temp_c = np.where(np.isfinite(tb), tb, config.vehicle.battery.resistance_ref_c)
    if ambient_c is not None:
        ta = np.asarray(ambient_c, float)
        if ta.size != t_nodes.size - 1:
            raise ValueError(f"ambient_c has {ta.size} values for {t_nodes.size - 1} steps")
        model.ambient_c = np.where(np.isfinite(ta), ta, -np.inf)  # unknown: no HVAC draw
    r, v_act = _track(model, t_nodes, v_trace, gear_log=gear, locked_log=locked)
    trace = _trace(r, config.vehicle, v_trace, battery_temp_c=model.battery_temp_c)
    return SimResult(trace, _ledger(r, trace, v_trace, v_act, config, name), config)


def _wh(p, dt):
    return float(np.sum(p * dt) / J_PER_WH)


def _ledger(r, trace, v_trace, v_act, cfg: RunConfig, cycle_name: str) -> dict:
    """The simulation's ledger: the entries the analysis shares from the trace by their one
    definition (:func:`tcdiag.trace.trip_ledger`), then what only a model knows: every source and
    sink of energy from its own physics, the closure, fuel, the cells' energy, the cycle following."""
    from ..trace import trip_ledger

    dt = r["dt"]
    veh = cfg.vehicle
    shared = trip_ledger(trace, dt)
    miles = shared["distance_mi"]
    sinks = {
        "aero_wh": _wh(r["f_aero"] * r["v"], dt),
        "rolling_wh": _wh(r["f_roll"] * r["v"], dt),
        "grade_wh": _wh(r["p_road"] - (r["f_aero"] + r["f_roll"]) * r["v"], dt),
        "kinetic_energy_change_wh": _wh(r["p_inertia"], dt),
        "friction_brakes_wh": _wh(r["p_brake"], dt),
        "final_drive_losses_wh": _wh(r["p_fd"], dt),
        "transmission_gear_losses_wh": _wh(r["p_gear"], dt),
        "retarder_spin_wh": _wh(r["p_ret"], dt),
        "converter_loss_wh": _wh(r["p_slip"], dt),
        "engine_braking_wh": _wh(r["p_eb"], dt),
        "engine_losses_wh": _wh(r["p_eng_loss"], dt),
        "motor_inverter_losses_wh": _wh(r["p_mloss"], dt),
        "battery_resistance_wh": _wh(r["p_r"], dt),
        "accessories_wh": _wh(r["p_acc"], dt),
        "accessories_mech_wh": _wh(r["p_accm"], dt),
    }
    sources = {"battery_chemical_wh": _wh(r["p_chem"], dt), "fuel_wh": _wh(r["p_fuel"], dt)}
    total_src = sum(sources.values())
    total_sink = sum(sinks.values())
    fuel_kg = sources["fuel_wh"] * J_PER_WH / veh.engine.fuel_lhv_j_kg
    gal = fuel_kg / veh.engine.fuel_density_kg_l / L_PER_GAL
    elec_kwh = sources["battery_chemical_wh"] / WH_PER_KWH
    err = (v_act - v_trace) / MPH
    return {
        "cycle": cycle_name, "vehicle": veh.name, "formulation": cfg.formulation, "effects": list(cfg.effects),
        "converter": {"drive": cfg.drive_model if cfg.formulation == "physical" else None,
                      "overrun": cfg.overrun_model, "engine_braking": cfg.engine_braking},
        "distance_mi": miles, "duration_s": float(np.sum(dt)),
        "sources": sources, "sinks": sinks,
        "closure_error_pct": 100.0 * (total_sink - total_src) / max(abs(total_src), 1e-9),
        "fuel_gal": gal, "mpg": miles / gal if gal > 0 else None,
        "battery_cell_kwh": elec_kwh,
        **shared,
        "shortfall_time_s": float(np.sum(dt[r.get("ever_short", r["shortfall_w"] > 1e-6)])),
        "cycle_following_rms_mph": float(np.sqrt(np.mean(err * err))),
        "cycle_following_max_mph": float(np.max(np.abs(err))),
        "soc_final_pct": float(100.0 * r["soc"][-1]),
    }


def _trace(r, veh: Vehicle, v_trace, battery_temp_c=None) -> pd.DataFrame:
    e = veh.engine
    ref = e.reference_torque_nm
    w = RAD_S_TO_RPM
    p_el = r["p_elec"]
    # accelerator: the engine's fuelling fraction while it is commanded, 0 when it idles or is dragged
    tmax = _engine_tmax(veh, r["wi"])
    acc_pedal = np.where(r["engine_on"], np.clip(100 * (r["ti"] + r["fr"]) / np.maximum(tmax + r["fr"], 1), 0.5, 100), 0.0)
    mode = np.where(r["tau_m"] < 0, 3, 1)
    return pd.DataFrame({
        "time_s": r["t"],
        "vehicle_speed_kph": r["v"] * M_S_TO_KPH,
        "cycle_speed_kph": 0.5 * (v_trace[1:] + v_trace[:-1]) * M_S_TO_KPH,
        "engine_speed_rpm": r["wi"] * w,
        "trans_input_speed_rpm": r["w_t"] * w,
        "trans_output_speed_rpm": r["w_out"] * w,
        "motor_speed_rpm": r["w_m"] * w,
        "motor_torque_nm": r["tau_m"],
        "motor_current_a": np.abs(p_el) / np.maximum(r["v_term"], 1.0) / 0.9,
        "dc_bus_voltage_v": r["v_term"],
        "battery_voltage_v": r["v_term"],
        "battery_current_a": r["I"],
        "battery_soc_pct": 100.0 * r["soc"],
        # the pack at its resistance's reference temperature unless a logged one was followed
        "battery_temp_c": np.full(r["t"].size, veh.battery.resistance_ref_c) if battery_temp_c is None else np.asarray(battery_temp_c, float),
        "motor_temp_c": np.full(r["t"].size, 60.0),
        "inverter_temp_c": np.full(r["t"].size, 50.0),
        "hybrid_mode": mode.astype(float),
        "gear_current": r["gear"].astype(float),
        "gear_selected": r["gear"].astype(float),
        "gear_ratio_actual": r["ratio"],
        "tc_lockup_engaged": r["locked"].astype(float),
        "shift_in_process": r["shifting"].astype(float),
        "driveline_engaged": np.ones(r["t"].size),
        # J1939 SPN 513 (EEC1 actual engine percent torque) is indicated torque, 0-125 % of the reference
        # torque: brake torque plus friction; a fuel-cut engine sends 0, never a negative value. SPN 512
        # (driver's demand) likewise; SPN 514 (EEC3 nominal friction) carries the friction
        "engine_torque_pct": np.clip(100.0 * (r["ti"] + r["fr"]) / ref, 0, 125),
        "engine_demand_torque_pct": np.clip(100.0 * (r["ti"] + r["fr"]) / ref, 0, 125),
        "engine_friction_torque_pct": np.clip(100.0 * r["fr"] / ref, -125, 125),
        # SPN 544 (EC1, every 5 s as a transport session): the reference the percent torques are of
        "engine_reference_torque_nm": np.full(r["t"].size, float(ref)),
        "accelerator_pedal_pct": acc_pedal,
        "brake_switch": (r["T_brake_w"] < -1.0).astype(float),
        "retarder_torque_pct": np.zeros(r["t"].size),
        # ground truth, not on the bus
        "turbine_torque_nm": r["tt"],
        "impeller_torque_nm": r["ti"],
        "state_code": r["state"].astype(np.int8),
        "converter_loss_w": r["p_slip"],
        "engine_braking_w": r["p_eb"],
        "motor_power_w": r["p_mech"],
        "battery_cell_power_w": r["p_chem"],
        "battery_terminal_power_w": r["p_term"],
        "fuel_power_w": r["p_fuel"],
    })
