"""A small MDF 4.11 bus-log writer for tests: files laid out as a CANedge logger writes them
(unfinalized, unsorted: the CAN_DataFrame / CAN_RemoteFrame / CAN_ErrorFrame groups in one data
group, each record led by a 1-byte record id; the time an integer tick count with a linear
conversion; ID, IDE, DLC, DataLength and the flag bits packed into shared bytes; the data bytes
fixed-size or in a VLSD channel group). asammdf reads these files as the independent reference.
"""

from __future__ import annotations

import struct

import numpy as np


class _Blocks:
    def __init__(self):
        self.out = bytearray(b"\0" * 64)

    def add(self, bid: bytes, links: list, data: bytes) -> int:
        while len(self.out) % 8:
            self.out += b"\0"
        off = len(self.out)
        self.out += struct.pack("<4s4xQQ", bid, 24 + 8 * len(links) + len(data), len(links))
        self.out += struct.pack(f"<{len(links)}Q", *links) + data
        return off

    def patch_links(self, off: int, links: list) -> None:
        struct.pack_into(f"<{len(links)}Q", self.out, off + 24, *links)

    def text(self, s: str) -> int:
        b = s.encode() + b"\0"
        return self.add(b"##TX", [], b + b"\0" * (-len(b) % 8))


def _cn(b: _Blocks, name, byte_off, bit_off, bits, dtype=0, cn_type=0, sync=0, conv=0, data=0, comp=0) -> int:
    data_part = struct.pack("<BBBBIIIIBBH6d", cn_type, sync, dtype, bit_off, byte_off, bits, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    return b.add(b"##CN", [0, comp, b.text(name), 0, conv, data, 0, 0], data_part)


def _chain(b: _Blocks, offs: list) -> int:
    for a, nxt in zip(offs, offs[1:]):
        struct.pack_into("<Q", b.out, a + 24, nxt)
    return offs[0] if offs else 0


def write_canedge_style(path, t_s, bus, ids, ext, dlc, data, remote=None, error=None, start_ns=1_760_000_000_000_000_000,
                        vlsd=False, tick_s=1e-5, finalized=False, group_per_bus=False):
    """Write frames (relative times ``t_s``, bus channel numbers, 29/11-bit ids, extended flags,
    payload lengths, (n, w) payload rows; optional remote/error masks) as a CANedge-style MF4.
    ``group_per_bus``: bus 2's data frames in a CAN_DataFrame group of their own (record id 5)."""
    assert not (vlsd and group_per_bus)
    n = len(t_s)
    remote = np.zeros(n, bool) if remote is None else np.asarray(remote, bool)
    error = np.zeros(n, bool) if error is None else np.asarray(error, bool)
    b = _Blocks()
    hd = b.add(b"##HD", [0] * 6, struct.pack("<QhhBBBBdd", start_ns, 0, 0, 2, 0, 0, 0, 0.0, 0.0))
    si = b.add(b"##SI", [b.text("CAN"), b.text("CAN"), 0], struct.pack("<BBB5x", 2, 2, 0))
    cc = b.add(b"##CC", [0, 0, 0, 0], struct.pack("<BBHHHdddd", 1, 0, 0, 0, 2, 0.0, 0.0, 0.0, tick_s))
    # records after the 1-byte id: ticks u64 @0, BusChannel u8 @8, ID 29 bits @9 + IDE bit 29,
    # DLC 4 bits @13 + Dir/EDL/BRS/ESI bits 4-7, DataLength u8 @14, DataBytes @15 (64 bytes, or a
    # uint64 offset into the VLSD group's records)
    specs = []
    kinds = [(1, "CAN_DataFrame"), (2, "CAN_RemoteFrame"), (3, "CAN_ErrorFrame")] + ([(5, "CAN_DataFrame")] if group_per_bus else [])
    for rid, kind in kinds:
        subs = [_cn(b, f"{kind}.BusChannel", 8, 0, 8), _cn(b, f"{kind}.ID", 9, 0, 29), _cn(b, f"{kind}.IDE", 9, 29, 1),
                _cn(b, f"{kind}.DLC", 13, 0, 4), _cn(b, f"{kind}.Dir", 13, 4, 1), _cn(b, f"{kind}.EDL", 13, 5, 1),
                _cn(b, f"{kind}.BRS", 13, 6, 1), _cn(b, f"{kind}.ESI", 13, 7, 1), _cn(b, f"{kind}.DataLength", 14, 0, 8)]
        size = 15
        db = None
        if kind != "CAN_RemoteFrame":
            if vlsd and kind == "CAN_DataFrame":
                db = _cn(b, f"{kind}.DataBytes", 15, 0, 64, dtype=10, cn_type=1)
                size = 23
            else:
                db = _cn(b, f"{kind}.DataBytes", 15, 0, 64 * 8, dtype=10)
                size = 79
            subs.append(db)
        parent = _cn(b, kind, 8, 0, (size - 8) * 8, dtype=10, comp=_chain(b, subs))
        tcn = _cn(b, "Timestamp", 0, 0, 64, cn_type=2, sync=1, conv=cc)
        first = _chain(b, [tcn, parent])
        specs.append((rid, kind, size, first, db))
    bus = np.asarray(bus)
    sel = [~remote & ~error, remote, error]
    if group_per_bus:
        sel = [sel[0] & (bus != 2), remote, error, sel[0] & (bus == 2)]
    cgs = []
    for (rid, kind, size, first, db), m in zip(specs, sel):
        cgs.append(b.add(b"##CG", [0, first, b.text(kind), si, 0, 0], struct.pack("<QQHH4xII", rid, int(m.sum()), 2, ord("."), size, 0)))
    vcg = None
    if vlsd:
        m = sel[0]
        tot = int(np.sum(np.asarray(dlc)[m]) + 4 * m.sum())
        vcg = b.add(b"##CG", [0, 0, 0, 0, 0, 0], struct.pack("<QQHH4xII", 4, int(m.sum()), 1, 0, tot & 0xFFFFFFFF, tot >> 32))
        struct.pack_into("<Q", b.out, specs[0][4] + 24 + 5 * 8, vcg)  # DataBytes' data link -> the VLSD group
        cgs.append(vcg)
    _chain(b, cgs)
    # records in time order, one stream
    recs = bytearray()
    vl_off = 0
    data = np.asarray(data, np.uint8)
    for i in range(n):
        kind = 1 if sel[0][i] else 2 if remote[i] else 3 if error[i] else 5
        d = bytes(data[i, : dlc[i]]) if kind != 2 else b""
        ident = (int(ids[i]) & 0x1FFFFFFF) | (int(bool(ext[i])) << 29)
        code = int(dlc[i]) if int(dlc[i]) <= 8 else int(np.searchsorted([0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64], dlc[i]))
        head = struct.pack("<BQBIBB", kind, int(round(t_s[i] / tick_s)), int(bus[i]), ident, code | ((1 if dlc[i] > 8 else 0) << 5), int(dlc[i]))
        if kind == 2:
            recs += head
        elif kind == 1 and vlsd:
            recs += head + struct.pack("<Q", vl_off) + struct.pack("<BI", 4, len(d)) + d
            vl_off += 4 + len(d)
        else:
            recs += head + d.ljust(64, b"\0")
    dg = b.add(b"##DG", [0, cgs[0], 0, 0], struct.pack("<B7x", 1))
    dt = b.add(b"##DT", [], bytes(recs))  # last in the file, as a logger appends to it
    b.patch_links(dg, [0, cgs[0], dt, 0])
    b.patch_links(hd, [dg, 0, 0, 0, 0, 0])
    ident = b"MDF     " if finalized else b"UnFinMF "
    b.out[0:64] = ident + b"4.11    " + b"tcdiag  " + b"\0" * 4 + struct.pack("<H", 411) + b"\0" * 30 + struct.pack("<HH", 0 if finalized else 0x25, 0)
    with open(path, "wb") as fh:
        fh.write(bytes(b.out))
    return path
