"""ASAM MDF 4 bus logging (``CAN_DataFrame`` groups, as CANedge loggers, python-can's MF4Writer and
asammdf write them) read in whole arrays: the block tree walked with :mod:`struct`, the records
taken as numpy views of the file, no per-frame Python and no asammdf import.

The layout (ASAM MDF 4.1/4.2), as far as a bus log needs it:

* every block: a 24-byte header (4-character id ``##XX``, 4 reserved bytes, the block length and
  the number of links as uint64), the links (uint64 file offsets, 0 = none), then its data;
* ``##HD`` (at offset 64): links to the first data group; data: the start time (ns since 1970,
  uint64), the time-zone and DST offsets (minutes, int16), time flags (bit 0 local time, bit 1
  offsets valid);
* ``##DG`` data group: links next DG, first CG, data; data: the record-id size (0, 1, 2, 4, 8
  bytes). A DG with a record id holds the records of several CGs interleaved ("unsorted", as
  CANedge writes them), each record led by its CG's id;
* ``##CG`` channel group: links next CG, first CN, acquisition name, source, ...; data: record id,
  cycle count, flags (bit 0: VLSD group, whose records are uint32 length + bytes; bit 1: bus
  event), path separator, data bytes and invalidation bytes per record;
* ``##CN`` channel: links next CN, composition (its children, e.g. ``CAN_DataFrame.ID`` under
  ``CAN_DataFrame``), name (``##TX``), source, conversion (``##CC``), data (for a VLSD channel:
  its ``##SD`` stream or the VLSD CG); data: channel type (1 VLSD, 2 master), sync type, data type
  (0/1 unsigned LE/BE, 2/3 signed, 4/5 float, 10 byte array), bit offset, byte offset, bit count;
* ``##CC`` conversion: type (0 identity, 1 linear ``a + b·x``) and its parameters;
* ``##DT``/``##SD`` the records / the VLSD stream (uint32 length + bytes per sample, the record
  holding the uint64 offset of its sample); ``##DZ`` either of them deflated (zip type 0) or
  transposed and deflated (1: the bytes of whole records stored column by column, the remainder
  as is); ``##DL`` a list of them (links next DL, the blocks), ``##HL`` a DL header.

A cut file (a logger's power lost, a download stopped) keeps every whole record before the cut;
an unfinalized one (CANedge writes them so) is read to its end. Both are reported in
``Frames.ended_early`` / ``Frames.skipped``.
"""

from __future__ import annotations

import mmap
import os
import re
import struct
import zlib
from pathlib import Path

import numpy as np

from ..errors import CaptureFormatError, option
from .frames import Frames, SkipReport, build_frames

_HDR = struct.Struct("<4s4xQQ")
CAN_KINDS = ("CAN_DataFrame", "CAN_RemoteFrame", "CAN_ErrorFrame")
# CAN FD: DLC code -> payload bytes
FD_LEN = np.array([0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64], np.int64)


class _Channel:
    """A CN block: name, type, sync type, data type, bit offset, byte offset, bit count, a linear
    conversion (a, b) or None, the signal-data link of a VLSD channel, its composition's children."""

    __slots__ = ("name", "cn_type", "sync_type", "data_type", "bit_offset", "byte_offset", "bit_count", "conversion",
                 "data_link", "children")

    def __init__(self, name, cn_type, sync_type, data_type, bit_offset, byte_offset, bit_count, conversion, data_link):
        self.name, self.cn_type, self.sync_type, self.data_type = name, cn_type, sync_type, data_type
        self.bit_offset, self.byte_offset, self.bit_count = bit_offset, byte_offset, bit_count
        self.conversion, self.data_link, self.children = conversion, data_link, []


class _Group:
    """A CG block: record id, cycle count, flags, data and invalidation bytes per record, its
    channels, its file offset, and which CAN frame kind it holds ("" for none)."""

    __slots__ = ("record_id", "cycles", "flags", "data_bytes", "inval_bytes", "channels", "address", "kind")

    def __init__(self, record_id, cycles, flags, data_bytes, inval_bytes, channels, address):
        self.record_id, self.cycles, self.flags = record_id, cycles, flags
        self.data_bytes, self.inval_bytes, self.channels, self.address = data_bytes, inval_bytes, channels, address
        self.kind = ""

    @property
    def size(self) -> int:
        return self.data_bytes + self.inval_bytes


class _File:
    """The file's bytes (memory-mapped) and its blocks."""

    def __init__(self, path: Path):
        self.path = path
        with open(path, "rb") as fh:
            try:
                size = fh.seek(0, 2)
                self.mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
            except (OSError, ValueError):  # a pipe or a special file: its bytes read once
                fh.seek(0) if fh.seekable() else None
                self.mm = fh.read()
                size = len(self.mm)
        self.size = size
        self.buf = np.frombuffer(self.mm, np.uint8) if size else np.zeros(0, np.uint8)
        self.cut = ""  # where the file ended before a block did
        self.unfin = 0  # the unfinalized flags of the file identification block

    def block(self, off: int, want: tuple = ()) -> tuple[bytes, tuple, int, int]:
        """(id, links, data offset, data end) of the block at ``off``; its end is clipped to the
        file's (and noted) when the file was cut inside it."""
        if off < 64 or off + 24 > self.size:
            raise CaptureFormatError(f"{self.path}: MDF block link {off:#x} points past the file's end ({self.size} bytes)")
        bid, length, nlinks = _HDR.unpack_from(self.mm, off)
        if want and bid not in want:
            raise CaptureFormatError(f"{self.path}: expected an MDF {'/'.join(w.decode() for w in want)} block at {off:#x}, found {bid!r}")
        if nlinks > (1 << 20) or length < 24 + 8 * nlinks:
            raise CaptureFormatError(f"{self.path}: corrupt MDF block {bid!r} at {off:#x}")
        d0 = off + 24 + 8 * nlinks
        if d0 > self.size:
            raise CaptureFormatError(f"{self.path}: the file ends inside the MDF block {bid!r} at {off:#x}")
        links = struct.unpack_from(f"<{nlinks}Q", self.mm, off + 24)
        end = off + length
        if end > self.size:
            self.cut = self.cut or f"the file ends inside its {bid.decode(errors='replace')} block at byte {off} ({end - self.size} bytes missing)"
            end = self.size
        return bid, links, d0, end

    def text(self, link: int) -> str:
        if not link:
            return ""
        bid, _, d0, end = self.block(link)
        raw = bytes(self.mm[d0:end]).split(b"\0", 1)[0]
        if bid == b"##MD":
            m = re.search(rb"<TX>(.*?)</TX>", raw, re.S)
            raw = m.group(1) if m else raw
        return raw.decode("utf-8", "replace").strip()


