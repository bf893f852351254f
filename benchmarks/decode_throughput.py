"""Decode throughput: candump log -> decoded columns -> wide table, against the per-frame way.

Run: ``python benchmarks/decode_throughput.py [--frames 2000000] [--baseline-frames 200000]``

* generates a candump log of N frames from the 10 bundled J1939 and hybrid message types,
* times tcdiag's path end to end (file -> frames -> decoded signals -> 10 Hz wide table; no Parquet),
  in a child process so its peak memory is its own,
* times the per-frame baseline in the same run: python-can ``LogReader`` + cantools
  ``decode_message`` on the first ``--baseline-frames`` frames of the same file,
* prints frames/s of both, the ratio, peak memory against the file size, and the throughput of the
  BLF, ASC and MF4 paths on a subset (no target).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def make_log(path: Path, n_frames: int, seed: int = 3) -> int:
    from tcdiag.capture.candump import write_candump_log
    from tcdiag.capture.frames import Frames, build_frames
    from tcdiag.decode import load_dbcs
    from tcdiag.decode.vectorized import encode_message

    rng = np.random.default_rng(seed)
    dbcs = load_dbcs()
    msgs = [m for m in dbcs.messages if m.cycle_time_ms and m.length <= 8]  # single frames (EC1 travels by J1939 transport)
    rate = sum(1000.0 / m.cycle_time_ms for m in msgs)
    dur = n_frames / rate
    parts = []
    chans = ["can0", "can1"]
    for m in msgs:
        per = m.cycle_time_ms / 1000.0
        ts = np.arange(rng.uniform(0, per), dur, per)
        ts = ts + rng.normal(0, 2e-4, ts.size)
        n = ts.size
        vals = {s.name: rng.uniform(s.minimum or 0, s.maximum or 1, n) for s in m.cantools_message.signals}
        data = encode_message(m, vals, n)
        parts.append(build_frames(1_760_000_000.0 + ts, np.full(n, 0 if m.j1939 else 1), chans, np.full(n, m.frame_id),
                                  np.full(n, m.is_extended), np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool),
                                  np.full(n, 8), data))
    fr = Frames.concat(parts)
    fr = fr.take(np.argsort(fr.timestamp_s, kind="stable")[:n_frames])
    fr.channels = chans
    with open(path, "w") as f:
        write_candump_log(fr, f, direction="R")
    return len(fr)


def run_tcdiag(path: str) -> dict:
    """Child process: our path end to end, serial and on two cores, best of 3, with peak memory."""
    from tcdiag.capture import read_capture
    from tcdiag.decode import Decoder

    dec = Decoder()
    rss0 = _rss_now()
    # serial first, alone: its peak is the serial memory figure
    fr = read_capture(path)
    out = dec.decode(fr)
    w = out.wide(rate_hz=10.0)
    peak = _hwm()
    del fr, out, w
    times = []
    stages = {}
    for _ in range(3):
        t0 = time.perf_counter()
        fr = read_capture(path)
        t1 = time.perf_counter()
        out = dec.decode(fr)
        t2 = time.perf_counter()
        w = out.wide(rate_hz=10.0)
        t3 = time.perf_counter()
        times.append(t3 - t0)
        stages = {"read_s": t1 - t0, "decode_s": t2 - t1, "wide_s": t3 - t2}
        n = len(fr)
        del fr, out, w
    return {"frames": n, "best_s": min(times), "all_s": times, "stages_last": stages, "rss_before_bytes": rss0,
            "peak_rss_bytes": peak}


def run_parallel(path: str) -> dict:
    """Child process of its own: the two-core path (read_wide), memory of parent and workers summed."""
    from tcdiag._procs import _POOLS
    from tcdiag.decode.pipeline import read_wide

    rss0 = _rss_now()
    par = []
    for _ in range(4):  # the first call forks the pool
        t0 = time.perf_counter()
        w, n_par, _ = read_wide(path, rate_hz=10.0, workers=2)
        par.append(time.perf_counter() - t0)
        del w
    extra = max(_hwm() - rss0, 0)
    for ex in _POOLS.values():
        for pid in list(getattr(ex, "_processes", {}) or {}):
            extra += max(_hwm(pid) - rss0, 0)  # a worker starts as a fork of this ~rss0 process
    return {"parallel_best_s": min(par[1:]), "parallel_first_s": par[0], "parallel_frames": n_par,
            "parallel_extra_bytes": extra}


def _hwm(pid="self") -> int:
    """Peak resident set of a process (VmHWM: unlike ru_maxrss it does not carry over the
    parent's size from before exec)."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def _rss_now() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def run_baseline(path: str, limit: int) -> dict:
    import can
    import cantools

    from tcdiag.decode import bundled_dbc_paths

    dbs = [cantools.database.load_file(str(p)) for p in bundled_dbc_paths()]
    by_id = {}
    for db in dbs:
        for m in db.messages:
            by_id[(m.frame_id, m.is_extended_frame)] = m
    n = 0
    cols: dict = {}
    t0, c0 = time.perf_counter(), time.process_time()
    for msg in can.LogReader(path):
        m = by_id.get((msg.arbitration_id, msg.is_extended_id))
        if m is not None:
            for k, v in m.decode(msg.data, decode_choices=False).items():
                cols.setdefault(k, []).append((msg.timestamp, v))
        n += 1
        if n >= limit:
            break
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"frames": n, "seconds": dt, "frames_per_s": n / dt, "cpu_s": cpu}


