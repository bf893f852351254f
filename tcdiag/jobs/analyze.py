"""`tcdiag analyze`: states.parquet, ledger.json, figures and one self-contained report.html."""

from __future__ import annotations

import html
import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from .. import __version__
from ..analysis.analyze import analyze_capture
from ..defaults import DEFAULT_GEOMETRY
from ..converter.models import model_curves
from ..vehicle.params import load_vehicle


def _fmt(x, unit="", digits=1):
    if x is None:
        return "—"
    return f"{x:,.{digits}f}{(' ' + unit) if unit else ''}"


def states_table(analysis, capture) -> pa.Table:
    """The per-sample states as states.parquet holds them (``state`` as text), with provenance metadata."""
    st = analysis.states
    t = pa.Table.from_pandas(st.assign(state=st.state.astype(str)), preserve_index=False)
    return t.replace_schema_metadata({b"tcdiag.tcdiag_version": __version__.encode(), b"tcdiag.capture": str(capture).encode(),
                                      b"tcdiag.method": json.dumps(analysis.ledger.get("method", {})).encode()})


def write_outputs(out_dir, capture, analysis, vehicle, png: bool = False) -> dict:
    """Write an analysis into ``out_dir``: states.parquet, ledger.json, the figures (HTML, PNG with
    ``png``) and report.html; returns {name: path} of what was written."""
    from ..plots import analysis as P

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    st = analysis.states
    pq.write_table(states_table(analysis, capture), out / "states.parquet", compression="zstd")
    (out / "ledger.json").write_text(json.dumps({"ledger": analysis.ledger, "notes": analysis.notes,
                                                 "capabilities": analysis.capabilities}, indent=2, default=float))
    figs = {}
    have_speeds = st.engine_speed_rpm.notna().any()
    if have_speeds and st.motor_speed_rpm.notna().any():
        figs["slip_areas"] = P.slip_areas(st, vehicle)
    if st.motor_torque_nm.notna().any():
        figs["motor_map"] = P.motor_map(st, vehicle)
    if st.speed_ratio.notna().any():
        m = analysis.ledger["method"]
        figs["operating_points"] = P.operating_points(st, model_curves(m["drive_model"], m["geometry"]), m["drive_model"])
    if st.converter_loss_w.notna().any():
        figs["cumulative_loss"] = P.cumulative_loss(st)
        bursts = analysis.ledger.get("loss_bursts") or []
        figs["loss_burst"] = P.loss_burst(st, bursts[0] if bursts else None)
    paths = {"states": str(out / "states.parquet"), "ledger": str(out / "ledger.json")}
    # each figure is serialized once: its div goes into its own page and into the report. The pages
    # share one plotly.js beside them (4.6 MB written once, not once per page: a one-minute capture's
    # outputs 30 -> 10 MB and 0.27 -> 0.2 s); report.html keeps its own copy, to be sent on alone.
    divs = figure_divs(figs)
    if figs:
        from plotly.offline import get_plotlyjs

        (out / PLOTLY_JS).write_text(get_plotlyjs(), encoding="utf-8")
        paths["plotly_js"] = str(out / PLOTLY_JS)
    for k, f in figs.items():
        p = out / f"{k}.html"
        p.write_text(figure_page(divs[k]), encoding="utf-8")
        paths[k] = str(p)
        if png:
            try:
                f.write_image(out / f"{k}.png")
                paths[k + "_png"] = str(out / f"{k}.png")
            except Exception as e:  # no static renderer installed
                why = (str(e).strip().split("\n")[0] if str(e).strip() else "") or type(e).__name__
                analysis.notes.append(f"PNG of {k} not written: {why} (PNGs need a static renderer: pip install kaleido, "
                                      "and a Chrome it can find)")
                png = False  # said once: the next figures would fail the same way
    rp = out / "report.html"
    rp.write_text(render_report(capture, analysis, figs, divs), encoding="utf-8")
    paths["report"] = str(rp)
    return paths


def figure_divs(figs: dict) -> dict:
    """Each figure as plotly's HTML fragment (its div and the script that draws it; no plotly.js),
    with the div id ``plot-<name>``."""
    return {k: f.to_html(full_html=False, include_plotlyjs=False, div_id=f"plot-{k}") for k, f in figs.items()}