def _conversion(f: _File, link: int):
    if not link:
        return None
    _, _, d0, end = f.block(link, (b"##CC",))
    cc_type = f.mm[d0]
    if cc_type == 0:
        return None
    if cc_type == 1:
        nval = struct.unpack_from("<H", f.mm, d0 + 6)[0]
        if nval >= 2:
            a, b = struct.unpack_from("<2d", f.mm, d0 + 24)
            return (a, b)
    return ("unsupported", cc_type)


def _channels(f: _File, link: int, depth: int = 0) -> list:
    out = []
    seen = set()
    while link and link not in seen and depth < 8:
        seen.add(link)
        _, links, d0, end = f.block(link, (b"##CN",))
        cn_type, sync, dtype, bit_off, byte_off, bit_count = struct.unpack_from("<BBBBII", f.mm, d0)
        ch = _Channel(f.text(links[2]), cn_type, sync, dtype, bit_off, byte_off, bit_count, _conversion(f, links[4]), links[5])
        if links[1]:
            bid = f.block(links[1])[0]
            if bid == b"##CN":
                ch.children = _channels(f, links[1], depth + 1)
        out.append(ch)
        link = links[0]
    return out


def _stream(f: _File, link: int, kinds=(b"##DT",), note: list | None = None) -> np.ndarray:
    """The bytes of a data (or signal data) stream: one DT/SD block, a DZ, or a DL/HL list of them,
    joined (a single uncompressed block is a view of the mapped file, no copy). Compressed blocks
    are inflated on a thread per core (zlib releases the GIL) straight into the joined buffer. In
    an unfinalized file whose last data block's length was never written, that block runs to the
    file's end."""
    note = note if note is not None else []
    leaves: list = []
    _leaf_blocks(f, link, kinds, leaves, note, set())
    if leaves and f.unfin & 4 and leaves[-1][0] != b"##DZ" and leaves[-1][2] < f.size:
        leaves[-1] = (leaves[-1][0], leaves[-1][1], f.size)
    if not leaves:
        return np.zeros(0, np.uint8)
    if len(leaves) == 1:
        bid, d0, end = leaves[0]
        return _inflate(f, d0, end, note) if bid == b"##DZ" else f.buf[d0:end]
    sizes = [int(struct.unpack_from("<Q", f.mm, d0 + 8)[0]) if bid == b"##DZ" else end - d0 for bid, d0, end in leaves]
    starts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    out = np.empty(int(starts[-1]), np.uint8)
    got = [0] * len(leaves)

    def fill(i):
        bid, d0, end = leaves[i]
        dst = out[starts[i]: starts[i + 1]]
        if bid == b"##DZ":
            got[i] = _inflate(f, d0, end, note, dst)
        else:
            dst[:] = f.buf[d0:end]
            got[i] = end - d0

    if any(b == b"##DZ" for b, _, _ in leaves) and len(leaves) > 2:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(min(len(leaves), os.cpu_count() or 1, 8)) as ex:
            list(ex.map(fill, range(len(leaves))))
    else:
        for i in range(len(leaves)):
            fill(i)
    if got != sizes:  # a block came short (a cut or corrupt one): keep what each gave, in order
        out = np.concatenate([out[starts[i]: starts[i] + got[i]] for i in range(len(leaves))])
    return out


def _dz_size(f: _File, d0: int, end: int) -> int:
    """A DZ block's original size as it states it, or 0 when no deflate stream of its compressed
    size can have that many bytes (at most 1032:1): a corrupt block, or a bomb."""
    org_len, zip_len = struct.unpack_from("<QQ", f.mm, d0 + 8)
    comp = min(int(zip_len), end - d0 - 24)
    return int(org_len) if org_len <= 1032 * max(comp, 0) + 65536 else 0


def _leaf_blocks(f, link, kinds, out, note, seen):
    while link and link not in seen:
        seen.add(link)
        try:
            bid, links, d0, end = f.block(link)
        except CaptureFormatError as e:  # a block past a cut: what came before it stays
            note.append(str(e).split(": ", 1)[-1])
            return False
        if bid in kinds or bid == b"##DZ":
            out.append((bid, d0, end))
            return True
        if bid == b"##HL":
            link = links[0] if links else 0
            continue
        if bid == b"##DL":
            for lk in links[1:]:
                if lk and not _leaf_blocks(f, lk, kinds, out, note, seen):
                    return False
            link = links[0]
            continue
        raise CaptureFormatError(f"{f.path}: unexpected MDF block {bid!r} in a data list at {link:#x}")
    return True


def _decompressor():
    """ISA-L's zlib-compatible inflate when installed (the ``mf4`` extra: 1.9x zlib's speed on a
    bus log's blocks, measured), else zlib's."""
    global _ZLIB
    if _ZLIB is None:
        try:
            from isal import isal_zlib as z
        except ImportError:
            z = zlib
        _ZLIB = z
    return _ZLIB


_ZLIB = None


def _inflate(f: _File, d0: int, end: int, note: list, dst: np.ndarray | None = None, transposed: bool = False):
    """A DZ block's original bytes: inflated, and un-transposed for zip type 1 (unless
    ``transposed``: then as stored, column by column). With ``dst`` (a buffer of the original
    length) they are written there and their count returned."""
    org = bytes(f.mm[d0:d0 + 2]).decode(errors="replace")
    zip_type, param, org_len, zip_len = struct.unpack_from("<BxIQQ", f.mm, d0 + 2)
    comp = f.mm[d0 + 24: min(end, d0 + 24 + zip_len)]
    cut = d0 + 24 + zip_len > end
    empty = 0 if dst is not None else np.zeros(0, np.uint8)
    if zip_type not in (0, 1):
        note.append(f"a compressed {org} block of unknown zip type {zip_type}")
        return empty
    if org_len > 1032 * len(comp) + 65536:  # deflate expands at most 1032:1: a claim past it is no block
        note.append(f"a corrupt compressed {org} block (it claims {org_len} bytes from {len(comp)})")
        return empty
    try:
        # (deflate's own bound caps what a bomb can give: 1032 x its compressed bytes). For ISA-L one
        # byte more than the block's size: a buffer the output fills exactly makes it grow the buffer
        # (a copy) and shrink it again before it sees the stream's end; zlib is fastest with the exact
        # size. 21 blocks of 4 MiB, CPU s: ISA-L 0.125 exact / 0.073 +1, zlib 0.152 exact / 0.26 +1
        z = _decompressor()
        raw = (z.decompress(comp, bufsize=max(int(org_len), 1) + (z is not zlib)) if not cut
               else zlib.decompressobj().decompress(comp, int(org_len)))
    except (zlib.error, _decompressor().error) as e:
        note.append(f"a corrupt compressed {org} block ({e})")
        return empty
    if len(raw) < org_len and not cut:
        note.append(f"a corrupt compressed {org} block ({len(raw)} of {org_len} bytes)")
    if cut:
        note.append(f"the file ends inside a compressed block ({len(raw)} of {org_len} bytes recovered)")
    src = np.frombuffer(raw, np.uint8)[:org_len]
    if transposed and src.size < org_len:
        note.append(f"a cut transposed block: its {org_len} bytes are lost")
        return empty
    if zip_type == 1 and param > 1 and not transposed:
        if src.size < org_len:  # a transposed block needs all of it: the rows are the last thing stored
            note.append(f"a cut transposed block: its {org_len} bytes are lost")
            return empty
        rows = org_len // param
        out = dst if dst is not None else np.empty(org_len, np.uint8)
        out[: rows * param].reshape(rows, param)[:] = src[: rows * param].reshape(param, rows).T
        out[rows * param: org_len] = src[rows * param:]
        return org_len if dst is not None else out
    if dst is not None:
        dst[: src.size] = src
        return int(src.size)
    return src


