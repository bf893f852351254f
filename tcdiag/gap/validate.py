"""`tcdiag gap validate`: the blind check of the gap diagnosis on withheld cases it makes itself.

Each case is one bus with two trips on two different drive cycles, synthesized through the DBCs as
candump captures and diagnosed from the files alone. The case hides:

* an effect: none (a clean control), one of the library's, or two; each parameter drawn within its
  realistic range (:data:`tcdiag.vehicle.effects.SPECS`) and away from the null band;
* a unit of its own (:func:`_unit`): mass, rolling resistance and drag a few % off the preset
  (σ 3 %, 4 %, 4 %), each motor loss term on its own (σ 10-15 %), engine friction (σ 8 %) and idle
  (σ 15 rpm), pack resistance (σ 6 %), OCV (σ 3 V) and capacity (σ 5 %), regeneration limit (σ 4 %)
  and cut-off speed (±0.5 mph), an electric base load (0-0.3 kW), gear and axle efficiencies
  (σ 0.5 point): no bus matches the preset the diagnosis assumes;
* sensor noise (scaled by ``noise``), send-time jitter and dropped frames.

The diagnosis is told nothing. The summary gives the confusion matrix, top-1 accuracy on single
effects, both-found on pairs, the false-positive rate on clean controls, the median held-out shrink
with the true effect and the parameter errors.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np

from ..vehicle.effects import LIBRARY, SPECS
from ..vehicle.params import load_vehicle

EFFECTS = tuple(e for e in LIBRARY if not SPECS[e].needs)
"""The library effects validate's cases draw and offer as candidates. One that acts through a logged
input the model plant's captures lack (hvac_ambient: the ambient temperature, J1939 AMB) is left out;
the independent plant's `hvac_ambient` cause is then outside the candidates (:data:`OUTSIDE`)."""

CYCLES = ("wvu_suburban", "udds_hdv", "wvu_city", "cbd_bus", "new_york_bus", "bus_route")
BASE_NOISE = {"engine_speed_rpm": 1.0, "trans_input_speed_rpm": 1.0, "motor_torque_nm": 2.0, "motor_speed_rpm": 1.0,
              "battery_current_a": 0.5, "battery_voltage_v": 0.2, "vehicle_speed_kph": 0.05}
PAIRS = (("converter_overrun", "engine_braking"), ("accessory_load", "payload_mass"), ("battery_resistance", "regen_limit"),
         ("accessory_load", "engine_braking"), ("rolling_resistance", "battery_resistance"), ("final_drive", "accessory_load"),
         ("payload_mass", "regen_limit"), ("engine_braking", "battery_resistance"))


def _draw_param(rng, name, veh):
    spec = SPECS[name]
    if spec.param is None:
        return None
    lo, hi = spec.realistic
    if lo == hi:  # one value (the overrun converter's scale: the model plant's converter is the model's)
        return float(lo)
    for _ in range(100):
        p = float(rng.uniform(lo, hi))
        if spec.band is None:
            return p
        blo, bhi = spec.band(veh)
        c = 0.5 * (blo + min(bhi, 2 * blo)) if bhi > 1e8 else 0.5 * (blo + bhi)
        half = (bhi - blo) / 2 if bhi < 1e8 else 0.0
        if bhi > 1e8:
            if p < blo * 0.85:
                return p
        elif abs(p - c) > 1.5 * half:
            return p
    return p