def other_formats(path: Path, n: int) -> dict:
    import can

    from tcdiag.capture import read_capture
    from tcdiag.decode import Decoder

    out = {}
    msgs = []
    for i, m in enumerate(can.LogReader(str(path))):
        msgs.append(m)
        if i + 1 >= n:
            break
    for suffix, writer in ((".blf", can.BLFWriter), (".asc", can.ASCWriter), (".mf4", can.MF4Writer)):
        p = path.with_suffix(suffix)
        w = writer(str(p))
        for m in msgs:
            w.on_message_received(m)
        w.stop()
        t0 = time.perf_counter()
        fr = read_capture(p)
        Decoder().decode(fr).wide(10.0)
        dt = time.perf_counter() - t0
        out[suffix[1:]] = {"frames": len(fr), "seconds": dt, "frames_per_s": len(fr) / dt}
    return out


def main() -> None:
    from tcdiag._tuning import tune_malloc

    tune_malloc()  # as the tcdiag command does in its own process (a library import does not)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=2_000_000)
    ap.add_argument("--baseline-frames", type=int, default=200_000)
    ap.add_argument("--other-frames", type=int, default=100_000)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--child-par", help=argparse.SUPPRESS)
    ap.add_argument("--keep", action="store_true", help="keep the generated log")
    a = ap.parse_args()
    if a.child:
        print(json.dumps(run_tcdiag(a.child)))
        return
    if a.child_par:
        print(json.dumps(run_parallel(a.child_par)))
        return
    tmp = Path(tempfile.mkdtemp(prefix="tcdiag-bench-"))
    log = tmp / "bench.log"
    t0 = time.perf_counter()
    n = make_log(log, a.frames)
    size = log.stat().st_size
    print(f"generated {n} frames, {size / 1e6:.1f} MB in {time.perf_counter() - t0:.1f} s: {log}")
    res = subprocess.run([sys.executable, __file__, "--child", str(log)], capture_output=True, text=True, check=True)
    ours = json.loads(res.stdout.strip().splitlines()[-1])
    res = subprocess.run([sys.executable, __file__, "--child-par", str(log)], capture_output=True, text=True, check=True)
    ours.update(json.loads(res.stdout.strip().splitlines()[-1]))
    fps = ours["frames"] / ours["best_s"]
    base = run_baseline(str(log), a.baseline_frames)
    other = other_formats(log, a.other_frames)
    peak_extra = ours["peak_rss_bytes"] - ours["rss_before_bytes"]
    print()
    pfps = ours["parallel_frames"] / ours["parallel_best_s"]
    base_fps = base["frames_per_s"]
    print(f"tcdiag, 2 cores (read_wide: file split between two warm worker processes): {pfps:,.0f} frames/s "
          f"(best of 3 warm: {ours['parallel_best_s']:.3f} s; first call, forking the pool: {ours['parallel_first_s']:.3f} s)")
    print(f"tcdiag, 1 core  (candump log -> decoded columns -> 10 Hz wide): {fps:,.0f} frames/s "
          f"(best of 3: {ours['best_s']:.3f} s; last run read {ours['stages_last']['read_s']:.3f} s, "
          f"decode {ours['stages_last']['decode_s']:.3f} s, wide {ours['stages_last']['wide_s']:.3f} s)")
    print(f"baseline (python-can LogReader + cantools decode_message, first {base['frames']} frames): {base_fps:,.0f} frames/s")
    print(f"ratio tcdiag / baseline: {pfps / base_fps:.1f}x on 2 cores, {fps / base_fps:.1f}x on 1   (target >= 30x)")
    print(f"end-to-end target 5,000,000 frames/s: {'met' if pfps >= 5e6 else 'NOT met'} ({pfps / 1e6:.2f} M/s)")
    print(f"peak memory, 1 core: RSS {ours['peak_rss_bytes'] / 1e6:.0f} MB = {ours['peak_rss_bytes'] / size:.2f}x file size; "
          f"above the interpreter with its imports ({ours['rss_before_bytes'] / 1e6:.0f} MB): {peak_extra / 1e6:.0f} MB = "
          f"{peak_extra / size:.2f}x   (target <= 3x)")
    print(f"peak memory, 2 cores: above the interpreter, parent and both workers summed: "
          f"{ours['parallel_extra_bytes'] / 1e6:.0f} MB = {ours['parallel_extra_bytes'] / size:.2f}x")
    for k, v in other.items():
        print(f"{k.upper():4s} path (python-can/asammdf read + decode + wide, {v['frames']} frames): {v['frames_per_s']:,.0f} frames/s")
    if not a.keep:
        for p in tmp.iterdir():
            p.unlink()
        tmp.rmdir()


if __name__ == "__main__":
    main()