def _leaves(chs, prefix=""):
    """Every channel below a channel list, as (full dotted name, channel)."""
    for c in chs:
        name = c.name if not prefix or c.name.startswith(prefix + ".") else f"{prefix}.{c.name}"
        if c.children:
            yield from _leaves(c.children, name)
        else:
            yield name, c


class _Records:
    """The records of one channel group, as segments: row-major ``(n_i, size)`` views of the file
    (one per DT block, no copy) or column-major ``(size, n_i)`` arrays (a transposed DZ block as
    inflated: byte j of every record is one contiguous run, so a field needs no transposition of
    the block, only of its own few bytes). ``take(offset, k)`` gives every record's bytes
    ``[offset, offset + k)`` as one contiguous ``(n, k)`` array."""

    def __init__(self, segments: list, size: int):
        self.segments = [sg for sg in segments if sg[1].size]
        self.size = size
        self.n = sum(a.shape[0] if kind == "rows" else a.shape[1] for kind, a in self.segments)

    def limit(self, n: int) -> None:
        """Keep the first ``n`` records."""
        keep, left = [], n
        for kind, a in self.segments:
            m = a.shape[0] if kind == "rows" else a.shape[1]
            if left <= 0:
                break
            keep.append((kind, a[:left] if kind == "rows" else a[:, :left]))
            left -= min(m, left)
        self.segments = keep
        self.n = min(self.n, n)

    def take(self, off: int, k: int) -> np.ndarray:
        if len(self.segments) == 1 and self.segments[0][0] == "rows":
            return np.array(self.segments[0][1][:, off: off + k], order="C")
        out = np.empty((self.n, k), np.uint8)
        i = 0
        for kind, a in self.segments:
            if kind == "rows":
                m = a.shape[0]
                out[i: i + m] = a[:, off: off + k]
            else:  # byte by byte: k contiguous reads, k writes of stride k (2-3x a transposed copy, measured)
                m = a.shape[1]
                for j in range(k):
                    out[i: i + m, j] = a[off + j]
            i += m
        return out


class _Fields:
    """The records of a sorted channel group read field by field: each channel's bytes ``[offset,
    offset + nb)`` of every record in one ``(n, nb)`` array, written block by block as each block
    is read (for a compressed block: inflated, its bytes copied out, its buffer the next block's;
    no copy of the whole records). A byte array longer than 8 bytes (a frame's data bytes) is held
    as its first 8 bytes, plus the rest only for the blocks where the rest is not zero in every
    record (a bus log without CAN FD frames: none). ``take`` and ``limit`` as :class:`_Records`."""

    def __init__(self, fields: dict, tails: dict, n: int):
        self.fields, self.tails, self.n = fields, tails, n
        self._given: set = set()

    def limit(self, n: int) -> None:
        """Keep the first ``n`` records."""
        if n < self.n:
            self.fields = {k: v[:n] for k, v in self.fields.items()}
            self.n = n

    def take(self, off: int, k: int) -> np.ndarray:
        key = (off, k)
        if key in self.fields:  # a channel's own bytes (of a long byte array: its first 8)
            a = self.fields[key]
            if key in self._given or a.base is not None:
                return np.array(a)  # a second caller gets its own
            self._given.add(key)
            return a
        for (o, nb), a in self.fields.items():
            tail = self.tails.get((o, nb))
            if not (o <= off and off + k <= (o + nb if tail is None else tail[1])):
                continue
            out = np.zeros((self.n, k), np.uint8)
            lo, hi = off - o, min(off + k - o, nb)
            if hi > lo:
                out[:, : hi - lo] = a[:, lo:hi]
            if tail is not None and off + k > o + nb:
                j0 = max(off, o + nb)  # the first byte asked for past the 8 kept in `fields`
                for (b0, b1), cols in tail[2].items():  # the blocks where those bytes are not all zero
                    b1 = min(b1, self.n)
                    if b1 > b0:
                        out[b0:b1, j0 - off:] = cols[j0 - (o + nb): off + k - (o + nb), : b1 - b0].T
            return out
        raise ValueError(f"bytes {off}..{off + k} of the record were not read")  # a reader bug, not the file's


def _byte_plan(g: "_Group"):
    """The byte ranges of a group's records its channels cover, for :class:`_Fields`: {(offset,
    nb): None, or for a byte array longer than 8 bytes (offset, 8): (its 9th byte, its end)}; None
    when a channel lies past the record (the reader then says so as it takes it)."""
    size = g.data_bytes + g.inval_bytes
    ranges: dict = {}
    for _, c in _leaves(g.channels):
        nb = 8 if c.cn_type == 1 else (c.bit_offset + c.bit_count + 7) // 8
        if c.byte_offset + nb > size:
            return None
        if c.cn_type != 1 and c.data_type == 10 and nb > 8:
            ranges[(c.byte_offset, 8)] = (c.byte_offset + 8, c.byte_offset + nb)
        elif nb:
            ranges.setdefault((c.byte_offset, nb), None)
    return ranges


