"""Trips for the gap diagnosis: a capture decoded onto its own time grid, with what both sides log.

A trip is a capture of one bus. Its grid is the logged vehicle speed's own period (CCVS1: 100 ms),
so the simulation runs at the capture's resolution; the logged channels are interpolated onto that
grid (linear, within each signal's staleness limit) and compared at the midpoints of the grid's
intervals, where the backward-facing model reports each step.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import TcdiagError
from ..units import KPH, MILE_M, RPM


class TripError(TcdiagError, ValueError):
    """A trip cannot be used for the gap diagnosis (the message names what is missing)."""


# logged quantities the diagnosis compares with the simulation, and the signals each needs
CHANNELS = {
    "battery_terminal_power_w": ("battery_voltage_v", "battery_current_a"),
    "battery_voltage_v": ("battery_voltage_v",),
    "battery_current_a": ("battery_current_a",),
    "battery_soc_pct": ("battery_soc_pct",),
    "motor_torque_nm": ("motor_torque_nm",),
    "motor_speed_rpm": ("motor_speed_rpm",),
    "motor_power_w": ("motor_torque_nm", "motor_speed_rpm"),
    "motor_speed_ratio": ("motor_speed_rpm", "vehicle_speed_kph"),
    "engine_speed_rpm": ("engine_speed_rpm",),
}
# road grade where the capture carries it, best first: an inclinometer (J1939 SSI, PGN 61459, SPN
# 3318), the navigation pitch (VDS, PGN 65256, SPN 583), the altitude (VDS, SPN 580) over the distance
GRADE_SIGNALS = ("slope_pitch_deg", "vehicle_pitch_deg", "altitude_m")
GRADE_SMOOTH_S = 5.0  # altitude is differentiated over the distance: a centred moving average first (s)
SIGNALS = sorted({s for v in CHANNELS.values() for s in v} | {"vehicle_speed_kph", "gear_current", "tc_lockup_engaged",
                                                                 "trans_input_speed_rpm", "trans_output_speed_rpm",
                                                                 "shift_in_process", "engine_torque_pct",
                                                                 "engine_friction_torque_pct", "accelerator_pedal_pct"}
                 | set(GRADE_SIGNALS) | {"engine_reference_torque_nm", "battery_temp_c", "ambient_temp_c"})
SMOOTH_S = 0.3  # moving-average window on the logged speed (s)
BATTERY_TEMP_C = (-40.0, 90.0)  # a logged pack temperature outside this is a sensor fault, not a temperature
AMBIENT_C = (-50.0, 60.0)  # likewise the ambient air (J1939 AMB, SPN 171; 0xFFFF not-available decodes to 1775 °C)
RATIO_MIN_KPH = 10.0  # the motor/vehicle speed ratio only where the bus moves


@dataclass
class Trip:
    """One capture on its own grid. ``t`` are node times (s from the trip start), ``v`` road speed
    (m/s) at the nodes; ``logged`` holds each available channel at the step midpoints (n − 1);
    ``gear``/``locked`` per step (NaN where not logged); ``state`` the analysis's converter state
    of each step from the logged speeds; ``t0`` the capture's first timestamp (epoch s)."""

    name: str
    path: str
    t: np.ndarray
    v: np.ndarray
    logged: dict
    gear: np.ndarray | None
    locked: np.ndarray | None
    state: np.ndarray
    accel: np.ndarray
    t0: float
    bus: str | None = None
    notes: list = field(default_factory=list)
    grade: np.ndarray | None = None  # road grade per step (%, + uphill) where the capture carries it
    engine: dict | None = None  # the logged engine per step: speed_rpm, net_torque_nm (the split follows it)
    battery_temp_c: np.ndarray | None = None  # the pack's logged temperature per step (°C): its resistance follows it
    ambient_c: np.ndarray | None = None  # the logged ambient air temperature per step (°C): an HVAC load follows it

    @property
    def n_steps(self) -> int:
        """Steps of the trip's grid."""
        return self.t.size - 1

    @property
    def dt(self) -> np.ndarray:
        """The trip's step lengths (s)."""
        return np.diff(self.t)

    @property
    def miles(self) -> float:
        """Distance driven on the trip (mi), from the logged speed."""
        vm = 0.5 * (self.v[1:] + self.v[:-1])
        return float(np.sum(vm * self.dt) / MILE_M)


def _mid(a):
    return 0.5 * (a[1:] + a[:-1])


