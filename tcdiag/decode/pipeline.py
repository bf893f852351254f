"""capture -> frames -> signals, in one process or split across several (the files they are
written to: :mod:`tcdiag.jobs.decode`)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..capture import read_capture
from ..units import KM_PER_MILE
from .dbc import load_dbcs
from .decoder import Decoder

if TYPE_CHECKING:
    import pandas as pd


def decode_capture(path, dbc_paths=None, fmt=None, strict=False, source_filter=None, signal_map=None):
    """Read and decode a capture. Returns (frames, decoded, dbcs). ``signal_map``: a TOML path or dict
    (canonical name -> DBC signal); J1939 signals reach their canonical names by SPN without one."""
    dbcs = load_dbcs(dbc_paths, signal_map)
    frames = read_capture(path, fmt=fmt, strict=strict)
    decoded = Decoder(dbcs, source_filter=source_filter).decode(frames)
    return frames, decoded, dbcs


def cycle_from_capture(path, dbc_paths=None, rate_hz: float = 1.0) -> pd.DataFrame:
    """The vehicle speed of a decoded capture as a cycle (``time_s`` from 0, ``speed_mph``).

    Gaps in the logged speed are held over (a drive cycle cannot have holes); a capture without
    CCVS1 vehicle speed raises ValueError. (``tcdiag simulate --trace``.)
    """
    import pandas as pd

    _, dec, _ = decode_capture(path, dbc_paths)
    if "vehicle_speed_kph" not in dec.signals or not np.isfinite(dec.signals["vehicle_speed_kph"].value).any():
        raise ValueError(f"{path}: no vehicle speed (CCVS1 vehicle_speed_kph) in the capture to drive the simulation with")
    w = dec.wide(rate_hz=rate_hz, signals=["vehicle_speed_kph"], method="linear")
    v = w["vehicle_speed_kph"].ffill().bfill().fillna(0.0).to_numpy() / KM_PER_MILE
    t = w["timestamp_s"].to_numpy()
    return pd.DataFrame({"time_s": t - t[0], "speed_mph": np.maximum(v, 0.0)})


from .._procs import discard, fork_pool, ship, unship  # noqa: E402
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
    return ship({c: w[c].to_numpy(dtype=np.float64) for c in w.columns}), n, skipped


def read_wide(path, dbc_paths=None, rate_hz: float = 10.0, method: str = "zoh", workers: int | None = None,
              margin_s: float = 10.0):
    """File -> wide table, the file split across worker processes (candump -l logs, uncompressed).

    Each worker parses its byte range plus ``margin_s`` of data on either side (so zero-order hold
    and interpolation see the samples around its edges), decodes, and resamples only the grid
    points of its own time span; the spans are cut at the first timestamp of each range, so the
    pieces join into exactly the table one process computes. Returns (wide, frames, skipped).
    """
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
    ex = fork_pool(workers)
    futures = [ex.submit(_wide_worker, j) for j in jobs]
    try:
        res = [f.result() for f in futures]
        parts = [unship(r[0]) for r in res]
    finally:  # nothing left in /dev/shm, even when one worker failed after another had shipped
        from concurrent.futures import wait

        wait(futures)
        for f in futures:
            if not f.cancelled() and f.exception() is None:
                discard(f.result()[0])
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
