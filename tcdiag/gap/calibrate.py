"""A district-calibrated baseline: the clean majority of one bus type defines the model's correction.

A real bus type is never the preset: its mass, tyres, body, base electric load, motor losses and
pack differ, and so do the model's own simplifications (lumped inertia, loss forms, standby draws).
Diagnosed against the preset, every bus of the type carries that difference as a gap, and an effect
must stand out above it. Calibrated on the fleet, the difference is the type's and each bus is
diagnosed against what its own type does (docs/gap.md, "District-calibrated baseline").

Method: for each calibration bus, the parameters of :data:`PARAMS` are fitted jointly on all its
trips over their whole search ranges (the diagnosis's response maps, superposed, coordinate
descent); the type's value of each parameter is the **median over the buses**, so a minority of
buses with a real effect does not move it. The calibrated vehicle is the preset with those values,
written as a vehicle TOML that ``tcdiag gap diagnose --vehicle`` takes. Which buses are clean is
not known in a real fleet: the median is what makes a majority enough.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import TcdiagError
from ..vehicle.effects import SPECS, RunConfig, apply_effects
from ..vehicle.params import Vehicle, load_vehicle
from . import correction as C
from . import floor as F

PARAMS = ("payload_mass", "rolling_resistance", "aero_drag", "accessory_load", "battery_resistance", "motor_degradation",
          "final_drive", "converter_capacity", "motor_linear_loss", "battery_polarization")
"""What a bus type differs in from the preset and the calibration corrects: the library's effects that
change only the vehicle's parameters, and the three parameters of the type's model form that are no
effect of one bus (``calibration_only`` in :data:`SPECS`): the torque converter's capacity, the
inverter's loss linear in torque and the share of the pack's resistance in its RC branch. Not the overrun converter, not engine braking (a
calibration cannot tell a type's retarder from one bus's dragging one without a clean majority's
engine; it stays the diagnosis's), not the regeneration limit (a calibration of the controller)."""
ROUNDS = 4
MIN_BUSES = 3


class CalibrationError(TcdiagError, ValueError):
    """The calibration cannot run as asked (the message says why)."""


def fit_joint(trips, veh: Vehicle, names, workers: int, align: bool = True, holds=None):
    """The parameters ``names`` fitted jointly on all of one bus's trips over their whole search
    ranges (response maps at each parameter's grid, superposed, coordinate descent): {name: value}.
    ``align``: first move each trip's logged speed earlier by its lag (as the diagnosis does).
    ``holds``: a list of name sets; then one fit per set, its names held at the vehicle's value (on
    the same simulations), and the list of their {name: value} is returned."""
    from . import diagnose as D

    names = tuple(names)
    if align:
        trips = [D.advance_speed(t, D._speed_lag(t, veh)) for t in trips]
    D._CTX.clear()  # nothing of an earlier call (its trips' corrections) stays
    D._CTX.update(trips=trips, vehicle=veh, formulation="physical")
    tasks = [(i, ()) for i in range(len(trips))]
    for name in names:
        tasks += [(i, ((name, v),)) for v in SPECS[name].grid for i in range(len(trips))]
    out = {}
    for ti, items, o, err in D._run_tasks(tasks, workers):
        if o is None:
            raise CalibrationError(f"{trips[ti].name}: cannot be simulated: {err}")
        out[(ti, items)] = o[0]
    n_obs = [out[(i, ())].shape[0] for i in range(len(trips))]
    blk, btrip, off = [], [], 0
    for i, n in enumerate(n_obs):
        b = np.arange(n) // int(D.BLOCK_S / D.OBS_S)
        blk.append(b + off)
        btrip += [i] * (int(b[-1]) + 1)
        off += int(b[-1]) + 1
    d = D._Data(trips, n_obs, np.concatenate([np.full(n, i) for i, n in enumerate(n_obs)]), np.concatenate(blk),
                np.array(btrip), D._weights(trips, n_obs, form=True), None)
    R0 = np.concatenate([out[(i, ())] for i in range(len(trips))])
    maps = {}
    for name in names:
        grid = SPECS[name].grid
        Rs = np.stack([np.concatenate([out[(i, ((name, v),))] for i in range(len(trips))]) for v in grid])
        maps[name] = D._build_map(name, list(grid), Rs, d)
    fits = [_descend(maps, R0, d, veh, tuple(n for n in names if n not in set(h)), names) for h in (holds or [()])]
    D._CTX.clear()
    return fits if holds is not None else fits[0]


def _descend(maps, R0, d, veh: Vehicle, free, names) -> dict:
    """Coordinate descent of the parameters ``free`` on their response maps (the others of ``names``
    at the vehicle's value): {name: value} for all of ``names``."""
    from . import diagnose as D

    val = {n: float(SPECS[n].null(veh)) for n in names}
    delta = {n: np.zeros_like(R0) for n in free}
    steps = []  # a parameter alone, or a pair of :data:`PAIRED` fitted together
    for n in free:
        for pair in [p for p in PAIRED if n in p and all(k in free for k in p)] or [(n,)]:
            if pair not in steps:
                steps.append(pair)
    for _ in range(ROUNDS):
        for st in steps:
            rest = R0 + sum(delta[k] for k in free if k not in st)
            if len(st) == 1:
                n = st[0]
                m = maps[n]
                J = np.array([float(D._J_blocks(rest + (m.at(q) - R0), d).sum()) for q in m.fine])
                q = float(m.fine[int(np.argmin(J))])
                val[n], delta[n] = q, m.at(q) - R0
            else:
                qa, qb = _fit_pair(maps[st[0]], maps[st[1]], rest, R0, d)
                for n, q in zip(st, (qa, qb)):
                    val[n], delta[n] = q, maps[n].at(q) - R0
    return val


PAIRED = (("battery_resistance", "battery_polarization"), ("battery_polarization", "battery_lag_excess"))
"""Parameters :func:`fit_joint` fits together, on a grid of both, rather than one after the other:
their responses are nearly collinear (an aged pack's resistance and the RC branch's share of it both
sag the voltage under current), so that coordinate descent stops in the valley between them. On the
independent plant's clean bus (seed 7 case 0) it stopped at 0.72 × and 0.008 Ω, a voltage objective
of about 1,300, where the pair's real simulations put the optimum at 1.0 × and 0.04 Ω (112)."""


def _fit_pair(ma, mb, rest, R0, d, coarse: int = 2):
    """The pair of parameters minimizing J with the rest held: every ``coarse``-th value of both fine
    grids, then the full grids around the best."""
    from . import diagnose as D

    def search(ia, ib):
        Da = {i: ma.at(ma.fine[i]) - R0 for i in ia}
        best = (np.inf, 0, 0)
        for j in ib:
            base = rest + (mb.at(mb.fine[j]) - R0)
            for i in ia:
                J = float(D._J_blocks(base + Da[i], d).sum())
                if J < best[0]:
                    best = (J, i, j)
        return best

    na, nb = ma.fine.size, mb.fine.size
    _, i, j = search(range(0, na, coarse), range(0, nb, coarse))
    _, i, j = search(range(max(0, i - coarse), min(na, i + coarse + 1)), range(max(0, j - coarse), min(nb, j + coarse + 1)))
    return float(ma.fine[i]), float(mb.fine[j])


def calibrated_vehicle(veh: Vehicle, values: dict, name: str | None = None) -> Vehicle:
    """The preset with the calibration's values applied (each parameter as its effect applies it)."""
    cfg = apply_effects(RunConfig(vehicle=veh), [(n, {SPECS[n].param: float(v)}) for n, v in values.items()])
    v = cfg.vehicle
    import dataclasses

    return dataclasses.replace(v, name=name or f"{veh.name}-calibrated",
                               description=f"{veh.name} calibrated on a district's buses (tcdiag gap calibrate)")


def group_by_bus(paths) -> dict:
    """Captures grouped by bus: the bus their sidecar (``NAME.meta.json`` / ``NAME.truth.json``)
    names, else the folder they are in (one folder per bus, as loggers and `fleet` lay them out)."""
    from .trips import _bus_of

    out: dict = {}
    for p in map(Path, paths):
        out.setdefault(_bus_of(p) or p.parent.name, []).append(str(p))
    return out


def calibrate(buses: dict, vehicle=None, dbc_paths=None, workers: int | None = None, progress=None,
              correction: bool = True) -> tuple:
    """Calibrate the preset on ``buses`` ({bus: [trip paths or Trips]}); returns (vehicle, report).
    ``correction``: also learn the type's model correction (:mod:`tcdiag.gap.correction`)."""
    from .trips import Trip, load_trip

    veh = vehicle if isinstance(vehicle, Vehicle) else load_vehicle(vehicle)
    if len(buses) < MIN_BUSES:
        raise CalibrationError(f"{len(buses)} bus(es): a calibration needs at least {MIN_BUSES} buses of the type "
                               "(the median over buses is what keeps one bus's effect out of the type)")
    workers = workers if workers is not None else min(2, os.cpu_count() or 1)
    per_bus, trips_of = {}, {}
    for k, (bus, trips) in enumerate(sorted(buses.items())):
        loaded = [t if isinstance(t, Trip) else load_trip(t, dbc_paths, vehicle=veh) for t in trips]
        trips_of[bus] = loaded
        per_bus[bus] = fit_joint(loaded, veh, PARAMS, workers)
        if progress:
            progress(k + 1, len(buses), bus)
    med = {n: float(np.median([v[n] for v in per_bus.values()])) for n in PARAMS}
    cal = calibrated_vehicle(veh, med)
    # the part of the model's form error the type's buses share (gap/correction.py), then what the
    # model's form leaves on them against the calibrated, corrected type (gap/floor.py)
    from .diagnose import ALL_CHANNELS

    corr = None
    if correction:
        rows = C.district_rows(trips_of, cal, workers)
        corr = C.fit(rows, ALL_CHANNELS)
    # each bus's floor with the correction fitted on the *other* buses: the floor a bus the
    # correction has not seen meets (in-sample it would be lower than any diagnosed bus's)
    bins = {bus: F.bus_bins(trips_of[bus], cal, workers, correction=C.leave_out(rows, ALL_CHANNELS, corr, bus) if corr else None)
            for bus in sorted(trips_of)}
    report = {"vehicle": veh.name, "buses": len(per_bus), "values": med,
              "preset": {n: float(SPECS[n].null(veh)) for n in PARAMS},
              "units": {n: SPECS[n].unit for n in PARAMS}, "params": {n: SPECS[n].param for n in PARAMS},
              "per_bus": per_bus, "floor": F.rates(bins), "correction": corr}
    return cal, report


def vehicle_toml(v: Vehicle) -> str:
    """The vehicle as the TOML :func:`tcdiag.vehicle.params.load_vehicle` reads."""
    d = v.as_dict()

    def lit(x):
        if isinstance(x, bool):
            return "true" if x else "false"
        if isinstance(x, (int, float)):
            return repr(float(x)) if isinstance(x, float) else str(x)
        if isinstance(x, (list, tuple)):
            return "[" + ", ".join(lit(y) for y in x) + "]"
        return '"' + str(x).replace("\\", "\\\\").replace('"', '\\"') + '"'

    lines = [f"name = {lit(d.pop('name'))}", f"description = {lit(d.pop('description', ''))}", ""]
    for sec, vals in d.items():
        if not isinstance(vals, dict):
            continue
        lines.append(f"[{sec}]")
        lines += [f"{k} = {lit(x)}" for k, x in vals.items()]
        lines.append("")
    return "\n".join(lines)


def read_floor(vehicle_path) -> dict | None:
    """The objective floor of the calibration a ``vehicle.toml`` was written with (its folder's
    ``calibration.json``), or None (a preset, a hand-written vehicle, a calibration without one)."""
    return _read_part(vehicle_path, "floor", F.check)


def read_correction(vehicle_path) -> dict | None:
    """The model correction of the calibration a ``vehicle.toml`` was written with, or None."""
    return _read_part(vehicle_path, "correction", C.check)


def _read_part(vehicle_path, key, check):
    import json

    if vehicle_path is None:
        return None
    p = Path(str(vehicle_path))
    cj = p.with_name("calibration.json")
    if p.suffix != ".toml" or not cj.exists():
        return None
    try:
        rep = json.loads(cj.read_text())
    except (OSError, ValueError) as e:
        raise CalibrationError(f"{cj}: cannot be read: {e}") from None
    fl = rep.get(key) if isinstance(rep, dict) else None
    if fl is None:
        return None
    try:
        return check(fl)
    except ValueError as e:
        raise CalibrationError(f"{cj}: {e}") from None


def write_calibration(v: Vehicle, report: dict, out_dir) -> dict:
    """vehicle.toml and calibration.json into ``out_dir``; their paths."""
    import json

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "vehicle.toml").write_text(vehicle_toml(v))
    (out / "calibration.json").write_text(json.dumps(report, indent=2, default=float))
    return {"vehicle": str(out / "vehicle.toml"), "calibration": str(out / "calibration.json")}


__all__ = ["group_by_bus", "calibrate", "fit_joint", "calibrated_vehicle", "write_calibration", "read_floor", "read_correction", "vehicle_toml", "PARAMS",
           "CalibrationError"]