def _bus_of(path: Path) -> str | None:
    """The bus id a capture's sidecar (``NAME.truth.json`` or ``NAME.meta.json``) names, if any."""
    stem = path.name.split(".")[0]
    for suffix in (".meta.json", ".truth.json"):
        p = path.with_name(stem + suffix)
        if p.exists():
            try:
                return json.loads(p.read_text()).get("bus")
            except (OSError, ValueError):
                return None
    return None


def load_trip(path, dbc_paths=None, vehicle=None, grid_s: float | None = None) -> Trip:
    """Decode a capture into a :class:`Trip` (raises :class:`TripError` naming a missing signal)."""
    from ..analysis.analyze import analyze_wide
    from ..decode import decode_capture

    p = Path(path)
    _, dec, _ = decode_capture(p, dbc_paths)
    vs = dec.signals.get("vehicle_speed_kph")
    if vs is None or not np.isfinite(vs.value).any():
        raise TripError(f"{p}: no logged vehicle speed (CCVS1 vehicle_speed_kph, SPN 84): the simulation cannot be driven")
    have = {c for c, need in CHANNELS.items() if all(s in dec.signals and np.isfinite(dec.signals[s].value).any() for s in need)}
    if not have - {"battery_soc_pct"}:
        raise TripError(f"{p}: nothing to compare: none of battery voltage/current, motor torque/speed or engine speed is logged")
    if grid_s is None:
        ts = vs.timestamp_s
        grid_s = float(np.median(np.diff(ts))) if ts.size > 2 else 0.1
        grid_s = min(max(round(grid_s, 3), 0.02), 1.0)
    notes = []
    # a temperature outside what a cell survives, or the air a bus drives in, is a sensor fault (or an
    # unmarked not-available byte: 0xFF with the DBC's −40 offset is 215 °C): those frames are not a
    # temperature, and are dropped before the grid so that no interpolation toward them poses as one
    _drop_out_of_range(dec, "battery_temp_c", BATTERY_TEMP_C, "pack temperature", notes)
    _drop_out_of_range(dec, "ambient_temp_c", AMBIENT_C, "ambient temperature", notes)
    w = dec.wide(rate_hz=1.0 / grid_s, signals=[s for s in SIGNALS if s in dec.signals], method="linear", as_frame=False)
    tt = np.asarray(w["timestamp_s"], float)
    if tt.size < 20:
        raise TripError(f"{p}: only {tt.size} samples of logged speed: too short to compare")
    vk = np.asarray(w["vehicle_speed_kph"], float)
    bad = ~np.isfinite(vk)
    if bad.any():
        idx = np.where(~bad, np.arange(vk.size), 0)
        np.maximum.accumulate(idx, out=idx)
        vk = vk[idx]
        vk[~np.isfinite(vk)] = 0.0
        notes.append(f"{int(bad.sum())} samples without vehicle speed held over from the last value")
    # the logged speed is differentiated by the backward model: sensor noise and 1/256 km/h steps
    # would become acceleration noise (0.05 km/h at 10 Hz is ±0.2 m/s², ±25 kW of inertial power);
    # a centred 0.5-s moving average removes it and keeps real accelerations (tests: docs/gap.md)
    k = max(int(round(SMOOTH_S / grid_s)) | 1, 1)
    if k > 1 and vk.size > k:
        pad = k // 2
        ext = np.concatenate([np.full(pad, vk[0]), vk, np.full(pad, vk[-1])])
        vs_ = np.convolve(ext, np.ones(k) / k, mode="valid")
        vk = np.where(vk <= 0.0, 0.0, vs_)  # a stop stays a stop
    v = np.maximum(vk, 0.0) * KPH

    def col(name):
        a = w.get(name)
        return None if a is None else np.asarray(a, float)

    logged = {}
    if "battery_terminal_power_w" in have:
        logged["battery_terminal_power_w"] = _mid(col("battery_voltage_v") * col("battery_current_a"))
    for c in ("battery_voltage_v", "battery_current_a", "battery_soc_pct", "motor_torque_nm", "motor_speed_rpm", "engine_speed_rpm"):
        if c in have:
            logged[c] = _mid(col(c))
    if "motor_power_w" in have:
        logged["motor_power_w"] = _mid(col("motor_torque_nm") * col("motor_speed_rpm") * RPM)
    if "motor_speed_ratio" in have:
        vmid = _mid(vk)
        with np.errstate(divide="ignore", invalid="ignore"):
            logged["motor_speed_ratio"] = np.where(vmid > RATIO_MIN_KPH, _mid(col("motor_speed_rpm")) / vmid, np.nan)
    an = analyze_wide(w, vehicle=vehicle, ledger=False, as_frame=False)
    gear, locked, gl_notes = _gear_and_lockup(col, an)
    notes.extend(gl_notes)
    grade = _grade(col, v, tt, grid_s, notes)
    engine = _engine(col, w, vehicle, notes)
    tb = col("battery_temp_c")
    if tb is not None:
        tb = _fill(tb)
    if tb is None:
        notes.append("pack temperature (battery_temp_c) not logged: the model's pack resistance is its value at the reference temperature throughout")
    else:
        tb = _mid(tb)
    ta = col("ambient_temp_c")
    ta = _mid(_fill(ta)) if ta is not None and np.isfinite(ta).any() else None
    st = np.asarray(an.states["state_code"], np.int8)[:-1]
    accel = np.diff(v) / np.diff(tt)
    return Trip(name=p.name, path=str(p), t=tt - tt[0], v=v, logged=logged, gear=gear, locked=locked, state=st,
                accel=accel, t0=float(tt[0]), bus=_bus_of(p), notes=notes, grade=grade, engine=engine,
                battery_temp_c=tb, ambient_c=ta)


