"""capture -> frames -> signals -> Parquet (the `tcdiag decode` and `tcdiag info` jobs)."""

from __future__ import annotations

import hashlib
import os
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .. import __version__
from ..capture import Frames, detect_format, read_capture
from .dbc import load_dbcs
from .decoder import DecodedCapture, Decoder


def _sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


_HASHING: dict = {}  # (path, size, mtime) -> Future of the hash started by hash_in_background


def _stat_key(path):
    st = os.stat(path)
    return (str(Path(path).resolve()), st.st_size, st.st_mtime_ns)


def hash_in_background(path) -> None:
    """Start hashing a file on a thread (hashlib releases the GIL), for :func:`file_sha256` to
    collect: a 200 MB capture costs 0.19 s of hashing, hidden behind the decode that follows."""
    from concurrent.futures import ThreadPoolExecutor

    try:
        key = _stat_key(path)
    except OSError:
        return
    if key not in _HASHING:
        ex = ThreadPoolExecutor(1)
        _HASHING[key] = ex.submit(_sha256, path)
        ex.shutdown(wait=False)


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file's bytes (hex), as written into every output's metadata."""
    try:
        fut = _HASHING.pop(_stat_key(path), None)
    except OSError:
        fut = None
    return fut.result() if fut is not None else _sha256(path)


def _meta(path, dbcs, extra=None) -> dict:
    m = {
        "tcdiag_version": __version__,
        "capture": str(path),
        "capture_sha256": file_sha256(path),
        "dbc": json.dumps([{"name": n, "sha256": h} for n, h in dbcs.files]),
    }
    if extra:
        m.update({k: (v if isinstance(v, str) else json.dumps(v)) for k, v in extra.items()})
    return m


SIGNALS_PARQUET = dict(compression="zstd", use_dictionary=["signal", "message", "channel", "label"],
                       column_encoding={"timestamp_s": "BYTE_STREAM_SPLIT", "value": "BYTE_STREAM_SPLIT"},
                       write_statistics=["timestamp_s", "signal"])


def _with_meta(table: pa.Table, meta: dict) -> pa.Table:
    md = dict(table.schema.metadata or {})
    md.update({f"tcdiag.{k}".encode(): str(v).encode() for k, v in meta.items()})
    return table.replace_schema_metadata(md)


def decode_capture(path, dbc_paths=None, fmt=None, strict=False, source_filter=None, signal_map=None, for_writing=False):
    """Read and decode a capture. Returns (frames, decoded, dbcs). ``signal_map``: a TOML path or dict
    (canonical name -> DBC signal); J1939 signals reach their canonical names by SPN without one.
    ``for_writing``: the capture's hash for :func:`write_decoded` is computed while the frames decode."""
    dbcs = load_dbcs(dbc_paths, signal_map)
    frames = read_capture(path, fmt=fmt, strict=strict)
    if for_writing:
        hash_in_background(path)
    decoded = Decoder(dbcs, source_filter=source_filter).decode(frames)
    return frames, decoded, dbcs


