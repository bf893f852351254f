"""Synthetic captures from simulation runs, with their ground truth."""

from __future__ import annotations

import datetime as _dt
import json
from pathlib import Path


from ..capture.candump import write_candump_log
from ..vehicle.model import simulate
from .frames import frames_from_trace

NOISE = {"engine_speed_rpm": 1.0, "trans_input_speed_rpm": 1.0, "motor_torque_nm": 2.0, "battery_current_a": 0.5}


def truth_names(capture_name: str, truth_trace: bool = False) -> tuple:
    """The files :func:`synth_capture` writes for a capture named ``capture_name``: the capture, its
    ``NAME.truth.json`` and, with ``truth_trace``, ``NAME.truth.parquet`` (NAME: up to the first dot)."""
    stem = capture_name.split(".")[0]
    return (capture_name, stem + ".truth.json") + ((stem + ".truth.parquet",) if truth_trace else ())


def synth_capture(cycle, out_path, effects=(), formulation="physical", vehicle=None, seed=0, jitter_ms=0.3,
                  drop_rate=0.0005, na_rate=0.0, bus="bus-001", district="demo-district", date="2025-10-09",
                  noise=None, truth_trace=False) -> dict:
    """Simulate a cycle and write it as a two-bus candump capture through the DBCs, with its
    ground-truth JSON beside it; returns paths, frame count, ledger and the SimResult."""
    res = simulate(cycle, vehicle, effects=list(effects), formulation=formulation)
    day = _dt.datetime.strptime(date, "%Y-%m-%d").replace(tzinfo=_dt.timezone.utc)
    t0 = (day + _dt.timedelta(hours=7)).timestamp()
    fr = frames_from_trace(res.trace, seed=seed, t0=t0, jitter_ms=jitter_ms, drop_rate=drop_rate, na_rate=na_rate,
                           noise=NOISE if noise is None else noise)
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_candump_log(fr, out)
    truth = {
        "capture": out.name, "bus": bus, "district": district, "date": date, "start_epoch_s": t0,
        "cycle": cycle if isinstance(cycle, str) else "custom", "formulation": formulation,
        "effects": list(res.config.effects), "vehicle": res.config.vehicle.as_dict(), "seed": seed,
        "synth": {"jitter_ms": jitter_ms, "drop_rate": drop_rate, "na_rate": na_rate, "noise": NOISE if noise is None else noise,
                  "frames": len(fr)},
        "ledger": res.ledger,
    }
    names = truth_names(out.name, truth_trace)
    tp = out.with_name(names[1])
    tp.write_text(json.dumps(truth, indent=2, default=float))
    if truth_trace:  # the per-sample truth (converter state, loss); the sim regenerates it exactly too
        tr = res.trace.copy()
        tr["timestamp_s"] = tr["time_s"] + t0
        tr.to_parquet(out.with_name(names[2]), index=False)
    return {"capture": str(out), "truth": str(tp), "frames": len(fr), "ledger": res.ledger, "result": res}