PLOTLY_JS = "plotly.min.js"  # written beside the figure pages, which load it


def figure_page(div: str, plotly_js: str | None = None) -> str:
    """A page of one figure: plotly.js (inline when ``plotly_js`` is given, else loaded from
    :data:`PLOTLY_JS` beside the page), then the figure's fragment (the page plotly's own
    ``write_html`` writes, without serializing the figure again)."""
    script = f"<script>{plotly_js}</script>" if plotly_js is not None else f'<script src="{PLOTLY_JS}"></script>'
    return ('<!doctype html>\n<html>\n<head>\n    <meta charset="utf-8" />\n    <style>html, body {height: 100%;}</style>\n'
            "</head>\n<body>\n    <script>window.PlotlyConfig = {MathJaxConfig: 'local'};</script>\n"
            f"    {script}\n{div}\n</body>\n</html>\n")


def _ledger_rows(L: dict) -> str:
    from ..trace import LEDGER_ENTRIES

    rows = []
    for k, meaning in LEDGER_ENTRIES.items():
        v = L.get(k)
        val = "not computed" if v is None else (f"{v:,.3f}" if abs(v) < 10 else f"{v:,.1f}")
        rows.append(f"<tr><th>{html.escape(k)}</th><td>{html.escape(val)}</td><td>{html.escape(meaning)}</td></tr>")
    for k, v in (L.get("method") or {}).items():
        rows.append(f"<tr><th>method: {html.escape(k)}</th><td>{html.escape(str(v))}</td><td></td></tr>")
    return "\n".join(rows)