def write_decoded(out_dir, path, frames: Frames, decoded: DecodedCapture, dbcs, rate_hz=10.0, staleness_s=None,
                  write_frames=False) -> dict:
    """Write signals.parquet (long), wide.parquet (fixed rate) and, with ``write_frames``,
    frames.parquet into ``out_dir``, each with provenance metadata; returns a summary with the
    paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta = _meta(path, dbcs, {"skipped": frames.skipped.as_dict(), "stats": decoded.stats})
    paths = {}
    lt = _with_meta(decoded.long_table(), meta)
    # encodings chosen by measurement (benchmarks/parquet_encodings.py: 4M-frame capture, 5.17M samples,
    # two runs): dictionary pages for the repeated strings, byte-stream-split for the two float columns
    # (their bytes grouped by position compress well and fast), zstd, statistics only where a reader
    # filters (time, signal): 0.27 s and 13.0 MB, against 0.47-0.51 s / 33 MB for pyarrow's defaults,
    # 0.36-0.51 s / 17.2 MB for zstd without the split and 0.32 s / 13.7 MB for lz4 with it.
    # The long table is written on a second thread while the wide table is built (Arrow's writer
    # releases the GIL).
    from concurrent.futures import ThreadPoolExecutor

    paths["signals"] = str(out / "signals.parquet")
    with ThreadPoolExecutor(1) as ex:
        job = ex.submit(pq.write_table, lt, out / "signals.parquet", **SIGNALS_PARQUET)
        wide = decoded.wide(rate_hz=rate_hz, staleness_s=staleness_s, as_frame=False)
        from .._arrow import num

        wt = pa.Table.from_arrays([num(np.asarray(v, float)) for v in wide.values()], names=list(wide))
        wt = _with_meta(wt, dict(meta, rate_hz=str(rate_hz), staleness_s="auto" if staleness_s is None else str(staleness_s)))
        pq.write_table(wt, out / "wide.parquet", compression="zstd", use_dictionary=False, write_statistics=["timestamp_s"],
                       column_encoding={c: "BYTE_STREAM_SPLIT" for c in wt.column_names})
        paths["wide"] = str(out / "wide.parquet")
        job.result()
    if write_frames:
        ft = _with_meta(frames.to_arrow(), meta)
        pq.write_table(ft, out / "frames.parquet", compression="zstd")
        paths["frames"] = str(out / "frames.parquet")
    return {"files": paths, "rows_long": lt.num_rows, "rows_wide": wt.num_rows, "signals": decoded.names()}


def capture_info(path, dbc_paths=None, fmt=None, strict=False, signal_map=None) -> dict:
    """Summary of a capture: duration, frames, ids with rates, bus load, errors, unknown ids, skips."""
    fmt = fmt or detect_format(path)
    frames = read_capture(path, fmt=fmt, strict=strict)
    dbcs = load_dbcs(dbc_paths, signal_map)
    dec = Decoder(dbcs)
    midx = dec.match(frames)
    n = len(frames)
    dur = float(frames.timestamp_s[-1] - frames.timestamp_s[0]) if n > 1 else 0.0
    ids = []
    if n:
        key = frames.arbitration_id.astype(np.int64) | (frames.is_extended.astype(np.int64) << 32) | (frames.channel.astype(np.int64) << 40)
        uk, first, inv, counts = np.unique(key, return_index=True, return_inverse=True, return_counts=True)
        # bits on the wire per frame (classic CAN without stuffing): 47 + 8·dlc standard, 67 + 8·dlc extended
        bits = np.where(frames.is_extended, 67, 47) + 8 * frames.dlc.astype(np.int64)
        bits_per_key = np.bincount(inv, weights=bits)
        for j, k in enumerate(uk):
            i = first[j]
            ext = bool(frames.is_extended[i])
            m = int(midx[i])
            ids.append({
                "id": f"0x{int(frames.arbitration_id[i]):08X}" if ext else f"0x{int(frames.arbitration_id[i]):03X}",
                "extended": ext, "channel": frames.channels[frames.channel[i]] if frames.channels else "",
                "frames": int(counts[j]), "rate_hz": float(counts[j] / dur) if dur > 0 else None,
                "message": dbcs.messages[m].name if m >= 0 else None,
                "bits": float(bits_per_key[j]),
            })
        ids.sort(key=lambda r: (r["channel"], -r["frames"]))
    load = {}
    for ch in frames.channels:
        bits = sum(r["bits"] for r in ids if r["channel"] == ch)
        # nominal bit rates: J1939 250 kbit/s; an 11-bit-only channel is taken as the 500 kbit/s hybrid bus
        any_ext = any(r["extended"] for r in ids if r["channel"] == ch)
        rate = 250_000 if any_ext else 500_000
        load[ch] = {"assumed_bitrate": rate, "bus_load_pct": (100.0 * bits / dur / rate) if dur > 0 else None}
    for r in ids:
        r.pop("bits")
    unknown = [r for r in ids if r["message"] is None]
    return {
        "capture": str(path), "format": fmt, "duration_s": dur, "frames": n,
        "start_s": float(frames.timestamp_s[0]) if n else None, "end_s": float(frames.timestamp_s[-1]) if n else None,
        "channels": list(frames.channels), "bus_load": load,
        "error_frames": int(frames.is_error.sum()), "remote_frames": int(frames.is_remote.sum()),
        "fd_frames": int(frames.is_fd.sum()),
        "ids": ids, "unknown_ids": [r["id"] for r in unknown], "unknown_frames": int(sum(r["frames"] for r in unknown)),
        "skipped": frames.skipped.as_dict(), "lines_read": frames.lines_read,
        "clock": dict(frames.clock, summary=_clock_line(frames)), "ended_early": frames.ended_early or None,
        "dbc": [n for n, _ in dbcs.files], "dbc_warnings": list(dbcs.warnings),
        "canonical_signals": dict(sorted(dbcs.mapping.items())),
    }


def _clock_line(frames) -> str:
    from ..capture.clock import describe

    return describe(frames.clock, len(frames)) if frames.clock else ""


# -- file -> wide table on several cores -------------------------------------------------------

from ..capture.candump import line_time_at, newline_after, read_candump_range  # noqa: E402  (the byte-range splitter is the reader's)

_DECODERS: dict = {}


def _decoder_for(dbc_paths) -> Decoder:
    """One Decoder per DBC set per process (loading DBCs with cantools costs tens of ms)."""
    key = tuple(str(p) for p in dbc_paths) if dbc_paths else ()
    if key not in _DECODERS:
        _DECODERS[key] = Decoder(load_dbcs(dbc_paths))
    return _DECODERS[key]


def _wide_worker(args):
    """Parse [back margin | own range | forward margin] in one pass (no concatenation of the big
    part), decode, resample the own time span. The margins are parsed alone as well, only to take
    their frames and skipped lines out of the counts."""
    from .._tuning import tune_malloc

    tune_malloc()  # a worker process of ours: the parser's temporaries reuse their memory
    path, dbc_paths, own, back, fwd, t_lo, t_hi, rate_hz, method = args
    lo = back[0] if back[1] > back[0] else own[0]
    hi = fwd[1] if fwd[1] > fwd[0] else own[1]
    fr = read_candump_range(path, lo, hi)
    n = len(fr)
    counts = dict(fr.skipped.counts)
    for a, b in (back, fwd):
        if b > a:
            m = read_candump_range(path, a, b)
            n -= len(m)
            for k, v in m.skipped.counts.items():
                counts[k] = counts.get(k, 0) - v
    dec = _decoder_for(dbc_paths).decode(fr)
    w = dec.wide(rate_hz=rate_hz, method=method, t_start=t_lo, t_end=t_hi)
    skipped = {"total": sum(v for v in counts.values() if v > 0), "counts": {k: v for k, v in counts.items() if v > 0}}
    return _ship(w), n, skipped


def _ship(w):
    """The worker's wide table for the parent: written to a file in /dev/shm (tmpfs: a memory copy,
    no pickling through the pool's pipe), or as plain arrays where there is no /dev/shm."""
    import os
    import tempfile

    cols = list(w.columns)
    if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK):
        fd, name = tempfile.mkstemp(prefix="tcdiag-wide-", dir="/dev/shm")
        try:
            with os.fdopen(fd, "wb") as f:
                for c in cols:
                    f.write(memoryview(np.ascontiguousarray(w[c].to_numpy(dtype=np.float64))))
        except OSError:
            os.unlink(name)
        else:
            return {"file": name, "columns": cols, "rows": len(w)}
    return {"arrays": {c: w[c].to_numpy() for c in cols}, "columns": cols, "rows": len(w)}


