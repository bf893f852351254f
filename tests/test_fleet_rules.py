"""The fleet's rules against references written here (no captures analysed): the outlier rule
against medians and MADs computed by hand, pack energy against an independent OCV × I integral, and
the idempotence key changing with every setting that changes an output."""

import json
import statistics
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from tcdiag.fleet import report as R
from tcdiag.fleet.ingest import default_settings
from tcdiag.fleet.tasks import pack_energy_wh, settings_key


def _trips(medians: dict) -> pd.DataFrame:
    rows = []
    for bus, m in medians.items():
        for k, f in enumerate((0.98, 1.0, 1.02)):  # three trips, the median is m
            rows.append({"bus": bus, "date": f"2025-10-0{k + 1}", "distance_mi": 5.0, "duration_s": 1200.0,
                         "pack_kwh_per_mile": m * f, "kwh_per_mile": m * f * 0.95, "battery_energy_wh": 5000.0,
                         "converter_loss_wh": 100.0, "engine_braking_wh": 50.0, "time_regime_3_s": 60.0,
                         "motor_traction_wh": 6000.0})
    return pd.DataFrame(rows)


def _by_hand(meds):
    med = statistics.median(meds)
    mad = statistics.median([abs(x - med) for x in meds])
    return med, mad, med + max(0.10 * med, 3.0 * 1.4826 * mad)


@pytest.mark.parametrize("medians, out", [
    # the MAD term sets the threshold (median 1.275, MAD 0.1: 1.72): 1.80 is beyond it, 1.70 is not
    ({"A": 1.10, "B": 1.20, "C": 1.25, "D": 1.30, "E": 1.40, "F": 1.80}, {"F"}),
    ({"A": 1.10, "B": 1.20, "C": 1.25, "D": 1.30, "E": 1.40, "F": 1.70}, set()),
    # a tight district: the 10 % floor sets it; 1.12 (+12 %) stands out, 1.08 (+8 %) does not
    ({"A": 0.99, "B": 1.00, "C": 1.00, "D": 1.01, "E": 1.08, "F": 1.12}, {"F"}),
])
def test_outlier_rule_against_medians_and_mads_by_hand(medians, out):
    rows, stats = R.bus_table(_trips(medians), {})
    med, mad, thr = _by_hand(sorted(medians.values()))
    assert stats["median"] == pytest.approx(med) and stats["mad"] == pytest.approx(mad) and stats["threshold"] == pytest.approx(thr)
    flagged = {r["bus"] for r in rows if r["stands_out"]}
    assert flagged == out, (flagged, thr)
    for r in rows:
        assert r["robust_z"] == pytest.approx((medians[r["bus"]] - med) / (1.4826 * mad))


def test_pack_energy_against_an_independent_ocv_times_current_integral():
    """A pack whose OCV falls 370 -> 355 V over the trip, R = 0.1 Ω, rests every 30 s: the cells'
    energy (OCV·I) is not the terminals' (V·I), and pack_energy_wh gives the cells'."""
    t = np.arange(0, 1800, 0.1)
    ocv = 370.0 - 15.0 * t / t[-1]
    i = np.where((t % 30) < 5, 0.5, 150.0 + 50.0 * np.sin(t / 7.0))  # 5 s of rest in every 30
    v = ocv - 0.1 * i
    sig = {"battery_current_a": SimpleNamespace(timestamp_s=t, value=i),
           "battery_voltage_v": SimpleNamespace(timestamp_s=t, value=v)}
    e, how = pack_energy_wh(SimpleNamespace(signals=sig))
    cells = float(np.sum(ocv * i * 0.1) / 3600)
    terminals = float(np.sum(v * i * 0.1) / 3600)
    assert how == "rest voltage"
    assert e == pytest.approx(cells, rel=0.002)
    assert abs(e - terminals) > 0.005 * cells  # the I²R loss is in it (1.4 % here)


