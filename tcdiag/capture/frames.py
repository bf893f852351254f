"""The frames table: every reader returns one, every decoder takes one.

Columns (numpy inside, Arrow at the edges): timestamp_s float64, channel (int16 code into
``channels``), arbitration_id uint32 (29/11-bit id, flags stripped), is_extended, is_fd, is_error,
is_remote (bool), dlc uint8 (payload length in bytes), data uint8[n, width] (width 8, or 64 when the
capture holds CAN FD frames; bytes past dlc are zero).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa


@dataclass
class SkipReport:
    """Counted skips by reason, with the first line numbers (1-based) of each."""

    counts: dict = field(default_factory=dict)
    first_lines: dict = field(default_factory=dict)
    keep_lines: int = 5

    def add(self, reason: str, line_numbers) -> None:
        """Count the lines (1-based numbers) skipped for ``reason``, keeping the first few numbers."""
        ln = np.asarray(line_numbers).ravel()
        if ln.size == 0:
            return
        self.counts[reason] = self.counts.get(reason, 0) + int(ln.size)
        have = self.first_lines.setdefault(reason, [])
        if len(have) < self.keep_lines:
            have.extend(int(x) for x in np.sort(ln)[: self.keep_lines - len(have)])

    def merge(self, other: "SkipReport") -> None:
        """Add another report's counts and first line numbers to this one."""
        for reason, n in other.counts.items():
            self.counts[reason] = self.counts.get(reason, 0) + n
            have = self.first_lines.setdefault(reason, [])
            have.extend(other.first_lines.get(reason, []))
            have.sort()
            del have[self.keep_lines:]

    @property
    def total(self) -> int:
        """Lines skipped, all reasons."""
        return sum(self.counts.values())

    def as_dict(self) -> dict:
        """The report as JSON-ready data: total, counts and first lines by reason."""
        return {"total": self.total, "counts": dict(self.counts), "first_lines": {k: list(v) for k, v in self.first_lines.items()}}

    def describe(self) -> str:
        """One line: each reason with its count and first line numbers."""
        if not self.counts:
            return "no lines skipped"
        parts = [f"{n} {reason} (first at line {', '.join(map(str, self.first_lines.get(reason, [])))})" for reason, n in sorted(self.counts.items())]
        return "skipped " + "; ".join(parts)