def _unship(r) -> dict:
    """The parent's side of :func:`_ship` (the caller removes the file)."""
    if "arrays" in r:
        return r["arrays"]
    block = np.fromfile(r["file"], dtype=np.float64).reshape(len(r["columns"]), r["rows"])
    return dict(zip(r["columns"], block))


_POOLS: dict = {}


def _pool(workers: int):
    """A process pool kept for the life of the process (forked on first use; workers stay warm)."""
    import atexit
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    if workers not in _POOLS:
        _POOLS[workers] = ProcessPoolExecutor(workers, mp_context=mp.get_context("fork"))
        atexit.register(_POOLS[workers].shutdown)
    return _POOLS[workers]


def read_wide(path, dbc_paths=None, rate_hz: float = 10.0, method: str = "zoh", workers: int | None = None,
              margin_s: float = 10.0):
    """File -> wide table, the file split across worker processes (candump -l logs, uncompressed).

    Each worker parses its byte range plus ``margin_s`` of data on either side (so zero-order hold
    and interpolation see the samples around its edges), decodes, and resamples only the grid
    points of its own time span; the spans are cut at the first timestamp of each range, so the
    pieces join into exactly the table one process computes. Returns (wide, frames, skipped).
    """
    import os

    from ..capture import detect_format

    size = Path(path).stat().st_size
    workers = workers or min(2, os.cpu_count() or 1)
    serial = workers <= 1 or size < (16 << 20) or detect_format(path) != "candump-log"
    if not serial:
        with open(path, "rb") as f:
            serial = f.read(2) in (b"\x1f\x8b", b"\xfd7")
    if serial:
        frames, decoded, _ = decode_capture(path, dbc_paths)
        return decoded.wide(rate_hz=rate_hz, method=method), len(frames), frames.skipped.as_dict()
    cuts = [0] + [newline_after(path, size * k // workers) for k in range(1, workers)] + [size]
    t_first = line_time_at(path, 0)
    t_last = line_time_at(path, max(size - 4096, 0))
    ts = [line_time_at(path, c) for c in cuts[1:-1]]
    if None in ts or t_first is None or t_last is None or t_last <= t_first or any(b <= a for a, b in zip([t_first] + ts, ts + [t_last])):
        frames, decoded, _ = decode_capture(path, dbc_paths)
        return decoded.wide(rate_hz=rate_hz, method=method), len(frames), frames.skipped.as_dict()
    bps = size / (t_last - t_first)
    margin = int(bps * margin_s) + (1 << 16)
    jobs = []
    for k in range(workers):
        lo, hi = cuts[k], cuts[k + 1]
        back = (newline_after(path, max(lo - margin, 0)) if lo - margin > 0 else 0, lo) if k > 0 else (0, 0)
        fwd = (hi, newline_after(path, min(hi + margin, size)) if hi + margin < size else size) if k < workers - 1 else (0, 0)
        t_lo = ts[k - 1] if k > 0 else None
        t_hi = ts[k] - 1e-9 if k < workers - 1 else None
        jobs.append((str(path), dbc_paths, (lo, hi), back, fwd, t_lo, t_hi, rate_hz, method))
    ex = _pool(workers)
    futures = [ex.submit(_wide_worker, j) for j in jobs]
    try:
        res = [f.result() for f in futures]
        parts = [_unship(r[0]) for r in res]
    finally:  # nothing left in /dev/shm, even when one worker failed after another had shipped
        from concurrent.futures import wait

        wait(futures)
        for f in futures:
            if not f.cancelled() and f.exception() is None and "file" in f.result()[0]:
                Path(f.result()[0]["file"]).unlink(missing_ok=True)
    import pandas as pd

    cols: list = []
    for part in parts:
        cols += [c for c in part if c not in cols]
    lens = [len(part["timestamp_s"]) for part in parts]
    wide = pd.DataFrame({c: np.concatenate([part[c] if c in part else np.full(k, np.nan) for part, k in zip(parts, lens)])
                         for c in cols})
    skipped = {"total": sum(r[2]["total"] for r in res), "counts": {}, "first_lines": {}}
    for r in res:
        for k, v in r[2]["counts"].items():
            skipped["counts"][k] = skipped["counts"].get(k, 0) + v
    return wide, sum(r[1] for r in res), skipped
