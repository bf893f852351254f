"""Live capture on python-can's virtual bus: nothing lost, the same states as the file analysis."""

import os
import signal
import threading
import time
from pathlib import Path

import can
import numpy as np
import pandas as pd

from tcdiag.analysis.analyze import analyze_capture
from tcdiag.capture import read_capture
from tcdiag.live import LiveCapture, replay

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "candumps"
CAP = FIX / "udds_hdv_overrun_braking.log.xz"


def _pair(name):
    # preserve_timestamps: the frames keep the capture's time, so a replay at 40x is 40x more data per second
    return (can.Bus(interface="virtual", channel=name, preserve_timestamps=True),
            can.Bus(interface="virtual", channel=name, preserve_timestamps=True))


def test_frames_in_equal_frames_recorded_and_states_equal_the_file_analysis(tmp_path):
    rx, tx = _pair("live-eq")
    lc = LiveCapture(bus=rx, record=tmp_path / "rec.log", out_dir=tmp_path / "live", segment_s=0.5)
    n = 40000  # about 110 s of the capture
    sender = threading.Thread(target=lambda: replay(CAP, bus=tx, rate=40.0, max_frames=n))
    lc.start()
    sender.start()

    def stop_when_done():
        sender.join()
        time.sleep(0.5)
        lc.stop()

    threading.Thread(target=stop_when_done, daemon=True).start()
    summary = lc.run(install_signals=False)
    tx.shutdown()
    src = read_capture(CAP)
    rec = read_capture(tmp_path / "rec.log")
    assert summary["stats"]["received"] == n == len(rec)
    np.testing.assert_array_equal(rec.arbitration_id, src.arbitration_id[:n])
    np.testing.assert_array_equal(rec.data, src.data[:n])
    np.testing.assert_allclose(rec.timestamp_s, src.timestamp_s[:n], atol=1e-6)
    # states computed live, batch by batch, equal the analysis of the recorded file
    live = lc.states()
    a, _, _ = analyze_capture(tmp_path / "rec.log")
    f = a.states
    assert len(live) > 1000
    m = f.merge(live, on="timestamp_s", suffixes=("_file", "_live"))
    assert len(m) >= 0.99 * len(f)
    assert (m.state_file.astype(str) == m.state_live.astype(str)).mean() == 1.0
    np.testing.assert_allclose(m.converter_loss_w_file.fillna(0), m.converter_loss_w_live.fillna(0), rtol=1e-9, atol=1e-6)
    segs = sorted((tmp_path / "live").glob("states-*.parquet"))
    assert len(segs) >= 3
    assert sum(len(pd.read_parquet(s)) for s in segs) == len(live)
    assert (tmp_path / "live" / "live.json").exists()


def test_sigterm_mid_stream_flushes_everything(tmp_path):
    rx, tx = _pair("live-term")
    lc = LiveCapture(bus=rx, record=tmp_path / "rec.log", out_dir=tmp_path / "o")
    stop = threading.Event()
    sent = {}
    sender = threading.Thread(target=lambda: sent.setdefault("n", replay(CAP, bus=tx, rate=20.0, stop_event=stop)))
    lc.start()
    sender.start()
    threading.Timer(1.5, lambda: os.kill(os.getpid(), signal.SIGTERM)).start()
    summary = lc.run()  # main thread: installs the SIGTERM handler, returns when it fires
    stop.set()
    sender.join()
    tx.shutdown()
    rec = read_capture(tmp_path / "rec.log")
    got = summary["stats"]["received"]
    assert got > 1000 and len(rec) == got
    src = read_capture(CAP)
    # what was received is a gap-free prefix of what was sent
    np.testing.assert_array_equal(rec.data, src.data[:got])
    assert sent["n"] >= got
    assert signal.getsignal(signal.SIGTERM) is not None  # the previous handler is back


def test_bus_errors_are_reported_and_the_bus_reopened(tmp_path):
    class Flaky:
        def __init__(self):
            self.calls = 0
            self.channel_info = "flaky"

        def recv(self, timeout=None):
            self.calls += 1
            if self.calls == 3:
                raise can.CanOperationError("interface went down")
            time.sleep(0.01)
            return None

        def shutdown(self):
            pass

    lc = LiveCapture(bus=Flaky(), bus_kwargs={"interface": "virtual", "channel": "reopen"})
    summary = lc.run(duration=0.5, install_signals=False)
    assert summary["stats"]["bus_errors"] == 1 and summary["stats"]["reconnects"] == 1
    assert "interface went down" in summary["stats"]["last_error"]


def test_record_appends_and_a_failed_start_leaves_it_untouched(tmp_path):
    import pytest

    from tcdiag.live import BusOpenError

    rec = tmp_path / "rec.log"
    old = "(1760000000.000000) can0 0CF00400#FF7D7DC0120000FF\n"
    rec.write_text(old)
    lc = LiveCapture({"interface": "nosuch-interface", "channel": "x"}, record=rec)
    with pytest.raises(BusOpenError, match="unknown CAN interface"):
        lc.start()
    assert rec.read_text() == old  # the bus never opened: the record was not touched
    rx, tx = _pair("live-append")
    lc = LiveCapture(bus=rx, record=rec)
    lc.start()
    replay(CAP, bus=tx, rate=0, max_frames=500)
    time.sleep(0.3)
    lc.stop()
    lc.run(install_signals=False)
    tx.shutdown()
    text = rec.read_text()
    assert text.startswith(old)
    assert len(read_capture(rec)) == 501


