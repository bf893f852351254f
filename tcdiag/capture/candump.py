"""candump captures, parsed whole-file with numpy (no Python loop per line).

Two formats:

* ``candump -l`` log files: ``(1635188455.020850) can0 18F00E00#821639C4FFFFFFFF [R|T]``, CAN FD as
  ``123##<flags><data>``, remote frames ``123#R`` (optionally ``#R<len>``), error frames with the
  CAN_ERR_FLAG (0x20000000) in an 8-digit id, classic frames with a ``_<dlc>`` suffix.
* candump screen output: ``  can0  18F00E00   [8]  82 16 39 C4 FF FF FF FF`` with or without a
  ``-t`` timestamp (``-ta``/``-tz`` seconds, ``-td`` deltas, ``-tA`` date and time).

The log parser reads the file in chunks that end at a newline (so files larger than memory stream
through), locates each line's delimiters with vectorized searches, and converts hex and decimal
fields by gathering fixed-width windows of bytes. Lines that do not parse are skipped and counted by
reason with their line numbers; nothing around them is lost.
"""

from __future__ import annotations

import bz2
import gzip
import io
import lzma
import os
import re
from pathlib import Path

import numpy as np

from ..errors import CaptureFormatError, option
from .frames import Frames, SkipReport, build_frames

CHUNK_BYTES = 1 << 20
FD_LENGTHS = np.zeros(65, dtype=bool)
FD_LENGTHS[[0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64]] = True

_HEX = np.full(256, 255, dtype=np.uint8)
for _i, _c in enumerate(b"0123456789"):
    _HEX[_c] = _i
for _i, _c in enumerate(b"abcdef"):
    _HEX[_c] = 10 + _i
    _HEX[_c - 32] = 10 + _i
_DIGIT = np.full(256, 255, dtype=np.uint8)
for _i, _c in enumerate(b"0123456789"):
    _DIGIT[_c] = _i

SP, HASH, DOT, LPAR, RPAR, NL, CR = 32, 35, 46, 40, 41, 10, 13
POW10_12 = 10.0 ** np.arange(11, -1, -1)
POW10_9 = 10.0 ** np.arange(8, -1, -1)
POW16_8 = (16 ** np.arange(7, -1, -1)).astype(np.uint64)


def _first_at_or_after(sorted_pos: np.ndarray, q: np.ndarray, k: int = 0) -> np.ndarray:
    """The k-th element of sorted_pos at or after each q (sentinel-padded: never out of range)."""
    i = np.searchsorted(sorted_pos, q) + k
    return sorted_pos[np.minimum(i, sorted_pos.size - 1)]


def _gather(buf: np.ndarray, pos: np.ndarray, width: int, valid_lo=None, valid_hi=None, fill=48):
    """Bytes buf[pos + j] for j < width as an (n, width) array; outside [valid_lo, valid_hi) -> fill."""
    idx = pos[:, None] + np.arange(width)
    ok = np.ones(idx.shape, dtype=bool)
    if valid_lo is not None:
        ok &= idx >= valid_lo[:, None]
    if valid_hi is not None:
        ok &= idx < valid_hi[:, None]
    out = buf[np.clip(idx, 0, buf.size - 1)]
    out[~ok] = fill
    return out, ok


def parse_log_chunk(b, first_line: int, final: bool, prefer_width: int = 8, padded=None):
    """Parse one chunk of ``candump -l`` text. Returns (Frames, line_count).

    ``padded``, when given, is the chunk's bytes followed by at least 32 zero bytes (see
    :func:`_iter_buffers`), so fields can be read as 8-byte words past a line's end; otherwise
    the chunk is copied once with padding.
    """
    rep = SkipReport()
    buf = b if isinstance(b, np.ndarray) else np.frombuffer(b, dtype=np.uint8)
    if buf.size == 0:
        return None, 0
    truncated = buf[-1] != NL
    if truncated:
        buf = np.concatenate([buf, np.array([NL], np.uint8)])
        padded = None
    if padded is None:
        padded = np.concatenate([buf, np.zeros(32, np.uint8)])
        buf = padded[: buf.size]
    words = _words(padded)
    ends = np.flatnonzero(buf == NL)
    n_lines = ends.size
    starts = np.empty_like(ends)
    starts[0] = 0
    starts[1:] = ends[:-1] + 1
    m = n_lines - 1 if truncated else n_lines
    # the common line first, on raw line ends: CR line ends, blank and odd lines all fall through
    fast, fv = _parse_fast(padded, words, starts[:m], ends[:m])
    if fv is not None and fv["ts"].size == n_lines:
        parts = [(first_line + 1, fv)]  # every line: numbered consecutively, no array needed
    else:
        line_no = first_line + np.arange(n_lines) + 1
        parts = [(line_no[:m][fast], fv)] if fv is not None else []
        slow = np.flatnonzero(~fast)
        if truncated:
            ls, le = int(starts[-1]), int(ends[-1])
            le -= int(le > ls and buf[le - 1] == CR)
            if le > ls:  # a blank one is no loss
                rep.add("truncated last line", line_no[-1:])
        if slow.size:
            s, e, ln = starts[slow], ends[slow], line_no[slow]
            e = e - ((e > s) & (buf[np.maximum(e - 1, 0)] == CR))
            keep = e > s  # blank lines: ignored without counting
            if not keep.all():
                s, e, ln = s[keep], e[keep], ln[keep]
            if s.size:
                gv = _parse_generic(buf, s, e, ln, rep, prefer_width)
                if gv is not None:
                    parts.append((gv.pop("ln"), gv))
    if not parts:
        fr = build_frames(np.zeros(0), np.zeros(0), [], np.zeros(0), np.zeros(0, bool), np.zeros(0, bool), np.zeros(0, bool),
                          np.zeros(0, bool), np.zeros(0), np.zeros((0, prefer_width)), lines_read=n_lines)
        fr.skipped = rep
        fr._line_numbers = np.zeros(0, np.int64)
        return fr, n_lines
    if len(parts) == 1:
        ln_all, v = parts[0]
    else:
        ln_all = np.concatenate([np.arange(p[0], p[0] + p[1]["ts"].size) if np.isscalar(p[0]) else p[0] for p in parts])
        order = np.argsort(ln_all, kind="stable")
        ln_all = ln_all[order]
        width = max(p[1]["data"].shape[1] for p in parts)
        v = {}
        for k in parts[0][1]:
            if k == "data":
                cols = [np.pad(p[1]["data"], ((0, 0), (0, width - p[1]["data"].shape[1]))) for p in parts]
            else:
                cols = [p[1][k] for p in parts]
            v[k] = np.concatenate(cols)[order]
    names, codes = _channel_codes(v["chan_key"], v["chan_len"])
    fr = build_frames(v["ts"], codes, names, v["ids"], v["is_ext"], v["is_fd"], v["is_err"], v["is_rtr"], v["dlc"], v["data"],
                      lines_read=n_lines)
    fr.skipped = rep
    fr._line_numbers = ln_all
    return fr, n_lines


def _words(buf: np.ndarray) -> np.ndarray:
    """Every 8-byte window of buf as a little-endian uint64 (an unaligned strided view, no copy).

    buf must carry at least 24 bytes of zero padding after the text the windows are taken in.
    """
    return np.ndarray(shape=(max(buf.size - 7, 0),), dtype="<u8", buffer=buf, offset=0, strides=(1,))


MAX_LINE_BYTES = 1 << 16  # a candump line is at most ~200 bytes (CAN FD, a long channel name); beyond this it is no line


