"""The distance to the physical floor: where the time of `tcdiag decode` goes, on one file, in one run.

Run: ``python benchmarks/floor.py [--minutes 15] [--format candump|mf4] [--capture FILE]``

On one capture (built as in analyze_throughput.py, ≈ 1M frames per 15 minutes, or the one given;
``--format mf4`` writes the same frames as an MF4 bus log in python-can MF4Writer's layout,
transposed + deflate as its default) it times, in one run, median of three each:

* the floor: ``cat FILE > /dev/null`` (the bytes, from the page cache) and reading them in Python;
* the interpreter: ``python -c pass``, ``python -c "import numpy, pyarrow.parquet"``, and the
  imports `tcdiag decode` needs (its CLI module, the capture readers, the decoder, the jobs);
* each stage of `tcdiag decode` in a child process as the command runs it (`decode_to`): DBCs
  loaded, read/parse, decode (signals.parquet's row groups encoded meanwhile on a thread), the
  Parquet outputs finished (wide table, metadata, the file hash);
* the command itself as a process: ``tcdiag decode FILE -o DIR``.

Printed: seconds per line and each stage's share of the command (and its CPU time, all threads:
on a shared machine the wall time varies with the load, the CPU time much less); the floor's
ratio to the command.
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

STAGES = r"""
import json, sys, time
def now():
    return time.perf_counter(), time.process_time()  # wall, and CPU of every thread of this process
