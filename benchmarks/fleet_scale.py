"""The fleet store at a district's scale (issue 23): status, report and ingest on 2,500 and 250,000 trips.

A synthetic store (``tcdiag.fleet.synthetic``: 1,000 buses x 250 school days in 5 districts, one trip
a bus a day, trips rows and 40-sample states parts generated directly, compacted as daily ingests
leave them) is built at each size; then, each as its own process, as a user runs them:

* ``tcdiag fleet status STORE``, ``tcdiag fleet report STORE`` (all districts) and
  ``tcdiag fleet report STORE --district lincoln``: wall time, CPU time and peak RSS;
* the trips table read in this process (tcdiag's reader, pyarrow.parquet, pandas);
* ``tcdiag fleet ingest`` of 10 new captures (the demo's, synthesized once) into the store, against
  the same ingest into an empty store run before and after it (the ratio: goal <= 1.5x).

Baseline, in the same run: the 2,500-trip store written one file per capture (the layout before
compaction) and read the way the store was read before (``pyarrow.parquet.read_table`` per file,
concatenated), and by today's status and report.

Goals (issue 23, this 2-core machine): status <= 2 s, report of all districts <= 60 s, of one <= 5 s,
peak RSS <= 1 GB, ingest of 10 captures into the big store <= 1.5x into an empty one. The machine is
shared: the CPU time beside each wall time says how much of it was this run's own.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

GOALS = {"status": 2.0, "report": 60.0, "report_district": 5.0}


TIME = shutil.which("time") if Path("/usr/bin/time").exists() else None


def run(cmd, env) -> dict:
    """Run a command; its wall time, CPU time (user + system, its children included) and peak RSS.
    The peak is measured by /usr/bin/time (a small parent: a child forked from this process would
    count this process's own memory at the fork in its peak)."""
    rep = Path(tempfile.mkstemp(prefix="fleet-scale-time-")[1])
    full = ([TIME, "-f", "%e %U %S %M", "-o", str(rep)] if TIME else []) + [str(c) for c in cmd]
    t0 = time.perf_counter()
    p = subprocess.Popen(full, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out, err = p.communicate()
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, cmd))} failed:\n{err.decode()[-2000:]}")
    res = {"wall": wall, "out": out.decode(), "cpu": float("nan"), "rss_mb": float("nan")}
    if TIME:
        e, u, sy, m = rep.read_text().split()[-4:]
        res.update(cpu=float(u) + float(sy), rss_mb=int(m) / 1024)
    rep.unlink(missing_ok=True)
    return res