def render_report(capture, analysis, figs, divs: dict | None = None) -> str:
    """The self-contained report.html of one analysis (plotly inline) as a string; ``divs``: the
    figures' fragments from :func:`figure_divs` when the caller has them already."""
    L = analysis.ledger
    rows = [
        ("duration", _fmt(L["duration_s"], "s", 0)), ("distance", _fmt(L["distance_mi"], "mi", 2)),
        ("battery energy out", _fmt(L["battery_energy_wh"], "Wh", 0)), ("electric consumption", _fmt(L["kwh_per_mile"], "kWh/mi", 2)),
        ("motor traction / regeneration", f"{_fmt(L['motor_traction_wh'], 'Wh', 0)} / {_fmt(L['motor_regen_wh'], 'Wh', 0)}"),
        ("converter loss", _fmt(L["converter_loss_wh"], "Wh", 0)),
        ("converter loss share of battery energy (terminals, net of regeneration)", _fmt(L["converter_loss_share_of_battery_pct"], "%", 1)),
        ("converter loss / engine braking share of the motor's traction work",
         f"{_fmt(L.get('converter_loss_share_of_traction_pct'), '%', 1)} / {_fmt(L.get('engine_braking_share_of_traction_pct'), '%', 1)}"),
        ("engine braking", _fmt(L["engine_braking_wh"], "Wh", 0)),
        ("engine braking while the motor drives / regenerates",
         f"{_fmt(L['engine_braking_while_motor_drives_wh'], 'Wh', 0)} / {_fmt(L['engine_braking_while_motor_regenerates_wh'], 'Wh', 0)}"),
    ]
    summary = "\n".join(f"<tr><th>{html.escape(a)}</th><td>{html.escape(b)}</td></tr>" for a, b in rows)
    st_rows = "\n".join(
        f"<tr><td>{html.escape(k)}</td><td>{v['time_s']:,.1f}</td><td>{_fmt(v['converter_loss_wh'], '', 1)}</td><td>{_fmt(v['engine_braking_wh'], '', 1)}</td></tr>"
        for k, v in L["by_state"].items() if v["time_s"] > 0)
    bursts = "\n".join(
        f"<tr><td>{i + 1}</td><td>{b['start_s'] - analysis.states.timestamp_s.iloc[0]:,.1f}</td><td>{b['end_s'] - b['start_s']:.1f}</td>"
        f"<td>{b['energy_wh']:.1f}</td><td>{b['peak_kw']:.1f}</td><td>{_fmt(b['mean_speed_kph'], '', 1)}</td></tr>"
        for i, b in enumerate(L.get("loss_bursts") or []))
    caps = "\n".join(f"<tr><th>{html.escape(k.replace('_', ' '))}</th><td>{html.escape(v) if v else '<b>not available</b>'}</td></tr>"
                     for k, v in analysis.capabilities.items())
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in analysis.notes) or "<li>every signal the analysis uses was in the capture</li>"
    missing = ", ".join(L.get("missing_signals") or []) or "none"
    cannot = []
    if not analysis.capabilities.get("turbine_speed") or not analysis.capabilities.get("impeller_speed"):
        cannot.append("the converter state and loss (the capture carries neither the turbine speed nor what derives it)")
    if not analysis.capabilities.get("battery"):
        cannot.append("battery energy and kWh per mile")
    if not analysis.capabilities.get("motor"):
        cannot.append("the motor map")
    cannot_html = "".join(f"<li>{html.escape(c)}</li>" for c in cannot) or "<li>nothing: every part of the analysis ran</li>"
    divs = divs if divs is not None else figure_divs(figs)
    fig_html = []
    if divs:
        from plotly.offline import get_plotlyjs

        fig_html.append(f'<script charset="utf-8" type="text/javascript">{get_plotlyjs()}</script>')
    for k in figs:
        fig_html.append(f'<section class="fig" id="fig-{k}">' + divs[k] + "</section>")
    cap = L.get("capture", {})
    from .page import page

    return page(f"tcdiag report — {Path(str(capture)).name}", f"""<h1>Torque converter and engine braking: {html.escape(Path(str(capture)).name)}</h1>
<p>tcdiag {__version__} · {cap.get('frames', 0):,} frames · {cap.get('rate_hz', '')} Hz analysis grid ·
converter model: drive <code>{html.escape(L['method']['drive_model'])}</code>, overrun <code>{html.escape(L['method']['overrun_model'])}</code>
({html.escape(L['method']['geometry'])}) · vehicle <code>{html.escape(L['method']['vehicle'])}</code></p>
<h2>Summary</h2><table id="summary">{summary}</table>
<h2>Time and energy by converter state</h2>
<table id="by-state"><tr><th>state</th><th>time (s)</th><th>converter loss (Wh)</th><th>engine braking (Wh)</th></tr>{st_rows}</table>
<h2>Largest converter loss bursts</h2>
<table id="bursts"><tr><th>#</th><th>start (s)</th><th>duration (s)</th><th>energy (Wh)</th><th>peak (kW)</th><th>mean speed (km/h)</th></tr>{bursts}</table>
<h2>Figures</h2>
{''.join(fig_html) if fig_html else '<p>No figure could be drawn from this capture.</p>'}
<h2>What the capture held and how gaps were worked around</h2>
<table id="sources">{caps}</table>
<p>Signals the analysis would use that are missing: {html.escape(missing)}.</p>
<ul id="notes">{notes}</ul>
<h2>What could not be computed</h2><ul id="cannot">{cannot_html}</ul>
<p>Skipped input lines: {cap.get('skipped', {}).get('total', 0)} · frames of unknown ids: {cap.get('unknown_frames', 0):,}.</p>
<h2>Ledger</h2><p>Every entry by its one definition (<code>tcdiag.trace</code>); the whole ledger is in
<code>ledger.json</code> beside this page.</p>
<table id="ledger"><tr><th>entry</th><th>value</th><th>definition</th></tr>{_ledger_rows(L)}</table>""")


def run_analyze(capture, out_dir, dbc=None, vehicle=None, rate_hz=20.0, drive_model="physics", overrun_model="physics",
                geometry=DEFAULT_GEOMETRY, fmt=None, strict=False, drop=(), png=False, signal_map=None):
    """`tcdiag analyze` as a call: read, decode, analyze one capture and write its outputs into
    ``out_dir``; returns (Analysis, paths)."""
    veh = load_vehicle(vehicle)
    a, frames, decoded = analyze_capture(capture, dbc, vehicle=veh, rate_hz=rate_hz, drive_model=drive_model,
                                         overrun_model=overrun_model, geometry=geometry, fmt=fmt, strict=strict, drop=drop,
                                         signal_map=signal_map)
    paths = write_outputs(out_dir, capture, a, veh, png=png)
    return a, paths