def _unit(rng, veh):
    """A bus of its own, as no two buses of a fleet are alike and none is the preset: body, motor
    losses (each loss term on its own), engine friction and idle, pack resistance, open-circuit
    voltage and capacity, regeneration calibration, an electric base load and driveline efficiencies
    off the preset, every one within what unit-to-unit variation and calibration reach (inside the
    null bands of the effects that share its signature: the diagnosis must not call these effects)."""
    b, m, e, bat, c, d = veh.body, veh.motor, veh.engine, veh.battery, veh.control, veh.driveline

    def f(s):  # a factor 1 + N(0, s), clipped at 2.5 s
        return float(np.clip(1 + rng.normal(0, s), 1 - 2.5 * s, 1 + 2.5 * s))

    var = {"mass": f(0.03), "crr": f(0.04), "cda": f(0.04), "motor_loss_fixed": f(0.10), "motor_loss_copper": f(0.15),
           "motor_loss_iron": f(0.15), "engine_friction_a": f(0.08), "engine_friction_b": f(0.08),
           "idle_rpm_offset": float(np.clip(rng.normal(0, 15.0), -37.5, 37.5)), "battery_resistance": f(0.06),
           "ocv_offset_v": float(np.clip(rng.normal(0, 3.0), -7.5, 7.5)), "capacity": f(0.05), "regen_max": f(0.04),
           "regen_min_mph_offset": float(rng.uniform(-0.5, 0.5)), "accessory_kw": float(rng.uniform(0.0, 0.3)),
           "gear_efficiency_offset": float(np.clip(rng.normal(0, 0.005), -0.0125, 0.0125)),
           "final_drive_efficiency_offset": float(np.clip(rng.normal(0, 0.005), -0.0125, 0.0125))}
    v = veh.replace("body", mass_kg=b.mass_kg * var["mass"], crr=b.crr * var["crr"], cda_m2=b.cda_m2 * var["cda"])
    v = v.replace("motor", loss_fixed_w=m.loss_fixed_w * var["motor_loss_fixed"],
                  loss_copper_w_per_nm2=m.loss_copper_w_per_nm2 * var["motor_loss_copper"],
                  loss_iron_w_per_rad_s=m.loss_iron_w_per_rad_s * var["motor_loss_iron"])
    v = v.replace("engine", friction_a_nm=e.friction_a_nm * var["engine_friction_a"],
                  friction_b_nm_per_rpm=e.friction_b_nm_per_rpm * var["engine_friction_b"], idle_rpm=e.idle_rpm + var["idle_rpm_offset"])
    v = v.replace("battery", resistance_ohm=bat.resistance_ohm * var["battery_resistance"], ocv_empty_v=bat.ocv_empty_v + var["ocv_offset_v"],
                  ocv_full_v=bat.ocv_full_v + var["ocv_offset_v"], capacity_kwh=bat.capacity_kwh * var["capacity"])
    v = v.replace("control", regen_max_kw=c.regen_max_kw * var["regen_max"], regen_min_mph=max(c.regen_min_mph + var["regen_min_mph_offset"], 0.0),
                  accessory_kw=c.accessory_kw + var["accessory_kw"])
    v = v.replace("driveline", gear_efficiency=d.gear_efficiency + var["gear_efficiency_offset"],
                  final_drive_efficiency=d.final_drive_efficiency + var["final_drive_efficiency_offset"])
    return v, var


def make_case(k: int, rng, out_dir: Path, cycles=CYCLES, noise: float = 1.0, kind: str | None = None, vehicle=None,
              effect: str | None = None) -> dict:
    """Synthesize one withheld case (two trips of one bus) into ``out_dir``; its truth as a dict."""
    from ..synth.capture import synth_capture

    preset = load_vehicle(vehicle)
    veh, var = _unit(rng, preset)
    if kind is None:
        kind = rng.choice(["none", "single", "single", "single", "pair"])
    if kind == "none":
        hidden = []
    elif kind == "single":
        hidden = [effect or str(rng.choice(list(EFFECTS)))]
    else:
        hidden = list(PAIRS[int(rng.integers(len(PAIRS)))])
    params = {e: _draw_param(rng, e, preset) for e in hidden}
    effects = [e if params[e] is None else f"{e}:{SPECS[e].param}={params[e]:.6g}" for e in hidden]
    cyc = list(rng.choice(list(cycles), size=2, replace=len(cycles) < 2))
    trips = []
    nz = {s: v * noise for s, v in BASE_NOISE.items()}
    for j, c in enumerate(cyc):
        p = out_dir / f"case{k:03d}_trip{j}_{c}.log"
        synth_capture(c, p, effects=effects, vehicle=veh, seed=int(rng.integers(1 << 30)), jitter_ms=0.3,
                      drop_rate=0.001 * max(noise, 0.0), noise=nz, bus=f"case-{k:03d}", district="validate")
        trips.append(str(p))
    return {"case": k, "kind": kind, "effects": hidden, "params": params, "unit": var, "cycles": cyc, "trips": trips}


