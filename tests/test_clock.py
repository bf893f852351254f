"""The clock repair (tcdiag.capture.clock) against a reference written plainly, on random clocks.

The reference below is the module's documented rule spelled out frame by frame in plain Python
(lists and loops, no numpy): split the clock where a step is beyond JUMP_S either way; a run of at
most MAX_OUTLIER frames whose neighbours agree (or that sits at either end) is re-timed on the line
between its good neighbours; then, if the clock still steps back beyond JUMP_S, either the blocks
sorted by their first time join into one stretch (they are sorted) or the clock stepped back and
every later segment is re-based to start one median step after the frame before it. The random
clocks mix ordinary steps with the cases the rule tells apart — steps exactly at JUMP_S either way,
runs of 1 to MAX_OUTLIER + 2 bad timestamps, clock steps back, forward gaps, blocks out of order —
and the properties the docs promise (no frame dropped, the order sorts, re-timed frames lie between
their neighbours, re-based segments follow each other) are checked on hand-built clocks too.
"""

from __future__ import annotations

import math
import statistics

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from tcdiag.capture import clock
from tcdiag.capture.clock import repair

JUMP = 5.0  # the documented constants (docs and the module doc): a step beyond 5 s is a jump,
RUN = 3     # at most 3 frames in a row form a bad timestamp


def test_the_documented_constants():
    assert clock.JUMP_S == JUMP and clock.MAX_OUTLIER == RUN


def _split(t):
    """(start, end) of the stretches between steps beyond JUMP either way."""
    out, s = [], 0
    for i in range(1, len(t)):
        if abs(t[i] - t[i - 1]) > JUMP:
            out.append((s, i))
            s = i
    out.append((s, len(t)))
    return out


def reference(times):
    """The clock repair, frame by frame: (new times, order, report)."""
    t = [float(x) for x in times]
    n = len(t)
    rep = {"retimed": 0, "retimed_at": [], "sorted": 0, "reordered_blocks": 0, "segments": 1, "steps_back": [], "gaps": []}
    if n < 2 or not all(math.isfinite(x) for x in t):
        return t, list(range(n)), rep
    if all(0.0 <= t[i + 1] - t[i] <= JUMP for i in range(n - 1)):
        return t, list(range(n)), dict(rep, n_gaps=0)
    # 1. isolated bad timestamps (only in a capture of more than 4 runs' worth of frames)
    bad = [False] * n
    if n > 4 * RUN:
        runs = [(s, e) for s, e in _split(t) if e - s <= RUN]
        for s, e in runs:
            if s > 0 and e < n and abs(t[e] - t[s - 1]) <= JUMP:  # the neighbours agree with each other
                bad[s:e] = [True] * (e - s)
        for s, e in runs:  # at one end of the capture: one neighbour to go by, if it is good itself
            if (s == 0) != (e == n) and not bad[e if s == 0 else s - 1]:
                bad[s:e] = [True] * (e - s)
    if any(bad):
        good = [i for i in range(n) if not bad[i]]
        new = list(t)
        for i in range(n):
            if not bad[i]:
                continue
            left = max((g for g in good if g < i), default=None)
            right = min((g for g in good if g > i), default=None)
            if left is None:
                new[i] = t[right]
            elif right is None:
                new[i] = t[left]
            else:
                new[i] = (t[right] - t[left]) / (right - left) * (i - left) + t[left]
        t = new
        where = [i for i in range(n) if bad[i]]
        rep["retimed"], rep["retimed_at"] = len(where), where[:5]
    # 2. steps back beyond JUMP: blocks out of order, or the clock stepped back
    if any(t[i + 1] - t[i] < -JUMP for i in range(n - 1)):
        blocks = _split(t)
        lo = [min(t[s:e]) for s, e in blocks]
        hi = [max(t[s:e]) for s, e in blocks]
        by_lo = sorted(range(len(blocks)), key=lambda k: lo[k])
        if all(abs(lo[by_lo[k + 1]] - hi[by_lo[k]]) <= JUMP for k in range(len(blocks) - 1)):
            rep["reordered_blocks"] = len(blocks)
        else:
            first = t[: min(n, 10000)]
            step = statistics.median([max(first[i + 1] - first[i], 0.0) for i in range(len(first) - 1)]) if n > 2 else 0.0
            step = max(step, 1e-6)
            for k in range(1, len(blocks)):
                s, e = blocks[k]
                if t[s] < t[s - 1] - JUMP:  # this segment starts before the (re-based) frame ahead of it
                    off = t[s - 1] + step - lo[k]
                    for i in range(s, e):
                        t[i] += off
                    rep["steps_back"].append({"frame": s, "seconds": -off})
                    rep["segments"] += 1
    order = sorted(range(n), key=lambda i: t[i])
    rep["sorted"] = sum(1 for i, j in enumerate(order) if i != j)
    ts = [t[i] for i in order]
    gaps = [{"frame": order[i + 1], "seconds": ts[i + 1] - ts[i]} for i in range(n - 1) if ts[i + 1] - ts[i] > JUMP]
    rep["gaps"], rep["n_gaps"] = gaps[:20], len(gaps)
    return t, order, rep


