"""Live capture: decode and classify while the bus runs, record every frame, lose nothing.

A receive thread pulls frames from any python-can bus (``virtual``, ``socketcan``, ``udp_multicast``,
...) into a queue as plain tuples; the processing loop takes whatever has arrived every batch period
(default 10 ms) and runs the same vectorized path as files: the batch becomes a :class:`Frames`
table, is appended losslessly to a candump ``-l`` record, decoded, and the converter states of the
grid points the batch completed are computed with the same wide-table and analysis functions as
``tcdiag analyze`` — so live states equal the file analysis of the recorded frames.

J1939 transport sessions (EC1, DM1: messages longer than 8 bytes, sent over a few hundred
milliseconds as TP.CM/TP.DT frames) span many batches: the transport frames of the last
:data:`TP_CARRY_S` seconds are carried from batch to batch and reassembled with the same function
as a file's (:func:`tcdiag.decode.transport.reassemble`), each session taken once, in the batch
its last packet arrives. EC1's engine reference torque (SPN 544) then scales the percent torques
as in the file analysis (from the first EC1 on; before it, the vehicle preset's), and the active
DM1 trouble codes of each source (its latest DM1, single frame or session) are kept for the
dashboard and the summary.
"""

from __future__ import annotations

from .errors import TcdiagError

import errno
import gc
import json
import queue
import signal
import socket
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .analysis.analyze import ANALYSIS_SIGNALS, STATES, analyze_wide, states_frame
from .capture import read_capture
from .capture.candump import write_candump_log
from .capture.frames import Frames, build_frames
from .converter import get_model
from .decode.decoder import Decoder, SignalWindow
from .decode.transport import DM1, KNOWN_PGNS, active_dtcs, reassemble, tp_kind
from .defaults import DEFAULT_GEOMETRY
from .units import J_PER_WH, W_PER_KW
from .vehicle.params import load_vehicle

TP_CARRY_S = 30.0  # transport frames kept across batches: a 1785-byte DM1 at 100 ms a packet takes 25.5 s
REF_TORQUE = "engine_reference_torque_nm"  # EC1, SPN 544: carried by transport sessions


@dataclass
class LiveStats:
    """Counters of a live capture: frames received, recorded, lost (kernel, socket, buffer overflow),
    states, latencies (s)."""
    received: int = 0
    recorded: int = 0
    error_frames: int = 0
    bus_errors: int = 0
    reconnects: int = 0
    kernel_drops: int = 0
    batches: int = 0
    states: int = 0
    latencies_s: list = field(default_factory=list)  # one array per batch
    started: float = field(default_factory=time.time)
    last_error: str = ""
    overflow_drops: int = 0  # frames refused because the bounded receive buffer was full
    latency_basis: str = ""  # "bus timestamp" (wall-clock bus time) or "arrival" (the capture's own clock)

    def as_dict(self):
        """The counters as JSON-ready data, latencies as p50 / p99 (ms)."""
        lat = np.concatenate(self.latencies_s) if self.latencies_s else np.zeros(0)
        return {"received": self.received, "recorded": self.recorded, "error_frames": self.error_frames,
                "bus_errors": self.bus_errors, "reconnects": self.reconnects, "kernel_drops": self.kernel_drops,
                "batches": self.batches, "states": self.states, "overflow_drops": self.overflow_drops,
                "latency_basis": self.latency_basis,
                "latency_p50_ms": float(np.percentile(lat, 50) * 1e3) if lat.size else None,
                "latency_p99_ms": float(np.percentile(lat, 99) * 1e3) if lat.size else None,
                "last_error": self.last_error}


SO_MEMINFO = 55  # linux/sock_diag: struct sk_meminfo as u32[SK_MEMINFO_VARS]
SK_MEMINFO_DROPS = 8
SO_RCVBUFFORCE = 33


def _socket_drops(bus) -> int | None:
    """Frames the kernel dropped for this very socket (receive queue full), from SO_MEMINFO."""
    sock = getattr(bus, "socket", None)
    if sock is None:
        return None
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, 4 * 9)
        return struct.unpack("9I", raw[:36])[SK_MEMINFO_DROPS]
    except OSError:
        return None


