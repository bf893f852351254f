"""Live capture throughput on python-can's virtual bus: sustained rate, loss, frame-to-state latency.

Run: ``python benchmarks/live_throughput.py [--fps 20000] [--seconds 60]``

A sender thread plays the fixture captures (their timestamps preserved, back to back) onto a virtual
bus at the requested frame rate, paced in 5 ms slices — by default straight into the receiving
bus's queue with the copies VirtualBus.send would make prepared beforehand (``--feed send`` goes
through VirtualBus.send, whose per-frame deepcopy then competes with the product for the interpreter); ``LiveCapture`` receives, records (candump -l),
decodes and classifies in 10 ms batches (the default). Printed: frames sent / received / recorded, the achieved
rate, and the latency from a frame's arrival to the end of the batch that turned it into states
(p50, p99). Targets: >= 20,000 frames/s (2.5x a saturated 1 Mbit/s bus) for 60 s, zero loss,
p99 <= 50 ms. The baseline for the ratio is python-can's own ``can.Notifier`` + ``can.Printer``-free
``BufferedReader`` draining the same stream with nothing else to do.
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path


FIX = Path(__file__).resolve().parents[1] / "fixtures" / "candumps"


def messages(n: int):
    import can

    from tcdiag.capture import read_capture

    out = []
    t_off = 0.0
    while len(out) < n:
        for name in ("wvu_suburban_overrun_braking", "udds_hdv_overrun_braking"):
            fr = read_capture(FIX / f"{name}.log.xz")
            ts = fr.timestamp_s - fr.timestamp_s[0] + t_off + 1_760_000_000.0
            for i in range(len(fr)):
                out.append(can.Message(timestamp=float(ts[i]), arbitration_id=int(fr.arbitration_id[i]),
                                       is_extended_id=bool(fr.is_extended[i]), data=bytes(fr.data[i, : fr.dlc[i]])))
                if len(out) >= n:
                    return out
            t_off = float(ts[-1]) - 1_760_000_000.0 + 1.0
    return out


def send_paced(bus, msgs, fps, stop, feed=None):
    """Offer msgs at fps in 5 ms slices: through bus.send, or (feed = the receiving VirtualBus's queue)
    straight into the queue VirtualBus.send would put copies of them in."""
    t0 = time.perf_counter()
    k = 0
    sl = max(1, int(fps * 0.005))
    put = feed.put_nowait if feed is not None else bus.send
    while k < len(msgs) and not stop.is_set():
        due = k / fps
        wait = due - (time.perf_counter() - t0)
        if wait > 0:
            time.sleep(wait)
        for m in msgs[k:k + sl]:
            put(m)
        k += sl
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fps", type=float, default=20000.0)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--feed", choices=("queue", "send"), default="queue",
                    help="queue: frames go into the virtual bus's receive queue pre-copied (the harness stays off "
                         "the interpreter); send: through VirtualBus.send, which deep-copies each frame in this process")
    a = ap.parse_args()
    import can

    from tcdiag._tuning import tune_malloc
    from tcdiag.capture import read_capture
    from tcdiag.live import LiveCapture

    tune_malloc()
    n = int(a.fps * a.seconds)
    msgs = messages(n)
    tmp = Path(tempfile.mkdtemp(prefix="tcdiag-live-bench-"))

    # baseline: python-can's BufferedReader draining the same stream, nothing else
    rx = can.Bus(interface="virtual", channel="bench-base", preserve_timestamps=True)
    tx = can.Bus(interface="virtual", channel="bench-base", preserve_timestamps=True)
    reader = can.BufferedReader()
    notifier = can.Notifier(rx, [reader], timeout=0.05)
    stop = threading.Event()
    k = min(n, int(a.fps * 10))
    t_base = send_paced(tx, msgs[:k], a.fps * 5, stop)
    time.sleep(0.3)
    got = 0
    while reader.get_message(timeout=0) is not None:
        got += 1
    notifier.stop()
    rx.shutdown()
    tx.shutdown()
    print(f"baseline (python-can Notifier + BufferedReader only, offered {a.fps * 5:,.0f}/s): received {got:,} of {k:,} in {t_base:.1f} s")

    rx = can.Bus(interface="virtual", channel="bench", preserve_timestamps=True)
    tx = can.Bus(interface="virtual", channel="bench", preserve_timestamps=True)
    lc = LiveCapture(bus=rx, record=tmp / "rec.log", out_dir=tmp / "out")  # the default 10 ms batches
    res = {}
    if a.feed == "queue":
        import copy

        for m in msgs:  # what VirtualBus.send does per frame, done before the clock starts
            m.channel = "bench"
            m.is_rx = True
        feed = rx.queue
        msgs = [copy.copy(m) for m in msgs]
    else:
        feed = None
    sender = threading.Thread(target=lambda: res.setdefault("t", send_paced(tx, msgs, a.fps, stop, feed)))
    lc.start()
    sender.start()

    def finish():
        sender.join()
        time.sleep(0.5)
        lc.stop()

    threading.Thread(target=finish, daemon=True).start()
    summary = lc.run(install_signals=False)
    tx.shutdown()
    st = summary["stats"]
    rec = read_capture(tmp / "rec.log")
    rate = len(msgs) / res["t"]
    lost = len(msgs) - st["received"]
    print(f"live: sent {len(msgs):,} in {res['t']:.1f} s ({rate:,.0f} frames/s), received {st['received']:,}, "
          f"recorded {len(rec):,}, lost {lost}; states {st['states']:,}")
    print(f"frame-to-state latency p50 {st['latency_p50_ms']:.1f} ms, p99 {st['latency_p99_ms']:.1f} ms")
    ok = rate >= 0.98 * a.fps and lost == 0 and len(rec) == len(msgs) and st["latency_p99_ms"] <= 50.0
    print(f"targets (>= {a.fps:,.0f} frames/s for {a.seconds:.0f} s, zero loss, p99 <= 50 ms): {'met' if ok else 'NOT met'}")
    for p in sorted(tmp.rglob("*"), reverse=True):
        p.unlink() if p.is_file() else p.rmdir()
    tmp.rmdir()


if __name__ == "__main__":
    main()