def _smooth(x, k):
    if k <= 1 or x.size <= k:
        return x
    pad = k // 2
    ext = np.concatenate([np.full(pad, x[0]), x, np.full(pad, x[-1])])
    return np.convolve(ext, np.ones(k) / k, mode="valid")


def _drop_out_of_range(dec, name, limits, what, notes) -> None:
    """Frames of signal ``name`` outside ``limits`` (lo, hi) made missing in ``dec``, counted in a note."""
    sig = dec.signals.get(name)
    if sig is None:
        return
    odd = np.isfinite(sig.value) & ((sig.value < limits[0]) | (sig.value > limits[1]))
    if odd.any():
        import dataclasses

        dec.signals[name] = dataclasses.replace(sig, value=np.where(odd, np.nan, sig.value))
        notes.append(f"{int(odd.sum())} {what} frames outside {limits[0]:g}..{limits[1]:g} °C taken as not logged")


def _fill(x):
    """NaN held over from the last finite value (leading NaN from the first)."""
    ok = np.isfinite(x)
    if not ok.any():
        return None
    idx = np.where(ok, np.arange(x.size), 0)
    np.maximum.accumulate(idx, out=idx)
    out = x[idx]
    first = np.flatnonzero(ok)[0]
    out[:first] = x[first]
    return out


_FOLLOWS = {  # what the simulation follows, by the analysis's source of each (its capabilities)
    "gear": (("ETC2", None),
             ("inferred (input/output", "gear (ETC2) not logged: the simulation follows the gear of ETC1's input/output "
                                        "shaft speed ratio"),
             ("inferred", "gear (ETC2) not logged: the simulation follows the preset's shift schedule corrected by the "
                          "engine/output speed ratio where lockup is engaged (logged or inferred)")),
    "lockup": (("ETC1", None),
               ("inferred", "lockup (ETC1) not logged: the simulation locks where the engine turns with the turbine "
                            "(the analysis's inference)")),
}


def _gear_and_lockup(col, an):
    """The gear and lockup the simulation follows, per step: the analysis's (``analysis.analyze``),
    one reading for both: ETC2's gear where it is a gear of the transmission, else the gear of ETC1's
    shaft speed ratio or the schedule corrected by lockup; ETC1's lockup bit (as logged, NaN where
    missing), else where the engine turns with the turbine. The bus's own calibration, not the
    preset's; with nothing to read it from, None (the preset's schedule). Returns (gear, locked, notes)."""
    notes = [n for n in an.notes if n.startswith("current gear (ETC2) at")]
    out = {}
    for what, column in (("gear", "gear"), ("lockup", "locked")):
        src = str(an.capabilities.get(what) or "")
        hit = next(((pre, note) for pre, note in _FOLLOWS[what] if src.startswith(pre)), None)
        if hit is None:
            out[what] = None
            notes.append(f"{'gear (ETC2)' if what == 'gear' else 'lockup (ETC1)'} not logged: the simulation "
                         f"{'shifts' if what == 'gear' else 'locks'} by the preset's schedule")
            continue
        lk = col("tc_lockup_engaged") if what == "lockup" and hit[0] == "ETC1" else None
        out[what] = (lk if lk is not None else np.asarray(an.states[column], float))[:-1]
        if hit[1]:
            notes.append(hit[1])
    return out["gear"], out["lockup"], notes


