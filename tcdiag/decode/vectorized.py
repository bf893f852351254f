"""Vectorized signal extraction: whole columns per message, never one frame at a time.

For each message the frames are gathered into an (n, width) byte matrix; each signal's raw value is
a shift and mask of a 64-bit window of it (little-endian window for Intel signals, big-endian for
Motorola), then sign extension, IEEE reinterpretation, scale and offset — the same arithmetic as
cantools (``raw * scale + offset``), so the results are identical, not merely close.
"""

from __future__ import annotations

import warnings

import numpy as np

from .dbc import CMessage, CSignal

U64 = np.uint64
ALL = np.uint64(0xFFFFFFFFFFFFFFFF)


def _window(data: np.ndarray, k0: int, nbytes: int = 8) -> np.ndarray:
    """Bytes k0..k0+nbytes-1 of each row (zero past the payload width) as a contiguous (n, 8) array."""
    n, w = data.shape
    out = np.zeros((n, 8), dtype=np.uint8)
    hi = min(w, k0 + nbytes)
    if hi > k0:
        out[:, : hi - k0] = data[:, k0:hi]
    return out


class _Words:
    """Cache of 64-bit windows of a payload matrix, little- and big-endian."""

    def __init__(self, data: np.ndarray):
        self.data = data
        self._le: dict = {}
        self._be: dict = {}

    def le(self, k0: int) -> np.ndarray:
        if k0 not in self._le:
            d = self.data
            if k0 == 0 and d.shape[1] == 8 and d.flags.c_contiguous:
                self._le[0] = d.view("<u8").ravel()  # the payload itself, no copy
            else:
                self._le[k0] = _window(d, k0).view("<u8").ravel()
        return self._le[k0]

    def be(self, k0: int) -> np.ndarray:
        if k0 not in self._be:
            if k0 == 0 and self.data.shape[1] == 8:
                self._be[0] = self.le(0).byteswap()
            else:
                self._be[k0] = _window(self.data, k0).view(">u8").ravel().astype(np.uint64)
        return self._be[k0]

    def byte(self, k: int) -> np.ndarray:
        if k < self.data.shape[1]:
            return self.data[:, k].astype(np.uint64)
        return np.zeros(self.data.shape[0], dtype=np.uint64)


