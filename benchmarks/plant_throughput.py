"""The independent plant's speed: CPU seconds per 10 minutes of driving, and the capture writer.

Run: ``python benchmarks/plant_throughput.py [--cycle wvu_suburban]``

Times ``simulate_trip`` (20 ms forward loop) on a bundled cycle, clean and with the seed's effects
(converter_overrun + engine_braking), then the CAN capture build (frames) and a plain-text write.
The baseline for the ratio is a bare pure-Python loop over the same number of 20 ms steps that only
integrates the road-load equation (mass, rolling, aero): the cost of looping at all, so the ratio says
how many such bare steps one plant step costs. Target (docs/plant.md): <= 2 s of CPU per 10 min.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path


def bare_loop(n: int, dt: float = 0.02) -> float:
    v = 0.0
    for k in range(n):
        f = 3000.0 * math.sin(k * 1e-3) - 0.008 * 12000 * 9.81 - 0.5 * 1.2 * 4.9 * v * v
        v = max(0.0, v + dt * f / 12500.0)
    return v


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycle", default="wvu_suburban")
    a = ap.parse_args()
    from tcdiag.plant import load_cycle, nominal_unit, simulate_trip, write_trip
    from tcdiag.plant.can import build_frames_for_trip
    from tcdiag.plant.converter import tables

    t0 = time.process_time()
    tables()
    t_tab = time.process_time() - t0
    cyc = load_cycle(a.cycle)
    n = int(cyc.duration_s / 0.02) + 1
    t0 = time.process_time()
    bare_loop(n)
    t_bare = time.process_time() - t0
    per10 = 600.0 / cyc.duration_s
    print(f"cycle {a.cycle}: {cyc.duration_s:.0f} s, {n} steps of 20 ms; converter tables built once in {t_tab:.2f} s")
    print(f"baseline (bare road-load loop): {t_bare:.3f} s CPU")
    for label, eff in (("clean", {}), ("seed case", {"converter_overrun": {}, "engine_braking": {}})):
        t0 = time.process_time()
        res = simulate_trip(cyc, nominal_unit(), effects=eff, seed=1)
        t = time.process_time() - t0
        print(f"simulate_trip {label:9s}: {t:.2f} s CPU = {t * per10:.2f} s per 10 min of driving; {t / t_bare:.0f}x the bare loop")
    t0 = time.process_time()
    fr, _ = build_frames_for_trip(res, seed=1)
    t_f = time.process_time() - t0
    with tempfile.TemporaryDirectory() as d:
        t0 = time.process_time()
        write_trip(res, Path(d) / "trip.log", seed=1)
        t_w = time.process_time() - t0
    print(f"frames: {len(fr)} built in {t_f:.2f} s; write_trip (plain .log, frames + text + truth) {t_w:.2f} s CPU")


if __name__ == "__main__":
    main()
