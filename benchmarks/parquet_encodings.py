"""signals.parquet encodings: write time, size and read-back time of the long table, per setting.

Run: ``python benchmarks/parquet_encodings.py [--minutes 60]``

Builds the capture of analyze_throughput.py (60 min ≈ 4M frames, 5.2M decoded samples), decodes
it once, then writes its long table with each candidate setting (best of three) and reads it back.
The baseline is pyarrow's defaults for ``pq.write_table`` (snappy, dictionary on every column,
statistics everywhere), in the same process. Printed: seconds, MB, read seconds and the write-time
ratio to the baseline. The setting tcdiag uses is ``tcdiag.jobs.decode.SIGNALS_PARQUET``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

DICT = ["signal", "message", "channel", "label"]
BSS = {"timestamp_s": "BYTE_STREAM_SPLIT", "value": "BYTE_STREAM_SPLIT"}
STATS = ["timestamp_s", "signal"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    args = ap.parse_args()
    import pyarrow.parquet as pq
    from analyze_throughput import build_capture

    from tcdiag.decode import decode_capture
    from tcdiag.jobs.decode import SIGNALS_PARQUET

    settings = {
        "baseline: pyarrow defaults": {},
        "zstd, dictionary strings": dict(compression="zstd", use_dictionary=DICT, write_statistics=STATS),
        "zstd, dictionary strings, byte-stream-split floats": dict(compression="zstd", use_dictionary=DICT, column_encoding=BSS,
                                                                   write_statistics=STATS),
        "lz4, dictionary strings": dict(compression="lz4", use_dictionary=DICT, write_statistics=STATS),
        "none, dictionary strings": dict(compression="none", use_dictionary=DICT, write_statistics=STATS),
        "tcdiag (SIGNALS_PARQUET)": SIGNALS_PARQUET,
    }
    with tempfile.TemporaryDirectory() as tmp:
        cap = Path(tmp) / "bus.log"
        build_capture(cap, args.minutes)
        _, dec, _ = decode_capture(cap)
        lt = dec.long_table()
        print(f"long table: {lt.num_rows:,} rows")
        out = Path(tmp) / "signals.parquet"
        base = None
        for name, kw in settings.items():
            best = min(_timed(lambda: pq.write_table(lt, out, **kw)) for _ in range(3))
            rd = _timed(lambda: pq.read_table(out))
            assert pq.read_table(out).column("value").equals(lt.column("value"))
            base = base or best
            print(f"  {name:52s} write {best:.3f} s ({base / best:.2f}x the baseline)  {os.path.getsize(out) / 1e6:5.1f} MB"
                  f"  read {rd:.3f} s")


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


if __name__ == "__main__":
    main()