def _iter_buffers(fh, chunk_bytes: int):
    """Yield (text, padded, final): chunks ending at a newline, read into one reused buffer.

    The text is a view; ``padded`` is the same view with the 32 zero bytes that follow it, so
    8-byte words can be read at any offset inside the text. Nothing is copied but the partial
    line carried to the next chunk. A view is valid until the next iteration.

    A run of more than :data:`MAX_LINE_BYTES` without a newline (a block of NUL bytes, a binary
    file, a decompression bomb) is no line: it is read past without being kept, and yielded as
    ``(None, its length in bytes, final)``, one line to count as skipped. Time stays linear in the
    file and memory bounded, whatever the file holds. A stream with a ``max_skip`` (a decompressing
    one: each byte costs decompression) stops at a run longer than that, and says so in its
    ``ended_early`` (plain files are read past at the disk's speed: what follows is kept).
    """
    max_skip = getattr(fh, "max_skip", None)
    pad = 32
    store = np.zeros(chunk_bytes + MAX_LINE_BYTES + pad, dtype=np.uint8)
    mv = memoryview(store)
    rest = 0
    skipping = 0  # > 0: the bytes of an overlong line read past so far
    while True:
        if skipping:
            n = fh.readinto(mv[: chunk_bytes])
            if not n:
                yield None, skipping, True
                return
            nl = bytes(mv[:n]).find(b"\n")
            if nl < 0:
                skipping += n
                if max_skip is not None and skipping > max_skip:
                    fh.ended_early = fh.ended_early or (
                        f"reading stopped after {fh.pos:,} bytes of text: over {max_skip >> 20} MiB of decompressed text "
                        "without a newline (a decompression bomb, or not a capture)")
                    yield None, skipping, True
                    return
                continue
            yield None, skipping + nl, False
            skipping = 0
            rest = n - nl - 1
            store[:rest] = store[nl + 1: n].copy()
            continue
        n = fh.readinto(mv[rest: rest + chunk_bytes])
        if not n:
            if rest > MAX_LINE_BYTES:
                yield None, rest, True
            elif rest:
                store[rest: rest + pad] = 0
                yield store[:rest], store[: rest + pad], True
            return
        total = rest + n
        lo = max(0, total - MAX_LINE_BYTES)
        cut = bytes(mv[lo: total]).rfind(b"\n")
        if cut < 0:
            if total <= MAX_LINE_BYTES:  # a short read (a pipe): wait for more
                rest = total
                continue
            # no newline in the last MAX_LINE_BYTES: what follows the last newline is no line
            cut = bytes(mv[:lo]).rfind(b"\n")
            skipping = total - cut - 1
            rest = 0
            if cut >= 0:
                store[cut + 1: cut + 1 + pad] = 0
                yield store[: cut + 1], store[: cut + 1 + pad], False
            continue
        cut += lo
        remainder = bytes(mv[cut + 1: total])
        store[cut + 1: cut + 1 + pad] = 0
        yield store[: cut + 1], store[: cut + 1 + pad], False
        store[: len(remainder)] = np.frombuffer(remainder, np.uint8)
        rest = len(remainder)


U = np.uint64
_M0F = U(0x0F0F0F0F0F0F0F0F)
_M01 = U(0x0101010101010101)
_M30 = U(0x3030303030303030)
_MF0 = U(0xF0F0F0F0F0F0F0F0)
_M06 = U(0x0606060606060606)
_M20 = U(0x2020202020202020)
_M80 = U(0x8080808080808080)


def _swar_hex(x):
    """8 ASCII hex characters per uint64 (first character in the low byte) -> (nibbles, valid).

    nibble = (c & 0xF) + 9·bit6(c); a character is valid exactly when re-encoding its nibble gives
    the character back (letters compared in lower case) and the nibble is below 16.
    """
    lo = x & _M0F
    hi = (x >> U(6)) & _M01
    nib = lo + hi * U(9)
    norm = x | (hi << U(5))
    r = nib + _M30 + (((nib + _M06) >> U(4)) & _M01) * U(0x27)
    ok = ((nib & _MF0) == 0) & (r == norm)
    return nib, ok


def _swar_pack(nib):
    """Nibble bytes n0..n7 -> the 4 bytes (n0n1, n2n3, n4n5, n6n7) in the low 32 bits, in order."""
    t = ((nib << U(4)) | (nib >> U(8))) & U(0x00FF00FF00FF00FF)
    t = (t | (t >> U(8))) & U(0x0000FFFF0000FFFF)
    return (t | (t >> U(16))) & U(0x00000000FFFFFFFF)


def _digits8(a):
    """Eight decimal digit values, one per byte (most significant in the low byte) -> the number."""
    v = (a * U(10)) + (a >> U(8))  # bytes 0, 2, 4, 6: two-digit values
    return (((v & U(0x000000FF000000FF)) * U(100 + (1000000 << 32)))
            + (((v >> U(16)) & U(0x000000FF000000FF)) * U(1 + (10000 << 32)))) >> U(32)