# the independent plant (tcdiag.plant: written from physics and public sources, not from
# tcdiag.vehicle): its cases, and the causes it can produce that the library lacks
ROUTE_KINDS = ("urban", "suburban", "rural", "interstate")
OUTSIDE = ("road_grade", "control_strategy", "hvac_ambient", "motor_degradation", "aero_drag")
"""Out-of-library causes of `--plant independent`. The last three are library effects *withheld from the
candidate list* of their case, so that `unexplained` stays tested however the library grows (the
plant's HVAC takes the day's peak ambient temperature as its parameter, the library's a draw per kelvin)."""
OUTSIDE_B = ("road_grade", "brake_drag", "clutch_slip", "hvac_ambient", "motor_degradation", "aero_drag")
"""Out-of-library causes of `--plant independent-b` (:mod:`tcdiag.plantb`), the same way."""
PLANTS = {"independent": ("tcdiag.plant", OUTSIDE), "independent-b": ("tcdiag.plantb", OUTSIDE_B)}
"""The forward plants written apart from the diagnosis's model: module and out-of-library causes."""


def _plant(name: str):
    import importlib

    return importlib.import_module(PLANTS[name][0])


def make_case_independent(k: int, rng, out_dir: Path, cycles=CYCLES, noise: float = 1.0, kind: str | None = None,
                          effect: str | None = None, candidates=None, plant_name: str = "independent") -> dict:
    """One withheld case of an independent plant (``plant_name``, :data:`PLANTS`: two trips of one bus
    of its own, one on a bundled cycle, one on a random route of its own), written as candump
    captures; its truth as a dict."""
    plant = _plant(plant_name)

    unit = plant.draw_unit(rng)
    kind = kind or "single"
    cands = list(candidates or EFFECTS)
    if kind == "none":
        hidden = []
    elif kind == "single":
        hidden = [effect or str(rng.choice(cands))]
    elif kind == "pair":
        hidden = list(PAIRS[int(rng.integers(len(PAIRS)))])
    else:  # outside the library (or withheld from the candidates)
        hidden = [effect or str(rng.choice(PLANTS[plant_name][1]))]
        if hidden[0] in LIBRARY:
            cands = [c for c in cands if c != hidden[0]]
    preset = load_vehicle(None)
    params, plant_effects = {}, {}
    for e in hidden:
        if e in SPECS and SPECS[e].param is not None and SPECS[e].param in plant.EFFECTS.get(e, {}):
            p = _draw_param(rng, e, preset)
            params[e] = p
            plant_effects[e] = {SPECS[e].param: p}
        elif e in SPECS and SPECS[e].param is None:
            params[e] = None
            plant_effects[e] = {}
        else:
            kw = plant.draw_effect_params(rng, e)
            params[e] = kw
            plant_effects[e] = kw
    cyc_name = str(rng.choice(list(cycles)))
    route_kind = str(rng.choice(ROUTE_KINDS))
    routes = [(cyc_name, plant.load_cycle(cyc_name)), (f"route-{route_kind}", plant.random_route(rng, route_kind))]
    if rng.random() < 0.5:
        routes.reverse()
    trips = []
    day = int(rng.integers(1, 28))
    for j, (nm, cyc) in enumerate(routes):
        hour = 7 + 7 * j
        trip_effects = plant_effects
        if "hvac_ambient" in plant_effects:  # its parameter is the day's peak; the morning trip runs cooler
            trip_effects = {**plant_effects, "hvac_ambient": {"ambient_c": plant.ambient_at_hour(plant_effects["hvac_ambient"]["ambient_c"], hour)}}
        res = plant.simulate_trip(cyc, unit, effects=trip_effects, seed=int(rng.integers(1 << 30)))
        pth = out_dir / f"case{k:03d}_trip{j}_{nm}.log"
        plant.write_trip(res, pth, seed=int(rng.integers(1 << 30)), start_utc=f"2025-10-{day:02d}T{hour:02d}:00:00Z",
                         bus=f"case-{k:03d}", district="validate", sensor_noise=noise)
        trips.append(str(pth))
    return {"case": k, "kind": kind, "effects": hidden, "params": params, "unit": unit.as_dict(),
            "cycles": [nm for nm, _ in routes], "trips": trips, "candidates": cands}


