"""The analysis against synthetic captures with known truth, with missing signals, on the real truck."""

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from tcdiag.analysis.analyze import analyze_capture
from tcdiag.jobs.analyze import run_analyze
from tcdiag.vehicle.model import simulate
from conftest import needs_peer, needs_shared

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "candumps"
REAL = Path(__file__).resolve().parents[2] / "shared" / "real"
CAPTURES = ["wvu_suburban_overrun_braking", "wvu_suburban_baseline", "udds_hdv_overrun_braking", "udds_hdv_baseline"]
_CACHE = {}


def _truth(name):
    if name not in _CACHE:
        t = json.loads((FIX / f"{name}.truth.json").read_text())
        sim = simulate(t["cycle"], effects=t["effects"], formulation=t["formulation"])
        _CACHE[name] = (t, sim)
    return _CACHE[name]


def _accuracy(a, t, sim):
    """State agreement at the simulation's own step times (the 20 Hz grid holds every one of them)."""
    tt = sim.trace.time_s.to_numpy() + t["start_epoch_s"]
    ts = sim.trace.state_code.to_numpy()
    s = a.states
    x = s.timestamp_s.to_numpy()
    k = np.clip(np.searchsorted(tt, x - 1e-4), 0, tt.size - 1)
    hit = np.abs(tt[k] - x) < 1e-3
    assert hit.sum() > 0.95 * tt.size
    return float((s.state_code.to_numpy()[hit] == ts[k[hit]]).mean())


@pytest.mark.parametrize("name", CAPTURES)
def test_states_losses_and_engine_braking_match_truth(name):
    t, sim = _truth(name)
    conv = t["ledger"]["converter"]
    a, _, _ = analyze_capture(FIX / f"{name}.log.xz", drive_model=conv["drive"], overrun_model=conv["overrun"])
    assert _accuracy(a, t, sim) >= 0.99
    L, T = a.ledger, t["ledger"]
    assert L["converter_loss_wh"] == pytest.approx(T["converter_loss_wh"], rel=0.05)
    assert L["engine_braking_wh"] == pytest.approx(T["sinks"]["engine_braking_wh"], rel=0.10)
    assert L["distance_mi"] == pytest.approx(T["distance_mi"], rel=0.01)
    # the battery's terminal energy is its chemical energy less the resistance loss
    assert L["battery_energy_wh"] == pytest.approx(T["sources"]["battery_chemical_wh"] - T["sinks"]["battery_resistance_wh"], rel=0.02)


@pytest.mark.parametrize("name", ["wvu_suburban_overrun_braking", "udds_hdv_overrun_braking"])
def test_missing_signals_are_worked_around(name):
    t, sim = _truth(name)
    conv = t["ledger"]["converter"]
    full, _, _ = analyze_capture(FIX / f"{name}.log.xz", drive_model=conv["drive"], overrun_model=conv["overrun"])
    acc_full = _accuracy(full, t, sim)
    a1, _, _ = analyze_capture(FIX / f"{name}.log.xz", drive_model=conv["drive"], overrun_model=conv["overrun"],
                               drop=("trans_input_speed_rpm",))
    assert any("input speed (ETC1) missing" in n for n in a1.notes)
    assert a1.ledger["method"]["turbine_speed"].startswith("output speed × ratio of the logged gear")
    assert _accuracy(a1, t, sim) >= acc_full - 0.02
    a2, _, _ = analyze_capture(FIX / f"{name}.log.xz", drive_model=conv["drive"], overrun_model=conv["overrun"],
                               drop=("trans_input_speed_rpm", "gear_current"))
    assert any("gear (ETC2) missing: inferred" in n for n in a2.notes)
    assert a2.ledger["method"]["gear"].startswith("inferred")
    assert _accuracy(a2, t, sim) >= acc_full - 0.02



