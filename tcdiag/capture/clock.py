"""A capture's clock, repaired without dropping a frame.

Real loggers write timestamps that are wrong in three ways; each is told apart from the others and
handled, and every frame is kept:

* **a bad timestamp** — one frame (up to :data:`MAX_OUTLIER` in a row) far from both neighbours,
  which agree with each other (a corrupted field, a one-off RTC glitch): the frame is re-timed
  between its neighbours;
* **lines out of order** — backward steps up to :data:`JUMP_S` (two channels merged, a logger's
  buffers flushed late) or whole blocks of lines in the wrong order (files concatenated out of
  order) that, sorted, join into one continuous stretch: sorted by time;
* **a clock step back** — a backward step beyond :data:`JUMP_S` after which the blocks, sorted, do
  not join up (the clock reset: RTC lost, GPS sync): file order is trusted, the capture is split
  into segments at each step and every later segment is re-based to follow the one before it
  (sorting would interleave two different stretches of the drive, or open a false gap). A forward
  jump is a gap in the capture and is kept (and reported).

:func:`repair` returns the new timestamps, the frame order, and a report that `info` prints and the
analysis turns into a note.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import CaptureFormatError, option  # typed, and a ValueError

JUMP_S = 5.0         # a step beyond this (either way) is a jump: an outlier, a gap or a clock step
MAX_OUTLIER = 3      # at most this many frames in a row form an isolated bad timestamp


def _blocks(t, thr):
    d = np.diff(t)
    cut = np.flatnonzero(np.abs(d) > thr)
    starts = np.r_[0, cut + 1]
    ends = np.r_[cut + 1, t.size]
    return starts, ends


def _fix_outliers(t):
    """Re-time isolated runs of <= MAX_OUTLIER frames that jump away from neighbours that agree."""
    n = t.size
    starts, ends = _blocks(t, JUMP_S)
    bad = np.zeros(n, bool)
    at_end = []
    for k in range(starts.size):
        s, e = starts[k], ends[k]
        if e - s > MAX_OUTLIER or n <= 4 * MAX_OUTLIER:
            continue
        prev_t = t[s - 1] if s > 0 else None
        next_t = t[e] if e < n else None
        if prev_t is not None and next_t is not None:
            if abs(next_t - prev_t) <= JUMP_S:  # the neighbours agree; this run does not
                bad[s:e] = True
        elif prev_t is not None or next_t is not None:  # a run at either end of the capture
            at_end.append((s, e))
    for s, e in at_end:  # judged by its one neighbour, if that one is not a bad timestamp itself
        if not bad[s - 1 if s > 0 else e]:
            bad[s:e] = True
    if not bad.any():
        return t, np.zeros(0, np.int64)
    idx = np.arange(n)
    good = ~bad
    t = t.copy()
    t[bad] = np.interp(idx[bad], idx[good], t[good])
    return t, np.flatnonzero(bad)


def in_order(t: np.ndarray, block: int = 1 << 16) -> bool:
    """True for the usual clock: every timestamp finite, none before the one ahead of it, no step
    beyond :data:`JUMP_S`. Checked block by block (each block's differences stay in the cache; an
    hour of 4M frames: no 32 MB temporaries) and stopped at the first block that fails."""
    t = np.asarray(t, float)
    for i in range(0, t.size - 1, block):
        d = np.diff(t[i: i + block + 1])
        if not (d.min() >= 0 and d.max() <= JUMP_S):  # NaN fails both
            return False
    return bool(t.size != 1 or np.isfinite(t[0]))


def clean_report() -> dict:
    """The report of a clock :func:`repair` left as it was."""
    return {"retimed": 0, "retimed_at": [], "sorted": 0, "reordered_blocks": 0, "segments": 1, "steps_back": [],
            "gaps": [], "n_gaps": 0}


def repair(t: np.ndarray):
    """Timestamps in file order -> (new timestamps, order, report). ``t_new[order]`` is sorted."""
    t = np.asarray(t, float)
    rep = {"retimed": 0, "retimed_at": [], "sorted": 0, "reordered_blocks": 0, "segments": 1, "steps_back": [],
           "gaps": []}
    n = t.size
    if n < 2 or not np.isfinite(t).all():
        return t, np.arange(n), rep
    if in_order(t):  # the usual clock: nothing to do
        return t, np.arange(n), clean_report()
    t, bad = _fix_outliers(t)
    if bad.size:
        rep["retimed"] = int(bad.size)
        rep["retimed_at"] = [int(i) for i in bad[:5]]
    d = np.diff(t)
    if np.any(d < -JUMP_S):
        starts, ends = _blocks(t, JUMP_S)
        lo = np.array([t[s:e].min() for s, e in zip(starts, ends)])
        hi = np.array([t[s:e].max() for s, e in zip(starts, ends)])
        o = np.argsort(lo, kind="stable")
        contiguous = bool(np.all(np.abs(lo[o][1:] - hi[o][:-1]) <= JUMP_S))
        if contiguous:  # blocks of one continuous stretch, written out of order: sort them
            rep["reordered_blocks"] = int(starts.size)
        else:  # the clock stepped back: file order is the truth, re-base what repeats covered time
            t = t.copy()
            dt = float(np.median(np.diff(t[: min(n, 10000)]).clip(0))) if n > 2 else 0.0
            covered_hi = hi[0]
            for k in range(1, starts.size):
                s, e = starts[k], ends[k]
                if t[s] < t[s - 1] - JUMP_S:
                    off = t[s - 1] + max(dt, 1e-6) - lo[k]
                    t[s:e] += off
                    rep["steps_back"].append({"frame": int(s), "seconds": float(-off)})
                    rep["segments"] += 1
                covered_hi = max(covered_hi, t[s:e].max())
    order = np.argsort(t, kind="stable")
    moved = int(np.count_nonzero(order != np.arange(n)))
    rep["sorted"] = moved
    ts = t[order]
    gj = np.flatnonzero(np.diff(ts) > JUMP_S)
    rep["gaps"] = [{"frame": int(order[i + 1]), "seconds": float(ts[i + 1] - ts[i])} for i in gj[:20]]
    rep["n_gaps"] = int(gj.size)
    return t, order, rep


def changed(rep: dict) -> bool:
    """True when the clock repair moved, re-timed or re-based any frame."""
    return bool(rep.get("retimed") or rep.get("sorted") or rep.get("segments", 1) > 1)


def describe(rep: dict, n_frames: int | None = None) -> str:
    """One line for `info` and the analysis notes."""
    parts = []
    if rep.get("retimed"):
        parts.append(f"{rep['retimed']} frame(s) with a bad timestamp re-timed between their neighbours")
    if rep.get("segments", 1) > 1:
        st = rep["steps_back"]
        by = ", ".join("%.1f s" % -x["seconds"] for x in st[:3])
        parts.append(f"clock stepped back {len(st)} time(s) (by {by}): "
                     f"{rep['segments']} segments, each later one re-based to follow the one before")
    if rep.get("reordered_blocks"):
        parts.append(f"{rep['reordered_blocks']} blocks of lines out of order, sorted")
    if rep.get("sorted") and not rep.get("reordered_blocks") and rep.get("segments", 1) == 1:
        parts.append(f"{rep['sorted']} frames slightly out of order, sorted")
    if rep.get("n_gaps"):
        g = rep["gaps"]
        parts.append(f"{rep['n_gaps']} gap(s) longer than {JUMP_S:g} s (largest {max(x['seconds'] for x in g):.1f} s)")
    if not parts:
        return ""
    share = ""
    if n_frames and rep.get("sorted"):
        share = f" [{100 * rep['sorted'] / n_frames:.1f} % of frames moved]"
    return "clock: " + "; ".join(parts) + share + "; no frame dropped"


# -- can the clock give a time axis? ---------------------------------------------------------

MAX_FRAMES_PER_S = 40_000  # per channel: CAN at 1 Mbit/s carries at most ~21,000 frames/s (CAN FD's arbitration ~33,000)
MIN_DISTINCT = 0.01  # a clock that ticks for fewer than 1 in 100 frames has no usable resolution
MAX_GRID_CELLS = 250_000_000  # a wide table of more cells (2 GB of float64) is refused, not attempted


def time_axis_problem(t, n_channels: int = 1, distinct: bool = True) -> str | None:
    """Why these (repaired, in order) timestamps cannot serve as a time axis, or None: O(1) unless
    ``distinct``.

    Every frame at one timestamp (a logger without a clock: ``(0.000000)`` throughout, candump's
    screen output without ``-t``), more frames per second than the bus can carry, or (with
    ``distinct``, O(n)) a clock that ticks for fewer than one frame in a hundred."""
    t = np.asarray(t, float)
    n = t.size
    if n < 2:
        return None
    t0, t1 = float(t[0]), float(t[-1])  # in order: every reader's clock repair sorts
    span = t1 - t0
    if not np.isfinite(span) or span <= 0:
        return (f"all {n:,} frames carry the same timestamp ({t0:.6f}): the capture's clock gives no time axis "
                "(record with timestamps: candump -l, or candump -ta for screen output)")
    rate = n / span
    cap = MAX_FRAMES_PER_S * max(int(n_channels), 1)
    if n >= 1000 and rate > cap:
        return (f"{n:,} frames in {span:.6g} s is {rate:,.0f} frames/s, more than {max(int(n_channels), 1)} CAN channel(s) "
                f"can carry (about {MAX_FRAMES_PER_S:,} per channel): the capture's clock gives no time axis")
    if distinct and n >= 1000:
        ticks = int(np.count_nonzero(np.diff(t))) + 1
        if ticks < MIN_DISTINCT * n:
            return (f"only {ticks:,} distinct timestamps among {n:,} frames (one tick per {n / ticks:,.0f} frames, "
                    f"about every {span / max(ticks - 1, 1):.3g} s): the capture's clock is too coarse for a time axis")
    return None


def check_grid(t0: float, t1: float, rate_hz: float, columns: int = 1) -> None:
    """Raise (a :class:`~tcdiag.errors.CaptureFormatError`, a ValueError) unless a grid of
    ``rate_hz`` over [t0, t1] with ``columns`` columns is sane."""
    if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
        raise CaptureFormatError(f"rate {rate_hz!r} Hz: give a rate above 0 Hz (e.g. 10)")
    rows = (t1 - t0) * rate_hz + 1 if math.isfinite(t1 - t0) else float("inf")
    cells = rows * max(columns, 1)
    if cells > MAX_GRID_CELLS:
        raise CaptureFormatError(f"a table at {rate_hz:g} Hz over {t1 - t0:,.0f} s would have {rows:,.0f} rows x {columns} columns "
                         f"({cells:,.0f} values, more than {MAX_GRID_CELLS:,}): lower {option('rate_hz')}")