def _same(got, want):
    t, order, rep = got
    t_r, order_r, rep_r = want
    np.testing.assert_allclose(t, t_r, rtol=0, atol=1e-6)
    assert list(order) == order_r
    for k in ("retimed", "retimed_at", "sorted", "reordered_blocks", "segments"):
        assert rep[k] == rep_r[k], k
    assert rep.get("n_gaps") == rep_r.get("n_gaps")
    for k in ("steps_back", "gaps"):
        assert [x["frame"] for x in rep[k]] == [x["frame"] for x in rep_r[k]], k
        np.testing.assert_allclose([x["seconds"] for x in rep[k]], [x["seconds"] for x in rep_r[k]], rtol=0, atol=1e-6)


# -- random clocks ------------------------------------------------------------------------------
EDGES = [JUMP, -JUMP, JUMP + 1e-6, -JUMP - 1e-6, 6.0, -6.0, 100.0, -100.0, 3600.0, -3600.0]


@st.composite
def clocks(draw):
    """A logger's clock: ordinary steps, the edge steps, bad-timestamp runs, blocks out of order."""
    t0 = draw(st.sampled_from([0.0, 1000.0, 1.7e9]))
    dt = draw(st.sampled_from([0.001, 0.01, 0.1, 1.0]))
    ordinary = st.floats(0.0, 2.0 * dt, allow_nan=False)
    steps = draw(st.lists(st.one_of(ordinary, ordinary, ordinary, st.sampled_from(EDGES + [-dt, 0.0]),
                                    st.floats(-4000.0, 4000.0)), min_size=1, max_size=90))
    t = t0 + np.concatenate([[0.0], np.cumsum(steps)])
    for _ in range(draw(st.integers(0, 3))):  # runs of bad timestamps
        k = draw(st.integers(1, RUN + 2))
        at = draw(st.integers(0, max(t.size - k, 0)))
        t[at: at + k] += draw(st.sampled_from([JUMP, -JUMP, 5.5, -5.5, 1e3, -1e3, 1e6, -1e6, 7 * 86400.0]))
    if draw(st.booleans()) and t.size > 3:  # blocks in the wrong order
        cuts = sorted(set(draw(st.lists(st.integers(1, t.size - 1), min_size=1, max_size=3))))
        parts = np.split(t, cuts)
        perm = draw(st.permutations(range(len(parts))))
        t = np.concatenate([parts[i] for i in perm])
    return t


SMALL = st.lists(st.integers(0, 30).map(float), min_size=0, max_size=40)  # ties and steps of exactly 5 s


@settings(max_examples=400, deadline=None)
@given(st.one_of(clocks(), SMALL.map(np.array)))
# edge cases: a capture of exactly 4 runs (12 frames) and one longer, each with a bad timestamp; a run
# of exactly 3 and of 4; a step of exactly 5 s back beside a real step back; a re-based segment whose
# first frame is not its earliest; the same bad run at the start and at the end; three copies of one
# stretch (a clock reset twice)
@example(np.arange(12.0) + np.r_[np.zeros(6), 100.0, np.zeros(5)])
@example(np.arange(13.0) + np.r_[np.zeros(6), 100.0, np.zeros(6)])
@example(np.r_[np.arange(30.0)] + np.r_[np.zeros(10), [50.0] * 3, np.zeros(17)])
@example(np.r_[np.arange(30.0)] + np.r_[np.zeros(10), [50.0] * 4, np.zeros(16)])
@example(np.r_[np.arange(0, 3, 0.1), np.arange(1000, 1003, 0.1) - 5.0 - 997.0, np.arange(0, 3, 0.1) - 20.0])
@example(np.r_[np.arange(0, 10, 0.5), [100.0, 99.0, 100.5, 101.0], np.arange(50, 60, 0.5)])
@example(np.r_[np.arange(100, 120, 0.1), [50.1, 50.0], np.arange(50.2, 60, 0.1)])
@example(np.r_[[500.0, 500.1], np.arange(0, 4, 0.1)])
@example(np.r_[np.arange(0, 4, 0.1), [500.0, 500.1]])
@example(np.r_[np.arange(0, 20, 0.1), np.arange(0, 20, 0.1), np.arange(0, 20, 0.1)])
@example(np.r_[np.arange(19.0, 29.0), np.arange(0.0, 15.0)])  # blocks that join exactly JUMP_S apart
def test_repair_equals_the_plain_reference(t):
    _same(repair(t), reference(t))


@settings(max_examples=200, deadline=None)
@given(st.one_of(clocks(), SMALL.map(np.array)))
def test_no_frame_is_dropped_and_the_order_sorts(t):
    t_new, order, rep = repair(t)
    assert len(t_new) == len(t) and sorted(order.tolist()) == list(range(len(t)))
    assert np.all(np.diff(t_new[order]) >= 0)
    assert rep["sorted"] == int(np.count_nonzero(order != np.arange(len(t))))