@dataclass
class Frames:
    """Every frame of a capture, column-wise: timestamp_s (s, float64), channel (int16 codes into
    ``channels``), arbitration_id, is_extended / is_fd / is_error / is_remote (bool), dlc (payload
    bytes), data ((n, width) uint8, zero past dlc); ``skipped`` counts what a reader could not read,
    ``clock`` what the clock repair did, ``ended_early`` where a cut file ended."""
    timestamp_s: np.ndarray
    channel: np.ndarray  # int16 codes
    channels: list  # code -> name
    arbitration_id: np.ndarray
    is_extended: np.ndarray
    is_fd: np.ndarray
    is_error: np.ndarray
    is_remote: np.ndarray
    dlc: np.ndarray
    data: np.ndarray  # (n, width) uint8
    skipped: SkipReport = field(default_factory=SkipReport)
    source: str = ""
    lines_read: int = 0
    clock: dict = field(default_factory=dict)  # what tcdiag.capture.clock.repair did (empty: untouched)
    ended_early: str = ""  # why the file ended before its end (a cut compressed stream), empty if it did not

    def __len__(self) -> int:
        return int(self.timestamp_s.shape[0])

    @property
    def width(self) -> int:
        """Payload bytes per row of ``data`` (8, or 64 with CAN FD)."""
        return int(self.data.shape[1])

    @classmethod
    def empty(cls, width: int = 8) -> "Frames":
        """A table of no frames."""
        z = np.zeros(0)
        b = np.zeros(0, dtype=bool)
        return cls(z, np.zeros(0, np.int16), [], np.zeros(0, np.uint32), b, b.copy(), b.copy(), b.copy(),
                   np.zeros(0, np.uint8), np.zeros((0, width), np.uint8))

    def take(self, idx) -> "Frames":
        """The frames at ``idx`` (indices or a boolean mask), reports carried over."""
        return Frames(self.timestamp_s[idx], self.channel[idx], list(self.channels), self.arbitration_id[idx],
                      self.is_extended[idx], self.is_fd[idx], self.is_error[idx], self.is_remote[idx], self.dlc[idx],
                      self.data[idx], self.skipped, self.source, self.lines_read, dict(self.clock), self.ended_early)

    def channel_names(self) -> np.ndarray:
        """The channel name of every frame."""
        names = np.asarray(self.channels + [""], dtype=object)
        return names[self.channel]

    @staticmethod
    def concat(parts: list["Frames"]) -> "Frames":
        """Frames of several parts in order, channels merged by name, skip reports added."""
        parts = [p for p in parts if p is not None]
        if not parts:
            return Frames.empty()
        width = max(p.width for p in parts)
        names: list = []
        for p in parts:
            for c in p.channels:
                if c not in names:
                    names.append(c)
        joined = Frames._in_place(parts, names)
        if joined is not None:
            return joined
        codes = []
        datas = []
        for p in parts:
            remap = np.array([names.index(c) for c in p.channels] + [-1], dtype=np.int16)
            codes.append(remap[p.channel] if len(p.channels) else p.channel)
            d = p.data
            if d.shape[1] < width:
                d = np.concatenate([d, np.zeros((d.shape[0], width - d.shape[1]), np.uint8)], axis=1)
            datas.append(d)
        rep = SkipReport()
        for p in parts:
            rep.merge(p.skipped)
        return Frames(
            np.concatenate([p.timestamp_s for p in parts]), np.concatenate(codes), names,
            np.concatenate([p.arbitration_id for p in parts]), np.concatenate([p.is_extended for p in parts]),
            np.concatenate([p.is_fd for p in parts]), np.concatenate([p.is_error for p in parts]),
            np.concatenate([p.is_remote for p in parts]), np.concatenate([p.dlc for p in parts]),
            np.concatenate(datas, axis=0), rep, parts[0].source, sum(p.lines_read for p in parts),
        )

    @staticmethod
    def _in_place(parts: list["Frames"], names: list) -> "Frames | None":
        """The parts joined without a copy when they lie one after the other in one arena (the
        candump reader's, tcdiag.capture.candump._Arena: ``_arena`` = (arena, first row, end)) with
        channel codes into ``names``; else None."""
        first = getattr(parts[0], "_arena", None)
        if first is None:
            return None
        arena, lo, end = first
        for p in parts[1:]:
            a = getattr(p, "_arena", None)
            if a is None or a[0] is not arena or a[1] != end:
                return None
            end = a[2]
        if any(p.channels != names[: len(p.channels)] for p in parts):
            return None
        fr = arena.part(lo, end, names, sum(p.lines_read for p in parts))
        del fr._arena  # the joined table is no part: nothing of the arena but its rows' views
        for p in parts:
            fr.skipped.merge(p.skipped)
        fr.source = parts[0].source
        return fr

    def repair_clock(self, line_numbers=None) -> "Frames":
        """Frames in time order with every frame kept (see :mod:`tcdiag.capture.clock`)."""
        from .clock import repair

        t, order, rep = repair(self.timestamp_s)
        if line_numbers is not None and len(line_numbers) == len(self):
            rep["retimed_at"] = [int(line_numbers[i]) for i in rep["retimed_at"]]
            for s_ in rep["steps_back"]:
                s_["line"] = int(line_numbers[s_["frame"]])
            for g in rep["gaps"]:
                g["line"] = int(line_numbers[g["frame"]])
        if not rep["sorted"] and not rep["retimed"] and rep["segments"] == 1:
            self.clock = rep
            return self
        fr = self.take(order)
        fr.timestamp_s = t[order]
        fr.clock = rep
        return fr

    def to_arrow(self) -> pa.Table:
        """The frames as an Arrow table (frames.parquet's schema: dictionary-encoded channel,
        fixed-size data)."""
        chan = pa.DictionaryArray.from_arrays(pa.array(self.channel.astype(np.int32)), pa.array(self.channels, pa.string()))
        w = self.width
        data = pa.FixedSizeBinaryArray.from_buffers(pa.binary(w), len(self), [None, pa.py_buffer(np.ascontiguousarray(self.data).tobytes())])
        return pa.table({
            "timestamp_s": self.timestamp_s, "channel": chan, "arbitration_id": self.arbitration_id,
            "is_extended": self.is_extended, "is_fd": self.is_fd, "is_error": self.is_error, "is_remote": self.is_remote,
            "dlc": self.dlc, "data": data,
        })

    @classmethod
    def from_arrow(cls, t: pa.Table) -> "Frames":
        """Frames from a table written by :meth:`to_arrow`."""
        chan = t.column("channel").combine_chunks()
        if pa.types.is_dictionary(chan.type):
            names = chan.dictionary.to_pylist()
            codes = chan.indices.to_numpy(zero_copy_only=False).astype(np.int16)
        else:
            vals = chan.to_pylist()
            names = sorted(set(vals))
            codes = np.array([names.index(v) for v in vals], dtype=np.int16)
        data = t.column("data").combine_chunks()
        w = data.type.byte_width
        buf = np.frombuffer(data.buffers()[1], dtype=np.uint8)[data.offset * w:(data.offset + len(data)) * w]
        return cls(
            t.column("timestamp_s").to_numpy(), codes, names, t.column("arbitration_id").to_numpy().astype(np.uint32),
            t.column("is_extended").to_numpy(zero_copy_only=False), t.column("is_fd").to_numpy(zero_copy_only=False),
            t.column("is_error").to_numpy(zero_copy_only=False), t.column("is_remote").to_numpy(zero_copy_only=False),
            t.column("dlc").to_numpy().astype(np.uint8), buf.reshape(len(data), w).copy(),
        )


def build_frames(ts, chan_codes, chan_names, ids, is_ext, is_fd, is_err, is_rtr, dlc, data, lines_read=0, source="") -> Frames:
    """Assemble a :class:`Frames` from equal-length columns (any array-likes; see Frames for units)."""
    return Frames(np.asarray(ts, dtype=np.float64), np.asarray(chan_codes, dtype=np.int16), list(chan_names),
                  np.asarray(ids, dtype=np.uint32), np.asarray(is_ext, bool), np.asarray(is_fd, bool), np.asarray(is_err, bool),
                  np.asarray(is_rtr, bool), np.asarray(dlc, np.uint8), np.asarray(data, np.uint8), SkipReport(), source, lines_read)