def _label(effects):
    return "+".join(sorted(effects)) if effects else "none"


MIX = {"model": ("none", "single", "single", "pair", "single"),
       "independent": ("none", "single", "outside", "single", "pair", "single", "none", "single", "outside", "single")}
MIX["independent-b"] = MIX["independent"]
"""The case mix by plant, repeated: clean controls, singles (the library in turn), pairs, and for the
independent plant causes outside the library."""


def district_vehicle(buses: int, seed: int, base: Path, plant: str = "model", cycles=CYCLES, noise: float = 1.0,
                     vehicle=None, workers=None):
    """``buses`` clean buses of the plant (two trips each, a random stream of their own so the cases do
    not change), and the preset calibrated on them (:mod:`tcdiag.gap.calibrate`): (vehicle, report)."""
    from .calibrate import calibrate

    rng = np.random.default_rng([seed, 1])
    trips = {}
    for k in range(buses):
        crng = np.random.default_rng(rng.integers(1 << 32))
        if plant in PLANTS:
            case = make_case_independent(900 + k, crng, base, cycles=cycles, noise=noise, kind="none", plant_name=plant)
        else:
            case = make_case(900 + k, crng, base, cycles=cycles, noise=noise, kind="none", vehicle=vehicle)
        trips[f"district-{k:02d}"] = case["trips"]
    veh, report = calibrate(trips, vehicle=vehicle, workers=workers)
    report["cycles"] = {b: [Path(p).name for p in t] for b, t in trips.items()}
    return veh, report