def test_without_the_transmissions_gear_or_lockup_the_speeds_tell_them(name="wvu_suburban_overrun_braking"):
    """No ETC2: the gear is the one ETC1's input/output shaft ratio matches; no ETC1 at all (no
    lockup bit, no shaft speeds): the output speed is the motor's over its reduction, and lockup is
    where the engine turns with the turbine (within 1 % for 1 s, above idle). Before, a capture
    without ETC1 had no sample classified locked: its states agreed with the truth in 63-66 % of
    the samples and its engine braking was 13-28 % of the truth's (WVU suburban, UDDS-HDV; the
    test runs the first, docs/analysis.md gives both)."""
    t, sim = _truth(name)
    conv = t["ledger"]["converter"]
    kw = dict(drive_model=conv["drive"], overrun_model=conv["overrun"])
    full, _, _ = analyze_capture(FIX / f"{name}.log.xz", **kw)
    acc_full = _accuracy(full, t, sim)
    eb = t["ledger"]["sinks"]["engine_braking_wh"]
    a, _, _ = analyze_capture(FIX / f"{name}.log.xz", drop=("gear_current",), **kw)
    assert a.capabilities["gear"] == "inferred (input/output shaft speed ratio)"
    moving = full.states.vehicle_speed_kph.to_numpy() > 5
    assert np.mean(a.states.gear.to_numpy()[moving] == full.states.gear.to_numpy()[moving]) > 0.97
    assert _accuracy(a, t, sim) >= acc_full - 0.002
    etc1 = ("tc_lockup_engaged", "trans_input_speed_rpm", "trans_output_speed_rpm", "shift_in_process")
    b, _, _ = analyze_capture(FIX / f"{name}.log.xz", drop=etc1, **kw)
    assert b.capabilities["lockup"].startswith("inferred")
    assert any("lockup state (ETC1) missing: inferred" in n for n in b.notes), b.notes
    lk, lk0 = b.states.locked.to_numpy(), full.states.locked.to_numpy()
    assert lk0.mean() > 0.1 and np.mean(lk == lk0) > 0.98
    # an idling engine that meets the turbine's speed (a no-flow moment, overrun's start) is not locked
    from tcdiag.vehicle.params import load_vehicle
    idle = load_vehicle().engine.idle_rpm
    assert not (lk & ~lk0 & (full.states.engine_speed_rpm.to_numpy() < idle + 100)).any()
    assert _accuracy(b, t, sim) >= acc_full - 0.02
    assert b.ledger["engine_braking_wh"] == pytest.approx(eb, rel=0.05)
    # with no gear either, the gear a lockup matches is taken: still within a few % of the truth
    c, _, _ = analyze_capture(FIX / f"{name}.log.xz", drop=etc1 + ("gear_current",), **kw)
    assert c.capabilities["lockup"].startswith("inferred (engine speed = output speed")
    assert _accuracy(c, t, sim) >= acc_full - 0.03
    assert c.ledger["engine_braking_wh"] == pytest.approx(eb, rel=0.10)


@needs_shared(not (REAL / "j1939_truck_1.log").exists(), reason=f"the real truck capture is not at {REAL / 'j1939_truck_1.log'} (the shared data beside the checkout)")
def test_real_truck_capture_gives_a_clear_report(tmp_path):
    # the bundled J1939 DBC matches the truck by PGN: engine speed, vehicle speed, no converter signals
    a, paths = run_analyze(REAL / "j1939_truck_1.log", tmp_path)
    assert a.capabilities["impeller_speed"] == "EEC1 engine speed"
    assert a.capabilities["turbine_speed"] is None and a.capabilities["motor"] is None
    assert any("no converter state or loss can be computed" in n for n in a.notes)
    assert (a.states.state == "unknown").all()
    html = Path(paths["report"]).read_text()
    assert "What could not be computed" in html and "the converter state and loss" in html
    assert "trans_input_speed_rpm" in html  # listed as missing


def _chromium():
    for c in ("chromium", "chromium-browser", "google-chrome"):
        p = shutil.which(c)
        if p:
            return p
    return None


def _figure_traces(src: str, div_id: str) -> list:
    """The trace list of ``Plotly.newPlot("div_id", [...], ...)`` in a report's source."""
    i = src.find('Plotly.newPlot(')
    while i >= 0:
        j = src.find(f'"{div_id}"', i, i + 200)
        if j >= 0:
            k = src.index("[", j)
            data, _ = json.JSONDecoder().raw_decode(src[k:])
            return data
        i = src.find("Plotly.newPlot(", i + 1)
    return []