def extract_raw(words: _Words, sig: CSignal) -> np.ndarray:
    """Raw unsigned field of every row as uint64."""
    L = sig.length
    mask = ALL if L == 64 else U64((1 << L) - 1)
    if not sig.big_endian:
        k0 = sig.start // 8
        sh = sig.start - 8 * k0
        w = words.le(k0)
        raw = w >> U64(sh) if sh else w
        if sh + L > 64:
            raw = raw | (words.byte(k0 + 8) << U64(64 - sh))
        return raw & mask if L < 64 else raw
    p = 8 * (sig.start // 8) + (7 - sig.start % 8)  # MSB in big-endian (network) bit numbering
    k0 = p // 8
    off = p - 8 * k0
    total = off + L
    w = words.be(k0)
    if total <= 64:
        raw = w >> U64(64 - total) if total < 64 else w
    else:
        extra = total - 64
        raw = (w << U64(extra)) | (words.byte(k0 + 8) >> U64(8 - extra))
    return raw & mask if L < 64 else raw


def physical(raw: np.ndarray, sig: CSignal) -> np.ndarray:
    """Raw field -> physical value (float64), as cantools computes it (``raw * scale + offset``).

    The result is a new array, scaled in place (the same two roundings as cantools, no temporaries).
    """
    L = sig.length
    if sig.is_float:
        if L == 32:
            with np.errstate(invalid="ignore"):  # signalling NaN payloads
                v = raw.astype(np.uint32).view(np.float32).astype(np.float64)
        elif L == 64:
            v = raw.view(np.float64).copy()
        else:
            raise ValueError(f"float signal {sig.name} has length {L}")
    elif sig.signed:
        if L == 64:
            v = raw.view(np.int64).astype(np.float64)
        else:
            sign = (raw >> U64(L - 1)) & U64(1)
            v = raw.astype(np.int64) - (sign.astype(np.int64) << np.int64(L))
            v = v.astype(np.float64)
    else:
        v = raw.astype(np.float64)
    if sig.scale != 1:
        v *= sig.scale
    if sig.offset != 0:
        v += sig.offset
    return v


def j1939_not_available(raw: np.ndarray, sig: CSignal) -> np.ndarray:
    """J1939 error / not-available codes: 0xFE, 0xFF for 8 bits, 0xFE00–0xFFFF for 16, ... ."""
    L = sig.length
    if L >= 8:
        lim = U64(0xFE) << U64(L - 8)
    else:
        lim = U64((1 << L) - 2)
    return raw >= lim


def decode_message(msg: CMessage, data: np.ndarray, dlc: np.ndarray, only=None) -> dict:
    """Decode every signal of one message for all its frames.

    Returns ``{out_name: (values float64, present bool, raw uint64, n_not_available)}``. ``present``
    is False where the frame is too short for the signal or a multiplexed signal is not in this
    frame (signals present in every frame share one read-only all-True array); J1939 error and
    not-available codes, and NaN float payloads, are present samples whose value is NaN.
    ``only`` (a set of names) limits the signals decoded.
    """
    words = _Words(data)
    out = {}
    mux_raw = None
    mux = [s for s in msg.signals if s.is_multiplexer]
    if mux:
        mux_raw = extract_raw(words, mux[0])
    n = dlc.size
    full = bool((dlc >= msg.length).all()) if n else True
    everywhere = np.ones(n, bool)
    everywhere.flags.writeable = False
    for sig in msg.signals:
        if only is not None and sig.out_name not in only:
            continue
        raw = extract_raw(words, sig)
        val = physical(raw, sig)
        _, last = sig.byte_span
        present = everywhere if (full and last < msg.length) else dlc > last
        if sig.mux_ids is not None and mux_raw is not None:
            present = present & np.isin(mux_raw, np.asarray(sig.mux_ids, dtype=np.uint64))
        n_na = 0
        if sig.j1939_na:
            na = j1939_not_available(raw, sig)
            if present is not everywhere:
                na &= present
            n_na = int(np.count_nonzero(na))
            if n_na:
                val[na] = np.nan
        elif sig.is_float:
            nan = np.isnan(val)
            if present is not everywhere:
                nan &= present
            n_na = int(np.count_nonzero(nan))
        out[sig.out_name] = (val, present, raw, n_na)
    return out


def decode_message_fallback(msg: CMessage, data: np.ndarray, dlc: np.ndarray) -> dict:
    """Per-frame cantools decode for what the vectorized path does not handle (warns, names it)."""
    warnings.warn(f"message {msg.name}: {msg.why_not}; decoding it frame by frame with cantools", stacklevel=2)
    m = msg.cantools_message
    n = data.shape[0]
    cols = {s.out_name: [np.full(n, np.nan), np.zeros(n, bool), np.zeros(n, np.uint64), 0] for s in msg.signals}
    names = {s.name: s.out_name for s in msg.signals}
    failed = 0
    for i in range(n):  # fallback path only: the vectorized path covers the DBCs tcdiag ships
        try:
            d = m.decode(bytes(data[i, : dlc[i]]), decode_choices=False, allow_truncated=True)
        except Exception:
            failed += 1  # counted: decoder stats "undecodable_frames", said by info and decode
            continue
        for k, v in d.items():
            if k in names:
                vals, present, _, _ = cols[names[k]]
                vals[i] = float(v)
                present[i] = True
    for c in cols.values():
        c[3] = int(np.count_nonzero(c[1] & np.isnan(c[0])))
    out = {k: tuple(c) for k, c in cols.items()}
    out["__undecodable__"] = failed
    return out


def encode_message(msg: CMessage, values: dict, n: int, width: int = 8) -> np.ndarray:
    """Vectorized encode (the inverse of :func:`decode_message`): physical columns -> payload bytes.

    ``values`` maps signal names to arrays (or scalars) of physical values; missing signals encode
    as raw 0. Values are rounded to the signal's resolution and clipped to its raw range. Returns an
    (n, max(width, message length)) uint8 matrix. Each signal is placed through the 64-bit window
    that starts at its first byte, so messages longer than 8 bytes (J1939 transport, CAN FD)
    encode too. Multiplexed messages are not supported here.
    """
    w_out = max(width, msg.length)
    buf = np.zeros((n, w_out + 8), dtype=np.uint8)
    le: dict = {}  # first byte -> little-endian image of bytes b0..b0+7
    be: dict = {}  # first byte -> big-endian image of bytes b0..b0+7
    for sig in msg.signals:
        if sig.name not in values:
            continue
        v = np.broadcast_to(np.asarray(values[sig.name], dtype=np.float64), (n,))
        L = sig.length
        if sig.is_float:
            if L == 32:
                raw = ((v - sig.offset) / sig.scale).astype(np.float32).view(np.uint32).astype(np.uint64)
            else:
                raw = ((v - sig.offset) / sig.scale).view(np.uint64)
        else:
            r = np.round((v - sig.offset) / sig.scale)
            lo, hi = (-(2 ** (L - 1)), 2 ** (L - 1) - 1) if sig.signed else (0, 2**L - 1)
            r = np.clip(np.nan_to_num(r, nan=hi if not sig.signed else 0), lo, hi)
            if sig.signed:
                raw = r.astype(np.int64).view(np.uint64)
            else:
                raw = r.astype(np.uint64) if L < 64 else r.astype(np.float64).astype(np.uint64)
        mask = ALL if L == 64 else U64((1 << L) - 1)
        raw = raw & mask
        b0 = sig.start // 8
        if not sig.big_endian:
            sh = sig.start - 8 * b0
            if sh + L > 64:
                raise ValueError(f"encode_message: {msg.name}.{sig.name} spans more than 8 bytes")
            le[b0] = le.get(b0, U64(0)) | (raw << U64(sh))
        else:
            p = 7 - sig.start % 8  # bit position from the most significant bit of byte b0
            if p + L > 64:
                raise ValueError(f"encode_message: {msg.name}.{sig.name} spans more than 8 bytes")
            be[b0] = be.get(b0, U64(0)) | (raw << U64(64 - p - L))
    for b0, img in le.items():
        buf[:, b0:b0 + 8] |= np.broadcast_to(img, (n,)).astype("<u8").view(np.uint8).reshape(n, 8)
    for b0, img in be.items():
        buf[:, b0:b0 + 8] |= np.broadcast_to(img, (n,)).astype(">u8").view(np.uint8).reshape(n, 8)
    return np.ascontiguousarray(buf[:, :w_out])