def validate(cases: int = 12, seed: int = 0, cycles=CYCLES, noise: float = 1.0, out_dir=None, vehicle=None,
             workers=None, progress=None, keep_files: bool = False, plant: str = "model", district: int = 0,
             holdout: str = "auto") -> dict:
    """Run ``cases`` withheld cases and score the diagnosis on them (see module doc). ``plant``:
    "model" (tcdiag's own vehicle model, varied per bus) or "independent" (:mod:`tcdiag.plant`).
    ``district``: that many clean buses of the plant calibrate the preset first (a district's clean
    majority, :func:`district_vehicle`) and every case is diagnosed against the calibrated vehicle."""
    from .diagnose import diagnose

    if plant not in MIX:
        raise ValueError(f"plant {plant!r}: choose {', '.join(MIX)}")
    calibration = None
    diag_vehicle = vehicle
    if district:
        with tempfile.TemporaryDirectory(prefix="tcdiag-district-") as dtmp:
            diag_vehicle, calibration = district_vehicle(district, seed, Path(dtmp), plant=plant, cycles=cycles, noise=noise,
                                                         vehicle=vehicle, workers=workers)
    rng = np.random.default_rng(seed)
    # the mix: a clean control, the single effects in turn, then pairs; shuffled by seed
    kinds = [MIX[plant][k % len(MIX[plant])] for k in range(cases)]
    singles = list(EFFECTS)
    rng.shuffle(singles)
    outside = list(PLANTS[plant][1] if plant in PLANTS else OUTSIDE)
    rng.shuffle(outside)
    oi = 0
    results = []
    tmp = tempfile.TemporaryDirectory(prefix="tcdiag-validate-")
    base = Path(out_dir) / "cases" if (out_dir and keep_files) else Path(tmp.name)
    base.mkdir(parents=True, exist_ok=True)
    si = 0
    for k in range(cases):
        crng = np.random.default_rng(rng.integers(1 << 32))
        kind = kinds[k]
        name = None
        if kind == "single":  # every effect in turn, so a small run covers the library
            name = singles[si % len(singles)]
            si += 1
        if plant in PLANTS:
            if kind == "outside":
                name = outside[oi % len(outside)]
                oi += 1
            case = make_case_independent(k, crng, base, cycles=cycles, noise=noise, kind=kind, effect=name, plant_name=plant)
        else:
            case = make_case(k, crng, base, cycles=cycles, noise=noise, kind=kind, vehicle=vehicle, effect=name)
        g = diagnose(case["trips"], vehicle=diag_vehicle, workers=workers, effects=case.get("candidates") or "all", holdout=holdout,
                     floor=calibration.get("floor") if calibration else None,
                     correction=calibration.get("correction") if calibration else None)
        s = g.summary
        answer = [e for e in s["effects"] if e not in ("none", "unexplained")]
        true_row = next((r for r in s["ranking"] if case["effects"] and r["effect"] == case["effects"][0]), None)
        perr = {}
        for e, f in s["fitted"].items():
            if e in case["params"] and isinstance(case["params"][e], float) and f["value"] is not None:
                perr[e] = abs(f["value"] - case["params"][e]) / abs(case["params"][e])
        res = {**{k2: v for k2, v in case.items() if k2 not in ("trips", "candidates")}, "plant": plant,
               "answer": s["effects"], "top1": s["ranking"][0]["effect"],
               "truth_label": _label(case["effects"]), "answer_label": _label(answer) if answer else s["effects"][0],
               "true_effect_heldout_shrink": (true_row["heldout_shrink"] if true_row else None),
               "true_effect_heldout_shrink_above_floor": (true_row.get("heldout_shrink_above_floor") if true_row else None),
               "true_effect_heldout_gap_shrink": (true_row.get("heldout_gap_shrink") if true_row else None),
               "true_effect_moves_energy": _moves_energy(true_row),
               "objective_shrink": s["gap"]["objective_shrink_heldout"], "energy_gap_before_pct": s["gap"]["before_pct"],
               "energy_gap_after_pct": s["gap"]["after_pct"], "param_rel_error": perr,
               "top_where": (s["where"][0]["by"] + "=" + s["where"][0]["bin"]) if s["where"] else None,
               "where_after": (s["where_after"][0]["by"] + "=" + s["where_after"][0]["bin"]) if s.get("where_after") else None,
               "truth_ledger_shrink": _resim_check(s), "tie": (s.get("tie") or {}).get("effects")}
        results.append(res)
        if progress:
            progress(k + 1, cases, res)
        if not keep_files:
            for p in case["trips"]:
                Path(p).unlink(missing_ok=True)
                Path(p).with_name(Path(p).name.split(".")[0] + ".truth.json").unlink(missing_ok=True)
    tmp.cleanup()
    out = score(results)
    if calibration is not None:
        out["district_calibration"] = {k: v for k, v in calibration.items() if k != "per_bus"}
    return out


def _moves_energy(row) -> bool | None:
    """Whether the fitted effect changes the held-out headline energy at all: an aged pack's
    resistance changes the pack's voltage and chemical energy, never the terminal energy V·I that
    the battery metric counts (the motor and the accessories ask the same power of it), so its
    energy-gap shrink is 0 by construction and says nothing of the diagnosis."""
    if not row or row.get("heldout_gap_before_wh") is None:
        return None
    b, a = row["heldout_gap_before_wh"], row["heldout_gap_after_wh"]
    return bool(abs(a - b) > 1e-6 * max(abs(b), 1.0))


def _resim_check(s: dict):
    """The reported held-out shrink beside the one the final re-simulation with the fitted parameters
    really gives (all trips): they must agree for the reported number to mean anything."""
    g = s["gap"]
    if not s["fitted"]:
        return None
    before = sum(t["objective_before"] for t in s["trips"])
    after = sum(t["objective_after"] for t in s["trips"])
    out = {"reported": g["objective_shrink_heldout"], "resimulated": (1 - after / before) if before > 0 else None}
    fl = [t.get("objective_floor") for t in s["trips"]]
    if g.get("objective_shrink_heldout_above_floor") is not None and all(f is not None for f in fl) and before > sum(fl):
        out["reported_above_floor"] = g["objective_shrink_heldout_above_floor"]
        out["resimulated_above_floor"] = min((before - after) / (before - sum(fl)), 1.0)
    return out