def _values(v) -> np.ndarray:
    """A trace's coordinate array: a list, or plotly's base64 typed array {dtype, bdata}."""
    import base64

    if isinstance(v, dict) and "bdata" in v:
        return np.frombuffer(base64.b64decode(v["bdata"]), dtype=np.dtype(v["dtype"])).astype(float)
    return np.array([np.nan if x is None else x for x in v], dtype=float) if not isinstance(v[0], str) else np.zeros(len(v))


def _subtree(html: str, div_id: str) -> str:
    """The markup inside the element with this id (balanced div nesting)."""
    start = html.find(f'id="{div_id}"')
    if start < 0:
        return ""
    open_at = html.rfind("<div", 0, start)
    depth = 0
    for m in re.finditer(r"<div\b|</div>", html[open_at:]):
        depth += 1 if m.group(0) == "<div" else -1
        if depth == 0:
            return html[open_at: open_at + m.end()]
    return html[open_at:]


@needs_peer(_chromium() is None, reason="no chromium on this machine (.ci/run installs Debian's chromium)")
def test_report_renders_in_headless_chromium(tmp_path):
    a, paths = run_analyze(FIX / "udds_hdv_overrun_braking.log.xz", tmp_path)
    report = Path(paths["report"]).resolve()
    base = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
            "--disable-background-networking", "--disable-component-update", "--disable-sync",
            f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=15000"]
    dom = subprocess.run(base + ["--enable-logging=stderr", "--v=0", "--dump-dom", report.as_uri()],
                         capture_output=True, text=True, timeout=180)
    assert dom.returncode == 0, dom.stderr[-2000:]
    # every console message at warning level or above, and any uncaught exception, is a failure
    console = [ln for ln in dom.stderr.splitlines() if "CONSOLE" in ln]
    bad = [ln for ln in console if any(w in ln.lower() for w in ("error", "uncaught", "warning", "exception"))]
    assert not bad, bad
    html = dom.stdout
    src = report.read_text()
    divs = ("slip_areas", "motor_map", "operating_points", "cumulative_loss", "loss_burst")
    for k in divs:
        # the figure's data, as the page hands it to Plotly: every trace carries finite points
        traces = _figure_traces(src, f"plot-{k}")
        assert traces, k
        for tr in traces:
            xy = [_values(tr[a]) for a in ("x", "y") if a in tr]
            assert xy, (k, tr.get("name"))
            ok = np.ones(len(xy[0]), bool)
            for v in xy:
                ok &= np.isfinite(v)
            assert ok.any(), f"{k}: trace {tr.get('name')!r} has no finite point"
        # and inside this figure's own div, after rendering: Plotly's root and drawn trace paths
        sub = _subtree(html, f"plot-{k}")
        assert "js-plotly-plot" in sub or "plot-container" in sub, k
        assert 'class="trace' in sub or "scatterlayer" in sub, k
        assert re.search(r'<path[^>]+d="M[\d.\-]+,[\d.\-]+', sub), f"{k}: no drawn path"
    # each figure's own page (its fragment written once, shared with the report) renders by itself
    for k in divs:
        page = Path(paths[k]).resolve()
        d = subprocess.run(base + ["--enable-logging=stderr", "--v=0", "--dump-dom", page.as_uri()],
                           capture_output=True, text=True, timeout=180)
        assert d.returncode == 0, d.stderr[-2000:]
        bad = [ln for ln in d.stderr.splitlines() if "CONSOLE" in ln and any(w in ln.lower() for w in ("error", "uncaught", "warning", "exception"))]
        assert not bad, (k, bad)
        sub = _subtree(d.stdout, f"plot-{k}")
        assert re.search(r'<path[^>]+d="M[\d.\-]+,[\d.\-]+', sub), f"{k}.html: no drawn path"
    shot = tmp_path / "report.png"
    r = subprocess.run(base + ["--window-size=1200,2400", f"--screenshot={shot}", report.as_uri()],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0 and shot.stat().st_size > 20000
    out = Path(__file__).resolve().parents[1] / "test-artifacts"
    out.mkdir(exist_ok=True)
    shutil.copy(shot, out / "report.png")


def test_eec1_is_indicated_torque_and_engine_braking_still_found():
    """J1939 SPN 513 is indicated torque (0-125 %, never negative): the synth sends it as a real ECU
    does, and the analysis recovers the engine braking from SPN 513 - SPN 514 (EEC3 friction)."""
    from tcdiag.decode import decode_capture

    name = "wvu_suburban_overrun_braking"
    _, dec, _ = decode_capture(FIX / f"{name}.log.xz")
    etq = dec.signals["engine_torque_pct"].value
    assert np.nanmin(etq) >= 0.0 and np.nanmax(etq) <= 125.0
    t, sim = _truth(name)
    conv = t["ledger"]["converter"]
    a, _, _ = analyze_capture(FIX / f"{name}.log.xz", drive_model=conv["drive"], overrun_model=conv["overrun"])
    locked_truth = t["ledger"]["by_state"]["locked"]["engine_braking_wh"]
    assert locked_truth > 500  # most engine braking is taken while locked
    assert a.ledger["by_state"]["locked"]["engine_braking_wh"] == pytest.approx(locked_truth, rel=0.10)
    assert a.ledger["method"]["engine_torque"].startswith("EEC1 indicated")


def test_accuracy_where_the_analysis_could_be_wrong(tmp_path):
    """A bus whose shift and lockup calibration is not the preset's (+3 mph, lockup at 30 mph),
    with 0.3 ms send jitter and 0.2 % dropped frames, analyzed with the CLI's default converter
    models. Measured (docs/analysis.md): with the logged gear the states agree 98-99 %, and the same
    without ETC2 (the gear from the shaft speeds); without gear and input speed (gear inferred from
    the preset's schedule, which is wrong for this bus)
    88-92 %, engine braking -15 %; the model choice moves the loss by about +20-35 %."""
    from tcdiag.vehicle.params import load_vehicle
    from tcdiag.synth.capture import synth_capture

    v = load_vehicle(None)
    d = v.driveline
    other = v.replace("driveline", upshift_mph=tuple(x + 3 for x in d.upshift_mph),
                      downshift_mph=tuple(x + 3 for x in d.downshift_mph), lockup_min_mph=30.0)
    res = synth_capture("wvu_suburban", tmp_path / "c.log", effects=["converter_overrun", "engine_braking"], vehicle=other,
                        seed=5, jitter_ms=0.3, drop_rate=0.002)
    T = res["ledger"]
    sim = res["result"]
    t0 = json.loads((tmp_path / "c.truth.json").read_text())["start_epoch_s"]
    tt, ts = sim.trace.time_s.to_numpy() + t0, sim.trace.state_code.to_numpy()

    def agree(a):
        x = a.states.timestamp_s.to_numpy()
        k = np.clip(np.searchsorted(tt, x), 1, tt.size - 1)
        k = np.where(np.abs(tt[k - 1] - x) < np.abs(tt[k] - x), k - 1, k)
        return float((a.states.state_code.to_numpy() == ts[k]).mean())

    truth_models = dict(drive_model=T["converter"]["drive"], overrun_model=T["converter"]["overrun"])
    a = analyze_capture(tmp_path / "c.log", **truth_models)[0]
    assert agree(a) >= 0.97
    assert a.ledger["converter_loss_wh"] == pytest.approx(T["converter_loss_wh"], rel=0.05)
    assert a.ledger["engine_braking_wh"] == pytest.approx(T["sinks"]["engine_braking_wh"], rel=0.05)
    # without ETC2 the input/output shaft ratio gives this bus's own gear, where its schedule is not the preset's
    own = analyze_capture(tmp_path / "c.log", drop=("gear_current",), **truth_models)[0]
    assert own.capabilities["gear"] == "inferred (input/output shaft speed ratio)"
    assert agree(own) >= agree(a) - 0.002
    assert own.ledger["engine_braking_wh"] == pytest.approx(T["sinks"]["engine_braking_wh"], rel=0.05)
    blind = analyze_capture(tmp_path / "c.log", drop=("trans_input_speed_rpm", "gear_current"), **truth_models)[0]
    assert any("inferred" in n for n in blind.notes)  # the analysis says its gear is a guess
    assert 0.80 <= agree(blind) < agree(a)
    assert blind.ledger["engine_braking_wh"] == pytest.approx(T["sinks"]["engine_braking_wh"], rel=0.25)
    default = analyze_capture(tmp_path / "c.log")[0]  # the CLI's physics models, not the bus's
    assert agree(default) >= 0.97
    shift = default.ledger["converter_loss_wh"] / T["converter_loss_wh"] - 1
    assert 0.10 < shift < 0.50, shift  # the analysis's main uncertainty: which converter model


def test_an_eec3_missing_at_some_samples_takes_the_friction_line_there():
    """EEC3's nominal friction (SPN 514) missing at some samples (before its first frame, a gap in
    its frames, a not-available value) while EEC1's indicated torque is there: the preset's friction
    line stands in at those samples, as it does for a capture with no EEC3 at all, and the gap
    diagnosis's logged engine is the same torque (one definition). Before, the analysis took the
    friction as 0 there (the net torque overstated by 60-100 N·m) and the gap left the engine out."""
    from tcdiag.analysis.analyze import engine_net_torque, friction_line_nm
    from tcdiag.gap.trips import _engine
    from tcdiag.vehicle.params import load_vehicle

    veh = load_vehicle()
    n = 400
    rpm = np.linspace(800.0, 2000.0, n)
    ind = np.linspace(10.0, 90.0, n)
    fric = np.full(n, 8.0)
    fric[100:160] = np.nan  # frames lost
    fric[:5] = np.nan  # before the first frame
    w = {"timestamp_s": np.arange(n) * 0.1, "engine_speed_rpm": rpm, "engine_torque_pct": ind,
         "engine_friction_torque_pct": fric}
    notes = []
    net, src = engine_net_torque(w, veh, notes)
    ref = veh.engine.reference_torque_nm
    ok = np.isfinite(fric)
    np.testing.assert_allclose(net[ok], (ind[ok] - 8.0) * ref / 100.0)
    np.testing.assert_allclose(net[~ok], ind[~ok] * ref / 100.0 - friction_line_nm(veh, rpm[~ok]))
    assert np.all(friction_line_nm(veh, rpm[~ok]) > 20.0)  # what taking 0 would have overstated
    assert src.startswith("EEC1 indicated − EEC3") and any("missing at 16.2%" in x for x in notes), notes
    gap_notes = []
    eng = _engine(lambda c: np.asarray(w[c], float) if c in w else None, w, veh, gap_notes)
    mid = 0.5 * (net[1:] + net[:-1])
    np.testing.assert_allclose(eng["net_torque_nm"], mid)
    assert any("missing at 16.2%" in x for x in gap_notes), gap_notes


def test_a_gear_that_is_no_forward_gear_is_unknown_not_clipped():
    """ETC2's current gear outside this transmission's 0..N (reverse is negative, park is 251 raw =
    126 after the DBC's offset, a fault anything else): counted in the notes and unknown at those
    samples, never clipped to the top gear (which would put a parked bus in fifth)."""
    from tcdiag.analysis.analyze import logged_gear
    from tcdiag.vehicle.params import load_vehicle

    veh = load_vehicle()
    g = np.array([1.0, 2.0, 126.0, -1.0, 9.0, 3.0, np.nan, 0.0, 2.5])
    notes = []
    out = logged_gear({"gear_current": g}, veh, notes)
    np.testing.assert_array_equal(out, [1, 2, np.nan, np.nan, np.nan, 3, np.nan, 0, np.nan])
    assert any("at 4 samples" in n and "no forward gear" in n for n in notes), notes
    assert logged_gear({"gear_current": np.full(3, 126.0)}, veh, []) is None  # parked throughout: no gear logged
    assert logged_gear({}, veh, []) is None
    # the gap's simulation follows the analysis's gear (gap.trips._gear_and_lockup: per step, the last sample dropped)
    from tcdiag.analysis.analyze import analyze_wide
    from tcdiag.gap.trips import _gear_and_lockup

    w = {"timestamp_s": np.arange(g.size) * 0.1, "gear_current": g, "tc_lockup_engaged": np.ones(g.size),
         "vehicle_speed_kph": np.full(g.size, 20.0)}
    gear, locked, gnotes = _gear_and_lockup(w.get, analyze_wide(w, vehicle=veh, ledger=False, as_frame=False))
    np.testing.assert_array_equal(gear, out[:-1])
    np.testing.assert_array_equal(locked, np.ones(g.size - 1))
    assert any("at 4 samples" in n for n in gnotes), gnotes