def _enlarge_rcvbuf(bus, size=16 << 20) -> None:
    sock = getattr(bus, "socket", None)
    if sock is None:
        return
    for opt in (SO_RCVBUFFORCE, socket.SO_RCVBUF):  # FORCE needs CAP_NET_ADMIN; plain is capped by rmem_max
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, size)
            return
        except OSError:
            continue


def _kernel_drops(channel: str) -> int | None:
    """rx_dropped of a SocketCAN interface (the kernel's count of frames it could not queue)."""
    p = Path(f"/sys/class/net/{channel}/statistics/rx_dropped")
    try:
        return int(p.read_text())
    except (OSError, ValueError):
        return None


DRAIN_MAX_S = 120.0  # at most this long after a stop for the receive thread to read the socket's backlog (s)

class LiveCapture:
    """Receive, record, decode and classify a live bus.

    Parameters
    ----------
    bus_kwargs : dict
        Passed to ``can.Bus`` (``interface``, ``channel``, ...); or give ``bus`` directly.
    record : path, optional
        candump ``-l`` file every received frame is appended to.
    out_dir : path, optional
        Rolling Parquet segments of states (``states-00000.parquet`` ...) and, at the end, ``live.json``.
    """

    def __init__(self, bus_kwargs=None, bus=None, dbcs=None, record=None, out_dir=None, batch_s: float = 0.01,
                 rate_hz: float = 20.0, segment_s: float = 10.0, vehicle=None, drive_model="physics",
                 overrun_model="physics", window_s: float = 2.0, reconnect=True, geometry=None,
                 max_buffer: int = 1_000_000):
        self.bus_kwargs = dict(bus_kwargs or {})
        self.bus = bus
        self.decoder = Decoder(dbcs)
        self.record = Path(record) if record else None
        self.out_dir = Path(out_dir) if out_dir else None
        self.batch_s = batch_s
        self.rate_hz = rate_hz
        self.segment_s = segment_s
        self.vehicle = load_vehicle(vehicle)
        self.models = (drive_model, overrun_model)
        self.geometry = geometry or DEFAULT_GEOMETRY
        self.window_s = window_s
        self.reconnect = reconnect
        self.stats = LiveStats()
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.max_buffer = int(max_buffer)  # frames received and not yet processed; beyond it, dropped and counted
        self._pend_ts = np.zeros(0)
        self._pend_base = np.zeros(0)
        self._t_first = None
        self._stop = threading.Event()
        self._rx_thread = None
        self._window = SignalWindow()  # the recent samples of every signal
        self._next_grid = None
        self._segment: list = []
        self._segment_idx = 0
        self._segment_t0 = None
        self.states_all: list = []
        self.latest: dict = {}
        self.cumulative_wh = {s: 0.0 for s in STATES}
        self.engine_braking_wh = 0.0
        self._channel_names: list = []
        # J1939 transport across batches (module notes)
        self._tp_carry: Frames | None = None
        self._tp_seen_t = -np.inf  # the newest transport frame already reassembled
        self._ref_torque: list = []  # EC1 reference torques seen (N·m)
        self._dm1: dict = {}  # source address -> (time, payload) of its latest DM1
        self.transport_messages: dict = {}  # reassembled sessions by parameter group name
        self._kdrop0 = None
        self._sdrop0 = None
        self._rec = None  # opened (for appending) only once the bus is open: a failed start never touches it
        if self.out_dir:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        self._writes: queue.SimpleQueue = queue.SimpleQueue()
        self._writer_thread = threading.Thread(target=self._writer, name="tcdiag-segments", daemon=True)
        self._writer_thread.start()
        # build the converter models now, not in the first batch (coefficients, lookup tables)
        get_model(drive_model)
        get_model(overrun_model)

    # -- receiving -----------------------------------------------------------------------
    def _open(self):
        if self.bus is None:
            self.bus = open_bus(**self.bus_kwargs)
        _enlarge_rcvbuf(self.bus)
        ch = str(self.bus_kwargs.get("channel", getattr(self.bus, "channel_info", "")))
        self._kdrop0 = _kernel_drops(ch)
        self._sdrop0 = _socket_drops(self.bus)

    def _rx(self):
        import can

        put = self._q.put
        qsize = self._q.qsize
        cap = self.max_buffer
        draining = False
        t_stop = None
        while True:
            if self._stop.is_set() and not draining:
                draining = True  # stop asked: take what the socket still holds, then leave
                t_stop = time.time()
            try:
                msg = self.bus.recv(timeout=0.0 if draining else 0.05)
            except (can.CanError, OSError) as e:
                self.stats.bus_errors += 1
                self.stats.last_error = f"{type(e).__name__}: {e}"
                if not self.reconnect or self._stop.is_set():
                    break
                self._reopen()
                continue
            if msg is None:
                if draining:
                    break
                continue
            if draining and msg.timestamp and msg.timestamp > t_stop + 0.5:
                break  # arrived after the stop (a bus that goes on sending): not this capture's
            if qsize() >= cap:  # the processing cannot keep up: refuse and count, never grow without bound
                self.stats.overflow_drops += 1
                continue
            put((time.time(), msg.timestamp, str(msg.channel) if msg.channel is not None else "", msg.arbitration_id,
                 msg.is_extended_id, msg.is_fd, msg.is_error_frame, msg.is_remote_frame, bytes(msg.data)))

    def _reopen(self):
        import can

        try:
            self.bus.shutdown()
        except Exception:
            pass
        delay = 0.1
        while not self._stop.is_set():
            try:
                self.bus = can.Bus(**self.bus_kwargs)
                self.stats.reconnects += 1
                return
            except (can.CanError, OSError) as e:
                self.stats.last_error = f"reconnect: {type(e).__name__}: {e}"
                time.sleep(delay)
                delay = min(delay * 2, 2.0)

    # -- processing ----------------------------------------------------------------------
    def _drain(self):
        items = []
        try:
            while True:
                items.append(self._q.get_nowait())
        except queue.Empty:
            pass
        return items

    def _to_frames(self, items):
        """A batch of received (arrival, timestamp, channel, id, ext, fd, err, rtr, data) tuples ->
        (Frames, arrival times in s)."""
        n = len(items)
        arrival, ts, ch, ids, ext, fd, err, rtr, data = zip(*items)
        for c in ch:
            if c not in self._channel_names:
                self._channel_names.append(c)
        lut = {c: i for i, c in enumerate(self._channel_names)}
        width = 64 if any(fd) else 8
        blob = b"".join(d.ljust(width, b"\0")[:width] for d in data)
        payload = np.frombuffer(blob, np.uint8).reshape(n, width).copy()
        dlc = np.fromiter((len(d) for d in data), np.uint8, n)
        fr = build_frames(np.asarray(ts, float), np.fromiter((lut[c] for c in ch), np.int16, n), list(self._channel_names),
                          np.asarray(ids, np.uint32), ext, fd, err, rtr, dlc, payload)
        return fr, np.asarray(arrival, float)

    def process_batch(self, items, final=False):
        """Record, decode and classify one batch of received frames; returns the new states (dict of
        arrays) or None."""
        if not items:
            return None
        fr, arrival = self._to_frames(items)
        self.stats.received += len(fr)
        self.stats.error_frames += int(fr.is_error.sum())
        if self._rec:
            write_candump_log(fr, self._rec)
            self._rec.flush()
        self.stats.recorded += len(fr)
        dec = self.decoder.decode(fr, signals=ANALYSIS_SIGNALS)  # states need these; the record keeps all
        self._transport(fr)
        t_last = float(fr.timestamp_s.max())
        # keep what the grid points not yet computed can still need: the window before the next one
        horizon = (self._next_grid if self._next_grid is not None else t_last) - self.window_s
        self._window.add(dec, horizon)
        buf = self._window.capture(self._channel_names)
        # grid points whose bracketing samples have all arrived: up to the oldest "latest sample"
        # among the signals still sending (linear interpolation needs the sample after the point;
        # waiting for it by a nominal period lost that sample when a frame came late). A signal
        # silent for over a second is a gap, not a reason to wait.
        if final or not self._window:
            t_ready = t_last
        else:
            lasts = [float(s.timestamp_s[-1]) for s in self._window.signals.values() if s.timestamp_s.size]
            alive = [x for x in lasts if x >= t_last - 1.0]
            t_ready = min(alive) if alive else t_last
        step = 1.0 / self.rate_hz
        if self._next_grid is None:
            # start the grid once every signal the bus sends has been seen (0.5 s: the slowest needed
            # signals come every 250 ms), at the first time all of them have a sample: a grid point
            # before that would lack a neighbour the file analysis has, and could differ from it
            seen = [s.timestamp_s[0] for s in self._window.signals.values() if s.timestamp_s.size]
            t0 = self._t_first if self._t_first is not None else float(fr.timestamp_s.min())
            self._t_first = t0
            if not final and t_last - t0 < 0.5:
                self._account(fr, arrival, final)
                return None
            first = max(seen) if seen else t_last
            self._next_grid = np.ceil(first * self.rate_hz - 1e-9) / self.rate_hz
        states = None
        if t_ready >= self._next_grid:
            # arrays, not DataFrames, on the per-batch path: pandas' fixed costs are most of a small batch
            wide = buf.wide(rate_hz=self.rate_hz, method="linear", t_start=self._next_grid, t_end=t_ready,
                            signals=ANALYSIS_SIGNALS, as_frame=False)
            if self._ref_torque and len(wide["timestamp_s"]):
                # the file analysis takes the median of the capture's EC1 values: here, of those seen so far
                wide[REF_TORQUE] = np.full(len(wide["timestamp_s"]), float(np.median(self._ref_torque)))
            if len(wide["timestamp_s"]):
                an = analyze_wide(wide, vehicle=self.vehicle, drive_model=self.models[0], overrun_model=self.models[1],
                                  geometry=self.geometry, ledger=False, as_frame=False)
                states = an.states
                self._next_grid = float(wide["timestamp_s"][-1]) + step
                self._emit(states)
        self._account(fr, arrival, final)
        return states

    def _transport(self, fr: Frames) -> None:
        """Reassemble the J1939 transport sessions whose last packet is in this batch (with the
        transport frames carried from the batches before), decode EC1's reference torque, keep each
        source's latest DM1."""
        kind = tp_kind(fr)
        ids = fr.arbitration_id
        single = np.flatnonzero(fr.is_extended & ~fr.is_error & ~fr.is_remote & (((ids >> 8) & 0x3FFFF) == DM1) & (kind == 0))
        for i in single:
            self._note_dm1(int(ids[i] & 0xFF), float(fr.timestamp_s[i]), bytes(fr.data[i, : fr.dlc[i]]))
        tp = np.flatnonzero(kind > 0)
        if tp.size == 0:
            return
        new = fr.take(tp)
        carry = new if self._tp_carry is None else Frames.concat([self._tp_carry, new])
        t_new = float(new.timestamp_s.max())
        keep = carry.timestamp_s >= t_new - TP_CARRY_S
        if not keep.all():
            carry = carry.take(keep)
        self._tp_carry = carry
        k = tp_kind(carry)
        msgs, _ = reassemble(carry, np.flatnonzero(k == 1), np.flatnonzero(k == 2), None)
        done = msgs.timestamp_s > self._tp_seen_t  # timed at its last packet: new in this batch
        self._tp_seen_t = max(self._tp_seen_t, t_new)
        if not done.any():
            return
        msgs = msgs.take(done)
        names = {m.pgn: m.name for m in self.decoder.dbcs.messages if m.j1939}
        pg = ((msgs.arbitration_id >> 8) & 0x3FFFF).astype(np.int64)
        for i, p in enumerate(pg.tolist()):
            name = names.get(p) or KNOWN_PGNS.get(p) or f"PGN 0x{p:04X}"
            self.transport_messages[name] = self.transport_messages.get(name, 0) + 1
            if p == DM1:
                self._note_dm1(int(msgs.arbitration_id[i] & 0xFF), float(msgs.timestamp_s[i]), bytes(msgs.data[i, : msgs.dlc[i]]))
        sig = self.decoder.decode(msgs, signals=[REF_TORQUE]).signals.get(REF_TORQUE)
        if sig is not None:
            v = sig.value[np.isfinite(sig.value) & (sig.value >= 50.0) & (sig.value <= 64255.0)]  # as the file analysis takes it
            self._ref_torque.extend(float(x) for x in v)

    def _note_dm1(self, sa: int, t: float, payload: bytes) -> None:
        old = self._dm1.get(sa)
        if old is None or t >= old[0]:
            self._dm1[sa] = (t, payload)

    @property
    def active_dtcs(self) -> list:
        """The trouble codes each source reports active in its latest DM1 (SAE J1939-73; see
        :func:`tcdiag.decode.transport.active_dtcs`)."""
        return active_dtcs([(sa, t, b) for sa, (t, b) in sorted(self._dm1.items())])

    @property
    def reference_torque_nm(self) -> float | None:
        """The engine reference torque from EC1 (N·m, the median of those seen), None before one."""
        return float(np.median(self._ref_torque)) if self._ref_torque else None

    def _account(self, fr: Frames, arrival: np.ndarray, final: bool) -> None:
        """Count a processed batch and the latency of every frame its states now include: from the
        frame's bus timestamp (when the bus clock is wall time: kernel receive times, a live logger)
        or else its arrival, to now (the grid has passed its timestamp)."""
        now = time.time()
        if not self.stats.latency_basis:
            wall = bool(np.median(np.abs(arrival - fr.timestamp_s)) < 5.0)
            self.stats.latency_basis = "bus timestamp" if wall else "arrival"
        base = fr.timestamp_s if self.stats.latency_basis == "bus timestamp" else arrival
        self._pend_ts = np.concatenate([self._pend_ts, fr.timestamp_s])
        self._pend_base = np.concatenate([self._pend_base, base])
        if final:
            done = np.ones(self._pend_ts.size, bool)
        elif self._next_grid is None:
            done = np.zeros(self._pend_ts.size, bool)
        else:
            done = self._pend_ts < self._next_grid
        if done.any():
            self.stats.latencies_s.append(now - self._pend_base[done])
            self._pend_ts, self._pend_base = self._pend_ts[~done], self._pend_base[~done]
        self.stats.batches += 1

    def _emit(self, st: dict):
        """Account a batch of states (a dict of arrays, see analysis.analyze.states_frame)."""
        self.states_all.append(st)
        n = len(st["timestamp_s"])
        self.stats.states += n
        dt = 1.0 / self.rate_hz
        code = st["state_code"].astype(np.intp)
        wh = np.bincount(code, weights=np.nan_to_num(st["converter_loss_w"]), minlength=len(STATES)) * dt / J_PER_WH
        for i, name in enumerate(STATES):
            self.cumulative_wh[name] += float(wh[i])
        self.engine_braking_wh += float(np.nansum(st["engine_braking_w"]) * dt / J_PER_WH)
        loss = float(st["converter_loss_w"][-1])
        self.latest = {"state": STATES[int(code[-1])], "speed_ratio": float(st["speed_ratio"][-1]),
                       "loss_kw": loss / W_PER_KW if np.isfinite(loss) else float("nan"),
                       "engine_rpm": float(st["engine_speed_rpm"][-1]), "turbine_rpm": float(st["turbine_speed_rpm"][-1]),
                       "time_s": float(st["timestamp_s"][-1])}
        if self.out_dir:
            self._segment.append(st)
            if self._segment_t0 is None:
                self._segment_t0 = time.monotonic()
            if time.monotonic() - self._segment_t0 >= self.segment_s:  # wall-clock segments
                self._flush_segment()

    def _flush_segment(self):
        """Hand the finished segment to the writer thread (Parquet writes stay off the batch path)."""
        if not self._segment or not self.out_dir:
            return
        self._writes.put((self.out_dir / f"states-{self._segment_idx:05d}.parquet", self._segment))
        self._segment_idx += 1
        self._segment = []
        self._segment_t0 = None

    def _writer(self):
        while True:
            job = self._writes.get()
            if job is None:
                return
            path, parts = job
            seg = _join_states(parts)
            seg.assign(state=seg.state.astype(str)).to_parquet(path, index=False)

    # -- running -------------------------------------------------------------------------
    def start(self):
        """Open the bus (and the record, for appending) and start the receive thread."""
        gc.collect()
        gc.freeze()  # what exists now is long-lived: keep the collector's pauses off the batch path
        self._open()
        if self.record and self._rec is None:
            self.record.parent.mkdir(parents=True, exist_ok=True)
            self._rec = open(self.record, "a")  # appended to, as documented; never truncated
        self._rx_thread = threading.Thread(target=self._rx, name="tcdiag-rx", daemon=True)
        self._rx_thread.start()

    def stop(self):
        """Ask the capture to stop: the receive thread drains what the socket holds, the run loop
        flushes."""
        self._stop.set()

    def run(self, duration: float | None = None, on_tick=None, install_signals=True):
        """Receive and process until stopped (Ctrl-C, SIGTERM, ``stop()``) or ``duration`` seconds."""
        old = {}
        if install_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                old[sig] = signal.signal(sig, lambda *_: self.stop())
        if self._rx_thread is None:
            self.start()
        t_end = None if duration is None else time.time() + duration
        tick = time.monotonic()
        try:
            while not self._stop.is_set():
                # a fixed cadence: the next batch is due batch_s after the last one was due, however
                # long that one took (a late batch is taken at once, not a full period later)
                tick = max(tick + self.batch_s, time.monotonic() - self.batch_s)
                pause = tick - time.monotonic()
                if pause > 0:
                    time.sleep(pause)
                self.process_batch(self._drain())
                if on_tick:
                    on_tick(self)
                if t_end is not None and time.time() >= t_end:
                    break
        finally:
            self._stop.set()
            if self._rx_thread:
                # the receive thread reads what the socket still holds before it ends: wait for it
                # (processing as it goes, so its queue never fills), not for a fixed time. A capture
                # stopped with seconds of backlog (a loaded machine, an emulated one: 2,538 frames,
                # 7 s of the bus, were still in the socket in one CI run) records every frame.
                deadline = time.monotonic() + DRAIN_MAX_S
                while self._rx_thread.is_alive() and time.monotonic() < deadline:
                    self._rx_thread.join(timeout=self.batch_s)
                    self.process_batch(self._drain())
                if self._rx_thread.is_alive():
                    self.stats.last_error = (f"still reading the socket's backlog {DRAIN_MAX_S:.0f} s after the stop: "
                                             "frames not read by then are not recorded")
            self.process_batch(self._drain(), final=True)  # everything received is recorded
            self.close()
            for sig, h in old.items():
                signal.signal(sig, h)
        return self.summary()

    def close(self):
        """Flush the last batch and segment, close the record and the bus."""
        self._flush_segment()
        self._writes.put(None)
        self._writer_thread.join()
        if self._rec:
            self._rec.close()
            self._rec = None
        drops = 0
        if self._kdrop0 is not None:
            ch = str(self.bus_kwargs.get("channel", ""))
            k = _kernel_drops(ch)
            if k is not None:
                drops += k - self._kdrop0
        sd = _socket_drops(self.bus) if self.bus is not None else None
        if sd is not None and getattr(self, "_sdrop0", None) is not None:
            drops += sd - self._sdrop0
        self.stats.kernel_drops = drops
        try:
            if self.bus is not None:
                self.bus.shutdown()
        except Exception:
            pass
        if self.out_dir:
            (self.out_dir / "live.json").write_text(json.dumps(self.summary(), indent=2, default=float))

    def summary(self) -> dict:
        """What the capture did: stats, cumulative converter loss by state (Wh), engine braking (Wh),
        the latest values."""
        return {"stats": self.stats.as_dict(), "cumulative_converter_loss_wh": dict(self.cumulative_wh),
                "engine_braking_wh": self.engine_braking_wh, "latest": self.latest,
                "transport_messages": dict(self.transport_messages), "engine_reference_torque_nm": self.reference_torque_nm,
                "active_dtcs": self.active_dtcs, "record": str(self.record) if self.record else None}

    def states(self) -> pd.DataFrame:
        """Every state computed so far, as the states table of ``tcdiag analyze``."""
        return _join_states(self.states_all) if self.states_all else pd.DataFrame()


