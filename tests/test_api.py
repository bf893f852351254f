"""The notebook API: the top-level calls return what the CLI's own functions return, call after call."""

from pathlib import Path

import numpy as np

import tcdiag

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "candumps"
CAP = FIX / "wvu_suburban_overrun_braking.log.xz"


def test_top_level_calls_repeat_and_agree():
    fr = tcdiag.read(CAP)
    d1 = tcdiag.decode(CAP)
    d2 = tcdiag.decode(CAP)  # importing tcdiag.decode must not replace the call by the package
    assert callable(tcdiag.decode) and sorted(d1.signals) == sorted(d2.signals)
    from tcdiag.decode import decode_capture

    frames, dec, _ = decode_capture(CAP)
    assert len(fr) == len(frames)
    s = "engine_speed_rpm"
    assert np.array_equal(d1.signals[s].value, dec.signals[s].value, equal_nan=True)
    a = tcdiag.analyze(CAP)
    from tcdiag.analysis.analyze import analyze_capture

    b = analyze_capture(CAP)[0]
    assert a.ledger["converter_loss_wh"] == b.ledger["converter_loss_wh"] > 0
    assert len(a.states) == len(b.states)


def test_simulation_and_analysis_share_one_ledger(tmp_path):
    """The simulation's and the analysis's ledgers in one type: their difference, entry by entry, is
    the analysis's error on a synthetic capture (small), and every shared entry is filled on both."""
    from tcdiag.ledger import SCALARS, EnergyLedger
    from tcdiag.synth.capture import synth_capture

    res = synth_capture("cbd_bus", tmp_path / "c.log", effects=["converter_overrun", "engine_braking"], seed=2)
    sim = res["result"].energy
    conv = res["ledger"]["converter"]
    an = tcdiag.analyze(tmp_path / "c.log", drive_model=conv["drive"], overrun_model=conv["overrun"]).energy
    assert isinstance(sim, EnergyLedger) and isinstance(an, EnergyLedger)
    for k in SCALARS:
        assert getattr(sim, k) is not None and getattr(an, k) is not None, k
    d = an - sim
    assert abs(d.converter_loss_wh) < 0.05 * sim.converter_loss_wh
    assert abs(d.engine_braking_wh) < 0.10 * sim.engine_braking_wh
    assert abs(d.distance_mi) < 0.01 * sim.distance_mi
    assert abs(d.battery_energy_wh) < 0.02 * abs(sim.battery_energy_wh)
    assert set(d.by_state) == set(sim.by_state)
    assert d.to_dict()["source"] == "analysis - simulation"