c = [now()]
from tcdiag import _tuning
_tuning.FAST_CLI = True  # as the command's own process (tcdiag.cli.main sets it)
_tuning.tune_malloc()  # as tcdiag.cli.main does: without it every big temporary is a fresh mmap (page faults)
import tcdiag.cli  # noqa: F401  (typer, rich: the command's own imports)
from tcdiag.capture import read_capture
from tcdiag.decode.dbc import load_dbcs
from tcdiag.decode.decoder import Decoder
from tcdiag.jobs.decode import SignalsWriter, hash_in_background, write_decoded
import pyarrow as pa
c.append(now())
path, out = sys.argv[1], sys.argv[2]
dbcs = load_dbcs(None)
c.append(now())
frames = read_capture(path, on_read=lambda: hash_in_background(path))
c.append(now())
w = SignalsWriter(out + "/signals.parquet", frames.channels, pa.int16())
decoded = Decoder(dbcs).decode(frames, sink=w)
c.append(now())
write_decoded(out, path, frames, decoded, dbcs, signals_writer=w)
c.append(now())
names = ["imports", "dbc", "read", "decode", "parquet"]
res = {k: b[0] - a[0] for k, a, b in zip(names, c, c[1:])}
res.update({k + "_cpu": b[1] - a[1] for k, a, b in zip(names, c, c[1:])})
res["frames"] = len(frames)
res["cached"] = bool(getattr(tcdiag.cli, "__cached__", None)) and __import__("os").path.exists(tcdiag.cli.__cached__)
print(json.dumps(res))
"""


def _run(cmd, **kw) -> float:
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, **kw)
    dt = time.perf_counter() - t
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, cmd))} failed:\n{r.stderr[-2000:]}")
    return dt


def as_installed(tmp: Path) -> str:
    """Child processes import tcdiag as a wheel installs it: its modules compiled to bytecode once.
    A source checkout run with PYTHONDONTWRITEBYTECODE set (as this project's sessions are) compiles
    every tcdiag module again in every process (0.08-0.17 CPU s of each command, measured), which
    no installed copy does, while asammdf, numpy and the rest load their installed bytecode. The
    package is copied to ``tmp`` (nothing written into the checkout), compiled there, and put
    first on PYTHONPATH for the children. Returns the line the benchmarks print about it."""
    import os
    import shutil

    import tcdiag

    src = Path(tcdiag.__file__).resolve().parent
    site = tmp / "site"
    shutil.copytree(src, site / "tcdiag", ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run([sys.executable, "-m", "compileall", "-q", str(site / "tcdiag")], check=True, capture_output=True)
    os.environ["PYTHONPATH"] = os.pathsep.join(x for x in (str(site), os.environ.get("PYTHONPATH", "")) if x)
    return f"tcdiag as installed: {src} copied and compiled to bytecode once (--from-source: compiled in every process)"


def median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2]


def write_mf4(frames, path, compression: int = 2) -> None:
    """The frames as an MF4 bus log in python-can MF4Writer's layout (its CAN_DataFrame record:
    BusChannel, ID, IDE, DLC, DataLength, 64 data bytes, Dir, EDL, BRS, ESI), written by asammdf
    as python-can's writer does, but from whole arrays (MF4Writer appends one frame at a time)."""
    import datetime as dt

    import numpy as np
    from asammdf import MDF, Signal
    from asammdf.blocks.v4_blocks import SourceInformation
    from asammdf.blocks.v4_constants import BUS_TYPE_CAN, SOURCE_BUS

    f = "CAN_DataFrame."
    dtype = np.dtype([(f + "BusChannel", "<u1"), (f + "ID", "<u4"), (f + "IDE", "<u1"), (f + "DLC", "<u1"),
                      (f + "DataLength", "<u1"), (f + "DataBytes", "(64,)u1"), (f + "Dir", "<u1"), (f + "EDL", "<u1"),
                      (f + "BRS", "<u1"), (f + "ESI", "<u1")])
    rec = np.zeros(len(frames), dtype)
    bus_of = np.array([int("".join(ch for ch in c if ch.isdigit()) or 0) for c in frames.channels] or [0])  # can1 -> 1
    rec[f + "BusChannel"] = bus_of[frames.channel]
    rec[f + "ID"] = frames.arbitration_id
    rec[f + "IDE"] = frames.is_extended
    rec[f + "DLC"] = frames.dlc
    rec[f + "DataLength"] = frames.dlc
    rec[f + "DataBytes"][:, : frames.width] = frames.data
    t0 = float(frames.timestamp_s[0])
    mdf = MDF(version="4.10")
    mdf.header.start_time = dt.datetime.fromtimestamp(t0, dt.timezone.utc)
    src = SourceInformation(source_type=SOURCE_BUS, bus_type=BUS_TYPE_CAN)
    mdf.append(Signal(name="CAN_DataFrame", samples=rec, timestamps=frames.timestamp_s - t0, source=src))
    mdf.save(str(path), compression=compression, overwrite=True)
    mdf.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=15.0)
    ap.add_argument("--format", choices=["candump", "mf4"], default="candump")
    ap.add_argument("--capture", type=Path, help="time this capture instead of building one")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--from-source", action="store_true", help="run tcdiag from its source tree as it is (see as_installed)")
    args = ap.parse_args()
    py = sys.executable
    exe = str(Path(py).with_name("tcdiag"))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        how = "tcdiag from its source tree" if args.from_source else as_installed(tmp)
        if args.capture:
            cap = args.capture.resolve()
        else:
            from analyze_throughput import build_capture

            cap = tmp / f"bus_{args.minutes:g}min.log"
            build_capture(cap, args.minutes)
            if args.format == "mf4":
                from tcdiag.capture import read_capture

                mf = tmp / f"bus_{args.minutes:g}min.mf4"
                write_mf4(read_capture(cap), mf)
                cap = mf
        size = cap.stat().st_size
        subprocess.run(["cat", str(cap)], stdout=subprocess.DEVNULL)  # into the page cache
        r = args.repeats
        rows = []
        rows.append(("cat FILE > /dev/null", median(_run(["sh", "-c", f"cat '{cap}' > /dev/null"]) for _ in range(r))))

        def pyread():
            t = time.perf_counter()
            with open(cap, "rb") as fh:
                while fh.read(1 << 24):
                    pass
            return time.perf_counter() - t

        rows.append(("the bytes read in Python (this process)", median(pyread() for _ in range(r))))
        rows.append(("python -c pass", median(_run([py, "-c", "pass"]) for _ in range(r))))
        rows.append(("python -c 'import numpy, pyarrow.parquet'", median(_run([py, "-c", "import numpy, pyarrow.parquet"]) for _ in range(r))))
        stage_runs = []
        for i in range(r):
            out = tmp / f"stages{i}"
            out.mkdir()
            # (run in the temporary folder: `python -c` puts the working directory first on the path)
            res = subprocess.run([py, "-c", STAGES, str(cap), str(out)], capture_output=True, text=True, cwd=tmp)
            if res.returncode:
                raise SystemExit(res.stderr[-2000:])
            stage_runs.append(json.loads(res.stdout.strip().splitlines()[-1]))
        st = {k: median(s[k] for s in stage_runs) for k in ("imports", "dbc", "read", "decode", "parquet")}
        cpu = {k: median(s[k + "_cpu"] for s in stage_runs) for k in ("imports", "dbc", "read", "decode", "parquet")}
        n = stage_runs[0]["frames"]
        if not args.from_source and not stage_runs[0]["cached"]:
            raise SystemExit("the stage child did not import the compiled copy of tcdiag")
        cmd = median(_run([exe, "decode", str(cap), "-o", str(tmp / f"cmd{i}")]) for i in range(r))
        print(f"{cap.name}: {n:,} frames, {size / 1e6:.1f} MB (median of {r} runs each, page cache warm; {how})")
        for name, s in rows:
            print(f"  {name:48s} {s:7.3f} s")
        print("  `tcdiag decode` stages in one process (decode_to, as the command runs it):")
        interp = rows[2][1]
        print(f"    {'interpreter start (python -c pass)':46s} {interp:7.3f} s")
        for k, label in (("imports", "imports the command needs"), ("dbc", "DBCs loaded (compiled cache)"),
                         ("read", "read / parse"), ("decode", "decode (+ signals.parquet encoding meanwhile)"),
                         ("parquet", "Parquet outputs finished, file hash")):
            print(f"    {label:46s} {st[k]:7.3f} s  ({100 * st[k] / cmd:4.1f} % of the command; CPU {cpu[k]:.3f} s)")
        total = interp + sum(st.values())
        print(f"    {'sum':46s} {total:7.3f} s")
        print(f"  `tcdiag decode FILE -o DIR` (process)              {cmd:7.3f} s = {n / cmd / 1e6:.2f} M frames/s")
        print(f"  floor (cat) / command: 1 : {cmd / rows[0][1]:.0f}; interpreter + numpy/pyarrow imports are "
              f"{100 * rows[3][1] / cmd:.0f} % of the command; read/parse {st['read'] / rows[1][1]:.1f}x the bytes read in Python")


if __name__ == "__main__":
    main()