def timed(f):
    t0 = time.perf_counter()
    r = f()
    return time.perf_counter() - t0, r


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[2500, 250000], help="trips (buses x 250 days)")
    ap.add_argument("--days", type=int, default=250)
    ap.add_argument("--districts", type=int, default=5)
    ap.add_argument("--samples", type=int, default=40, help="states rows per trip")
    ap.add_argument("--no-ingest", action="store_true", help="skip the ingest of 10 captures")
    ap.add_argument("--tmp", default=None, help="work folder (default: a new temporary one, removed after)")
    args = ap.parse_args()
    import pyarrow as pa
    import pyarrow.parquet as pq

    from tcdiag.fleet.store import FileSet, Store
    from tcdiag.fleet.synthetic import synthetic_store

    tmp = Path(args.tmp or tempfile.mkdtemp(prefix="tcdiag-fleet-scale-"))
    tmp.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    tc = [sys.executable, "-m", "tcdiag.cli", "fleet"]
    caps = None
    if not args.no_ingest:
        from tcdiag.fleet.demo import DAYS, FLEET, make_fleet

        caps = Path(make_fleet(tmp / "captures", workers=2, fleet=FLEET[:5], days=DAYS[:2])["captures"])
        print(f"captures: {len(list(caps.rglob('*.log.gz')))} demo captures to ingest ({sum(p.stat().st_size for p in caps.rglob('*.log.gz')) / 1e6:.1f} MB)")
    results = {}
    try:
        for n in args.sizes:
            buses = max(1, n // args.days)
            root = tmp / f"store-{n}"
            shutil.rmtree(root, ignore_errors=True)
            t, info = timed(lambda: synthetic_store(root, buses=buses, days=args.days, districts=args.districts, samples=args.samples))
            nfiles = sum(len(FileSet(d)) for d in [root / "trips"] + Store(root).states_partitions())
            print(f"\n== {info['trips']:,} trips ({buses} buses x {args.days} days, {args.districts} districts): synthesized in {t:.1f} s, "
                  f"{len(FileSet(root / 'trips'))} trips files, {nfiles} files in all")
            r = {"trips": info["trips"]}
            r["status"] = run(tc + ["status", str(root)], env)
            r["report"] = run(tc + ["report", str(root), "-o", str(tmp / f"report-{n}")], env)
            r["report_district"] = run(tc + ["report", str(root), "--district", "lincoln", "-o", str(tmp / f"report-{n}-lincoln")], env)
            for k in ("status", "report", "report_district"):
                x = r[k]
                print(f"  fleet {k.replace('_', ' --'):18s} {x['wall']:6.2f} s wall, {x['cpu']:6.2f} s CPU, peak RSS {x['rss_mb']:6.0f} MB"
                      f"   (goal <= {GOALS[k]:g} s, <= 1024 MB)")
            store = Store(root)
            r["read_tcdiag"], _ = timed(lambda: store.trips())
            r["read_pyarrow"], _ = timed(lambda: pq.read_table(root / "trips"))
            import pandas as pd

            r["read_pandas"], _ = timed(lambda: pd.read_parquet(root / "trips"))
            print(f"  trips read in-process: tcdiag {r['read_tcdiag']:.2f} s, pyarrow.parquet {r['read_pyarrow']:.2f} s, "
                  f"pandas {r['read_pandas']:.2f} s")
            if caps is not None:
                e1 = run(tc + ["ingest", str(caps), "--store", str(tmp / f"empty-{n}-1"), "--workers", "2", "--json"], env)
                big = run(tc + ["ingest", str(caps), "--store", str(root), "--workers", "2", "--json"], env)
                e2 = run(tc + ["ingest", str(caps), "--store", str(tmp / f"empty-{n}-2"), "--workers", "2", "--json"], env)
                sb = json.loads(big["out"])
                assert sb["done"] == 10, sb["failures"]
                empty = (e1["wall"] + e2["wall"]) / 2
                r["ingest_ratio"] = big["wall"] / empty
                r["ingest_big"], r["ingest_empty"] = big["wall"], empty
                print(f"  ingest 10 captures: into this store {big['wall']:.1f} s (compaction {sb['compaction']['seconds']:.2f} s), "
                      f"into an empty one {e1['wall']:.1f} / {e2['wall']:.1f} s: {r['ingest_ratio']:.2f}x (goal <= 1.5x); "
                      f"peak RSS {big['rss_mb']:.0f} MB")
                shutil.rmtree(tmp / f"empty-{n}-1", ignore_errors=True)
                shutil.rmtree(tmp / f"empty-{n}-2", ignore_errors=True)
            results[n] = r
            if n == min(args.sizes):
                # the baseline: the same trips one file per capture, as before compaction
                base = tmp / f"parts-{n}"
                shutil.rmtree(base, ignore_errors=True)
                synthetic_store(base, buses=buses, days=args.days, districts=args.districts, samples=args.samples, layout="parts")
                files = sorted((base / "trips").glob("*.parquet"))
                t_old, _ = timed(lambda: pa.concat_tables([pq.read_table(f) for f in files]))
                t_new, _ = timed(lambda: store.trips())
                bs = run(tc + ["status", str(base)], env)
                br = run(tc + ["report", str(base), "-o", str(tmp / f"report-parts-{n}")], env)
                print(f"  baseline, one file per capture ({len(files):,} trips files): trips read file by file {t_old:.2f} s "
                      f"-> compacted {t_new:.3f} s ({t_old / max(t_new, 1e-9):.0f}x); status {bs['wall']:.2f} s -> "
                      f"{r['status']['wall']:.2f} s; report {br['wall']:.2f} s -> {r['report']['wall']:.2f} s")
                shutil.rmtree(base, ignore_errors=True)
        if len(results) > 1:
            a, b = min(results), max(results)
            print(f"\n== growth {results[a]['trips']:,} -> {results[b]['trips']:,} trips ({results[b]['trips'] / results[a]['trips']:.0f}x):")
            for k in ("status", "report", "report_district"):
                print(f"  fleet {k.replace('_', ' --'):18s} {results[a][k]['wall']:6.2f} s -> {results[b][k]['wall']:6.2f} s "
                      f"({results[b][k]['wall'] / results[a][k]['wall']:.1f}x), RSS {results[a][k]['rss_mb']:.0f} -> "
                      f"{results[b][k]['rss_mb']:.0f} MB")
            print(f"  trips read (tcdiag) {results[a]['read_tcdiag']:.3f} s -> {results[b]['read_tcdiag']:.3f} s")
            if "ingest_ratio" in results[a]:
                print(f"  ingest of 10 captures vs an empty store: {results[a]['ingest_ratio']:.2f}x -> {results[b]['ingest_ratio']:.2f}x")
    finally:
        if not args.tmp:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