def _engine(col, w, vehicle, notes):
    """The logged engine per step: speed and net (brake) torque, actual minus friction percent torque
    (EEC1 SPN 513, EEC3 SPN 514) of the reference torque (EC1 SPN 544, else the preset's: the
    analysis's :func:`~tcdiag.analysis.analyze.reference_torque`, one definition for both). Without
    EEC3 the preset's friction line stands in, as in the analysis's
    :func:`~tcdiag.analysis.analyze.engine_net_torque`; None without EEC1 (then the model's
    controller decides where the engine drives, noted)."""
    from ..analysis.analyze import engine_net_torque, reference_torque

    sp, ind, fr = col("engine_speed_rpm"), col("engine_torque_pct"), col("engine_friction_torque_pct")
    if sp is None or ind is None or not np.isfinite(ind).any():
        notes.append("engine percent torque (EEC1) not logged: the model's controller decides where the engine drives")
        return None
    from ..vehicle.params import load_vehicle

    veh = vehicle if vehicle is not None and not isinstance(vehicle, str) else load_vehicle(vehicle)
    r, _ = reference_torque(w, veh)
    # the analysis's net torque, one definition: without EEC3 (or with SPN 514 not available, at all
    # or at some samples) the indicated torque less the preset's friction line (docs/gap.md step 1)
    an_notes: list = []
    net, _ = engine_net_torque(w, veh, an_notes)
    if fr is None or not np.isfinite(fr).any():
        notes.append("nominal friction torque (EEC3 SPN 514) not logged: net engine torque = indicated torque "
                     "(EEC1) − the preset's friction line")
    else:
        notes.extend(n for n in an_notes if "SPN 514" in n)
    return {"speed_rpm": _mid(sp), "net_torque_nm": _mid(net), "reference_torque_nm": r}


def _grade(col, v, tt, grid_s, notes):
    """Road grade per step (%) from the first of :data:`GRADE_SIGNALS` the capture carries, else None."""
    for name in GRADE_SIGNALS[:2]:
        a = col(name)
        if a is not None and np.isfinite(a).sum() > 10:
            pitch = _fill(a)
            notes.append(f"road grade from the logged {name} (tan of the pitch)")
            return _mid(100.0 * np.tan(np.radians(np.clip(pitch, -30, 30))))
    alt = col("altitude_m")
    if alt is not None and np.isfinite(alt).sum() > 10:
        k = max(int(round(GRADE_SMOOTH_S / grid_s)) | 1, 1)
        h = _smooth(_fill(alt), k)
        ds = 0.5 * (v[1:] + v[:-1]) * np.diff(tt)
        dh = np.diff(h)
        # over distance, not time: at a stop there is no grade to read (held from the last motion)
        dist = np.cumsum(ds)
        win = 30.0  # m of road over which the climb is read
        with np.errstate(invalid="ignore", divide="ignore"):
            lo = np.searchsorted(dist, dist - win / 2)
            hi = np.minimum(np.searchsorted(dist, dist + win / 2), dist.size - 1)
            H = np.concatenate([[0.0], np.cumsum(dh)])
            g = np.where(dist[hi] - dist[lo] > 5.0, 100.0 * (H[hi + 1] - H[lo]) / (dist[hi] - dist[lo]), np.nan)
        g = _fill(np.clip(g, -15, 15))
        if g is not None:
            notes.append("road grade from the logged altitude (VDS, SPN 580) over the distance driven")
            return g
    return None


def advance_speed(trip: Trip, lag_s: float) -> Trip:
    """The trip with its logged road speed moved ``lag_s`` earlier (a speed signal that lags the
    motion: a filtered wheel-speed or CCVS1 computation), the acceleration and the logged
    motor/vehicle speed ratio recomputed from it; everything else as logged."""
    import dataclasses

    n = int(round(lag_s / float(np.median(trip.dt)))) if trip.t.size > 2 else 0
    if n <= 0:
        return trip
    v = np.concatenate([trip.v[n:], np.full(n, trip.v[-1])])
    logged = dict(trip.logged)
    if "motor_speed_ratio" in logged and "motor_speed_rpm" in logged:
        vmid = 0.5 * (v[1:] + v[:-1]) / KPH
        with np.errstate(divide="ignore", invalid="ignore"):
            logged["motor_speed_ratio"] = np.where(vmid > RATIO_MIN_KPH, logged["motor_speed_rpm"] / vmid, np.nan)
    return dataclasses.replace(trip, v=v, accel=np.diff(v) / np.diff(trip.t), logged=logged,
                               notes=list(trip.notes) + [f"logged road speed lags the motion by {n * float(np.median(trip.dt)):.2f} s "
                                                         "(estimated against the baseline simulation): moved earlier"])


__all__ = ["Trip", "TripError", "load_trip", "advance_speed", "CHANNELS"]