def _join_states(parts: list) -> pd.DataFrame:
    return states_frame({k: np.concatenate([p[k] for p in parts]) for k in parts[0]})


def replay(capture, bus=None, bus_kwargs=None, rate: float = 1.0, channel_map=None, max_frames=None, stop_event=None) -> int:
    """Play a capture onto a bus with its original timing (``rate`` > 1 plays faster, 0 as fast as possible)."""
    import can

    fr = read_capture(capture)
    own = bus is None
    if own:
        bus = open_bus(**(bus_kwargs or {}))
    names = fr.channel_names()
    t0 = time.perf_counter()
    ts0 = float(fr.timestamp_s[0]) if len(fr) else 0.0
    n = len(fr) if max_frames is None else min(len(fr), max_frames)
    sent = 0
    try:
        for i in range(n):  # sending is per frame by nature: the bus takes one frame at a time
            if stop_event is not None and stop_event.is_set():
                break
            if rate > 0:
                due = (fr.timestamp_s[i] - ts0) / rate
                wait = due - (time.perf_counter() - t0)
                if wait > 0.0005:
                    time.sleep(wait)
            ch = channel_map.get(names[i], names[i]) if channel_map else None
            bus.send(can.Message(timestamp=float(fr.timestamp_s[i]), arbitration_id=int(fr.arbitration_id[i]),
                                 is_extended_id=bool(fr.is_extended[i]), is_fd=bool(fr.is_fd[i]), is_remote_frame=bool(fr.is_remote[i]),
                                 is_error_frame=bool(fr.is_error[i]), dlc=int(fr.dlc[i]),
                                 data=bytes(fr.data[i, : fr.dlc[i]]) if not fr.is_remote[i] else b"", channel=ch))
            sent += 1
    finally:
        if own:
            bus.shutdown()
    return sent


