"""MF4 bus logs at candump speed: `tcdiag decode` of an MF4 file against asammdf's bus-logging
decode of the same file and against its own candump time, as processes, in one run.

Run: ``python benchmarks/mf4_throughput.py [--minutes 15 60]``

For each capture length (15 min ≈ 1M frames, 60 min ≈ 4M frames, built as in
analyze_throughput.py) the same frames are written as a candump log and as an MF4 bus log in
python-can MF4Writer's layout with its default compression (transposed + deflate; written by
asammdf from whole arrays, see floor.write_mf4). Timed as separate processes, page cache warm:

* ``tcdiag decode CAPTURE.mf4 -o DIR`` and ``tcdiag decode CAPTURE.log -o DIR`` (median of 3),
  interleaved with the baseline's runs so that on a shared machine each sees the same load;
* the baseline asammdf users run: ``MDF(file).extract_bus_logging({"CAN": DBCs})`` then
  ``.to_dataframe().to_parquet(...)`` in a process (the fastest of ``--baseline-runs``), and
  ``extract_bus_logging`` alone in that process (its own timer: open + extract);
* the per-frame baseline of cli_throughput.py (python-can LogReader + cantools per frame on the
  first 400k frames of the candump log, extrapolated).

``--before DIR`` times the MF4 decode of another tcdiag tree too (say main's, before a change),
interleaved with the rest. tcdiag runs as installed (compiled once; floor.as_installed).

Printed: seconds (wall, and CPU summed over each process's threads and children) and the ratios. Goals (issue 27): MF4 decode ≥ 5× asammdf's extract_bus_logging
and within 1.5× of the candump decode, at 1M and 4M frames; candump decode at 4M ≥ 15× the
per-frame baseline.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

ASAMMDF = r"""
import json, sys, time
t0 = time.perf_counter()
from asammdf import MDF
t1 = time.perf_counter()
mdf = MDF(sys.argv[1])
out = mdf.extract_bus_logging({"CAN": [(p, 0) for p in sys.argv[3:]]})
t2 = time.perf_counter()
out.to_dataframe().to_parquet(sys.argv[2])
t3 = time.perf_counter()
print(json.dumps({"import": t1 - t0, "extract": t2 - t1, "to_parquet": t3 - t2}))
"""


def _run(cmd, env=None):
    """(wall s, CPU s of the process and its threads and children, stdout)."""
    import resource

    c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    dt = time.perf_counter() - t
    c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, cmd))} failed:\n{r.stderr[-2000:]}")
    return dt, (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime), r.stdout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[15.0, 60.0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline-runs", type=int, default=2)
    ap.add_argument("--canedge", action="store_true",
                    help="also time a CANedge-style file of the same frames (unsorted, unfinalized, VLSD data bytes; "
                         "tests/mdf_writer.py writes it frame by frame: slow to build)")
    ap.add_argument("--from-source", action="store_true", help="run tcdiag from its source tree as it is (floor.as_installed)")
    ap.add_argument("--before", type=Path, metavar="DIR",
                    help="also time `tcdiag decode` of the MF4 file with the tcdiag package in DIR (DIR/tcdiag, e.g. "
                         "`git archive main tcdiag | tar -x -C DIR`), interleaved with the rest: before / after in one run")
    args = ap.parse_args()
    from analyze_throughput import build_capture
    from decode_throughput import run_baseline
    from floor import as_installed, write_mf4

    from tcdiag.capture import read_capture
    from tcdiag.decode import bundled_dbc_paths

    py = sys.executable
    exe = str(Path(py).with_name("tcdiag"))
    dbcs = [str(p) for p in bundled_dbc_paths()]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        print("tcdiag from its source tree" if args.from_source else as_installed(tmp))
        before_env = None
        if args.before:
            import os
            import shutil

            shutil.copytree(args.before / "tcdiag", tmp / "before" / "tcdiag", ignore=shutil.ignore_patterns("__pycache__"))
            subprocess.run([py, "-m", "compileall", "-q", str(tmp / "before")], check=True, capture_output=True)
            before_env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp / "before"), os.environ.get("PYTHONPATH", "")]))
            print(f"before: the tcdiag package of {args.before}, compiled the same way")
        for minutes in args.minutes:
            log = tmp / f"bus_{minutes:g}min.log"
            n = build_capture(log, minutes)
            mf4 = log.with_suffix(".mf4")
            write_mf4(read_capture(log), mf4, compression=2)
            for p in (log, mf4):
                subprocess.run(["cat", str(p)], stdout=subprocess.DEVNULL)
            # interleaved (mf4, candump, asammdf, mf4, ...): on a shared machine each sees the same load
            got = {"mf4": [], "candump": []} | ({"before": []} if before_env else {})
            base = []
            for k in range(max(args.repeats, args.baseline_runs)):
                for name, p in (("mf4", mf4), ("candump", log), ("before", mf4)):
                    if k < args.repeats and name in got:
                        got[name].append(_run([exe, "decode", str(p), "-o", str(tmp / f"{name}{k}")],
                                              before_env if name == "before" else None)[:2])
                if k < args.baseline_runs:
                    dt, c, outp = _run([py, "-c", ASAMMDF, str(mf4), str(tmp / f"asammdf{k}.parquet"), *dbcs])
                    base.append((dt, json.loads(outp.strip().splitlines()[-1]), c))
            times, cpu = {}, {}
            for name, runs in got.items():
                runs.sort()
                times[name], cpu[name] = runs[len(runs) // 2]
            b_proc, b_parts, b_cpu = min(base, key=lambda x: x[0])
            b_extract = min(x[1]["extract"] for x in base)
            pf = run_baseline(str(log), min(n, 400_000))
            pf_s = n / pf["frames_per_s"]
            print(f"{minutes:g} min capture: {n:,} frames; candump {log.stat().st_size / 1e6:.0f} MB, "
                  f"MF4 (python-can layout, transposed + deflate) {mf4.stat().st_size / 1e6:.0f} MB")
            print(f"  tcdiag decode CAPTURE.mf4 (process, median of {args.repeats}): {times['mf4']:.2f} s = "
                  f"{n / times['mf4'] / 1e6:.2f} M frames/s (CPU {cpu['mf4']:.2f} s)")
            print(f"  tcdiag decode CAPTURE.log (process, median of {args.repeats}): {times['candump']:.2f} s = "
                  f"{n / times['candump'] / 1e6:.2f} M frames/s (CPU {cpu['candump']:.2f} s)")
            if before_env:
                print(f"  before: tcdiag decode CAPTURE.mf4 (process, median of {args.repeats}): {times['before']:.2f} s "
                      f"(CPU {cpu['before']:.2f} s) = {b_proc / times['before']:.1f}x asammdf's process "
                      f"(by CPU {b_cpu / cpu['before']:.1f}x); after / before: wall {times['mf4'] / times['before']:.2f}, "
                      f"CPU {cpu['mf4'] / cpu['before']:.2f}")
            print(f"  asammdf extract_bus_logging + to_dataframe().to_parquet (process, fastest of {args.baseline_runs}): "
                  f"{b_proc:.2f} s, CPU {b_cpu:.2f} s (import {b_parts['import']:.2f}, extract {b_parts['extract']:.2f}, "
                  f"to_parquet {b_parts['to_parquet']:.2f}); extract_bus_logging alone (open + extract): {b_extract:.2f} s")
            print(f"  per-frame baseline (python-can LogReader + cantools): {pf['frames_per_s']:,.0f} frames/s -> {pf_s:.1f} s for the file")
            print(f"  ratios: MF4 decode = {b_proc / times['mf4']:.1f}x asammdf's process, {b_extract / times['mf4']:.1f}x its "
                  f"extract_bus_logging alone (goal >= 5x); MF4 / candump decode = {times['mf4'] / times['candump']:.2f} "
                  f"(goal <= 1.5); candump decode = {pf_s / times['candump']:.1f}x the per-frame baseline"
                  + (" (goal >= 15x at 4M)" if n > 3_000_000 else ""))
            if args.canedge:
                import numpy as np

                sys.path.insert(0, str(HERE.parent / "tests"))
                from mdf_writer import write_canedge_style

                fr = read_capture(log)
                ce = tmp / f"ce_{minutes:g}min.mf4"
                data = np.zeros((len(fr), 64), np.uint8)
                data[:, : fr.width] = fr.data
                bus_of = np.array([int("".join(ch for ch in c if ch.isdigit()) or 0) + 1 for c in fr.channels])
                write_canedge_style(ce, fr.timestamp_s - fr.timestamp_s[0], bus_of[fr.channel], fr.arbitration_id, fr.is_extended,
                                    fr.dlc, data, vlsd=True, tick_s=1e-6, start_ns=int(fr.timestamp_s[0] * 1e9))
                del fr, data
                runs = sorted(_run([exe, "decode", str(ce), "-o", str(tmp / f"ce{k}")])[:2] for k in range(args.repeats))
                ce_s, ce_cpu = runs[len(runs) // 2]
                print(f"  tcdiag decode of the CANedge-style file ({ce.stat().st_size / 1e6:.0f} MB, median of {args.repeats}): "
                      f"{ce_s:.2f} s (CPU {ce_cpu:.2f} s) = {b_proc / ce_s:.1f}x asammdf's process on the python-can file, "
                      f"{ce_s / times['candump']:.2f} of the candump decode")
            print(f"  by CPU time (what a shared machine's load does not change): MF4 decode = {b_cpu / cpu['mf4']:.1f}x asammdf's "
                  f"process; MF4 / candump = {cpu['mf4'] / cpu['candump']:.2f}")


if __name__ == "__main__":
    main()