def _parse_fast(pb, words, s, e):
    """The common candump -l line, fixed-width timestamp: (1234567890.123456) chan ID#DATA [flag].

    Word-parallel: every field is read as 64-bit words at computed offsets and converted with SWAR
    arithmetic (eight characters per operation); delimiters are checked inside the words already
    read. ``pb`` is the chunk's bytes with at least 32 bytes of padding after the text, ``words``
    its 8-byte windows. Returns (mask of lines it parsed, values); the lines it does not take go
    to the generic parser, which also names what is wrong with bad ones.
    """
    n = s.size
    if n == 0:
        return np.zeros(0, bool), None
    cand = e > s + 24  # shorter lines are never of this form (and the reads below stay in the padding)
    sel = None if cand.all() else np.flatnonzero(cand)
    if sel is not None:
        s, e = s[sel], e[sel]
    w1, w9, w12, cw = words[s + 1], words[s + 9], words[s + 12], words[s + 20]
    # "(" at 0, "." at 11, ") " at 18..19: the last two are bytes of words already read
    ok = (pb[s] == LPAR) & (((w9 >> U(16)) & U(0xFF)) == U(DOT)) & ((w12 >> U(48)) == U(0x2029))
    # channel: up to 7 bytes before the first space of the word at 20
    y = cw ^ _M20
    t = (y - _M01) & ~y & _M80
    low = t & (~t + U(1))  # bit 7 of the first space byte (exact for the lowest zero byte)
    chan_len = (((low >> U(7)) * U(0x0102030405060708)) >> U(56)).astype(np.int64) - 1
    ok &= chan_len >= 1
    ck = cw & ((low >> U(7)) - U(1))  # the name's bytes
    p_id = s + 21 + chan_len
    iw = words[p_id]
    std = ((iw >> U(24)) & U(0xFF)) == U(HASH)
    ok &= std | (pb[p_id + 8] == HASH)
    id_len = 8 - 5 * std.view(np.int8).astype(np.int64)
    tail = pb[e - 1]
    ok &= (tail != CR) & (tail != SP)  # CR line ends (the generic parser strips them), trailing blanks
    has_flag = pb[e - 2] == SP
    tok_end = e - 2 * has_flag.view(np.int8).astype(np.int64)
    d0 = p_id + id_len + 1
    nchar = tok_end - d0
    first = pb[d0]
    ok &= (nchar >= 0) & (nchar <= 16) & ((nchar & 1) == 0) & (first != HASH) & (first != ord("R"))
    if not ok.all():
        keep = np.flatnonzero(ok)
        sel = keep if sel is None else sel[keep]
        w1, w9, w12, ck, chan_len, iw, std, id_len, d0, nchar = (
            x[keep] for x in (w1, w9, w12, ck, chan_len, iw, std, id_len, d0, nchar))
    if sel is not None:
        cand = np.zeros(n, bool)
        cand[sel] = True
    # timestamp "(DDDDDDDDDD.FFFFFF)": digits 0-7, then digits 8-9 followed by the six fraction digits
    a = w1 ^ _M30
    b = ((w9 & U(0xFFFF)) | (w12 << U(16))) ^ _M30
    good = ((a | b | (a + _M06) | (b + _M06)) & _MF0) == 0  # every byte a digit 0..9
    us = _digits8(a) * U(100_000_000) + _digits8(b)
    ts = us.astype(np.float64) / 1e6  # exact decimal -> nearest double, as float("...") gives
    # identifier: 3 or 8 hex characters; a 3-character one moved to the top of the word behind '0's
    iw = np.where(std, (iw << U(40)) | U(0x0000003030303030), iw)
    inib, iok = _swar_hex(iw)
    good &= iok
    u = _swar_pack(inib)
    raw_id = ((u & U(0xFF)) << U(24)) | ((u & U(0xFF00)) << U(8)) | ((u >> U(8)) & U(0xFF00)) | (u >> U(24))
    # data: up to 16 hex characters in two words, the unused tail masked to '0'
    x0 = words[d0]
    x1 = words[d0 + 8]
    if not (nchar == 16).all():
        m0, m1 = _LEN_MASK[np.minimum(nchar, 8)], _LEN_MASK[np.maximum(nchar - 8, 0)]
        x0 = (x0 & m0) | (_M30 & ~m0)
        x1 = (x1 & m1) | (_M30 & ~m1)
    n0, ok0 = _swar_hex(x0)
    n1, ok1 = _swar_hex(x1)
    good &= ok0 & ok1
    data64 = _swar_pack(n0) | (_swar_pack(n1) << U(32))
    data = data64.view(np.uint8).reshape(data64.size, 8)
    if not good.all():
        cand[np.flatnonzero(cand)[~good]] = False
        keep = np.flatnonzero(good)
        ts, raw_id, data, chan_len, id_len, nchar, ck = (x[keep] for x in (ts, raw_id, data, chan_len, id_len, nchar, ck))
    is_err = (id_len == 8) & ((raw_id & U(0x20000000)) != 0)
    k = ts.size
    vals = {
        "ts": ts, "ids": (raw_id & U(0x1FFFFFFF)).astype(np.uint32), "is_ext": (id_len == 8) & ~is_err,
        "is_fd": np.zeros(k, bool), "is_err": is_err, "is_rtr": np.zeros(k, bool), "dlc": (nchar // 2).astype(np.uint8),
        "data": data, "chan_key": ck, "chan_len": chan_len,
    }
    return cand, vals


_LEN_MASK = np.array([(1 << (8 * k)) - 1 if k < 8 else 0xFFFFFFFFFFFFFFFF for k in range(9)], dtype=np.uint64)


def _channel_codes(keys: np.ndarray, lens: np.ndarray):
    """Channel names and codes from 8-byte keys (few distinct values: peel them off one by one)."""
    n = keys.size
    codes = np.zeros(n, np.int16)
    names: list = []
    todo = None
    i = 0
    while n:
        k = keys[i]
        same = keys == k
        names.append(int(k).to_bytes(8, "little")[: int(lens[i])].decode("ascii", "replace"))
        if todo is None and same.all():
            break
        codes[same] = len(names) - 1
        todo = ~same if todo is None else (todo & ~same)
        if not todo.any():
            break
        i = int(np.argmax(todo))
        if len(names) > 32000:
            raise CaptureFormatError("more than 32000 distinct channel names: this is not a candump log")
    return names, codes


def _parse_generic(buf, s, e, ln, rep, prefer_width):
    """Any candump -l line (variable timestamp width, FD, remote, error frames); explains bad lines."""
    lo = int(s.min())
    buf = buf[lo: int(e.max()) + 1]  # only the span of the lines handed over is searched
    s = s - lo
    e = e - lo
    sent = np.array([buf.size + 16] * 4, dtype=np.int64)
    sp = np.concatenate([np.flatnonzero(buf == SP), sent])
    s1 = _first_at_or_after(sp, s, 0)
    s2 = _first_at_or_after(sp, s, 1)
    s3 = _first_at_or_after(sp, s, 2)
    s4 = _first_at_or_after(sp, s, 3)
    has_flag = s3 < e
    tok_end = np.where(has_flag, s3, e)
    ok = (buf[s] == LPAR) & (s1 < e) & (s2 < e) & (s4 >= e) & (s1 > s + 2) & (s2 > s1 + 1) & (tok_end > s2 + 2)
    ok &= buf[np.clip(s1 - 1, 0, buf.size - 1)] == RPAR
    ok &= ~has_flag | (e == s3 + 2)  # the direction flag is one character
    bad = ~ok
    if bad.any():
        rep.add("malformed line", ln[bad])
        s, e, ln, s1, s2, tok_end = s[ok], e[ok], ln[ok], s1[ok], s2[ok], tok_end[ok]
    # -- timestamp ------------------------------------------------------------------------
    dots = np.concatenate([np.flatnonzero(buf == DOT), sent])
    d = _first_at_or_after(dots, s)
    ts_ok = (d < s1 - 1) & (d > s + 1) & (d - s - 1 <= 12) & (s1 - 1 - d - 1 <= 9) & (s1 - 1 - d - 1 >= 1)
    ichars, _ = _gather(buf, d - 12, 12, valid_lo=s + 1, valid_hi=d)
    fchars, _ = _gather(buf, d + 1, 9, valid_lo=d + 1, valid_hi=s1 - 1)
    idig = _DIGIT[ichars]
    fdig = _DIGIT[fchars]
    ts_ok &= (idig != 255).all(axis=1) & (fdig != 255).all(axis=1)
    nf = (s1 - 1) - (d + 1)
    # -- frame token: id '#' data ---------------------------------------------------------
    hashes = np.concatenate([np.flatnonzero(buf == HASH), sent])
    h = _first_at_or_after(hashes, s2)
    id_len = h - (s2 + 1)
    fr_ok = (h < tok_end) & ((id_len == 3) | (id_len == 8))
    idc, _ = _gather(buf, h - 8, 8, valid_lo=s2 + 1, valid_hi=h)
    idn = _HEX[idc]
    fr_ok &= (idn != 255).all(axis=1)
    after = buf[np.minimum(h + 1, buf.size - 1)]
    is_fd = (after == HASH) & (h + 1 < tok_end)
    is_rtr = (after == ord("R")) & ~is_fd & (h + 1 < tok_end)
    data_start = np.where(is_fd, h + 3, h + 1)
    data_end = tok_end.copy()
    # classic frames may carry a raw DLC 9..F as "_X"
    us = (~is_fd) & (data_end - data_start >= 2) & (buf[np.maximum(data_end - 2, 0)] == ord("_"))
    data_end = np.where(us, data_end - 2, data_end)
    nchar = data_end - data_start
    rtr_len_char = buf[np.minimum(h + 2, buf.size - 1)]
    rtr_len = np.where(is_rtr & (tok_end == h + 3), _DIGIT[rtr_len_char].astype(np.int64), 0)
    rtr_ok = is_rtr & ((tok_end == h + 2) | ((tok_end == h + 3) & (rtr_len <= 8)))
    nbytes = np.where(is_rtr, rtr_len, nchar // 2)
    len_ok = np.where(is_rtr, rtr_ok, (nchar % 2 == 0) & (nchar >= 0) & np.where(is_fd, (nbytes <= 64), nbytes <= 8))
    len_ok &= np.where(is_fd, FD_LENGTHS[np.clip(nbytes, 0, 64)] & (tok_end >= h + 3), True)
    width = 64 if is_fd.any() else prefer_width
    dchars, dvalid = _gather(buf, data_start, 2 * width, valid_lo=data_start, valid_hi=np.where(is_rtr, data_start, data_end))
    dn = _HEX[dchars]
    hex_ok = ((dn != 255) | ~dvalid).all(axis=1)
    if is_fd.any():
        hex_ok &= np.where(is_fd, _HEX[buf[np.minimum(h + 2, buf.size - 1)]] != 255, True)
    # -- verdicts -------------------------------------------------------------------------
    reasons = (("bad timestamp", ~ts_ok), ("bad identifier", ts_ok & ~fr_ok),
               ("DLC/length mismatch", ts_ok & fr_ok & ~len_ok), ("non-hex data", ts_ok & fr_ok & len_ok & ~hex_ok))
    good = ts_ok & fr_ok & len_ok & hex_ok
    for reason, m in reasons:
        if m.any():
            rep.add(reason, ln[m])
    if not good.all():
        sel = np.flatnonzero(good)
        (idig, fdig, nf, idn, is_fd, is_rtr, nbytes, dn, dvalid, s1, s2, s, ln) = (
            a[sel] for a in (idig, fdig, nf, idn, is_fd, is_rtr, nbytes, dn, dvalid, s1, s2, s, ln))
        id_len = id_len[sel]
    # values
    ipart = idig.astype(np.float64) @ POW10_12
    fpart = fdig.astype(np.float64) @ POW10_9  # nanoseconds
    if nf.size and nf.max() <= 6:
        ts = (ipart * 1e6 + np.round(fpart / 1000.0)) / 1e6  # exact decimal -> nearest double
    else:
        ts = ipart + fpart / 1e9
    raw_id = (idn.astype(np.uint64) @ POW16_8).astype(np.uint64)
    is_err = (id_len == 8) & ((raw_id & np.uint64(0x20000000)) != 0)
    is_ext = (id_len == 8) & ~is_err
    ids = np.where(is_err, raw_id & np.uint64(0x1FFFFFFF), raw_id & np.uint64(0x1FFFFFFF)).astype(np.uint32)
    dn = np.where(dvalid, dn, 0)
    data = ((dn[:, 0::2] << 4) | dn[:, 1::2]).astype(np.uint8)
    # channel key: first 8 bytes of the name (longer names are cut to 8 for the key, kept in full below)
    clen = s2 - s1 - 1
    words = _words(buf)
    ck = words[s1 + 1] & _LEN_MASK[np.minimum(clen, 8)]
    return {"ts": ts, "ids": ids, "is_ext": is_ext, "is_fd": is_fd, "is_err": is_err, "is_rtr": is_rtr,
            "dlc": nbytes.astype(np.uint8), "data": data, "chan_key": ck, "chan_len": np.minimum(clen, 8), "ln": ln}


class _Stream:
    """A readable capture stream that closes its file (as a context manager too)."""

    ended_early = ""

    def close(self):
        """Close the underlying file."""
        self.fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *a):
        self.close()


class TolerantStream(_Stream):
    """A decompressing stream that ends, instead of raising, where a cut or corrupt file ends.

    A logger that loses power leaves a compressed file without its end marker (or with a torn last
    block); Python's readers raise on the read that reaches the cut, and a buffered read loses the
    text decompressed before it. Reading with ``read1`` in small pieces keeps every byte the
    decompressor produced; the error is kept in :attr:`ended_early` for the report.
    """

    def __init__(self, fh, path, raw=None):
        self.fh, self.path, self.raw = fh, path, raw
        self.ended_early = ""
        self.pos = 0
        self._read1 = getattr(fh, "read1", None)
        self.max_skip = MAX_SKIP_DECOMPRESSED

    def close(self):
        """Close the decompressor and the compressed file under it."""
        self.fh.close()
        if self.raw is not None:
            self.raw.close()

    def _bomb(self, out_bytes: int) -> bool:
        """True (and the reason kept) once the text is over MAX_RATIO times the compressed bytes
        read, past RATIO_MIN_BYTES: no capture compresses like that (a log of one frame repeated
        every millisecond: 108:1 with xz -9, 20:1 gzip), a decompression bomb does (1,000:1 gzip of
        NUL bytes, far more with xz)."""
        if self.raw is None or out_bytes < RATIO_MIN_BYTES:
            return False
        try:
            cin = self.raw.tell()
        except (OSError, ValueError):
            return False
        if out_bytes <= MAX_RATIO * max(cin, 1):
            return False
        self.ended_early = (f"reading stopped after {out_bytes:,} bytes of text from {cin:,} compressed bytes: a decompression "
                            f"ratio over {MAX_RATIO}:1 is no capture (a decompression bomb?)")
        return True

    def readinto(self, mv) -> int:
        """Fill ``mv`` with decompressed bytes; 0 at the end of the stream or where it was cut."""
        if self.ended_early:
            return 0
        n, want = 0, len(mv)
        while n < want:
            try:
                b = self._read1(min(want - n, 1 << 16)) if self._read1 else self.fh.read(min(want - n, 1 << 16))
            except Exception as e:  # EOFError at a cut, OSError/zlib.error/lzma.LZMAError on a torn block
                self.ended_early = f"after {self.pos + n:,} bytes of text: {type(e).__name__}: {e}"
                break
            if not b:
                break
            mv[n: n + len(b)] = b
            n += len(b)
            if self._bomb(self.pos + n):
                break
        self.pos += n
        return n

    def read_text(self) -> bytes:
        """All the decompressed text, as :meth:`read`, but a run of more than ``max_skip`` bytes
        without a newline ends it (kept up to the last newline, said in ``ended_early``)."""
        chunks, since_nl = [], 0
        while True:
            buf = bytearray(1 << 20)
            k = self.readinto(memoryview(buf))
            if not k:
                break
            b = bytes(buf[:k])
            nl = b.rfind(b"\n")
            since_nl = k - nl - 1 if nl >= 0 else since_nl + k
            if since_nl > self.max_skip:
                chunks.append(b[: nl + 1] if nl >= 0 else b"")
                text = b"".join(chunks)
                cut = text.rfind(b"\n") + 1
                self.ended_early = self.ended_early or (
                    f"reading stopped after {self.pos:,} bytes of text: over {self.max_skip >> 20} MiB of decompressed text "
                    "without a newline (a decompression bomb, or not a capture)")
                return text[:cut]
            chunks.append(b)
        return b"".join(chunks)

    def read(self, size: int = -1) -> bytes:
        """Up to ``size`` decompressed bytes (all with -1), stopping quietly where the stream was cut."""
        if size is not None and size >= 0:
            buf = bytearray(size)
            k = self.readinto(memoryview(buf))
            return bytes(buf[:k])
        chunks = []
        while True:
            buf = bytearray(1 << 20)
            k = self.readinto(memoryview(buf))
            if not k:
                break
            chunks.append(bytes(buf[:k]))
        return b"".join(chunks)


def is_compressed(path: Path) -> bool:
    """True if the file starts with gzip, xz or bzip2 magic bytes."""
    return _codec(path) is not None


class _Plain(_Stream):
    """An uncompressed file as the readers use it: no decompressor, nothing to tolerate."""

    def __init__(self, path):
        self.fh = open(path, "rb")
        self.readinto, self.read = self.fh.readinto, self.fh.read


MAX_SKIP_DECOMPRESSED = 64 << 20  # a decompressed run without a newline this long ends the reading (see _iter_buffers)
MAX_RATIO = 500  # text bytes per compressed byte beyond which reading stops (see TolerantStream._bomb)
RATIO_MIN_BYTES = 64 << 20  # ... checked once this much text has come out


def open_tolerant(path: Path):
    """A compressed capture in a :class:`TolerantStream` (its compressed bytes counted, for the
    ratio check); a plain one as it is."""
    codec = _codec(path)
    if codec is None:
        return _Plain(path)
    raw = open(path, "rb")
    try:
        if codec == "gzip":
            dec = gzip.GzipFile(fileobj=raw, mode="rb")
        elif codec == "xz":
            dec = lzma.LZMAFile(raw)
        else:
            dec = bz2.BZ2File(raw)
    except BaseException:
        raw.close()
        raise
    return TolerantStream(dec, path, raw)


def _codec(path) -> str | None:
    """'gzip', 'xz' or 'bz2' by the file's magic bytes; None for a plain file."""
    with open(path, "rb") as f:
        magic = f.read(6)
    if magic[:2] == b"\x1f\x8b":
        return "gzip"
    if magic == b"\xfd7zXZ\x00":
        return "xz"
    if magic[:3] == b"BZh":
        return "bz2"
    return None


def open_maybe_gzip(path: Path):
    """Open a capture for reading, decompressing gzip, xz or bzip2 by their magic bytes."""
    codec = _codec(path)
    if codec == "gzip":
        return gzip.open(path, "rb")
    if codec == "xz":
        return lzma.open(path, "rb")
    if codec == "bz2":
        return bz2.open(path, "rb")
    return open(path, "rb")


SPLIT_MIN_BYTES = 16 << 20  # below this a second process costs more than it saves
MAIN_SHARE = 1.25  # the reading process's range against a worker's (1.0): see _parse_split


def read_candump_log(path: str | Path, strict: bool = False, chunk_bytes: int = CHUNK_BYTES,
                     workers: int | None = None, on_read=None) -> Frames:
    """Read a ``candump -l`` log (plain, gzip, xz or bzip2) into a :class:`Frames` table.

    The file streams through one reused buffer chunk by chunk, so memory follows the frames it
    yields, not the file. An uncompressed log of at least :data:`SPLIT_MIN_BYTES` is split at line
    boundaries across ``workers`` processes (this one parses the first range; the frames, line
    numbers and skip reports are joined in file order before the clock repair, so the result is the
    one process's exactly). ``workers=None``: one per core (up to 8) in the ``tcdiag`` command's own
    main process; 1 (no child processes) in a library caller's and in any worker process. Threads were measured and gain 20 %:
    numpy's many small operations hold the GIL between them. ``on_read()`` is called once this
    process has parsed its share (see :func:`tcdiag.capture.read_capture`).
    """
    path = Path(path)
    n = _split_workers(path, workers)
    if n > 1:
        return _finish(_parse_split(path, n, chunk_bytes, on_read), path, strict)
    with open_tolerant(path) as fh:
        parts = parse_log_stream(fh, chunk_bytes, arena=_arena_for(path) if isinstance(fh, _Plain) else None)
    if on_read is not None:
        on_read()
    fr = _finish(parts, path, strict, ended_early=fh.ended_early)
    return fr


def _split_workers(path: Path, workers: int | None) -> int:
    """How many processes read this log: 1 unless it is plain, big enough and cores are there."""
    from .._tuning import FAST_CLI

    if workers is None:
        # the command's own main process only: a worker of a pool, batch or Dask cluster (a child
        # process, often daemonic: it may not fork) already has its share of the cores
        import multiprocessing as mp

        workers = min(os.cpu_count() or 1, 8) if FAST_CLI and mp.parent_process() is None else 1
    if workers <= 1:
        return 1
    try:
        size = path.stat().st_size
    except OSError:
        return 1
    if size < SPLIT_MIN_BYTES or _codec(path) is not None:
        return 1
    return max(1, min(workers, size // (SPLIT_MIN_BYTES // 2)))


def _lines_before(path, lo: int) -> int:
    """Newlines in the file's bytes [0, lo) (counted in a memory map of the page cache: no copy)."""
    import mmap

    if lo <= 0:
        return 0
    with open(path, "rb") as f:
        mm = mmap.mmap(f.fileno(), lo, access=mmap.ACCESS_READ)
    n = 0
    try:
        buf = np.frombuffer(mm, np.uint8)
        nl = np.empty(min(lo, 4 << 20), bool)
        for a in range(0, lo, nl.size):
            k = min(nl.size, lo - a)
            np.equal(buf[a: a + k], NL, out=nl[:k])
            n += int(np.count_nonzero(nl[:k]))
        del buf  # no view left on the map when it closes
    finally:
        mm.close()
    return n


def _range_worker(path, lo: int, hi: int, chunk_bytes: int, shm: str | None = None, arena: str | None = None,
                  arena_rows: int = 0) -> dict:
    """A child process's range of the log. With ``arena`` (the parent's /dev/shm file, see
    :class:`_Arena`) its frames are written there, from the row of its first line on (the lines
    before it: an upper bound of the frames before it, exact where no line was skipped), and only
    where they lie comes back; else, or where they do not fit (CAN FD), they are shipped back (see
    tcdiag._procs.ship) in the /dev/shm file ``shm`` the parent named."""
    from .._procs import ship

    room, start = None, 0
    if arena is not None:
        start = _lines_before(path, lo)
        try:
            room = _Arena(arena_rows, arena)
        except (OSError, ValueError):
            room = None
    r = _ByteRange(path, lo, hi)
    try:
        parts = parse_log_stream(r, chunk_bytes, arena=room, start=start)
    finally:
        r.close()
    if room is not None and (not parts or (len(parts) == 1 and getattr(parts[0], "_arena", None) is not None)):
        p = parts[0] if parts else room.part(start, start, [])
        res = {"rows": (start, start + len(p)), "channels": list(p.channels), "lines_read": p.lines_read,
               "skipped": (dict(p.skipped.counts), dict(p.skipped.first_lines))}
        ln = getattr(p, "_line_numbers", None)
        if np.isscalar(ln):
            res["first_line"] = int(ln)
        else:
            ln = _line_numbers(p)
            res["first_line"] = int(ln[0]) if ln.size else 1
            if ln.size and ln[-1] - ln[0] != ln.size - 1:  # lines skipped between rows: every row's line goes back
                res["line"] = ship({"line": ln}, shm)
        return res
    parts = [p for p in parts if p is not None] or [Frames.empty()]
    width = max(p.width for p in parts)
    names: list = []
    for p in parts:
        names += [c for c in p.channels if c not in names]
    ln = [_line_numbers(p) for p in parts]
    n = sum(x.size for x in ln)
    consecutive = n == 0 or bool(ln[-1][-1] - ln[0][0] == n - 1)  # increasing: true only for 1..n in a row
    cols = ("timestamp_s", "arbitration_id", "is_extended", "is_fd", "is_error", "is_remote", "dlc")
    arrays = {c: [getattr(p, c) for p in parts] for c in cols}
    arrays["channel"] = [np.array([names.index(c) for c in p.channels] + [-1], np.int16)[p.channel] for p in parts]
    arrays["data"] = [p.data if p.width == width else np.pad(p.data, ((0, 0), (0, width - p.width))) for p in parts]
    if not consecutive:
        arrays["line"] = ln
    skipped = SkipReport()
    for p in parts:
        skipped.merge(p.skipped)
    return {"arrays": ship(arrays, shm), "channels": names, "lines_read": sum(p.lines_read for p in parts),
            "first_line": int(ln[0][0]) if n else 1, "skipped": (dict(skipped.counts), dict(skipped.first_lines))}


def _parse_split(path: Path, n: int, chunk_bytes: int, on_read=None) -> list:
    """Parts of the whole log in file order, ranges 1..n-1 parsed by child processes meanwhile.
    Every process writes its frames into one /dev/shm arena (:class:`_Arena`) where there is one:
    nothing is shipped back, and the parts lie one after the other, for Frames.concat to take as
    they are."""
    import os

    from .._procs import discard, fork_pool, held, kill_pool, shm_name, sweep_shm, unship

    sweep_shm()  # what a killed command's workers left
    size = path.stat().st_size
    # this process's range is the larger: a forked worker was measured 10-30 % slower on the same
    # bytes (copy-on-write of the memory it shares with this process, most likely), and then ships
    # its arrays; with equal ranges this process waited 0.05-0.15 s for a 4M-frame log's worker
    # (`tcdiag decode` as a process, nine alternating runs: median 1.28 s equal, 1.21 s at 1.25)
    w = [MAIN_SHARE] + [1.0] * (n - 1)
    cuts = [0] + [newline_after(path, int(size * sum(w[:k]) / sum(w))) for k in range(1, n)] + [size]
    shm = [shm_name() for _ in range(1, n)]
    arena_file, arena = shm_name(), None
    pool, futures = None, []
    try:
        if arena_file is not None and _Arena.fits_in(size // MIN_FRAME_LINE + 1, os.path.dirname(arena_file)):
            try:
                arena = _Arena(size // MIN_FRAME_LINE + 1, arena_file, create=True)
            except (OSError, ValueError):
                arena = None
        rows = arena.rows if arena is not None else 0
        with held():  # the workers forked and registered before an interrupt is let through
            pool = fork_pool(n - 1)
            for k in range(1, n):
                futures.append(pool.submit(_range_worker, str(path), cuts[k], cuts[k + 1], chunk_bytes, shm[k - 1],
                                           arena_file if arena is not None else None, rows))
        r = _ByteRange(path, cuts[0], cuts[1])
        try:
            parts = parse_log_stream(r, chunk_bytes, arena=arena)
        finally:
            r.close()
        if on_read is not None:
            on_read()
        offset = sum(p.lines_read for p in parts)
        for f in futures:
            res = f.result()
            if "rows" in res:
                part = arena.part(*res["rows"], res["channels"], res["lines_read"])
                line = unship(res["line"])["line"] if "line" in res else None
            else:
                a = unship(res["arrays"])
                part = Frames(a["timestamp_s"], a["channel"], res["channels"], a["arbitration_id"], a["is_extended"], a["is_fd"],
                              a["is_error"], a["is_remote"], a["dlc"], a["data"], lines_read=res["lines_read"])
                line = a.get("line")
            part._line_numbers = line + offset if line is not None else res["first_line"] + offset
            counts, first = res["skipped"]
            part.skipped.counts = counts
            part.skipped.first_lines = {k: [x + offset for x in v] for k, v in first.items()}
            parts.append(part)
            offset += res["lines_read"]
    except BaseException:
        # an interrupt (Ctrl-C, SIGTERM) or a failure: the workers are stopped now, not waited for,
        # and every /dev/shm file they were given is removed, written or not
        if pool is not None:
            kill_pool(pool)
        for f in futures:
            if f.done() and not f.cancelled() and f.exception() is None:
                discard(f.result().get("arrays"))
                discard(f.result().get("line"))
        for name in shm:
            discard({"file": name})
        raise
    finally:
        if arena_file is not None:
            discard({"file": arena_file})  # the mapping stays, the name goes
    return _close_up(parts) if arena is not None else parts


def _close_up(parts: list) -> list:
    """The arena parts of the split reader, one after the other in the arena: a range that began
    past the last row of the one before (lines skipped before it) is moved down, and every part's
    channel codes point into one list of names (as Frames.concat would make it)."""
    if not parts or any(getattr(p, "_arena", None) is None for p in parts):
        return parts  # a part outside the arena (CAN FD): Frames.concat joins them all
    names: list = []
    for p in parts:
        names += [c for c in p.channels if c not in names]
    arena, end = parts[0]._arena[0], parts[0]._arena[1]
    out = []
    for p in parts:
        _, a, b = p._arena
        if a < end:
            raise RuntimeError("split reader: two ranges' frames overlap in the arena")
        if a > end:
            arena.move(a, b, end)
        q = arena.part(end, end + (b - a), names, p.lines_read)
        if p.channels != names[: len(p.channels)]:
            q.channel[:] = np.array([names.index(c) for c in p.channels] + [-1], np.int16)[q.channel]
        q.skipped, q._line_numbers = p.skipped, getattr(p, "_line_numbers", None)
        out.append(q)
        end += b - a
    return out


def parse_log_stream(fh, chunk_bytes: int = CHUNK_BYTES, arena: "_Arena | None" = None, start: int = 0) -> list:
    """Parse a binary stream of candump -l text chunk by chunk: a list of Frames parts. With an
    ``arena``, the chunks' frames are written into it from row ``start`` on and come back as one
    part of views (a chunk that does not fit, CAN FD payloads or the room used up, is a part of
    its own)."""
    parts, line0 = [], 0
    rows = _ArenaRows(arena, start) if arena is not None else None

    def put(fr):
        nonlocal rows
        if rows is not None:
            if rows.add(fr):
                return
            if rows.written:
                parts.append(rows.part())
            rows = _ArenaRows(arena, rows.pos)
        parts.append(fr)

    for c, padded, final in _iter_buffers(fh, chunk_bytes):
        if c is None:  # an overlong run without a newline: one line, skipped and counted
            line0 += 1
            fr = Frames.empty()
            fr.lines_read = 1
            fr.skipped.add(f"overlong line (over {MAX_LINE_BYTES // 1024} KiB without a newline)", [line0])
            fr._line_numbers = np.zeros(0, np.int64)
            put(fr)
            continue
        fr, n = parse_log_chunk(c, line0, final, padded=padded)
        line0 += n
        if fr is not None:
            put(fr)
    if rows is not None and rows.written:
        parts.append(rows.part())
    return parts


# -- frames written in place: one block of memory for a plain log's frames -----------------------

MIN_FRAME_LINE = 13  # "(1.1) a 123#" and its newline: the shortest line that holds a frame
_ARENA_COLS = (("timestamp_s", np.float64, ()), ("channel", np.int16, ()), ("arbitration_id", np.uint32, ()),
               ("is_extended", np.bool_, ()), ("is_fd", np.bool_, ()), ("is_error", np.bool_, ()), ("is_remote", np.bool_, ()),
               ("dlc", np.uint8, ()), ("data", np.uint8, (8,)))


class _Arena:
    """Room for ``rows`` frames with 8-byte payloads, column by column in one memory mapping. Each
    chunk's frames are copied into it as soon as they are parsed, so no chunk's arrays are kept
    and nothing joins them at the end: the frames' memory is written once (a 4M-frame log read in
    one process: 56.6k -> 28.5k page faults, 0.83-0.88 -> 0.71-0.77 CPU s). The room is an upper
    bound (:data:`MIN_FRAME_LINE` bytes a frame) of which only the pages written cost memory.
    ``path``: a /dev/shm file mapped shared, into which the split reader's processes write their
    ranges (``create``: made here, sparse); without one, private memory."""

    @staticmethod
    def _layout(rows: int):
        """(offset, bytes) of each column for ``rows`` rows, and the mapping's size."""
        import mmap

        page = mmap.PAGESIZE
        offsets, off = [], 0
        for _, dt, shape in _ARENA_COLS:
            nb = rows * np.dtype(dt).itemsize * int(np.prod(shape, dtype=np.int64))
            offsets.append((off, nb))
            off += -(-nb // page) * page  # every column page-aligned
        return offsets, off

    @classmethod
    def fits_in(cls, rows: int, folder: str) -> bool:
        """True when the file system of ``folder`` has room for twice the whole arena: a write into
        a mapped tmpfs file that finds it full is no error but a SIGBUS, so a small /dev/shm (a
        container's 64 MB) is never written this way."""
        import os

        try:
            st = os.statvfs(folder)
        except OSError:
            return False
        return st.f_bavail * st.f_frsize >= 2 * cls._layout(max(int(rows), 1))[1]

    def __init__(self, rows: int, path: str | None = None, create: bool = False):
        import mmap
        import os
        import sys

        self.rows = rows = max(int(rows), 1)
        offsets, off = self._layout(rows)
        if path is None:
            noreserve = getattr(mmap, "MAP_NORESERVE", 0x4000 if sys.platform.startswith("linux") else 0)
            self._mm = mmap.mmap(-1, off, flags=mmap.MAP_PRIVATE | noreserve)
        else:
            fd = os.open(path, os.O_RDWR | (os.O_CREAT | os.O_EXCL if create else 0), 0o600)
            try:
                if create:
                    os.ftruncate(fd, off)
                self._mm = mmap.mmap(fd, off)
            finally:
                os.close(fd)
        buf = np.frombuffer(self._mm, np.uint8)
        self.cols = {name: buf[o: o + nb].view(dt).reshape((rows,) + shape)
                     for (name, dt, shape), (o, nb) in zip(_ARENA_COLS, offsets)}

    def part(self, a: int, b: int, channels: list, lines_read: int = 0) -> Frames:
        """Rows [a, b) as a Frames part of views (``_arena``: where they lie, for Frames.concat)."""
        c = self.cols
        fr = Frames(c["timestamp_s"][a:b], c["channel"][a:b], list(channels), c["arbitration_id"][a:b], c["is_extended"][a:b],
                    c["is_fd"][a:b], c["is_error"][a:b], c["is_remote"][a:b], c["dlc"][a:b], c["data"][a:b],
                    lines_read=lines_read)
        fr._arena = (self, a, b)
        return fr

    def move(self, a: int, b: int, to: int) -> None:
        """Rows [a, b) moved down to row ``to`` (to <= a)."""
        for col in self.cols.values():
            col[to: to + b - a] = col[a:b]  # numpy copies through a buffer where the two overlap


def _arena_for(path: Path) -> "_Arena | None":
    """Private room for the frames of a plain log (None where it cannot be had)."""
    try:
        return _Arena(path.stat().st_size // MIN_FRAME_LINE + 1)
    except (OSError, ValueError, OverflowError):
        return None


class _ArenaRows:
    """Chunks' frames written one after the other into an arena from row ``start`` on, their
    channel codes into one list of names; :meth:`part` gives them back as one part."""

    def __init__(self, arena: _Arena, start: int = 0):
        self.arena, self.start, self.pos = arena, start, start
        self.names: list = []
        self.skipped = SkipReport()
        self.lines_read = 0
        self.written = False
        self._lines: list = []  # (line numbers: first one or array, rows) of each chunk

    def add(self, fr: Frames) -> bool:
        """Write one chunk's frames; False (nothing written) when they do not fit."""
        k = len(fr)
        if fr.width != 8 or self.pos + k > self.arena.rows:
            return False
        if k:
            c, sl = self.arena.cols, slice(self.pos, self.pos + k)
            for nm in fr.channels:
                if nm not in self.names:
                    self.names.append(nm)
            if self.names[: len(fr.channels)] == fr.channels:
                c["channel"][sl] = fr.channel
            else:
                c["channel"][sl] = np.array([self.names.index(x) for x in fr.channels] + [-1], np.int16)[fr.channel]
            for name in ("timestamp_s", "arbitration_id", "is_extended", "is_fd", "is_error", "is_remote", "dlc", "data"):
                c[name][sl] = getattr(fr, name)
            self._lines.append((getattr(fr, "_line_numbers", None), k))
        self.pos += k
        self.skipped.merge(fr.skipped)
        self.lines_read += fr.lines_read
        self.written = True
        return True

    def part(self) -> Frames:
        fr = self.arena.part(self.start, self.pos, self.names, self.lines_read)
        fr.skipped = self.skipped
        fr._line_numbers = self._line_numbers()
        return fr

    def _line_numbers(self):
        """The first line number when the rows' lines follow one another (as parse_log_chunk keeps
        them), else every row's."""
        first, nxt = None, None
        for ln, k in self._lines:
            if not np.isscalar(ln) or (nxt is not None and ln != nxt):
                break
            first = ln if first is None else first
            nxt = ln + k
        else:
            return first if first is not None else np.zeros(0, np.int64)
        return np.concatenate([_line_numbers_of(ln, k) for ln, k in self._lines])


def _line_numbers_of(ln, k: int) -> np.ndarray:
    if ln is None:
        return np.zeros(k, np.int64)
    if np.isscalar(ln):
        return np.arange(ln, ln + k, dtype=np.int64)
    return np.asarray(ln, np.int64)


def _line_numbers(part: Frames) -> np.ndarray:
    """A part's line numbers: kept as an array, or as the first of consecutive ones (an int)."""
    ln = getattr(part, "_line_numbers", None)
    if ln is None:
        return np.zeros(len(part), np.int64)
    if np.isscalar(ln):
        return np.arange(ln, ln + len(part), dtype=np.int64)
    return ln


def _finish(parts, path, strict, ended_early: str = "", kind: str = "candump -l log",
            record: str = "'(time) channel id#data'") -> Frames:
    fr = Frames.concat(parts)
    fr.source = str(path)
    fr.ended_early = ended_early
    if ended_early and strict:
        raise CaptureFormatError(f"{path}: the file ends early, {ended_early} ({option('strict', 'True')})")
    if len(fr):
        from .clock import clean_report, in_order

        if in_order(fr.timestamp_s):
            fr.clock = clean_report()
        else:
            ln = np.concatenate([_line_numbers(p) for p in parts])
            fr = fr.repair_clock(ln)  # every frame kept: re-timed, sorted or re-based, and reported
    if fr.lines_read == 0 and len(fr) == 0 and fr.skipped.total == 0:
        fr.skipped.add("empty file", [0])
    elif len(fr) == 0 and not ended_early and fr.skipped.counts.get("malformed line", 0) >= max(1, fr.lines_read // 2):
        raise CaptureFormatError(f"{path}: not a {kind}: none of its {fr.lines_read:,} lines is a "
                                 f"{record} record ({fr.skipped.describe()}); pass {option('fmt')} if it is another format")
    if strict and fr.skipped.total:
        raise CaptureFormatError(f"{path}: {fr.skipped.describe()} ({option('strict', 'True')})")
    return fr


# -- byte ranges of a big log, for the parallel reader (tcdiag.decode.pipeline.read_wide) --

def line_time_at(path, offset: int) -> float | None:
    """Timestamp of the first complete candump -l line at or after a byte offset."""
    with open(path, "rb") as f:
        f.seek(max(offset - 1, 0))
        block = f.read(8192)
    if offset > 0:
        nl = block.find(b"\n")
        if nl < 0:
            return None
        block = block[nl + 1:]
    m = re.match(rb"\((\d+(?:\.\d+)?)\)", block)
    return float(m.group(1)) if m else None


def newline_after(path, offset: int) -> int:
    """Offset just after the first newline at or after ``offset`` (a line boundary to split at; the
    file's end if none follows: a run without newlines is never cut in two, so it is one skipped
    line, as one process counts it)."""
    with open(path, "rb") as f:
        f.seek(offset)
        pos = offset
        while True:
            block = f.read(1 << 16)
            if not block:
                return pos
            nl = block.find(b"\n")
            if nl >= 0:
                return pos + nl + 1
            pos += len(block)


class _ByteRange:
    """A file object limited to [lo, hi) for the chunked candump reader."""

    def __init__(self, path, lo, hi):
        self.f = open(path, "rb")
        self.f.seek(lo)
        self.left = hi - lo

    def readinto(self, mv):
        if self.left <= 0:
            return 0
        n = self.f.readinto(mv[: min(len(mv), self.left)])
        self.left -= n
        return n

    def close(self):
        self.f.close()


def read_candump_range(path, lo, hi) -> Frames:
    """The frames of bytes [lo, hi) of an uncompressed candump -l log (lo, hi on line boundaries:
    :func:`newline_after`), for readers that split a big file across processes."""
    r = _ByteRange(path, lo, hi)
    try:
        parts = parse_log_stream(r)
    finally:
        r.close()
    return _finish(parts, path, False)



# -- screen output -----------------------------------------------------------------------

_SCREEN_RE = (
    r"^\s*(?:\((?P<ts>[^)]*)\)\s+)?(?P<chan>\S+)\s+(?P<id>[0-9A-Fa-f]{1,8})\s+\[(?P<len>\d{1,2})\]"
    r"(?P<rest>.*)$"
)


def read_candump_screen(path: str | Path, strict: bool = False, time_mode: str = "auto") -> Frames:
    """Read candump's screen output (``candump can0``, ``candump -ta can0``, ...), vectorized with Arrow."""
    import pyarrow as pa
    import pyarrow.compute as pc

    path = Path(path)
    with open_tolerant(path) as fh:
        raw = fh.read_text() if hasattr(fh, "read_text") else fh.read()
        ended = fh.ended_early
    rep = SkipReport()
    truncated = bool(raw) and not raw.endswith(b"\n")
    text = raw.decode("utf-8", "replace")
    lines = pa.array(text.split("\n"))  # C-level split; Arrow does the rest
    if len(lines) and lines[len(lines) - 1].as_py() == "":
        lines = lines.slice(0, len(lines) - 1)
    n_lines = len(lines)
    line_no = np.arange(1, n_lines + 1)
    stripped = pc.utf8_trim_whitespace(lines)
    nonblank = pc.greater(pc.utf8_length(stripped), 0).to_numpy(zero_copy_only=False)
    if truncated and n_lines:
        if nonblank[-1]:
            rep.add("truncated last line", line_no[-1:])
        nonblank[-1] = False
    lines = lines.filter(pa.array(nonblank))
    ln = line_no[nonblank]
    m = pc.extract_regex(lines, _SCREEN_RE)
    valid = m.is_valid().to_numpy(zero_copy_only=False)
    if (~valid).any():
        rep.add("malformed line", ln[~valid])
    m = m.filter(pa.array(valid))
    ln = ln[valid]
    ids_s = m.field("id")
    id_len = pc.utf8_length(ids_s).to_numpy(zero_copy_only=False)
    raw_id = _hex_column(ids_s, 8)
    dlc = pc.cast(m.field("len"), pa.int64()).to_numpy(zero_copy_only=False)
    rest = m.field("rest")
    is_rtr = pc.match_substring(rest, "remote request").to_numpy(zero_copy_only=False)
    hexpart = pc.replace_substring_regex(pc.utf8_trim_whitespace(rest), r"\s+(ERRORFRAME.*|remote request.*)$|^(remote request.*|ERRORFRAME.*)$", "")
    hexpart = pc.replace_substring(hexpart, " ", "")
    hex_len = pc.utf8_length(hexpart).to_numpy(zero_copy_only=False)
    is_fd = pc.match_substring_regex(m.field("len"), r"^\d\d$").to_numpy(zero_copy_only=False) & (dlc > 8)
    width = 64 if (dlc > 8).any() else 8
    data_ok = np.where(is_rtr, True, hex_len == 2 * dlc) & (dlc <= 64) & np.where(dlc > 8, FD_LENGTHS[np.clip(dlc, 0, 64)], True)
    data, hex_ok = _hex_bytes(hexpart, width)
    hex_ok |= is_rtr
    ts_ok, ts = _screen_times(m.field("ts"), time_mode)
    good = data_ok & hex_ok & ts_ok & np.isin(id_len, (3, 8))
    for reason, mm in (("bad timestamp", ~ts_ok), ("bad identifier", ts_ok & ~np.isin(id_len, (3, 8))),
                       ("DLC/length mismatch", ts_ok & ~data_ok), ("non-hex data", ts_ok & data_ok & ~hex_ok)):
        if mm.any():
            rep.add(reason, ln[mm])
    chan = m.field("chan")
    enc = pc.dictionary_encode(chan)
    names = enc.dictionary.to_pylist()
    codes = enc.indices.to_numpy(zero_copy_only=False).astype(np.int16)
    is_err = (id_len == 8) & ((raw_id & 0x20000000) != 0)
    is_ext = (id_len == 8) & ~is_err
    sel = np.flatnonzero(good)
    data = np.where(is_rtr[:, None], 0, data)
    fr = build_frames(ts[sel], codes[sel], names, (raw_id & 0x1FFFFFFF)[sel], is_ext[sel], is_fd[sel], is_err[sel],
                      is_rtr[sel], dlc[sel], data[sel], lines_read=n_lines)
    fr.skipped = rep
    fr._line_numbers = ln[sel]
    return _finish([fr], path, strict, ended_early=ended, kind="candump screen output", record="'channel id [len] data'")


def _hex_column(arr, width: int) -> np.ndarray:
    """Hex strings (≤ width chars) of an Arrow string array -> uint64 (invalid -> high bit set)."""
    import pyarrow.compute as pc

    padded = pc.utf8_lpad(arr, width, "0")
    buf = np.frombuffer(padded.buffers()[2], dtype=np.uint8)
    offs = np.frombuffer(padded.buffers()[1], dtype=np.int32)[padded.offset: padded.offset + len(padded) + 1]
    starts = offs[:-1].astype(np.int64)
    chars = buf[np.clip(starts[:, None] + np.arange(width), 0, max(buf.size - 1, 0))] if buf.size else np.zeros((len(arr), width), np.uint8)
    nib = _HEX[chars]
    bad = (nib == 255).any(axis=1)
    val = (nib.astype(np.uint64) @ (16 ** np.arange(width - 1, -1, -1)).astype(np.uint64)).astype(np.int64)
    return np.where(bad, -1, val)


def _hex_bytes(arr, width: int):
    import pyarrow.compute as pc

    n = len(arr)
    lens = pc.utf8_length(arr).to_numpy(zero_copy_only=False)
    padded = pc.utf8_rpad(arr, 2 * width, "0")
    buf = np.frombuffer(padded.buffers()[2], dtype=np.uint8) if padded.buffers()[2] is not None else np.zeros(1, np.uint8)
    offs = np.frombuffer(padded.buffers()[1], dtype=np.int32)[padded.offset: padded.offset + n + 1].astype(np.int64)
    idx = offs[:-1, None] + np.arange(2 * width)
    chars = buf[np.clip(idx, 0, buf.size - 1)]
    nib = _HEX[chars]
    inrange = np.arange(2 * width)[None, :] < lens[:, None]
    ok = ((nib != 255) | ~inrange).all(axis=1)
    nib = np.where(inrange & (nib != 255), nib, 0)
    data = ((nib[:, 0::2] << 4) | nib[:, 1::2]).astype(np.uint8)
    return data, ok


def _screen_times(ts_field, mode: str):
    import pyarrow as pa
    import pyarrow.compute as pc

    n = len(ts_field)
    present = pc.greater(pc.utf8_length(ts_field), 0).to_numpy(zero_copy_only=False) if n else np.zeros(0, bool)
    if n == 0 or not present.any():
        # no -t option: candump shows no time; frames keep their order at 0 s
        return np.ones(n, bool), np.zeros(n)
    is_date = pc.match_substring_regex(ts_field, r"^\d{4}-\d\d-\d\d \d").to_numpy(zero_copy_only=False)
    ok = present.copy()
    ts = np.full(n, np.nan)
    if is_date.any():
        import pandas as pd

        s = pd.to_datetime(pd.Series(ts_field.to_pylist()), errors="coerce", format="%Y-%m-%d %H:%M:%S.%f")
        v = ((s - pd.Timestamp("1970-01-01")) / pd.Timedelta(seconds=1)).to_numpy(dtype=float, na_value=np.nan)
        good = ~s.isna().to_numpy()
        ts = np.where(is_date & good, v, ts)
        ok &= ~is_date | good
    num = ~is_date & present
    if num.any():
        # Arrow's string -> double cast is strict: map invalid strings to null first
        valid_num = pc.match_substring_regex(ts_field, r"^\s*\d+(\.\d+)?\s*$").to_numpy(zero_copy_only=False)
        use = num & valid_num
        cleaned = pc.if_else(pa.array(use), pc.utf8_trim_whitespace(ts_field), pa.scalar(None, pa.string()))
        vals = pc.cast(cleaned, pa.float64()).to_numpy(zero_copy_only=False)
        ts = np.where(use, vals, ts)
        ok &= ~num | valid_num
    if mode == "delta" or (mode == "auto" and (~is_date).all() and ok.all() and n > 2 and np.any(np.diff(ts) < 0)
                           and np.all(np.diff(np.cumsum(ts)) >= 0)):
        ts = np.cumsum(np.where(ok, ts, 0.0))
    return ok, ts


def sniff_candump(head: bytes) -> str | None:
    """'candump-log', 'candump-screen' or None from the first bytes of a file."""
    for line in head.splitlines()[:20]:
        t = line.strip()
        if not t:
            continue
        if re.match(rb"^\(\d+\.\d+\)\s+\S+\s+[0-9A-Fa-f]{1,8}#", t):
            return "candump-log"
        if re.match(rb"^(\([^)]*\)\s+)?\S+\s+[0-9A-Fa-f]{1,8}\s+\[\d{1,2}\]", t):
            return "candump-screen"
        return None
    return None


def write_candump_log(frames: Frames, path_or_fh, direction: str | None = None) -> None:
    """Write frames as a ``candump -l`` log, vectorized: every line's bytes are laid out at computed
    offsets of one output buffer (used by live recording, synth and the tests)."""
    text = format_candump_log(frames, direction)
    if hasattr(path_or_fh, "write"):
        path_or_fh.write(text.decode("ascii") if isinstance(path_or_fh, io.TextIOBase) else text)
        return
    p = Path(path_or_fh)
    if p.suffix == ".gz":
        with gzip.open(p, "wb", compresslevel=9) as f:
            f.write(text)
    elif p.suffix == ".xz":
        with lzma.open(p, "wb", preset=9) as f:
            f.write(text)
    elif p.suffix == ".bz2":
        with bz2.open(p, "wb") as f:
            f.write(text)
    else:
        p.write_bytes(text)


_HEXCH = np.frombuffer(b"0123456789ABCDEF", np.uint8)


def format_candump_log(frames: Frames, direction: str | None = None) -> bytes:
    """Frames as ``candump -l`` text lines, ``(seconds.micros) channel id#data`` (bytes)."""
    n = len(frames)
    if n == 0:
        return b""
    ts = frames.timestamp_s
    sec = np.floor(ts).astype(np.int64)
    us = np.round((ts - sec) * 1e6).astype(np.int64)
    carry = us >= 1_000_000
    sec = sec + carry
    us = us - carry * 1_000_000
    names = [c.encode("ascii", "replace") for c in frames.channels] or [b"can0"]
    code = np.clip(frames.channel.astype(np.int64), 0, len(names) - 1)
    name_len = np.array([len(x) for x in names], np.int64)[code]
    ext = frames.is_extended | frames.is_error
    id_len = np.where(ext, 8, 3)
    rtr = frames.is_remote
    fd = frames.is_fd & ~rtr
    dlc = frames.dlc.astype(np.int64)
    data_chars = np.where(rtr, 1, np.where(fd, 3 + 2 * dlc - 1, 2 * dlc))  # 'R' | '#' flag hex | hex
    flag = f" {direction}".encode() if direction else b""
    # "(" 10 "." 6 ")" " " name " " id "#" data flag "\n"
    length = 1 + 10 + 1 + 6 + 1 + 1 + name_len + 1 + id_len + 1 + data_chars + len(flag) + 1
    end = np.cumsum(length)
    start = end - length
    out = np.zeros(int(end[-1]), np.uint8)

    def put(pos, chars):  # chars (n, k) at pos[:, None] + arange(k)
        out[pos[:, None] + np.arange(chars.shape[1])] = chars

    out[start] = ord("(")
    put(start + 1, (48 + (sec[:, None] // 10 ** np.arange(9, -1, -1)) % 10).astype(np.uint8))
    out[start + 11] = ord(".")
    put(start + 12, (48 + (us[:, None] // 10 ** np.arange(5, -1, -1)) % 10).astype(np.uint8))
    out[start + 18] = ord(")")
    out[start + 19] = ord(" ")
    p = start + 20
    for k, nm in enumerate(names):  # channel names: a handful
        sel = np.flatnonzero(code == k)
        if sel.size:
            put(p[sel], np.broadcast_to(np.frombuffer(nm, np.uint8), (sel.size, len(nm))))
    p = p + name_len
    out[p] = ord(" ")
    p = p + 1
    ident = frames.arbitration_id.astype(np.int64) | np.where(frames.is_error, 0x20000000, 0)
    for L in (3, 8):
        sel = np.flatnonzero(id_len == L)
        if sel.size:
            put(p[sel], _HEXCH[(ident[sel, None] >> (4 * np.arange(L - 1, -1, -1))) & 15])
    p = p + id_len
    out[p] = ord("#")
    p = p + 1
    if rtr.any():
        out[p[rtr]] = ord("R")
    if fd.any():
        out[p[fd]] = ord("#")
        out[p[fd] + 1] = ord("0")
    d0 = np.where(fd, p + 2, p)
    w = frames.data.shape[1]
    hexd = np.empty((n, 2 * w), np.uint8)
    hexd[:, 0::2] = _HEXCH[frames.data >> 4]
    hexd[:, 1::2] = _HEXCH[frames.data & 15]
    nd = np.where(rtr, 0, 2 * dlc)
    for L in np.unique(nd):
        if L == 0:
            continue
        sel = np.flatnonzero(nd == L)
        put(d0[sel], hexd[sel, :L])
    e = end - 1
    if flag:
        put(e - len(flag), np.broadcast_to(np.frombuffer(flag, np.uint8), (n, len(flag))))
    out[e] = ord("\n")
    return out.tobytes()
