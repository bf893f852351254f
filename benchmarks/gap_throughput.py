"""Gap diagnosis throughput: three 30-minute trips over the whole effect library and pairs.

Baseline, run in the same process: one plain simulation of one of the trips on its logged speed
(`simulate_trace`). Printed: the diagnosis's wall time, the baseline's, their ratio, and how many
simulations the diagnosis ran (the fits interpolate response maps; they are not a loop of full
simulations). Goal (issue 11): ≤ 60 s on a 2-core machine.
"""

import argparse
import tempfile
import time
from pathlib import Path

import pandas as pd


def thirty_minute_cycle(names, seconds=1800.0):
    from tcdiag.cycles import load_cycle

    parts, t0 = [], 0.0
    while t0 < seconds:
        for n in names:
            c = load_cycle(n)
            parts.append(pd.DataFrame({"time_s": c.time_s + t0, "speed_mph": c.speed_mph}))
            t0 = float(parts[-1].time_s.iloc[-1]) + 1.0
            if t0 >= seconds:
                break
    cyc = pd.concat(parts, ignore_index=True)
    return cyc[cyc.time_s <= seconds].reset_index(drop=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args()
    from tcdiag.gap import diagnose as D
    from tcdiag.gap.trips import load_trip
    from tcdiag.vehicle.model import simulate_trace
    from tcdiag.synth.capture import synth_capture

    with tempfile.TemporaryDirectory() as tmp:
        paths = []
        for k, names in enumerate((["wvu_suburban", "cbd_bus"], ["udds_hdv", "wvu_city"], ["bus_route", "new_york_bus"])):
            p = Path(tmp) / f"trip{k}.log"
            synth_capture(thirty_minute_cycle(names), p, effects=["accessory_load:kw=3"], seed=k, bus="bench-bus")
            paths.append(str(p))
        t = time.perf_counter()
        trips = [load_trip(p) for p in paths]
        t_load = time.perf_counter() - t
        tr = trips[0]
        t = time.perf_counter()
        simulate_trace(tr.t, tr.v, gear=tr.gear, locked=tr.locked)
        t_sim = time.perf_counter() - t
        calls = {"n": 0}
        orig = D._run_tasks

        def counting(tasks, workers):
            calls["n"] += len(tasks)
            return orig(tasks, workers)

        D._run_tasks = counting
        t = time.perf_counter()
        g = D.diagnose(trips, workers=args.workers)
        t_diag = time.perf_counter() - t
        D._run_tasks = orig
    dur = sum(float(x.t[-1]) for x in trips) / 60
    print(f"trips: 3 × {dur / 3:.1f} min (decoded in {t_load:.2f} s)")
    print(f"baseline: one plain simulation of one trip: {t_sim:.3f} s")
    print(f"gap diagnose over {len(g.summary['candidates'])} effects and their pairs: {t_diag:.2f} s "
          f"({calls['n']} simulations of one trip each; {t_diag / t_sim:.0f}× the plain simulation) — goal ≤ 60 s")
    print(f"answer: {g.summary['answer']}")


if __name__ == "__main__":
    main()