class BusOpenError(TcdiagError, OSError):
    """A CAN interface cannot be opened; the message says which and what to do."""


def open_bus(**kw):
    """``can.Bus(**kw)`` with errors that name the interface, the channel and the fix."""
    import can

    iface, ch = kw.get("interface"), kw.get("channel")
    what = f"interface {iface!r}, channel {ch!r}"
    try:
        return can.Bus(**kw)
    except can.exceptions.CanInterfaceNotImplementedError as e:
        if iface not in can.interfaces.VALID_INTERFACES:
            raise BusOpenError(f"unknown CAN interface {iface!r}; python-can has: "
                               f"{', '.join(sorted(can.interfaces.VALID_INTERFACES))}") from None
        raise BusOpenError(f"{what}: {e} (its driver or optional package is missing on this machine)") from None
    except ImportError as e:
        pkg = getattr(e, "name", None) or str(e)
        raise BusOpenError(f"{what}: needs the Python package {pkg!r}: pip install {pkg}") from None
    except OSError as e:
        if iface == "socketcan" and e.errno in (errno.EAFNOSUPPORT, errno.ENODEV, errno.ENXIO):
            fix = (f"load the vcan module and create the interface: sudo modprobe vcan && sudo ip link add dev {ch} type vcan "
                   f"&& sudo ip link set up {ch}" if str(ch).startswith("vcan") else
                   f"check the adapter is plugged in and up: ip link show {ch}; sudo ip link set {ch} up type can bitrate 250000")
            why = "CAN sockets are not supported by this kernel (no can/vcan module)" if e.errno == errno.EAFNOSUPPORT else "no such device"
            raise BusOpenError(f"{what}: {why} ([Errno {e.errno}] {e.strerror}); {fix}") from None
        raise BusOpenError(f"{what}: {type(e).__name__}: {e}") from None
    except (can.CanError, ValueError, TypeError) as e:
        raise BusOpenError(f"{what}: {type(e).__name__}: {e}") from None