def test_idempotence_key_changes_with_every_setting(tmp_path):
    """Every setting that changes an output changes the key (a re-ingest with other settings redoes the
    captures); DBC and signal-map files count by their content, not their path."""
    dbc = tmp_path / "a.dbc"
    dbc.write_text('VERSION ""\n')
    smap = tmp_path / "m.toml"
    smap.write_text("[x]\n")
    base = default_settings(dbc=[dbc], signal_map=smap)
    k0 = settings_key(base)
    variants = {"vehicle": "seed_advisor", "rate_hz": 10.0, "drive_model": "advisor-lookup", "overrun_model": "advisor-lookup",
                "geometry": "other"}
    assert set(variants) | {"dbc", "signal_map"} == set(base), "a setting without a variant here"
    for k, v in variants.items():
        assert settings_key({**base, k: v}) != k0, k
    dbc.write_text('VERSION "2"\n')
    assert settings_key(base) != k0, "a changed DBC file"
    dbc.write_text('VERSION ""\n')
    smap.write_text("[y]\n")
    assert settings_key(base) != k0, "a changed signal map"
    smap.write_text("[x]\n")
    moved = tmp_path / "elsewhere"
    moved.mkdir()
    (moved / "a.dbc").write_text('VERSION ""\n')
    assert settings_key({**base, "dbc": [str(moved / "a.dbc")]}) == k0  # same content, same key
    assert Path(base["dbc"][0]).exists()


def _one_capture(tmp_path) -> Path:
    """A 90 s drive of one bus, synthesized through the DBCs (a third of a second to write)."""
    from tcdiag.synth.capture import synth_capture

    t = np.arange(0.0, 91.0)
    cycle = pd.DataFrame({"time_s": t, "speed_mph": np.clip(np.minimum(t, 90.0 - t) * 0.8, 0.0, 25.0)})
    p = tmp_path / "src" / "lincoln" / "L-101" / "2025-10-09_short.log"
    synth_capture(cycle, p, seed=1)
    return p


def test_reingest_with_other_settings_redoes_the_capture_and_the_same_settings_skip_it(tmp_path, monkeypatch):
    """One capture ingested into one store three times: again with the same settings it is skipped
    (idempotent, its row and key unchanged); with another analysis setting (the resampling rate) it is
    analyzed again and its row replaced by one under a new key whose numbers are the new setting's.
    The tasks run in this process (the executors are tests/test_fleet.py's business; the rows are
    written by the same ingest_task)."""
    import pyarrow.parquet as pq

    from tcdiag.fleet import executor
    from tcdiag.fleet.ingest import ingest
    from tcdiag.fleet.store import Store

    monkeypatch.setattr(executor, "run", lambda fn, specs, on_result=None, **kw: [fn(s) for s in specs])
    cap = _one_capture(tmp_path)
    store = tmp_path / "store"

    def rows():
        return pq.read_table(store / "trips").to_pylist()

    s1 = ingest([tmp_path / "src"], store)
    assert (s1["done"], s1["skipped"]) == (1, 0)
    (r1,) = rows()
    s2 = ingest([tmp_path / "src"], store)
    assert (s2["done"], s2["skipped"], s2["replaced"]) == (0, 1, [])
    assert rows() == [r1]
    s3 = ingest([tmp_path / "src"], store, settings=default_settings(rate_hz=10.0))
    assert (s3["done"], s3["skipped"], s3["replaced"]) == (1, 0, [str(cap.resolve())])
    (r3,) = rows()
    assert r3["key"] != r1["key"] and r3["source"] == r1["source"]
    assert json.loads(r3["settings"])["rate_hz"] == 10.0 and json.loads(r1["settings"])["rate_hz"] == 20.0
    # resampled at half the rate: half the samples (to the sample either way)
    assert abs(r3["samples"] - r1["samples"] / 2) <= 1, (r1["samples"], r3["samples"])
    assert set(Store(store).states_index()["index"]) == {r3["key"]}
    # back to the first settings: analyzed again, under the first key
    s4 = ingest([tmp_path / "src"], store)
    assert s4["done"] == 1 and [r["key"] for r in rows()] == [r1["key"]]
