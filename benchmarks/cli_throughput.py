"""The commands as users run them: `tcdiag decode` and `tcdiag analyze` as processes, end to end.

Run: ``python benchmarks/cli_throughput.py [--minutes 15 60]``

For each capture length (15 min ≈ 1M frames, 60 min ≈ 4M frames, built as in analyze_throughput.py:
two buses plus background J1939 traffic) it times, as separate processes, with the interpreter
start, imports, reading, decoding and every output file included:

* ``tcdiag decode CAPTURE -o DIR`` and ``tcdiag analyze CAPTURE -o DIR`` (the CLI defaults:
  physics converter in every regime),
* beside the per-frame baseline on the same file in the same run: python-can's LogReader with
  cantools' ``Message.decode`` for every frame (timed on the first 400k frames, extrapolated
  linearly to the file: its cost per frame is constant).

Printed: seconds, frames/s and the ratio to the baseline (by wall and by CPU time: on a shared
machine the load moves the wall time most; the baseline runs before each warm decode run). Goals (issue 14): decode ≥ 15× the
baseline at 4M frames and ≥ 8× at 1M; analyze of one hour ≤ 3 s. Each command is timed as the
median of three runs with the capture and the installed packages in the page cache (as the baseline
runs, and as a capture just copied off a logger is), and once more after dropping the page cache
where the machine allows it (root, /proc/sys/vm/drop_caches): then the interpreter, the libraries
and the capture all come from disk.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def drop_caches() -> bool:
    try:
        os.sync()
        Path("/proc/sys/vm/drop_caches").write_text("3\n")
        return True
    except OSError:
        return False


def _run(cmd, cpu: list | None = None) -> float:
    """Wall seconds of a command; its CPU seconds (all its threads and children) appended to ``cpu``."""
    import resource

    c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    dt = time.perf_counter() - t
    c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, cmd))} failed:\n{r.stderr[-2000:]}")
    if cpu is not None:
        cpu.append((c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime))
    return dt


def median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2]


def timed(cmd, repeats: int = 3, drop: bool = True, before=None):
    """(median of ``repeats`` warm runs, their median CPU s, one run after dropping the page cache
    or None). ``before()``, when given, runs before each warm run (the baseline, interleaved)."""
    cold = _run(cmd) if drop and drop_caches() else None
    warm, cpu = [], []
    for _ in range(repeats):
        if before is not None:
            before()
        warm.append(_run(cmd, cpu))
    return median(warm), median(cpu), cold


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[15.0, 60.0])
    ap.add_argument("--from-source", action="store_true", help="run tcdiag from its source tree as it is (floor.as_installed)")
    ap.add_argument("--keep-cache", action="store_true", help="no cold runs (the page cache is the whole machine's: "
                                                               "leave it to sessions sharing it)")
    args = ap.parse_args()
    from analyze_throughput import build_capture
    from decode_throughput import run_baseline
    from floor import as_installed

    exe = str(Path(sys.executable).with_name("tcdiag"))
    with tempfile.TemporaryDirectory() as tmp:
        print("tcdiag from its source tree" if args.from_source else as_installed(Path(tmp)))
        for minutes in args.minutes:
            cap = Path(tmp) / f"bus_{minutes:g}min.log"
            n = build_capture(cap, minutes)
            mb = cap.stat().st_size / 1e6
            bases = []  # the baseline before each warm decode run: on a shared machine both see the same load

            def baseline():
                b = run_baseline(str(cap), min(n, 400_000))
                bases.append((b["frames_per_s"], b["frames"] / b["cpu_s"]))

            d_s, d_cpu, d_cold = timed([exe, "decode", str(cap), "-o", str(Path(tmp) / "dec")], drop=not args.keep_cache,
                                       before=baseline)
            a_s, a_cpu, a_cold = timed([exe, "analyze", str(cap), "-o", str(Path(tmp) / "an")], drop=not args.keep_cache)
            fps, fps_cpu = median(b[0] for b in bases), median(b[1] for b in bases)
            base_s, base_cpu = n / fps, n / fps_cpu
            print(f"{minutes:g} min capture: {n:,} frames, {mb:.0f} MB")
            print(f"  baseline python-can LogReader + cantools per frame (median of {len(bases)}, each before a decode run): "
                  f"{fps:,.0f} frames/s -> {base_s:.1f} s for the file (CPU {base_cpu:.1f} s)")
            for name, w, cpu, c in (("decode", d_s, d_cpu, d_cold), ("analyze", a_s, a_cpu, a_cold)):
                cold_txt = (f"; page cache dropped first: {c:.2f} s = {base_s / c:.1f}x" if c is not None
                            else "; page cache not dropped" + (" (not root)" if not args.keep_cache else ""))
                print(f"  tcdiag {name} (process, median of 3): {w:.2f} s = {n / w / 1e6:.2f} M frames/s = "
                      f"{base_s / w:.1f}x the baseline (by CPU: {cpu:.2f} s = {base_cpu / cpu:.1f}x){cold_txt}")

if __name__ == "__main__":
    main()
