"""Live capture's loss counters against what was sent and what was stored, at rates that overflow
the bounded receive buffer: every frame sent is either recorded or counted as lost, never neither.

Frames go over python-can's virtual bus (a real bus of the library, in process); the record is read
back with the capture reader and compared with the frames sent.
"""

import threading
from pathlib import Path

import can
import numpy as np
import pytest

from tcdiag.capture import read_capture
from tcdiag.live import LiveCapture, replay

CAP = Path(__file__).resolve().parents[1] / "fixtures" / "candumps" / "udds_hdv_overrun_braking.log.xz"


def _pair(name):
    return (can.Bus(interface="virtual", channel=name, preserve_timestamps=True),
            can.Bus(interface="virtual", channel=name, preserve_timestamps=True))


def _is_subsequence(rec, src) -> bool:
    """Every recorded frame is a sent one, in the order sent (timestamp, id and payload)."""
    j, n = 0, len(src)
    for t, i, d in zip(rec.timestamp_s, rec.arbitration_id, rec.data):
        while j < n and not (abs(src.timestamp_s[j] - t) < 1e-6 and src.arbitration_id[j] == i and bytes(src.data[j]) == bytes(d)):
            j += 1
        if j == n:
            return False
        j += 1
    return True


def test_a_full_receive_buffer_refuses_frames_and_counts_every_one(tmp_path):
    """1000 frames wait on the bus; the capture is asked to stop before it starts and its receive
    thread drains the bus before any batch is taken (the run begins after the thread is done):
    the buffer holds exactly its 200, exactly 800 are counted as refused, and the record holds the
    first 200 sent, in order."""
    rx, tx = _pair("live-overflow")
    n, cap = 1000, 200
    assert replay(CAP, bus=tx, rate=0, max_frames=n) == n  # on the bus before the capture takes any
    lc = LiveCapture(bus=rx, record=tmp_path / "rec.log", max_buffer=cap)
    lc.stop()
    lc.start()
    lc._rx_thread.join(timeout=60)
    assert not lc._rx_thread.is_alive()
    s = lc.run(install_signals=False)["stats"]
    tx.shutdown()
    rec = read_capture(tmp_path / "rec.log")
    src = read_capture(CAP)
    assert s["received"] == s["recorded"] == len(rec) == cap
    assert s["overflow_drops"] == n - cap
    np.testing.assert_array_equal(rec.arbitration_id, src.arbitration_id[:cap])
    np.testing.assert_array_equal(rec.data, src.data[:cap])


@pytest.mark.parametrize("read_s", [0.0, 0.005], ids=["fast", "slow-reader"])
def test_what_the_bus_holds_when_the_stop_comes_is_recorded_whole(tmp_path, read_s):
    """Stopped with frames still in the socket: the receive thread reads them all before the run
    ends. With a slow reader (5 ms a frame: a loaded or emulated machine, the backlog takes 3 s) the
    capture waits for it, never for a fixed time (it once gave it 2 s and lost 2,538 of 5,496
    frames in a CI run under emulation)."""
    import time

    rx, tx = _pair(f"live-drain-{read_s}")
    n = 600
    replay(CAP, bus=tx, rate=0, max_frames=n)
    if read_s:
        recv = rx.recv

        def slow_recv(timeout=None):
            m = recv(timeout)
            if m is not None:
                time.sleep(read_s)
            return m

        rx.recv = slow_recv
    lc = LiveCapture(bus=rx, record=tmp_path / "rec.log")
    lc.stop()
    s = lc.run(install_signals=False)["stats"]
    tx.shutdown()
    assert s["received"] == s["recorded"] == len(read_capture(tmp_path / "rec.log")) == n
    assert s["overflow_drops"] == 0


def test_sent_equals_recorded_plus_refused_while_the_capture_runs(tmp_path):
    """A sender as fast as the bus takes frames against a buffer of 50 frames processed every 10
    ms: however many are refused, sent = recorded + refused, and the record holds sent frames only,
    in order."""
    rx, tx = _pair("live-rate")
    n = 6000
    lc = LiveCapture(bus=rx, record=tmp_path / "rec.log", max_buffer=50)
    sent = {}
    sender = threading.Thread(target=lambda: sent.setdefault("n", replay(CAP, bus=tx, rate=0, max_frames=n)))
    lc.start()
    sender.start()

    def stop_when_sent():
        sender.join()
        lc.stop()  # the receive thread drains what the bus still holds before it leaves

    threading.Thread(target=stop_when_sent, daemon=True).start()
    s = lc.run(install_signals=False)["stats"]
    tx.shutdown()
    rec = read_capture(tmp_path / "rec.log")
    assert sent["n"] == n
    assert s["received"] == s["recorded"] == len(rec)
    assert s["received"] + s["overflow_drops"] == n
    assert _is_subsequence(rec, read_capture(CAP))
