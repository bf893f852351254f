"""End-to-end analysis throughput: one hour of two-bus capture (about 4M frames), per stage.

Run: ``python benchmarks/analyze_throughput.py [--minutes 60]``

Builds a capture from back-to-back simulated cycles (WVU suburban, UDDS-HDV, WVU city, ... repeated
to the requested length) on the two buses (J1939 can0, hybrid can1, 365 frames/s) plus 750 frames/s
of other J1939 traffic a real vehicle bus carries (ids the DBCs do not define): 4.0M frames an hour.
Then it times `tcdiag analyze`'s stages: read, decode, wide (20 Hz, linear),
analysis, outputs (states.parquet, ledger, figures, report). The baseline for the ratio is the same
capture decoded the per-frame way (python-can LogReader + cantools) on a sample of frames,
extrapolated to the whole file. Target on this 2-core machine: <= 20 s end to end.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd


def background(t0: float, seconds: float, fps: float, seed: int = 5):
    """Other J1939 traffic a real vehicle bus carries (ids the DBCs do not define), on can0."""
    from tcdiag.capture.frames import build_frames

    rng = np.random.default_rng(seed)
    n = int(seconds * fps)
    pgns = rng.integers(0xFE00, 0xFEFF, 40)
    ids = ((6 << 26) | (pgns[rng.integers(0, pgns.size, n)] << 8) | 0x00).astype(np.uint32)
    ids[np.isin((ids >> 8) & 0x3FFFF, [0xFEDF, 0xFEF1])] += 0x100  # keep clear of the PGNs the DBCs decode
    ts = np.sort(rng.uniform(0, seconds, n)) + t0
    data = rng.integers(0, 256, (n, 8), dtype=np.uint8)
    return build_frames(ts, np.zeros(n), ["can0"], ids, np.ones(n, bool), np.zeros(n, bool), np.zeros(n, bool),
                        np.zeros(n, bool), np.full(n, 8), data)


def build_capture(path: Path, minutes: float, background_fps: float = 750.0) -> int:
    from tcdiag.capture.candump import write_candump_log
    from tcdiag.vehicle.model import simulate
    from tcdiag.synth.frames import frames_from_trace

    names = ["wvu_suburban", "udds_hdv", "wvu_city", "bus_route", "cbd_bus", "new_york_bus"]
    traces, t_off, k = [], 0.0, 0
    while t_off < minutes * 60:
        tr = simulate(names[k % len(names)], effects=["converter_overrun", "engine_braking"]).trace.copy()
        tr["time_s"] = tr["time_s"] + t_off
        t_off = float(tr["time_s"].iloc[-1]) + 0.1
        traces.append(tr)
        k += 1
    tr = pd.concat(traces, ignore_index=True)
    tr = tr[tr.time_s <= minutes * 60]
    fr = frames_from_trace(tr, seed=9, t0=1_760_000_000.0, jitter_ms=0.3, drop_rate=0.0005)
    if background_fps > 0:
        from tcdiag.capture.frames import Frames

        bg = background(1_760_000_000.0, minutes * 60, background_fps)
        names = fr.channels
        bg.channels = ["can0"]
        both = Frames.concat([fr, bg])
        fr = both.take(np.argsort(both.timestamp_s, kind="stable"))
        fr.channels = both.channels
        del names
    write_candump_log(fr, path)
    return len(fr)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--baseline-frames", type=int, default=100_000)
    ap.add_argument("--background-fps", type=float, default=750.0, help="other J1939 traffic (unknown ids), frames/s")
    a = ap.parse_args()
    from tcdiag._tuning import tune_malloc

    tune_malloc()
    tmp = Path(tempfile.mkdtemp(prefix="tcdiag-analyze-bench-"))
    cap = tmp / "hour.log"
    t0 = time.perf_counter()
    n = build_capture(cap, a.minutes, a.background_fps)
    print(f"built {n:,} frames ({cap.stat().st_size / 1e6:.0f} MB, {a.minutes:.0f} min) in {time.perf_counter() - t0:.0f} s")

    from tcdiag.analysis.analyze import analyze_wide
    from tcdiag.jobs.analyze import write_outputs
    from tcdiag.capture import read_capture
    from tcdiag.decode import Decoder
    from tcdiag.vehicle.params import load_vehicle

    veh = load_vehicle()
    stages = {}
    try:  # cold: the file out of the page cache, as a user's first run meets it (root only)
        import os

        os.sync()
        Path("/proc/sys/vm/drop_caches").write_text("1\n")
        cold = "page cache dropped"
    except OSError:
        cold = "page cache NOT dropped (not root): read is warm"
    print(f"  ({cold}; converter models as the CLI runs them: physics in all regimes)")
    t = time.perf_counter()
    fr = read_capture(cap)
    stages["read"] = time.perf_counter() - t
    t = time.perf_counter()
    dec = Decoder().decode(fr)
    stages["decode"] = time.perf_counter() - t
    t = time.perf_counter()
    wide = dec.wide(20.0, method="linear")
    stages["wide (20 Hz)"] = time.perf_counter() - t
    t = time.perf_counter()
    an = analyze_wide(wide, vehicle=veh)  # the CLI's defaults: physics in drive and in overrun
    stages["analysis"] = time.perf_counter() - t
    t = time.perf_counter()
    write_outputs(tmp / "out", cap, an, veh)
    stages["outputs and report"] = time.perf_counter() - t
    total = sum(stages.values())
    for k, v in stages.items():
        print(f"  {k:20s} {v:7.2f} s")
    print(f"end to end {total:.2f} s for {len(fr):,} frames ({len(fr) / total:,.0f} frames/s)   target <= 20 s: "
          f"{'met' if total <= 20 else 'NOT met'}")

    import can
    import cantools

    from tcdiag.decode import bundled_dbc_paths

    dbs = {}
    for p in bundled_dbc_paths():
        for m in cantools.database.load_file(str(p)).messages:
            dbs[(m.frame_id, m.is_extended_frame)] = m
    k = 0
    t = time.perf_counter()
    for msg in can.LogReader(str(cap)):
        m = dbs.get((msg.arbitration_id, msg.is_extended_id))
        if m is not None:
            m.decode(msg.data, decode_choices=False)
        k += 1
        if k >= a.baseline_frames:
            break
    rate = k / (time.perf_counter() - t)
    print(f"baseline per-frame decode alone: {rate:,.0f} frames/s -> {len(fr) / rate:.0f} s for this capture; "
          f"tcdiag end to end is {len(fr) / rate / total:.1f}x faster")
    for p in sorted(tmp.rglob("*"), reverse=True):
        p.unlink() if p.is_file() else p.rmdir()
    tmp.rmdir()


if __name__ == "__main__":
    main()
