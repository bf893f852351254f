"""What a new user meets in the first hour (issue 28), each checked as the user meets it: the command
run as a process where the user runs one."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tcdiag.capture import read_capture
from tcdiag.capture.candump import write_candump_log

REPO = Path(__file__).resolve().parents[1]
FIX = REPO / "fixtures" / "candumps"
SAMPLE = REPO / "tcdiag" / "data" / "samples" / "wvu_suburban_overrun_braking.log.xz"


def tcdiag(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "tcdiag.cli", *map(str, args)], capture_output=True, text=True, timeout=timeout)


def test_version():
    from tcdiag import __version__

    r = tcdiag("--version")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"tcdiag {__version__}"


def test_info_lists_the_signals_present_not_every_name_the_dbcs_map(tmp_path):
    fr = read_capture(FIX / "udds_hdv_baseline.log.xz")
    few = fr.take(np.flatnonzero(fr.arbitration_id == 0x120)[:10])  # ten MOTOR_STATUS frames
    p = tmp_path / "ten.log"
    write_candump_log(few, p)
    r = tcdiag("info", p, "--json")
    assert r.returncode == 0, r.stderr
    i = json.loads(r.stdout)
    assert sorted(i["canonical_signals"]) == ["dc_bus_voltage_v", "motor_current_a", "motor_speed_rpm", "motor_status_counter",
                                              "motor_torque_nm"]
    assert i["canonical_signals_in_dbcs"] >= 30
    r = tcdiag("info", p)
    assert "canonical signals 5 present" in r.stdout, r.stdout


def test_decode_source_counts_filtered_frames_apart_from_unknown_ids(tmp_path):
    r = tcdiag("decode", FIX / "udds_hdv_baseline.log.xz", "-o", tmp_path / "d", "--source", "0x00")
    assert r.returncode == 0, r.stderr
    assert "0 frames of 0 unknown ids" in r.stdout and "of other sources left out by --source" in r.stdout, r.stdout
    meta = json.loads((tmp_path / "d" / "tcdiag-run.json").read_text()) if (tmp_path / "d" / "tcdiag-run.json").exists() else None
    assert meta is None or isinstance(meta, dict)


def test_tables_to_a_pipe_keep_whole_values(tmp_path):
    deep = tmp_path / ("a-folder-with-a-long-name-" * 4) / "captures"
    deep.mkdir(parents=True)
    fr = read_capture(FIX / "udds_hdv_baseline.log.xz")
    t = fr.timestamp_s - fr.timestamp_s[0]
    for k in range(2):
        write_candump_log(fr.take(np.flatnonzero((t >= 60 * k) & (t < 60 * k + 40))), deep / f"trip-{k}.log")
    r = tcdiag("analyze", deep, "-o", tmp_path / "out")  # stdout is a pipe here
    assert r.returncode == 0, r.stderr
    assert str(deep / "trip-0.log") in r.stdout, r.stdout  # whole, not "/tmp/…/tr…"
    assert "…" not in r.stdout


def test_png_without_a_renderer_says_why_once(tmp_path, monkeypatch):
    import plotly.graph_objects as go

    from tcdiag.jobs.analyze import run_analyze

    def no_renderer(self, *a, **k):
        raise RuntimeError("")  # what plotly raises with kaleido missing or broken: an empty message

    monkeypatch.setattr(go.Figure, "write_image", no_renderer)
    fr = read_capture(FIX / "udds_hdv_baseline.log.xz")
    t = fr.timestamp_s - fr.timestamp_s[0]
    p = tmp_path / "c.log"
    write_candump_log(fr.take(np.flatnonzero(t < 60)), p)
    a, _ = run_analyze(p, tmp_path / "o", png=True)
    msgs = [n for n in a.notes if n.startswith("PNG")]
    assert len(msgs) == 1, msgs
    assert "RuntimeError" in msgs[0] and "kaleido" in msgs[0] and not msgs[0].rstrip().endswith(":")


def test_demo_runs_what_a_user_runs(tmp_path):
    """The demo's analysis is `tcdiag analyze` with the defaults, never the model of the sample's truth."""
    from tcdiag.jobs.analyze import run_analyze

    r = tcdiag("demo", "-o", tmp_path / "demo", timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    demo = json.loads((tmp_path / "demo" / "analysis" / "ledger.json").read_text())["ledger"]
    a, _ = run_analyze(SAMPLE, tmp_path / "plain")
    assert demo["converter_loss_wh"] == a.ledger["converter_loss_wh"]
    assert demo["method"]["drive_model"] == "physics" and demo["method"]["overrun_model"] == "physics"
    assert "against the simulation's truth" in r.stdout and "advisor-lookup in drive" in r.stdout
    assert (tmp_path / "demo" / "analysis" / "report.html").exists() and (tmp_path / "demo" / "gap" / "report.html").exists()


def test_converter_figures_colour_each_legend_entry_alike_in_every_panel(tmp_path):
    from tcdiag.jobs.converter import write_curves

    write_curves(tmp_path)
    for key in ("curves.html", "fast_vs_exact.html"):
        src = (tmp_path / key).read_text()
        i = src.rindex("Plotly.newPlot(")  # the figure's call, after plotly.js itself
        j = src.index("[", i)
        data, _ = json.JSONDecoder().raw_decode(src[j:])
        by = {}
        for tr in data:
            c = (tr.get("line") or {}).get("color")
            assert c, (key, tr.get("name"))
            by.setdefault(tr["legendgroup"], set()).add(c)
        assert all(len(v) == 1 for v in by.values()), (key, by)
        assert len({next(iter(v)) for v in by.values()}) >= min(len(by), 4), key


def test_burst_figure_axes_have_one_unit_each_and_a_title():
    import pandas as pd

    from tcdiag.plots.analysis import loss_burst

    n = 200
    t = np.arange(n) * 0.1
    s = pd.DataFrame({"timestamp_s": t, "converter_loss_w": np.full(n, 3000.0), "engine_braking_w": np.full(n, 500.0),
                      "vehicle_speed_kph": np.full(n, 30.0), "engine_speed_rpm": np.full(n, 800.0), "turbine_speed_rpm": np.full(n, 1200.0)})
    fig = loss_burst(s, {"start_s": 2.0, "end_s": 15.0, "energy_wh": 10.0})
    lay = fig.layout
    axes = [k for k in lay.to_plotly_json() if k.startswith("yaxis")]
    assert len(axes) == 3
    for k in axes:
        assert lay[k].title.text, k
    names = [tr.name for tr in fig.data]
    assert not any("100 rpm" in n for n in names)


def test_fleet_shares_are_of_the_motors_traction_work():
    """A short city trip whose regeneration refills most of what the pack gave: of the net battery
    energy its shares read 74 % + 30 %; of the motor's traction work they stay a split of it."""
    import pandas as pd

    from tcdiag.fleet.report import bus_table

    trips = pd.DataFrame({
        "bus": ["B1", "B1"], "date": ["2025-10-06", "2025-10-07"], "distance_mi": [1.0, 1.2], "duration_s": [900.0, 950.0],
        "pack_kwh_per_mile": [1.2, 1.3], "kwh_per_mile": [0.3, 0.35], "battery_energy_wh": [300.0, 420.0],
        "converter_loss_wh": [222.0, 311.0], "engine_braking_wh": [90.0, 126.0], "time_regime_3_s": [100.0, 120.0],
        "motor_traction_wh": [1500.0, 1800.0], "converter_loss_while_motor_drives_wh": [150.0, 200.0],
        "engine_braking_while_motor_drives_wh": [80.0, 110.0]})
    rows, _ = bus_table(trips, {})
    b = rows[0]
    assert b["converter_loss_share_of_traction_pct"] == pytest.approx(100 * 350 / 3300)
    assert b["engine_braking_share_of_traction_pct"] == pytest.approx(100 * 190 / 3300)
    assert b["converter_loss_share_of_traction_pct"] + b["engine_braking_share_of_traction_pct"] < 100
    # an older store without the traction columns: not computed, never a share of something else
    old = trips.drop(columns=["converter_loss_while_motor_drives_wh", "engine_braking_while_motor_drives_wh"])
    rows, _ = bus_table(old, {})
    assert rows[0]["converter_loss_share_of_traction_pct"] is None or np.isnan(rows[0]["converter_loss_share_of_traction_pct"])