# -- the documented cases, built by hand ---------------------------------------------------------
@pytest.mark.parametrize("k", [1, 2, 3])
@pytest.mark.parametrize("at", [0, 40, 97])
def test_a_run_of_up_to_three_bad_timestamps_is_retimed_between_its_neighbours(k, at):
    good = 1000.0 + 0.1 * np.arange(100)
    t = good.copy()
    at = min(at, 100 - k)
    t[at: at + k] += 86400.0 * 7  # a week ahead
    t_new, order, rep = repair(t)
    assert rep["retimed"] == k and rep["retimed_at"] == list(range(at, at + k))
    keep = np.ones(100, bool)
    keep[at: at + k] = False
    np.testing.assert_array_equal(t_new[keep], good[keep])  # the good frames are not touched
    lo = good[at - 1] if at > 0 else good[at + k]
    hi = good[at + k] if at + k < 100 else good[at - 1]
    assert np.all((t_new[~keep] >= lo) & (t_new[~keep] <= hi))
    if 0 < at and at + k < 100:  # between two neighbours: on the line between them, evenly spaced
        np.testing.assert_allclose(t_new[~keep], good[~keep], atol=1e-9)
    assert order.tolist() == list(range(100)) and rep["segments"] == 1


@pytest.mark.parametrize("gap, retimed", [(JUMP, 1), (JUMP + 0.5, 0)])
def test_neighbours_exactly_jump_apart_still_agree(gap, retimed):
    """The rule's boundary, by hand (random clocks reach it only by chance): a frame a week ahead
    between neighbours exactly JUMP_S apart is a bad timestamp, re-timed between them; neighbours
    further apart do not agree, and the frame is a stretch of its own."""
    t = np.concatenate([1000.0 + 0.5 * np.arange(20), [1000.0 + 86400.0 * 7], 1009.5 + gap + 0.5 * np.arange(20)])
    assert t[21] - t[19] == gap  # exactly: the neighbours of the bad frame
    t_new, _, rep = repair(t)
    assert rep["retimed"] == retimed, rep
    if retimed:
        assert rep["retimed_at"] == [20] and t[19] <= t_new[20] <= t[21]


def test_a_run_of_four_is_no_bad_timestamp():
    t = 1000.0 + 0.1 * np.arange(100)
    t[40:44] -= 3600.0  # four frames an hour back: a stretch of its own, not re-timed
    _, _, rep = repair(t)
    assert rep["retimed"] == 0


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.integers(RUN + 1, 60), st.floats(5.5, 7200.0)), min_size=1, max_size=4), st.sampled_from([0.01, 0.1]))
def test_each_segment_after_a_step_back_follows_the_one_before(segs, dt):
    """The clock steps back by more than it ran since: every later segment starts one step (the
    median) after the previous segment's last frame, its own spacing unchanged."""
    parts = [np.arange(50) * dt + 5000.0]
    for length, back in segs:  # each segment starts `back` seconds before every frame written so far
        parts.append(min(p[0] for p in parts) - back - length * dt + np.arange(length) * dt)
    t = np.concatenate(parts)
    t_new, order, rep = repair(t)
    assert rep["segments"] == len(parts) and rep["retimed"] == 0
    starts = np.cumsum([p.size for p in parts])[:-1]
    assert [x["frame"] for x in rep["steps_back"]] == starts.tolist()
    assert order.tolist() == list(range(t.size))  # file order is the truth
    for s, p in zip(np.r_[0, starts], parts):
        np.testing.assert_allclose(np.diff(t_new[s: s + p.size]), np.diff(p), atol=1e-9)
    for s in starts:
        assert t_new[s] - t_new[s - 1] == pytest.approx(dt, abs=1e-9)


def test_blocks_of_one_stretch_written_out_of_order_are_sorted_back():
    good = 2000.0 + 0.1 * np.arange(300)
    t = np.concatenate([good[200:], good[100:200], good[:100]])
    t_new, order, rep = repair(t)
    assert rep["reordered_blocks"] == 3 and rep["segments"] == 1 and rep["retimed"] == 0
    np.testing.assert_array_equal(t_new[order], good)
    np.testing.assert_array_equal(t_new, t)  # sorted, not re-timed


def test_a_forward_gap_is_kept_and_reported():
    t = np.r_[0.1 * np.arange(50), 100.0 + 0.1 * np.arange(50), 250.0 + 0.1 * np.arange(50)]
    t[120] -= 0.35  # and one line slightly out of order
    t_new, order, rep = repair(t)
    np.testing.assert_array_equal(t_new, t)
    assert rep["n_gaps"] == 2 and [g["frame"] for g in rep["gaps"]] == [50, 100]
    assert [g["seconds"] for g in rep["gaps"]] == pytest.approx([100.0 - 4.9, 250.0 - 104.9])
    assert rep["sorted"] == 4 and order[116:121].tolist() == [116, 120, 117, 118, 119]
