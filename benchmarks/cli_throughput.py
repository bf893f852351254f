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

Printed: seconds, frames/s and the ratio to the baseline. Goals (issue 14): decode ≥ 15× the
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


def _run(cmd) -> float:
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    dt = time.perf_counter() - t
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, cmd))} failed:\n{r.stderr[-2000:]}")
    return dt


def timed(cmd, repeats: int = 3):
    """(median of ``repeats`` warm runs, one run after dropping the page cache or None)."""
    cold = _run(cmd) if drop_caches() else None
    warm = sorted(_run(cmd) for _ in range(repeats))
    return warm[len(warm) // 2], cold


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[15.0, 60.0])
    ap.add_argument("--from-source", action="store_true", help="run tcdiag from its source tree as it is (floor.as_installed)")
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
            base = run_baseline(str(cap), min(n, 400_000))
            base_s = n / base["frames_per_s"]
            d_s, d_cold = timed([exe, "decode", str(cap), "-o", str(Path(tmp) / "dec")])
            a_s, a_cold = timed([exe, "analyze", str(cap), "-o", str(Path(tmp) / "an")])
            print(f"{minutes:g} min capture: {n:,} frames, {mb:.0f} MB")
            print(f"  baseline python-can LogReader + cantools per frame: {base['frames_per_s']:,.0f} frames/s -> {base_s:.1f} s for the file")
            for name, w, c in (("decode", d_s, d_cold), ("analyze", a_s, a_cold)):
                cold_txt = (f"; page cache dropped first: {c:.2f} s = {base_s / c:.1f}x" if c is not None
                            else "; page cache not dropped (not root)")
                print(f"  tcdiag {name} (process, median of 3): {w:.2f} s = {n / w / 1e6:.2f} M frames/s = "
                      f"{base_s / w:.1f}x the baseline{cold_txt}")

if __name__ == "__main__":
    main()