def score(results: list) -> dict:
    """The validation table from the cases' results."""
    singles = [r for r in results if r["kind"] == "single"]
    pairs = [r for r in results if r["kind"] == "pair"]
    clean = [r for r in results if r["kind"] == "none"]
    outside = [r for r in results if r["kind"] == "outside"]
    labels = sorted({r["truth_label"] for r in results} | {r["answer_label"] for r in results})
    conf = {t: {a: 0 for a in labels} for t in sorted({r["truth_label"] for r in results})}
    for r in results:
        conf[r["truth_label"]][r["answer_label"]] += 1
    shr = [r["true_effect_heldout_shrink"] for r in singles if r["true_effect_heldout_shrink"] is not None]
    shr_f = [r["true_effect_heldout_shrink_above_floor"] for r in singles if r.get("true_effect_heldout_shrink_above_floor") is not None]
    shr_g = [r["true_effect_heldout_gap_shrink"] for r in singles if r.get("true_effect_heldout_gap_shrink") is not None]
    shr_ge = [r["true_effect_heldout_gap_shrink"] for r in singles
              if r.get("true_effect_heldout_gap_shrink") is not None and r.get("true_effect_moves_energy")]
    perr = [v for r in results for e, v in r["param_rel_error"].items() if e in r["effects"]]
    frac = lambda xs: (float(np.mean(xs)) if xs else None)  # noqa: E731
    return {
        "cases": len(results),
        "single_top1": frac([r["top1"] == r["effects"][0] for r in singles]),
        "single_exact": frac([r["answer"] == r["effects"] for r in singles]),
        # named, but not the hidden effect: the wrong diagnosis a user would act on
        "single_named_wrong": frac([any(e in LIBRARY for e in r["answer"]) and r["answer"] != r["effects"] for r in singles]),
        # not named because the ranking could not tell two apart (docs/gap.md step 16), the hidden one among them
        "single_tie_with_truth": frac([bool(r.get("tie")) and r["effects"][0] in r["tie"] for r in singles]),
        "pair_both_found": frac([set(r["effects"]) <= set(r["answer"]) for r in pairs]),
        "clean_none": frac([r["answer"] == ["none"] for r in clean]),
        "false_positive_rate": frac([r["answer"] not in (["none"],) for r in clean]),
        "median_heldout_shrink_true_effect": float(np.median(shr)) if shr else None,
        # of the part of the objective above the type's floor (with a district calibration only)
        "median_heldout_shrink_true_effect_above_floor": float(np.median(shr_f)) if shr_f else None,
        # of the headline energy gap (Wh) rather than the objective: how far the trip's energy closes
        "median_heldout_gap_shrink_true_effect": float(np.median(shr_g)) if shr_g else None,
        # the same over the singles whose effect acts on that energy at all (not an aged pack: _moves_energy)
        "median_heldout_gap_shrink_true_effect_on_energy": float(np.median(shr_ge)) if shr_ge else None,
        "n_single_on_energy": len(shr_ge),
        "median_param_rel_error": float(np.median(perr)) if perr else None,
        "param_within_15pct": frac([v <= 0.15 for v in perr]),
        "outside_unexplained": frac([not any(e in LIBRARY for e in r["answer"]) for r in outside]),
        "n_single": len(singles), "n_pair": len(pairs), "n_clean": len(clean), "n_outside": len(outside),
        "clean_energy_gap_pct": sorted(r["energy_gap_before_pct"] for r in clean if r["energy_gap_before_pct"] is not None),
        "resim_agreement": [r["truth_label"] + ": " + (f"{c['reported']:.2f} vs {c['resimulated']:.2f}" if c["resimulated"] is not None else "-")
                            for r in results if (c := r.get("truth_ledger_shrink"))],
        "confusion": conf,
        "results": results,
    }


def write_validation(summary: dict, out_dir) -> str:
    """Write validation.json of a `gap validate` summary into ``out_dir``; returns its path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    p = out / "validation.json"
    p.write_text(json.dumps(summary, indent=2, default=float))
    return str(p)
