"""Every logged sample's converter state and loss, engine braking, and the trip ledger.

Input is the decoded wide table (one column per canonical signal on a fixed grid). The method:

* **impeller speed** = engine speed (EEC1).
* **turbine speed** = transmission input speed (ETC1) when logged; else output speed (ETC1, else the
  motor speed over its reduction) times the gear ratio of the current gear (ETC2); with no gear
  either, the gear is inferred (below). Never from the vehicle speed alone: that would rest on the
  preset's tire radius, final drive and shift schedule at once.
* **gear inference** (no ETC2): where ETC1 logs both shaft speeds, the gear is the one whose ratio the
  input/output speed ratio matches (within 3 %, output above 100 rpm); during a shift (the ratio
  between two gears) the last matched gear is held. Without the input speed: the bus's own shift
  schedule applied to the vehicle speed (with its hysteresis), corrected wherever the speeds pin the
  gear: with lockup engaged the engine turns with the turbine, so the gear is the one whose ratio
  brings the output speed to the engine speed. Failure cases of the schedule: a different shift
  schedule (another calibration, kick-down, manual hold), and grade or load shifts; then the inferred
  gear is wrong between shift points, which shows as a jump of the speed ratio.
* **lockup inference** (no ETC1 lockup bit): locked where the engine turns with the turbine, within
  1 %, for at least 1 s, 200 rpm or more above idle (a converter in drive slips more than that, one
  in overrun or at idle is not above idle); with the gear inferred too, the turbine is the output
  speed times any gear's ratio, and the gear matched is the gear.
* **state** per sample: regime 1 (SR below the coupling point), regime 2, regime 3 (SR above 1),
  locked (ETC1 lockup engaged), no-flow (|SR − 1| below 0.5 %: no torque either way), neutral (gear
  0), unknown (a needed speed is missing); a separate ``shifting`` column flags ETC1's shift in
  process (where the turbine speed is derived from the gear it is least certain there).
* **torques, flow and loss** from the known-speeds mode of the converter model (physics by default;
  the drive and overrun models can be chosen separately, as a simulation run used them); where the
  engine torque is logged (EEC1), the known-impeller solution gives a turbine speed as a cross-check.
* **engine braking**: the power the driveline pushes into the engine, −τ_e·ω_i where positive: τ_e is
  the converter's impeller torque when unlocked; when locked it is the logged engine torque, or
  with none, minus the friction torque (EEC3) while the accelerator is released.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd

from ..converter import DEFAULT_GEOMETRY, get_model
from ..converter.states import NO_FLOW_BAND, STATE_NAMES, ConverterState, classify
from ..errors import CaptureFormatError
from ..ledger import EnergyLedger
from ..trace import trip_ledger as shared_ledger
from ..units import J_PER_WH, KM_PER_MILE, MPH, RPM, W_PER_KW
from ..vehicle.params import Vehicle, load_vehicle

S = ConverterState
STATES = STATE_NAMES  # the categories of the ``state`` column, by code
ST = {n: i for i, n in enumerate(STATES)}
STOP_KPH = 0.2  # below this logged road speed (or turbine below 1 % of the impeller) the bus is at rest


@dataclass(frozen=True)
class AnalysisOptions:
    """How a capture is analyzed: the vehicle, the converter models, what to leave out.

    ``drive_model`` is used in regimes 1–2 and at stall, ``overrun_model`` in regime 3 (names of
    :data:`tcdiag.converter.MODEL_NAMES`); ``no_flow_band`` is the half-width of the no-flow band
    around SR = 1; ``drop`` removes signals (to exercise the fallbacks).
    """

    vehicle: Vehicle | str | None = None
    drive_model: str = "physics"
    overrun_model: str = "physics"
    geometry: str = DEFAULT_GEOMETRY
    no_flow_band: float = NO_FLOW_BAND
    drop: tuple = ()

    def with_(self, **kw) -> "AnalysisOptions":
        """A copy with the given fields replaced."""
        return replace(self, **kw)


@dataclass
class Analysis:
    """What an analysis returns: per-sample ``states`` (DataFrame, or dict of arrays on the live
    path), the trip ``ledger`` (see :func:`trip_ledger`), ``notes`` on what was missing and how it
    was worked around, and ``capabilities``: which source each computed quantity came from."""

    states: pd.DataFrame
    ledger: dict
    notes: list = field(default_factory=list)
    capabilities: dict = field(default_factory=dict)
    figures: dict = field(default_factory=dict)

    @property
    def energy(self):
        """The typed :class:`tcdiag.ledger.EnergyLedger` of the entries the simulation shares."""
        return EnergyLedger.from_ledger(self.ledger, "analysis")


def _col(w, name: str):
    """A column of a wide table (DataFrame or mapping of arrays) as float, None if absent or all NaN."""
    if name in w:
        a = np.asarray(w[name], dtype=float)
        if np.isfinite(a).any():
            return a
    return None


def states_frame(cols: dict) -> pd.DataFrame:
    """The states table from its columns (``state_code`` becomes the ``state`` category too)."""
    code = np.asarray(cols["state_code"], dtype=np.int8)
    out = {"timestamp_s": cols["timestamp_s"], "state": pd.Categorical.from_codes(code, STATES)}
    out.update({k: v for k, v in cols.items() if k != "timestamp_s"})
    return pd.DataFrame(out)


ANALYSIS_SIGNALS = ("engine_speed_rpm", "trans_input_speed_rpm", "trans_output_speed_rpm", "motor_speed_rpm",
                    "motor_torque_nm", "vehicle_speed_kph", "gear_current", "tc_lockup_engaged", "shift_in_process",
                    "engine_torque_pct", "engine_friction_torque_pct", "accelerator_pedal_pct", "battery_voltage_v",
                    "battery_current_a")


def _schmitt_gear(mph, veh: Vehicle):
    from ..vehicle.model import gear_schedule

    m = np.nan_to_num(mph, nan=0.0)
    return gear_schedule(m, veh).astype(float)


def infer_gear(w_out, w_e, mph, locked, veh: Vehicle):
    """Gear from the shift schedule, corrected by the speeds where lockup pins it (see module doc).

    ``w_out``, ``w_e``: output shaft and engine speeds (rad/s); ``mph``: road speed; ``locked``:
    lockup engaged (0/1). Returns the gear number per sample (float, 1-based)."""
    g = _schmitt_gear(mph, veh)
    ratios = np.asarray(veh.driveline.gear_ratios)
    if w_e is not None and w_out is not None and locked is not None:
        lk = (locked > 0.5) & (w_out > 1) & np.isfinite(w_e)
        if lk.any():
            cand = w_out[lk, None] * ratios[None, :]
            best = np.argmin(np.abs(np.log(np.maximum(cand, 1e-9) / np.maximum(w_e[lk, None], 1e-9))), axis=1) + 1
            g[lk] = best
    return g


@dataclass
class _Speeds:
    """The speeds one analysis rests on (rad/s; mph for the road), with where each came from."""

    w_e: np.ndarray | None
    w_out: np.ndarray | None
    w_t: np.ndarray | None
    mph: np.ndarray | None
    gear: np.ndarray | None
    locked: np.ndarray
    shifting: np.ndarray
    sources: dict


GEAR_MATCH = 0.03  # a shaft-speed ratio within 3 % of a gear's ratio is that gear (a shift is between two)
SHAFT_MIN_RPM = 100.0  # output shaft speed below which its ratio is not read (1/8-rpm steps, a stop)
LOCK_MATCH = 0.01  # engine and turbine within 1 %: a converter in drive slips more, at the coupling point 2-5 %
LOCK_HOLD_S = 1.0  # ... held this long
LOCK_ABOVE_IDLE_RPM = 200.0  # ... this far above idle (an idling engine meets a slow turbine in passing)


def logged_gear(w, veh: Vehicle, notes: list | None = None):
    """ETC2's current gear (SPN 523) where it is a gear of this transmission (0 = neutral, 1..N
    forward), NaN elsewhere: reverse (negative), park (251, which the DBC's offset makes 126) and
    values no gear of the vehicle has are counted in the notes, not clipped to a gear. None when
    not logged."""
    g = _col(w, "gear_current")
    if g is None:
        return None
    n_g = len(veh.driveline.gear_ratios)
    bad = np.isfinite(g) & ((g < 0) | (g > n_g) | (g != np.round(g)))
    if bad.any():
        if notes is not None:
            notes.append(f"current gear (ETC2) at {int(bad.sum())} samples ({bad.mean():.1%}) is no forward gear of "
                         f"this transmission (0-{n_g}: reverse, park or a fault): unknown there")
        g = np.where(bad, np.nan, g)
        if not np.isfinite(g).any():
            return None
    return g


def gear_from_shafts(w_in, w_out, mph, veh: Vehicle):
    """The gear from ETC1's input and output shaft speeds (rad/s), where their ratio is a gear's
    (within :data:`GEAR_MATCH`); while the ratio lies between gears (a shift) the last matched gear is
    held; at a stop, below :data:`SHAFT_MIN_RPM` of output speed and before the first match, the
    shift schedule's gear. Returns the gear per sample (float, 1-based)."""
    ratios = np.asarray(veh.driveline.gear_ratios)
    g = _schmitt_gear(mph, veh) if mph is not None else np.ones(w_out.size)
    ok = np.isfinite(w_in) & np.isfinite(w_out) & (w_out > SHAFT_MIN_RPM * RPM) & (w_in > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        dev = np.abs(np.log(np.where(ok, w_in / np.where(ok, w_out, 1.0), 1.0)[:, None] / ratios[None, :]))
    best = np.argmin(dev, axis=1)
    pinned = ok & (dev[np.arange(best.size), best] < np.log1p(GEAR_MATCH))
    idx = np.maximum.accumulate(np.where(pinned, np.arange(best.size), -1))
    hold = ok & ~pinned & (idx >= 0)
    g = g.copy()
    g[pinned] = best[pinned] + 1
    g[hold] = best[idx[hold]] + 1
    return g


def _runs_at_least(mask, k: int):
    """``mask`` with its runs of True shorter than ``k`` samples set False."""
    m = np.asarray(mask, bool)
    if k <= 1 or not m.any():
        return m
    d = np.diff(np.concatenate([[0], m.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    keep = ends - starts >= k
    edge = np.zeros(m.size + 1, np.int64)  # +1 where a kept run starts, -1 where it ends: no loop over runs
    np.add.at(edge, starts[keep], 1)
    np.add.at(edge, ends[keep], -1)
    return np.cumsum(edge[:-1]) > 0


def infer_lockup(w_e, w_t_by_gear, dt_s: float, veh: Vehicle):
    """Lockup where the engine turns with the turbine (see module doc). ``w_t_by_gear``: the turbine
    speed per sample, shape (n,) when the gear is known, (n, gears) for every gear when it is not.
    Returns (locked 0/1 per sample, the matched gear per sample: 1-based, 0 where not locked)."""
    wt = np.asarray(w_t_by_gear, float)
    wt2 = wt[:, None] if wt.ndim == 1 else wt
    ok = np.isfinite(w_e)[:, None] & np.isfinite(wt2) & (wt2 > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        dev = np.where(ok, np.abs(np.log(np.where(ok, w_e[:, None] / np.where(ok, wt2, 1.0), 1.0))), np.inf)
    best = np.argmin(dev, axis=1)
    close = (dev[np.arange(best.size), best] < np.log1p(LOCK_MATCH)) & \
        (np.nan_to_num(w_e, nan=0.0) > (veh.engine.idle_rpm + LOCK_ABOVE_IDLE_RPM) * RPM)
    k = max(int(round(LOCK_HOLD_S / dt_s)), 1) if dt_s > 0 else 1
    # a run must hold one gear: a change of the matched gear starts a new run
    locked = np.zeros(best.size, bool)
    for gi in np.unique(best[close]):
        locked |= _runs_at_least(close & (best == gi), k)
    gear = np.where(locked, best + 1, 0) if wt.ndim == 2 else np.where(locked, 1, 0)
    return locked.astype(float), gear


def _speeds(w, veh: Vehicle, n: int, notes: list) -> _Speeds:
    """Step 1: impeller, output and turbine speeds, road speed and gear, with the fallbacks."""
    d = veh.driveline
    ratios = np.asarray(d.gear_ratios)
    eng = _col(w, "engine_speed_rpm")
    w_e = eng * RPM if eng is not None else None
    vkph = _col(w, "vehicle_speed_kph")
    mph = vkph / KM_PER_MILE if vkph is not None else None
    if _col(w, "trans_output_speed_rpm") is not None:
        w_out = _col(w, "trans_output_speed_rpm") * RPM
        out_src = "ETC1 output shaft speed"
    elif _col(w, "motor_speed_rpm") is not None:
        w_out = _col(w, "motor_speed_rpm") * RPM / veh.motor.reduction
        out_src = "motor speed / reduction"
        notes.append("transmission output speed (ETC1) missing: taken from the motor speed over its reduction")
    else:
        # not from the vehicle speed: that would rest on the tire radius, the final drive and the shift
        # schedule of the preset all at once, and on another vehicle give confident nonsense
        w_out, out_src = None, None
    if mph is None and w_out is not None:
        mph = w_out / d.final_drive * veh.body.wheel_radius_m / MPH
        notes.append("vehicle speed (CCVS1) missing: taken from the output shaft speed")
    t = np.asarray(w["timestamp_s"], float) if "timestamp_s" in w else None
    dt_s = float(np.median(np.diff(t))) if t is not None and t.size > 1 else 0.1
    locked = _col(w, "tc_lockup_engaged")
    lock_src = "ETC1 lockup engaged" if locked is not None else None
    sh = _col(w, "shift_in_process")
    shifting = np.nan_to_num(sh, nan=0.0) > 0.5 if sh is not None else np.zeros(n, bool)
    tis = _col(w, "trans_input_speed_rpm")
    gear = logged_gear(w, veh, notes)
    gear_src = "ETC2 current gear"
    if gear is None:
        if tis is not None and w_out is not None:
            gear = gear_from_shafts(tis * RPM, w_out, mph, veh)
            gear_src = "inferred (input/output shaft speed ratio)"
            notes.append("current gear (ETC2) missing: inferred from ETC1's input/output shaft speed ratio "
                         "(the last matched gear held through a shift)")
        elif mph is not None:
            if locked is None and w_e is not None and w_out is not None:
                locked, _ = infer_lockup(w_e, w_out[:, None] * ratios[None, :], dt_s, veh)
                lock_src = "inferred (engine speed = output speed × a gear's ratio, held 1 s)"
            gear = infer_gear(w_out, w_e, mph, locked, veh)
            gear_src = "inferred (shift schedule, corrected by lockup speeds)"
            notes.append("current gear (ETC2) missing: inferred from the vehicle speed with the bus's shift schedule, "
                         "corrected by the engine/output speed ratio wherever lockup is engaged")
        else:
            gear_src = None
    if tis is not None:
        w_t, t_src = tis * RPM, "ETC1 input shaft speed"
    elif w_out is not None and gear is not None:
        g = np.clip(np.nan_to_num(gear, nan=0).astype(int), 0, len(ratios))
        r_g = np.where(g > 0, ratios[np.maximum(g, 1) - 1], np.nan)
        w_t = w_out * r_g
        t_src = f"output speed × ratio of the {'logged' if gear_src and gear_src.startswith('ETC2') else 'inferred'} gear"
        notes.append("transmission input speed (ETC1) missing: turbine speed = output speed × gear ratio")
    else:
        w_t, t_src = None, None
    if locked is None and w_e is not None and w_t is not None:
        locked, _ = infer_lockup(w_e, w_t, dt_s, veh)
        lock_src = "inferred (engine speed = turbine speed, held 1 s)"
    if lock_src is None:
        notes.append("lockup state (ETC1) missing: no sample is classified locked")
    elif lock_src.startswith("inferred"):
        notes.append(f"lockup state (ETC1) missing: {lock_src} — locked where the engine turns with the turbine "
                     f"within {LOCK_MATCH:.0%} for {LOCK_HOLD_S:g} s, {LOCK_ABOVE_IDLE_RPM:.0f} rpm or more above idle")
    locked_b = (np.nan_to_num(locked, nan=0.0) > 0.5) if locked is not None else np.zeros(n, bool)
    src = {"impeller_speed": "EEC1 engine speed" if w_e is not None else None, "turbine_speed": t_src,
           "output_speed": out_src, "gear": gear_src, "lockup": lock_src}
    return _Speeds(w_e, w_out, w_t, mph, gear, locked_b, shifting, src)


def _classify_and_evaluate(sp: _Speeds, opt: AnalysisOptions, n: int, notes: list) -> dict:
    """Step 2: every sample's state (:func:`tcdiag.converter.states.classify`) and, from the
    converter models' known-speeds mode, its flow, torques and loss."""
    out = {k: np.full(n, np.nan) for k in ("sr", "Q", "tau_i", "tau_t", "loss")}
    out["state"] = np.full(n, S.UNKNOWN, dtype=np.int8)
    drv = get_model(opt.drive_model, opt.geometry)
    ovr = get_model(opt.overrun_model, opt.geometry)
    out["drive"] = drv
    if sp.w_e is None or sp.w_t is None:
        notes.append("engine speed or turbine speed unavailable: no converter state or loss can be computed")
        return out
    ok = np.isfinite(sp.w_e) & np.isfinite(sp.w_t)
    wi_ = np.where(ok, np.maximum(sp.w_e, 0.0), 0.0)
    wt_ = np.where(ok, np.maximum(sp.w_t, 0.0), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        out["sr"] = np.where(wi_ > 0, wt_ / wi_, np.where(wt_ > 0, np.inf, np.nan))
    neutral = (np.nan_to_num(sp.gear, nan=1) == 0) if sp.gear is not None else None
    # at rest in gear: the turbine is held while the engine idles (stall-at-stop); the road speed says
    # so where logged, else a turbine below 1 % of the impeller speed
    if sp.mph is not None:
        held = (np.nan_to_num(sp.mph, nan=0.0) * KM_PER_MILE < STOP_KPH) & (wi_ > 0)
    else:
        held = (wt_ < 0.01 * wi_) & (wi_ > 0)
    state = classify(wi_, wt_, drv.coupling_point, locked=sp.locked, neutral=neutral, stopped=held & ~sp.locked,
                     no_flow_band=opt.no_flow_band, valid=ok)
    # during a shift the ratio changes; the regime keeps being computed from the derived turbine
    # speed (ETC2 changes the gear at the shift), and the `shifting` column flags those samples
    out["state"] = state
    for sel, model in (np.isin(state, (S.REGIME_1, S.REGIME_2, S.STALL_AT_STOP)), drv), (state == S.REGIME_3, ovr):
        j = np.flatnonzero(sel)
        if j.size:
            op = model.known_speeds(wi_[j], wt_[j])
            out["Q"][j], out["tau_i"][j], out["tau_t"][j], out["loss"][j] = op.Q, op.tau_i, op.tau_t, op.loss
    nf = np.isin(state, (S.NO_FLOW, S.LOCKED, S.NEUTRAL))
    out["loss"][nf] = 0.0
    out["Q"][nf] = 0.0
    out["tau_i"][state == S.NO_FLOW] = 0.0
    out["tau_t"][state == S.NO_FLOW] = 0.0
    return out


def reference_torque(w, veh: Vehicle, notes: list | None = None):
    """The engine reference torque (N·m) the J1939 percent torques are of, and where it came from:
    the engine's own EC1 broadcast (SPN 544, a transport-protocol message every 5 s) when the capture
    carries it, else the vehicle preset's ``reference_torque_nm``. A bus whose engine differs from
    the preset then still gets its torques in N·m right."""
    preset = float(veh.engine.reference_torque_nm)
    col = _col(w, "engine_reference_torque_nm")
    if col is not None:
        v = col[np.isfinite(col)]
        v = v[(v >= 50.0) & (v <= 64255.0)]  # SPN 544's range; 0 and absurd values are not a reference
        if v.size:
            ref = float(np.median(v))
            if notes is not None and abs(ref - preset) > 0.005 * preset:
                notes.append(f"engine reference torque from the bus (EC1, SPN 544): {ref:.0f} N·m, not the vehicle "
                             f"preset's {preset:.0f} N·m; the percent torques are taken of the bus's value")
            return ref, f"EC1 (SPN 544): {ref:.0f} N·m"
    return preset, f"vehicle preset: {preset:.0f} N·m (no EC1 on the bus)"


def friction_line_nm(veh: Vehicle, rpm):
    """The preset engine's friction line a + b·rpm (N·m): what stands in for EEC3's nominal friction
    torque (SPN 514) when a capture lacks it (here and in the gap diagnosis's trips)."""
    e = veh.engine
    return e.friction_a_nm + e.friction_b_nm_per_rpm * rpm


def engine_net_torque(w, veh: Vehicle, notes: list):
    """Net (brake) engine torque from J1939, N·m, or None.

    EEC1's "actual engine percent torque" (SPN 513) is *indicated* torque, 0–125 % of the reference
    torque, never negative; EEC3's "nominal friction percent torque" (SPN 514) is the friction and
    pumping the engine overcomes. Net torque = (SPN 513 − SPN 514) × reference torque (SPN 544 from
    EC1, else the vehicle preset's: :func:`reference_torque`). Without SPN 514 the preset's friction
    line stands in, and so it does at the samples where SPN 514 is missing (before its first frame,
    a gap in its frames, a not-available value) while SPN 513 is there; the gap diagnosis's logged
    engine is this same torque (``gap.trips._engine``)."""
    ref, _ = reference_torque(w, veh)
    etq = _col(w, "engine_torque_pct")
    if etq is None:
        return None, None
    fric = _col(w, "engine_friction_torque_pct")
    eng = _col(w, "engine_speed_rpm")
    line = friction_line_nm(veh, eng) if eng is not None else np.full(etq.shape, friction_line_nm(veh, 0.0))
    if fric is not None:
        gaps = ~np.isfinite(fric) & np.isfinite(etq)
        if gaps.any():
            notes.append(f"nominal friction torque (EEC3 SPN 514) missing at {gaps.mean():.1%} of the samples with an "
                         "indicated torque: the preset's friction line stands in there")
        net = np.where(np.isfinite(fric), (etq - fric) * ref / 100.0, etq * ref / 100.0 - line)
        return net, "EEC1 indicated − EEC3 friction (SPN 513 − 514)"
    notes.append("nominal friction torque (EEC3 SPN 514) missing: net engine torque = indicated torque − the preset's friction line")
    return etq * ref / 100.0 - line, "EEC1 indicated − preset friction"


def _engine_braking(w, sp: _Speeds, ev: dict, veh: Vehicle, n: int, notes: list):
    """Step 3: engine torque and engine braking −τ_e·ω_i (W, ≥ 0), and the known-impeller cross-check.

    Unlocked, τ_e is the converter's impeller torque; locked, the net engine torque from J1939
    (:func:`engine_net_torque`), or with no EEC1 at all minus the friction (EEC3) while the
    accelerator is released."""
    ref, _ = reference_torque(w, veh)
    tau_e_log, src = engine_net_torque(w, veh, notes)
    fric = _col(w, "engine_friction_torque_pct")
    tau_f = fric * ref / 100.0 if fric is not None else None
    acc = _col(w, "accelerator_pedal_pct")
    tau_e = ev["tau_i"].copy()
    lk = sp.locked
    if lk.any():
        if tau_e_log is not None:
            tau_e[lk] = tau_e_log[lk]
        elif tau_f is not None:
            released = np.nan_to_num(acc, nan=0.0) <= 0.0 if acc is not None else np.ones(n, bool)
            tau_e[lk] = np.where(released[lk], -tau_f[lk], np.nan)
            notes.append("engine torque (EEC1) missing: locked engine braking from the friction torque (EEC3) while the accelerator is released")
    if sp.w_e is not None:  # NaN where the engine torque is unknown: not computed, not zero
        p_eb = np.where(np.isfinite(tau_e), np.maximum(-np.nan_to_num(tau_e) * np.nan_to_num(sp.w_e), 0.0), np.nan)
    else:
        p_eb = np.full(n, np.nan)
    wt_check = np.full(n, np.nan)
    if tau_e_log is not None and sp.w_e is not None:
        sel = np.flatnonzero((ev["state"] == S.REGIME_1) & (tau_e_log > 20.0))
        if sel.size:
            op = ev["drive"].known_impeller(tau_e_log[sel], sp.w_e[sel])
            wt_check[sel] = op.omega_t / RPM
    return tau_e, p_eb, wt_check, src


def analyze_wide(wide, vehicle=None, drive_model="physics", overrun_model="physics",
                 geometry=DEFAULT_GEOMETRY, no_flow_band=NO_FLOW_BAND, drop=(), ledger: bool = True,
                 as_frame: bool = True, options: AnalysisOptions | None = None) -> Analysis:
    """Classify every sample and compute its loss.

    ``wide`` is a DataFrame or a mapping of equal-length arrays of canonical signals (physical
    units: rpm, N·m, km/h, V, A, %) with ``timestamp_s``. ``options`` (an :class:`AnalysisOptions`)
    replaces the loose keyword arguments when given. ``ledger=False`` skips the trip ledger (the
    live path sums its own); ``as_frame=False`` returns the states as a dict of arrays (see
    :func:`states_frame`), which the live path uses to keep pandas off its per-batch work.
    """
    opt = options or AnalysisOptions(vehicle=vehicle, drive_model=drive_model, overrun_model=overrun_model,
                                     geometry=geometry, no_flow_band=no_flow_band, drop=tuple(drop))
    veh = opt.vehicle if isinstance(opt.vehicle, Vehicle) else load_vehicle(opt.vehicle)
    w = {c: wide[c] for c in wide if c not in opt.drop} if opt.drop else wide
    t = np.asarray(w["timestamp_s"], dtype=float)
    n = t.size
    notes: list = []
    dt = np.full(n, float(np.median(np.diff(t))) if n > 1 else 0.0)

    sp = _speeds(w, veh, n, notes)
    ev = _classify_and_evaluate(sp, opt, n, notes)
    tau_e, p_eb, wt_check, tq_src = _engine_braking(w, sp, ev, veh, n, notes)
    caps = dict(sp.sources)
    caps["engine_torque"] = tq_src
    ref_nm, ref_src = reference_torque(w, veh, notes if tq_src is not None or _col(w, "engine_friction_torque_pct") is not None else None)
    caps["engine_reference_torque"] = ref_src
    caps["motor"] = "MOTOR_STATUS" if _col(w, "motor_torque_nm") is not None else None
    caps["battery"] = "BATTERY_STATUS" if _col(w, "battery_current_a") is not None else None
    # motor, battery
    tm = _col(w, "motor_torque_nm")
    ms = _col(w, "motor_speed_rpm")
    p_motor = tm * ms * RPM if (tm is not None and ms is not None) else np.full(n, np.nan)
    bv, bi = _col(w, "battery_voltage_v"), _col(w, "battery_current_a")
    p_batt = bv * bi if (bv is not None and bi is not None) else np.full(n, np.nan)
    if bv is None or bi is None:
        notes.append("battery voltage or current (BATTERY_STATUS) missing: no battery energy or kWh per mile")

    nan = np.full(n, np.nan)
    eng = _col(w, "engine_speed_rpm")
    vkph = _col(w, "vehicle_speed_kph")
    cols = {
        "timestamp_s": t, "state_code": ev["state"],
        "speed_ratio": ev["sr"], "engine_speed_rpm": eng if eng is not None else nan,
        "turbine_speed_rpm": sp.w_t / RPM if sp.w_t is not None else nan,
        "gear": sp.gear if sp.gear is not None else nan, "vehicle_speed_kph": vkph if vkph is not None else nan,
        "q_m3_s": ev["Q"], "impeller_torque_nm": ev["tau_i"], "turbine_torque_nm": ev["tau_t"], "converter_loss_w": ev["loss"],
        "engine_torque_nm": tau_e, "engine_braking_w": p_eb, "turbine_speed_from_engine_torque_rpm": wt_check,
        "motor_torque_nm": tm if tm is not None else nan, "motor_speed_rpm": ms if ms is not None else nan,
        "motor_power_w": p_motor, "battery_terminal_power_w": p_batt, "shifting": sp.shifting, "locked": sp.locked,
    }
    states = states_frame(cols) if (as_frame or ledger) else cols
    led = trip_ledger(states, dt, sp.mph) if ledger else {}
    led["method"] = {"turbine_speed": sp.sources["turbine_speed"], "gear": sp.sources["gear"],
                     "output_speed": sp.sources["output_speed"], "engine_torque": tq_src,
                     "engine_reference_torque_nm": ref_nm, "engine_reference_torque": ref_src,
                     "drive_model": opt.drive_model, "overrun_model": opt.overrun_model, "geometry": opt.geometry,
                     "vehicle": veh.name, "no_flow_band": opt.no_flow_band}
    return Analysis(states, led, notes, caps)


def _bursts(t, loss, v, threshold_w=2000.0, gap_s=1.0, top=5):
    """Contiguous intervals of converter loss above a threshold (seed Fig 4-6), largest first."""
    hot = np.nan_to_num(loss) > threshold_w
    if not hot.any():
        return []
    idx = np.flatnonzero(hot)
    dtm = np.median(np.diff(t)) if t.size > 1 else 0.1
    breaks = np.flatnonzero(np.diff(t[idx]) > gap_s) + 1
    out = []
    for seg in np.split(idx, breaks):
        lo, hi = seg[0], seg[-1]
        e = float(np.nansum(loss[lo:hi + 1]) * dtm / J_PER_WH)
        out.append({"start_s": float(t[lo]), "end_s": float(t[hi] + dtm), "energy_wh": e,
                    "peak_kw": float(np.nanmax(loss[lo:hi + 1]) / W_PER_KW),
                    "mean_speed_kph": float(np.nanmean(v[lo:hi + 1])) if v is not None else None})
    out.sort(key=lambda b: -b["energy_wh"])
    return out[:top]


def trip_ledger(states: pd.DataFrame, dt, mph) -> dict:
    """The trip ledger of a states table: the entries the simulation shares, by their one definition
    (:func:`tcdiag.trace.trip_ledger`: time, loss and engine braking by converter state, distance,
    terminal battery energy, kWh/mi, motor traction and regeneration, the shares), the samples, the
    largest loss bursts and the cumulative loss; ``None`` where not computed. ``dt``: step lengths
    (s), ``mph``: road speed per step."""
    led = shared_ledger(states, dt, speed_kph=None if mph is None else np.asarray(mph, float) * KM_PER_MILE)
    loss = states.converter_loss_w.to_numpy()
    t = states.timestamp_s.to_numpy()
    v = states.vehicle_speed_kph.to_numpy()
    cum = np.nancumsum(np.nan_to_num(loss) * dt) / J_PER_WH
    led["samples"] = int(len(states))
    led["loss_bursts"] = _bursts(t, loss, v)
    led["cumulative_loss_final_wh"] = float(cum[-1]) if cum.size else 0.0
    return led


def analyze_capture(path, dbc_paths=None, vehicle=None, rate_hz: float = 20.0, drive_model="physics",
                    overrun_model="physics", geometry=DEFAULT_GEOMETRY, fmt=None, strict=False, drop=(),
                    source_filter=None, signal_map=None):
    """Read, decode and analyze a capture. Returns (Analysis, frames, decoded)."""
    from ..decode import decode_capture

    from ..capture.clock import check_grid, time_axis_problem

    check_grid(0.0, 0.0, rate_hz)
    frames, decoded, dbcs = decode_capture(path, dbc_paths, fmt=fmt, strict=strict, source_filter=source_filter,
                                           signal_map=signal_map)
    problem = time_axis_problem(frames.timestamp_s, len(frames.channels)) if len(frames) else None
    if problem:  # energies integrated over no time would be zeros that look like a result
        raise CaptureFormatError(f"{path}: {problem}; nothing to analyze")
    if len(frames):
        check_grid(float(frames.timestamp_s[0]), float(frames.timestamp_s[-1]), rate_hz, len(decoded.signals) + 40)
    wide = decoded.wide(rate_hz=rate_hz, method="linear")
    extra_notes = [f"DBC: {w}" for w in dbcs.warnings]
    if decoded.stats.get("undecodable_frames"):
        extra_notes.append("frames cantools could not decode (counted, not dropped in silence): "
                           + ", ".join(f"{k} {v}" for k, v in decoded.stats["undecodable_frames"].items()))
    a = analyze_wide(wide, vehicle=vehicle, drive_model=drive_model, overrun_model=overrun_model, geometry=geometry, drop=drop)
    a.ledger["capture"] = {"path": str(path), "frames": len(frames), "skipped": frames.skipped.as_dict(),
                           "unknown_frames": decoded.stats["unknown_frames"], "signals": sorted(decoded.signals),
                           "rate_hz": rate_hz}
    missing = [s for s in REQUIRED + USEFUL if s not in decoded.signals]
    a.ledger["missing_signals"] = missing
    a.ledger["capture"]["canonical_signals"] = dict(sorted(dbcs.mapping.items()))
    if REQUIRED[0] in missing:
        a.notes.insert(0, f"{REQUIRED[0]} is not in the capture (or the DBCs do not map it): no converter state or loss "
                          "is computed (shown as —); map it by SPN in the DBC or with --signal-map")
    a.notes.extend(extra_notes)
    from ..capture.clock import changed, describe

    if frames.clock and changed(frames.clock) or frames.clock.get("n_gaps"):
        a.notes.insert(0, describe(frames.clock, len(frames)))
        a.ledger["capture"]["clock"] = frames.clock
    if frames.ended_early:
        a.notes.insert(0, f"the capture ended early: {frames.ended_early}; the analysis covers the frames before it")
        a.ledger["capture"]["ended_early"] = frames.ended_early
    if frames.skipped.total and frames.skipped.total > 0.05 * max(frames.lines_read, 1):
        a.notes.insert(0, f"{frames.skipped.total} of {frames.lines_read} lines skipped "
                          f"({100 * frames.skipped.total / max(frames.lines_read, 1):.0f} %): {frames.skipped.describe()}")
    return a, frames, decoded


REQUIRED = ("engine_speed_rpm",)
USEFUL = ("trans_input_speed_rpm", "trans_output_speed_rpm", "gear_current", "tc_lockup_engaged", "shift_in_process",
          "vehicle_speed_kph", "engine_torque_pct", "engine_friction_torque_pct", "motor_speed_rpm", "motor_torque_nm",
          "battery_voltage_v", "battery_current_a")
