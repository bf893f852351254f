"""`tcdiag fleet demo`: a small synthetic fleet, written as a district's logger would leave it.

Two districts × three buses × three days (three different ISO weeks), each day one route (a drive
cycle) synthesized through the DBCs as a gzip candump log under ``captures/DISTRICT/BUS/``. Every bus
is a unit of its own (mass, rolling resistance, drag and motor losses a few % off the preset, as
`gap validate` draws them); three buses carry an effect the model does not have:

=========  ======  ===============================================
district   bus     hidden effect
=========  ======  ===============================================
lincoln    L-101   engine braking (retarder spin 20 N·m)
monroe     M-201   extra accessories (4 kW)
monroe     M-202   an aged pack (internal resistance × 2.5)
=========  ======  ===============================================

The truth is in ``truth.json`` beside the captures (and in each capture's ``.truth.json``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

DAYS = ("2025-10-06", "2025-10-14", "2025-10-22")
ROUTES = ("cbd_bus", "new_york_bus", "udds_hdv")
FLEET = (
    ("lincoln", "L-101", ["engine_braking:retarder_spin_nm=20"]),
    ("lincoln", "L-102", []),
    ("lincoln", "L-103", []),
    ("monroe", "M-201", ["accessory_load:kw=4"]),
    ("monroe", "M-202", ["battery_resistance:factor=2.5"]),
    ("monroe", "M-203", []),
)


def _synth_task(spec: dict) -> dict:
    from ..synth.capture import synth_capture

    r = synth_capture(spec["cycle"], spec["path"], effects=spec["effects"], vehicle=spec["vehicle"], seed=spec["seed"],
                      jitter_ms=0.3, drop_rate=0.001, noise=spec["noise"], bus=spec["bus"], district=spec["district"],
                      date=spec["date"])
    return {"status": "done", "path": spec["path"], "frames": r["frames"]}


def make_fleet(out_dir, seed: int = 11, workers: int | None = None, progress=None, days=DAYS, routes=ROUTES,
               fleet=FLEET) -> dict:
    """Synthesize the demo fleet's captures into ``out_dir/captures``; the truth as a dict."""
    from ..gap.validate import BASE_NOISE, _unit
    from ..vehicle.params import load_vehicle
    from . import executor

    out = Path(out_dir)
    cap = out / "captures"
    preset = load_vehicle(None)
    rng = np.random.default_rng(seed)
    specs, truth = [], {"seed": seed, "buses": []}
    for k, (district, bus, effects) in enumerate(fleet):
        veh, var = _unit(rng, preset)
        truth["buses"].append({"district": district, "bus": bus, "effects": effects, "unit": var})
        for j, (day, route) in enumerate(zip(days, routes[k % 2:] + routes[:k % 2] if k % 2 else routes)):
            p = cap / district / bus / f"{day}_{route}.log.gz"
            specs.append({"cycle": route, "path": str(p), "effects": effects, "vehicle": veh,
                          "seed": int(rng.integers(1 << 30)), "noise": dict(BASE_NOISE), "bus": bus,
                          "district": district, "date": day})
    if progress:
        progress.start("synthesizing", len(specs))
    executor.run(_synth_task, specs, workers=workers, on_result=progress.advance if progress else None)
    out.mkdir(parents=True, exist_ok=True)
    (out / "truth.json").write_text(json.dumps(truth, indent=2, default=float))
    return {"captures": str(cap), "truth": truth, "files": [s["path"] for s in specs]}