def _segments(f: _File, link: int, size: int, note: list, ranges=None) -> _Records | _Fields | None:
    """The records of a sorted data group, when every data block holds whole records (as writers
    store them): as :class:`_Fields` of the byte ranges ``ranges`` (:func:`_byte_plan`), or
    without them as :class:`_Records`; None when records straddle blocks (then the joined stream
    is read instead)."""
    leaves: list = []
    _leaf_blocks(f, link, (b"##DT",), leaves, note, set())
    if leaves and f.unfin & 4 and leaves[-1][0] != b"##DZ" and leaves[-1][2] < f.size:
        leaves[-1] = (leaves[-1][0], leaves[-1][1], f.size)
    plan = []
    for i, (bid, d0, end) in enumerate(leaves):
        last = i == len(leaves) - 1
        if bid == b"##DZ":
            zip_type, param = struct.unpack_from("<BxI", f.mm, d0 + 2)
            org_len = _dz_size(f, d0, end)
            if org_len % size and not last:
                return None
            plan.append(("dz", d0, end, zip_type == 1 and param == size and org_len % size == 0))
        else:
            if (end - d0) % size and not last:
                return None
            plan.append(("dt", d0, end, False))
    full = [(end - d0) // size if kind == "dt" else _dz_size(f, d0, end) // size for kind, d0, end, _ in plan]
    if ranges is not None:
        return _fields_of(f, plan, full, size, note, ranges)
    segs: list = [None] * len(plan)

    def fill(i):
        kind, d0, end, cols = plan[i]
        if kind == "dt":
            m = (end - d0) // size
            segs[i] = ("rows", np.lib.stride_tricks.as_strided(f.buf[d0:], shape=(m, size), strides=(size, 1)))
        elif cols:
            raw = _inflate(f, d0, end, note, transposed=True)
            m = raw.size // size
            segs[i] = ("cols", raw[: m * size].reshape(size, m)) if raw.size == m * size else ("rows", np.zeros((0, size), np.uint8))
        else:
            raw = _inflate(f, d0, end, note)
            m = raw.size // size
            segs[i] = ("rows", raw[: m * size].reshape(m, size))

    _each(fill, plan)
    # a block that came short (corrupt, or cut at the file's end): its whole records are kept and the
    # blocks after it still hold whole records of their own, read as usual
    for i in range(len(plan)):
        a = segs[i][1]
        m = a.shape[0] if segs[i][0] == "rows" else a.shape[1]
        if m < full[i] and i < len(plan) - 1:
            note.append(f"{full[i] - m} records of a damaged data block lost (the blocks after it are read)")
    return _Records(segs, size)


def _each(fill, plan) -> None:
    """``fill(i)`` for every block of ``plan``: on a thread per core (zlib and ISA-L release the GIL)
    when more than one block is compressed."""
    if sum(p[0] == "dz" for p in plan) > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(min(len(plan), os.cpu_count() or 1, 8)) as ex:
            list(ex.map(fill, range(len(plan))))
    else:
        for i in range(len(plan)):
            fill(i)


def _fields_of(f: _File, plan: list, full: list, size: int, note: list, ranges: dict) -> _Fields:
    """:class:`_Fields` of a sorted group's blocks (``plan`` as :func:`_segments` makes it, ``full``
    the whole records each block states): each block read, and its fields copied out, on its own."""
    starts = np.concatenate([[0], np.cumsum(full)]).astype(np.int64)
    n = int(starts[-1])
    fields = {key: np.empty((n, key[1]), np.uint8) for key in ranges}
    tails = {key: (t[0], t[1], {}) for key, t in ranges.items() if t is not None}
    got = [0] * len(plan)

    def fill(i):
        kind, d0, end, cols = plan[i]
        s0 = int(starts[i])
        if cols:  # transposed: byte j of every record is one contiguous run
            raw = _inflate(f, d0, end, note, transposed=True)
            m = raw.size // size
            if raw.size != m * size or m > full[i]:  # a damaged block (the note says so): its records are lost
                return
            a = raw.reshape(size, m)
            for (off, nb), dst in fields.items():
                for j in range(nb):  # byte by byte: 2-3x a transposed copy of the field (measured)
                    dst[s0: s0 + m, j] = a[off + j]
            col_tails = [(blocks, a[t0:t1]) for t0, t1, blocks in tails.values()]
        else:
            if kind == "dt":
                m = full[i]
                rows = np.lib.stride_tricks.as_strided(f.buf[d0:], shape=(m, size), strides=(size, 1))
            else:
                raw = _inflate(f, d0, end, note)
                m = min(raw.size // size, full[i])
                rows = raw[: m * size].reshape(m, size)
            for (off, nb), dst in fields.items():
                dst[s0: s0 + m] = rows[:, off: off + nb]
            col_tails = [(blocks, rows[:, t0:t1].T) for t0, t1, blocks in tails.values()]
        for blocks, t in col_tails:
            if t.size and (t.max() if not t.flags.c_contiguous else _nonzero(t)):
                blocks[(s0, s0 + m)] = np.array(t, order="C")
        got[i] = m

    _each(fill, plan)
    if got != full:  # a block came short (corrupt, or cut at the file's end): the whole records of each block, in order
        for i in range(len(plan) - 1):
            if got[i] < full[i]:
                note.append(f"{full[i] - got[i]} records of a damaged data block lost (the blocks after it are read)")
        new_starts = np.concatenate([[0], np.cumsum(got)]).astype(np.int64)
        fields = {k: np.concatenate([v[starts[i]: starts[i] + got[i]] for i in range(len(plan))]) for k, v in fields.items()}
        tails = {k: (t0, t1, {(int(new_starts[np.searchsorted(starts, b0)]), int(new_starts[np.searchsorted(starts, b0)]) + b1 - b0): c
                              for (b0, b1), c in blocks.items()}) for k, (t0, t1, blocks) in tails.items()}
        n = int(new_starts[-1])
    return _Fields(fields, tails, n)


def _nonzero(a: np.ndarray) -> bool:
    """Whether a contiguous byte array holds a nonzero byte (8 at a time)."""
    flat = a.reshape(-1)
    w = flat.size // 8 * 8
    return bool(np.count_nonzero(flat[:w].view(np.uint64)) or np.count_nonzero(flat[w:]))


def _field_ints(take, c: _Channel) -> np.ndarray:
    """An integer (uint64 / int64) or float (float64) channel of every record; ``take(offset, k)``
    gives the records' bytes [offset, offset + k) as a contiguous (n, k) array."""
    nb = (c.bit_offset + c.bit_count + 7) // 8
    big = c.data_type in (1, 3, 5)
    if c.data_type in (4, 5):
        dt = {32: "f4", 64: "f8"}.get(c.bit_count)
        if dt is None or c.bit_offset:
            raise ValueError(f"a float of {c.bit_count} bits at bit {c.bit_offset}")
        return take(c.byte_offset, c.bit_count // 8).view((">" if big else "<") + dt).ravel().astype(np.float64, copy=False)
    if c.data_type not in (0, 1, 2, 3) or nb > 8:
        raise ValueError(f"data type {c.data_type} of {c.bit_count} bits is no integer")
    if big and (c.bit_offset or c.bit_count % 8):
        raise ValueError("a big-endian integer not on byte boundaries")
    width = next(w for w in (1, 2, 4, 8) if w >= nb)
    raw = take(c.byte_offset, nb)
    if nb != width:
        pad = np.zeros((raw.shape[0], width), np.uint8)
        if big:
            pad[:, width - nb:] = raw
        else:
            pad[:, :nb] = raw
        raw = pad
    v = raw.view(f"{'>' if big else '<'}u{width}").ravel()
    if c.bit_offset:
        v = v >> np.array(c.bit_offset, v.dtype)
    if c.bit_count < 8 * width:
        v = v & np.array((1 << c.bit_count) - 1, v.dtype)
    if c.data_type in (2, 3):
        v = v.astype(np.uint64)
        if c.bit_count < 64:
            sign = np.uint64(1 << (c.bit_count - 1))
            return v.astype(np.int64) - ((v & sign) << np.uint64(1)).astype(np.int64)
        return v.view(np.int64)
    return v


def _walk(buf: np.ndarray, idsz: int, fixed: dict, vlsd: set):
    """Record starts and ids of an unsorted data stream (records of several groups, each led by
    its ``idsz``-byte id; a VLSD group's records are uint32 length + bytes).

    Whole arrays: the record at a position is taken to repeat with the period of the last record
    (or the last pair of records: a frame and its VLSD bytes), and every position that period
    predicts is checked at once; only where the pattern breaks (another group's record, another
    payload length) is one record stepped over. A bus log's runs are long, so the steps are few.
    Returns (starts, ids, where the stream stopped early or "")."""
    n = buf.size
    known = np.array(sorted(set(fixed) | set(vlsd)), np.int64)
    fsz = np.array([fixed.get(int(k), -1) for k in known], np.int64)
    isv = np.array([int(k) in vlsd for k in known], bool)
    wts = (np.uint64(1) << (np.arange(idsz, dtype=np.uint64) * np.uint64(8)))

    def rid_at(p):
        p = np.asarray(p, np.int64)
        if idsz == 1:
            return buf[p].astype(np.int64)
        b = buf[p[:, None] + np.arange(idsz)].astype(np.uint64)
        return (b * wts).sum(axis=1).astype(np.int64)

    def size_at(p):
        """Total bytes of the record at each position (-1: unknown id, or not whole in the stream)."""
        p = np.asarray(p, np.int64)
        ok = p + idsz <= n
        pp = np.where(ok, p, 0)
        r = rid_at(pp)
        j = np.searchsorted(known, r)
        jj = np.minimum(j, known.size - 1)
        hit = ok & (known[jj] == r)
        s = np.where(hit, fsz[jj] + idsz, -1)
        v = hit & isv[jj]
        if v.any():
            q = pp[v] + idsz
            okl = q + 4 <= n
            qq = np.where(okl, q, 0)
            ln = (buf[qq].astype(np.int64) | (buf[qq + 1].astype(np.int64) << 8) | (buf[qq + 2].astype(np.int64) << 16)
                  | (buf[qq + 3].astype(np.int64) << 24))
            s[v] = np.where(okl, idsz + 4 + ln, -1)
        s[hit & (p + s > n)] = -1
        return s, r

    def resync(p0):
        """The first position at or after ``p0`` from which 16 records chain whole (an id of this
        data group, a size that lands on the next one): where the records go on after a damaged
        stretch. Random bytes pass that 16 times in a row with odds below 1e-20."""
        steps = 16
        span = steps * (int(max(fsz.max(initial=0), 0)) + idsz + 4 + 2048)
        w = 1 << 16
        while p0 < n:
            pos = np.arange(p0, min(n, p0 + w + span), dtype=np.int64)
            sz, _ = size_at(pos)
            nxt = np.where(sz > 0, pos + sz - p0, -1)  # index of the next record in this window
            nxt = np.where(nxt < pos.size, nxt, -2)  # -2: past the window (the stream's end: a whole record)
            alive = sz > 0
            cur = np.arange(min(w, pos.size))
            ok = alive[cur]
            for _ in range(steps - 1):
                cur = np.where(ok & (cur >= 0), nxt[np.maximum(cur, 0)], cur)
                ok &= (cur == -2) | ((cur >= 0) & alive[np.maximum(cur, 0)])
            hit = np.flatnonzero(ok)
            if hit.size:
                return p0 + int(hit[0])
            p0 += w
        return None

    runs = []  # (first record's start, period, count, record id, record size), in file order
    p = 0
    m = 256
    stop = ""
    damaged = []
    while p < n:
        s0, r0 = size_at([p])
        s0, r0 = int(s0[0]), int(r0[0])
        if s0 <= 0:
            # an unknown id, or a size past the end with more data left than a record can hold
            # (a length field overwritten): a damaged record, go on where the records do
            damaged_here = p + idsz <= n and (r0 not in set(known.tolist()) or n - p > int(fsz.max(initial=0)) + idsz + 4 + 65536)
            if damaged_here:
                q = resync(p + 1)
                if q is not None:
                    damaged.append((p, q - p))
                    p, m = q, 256
                    continue
                stop = f"an unknown record id {r0} at byte {p} of the data (the rest, {n - p} bytes, is not read)"
            else:
                stop = f"a cut record at the end ({n - p} bytes)"
            break
        best = None
        for width in (1, 2):
            if width == 1:
                t = [(0, s0, r0)]
            else:
                s1, r1 = size_at([p + s0])
                if int(s1[0]) <= 0:
                    break
                t = [(0, s0, r0), (s0, int(s1[0]), int(r1[0]))]
            period = sum(x[1] for x in t)
            kmax = min(m, (n - p) // period)
            if kmax < 2:
                continue
            q = p + period * np.arange(kmax, dtype=np.int64)
            good = np.ones(kmax, bool)
            for off, sz, rid in t:
                vl = bool(isv[np.searchsorted(known, rid)])
                if idsz == 1:
                    good &= buf[q + off] == rid  # a fixed-size group's records: the id says the size
                    if vl:  # a VLSD record: its length too
                        ln = np.ascontiguousarray(np.lib.stride_tricks.as_strided(
                            buf[p + off + 1:], shape=(kmax, 4), strides=(period, 1))).view("<u4").ravel()
                        good &= ln == sz - 5
                else:
                    sv, rv = size_at(q + off)
                    good &= (sv == sz) & (rv == rid)
            k = int(np.argmin(good)) if not good.all() else kmax
            if k >= 2 and (best is None or k * len(t) > best[0] * len(best[1])):
                best = (k, t, period)
            if k == kmax:  # the whole stretch checked repeats: no need to try a longer period
                break
        if best is None:
            runs.append((p, s0, 1, r0, s0))
            p += s0
            m = 256
            continue
        k, t, period = best
        for off, sz, rid in t:
            runs.append((p + off, period, k, rid, sz))
        p += k * period
        m = min(m * 4, 1 << 20) if k >= m // 2 else max(256, 2 * k)
    if damaged:
        where = ", ".join(f"{ln} bytes at {at}" for at, ln in damaged[:3]) + (" ..." if len(damaged) > 3 else "")
        stop = "; ".join(x for x in (f"{len(damaged)} damaged stretches of the data skipped ({where})", stop) if x)
    return runs, stop, [at for at, _ in damaged]


def _run_starts(runs, rid=None) -> np.ndarray:
    """The record starts of ``runs`` (of one record id, or all) in file order."""
    sel = [r for r in runs if rid is None or r[3] == rid]
    if not sel:
        return np.zeros(0, np.int64)
    st = np.concatenate([r[0] + r[1] * np.arange(r[2], dtype=np.int64) for r in sel])
    if rid is None:  # the records of a two-record period interleave
        st.sort(kind="stable")
    return st


def _vlsd_bytes(stream: np.ndarray, offs: np.ndarray, width: int):
    """VLSD samples at ``offs`` in a signal-data stream (uint32 length + bytes each): (lengths,
    (n, width) uint8 zero-padded; length -1 where a sample lies past the stream's end), in whole
    arrays."""
    n = offs.size
    offs = offs.astype(np.int64)
    out = np.zeros((n, width), np.uint8)
    if n == 0:
        return np.zeros(0, np.int64), out
    # the usual layout first: samples of one length back to back, read as strided views
    o0 = int(offs[0])
    if 0 <= o0 and o0 + 4 <= stream.size:
        w = int(stream[o0: o0 + 4].view("<u4")[0]) if stream[o0: o0 + 4].size == 4 else -1
        step = 4 + w
        if 0 < w <= width and o0 + step * n <= stream.size and (n == 1 or (np.diff(offs) == step).all()):
            rows = np.lib.stride_tricks.as_strided(stream[o0:], shape=(n, step), strides=(step, 1))
            ln = np.ascontiguousarray(rows[:, :4]).view("<u4").ravel()
            if (ln == w).all():
                out[:, :w] = rows[:, 4:]
                return np.full(n, w, np.int64), out
    ok = (offs >= 0) & (offs + 4 <= stream.size)
    o = np.where(ok, offs, 0)
    ln = np.zeros(n, np.int64)
    if stream.size >= 4:
        ln = (stream[o].astype(np.int64) | (stream[o + 1].astype(np.int64) << 8) | (stream[o + 2].astype(np.int64) << 16)
              | (stream[o + 3].astype(np.int64) << 24))
    ln = np.where(ok, ln, -1)
    ln = np.where(o + 4 + np.maximum(ln, 0) <= stream.size, ln, -1)  # a sample past a cut: missing
    w = min(width, int(ln.max()) if ln.max() > 0 else 0)
    if w:
        col = np.arange(w)
        take = col[None, :] < np.maximum(ln, 0)[:, None]
        idx = np.where(take, o[:, None] + 4 + col[None, :], 0)
        out[:, :w] = np.where(take, stream[idx], 0)
    return ln, out


def header_start_s(path) -> float | None:
    """The measurement's absolute start (s since 1970, UTC) from an MDF 4 header, or None. A start
    flagged as local time (no zone given: asammdf and python-can write naive local time so) is
    taken in this machine's zone, as asammdf reads it."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(64 + 24 + 6 * 8 + 16)
    except OSError:
        return None
    if len(head) < 64 + 24 + 48 + 14 or head[:8] not in (b"MDF     ", b"UnFinMF ") or head[64:68] != b"##HD":
        return None
    nl = struct.unpack_from("<Q", head, 80)[0]
    d0 = 64 + 24 + 8 * nl
    if d0 + 14 > len(head):
        with open(path, "rb") as fh:
            fh.seek(d0)
            tail = fh.read(14)
    else:
        tail = head[d0: d0 + 14]
    if len(tail) < 14:
        return None
    ns, tz_min, dst_min, flags = struct.unpack_from("<QhhB", tail)
    if ns == 0:
        return None
    t = ns / 1e9
    if flags & 1 and not flags & 2:  # local wall time of an unknown zone: this machine's
        import datetime as _dt

        t = _dt.datetime.fromtimestamp(t, _dt.timezone.utc).replace(tzinfo=None).timestamp()
    return t


def read_mf4(path: str | Path, strict: bool = False) -> Frames:
    """Read an MDF 4 bus log's CAN frames (data, remote and error frame groups, every bus channel)
    into :class:`Frames`, absolute times from the header's start time. See the module notes."""
    path = Path(path)
    f = _File(path)
    if f.size < 64 + 24 or bytes(f.mm[:8]) not in (b"MDF     ", b"UnFinMF "):
        raise CaptureFormatError(f"{path}: not an MDF file (it does not start with 'MDF')")
    version = int(struct.unpack_from("<H", f.mm, 28)[0])
    if version < 400:
        raise CaptureFormatError(f"{path}: MDF version {version / 100:.2f}; bus logs are read from MDF 4 (convert with asammdf)")
    unfin = int(struct.unpack_from("<H", f.mm, 60)[0]) if bytes(f.mm[:8]) == b"UnFinMF " else 0
    f.unfin = unfin
    rep = SkipReport()
    notes: list = []
    start = header_start_s(path) or 0.0
    _, hd_links, _, _ = f.block(64, (b"##HD",))
    parts, positions = [], []
    base = 0  # file order of the records across data groups
    can_groups = 0
    dg = hd_links[0]
    seen_dg = set()
    other_bus = 0
    while dg and dg not in seen_dg:
        seen_dg.add(dg)
        try:
            _, dl, d0, _ = f.block(dg, (b"##DG",))
        except CaptureFormatError as e:
            notes.append(str(e).split(": ", 1)[-1])
            break
        idsz = int(f.mm[d0])
        groups = []
        cg = dl[1]
        seen_cg = set()
        while cg and cg not in seen_cg:
            seen_cg.add(cg)
            _, cl, c0, _ = f.block(cg, (b"##CG",))
            rid, cycles, flags, _sep, nbytes, ninval = struct.unpack_from("<QQHH4xII", f.mm, c0)
            g = _Group(rid, cycles, flags, nbytes, ninval, [] if flags & 1 else _channels(f, cl[1]), cg)
            names = {n for n, _ in _leaves(g.channels)} | {c.name for c in g.channels}
            for k in CAN_KINDS:
                if k in names or f"{k}.ID" in names:
                    g.kind = k
            groups.append(g)
            cg = cl[0]
        wanted = [g for g in groups if g.kind]
        can_groups += len(wanted)
        if not wanted:
            other_bus += sum(g.cycles for g in groups if g.flags & 2 and not g.flags & 1)
            dg = dl[0]
            continue
        note: list = []
        if idsz:
            data = _stream(f, dl[2], (b"##DT",), note)
            fixed = {g.record_id: g.size for g in groups if not g.flags & 1}
            vl = {g.record_id for g in groups if g.flags & 1}
            runs, stop, damaged = _walk(data, idsz, fixed, vl)
            if stop:
                note.append(stop)
            runs_of = {g.record_id: [r for r in runs if r[3] == g.record_id] for g in groups}
            by = {g.record_id: _run_starts(runs_of[g.record_id]) + idsz for g in groups}
            order_of = {rid: base + st for rid, st in by.items()}  # file order: the byte position
            vlsd_stream = {g.address: _vlsd_records(data, runs_of[g.record_id], idsz, damaged) for g in groups if g.flags & 1}
            for g in groups:
                if not g.kind and g.flags & 2 and not g.flags & 1:
                    other_bus += int(by[g.record_id].size)
        else:
            g0 = wanted[0]
            recs = _segments(f, dl[2], g0.size, note, _byte_plan(g0)) if g0.size else _Records([], 1)
            if recs is None:  # records straddle the data blocks: read the joined stream
                data = _stream(f, dl[2], (b"##DT",), note)
                m = data.size // g0.size
                recs = _Records([("rows", np.lib.stride_tricks.as_strided(data, shape=(m, g0.size), strides=(g0.size, 1)))], g0.size)
            nrec = recs.n
            if not unfin & 1 and g0.cycles < nrec:
                nrec = int(g0.cycles)  # a finalized group's count is the truth (padding after it)
            elif nrec < g0.cycles and not unfin & 1:
                note.append(f"{g0.cycles - nrec} of {g0.cycles} records of {g0.kind} missing (the data ends early)")
            recs.limit(nrec)
            order_of = {g0.record_id: base + np.arange(nrec, dtype=np.int64)}
            vlsd_stream = {}
            wanted = [g0]
        for g in wanted:
            if idsz:
                pos = by[g.record_id]
                n = pos.size
                rr = runs_of[g.record_id]
                if len(rr) <= max(64, n // 16):  # long runs: each a strided view of the stream, no gather
                    take = _Records([("rows", np.lib.stride_tricks.as_strided(data[r[0] + idsz:], shape=(r[2], g.size),
                                                                               strides=(r[1], 1))) for r in rr], g.size).take
                else:

                    def take(o, k, _pos=pos, _data=data):
                        return _data[_pos[:, None] + (o + np.arange(k))] if _pos.size else np.zeros((0, k), np.uint8)
            else:
                take, n = recs.take, recs.n
            try:
                fr = _group_frames(f, g, take, n, groups, vlsd_stream, start, note, pos if idsz else None)
            except CaptureFormatError:
                raise
            except ValueError as e:
                raise CaptureFormatError(f"{path}: {g.kind}: cannot read its channels ({e})") from None
            fr, keep = fr
            if not len(fr):
                continue
            where = order_of[g.record_id]
            if keep is not None:
                fr, where = fr.take(keep), where[keep]
            parts.append(fr)
            positions.append(where)
        base += int(data.size) if idsz else int(sum(v.size for v in order_of.values()))
        notes.extend(note)
        dg = dl[0]
    f_cut = f.cut
    if not parts:
        if notes or f_cut:
            raise CaptureFormatError(f"{path}: no CAN frame could be read ({'; '.join(notes) or f_cut})")
        if can_groups:
            raise CaptureFormatError(f"{path}: its CAN bus-logging groups hold no frame")
        raise CaptureFormatError(f"{path}: no CAN_DataFrame bus-logging group in this MDF file"
                                 + (f" ({other_bus} records of other bus events)" if other_bus else ""))
    if other_bus:
        rep.counts["records of other (non-CAN) bus events"] = other_bus
    fr = Frames.concat(parts) if len(parts) > 1 else parts[0]
    pos = np.concatenate(positions)
    t = fr.timestamp_s
    if len(parts) > 1 or (t.size > 1 and (np.diff(t) < 0).any()):
        order = np.lexsort((pos, t))
        fr = fr.take(order)
    fr.source = str(path)
    fr.lines_read = len(fr)
    fr.skipped = rep
    ended = "; ".join(dict.fromkeys(notes)) or f_cut
    fr.ended_early = ended
    if strict and (rep.total or ended):
        raise CaptureFormatError(f"{path}: {rep.describe() if rep.total else 'the file ends early, ' + ended} ({option('strict', 'True')})")
    return fr


def _vlsd_records(data: np.ndarray, runs: list, idsz: int, damaged=()):
    """The records of a VLSD channel group (uint32 length + bytes, the id stripped) joined into a
    signal-data stream: a VLSD channel's offsets index this stream. A run's records all have one
    length (the walk checked it), so each run is one strided view, copied once. After a damaged
    stretch (``damaged``: where the walk skipped one) the offsets no longer count from this
    stream's start: a :class:`_Regions` then places each undamaged stretch."""
    parts = [np.lib.stride_tricks.as_strided(data[r[0] + idsz:], shape=(r[2], r[4] - idsz), strides=(r[1], 1)).ravel()
             for r in runs]
    stream = np.concatenate(parts) if parts else np.zeros(0, np.uint8)
    if not len(damaged) or not runs:
        return stream
    # each record's start in the stream, and the region (stretch between damages) it lies in
    starts = np.concatenate([r[0] + r[1] * np.arange(r[2], dtype=np.int64) for r in runs])
    sizes = np.concatenate([np.full(r[2], r[4] - idsz, np.int64) for r in runs])
    within = np.concatenate([[0], np.cumsum(sizes)[:-1]])  # each record's position in the stream
    dam = np.asarray(damaged, np.int64)
    return _Regions(stream, starts, within, np.searchsorted(dam, starts), dam)


class _Regions:
    """A VLSD stream whose records come from several undamaged stretches of an unsorted data
    block: within a stretch the records lie back to back as the writer counted them, between two
    stretches some are lost. ``locate`` places each stretch where the frames' own offsets say: a
    frame's VLSD record is written beside it (loggers write each frame's two records together), so
    the offset most frames of the stretch give for their nearest VLSD record is the stretch's."""

    def __init__(self, stream, starts, within, region, damaged):
        self.stream, self.starts, self.within, self.region, self.damaged = stream, starts, within, region, damaged

    def locate(self, offs: np.ndarray, frame_pos: np.ndarray):
        """(the stream, each frame's position in it or -1) for frames at ``frame_pos`` (bytes of
        the data block) with VLSD offsets ``offs``. The first stretch starts the stream (offset 0);
        its frames show whether a frame's VLSD record follows or precedes it, and each later
        stretch is placed by the offset most of its frames give for that neighbour."""
        out = np.full(offs.size, -1, np.int64)
        fr_region = np.searchsorted(self.damaged, frame_pos)
        after = True
        for r in np.unique(self.region):
            rec = self.within[self.region == r]  # stream positions of this stretch's records
            rel = rec - rec[0]
            st = self.starts[self.region == r]
            sel = np.flatnonzero(fr_region == r)
            if sel.size == 0:
                continue
            fp = frame_pos[sel]
            if r == self.region[0] and rec[0] == 0:
                best = 0  # the stream's first stretch: its offsets count from 0
                hit = np.isin(offs[sel], rel)
                if hit.any():
                    k = np.searchsorted(rel, offs[sel][hit])
                    after = bool(np.mean(st[k] > fp[hit]) >= 0.5)
            else:
                j = np.searchsorted(st, fp)
                near = j if after else j - 1
                okn = (near >= 0) & (near < st.size)
                base = offs[sel][okn] - rel[near[okn]]
                if base.size == 0:
                    continue
                vals, counts = np.unique(base, return_counts=True)
                best = int(vals[np.argmax(counts)])
                hit = np.isin(offs[sel] - best, rel)
            out[sel[hit]] = rec[0] + offs[sel[hit]] - best
        return self.stream, out


def _group_frames(f, g: _Group, take, n, groups, vlsd_stream, start, note, take_pos=None) -> tuple:
    """The frames of one CAN group, and which of them are whole (None: all)."""
    leaves = {}
    master = None
    for name, c in _leaves(g.channels):
        if c.cn_type in (2, 3) and c.sync_type in (0, 1):
            master = master or c
            continue
        leaves[name.rsplit(".", 1)[-1] if name.startswith(g.kind + ".") else name] = c
    if "ID" not in leaves:
        raise CaptureFormatError(f"{f.path}: the {g.kind} group has no ID channel")

    def ints(name, default=None):
        c = leaves.get(name)
        if c is None:
            return default
        if c.cn_type == 1:
            raise ValueError(f"{name} is variable-length")
        return _field_ints(take, c)

    if master is not None:
        if master.cn_type == 3:  # virtual master: the record index
            t = np.arange(n, dtype=np.float64)
        else:
            t = _field_ints(take, master).astype(np.float64, copy=False)
        cv = master.conversion
        if cv is not None:
            if cv[0] == "unsupported":
                raise ValueError(f"time conversion of type {cv[1]}")
            t = cv[0] + cv[1] * t
    else:
        t = np.zeros(n)
    raw_id = ints("ID")
    raw_id = raw_id.astype(np.uint32) if raw_id.dtype.itemsize > 4 else raw_id.astype(np.uint32, copy=False)  # 32 bits at most
    ide = ints("IDE")
    ide = (raw_id & np.uint32(0x80000000)) != 0 if ide is None else ide.astype(bool)
    # (the arrays the record fields were read into are this call's own: masked and shifted in place)
    ids = np.bitwise_and(raw_id, np.uint32(0x1FFFFFFF), out=raw_id if raw_id.flags.writeable else None)
    bus = ints("BusChannel", np.zeros(n, np.uint8))
    edl = ints("EDL", np.zeros(n, np.uint8)).astype(bool)
    remote = g.kind == "CAN_RemoteFrame"
    dlen = ints("DataLength")
    dlc_code = ints("DLC") if dlen is None or remote else None  # the code only where the length is not given
    if dlen is None and dlc_code is not None:
        code = np.minimum(dlc_code.astype(np.int64), 15)
        dlen = np.where(edl, FD_LEN[code], np.minimum(code, 8))
    db = leaves.get("DataBytes")
    width = 8
    lost = None
    if db is not None and db.cn_type == 1:  # variable-length: offsets into the signal data
        offs = take(db.byte_offset, 8).view("<u8").ravel().astype(np.int64)
        stream = _vlsd_source(f, db, groups, vlsd_stream, note)
        if isinstance(stream, _Regions):  # a damaged unsorted stream: offsets re-based region by region
            stream, offs = stream.locate(offs, take_pos)
        width = 64 if edl.any() else 8
        ln, payload = _vlsd_bytes(stream, offs, 64)
        if (ln > 8).any() and width == 8:
            width = 64
        payload = payload[:, :width]
        if dlen is None:
            dlen = np.maximum(ln, 0)
        else:
            dlen = np.where(ln >= 0, np.minimum(dlen.astype(np.int64), ln), 0)
        if (ln < 0).any():  # its data bytes lie past a cut: the frame is not whole
            lost = ln < 0
            note.append(f"{int(lost.sum())} frames whose data bytes are missing (past the file's end, or in a damaged stretch) are not read")
    elif db is not None:
        nb = db.bit_count // 8
        if dlen is None:
            dlen = np.full(n, nb)
        dl = np.minimum(dlen, np.array(nb, dlen.dtype)) if dlen.dtype.kind == "u" and nb < 256 else np.minimum(dlen.astype(np.int64), nb)
        width = 64 if (edl.any() or (dl > 8).any()) else 8
        k = min(width, nb)
        payload = take(db.byte_offset, k)
        if k < width:
            payload = np.concatenate([payload, np.zeros((n, width - k), np.uint8)], axis=1)
        dlen = dl
        # bytes past the frame's length are zero in Frames
        short = np.flatnonzero(dl < width)
        if short.size:
            payload[short[:, None], np.arange(width)[None, :]] *= (np.arange(width)[None, :] < dl[short, None])
    else:
        payload = np.zeros((n, 8), np.uint8)
        if dlen is None:
            dlen = np.zeros(n)
    dlen = np.asarray(dlen)
    if lost is not None:
        dlen = np.where(lost, 0, dlen)
    err = g.kind == "CAN_ErrorFrame"
    if remote:  # no data; its length is the one it asks for (DLC: python-can's writer leaves DataLength 0)
        payload[:] = 0
        if dlc_code is not None:
            dlen = np.minimum(dlc_code.astype(np.int64), 8)
    lo, hi = (int(bus.min()), int(bus.max())) if n and bus.dtype.kind in "iu" else (0, 1 << 20)
    if not n:
        ubus, codes = np.zeros(0, np.int64), np.zeros(0, np.int16)
    elif hi - lo < 16:  # a few bus numbers (a logger's 1-4): each one's frames found by a comparison, no table
        ubus = np.array([b for b in range(lo, hi + 1) if b in (lo, hi) or (bus == b).any()], np.int64)
        codes = np.zeros(n, np.int16)
        for code, b in enumerate(ubus[1:], 1):
            np.copyto(codes, np.int16(code), where=bus == b)
    elif bus.dtype.kind == "u" and hi < 4096:  # bus numbers: a table, not a search
        cnt = np.bincount(bus)
        ubus = np.flatnonzero(cnt)
        lut = np.zeros(cnt.size, np.int16)
        lut[ubus] = np.arange(ubus.size, dtype=np.int16)
        codes = lut[bus]
    else:
        ubus = np.unique(bus)
        codes = np.searchsorted(ubus, bus).astype(np.int16) if ubus.size > 1 else np.zeros(n, np.int16)
    t = np.add(t, start, out=t if t.flags.writeable and t.dtype == np.float64 else None)
    fr = build_frames(t, codes, [f"CAN{int(b)}" for b in ubus], ids, ide, edl, np.full(n, err), np.full(n, remote),
                      dlen if dlen.dtype == np.uint8 else np.clip(dlen, 0, 255).astype(np.uint8), payload, lines_read=n,
                      source=str(f.path))
    return fr, (None if lost is None else ~lost)


def _vlsd_source(f, c: _Channel, groups, vlsd_stream, note) -> np.ndarray:
    """The signal-data stream a VLSD channel's offsets index: its SD (DZ, DL, HL) blocks, or the
    records of the VLSD channel group its data link names."""
    if not c.data_link:
        return np.zeros(0, np.uint8)
    if c.data_link in vlsd_stream:
        return vlsd_stream[c.data_link]
    bid = f.block(c.data_link)[0]
    if bid == b"##CG":
        return np.zeros(0, np.uint8)  # a VLSD group of another (sorted) data group: not a layout bus loggers use
    return _stream(f, c.data_link, (b"##SD",), note)