def _ec1_bus(tmp_path, seconds=60.0):
    """A bus whose engine's reference torque (880 N·m, sent in EC1 by BAM every 5 s) is not the
    vehicle preset's (1100), with DM1 trouble codes: a single frame, then a BAM session of three
    codes from the engine, a 'no DTC' single frame from the transmission. Cut to ``seconds``."""
    from tcdiag.decode.transport import bam_frames
    from tcdiag.synth.capture import synth_capture
    from tcdiag.vehicle.params import load_vehicle

    veh = load_vehicle(None).replace("engine", reference_torque_nm=880.0)
    synth_capture("udds_hdv", tmp_path / "full.log", effects=("engine_braking",), vehicle=veh)
    lines = (tmp_path / "full.log").read_text().splitlines()
    t0 = float(lines[0][1:lines[0].index(")")])
    keep = [ln for ln in lines if float(ln[1:ln.index(")")]) < t0 + seconds]
    three = bytes.fromhex("0400" "900C1402" "61020901" "D4030919" "FFFFFFFF")  # SPN 3216/20 x2, 609/9 x1, 980/9 x25
    keep.append(f"({t0 + 2.0:.6f}) can0 18FECA00#0400900C1402FFFF")
    t, ids, d = bam_frames(three, 0xFECA, 0x00, t0 + 3.01)
    keep += [f"({a:.6f}) can0 {int(i):08X}#{bytes(r).hex().upper()}" for a, i, r in zip(t, ids, d)]
    keep.append(f"({t0 + 4.0:.6f}) can0 18FECA03#0000000000000000")
    keep.sort(key=lambda s: float(s[1:s.index(")")]))
    p = tmp_path / "ec1.log"
    p.write_text("\n".join(keep) + "\n")
    return p


def _items(fr):
    names = fr.channel_names()
    return [(float(fr.timestamp_s[i]), float(fr.timestamp_s[i]), names[i], int(fr.arbitration_id[i]), bool(fr.is_extended[i]),
             bool(fr.is_fd[i]), bool(fr.is_error[i]), bool(fr.is_remote[i]), bytes(fr.data[i, : fr.dlc[i]])) for i in range(len(fr))]


def test_live_reassembles_transport_across_batches_as_the_file_analysis(tmp_path):
    """Batches of 60 frames (about 55 ms of bus): every EC1 session (6 packets over 300 ms) spans
    several. Live torques use the engine's own 880 N·m as the file analysis does, and the DM1 codes
    of each source's latest DM1 are the active ones."""
    from tcdiag.jobs.decode import capture_info

    p = _ec1_bus(tmp_path)
    fr = read_capture(p)
    lc = LiveCapture(bus=None)
    items = _items(fr)
    for k in range(0, len(items), 60):
        lc.process_batch(items[k:k + 60])
    lc.process_batch([], final=True)
    a, _, _ = analyze_capture(p)
    assert a.capabilities["engine_reference_torque"] == "EC1 (SPN 544): 880 N·m"
    assert lc.reference_torque_nm == 880.0
    assert lc.transport_messages == {"EC1": 12, "DM1": 1}
    live = lc.states()
    m = a.states.merge(live, on="timestamp_s", suffixes=("_file", "_live"))
    assert len(m) >= 0.99 * len(a.states)
    # every state column; the turbine speed solved from the logged engine torque (SPN 513 x the
    # reference torque) is the one that tells the engine's 880 N·m from the preset's 1100
    cols = [c for c in a.states.columns if c != "timestamp_s" and a.states[c].dtype.kind in "fi"]
    assert "turbine_speed_from_engine_torque_rpm" in cols
    for col in cols:
        np.testing.assert_allclose(m[f"{col}_live"].to_numpy(float), m[f"{col}_file"].to_numpy(float), rtol=1e-9, atol=1e-6,
                                   equal_nan=True, err_msg=col)
    assert np.isfinite(m.turbine_speed_from_engine_torque_rpm_file).sum() > 100
    got = {(d["source"], d["spn"], d["fmi"]): d["occurrences"] for d in lc.active_dtcs}
    assert got == {(0, 3216, 20): 2, (0, 609, 9): 1, (0, 980, 9): 25}
    assert {(d["source"], d["spn"], d["fmi"]) for d in capture_info(p)["active_dtcs"]} == set(got)
    s = lc.summary()
    assert s["engine_reference_torque_nm"] == 880.0 and len(s["active_dtcs"]) == 3
    # the dashboard shows them
    from rich.console import Console

    from tcdiag.cli import _dashboard

    con = Console(width=200, record=True, file=open(os.devnull, "w"))
    con.print(_dashboard(lc))
    text = con.export_text()
    assert "880 N·m (EC1)" in text and "SA 0x00 SPN 3216 FMI 20 ×2" in text and "EC1 12" in text
    lc.close()


def test_live_on_a_virtual_bus_takes_ec1_and_dm1(tmp_path):
    p = _ec1_bus(tmp_path, seconds=30.0)
    rx, tx = _pair("live-ec1")
    lc = LiveCapture(bus=rx)
    sender = threading.Thread(target=lambda: replay(p, bus=tx, rate=30.0))
    lc.start()
    sender.start()

    def stop_when_done():
        sender.join()
        time.sleep(0.5)
        lc.stop()

    threading.Thread(target=stop_when_done, daemon=True).start()
    summary = lc.run(install_signals=False)
    tx.shutdown()
    assert summary["engine_reference_torque_nm"] == 880.0
    assert summary["transport_messages"] == {"EC1": 6, "DM1": 1}
    assert {(d["spn"], d["fmi"]) for d in summary["active_dtcs"]} == {(3216, 20), (609, 9), (980, 9)}
