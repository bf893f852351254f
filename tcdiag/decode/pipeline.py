"""capture -> frames -> signals -> Parquet (the `tcdiag decode` and `tcdiag info` jobs)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .. import __version__
from ..capture import Frames, detect_format, read_capture
from .dbc import load_dbcs
from .decoder import DecodedCapture, Decoder


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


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


def _with_meta(table: pa.Table, meta: dict) -> pa.Table:
    md = dict(table.schema.metadata or {})
    md.update({f"tcdiag.{k}".encode(): str(v).encode() for k, v in meta.items()})
    return table.replace_schema_metadata(md)


def decode_capture(path, dbc_paths=None, fmt=None, strict=False, source_filter=None):
    """Read and decode a capture. Returns (frames, decoded, dbcs)."""
    dbcs = load_dbcs(dbc_paths)
    frames = read_capture(path, fmt=fmt, strict=strict)
    decoded = Decoder(dbcs, source_filter=source_filter).decode(frames)
    return frames, decoded, dbcs


def write_decoded(out_dir, path, frames: Frames, decoded: DecodedCapture, dbcs, rate_hz=10.0, staleness_s=None,
                  write_frames=False) -> dict:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta = _meta(path, dbcs, {"skipped": frames.skipped.as_dict(), "stats": decoded.stats})
    paths = {}
    lt = _with_meta(decoded.long_table(), meta)
    pq.write_table(lt, out / "signals.parquet", compression="zstd")
    paths["signals"] = str(out / "signals.parquet")
    wide = decoded.wide(rate_hz=rate_hz, staleness_s=staleness_s)
    wt = pa.Table.from_pandas(wide, preserve_index=False)
    wt = _with_meta(wt, dict(meta, rate_hz=str(rate_hz), staleness_s="auto" if staleness_s is None else str(staleness_s)))
    pq.write_table(wt, out / "wide.parquet", compression="zstd")
    paths["wide"] = str(out / "wide.parquet")
    if write_frames:
        ft = _with_meta(frames.to_arrow(), meta)
        pq.write_table(ft, out / "frames.parquet", compression="zstd")
        paths["frames"] = str(out / "frames.parquet")
    return {"files": paths, "rows_long": lt.num_rows, "rows_wide": wt.num_rows, "signals": decoded.names()}


def capture_info(path, dbc_paths=None, fmt=None, strict=False) -> dict:
    """Summary of a capture: duration, frames, ids with rates, bus load, errors, unknown ids, skips."""
    fmt = fmt or detect_format(path)
    frames = read_capture(path, fmt=fmt, strict=strict)
    dbcs = load_dbcs(dbc_paths)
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
        "dbc": [n for n, _ in dbcs.files],
    }
